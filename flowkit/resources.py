"""Where flowkit's data files are: the pipeline presets (``pipelines/``) and the JSON schemas (``schemas/``).

The repository's top-level ``pipelines/`` and ``schemas/`` folders are the source of truth. A source checkout or
an editable install reads them in place; a built wheel carries a copy inside the package, ``flowkit/_data/``
(``setup.py``'s ``build_py`` copies them there), read through :mod:`importlib.resources`.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

#: The data folders a wheel carries under ``flowkit/_data/``.
DATA_FOLDERS = ("pipelines", "schemas")


def data_dir(name: str) -> Path:
    """The folder ``name`` (one of :data:`DATA_FOLDERS`): the checkout's top-level one when flowkit runs from a
    source tree, else the installed package's ``flowkit/_data/<name>``."""
    if name not in DATA_FOLDERS:
        raise ValueError(f"data_dir: unknown data folder {name!r}; one of {DATA_FOLDERS}")
    checkout = Path(__file__).resolve().parents[1]
    if (checkout / "pyproject.toml").is_file() and (checkout / name).is_dir():
        return checkout / name
    return Path(str(files("flowkit") / "_data" / name))
