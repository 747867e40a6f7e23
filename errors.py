"""The one error type users see: a message that names the object or file and the fix."""


class SsnrbError(Exception):
    """A problem with the user's input or environment, reported without a traceback."""
