"""Errors the command line reports as one line, without a traceback."""


class UserError(Exception):
    """A mistake in what the user gave us (stages.toml, a flag, an input file).

    The message is one line that names the file, table and key; the CLI prints it and
    exits with status 2.
    """


class LockTimeout(Exception):
    """Another `pipeline` process held the outputs folder's lock for longer than we waited."""
