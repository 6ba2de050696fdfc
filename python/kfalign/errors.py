"""Errors raised by kfalign for bad user input."""


class InputError(ValueError):
    """Bad user input: the message names the file and the row, module or track."""
