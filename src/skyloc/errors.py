"""The one error type skyloc raises for bad input: its message names the file and the problem."""


class SkylocError(Exception):
    """Bad input or state the user can fix; the CLI prints it on one line and exits non-zero."""
