"""User-facing errors: the CLI prints them as one line and exits with code 2."""


class PacoError(Exception):
    """A problem with the user's input, files or environment, explained in one line."""
