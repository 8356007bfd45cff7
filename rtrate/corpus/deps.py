"""The corpus extra's third-party modules, imported only when a corpus command runs.

dask[distributed] and pyarrow are in the ``corpus`` extra, not in rtrate's dependencies:
the daemon on a gateway never needs them, so nothing outside rtrate.corpus imports them
and rtrate.corpus imports them only through these functions.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from rtrate.errors import RtrateError

_HINT = "install the corpus extra: pip install 'rtrate[corpus]' (dask[distributed], pyarrow)"


def require(name: str) -> ModuleType:
    """Import ``name`` (e.g. ``distributed``, ``pyarrow.parquet``); RtrateError if missing."""
    try:
        return importlib.import_module(name)
    except ImportError as err:
        raise RtrateError(f"rtrate corpus needs {name.split('.')[0]}, which is not installed "
                          f"({err}); {_HINT}") from err
