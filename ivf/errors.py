"""User-facing errors: raised for bad input; the CLI and the app show the message without a traceback."""


class UserError(ValueError):
    """Bad input from a user (file, image, option). The message says what is wrong and what to do."""
