"""The photoreg exception family.

Every error names the file or image involved, what was wrong, and what to try. The CLI prints
the message without a traceback (``--debug`` shows one) and exits with status 2 on bad input.
"""

from __future__ import annotations


class PhotoregError(Exception):
    """Base class of every error photoreg raises on purpose."""

    exit_code = 1


class InputError(PhotoregError, ValueError):
    """A file, field or argument is missing, unreadable or malformed."""

    exit_code = 2

    def __init__(self, message: str, *, path=None, field: str | None = None):
        self.path = None if path is None else str(path)
        self.field = field
        self.message = message
        prefix = ""
        if self.path is not None:
            prefix = f"{self.path}: "
        if field is not None:
            prefix += f"[{field}] "
        super().__init__(prefix + message)


class UnknownFormatError(InputError):
    """A file is of no format the reader asked recognises (``info`` then says it is no scan, camera or mesh)."""


class ConfigError(InputError):
    """A configuration file or value is invalid."""


class RegistrationError(PhotoregError):
    """A photo could not be oriented; the message says what was found and what to try."""

    exit_code = 3


class ReconstructionError(PhotoregError):
    """Structure from motion or meshing failed."""

    exit_code = 3
