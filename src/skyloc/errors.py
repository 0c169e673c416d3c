"""The one error type skyloc raises for bad input: its message names the file and the problem."""


class SkylocError(Exception):
    """Bad input or state the user can fix; the CLI prints it on one line and exits non-zero."""


class MapError(SkylocError):
    """A map on disk is damaged (a sub-map's file missing, truncated or replaced): an error about the map, not about
    the frame being localised, so a command stops on it rather than skipping frame after frame."""
