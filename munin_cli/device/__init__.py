"""Devices behind one interface: the lockstep simulator adapter (and, later, UDP hardware)."""

from munin_cli.device.base import (
    CommandResult,
    DeviceClosed,
    DeviceError,
    DeviceFault,
    HapticDevice,
    Sample,
    Status,
)

__all__ = [
    "CommandResult",
    "DeviceClosed",
    "DeviceError",
    "DeviceFault",
    "HapticDevice",
    "Sample",
    "Status",
]
