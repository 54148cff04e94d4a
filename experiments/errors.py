"""User-facing errors: the command line prints them on one line and exits with status 2."""


class UserError(ValueError):
    """Bad input from the user (a file, an option, a pose). The message names the problem."""
