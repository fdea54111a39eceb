"""Errors a user can cause. The CLI turns them into one line on stderr and exit status 2."""


class UserError(ValueError):
    """Bad input from the user: a file, a flag or a value the user can correct."""
