"""User-facing errors: the CLI prints these without a traceback."""

from __future__ import annotations


class MvgnerfError(Exception):
    """A problem with the user's input or workspace that the user can fix.

    ``hint`` says how to fix it; the CLI prints it under the message.
    """

    def __init__(self, message: str, hint: str | None = None) -> None:
        super().__init__(message)
        self.hint = hint

