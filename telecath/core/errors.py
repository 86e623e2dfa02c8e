"""Errors that are the user's to fix: the CLI prints them as one line, no traceback."""


class UserError(Exception):
    """A bad flag, a bad config field, a missing file, a port in use...

    The message names what was wrong (which flag or field, what value, what was expected).
    """
