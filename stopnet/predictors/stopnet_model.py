"""The StopNet predictor: a trained checkpoint behind the Predictor interface.

    make_predictor("stopnet", model="crowd" | "eth_ucy" | PATH, device="cpu", fast=True)

``model`` names a bundled checkpoint in ``stopnet/models/`` or a ``.safetensors`` path (or a run
directory holding ``model.safetensors``). ``predict(scene)`` runs the network (by default its
``stopnet.fast`` copy, dtype chosen from this CPU; ``fast=False``: the reference model; ``path`` says
which) through ``forward(batch, timing)``; ``predict_batch(scenes)`` runs B scenes as one batch of
size B (one collate, one forward) and splits the outputs back per scene. Either turns its
output into a Prediction: occupancy probabilities (sigmoid), the top-K modes sorted by probability
(renormalised), waypoint standard deviations exp(log_std), and wall times under the
``stopnet.prediction`` keys (the network's stages, RENDER, POSTPROCESS, TOTAL). Trajectory-only
models (M_T) render their occupancy (RENDER) with ``stopnet.occupancy.trajectories_to_occupancy``;
occupancy-only models (M_O) return no trajectories.

``trajectory_classes`` (M_TO models) names occupancy classes, or agent types, whose agents get the
model's own trajectory modes rendered into their class's grid (the cell-wise max of both heads), for
what the occupancy head has learnt poorly (e.g. pedestrians or cyclists of the bundled ``crowd``
model, docs/closed_loop.md); timed as RENDER.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from stopnet.batch import collate_scenes
from stopnet.checkpoint import Checkpoint, load_model
from stopnet.config import DataConfig
from stopnet.errors import CheckpointError, SceneError
from stopnet.model.stopnet import StopNet
from stopnet.occupancy import output_occupancy_class, trajectories_to_occupancy
from stopnet.prediction import (
    POSTPROCESS,
    RENDER,
    TOTAL,
    Prediction,
    StageClock,
    check_input_scene,
    register_predictor,
)
from stopnet.scene import Scene
from stopnet.types import AGENT_TYPE_NAMES

MODELS_DIR = Path(__file__).resolve().parent.parent / "models"
RETRAIN = {
    "crowd": "python -m envs.generate --agents 50:400 --scenes 800 --seed 1 --out runs/crowd-data && "
    "python -m stopnet.train --preset crowd --variant TO --data sim:runs/crowd-data --out runs/crowd "
    "--steps 8000 --lr 1e-3 --threads 1 --export crowd",
    "eth_ucy": "python -m stopnet.train --preset eth_ucy --variant TO --data eth_ucy:../shared/data/eth_ucy:zara1 "
    "--augment-rotation --eval-k 20 --out runs/eth_ucy --steps 1200 --lr 1e-3 --threads 1 --export eth_ucy",
}


def resolve_model_path(model: str | Path) -> Path:
    """A bundled model name or a checkpoint/run-directory path -> the ``.safetensors`` file."""
    p = Path(model)
    if p.is_dir():
        p = p / "model.safetensors"
    if p.suffix in (".safetensors", ".json"):
        if not p.with_suffix(".safetensors").is_file():
            raise CheckpointError(f"checkpoint {p} does not exist")
        return p.with_suffix(".safetensors")
    bundled = MODELS_DIR / f"{model}.safetensors"
    if not bundled.is_file():
        how = RETRAIN.get(str(model), "python -m stopnet.train ... --export NAME")
        raise CheckpointError(
            f"bundled StopNet model {str(model)!r} not found at {bundled} (available: "
            f"{sorted(q.stem for q in MODELS_DIR.glob('*.safetensors'))}); retrain it with: {how}"
        )
    return bundled


class StopNetPredictor:
    """Runs a loaded StopNet-family model on one scene at a time."""

    name = "stopnet"

    def __init__(
        self,
        model: torch.nn.Module,
        checkpoint: Checkpoint,
        device: str | torch.device = "cpu",
        k: int | None = None,
        convolve_stddev: bool = False,
        fast: bool = True,
        trajectory_classes: tuple[str, ...] = (),
    ) -> None:
        self.checkpoint = checkpoint
        self.cfg = checkpoint.config
        names = self.cfg.data.occupancy_class_names
        class_of = self.cfg.data.occupancy_class_of()  # AgentType id -> class index
        in_a_class = {AGENT_TYPE_NAMES[t]: t for t in class_of}
        unknown = sorted(set(trajectory_classes) - set(names) - set(in_a_class))
        if unknown:
            raise CheckpointError(
                f"trajectory_classes {unknown} are neither occupancy classes ({list(names)}) nor agent types "
                f"in one ({sorted(in_a_class)}) of this model"
            )
        # A class name selects every agent type in it; an agent type name selects that type.
        chosen = {t for n in trajectory_classes if n in names for t, c in class_of.items() if c == names.index(n)}
        chosen |= {in_a_class[n] for n in trajectory_classes if n not in names}
        self.trajectory_type_ids = np.array(sorted(chosen), np.int64)
        self.device = torch.device(device)
        self.k = k
        self.convolve_stddev = convolve_stddev
        self.model = model
        self._warm = False
        self.network: torch.nn.Module = model
        if fast and isinstance(model, StopNet):  # the fast path covers StopNet and the raster model
            from stopnet.fast import optimize_for_inference

            self.network = optimize_for_inference(model)

    @property
    def path(self) -> str:
        """Which network computes the predictions: "fast-bf16" / "fast-fp32" (``stopnet.fast``), or
        "reference" (the model as trained; also where the fast path's speed check fell back)."""
        return getattr(self.network, "path", "reference")

    @property
    def data_config(self) -> DataConfig:
        return self.cfg.data

    def _check(self, scene: Scene) -> None:
        d = self.cfg.data
        check_input_scene(scene, self.name)
        if scene.history_steps != d.history_steps or scene.future_steps != d.future_steps:
            raise SceneError(
                f"scene {scene.meta.scene_id!r} has H={scene.history_steps}, T={scene.future_steps}; "
                f"this StopNet model needs H={d.history_steps}, T={d.future_steps}"
            )

    def warm_up(self, scene: Scene) -> None:
        """Run ``predict`` on ``scene`` until the network is warm: the first call's one-off costs (kernel
        compilation, caches) and the fast path's speed check (``InferenceStopNet``) happen here, not in a
        timed loop. Calls after the first warm-up return at once."""
        if self._warm:
            return
        for _ in range(1 + getattr(self.network, "SPEED_CHECK_CALLS", 1)):
            self.predict(scene)
        self._warm = True

    def predict(self, scene: Scene) -> Prediction:
        """One scene -> its Prediction (``predict_batch`` of one scene)."""
        return self.predict_batch([scene])[0]

    @torch.inference_mode()
    def predict_batch(self, scenes: list[Scene]) -> list[Prediction]:
        """B scenes -> B Predictions from one collate and one forward of the network with batch size B.

        Scene b's prediction equals ``predict(scenes[b])`` within the fast path's stated tolerances
        (``stopnet.fast``; padding to the largest scene changes no output, ``stopnet.batch``). Each
        Prediction's ``timing`` is its share of the batch: every stage's wall time divided by B.
        """
        if not scenes:
            return []
        for scene in scenes:
            self._check(scene)
        t_start = time.perf_counter()
        timing: dict[str, float] = {}
        batch = collate_scenes(list(scenes)).to(self.device)
        out = self.network(batch, timing=timing)
        clock = StageClock(timing, cuda=self.device.type == "cuda")  # after the network's stages
        traj = prob = std = None
        if out.trajectories is not None:
            p = torch.softmax(out.anchor_logits.float(), -1)  # [B, A, K]
            k = p.shape[-1] if self.k is None else min(self.k, p.shape[-1])
            prob_k, order = p.topk(k, dim=-1)  # sorted, most likely first
            idx = order[..., None, None].expand(-1, -1, -1, *out.trajectories.shape[-2:])
            traj = torch.gather(out.trajectories.float(), 2, idx).cpu().numpy()  # [B, A, k, T, 2]
            std = torch.gather(out.log_std.float(), 2, idx).exp().cpu().numpy()
            prob = (prob_k / prob_k.sum(-1, keepdim=True).clamp(min=1e-12)).cpu().numpy()  # [B, A, k]
        occ_all = None
        if out.occupancy_logits is not None:
            logits = out.occupancy_logits.float().cpu()  # a strided view (ModelOutput)
            occ_all = torch.sigmoid(logits, out=torch.empty(logits.shape)).numpy()  # [B, C, T, H, W], C-contiguous
        clock(POSTPROCESS)
        results = []
        for b, scene in enumerate(scenes):
            A = scene.num_agents
            tr, pr, sd = (None, None, None) if traj is None else (traj[b, :A], prob[b, :A], std[b, :A])
            if occ_all is not None:
                occ = occ_all[b]
                if tr is not None and self.trajectory_type_ids.size:
                    occ = self._render_classes(scene, occ, tr, pr, sd)
            else:
                occ = trajectories_to_occupancy(
                    scene, tr, pr, self.cfg.data, stddevs=sd if self.convolve_stddev else None
                )
            results.append(
                Prediction(
                    occupancy=occ.astype(np.float32, copy=False),
                    trajectories=None if tr is None else tr.astype(np.float32, copy=False),
                    probabilities=None if pr is None else pr.astype(np.float32, copy=False),
                    stddevs=None if sd is None else sd.astype(np.float32, copy=False),
                    timing={},
                )
            )
        rendered = occ_all is None or (traj is not None and self.trajectory_type_ids.size > 0)
        clock(RENDER if rendered else POSTPROCESS)
        timing[TOTAL] = time.perf_counter() - t_start
        for prediction in results:
            prediction.timing.update({key: v / len(scenes) for key, v in timing.items()})
        return results

    def _render_classes(
        self, scene: Scene, occ: np.ndarray, traj: np.ndarray, prob: np.ndarray, std: np.ndarray
    ) -> np.ndarray:
        """occ [C, T, H, W] with the grids of the ``trajectory_classes`` agents maxed with their rendered modes [A, K, T, 2]."""
        d = self.cfg.data
        cls = output_occupancy_class(scene, d)  # -1 for the ego and types in no class
        rows = np.isin(scene.agent_type, self.trajectory_type_ids) & (cls >= 0) & scene.current_valid
        if not rows.any():
            return occ
        drawn = trajectories_to_occupancy(
            scene.select_agents(rows), traj[rows], prob[rows], d, stddevs=std[rows] if self.convolve_stddev else None
        )
        c = np.unique(cls[rows])
        occ[c] = np.maximum(occ[c], drawn[c])
        return occ


@register_predictor("stopnet")
def make_stopnet_predictor(
    model: str | Path = "crowd",
    device: str = "cpu",
    k: int | None = None,
    convolve_stddev: bool = False,
    fast: bool = True,
    data_config: DataConfig | None = None,
    trajectory_classes: tuple[str, ...] = (),
) -> StopNetPredictor:
    """Load a StopNet checkpoint as a Predictor.

    Args:
        model: "crowd", "eth_ucy" (bundled) or a checkpoint path / run directory.
        device: torch device.
        k: keep the k most likely modes (default: all K anchors).
        convolve_stddev: M_T models: convolve the rendered boxes with the waypoint Gaussians (paper Fig. 7).
        fast: run ``stopnet.fast.optimize_for_inference(model)`` (StopNet and raster models; dtype from this
            CPU, numba kernels, falls back to the reference where that is faster; False: the reference).
        data_config: if given, must equal the checkpoint's data config (else CheckpointError).
        trajectory_classes: occupancy class or agent type names also rendered from the trajectory head
            (module docstring).
    """
    path = resolve_model_path(model)
    net, ckpt = load_model(path, device=device)
    if data_config is not None and data_config != ckpt.config.data:
        raise CheckpointError(f"{path}: trained for data config {ckpt.config.data}, the caller needs {data_config}")
    return StopNetPredictor(
        net,
        ckpt,
        device=device,
        k=k,
        convolve_stddev=convolve_stddev,
        fast=fast,
        trajectory_classes=tuple(trajectory_classes),
    )
