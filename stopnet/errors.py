"""The project's error types: every user-facing failure raises one of these.

All derive from :class:`StopNetError` (itself a ``ValueError``), so a caller can catch the whole
family at once. Each message names the input (a field, a file, a kwarg) and what is wrong with it.
"""

from __future__ import annotations


class StopNetError(ValueError):
    """Base class of every error this project raises on bad input."""


class SceneError(StopNetError):
    """A Scene (or a batch of them) breaks its contract: shape, dtype, NaN, ids, ego."""


class DataFormatError(StopNetError):
    """A data file is corrupt, truncated or not of the expected format. The message names the file."""


class ConfigError(StopNetError):
    """A config value is out of range, or a checkpoint's config does not match the requested one."""


class CheckpointError(StopNetError):
    """A checkpoint file is truncated, foreign or was written by another config."""


class PredictionError(StopNetError):
    """A predictor returned NaN, values out of range or arrays of the wrong shape."""
