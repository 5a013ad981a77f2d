"""The one error type for bad user input: the CLI prints its message on one line and exits 2."""


class InputError(ValueError):
    """Bad user input (a file, a field, an option); the message names the field and the fix."""
