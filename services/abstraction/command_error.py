"""The error a `gspl abstraction` command refuses its options or inputs with."""


class CommandError(Exception):
    """A command's options or inputs refused, with the message to show."""
