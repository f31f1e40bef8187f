"""Prediction (what any predictor returns for one Scene) and the Predictor interface + registry.

Dimension letters: C occupancy classes, T future steps, H_occ x W_occ occupancy cells, A agents
(the Scene's agents, same order), K modes.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from stopnet.errors import PredictionError, SceneError, StopNetError
from stopnet.scene import Scene

# The keys of ``Prediction.timing`` and of a network's ``forward(batch, timing)`` [s], one set for every
# predictor. A network's stages carry the reference model's part names, whichever path computed them.
ENCODER = "encoder"  # points (or the raster image) and the pillar encoder
BACKBONE = "backbone"  # ResNet backbone and the current occupancy
OCCUPANCY_HEAD = "occupancy_head"
TRAJECTORY_HEAD = "trajectory_head"  # agent patches, MultiPath head, decoding to the scene frame
NETWORK_STAGES = (ENCODER, BACKBONE, OCCUPANCY_HEAD, TRAJECTORY_HEAD)
TRAJECTORIES = "trajectories"  # rule-based predictors (constant velocity, oracle): their two stages
OCCUPANCY = "occupancy"
RENDER = "render"  # trajectory modes rendered into occupancy grids
POSTPROCESS = "postprocess"  # network output -> Prediction arrays
TOTAL = "total"


class StageClock:
    """Records into ``timing`` the wall time [s] since the previous call, under a stage name (no-op without a dict).

    On a CUDA device it synchronises first, so a stage's time includes its kernels.
    """

    def __init__(self, timing: dict[str, float] | None, cuda: bool = False) -> None:
        self.timing, self.cuda = timing, cuda
        self.last = time.perf_counter()

    def __call__(self, stage: str) -> None:
        if self.timing is None:
            return
        if self.cuda:
            import torch

            torch.cuda.synchronize()
        now = time.perf_counter()
        self.timing[stage] = self.timing.get(stage, 0.0) + now - self.last
        self.last = now


@dataclass(frozen=True, eq=False)
class Prediction:
    """A predictor's output for one scene, in that scene's frame.

    Attributes:
        occupancy: float32 [C, T, H_occ, W_occ] in [0, 1], or None for trajectory-only models
            (``stopnet.occupancy.trajectories_to_occupancy`` renders one from the trajectories).
        trajectories: float32 [A, K, T, 2] x, y [m], or None for occupancy-only models.
        probabilities: float32 [A, K], each row sums to 1 (None with trajectories).
        stddevs: float32 [A, K, T, 2] waypoint standard deviations [m] (None with trajectories).
        timing: wall time per stage [s], keys from this module (``ENCODER`` ... ``TOTAL``), e.g.
            {"encoder": 0.01, "backbone": 0.02, "trajectory_head": 0.004, "total": 0.035}.
    """

    occupancy: np.ndarray | None
    trajectories: np.ndarray | None
    probabilities: np.ndarray | None
    stddevs: np.ndarray | None
    timing: dict[str, float] = field(default_factory=dict)

    @property
    def num_modes(self) -> int:
        return 0 if self.trajectories is None else int(self.trajectories.shape[1])

    def validate(
        self, scene: Scene, occupancy_shape: tuple[int, int, int, int] | None = None, name: str = "predictor"
    ) -> Prediction:
        """Check shapes, ranges and finiteness against ``scene``; raise PredictionError naming ``name``."""
        who = f"{name} on scene {scene.meta.scene_id!r}"
        if self.occupancy is None and self.trajectories is None:
            raise PredictionError(f"{who}: returned neither occupancy nor trajectories")
        if self.occupancy is not None:
            occ = self.occupancy
            if not isinstance(occ, np.ndarray) or occ.ndim != 4:
                raise PredictionError(
                    f"{who}: occupancy must be a [C, T, H, W] array, got {getattr(occ, 'shape', type(occ))}"
                )
            if occupancy_shape is not None and occ.shape != tuple(occupancy_shape):
                raise PredictionError(f"{who}: occupancy has shape {occ.shape}, expected {tuple(occupancy_shape)}")
            if occ.shape[1] != scene.future_steps:
                raise PredictionError(f"{who}: occupancy has {occ.shape[1]} steps, the scene has {scene.future_steps}")
            if not np.isfinite(occ).all():
                raise PredictionError(f"{who}: occupancy contains NaN or inf")
            if occ.size and (occ.min() < 0 or occ.max() > 1):
                raise PredictionError(f"{who}: occupancy outside [0, 1] (min {occ.min():.3g}, max {occ.max():.3g})")
        if self.trajectories is not None:
            tr, pr, sd = self.trajectories, self.probabilities, self.stddevs
            A, T = scene.num_agents, scene.future_steps
            if tr.ndim != 4 or tr.shape[0] != A or tr.shape[2] != T or tr.shape[3] != 2:
                raise PredictionError(f"{who}: trajectories have shape {tr.shape}, expected [{A}, K, {T}, 2]")
            K = tr.shape[1]
            if pr is None or pr.shape != (A, K):
                raise PredictionError(
                    f"{who}: probabilities have shape {getattr(pr, 'shape', None)}, expected [{A}, {K}]"
                )
            if sd is None or sd.shape != tr.shape:
                raise PredictionError(f"{who}: stddevs have shape {getattr(sd, 'shape', None)}, expected {tr.shape}")
            for label, arr in (("trajectories", tr), ("probabilities", pr), ("stddevs", sd)):
                if not np.isfinite(arr).all():
                    raise PredictionError(f"{who}: {label} contain NaN or inf")
            if A and not np.allclose(pr.sum(-1), 1.0, atol=1e-3):
                raise PredictionError(f"{who}: probabilities do not sum to 1 per agent")
        return self


@runtime_checkable
class Predictor(Protocol):
    """Anything that turns a Scene (scene frame) into a Prediction.

        ``data_config`` says which grid, history and future the predictor works on. A predictor that
        reads the ground-truth future (the oracle) says so with a class attribute ``needs_future = True``;
        its callers hand it scenes whose ``agent_future`` holds the truth (``needs_future``). One with
    one-off costs offers ``warm_up(scene)``, which timing callers run first (``warm_up``). One that
    predicts many scenes at once faster than one by one offers ``predict_batch(scenes)``
    (``predict_batch`` below calls it, or loops over ``predict``).
    """

    name: str

    def predict(self, scene: Scene) -> Prediction: ...


def check_input_scene(scene: Scene, who: str) -> None:
    """The predictor boundary: ``scene`` must be a Scene in the scene frame that passes ``Scene.validate``.

    Every built-in predictor's ``predict`` starts with it; a SceneError names ``who``, the scene and
    the field (``constant_velocity: scene 'x' (sim): field agent_history has non-positive
    length/width at agent 3, step 10``). Cheap enough to run on every closed-loop step (~0.07 ms
    at 200 agents).
    """
    if not isinstance(scene, Scene):
        raise SceneError(f"{who}: predict takes a stopnet.scene.Scene, got {type(scene).__name__}")
    if scene.meta.frame != "scene":
        raise SceneError(
            f"{who}: scene {scene.meta.scene_id!r} is in the {scene.meta.frame!r} frame; "
            "map it with stopnet.scene.to_scene_frame first"
        )
    try:
        scene.validate()
    except SceneError as e:
        raise SceneError(f"{who}: {e}") from None


def needs_future(predictor: object) -> bool:
    """Whether ``predictor`` reads the scene's ground-truth future (``needs_future = True`` on its class)."""
    return bool(getattr(predictor, "needs_future", False))


