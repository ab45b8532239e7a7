"""Errors the command line reports without a traceback."""


class UserError(Exception):
    """An error caused by the user's input (a bad file, an impossible option): exit code 2."""
