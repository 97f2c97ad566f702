"""Errors a user can act on. The CLI prints them without a traceback and exits non-zero."""


class UserError(Exception):
    """A problem with the user's input (config, data, arguments): the message says what to do."""


class ConfigError(UserError):
    """An invalid config file or override."""


class BadFrameError(UserError):
    """A missing or unreadable frame file. The message names the file."""
