"""Function-preserving growth of a trained StopNet (Net2Net-style): a bigger config that starts as the
same function, so ``stopnet.train --init-from`` can fine-tune a bundled model into it.

Three growths, alone or together:

* **the history embedding** (``ModelConfig.agent_history_in_head`` off -> on): the patch encoder's FC
  gains zero columns for the embedding (the last part of its input); the embedding's own weights
  keep the new model's initialisation.
* **deeper backbone** (``backbone_channels`` / ``_blocks`` / ``_strides`` extended by more stages):
  the new stages keep the new model's initialisation and the BatchNorm scale and shift of their
  lateral projections start at zero, so the light FPN adds exactly zero until training moves them.
  Each stride-2 stage roughly doubles the receptive field, which the occupancy head needs for
  vehicles that move farther than the old one reached (docs/training.md).
* **the occupancy head reading the modes** (``ModelConfig.occupancy_reads_modes`` off -> on): the
  head's first conv gains zero input columns for the modes' density (the last part of its input).
"""

from __future__ import annotations

import torch
from torch import nn

from stopnet.model.config import ModelConfig

_STAGE_FIELDS = ("backbone_channels", "backbone_blocks", "backbone_strides")
_HISTORY_FC = "patch_encoder.fc.0.weight"
_OCCUPANCY_CONV = "occupancy_head.shared.0.weight"


def _stages_added(stored: ModelConfig, cfg: ModelConfig) -> int:
    """How many backbone stages ``cfg`` appends to ``stored``'s (0 if none; -1 if it is not an append)."""
    old, new = (tuple(getattr(c, f) for f in _STAGE_FIELDS) for c in (stored, cfg))
    n_old, n_new = len(old[0]), len(new[0])
    if n_new < n_old or any(o != n[:n_old] for o, n in zip(old, new)):
        return -1
    return n_new - n_old


def grows_into(stored: ModelConfig, cfg: ModelConfig) -> bool:
    """``cfg`` is ``stored`` grown by the history embedding, appended backbone stages and/or the occupancy
    head reading the modes (and no other change), so ``grow_state`` can start ``cfg`` from ``stored``'s
    weights as the same function."""
    added = _stages_added(stored, cfg)
    history = not stored.agent_history_in_head and cfg.agent_history_in_head
    modes = not stored.occupancy_reads_modes and cfg.occupancy_reads_modes
    if added < 0 or (added == 0 and not history and not modes):
        return False
    same = stored.replace(
        agent_history_in_head=cfg.agent_history_in_head,
        occupancy_reads_modes=cfg.occupancy_reads_modes,
        **{f: getattr(cfg, f) for f in _STAGE_FIELDS},
    )
    return same == cfg


def grow_state(state: dict[str, torch.Tensor], stored: ModelConfig, model: nn.Module) -> dict[str, torch.Tensor]:
    """Weights of a ``stored``-config StopNet -> a state dict for ``model``, a StopNet whose config grows
    from ``stored`` (``grows_into``), that computes the same function until training moves the new weights."""
    cfg: ModelConfig = model.cfg
    if not grows_into(stored, cfg):
        raise ValueError("grow_state: the model's config is not a growth of the stored one (grows_into)")
    target = model.state_dict()
    out = {k: v.clone() for k, v in target.items()}  # new weights keep the new model's initialisation
    out.update(state)
    widen = {_HISTORY_FC: cfg.agent_history_in_head and not stored.agent_history_in_head}
    widen[_OCCUPANCY_CONV] = cfg.occupancy_reads_modes and not stored.occupancy_reads_modes
    for key in (k for k, grows in widen.items() if grows and k in state):
        old, new = state[key], target[key]
        widened = torch.zeros_like(new)
        widened[:, : old.shape[1]] = old  # the new input channels come last, with zero weights
        out[key] = widened
    for k in range(len(stored.backbone_channels), len(cfg.backbone_channels)):
        bn = f"backbone.laterals.{k}.1"
        out[f"{bn}.weight"] = torch.zeros_like(target[f"{bn}.weight"])
        out[f"{bn}.bias"] = torch.zeros_like(target[f"{bn}.bias"])
    return out
