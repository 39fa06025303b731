"""Old path of the pytest plugin's helpers; the plugin is ``cdrloa.testing.pytest_plugin``."""

from .testing.pytest_plugin import ClosedLoop, assert_success, format_outcome  # noqa: F401
