"""The world: StopNetCrowd-v0 (a highway-env ego in a vectorised urban crowd), log replay, simulated data.

Importing the package registers ``StopNetCrowd-v0``; ``gymnasium.make("envs:StopNetCrowd-v0")``
imports it on demand.
"""

from envs.registration import ENV_ID, register_envs

register_envs()

__all__ = ["ENV_ID", "register_envs"]
