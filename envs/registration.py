"""Registration of StopNetCrowd-v0 with gymnasium (safe to call any number of times)."""

from __future__ import annotations

import gymnasium

ENV_ID = "StopNetCrowd-v0"


def register_envs() -> None:
    """Register ``StopNetCrowd-v0`` unless it is registered already."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point="envs.crowd_env:StopNetCrowdEnv")
