"""Errors a user can act on. The CLI prints them without a traceback and exits non-zero."""


class UserError(Exception):
    """A problem with the user's input (config, data, arguments): the message says what to do."""


class ConfigError(UserError):
    """An invalid config file or override."""


class JobFailedError(UserError):
    """A job raised (the user's strategy or model, or bad data): the message is one line, and
    ``trace`` the job's traceback, which ``-v`` shows."""

    def __init__(self, message: str, trace: str = ""):
        super().__init__(message)
        self.trace = trace


class BadFrameError(UserError):
    """A missing or unreadable frame file. The message names the file."""


class DiskFullError(UserError):
    """No space left (or over quota) where ``path`` was being written; nothing half-written is
    kept, so the same command resumes once there is space."""

    def __init__(self, path):
        super().__init__(path)  # the only argument: what a pickle (a worker's error) keeps
        self.path = path

    def __str__(self) -> str:
        return (f"{self.path}: the disk is full (no space left or over quota). Free space "
                "there (or point runs_dir / results_dir / data.cache_dir / --tracking-uri "
                "elsewhere), then rerun the same command: it resumes where it stopped")
