"""The errors the command line turns into a one-line message and exit code 1."""


class GencorresError(Exception):
    """A failed run with a reason a user can act on (no traceback unless --debug)."""


class ShapeError(GencorresError):
    """A shape file that cannot be used, with the file and the reason."""

    def __init__(self, path, reason: str):
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")
