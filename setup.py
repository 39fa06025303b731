"""Build hook: the wheel gets the checkout's non-Python folders as package data.

Everything else about the package is in pyproject.toml. The folders stay where they are in the
repository (fmu_build/, export/runtime/, modelica/); building copies each into the package as
``cdrloa/_data/<name>`` (the table is ``cdrloa.util.resources.RESOURCES``), where
``cdrloa.util.resources.resource_dir`` finds them when cdrloa runs without a checkout. An editable
install runs from the checkout and so copies nothing. MANIFEST.in puts the same folders into an
sdist, so a wheel built from the sdist has them too.
"""

from __future__ import annotations

import importlib.util
import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

HERE = Path(__file__).resolve().parent
# compiled or cached leftovers are never package data
IGNORE = shutil.ignore_patterns("__pycache__", "*.pyc", "*.o", "*.so", "*.dylib", "*.dll", ".*")


def _resources():
    """cdrloa/util/resources.py loaded by path: importing the package needs its dependencies."""
    path = HERE / "cdrloa" / "util" / "resources.py"
    spec = importlib.util.spec_from_file_location("_cdrloa_resources", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class BuildPyWithData(build_py):
    def run(self) -> None:
        super().run()
        if getattr(self, "editable_mode", False):
            return  # runs from the checkout, which has the folders themselves
        self._data_files_written = []
        target = Path(self.build_lib) / "cdrloa" / "_data"
        for name, folder in _resources().RESOURCES.items():
            source = HERE / folder
            if not source.is_dir():
                raise FileNotFoundError(f"{source} is missing: the wheel must ship it")
            shutil.rmtree(target / name, ignore_errors=True)
            shutil.copytree(source, target / name, ignore=IGNORE)
            self._data_files_written += [str(p) for p in (target / name).rglob("*") if p.is_file()]

    def get_outputs(self, include_bytecode: bool = True) -> list[str]:
        return [*super().get_outputs(include_bytecode), *getattr(self, "_data_files_written", [])]


setup(cmdclass={"build_py": BuildPyWithData})
