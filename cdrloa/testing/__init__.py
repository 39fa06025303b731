"""Test support for users of cdrloa: the pytest plugin (``pytest_plugin``)."""
