"""The one exception type for user mistakes: the command line prints it as one line."""


class VatError(Exception):
    """A problem with the user's input (file, frame or field named in the message)."""

    def __init__(self, where: str, message: str):
        self.where = str(where)
        self.message = message
        super().__init__(f"{self.where}: {message}")

    def __reduce__(self):  # picklable, so it crosses from a worker process intact
        return (type(self), (self.where, self.message))
