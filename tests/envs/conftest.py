"""Make ``import envs`` find the project package, not this test folder.

pytest puts ``tests/`` on sys.path (for the root conftest), where ``tests/envs`` would be picked up
as a namespace package named ``envs`` before the installed project package; putting the repo root
first fixes that (``pythonpath = ["."]`` in pyproject's pytest options would do it for all folders).
"""

from __future__ import annotations

import sys
from pathlib import Path

_REPO = str(Path(__file__).resolve().parents[2])
if _REPO not in sys.path:
    sys.path.insert(0, _REPO)
if "envs" in sys.modules and getattr(sys.modules["envs"], "__file__", None) is None:
    del sys.modules["envs"]  # the namespace-package impostor
