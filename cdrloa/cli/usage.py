"""The command line's own bad-input error: an option value no lower layer checks (exit 2)."""

from __future__ import annotations


class UsageError(ValueError):
    """An option or argument the command cannot use; the message names it."""
