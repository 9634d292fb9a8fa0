"""Pure mathematics of the device: arrays in, arrays out, no I/O (except ``params``' loader)."""
