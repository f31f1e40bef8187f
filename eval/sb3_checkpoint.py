"""A resumable SB3 training run, without pickle: DIR/checkpoint.safetensors + its readable checkpoint.json.

SB3's own ``model.save`` pickles; this stores what SB3 keeps between two rollouts and that decides
what happens next, as tensors and JSON (``stopnet.checkpoint.save_tensors``: the safetensors file
with the header embedded is the commit point, written atomically):

    tensors  policy/<key>             the policy's state dict (shared tensors once, ``planners.sb3_policy``)
             optim/<name>/<param>/<k> each optimizer's state (SB3's ``_get_torch_save_params``: PPO's
                                      ``policy.optimizer``, SAC's actor and critic optimizers, ...)
             var/<name>               SB3's other torch variables (SAC's ``log_ent_coef``)
             rng/torch, rng/numpy     torch's and numpy's global generator states
             monitor/episodes         float64 [E, 5]: timestep, return, length, collision, progress [m]
                                      of every finished training episode (the learning curve)
    header   {"format": "stopnet-sb3-run-v1", "args": the training flags, "counters": num_timesteps,
             _n_updates, _episode_num (, _n_calls), "optimizers": param groups and non-tensor state,
             "rng": python's and numpy's positions, the action space's generator, "env_episodes":
             each env's scheduled episode in progress (``envs.scenarios.schedule``), "sessions": [...]}

``restore`` puts all of it back into a freshly built model of the same flags. Not stored, as SB3
cannot store them without pickle or without gigabytes: an off-policy algorithm's replay buffer
(DQN / SAC / TD3 resume with an empty one) and the state of the episodes in progress (each env
restarts its episode from the beginning: exact when the save fell on an episode boundary). The
rollout buffer of PPO / A2C is empty at a save (saves run between rollouts).
"""

from __future__ import annotations

import operator
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

from planners.sb3_policy import load_policy_state, policy_state
from stopnet.checkpoint import load_tensors, save_tensors
from stopnet.errors import CheckpointError

FORMAT = "stopnet-sb3-run-v1"
CHECKPOINT = "checkpoint.safetensors"  # + its readable copy checkpoint.json
COUNTERS = ("num_timesteps", "_n_updates", "_episode_num", "_n_calls")
EPISODE_FIELDS = ("timestep", "return", "length", "collision", "progress_m")  # monitor/episodes columns


def _state_objects(model: Any) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """({name: optimizer}, {name: tensor}) of SB3's ``_get_torch_save_params`` (the policy left out)."""
    names, variables = model._get_torch_save_params()
    optims = {n: operator.attrgetter(n)(model) for n in names if n != "policy"}
    return optims, {n: operator.attrgetter(n)(model) for n in variables}


def save(
    out: str | Path, model: Any, args: dict, env_episodes: list[int], episodes: np.ndarray, sessions: list[dict]
) -> Path:
    """Write OUT/checkpoint.safetensors (+ .json) for ``model``; returns its path.

    Args:
        out: the run folder.
        model: the SB3 algorithm.
        args: the training flags (JSON).
        env_episodes: [N] each env's scheduled episode in progress (``ScheduledEpisodes.episode_in_progress``).
        episodes: float64 [E, 5] the finished episodes (``EPISODE_FIELDS``).
        sessions: one JSON object per training command run on this folder so far.
    """
    tensors = {f"policy/{k}": v for k, v in policy_state(model.policy).items()}
    optims, variables = _state_objects(model)
    opt_json = {}
    for name, opt in optims.items():
        sd = opt.state_dict()
        scalars = {}
        for pid, st in sd["state"].items():
            for k, v in st.items():
                if torch.is_tensor(v):
                    tensors[f"optim/{name}/{pid}/{k}"] = v
                else:
                    scalars[f"{pid}/{k}"] = v
        opt_json[name] = {"param_groups": sd["param_groups"], "scalars": scalars}
    tensors.update({f"var/{n}": v for n, v in variables.items()})
    tensors["rng/torch"] = torch.get_rng_state()
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    tensors["rng/numpy"] = torch.from_numpy(np.asarray(keys, np.int64))
    tensors["monitor/episodes"] = torch.from_numpy(np.asarray(episodes, np.float64).reshape(-1, len(EPISODE_FIELDS)))
    version, py_state, gauss = random.getstate()
    header = {
        "format": FORMAT,
        "args": args,
        "counters": {c: int(getattr(model, c)) for c in COUNTERS if hasattr(model, c)},
        "optimizers": opt_json,
        "rng": {
            "python": [version, list(py_state), gauss],
            "numpy": {"kind": kind, "pos": int(pos), "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
            "action_space": model.action_space.np_random.bit_generator.state,
        },
        "env_episodes": [int(n) for n in env_episodes],
        "sessions": sessions,
    }
    path = Path(out) / CHECKPOINT
    save_tensors(path, tensors, header)
    return path


def load(out: str | Path) -> tuple[dict[str, torch.Tensor], dict]:
    """(tensors, header) of OUT's checkpoint; CheckpointError naming the file when it is missing or broken."""
    path = Path(out) / CHECKPOINT
    if not path.is_file():
        raise CheckpointError(
            f"{path} does not exist: {out} holds no resumable run (python -m eval.train_sb3 --out DIR)"
        )
    return load_tensors(path, FORMAT)


def restore(model: Any, tensors: dict[str, torch.Tensor], header: dict, where: str) -> np.ndarray:
    """Put a checkpoint back into ``model`` (built from the same flags); returns its episodes float64 [E, 5].

    CheckpointError naming ``where`` when the tensors do not fit the model.
    """
    policy = {k.removeprefix("policy/"): v for k, v in tensors.items() if k.startswith("policy/")}
    load_policy_state(model.policy, policy, where)
    optims, variables = _state_objects(model)
    try:
        for name, opt in optims.items():
            doc = header["optimizers"][name]
            state: dict[int, dict] = {}
            prefix = f"optim/{name}/"
            for k, v in tensors.items():
                if k.startswith(prefix):
                    pid, key = k[len(prefix) :].split("/", 1)
                    state.setdefault(int(pid), {})[key] = v
            for k, v in doc["scalars"].items():
                pid, key = k.split("/", 1)
                state.setdefault(int(pid), {})[key] = v
            opt.load_state_dict({"state": state, "param_groups": doc["param_groups"]})
        for n, var in variables.items():
            with torch.no_grad():
                var.copy_(tensors[f"var/{n}"])
        for c, v in header["counters"].items():
            setattr(model, c, int(v))
        rng = header["rng"]
        torch.set_rng_state(tensors["rng/torch"])
        npr = rng["numpy"]
        keys = tensors["rng/numpy"].numpy().astype(np.uint32)
        np.random.set_state((npr["kind"], keys, npr["pos"], npr["has_gauss"], npr["cached_gaussian"]))
        version, py_state, gauss = rng["python"]
        random.setstate((version, tuple(py_state), gauss))
        model.action_space.np_random.bit_generator.state = rng["action_space"]
    except (KeyError, ValueError, RuntimeError, TypeError) as e:
        raise CheckpointError(
            f"{where}: the run's state does not fit the model its flags build ({e!r})"[:800]
        ) from None
    return tensors["monitor/episodes"].numpy().astype(np.float64)
