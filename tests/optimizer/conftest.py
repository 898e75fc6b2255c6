"""Make ``import optimizer`` mean the package, not this folder.

pytest puts ``tests/`` on ``sys.path`` (for ``tests/conftest.py``); when the repository root is not on it
as well (``.venv/bin/pytest`` rather than ``python -m pytest``), ``tests/optimizer`` would be imported as
an empty namespace package named ``optimizer``, ahead of the editable install's finder.
"""

import sys
from pathlib import Path

_ROOT = str(Path(__file__).resolve().parents[2])
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)
_cached = sys.modules.get("optimizer")
if _cached is not None and getattr(_cached, "__file__", None) is None:
    del sys.modules["optimizer"]  # a namespace-package stand-in imported before this file ran
