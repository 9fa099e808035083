"""The one exception type the CLI turns into ``Error: ...`` on stderr and exit code 2."""


class UserError(Exception):
    """Bad input or a bad file: a one-line message that says what to do next."""
