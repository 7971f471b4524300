"""The one error type for bad user input.

Everything a user can get wrong (an unknown task, a negative budget, a checkpoint made for another
task, ...) raises :class:`CmbaError` with a one-line message that says what was received and what
was expected. The CLI prints that line and exits with status 2.
"""

from __future__ import annotations


class CmbaError(ValueError):
    """Invalid input given to cmba-opt; the message is one line and says how to fix it."""
