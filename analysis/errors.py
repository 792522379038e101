"""Errors that mean "the user gave us something wrong", not "the code is wrong"."""


class InputError(ValueError):
    """Bad user input: a file, a column, an option. The CLI prints it on one line."""
