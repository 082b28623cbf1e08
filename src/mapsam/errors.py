"""Errors that mapsam raises for bad input, so the CLI can print them without a traceback."""


class InputError(ValueError):
    """Input data or a setting is wrong; the message names the file or value and the problem."""
