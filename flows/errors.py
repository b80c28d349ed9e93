"""The command line's own error: a user-facing problem printed as one line (``nvsgrasp: error: ...``),
exit status 2. Its own module, so every command module can raise it without importing flows.cli."""


class CLIError(Exception):
    """A user-facing error: printed as one line, exit status 2."""
