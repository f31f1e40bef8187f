"""Where the shared real data lives: ``$STOPNET_SHARED_DATA``, else ``<repo>/../shared/data``."""

from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]


def shared_data_dir() -> Path:
    """The folder holding eth_ucy/, womd_sample/, av2_sample/ (it may not exist on every machine)."""
    env = os.environ.get("STOPNET_SHARED_DATA")
    return Path(env) if env else REPO_ROOT.parent / "shared" / "data"
