"""Error types shared by the whole package.

Every error that a user can cause derives from :class:`PerlocError`; the CLI
turns it into one line on stderr and exit code 2 instead of a traceback.
"""


class PerlocError(Exception):
    """Bad input or an unusable file: reported to the user in one line."""

    exit_code = 2
