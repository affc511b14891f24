"""The one error type a user can cause: the CLI prints its message on one line and exits with 2."""


class BadInput(Exception):
    """Bad input from the user (a file, an option, a URI, a model, a log).

    The message names the problem in one line; it is shown as is.
    """

    exit_code = 2
