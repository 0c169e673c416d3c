"""skyloc: a UAV's position from a single camera image, learnt in flight from GPS-tagged frames."""

__version__ = "0.3.0"
