"""Error types shared by the whole package.

Every error that a user can cause derives from :class:`PerlocError`; the CLI
turns it into one line on stderr and exit code 2 instead of a traceback.
"""


class PerlocError(Exception):
    """Bad input or an unusable file: reported to the user in one line."""

    exit_code = 2


class ConfigError(PerlocError):
    """A parameter out of range. It names the field (``C1``, ``negatives.count``) so that the
    command line can name its flag instead."""

    def __init__(self, field: str, value: object, reason: str) -> None:
        self.field, self.value, self.reason = field, value, reason
        super().__init__(f"{field} = {value!r}: {reason}")
