"""Build hook: a wheel carries the top-level ``pipelines/`` and ``schemas/`` folders inside the package, as
``flowkit/_data/`` (read by :func:`flowkit.resources.data_dir`); everything else is in pyproject.toml."""

import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent
DATA_FOLDERS = ("pipelines", "schemas")  # as flowkit.resources.DATA_FOLDERS


class BuildPyWithData(build_py):
    """``build_py`` that also copies the data folders into ``<build_lib>/flowkit/_data/``."""

    def run(self):
        super().run()
        for name in DATA_FOLDERS:
            src = ROOT / name
            if src.is_dir():
                dst = Path(self.build_lib) / "flowkit" / "_data" / name
                shutil.rmtree(dst, ignore_errors=True)
                shutil.copytree(src, dst, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))


setup(cmdclass={"build_py": BuildPyWithData})
