"""Errors in what the user asked for, shared by every stage and the command line."""


class UserError(Exception):
    """An error in what the user asked for; printed without a traceback."""