def warm_up(predictor: object, scene: Scene) -> None:
    """Let ``predictor`` pay its one-off costs on ``scene`` before anything times it, where it has a
    ``warm_up(scene)`` method (the StopNet predictor: kernel compilation and the fast path's speed
    check; it returns at once when already warm)."""
    method = getattr(predictor, "warm_up", None)
    if method is not None:
        method(scene)


def predict_batch(predictor: Predictor, scenes: list[Scene]) -> list[Prediction]:
    """``[predictor.predict(s) for s in scenes]``, through ``predictor.predict_batch(scenes)`` where it has one
    (the StopNet predictor: one collate and one network forward of batch size B = len(scenes))."""
    method = getattr(predictor, "predict_batch", None)
    if method is not None:
        return list(method(scenes))
    return [predictor.predict(s) for s in scenes]


PREDICTORS: dict[str, Callable[..., Predictor]] = {}


def register_predictor(name: str) -> Callable[[Callable[..., Predictor]], Callable[..., Predictor]]:
    """Decorator adding a predictor factory under ``name``; a duplicate name is an error."""

    def deco(factory: Callable[..., Predictor]) -> Callable[..., Predictor]:
        if name in PREDICTORS and PREDICTORS[name] is not factory:
            raise StopNetError(f"a predictor named {name!r} is already registered")
        PREDICTORS[name] = factory
        return factory

    return deco


def make_predictor(name: str, **kwargs) -> Predictor:
    """Build a registered predictor by name (importing the built-in ones first)."""
    import stopnet.predictors  # noqa: F401  (registers the built-in predictors)

    if name not in PREDICTORS:
        raise StopNetError(f"unknown predictor {name!r}; choose one of {sorted(PREDICTORS)}")
    return PREDICTORS[name](**kwargs)
