"""The command line's own error: a user-facing problem printed as one line (``nvsgrasp: error: ...``),
exit status 2; and the Dask cluster's (flows.runners). Their own module, so every command module can
raise or catch them without importing flows.cli or Prefect."""


class CLIError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


class ClusterError(RuntimeError):
    """The Dask cluster of ``run.dask_address`` cannot run the flow's tasks (one line, names the setting)."""
