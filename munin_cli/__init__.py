"""munin: friction identification, observer design, admittance control and validation for
planar parallel haptic master devices (first the Munin of the TU Delft Haptics Lab)."""

__version__ = "0.1.0"
