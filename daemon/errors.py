"""Errors the CLI maps to exit status: UsageError -> 2, SepaError -> 1."""


class SepaError(Exception):
    """A refused or failed operation (exit status 1). The message says why."""


class UsageError(SepaError):
    """Bad usage or bad configuration (exit status 2). The message names the argument or key."""
