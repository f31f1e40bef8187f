"""Imported first by the benchmark commands, before torch loads OpenMP: idle OpenMP threads sleep, not spin.

On a shared, oversubscribed machine spinning makes every parallel op wait a scheduler quantum for its
partner thread. Set OMP_WAIT_POLICY yourself to override.
"""

from __future__ import annotations

import os

OMP_WAIT_POLICY = os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # what OpenMP will read when it loads
