"""Helpers every stage may use: atomic file writes, argument checks, statistics, resources.

Each module imports only the standard library and numpy (``atomic`` and ``resources`` not even
numpy), so nothing here makes an import heavy."""
