"""Trained SB3 policies behind the harness's "anything with predict(obs)" interface, loaded without pickle.

A policy folder DIR holds ``policy.safetensors`` (the SB3 policy network's state dict) and its
readable copy ``policy.json``, written by ``save_policy`` through ``stopnet.checkpoint.save_tensors``
(the header embedded in the weights is the commit point; an edited JSON copy is a CheckpointError).
The header, format ``stopnet-sb3-policy-v1``, is plain JSON:

    {"format": "stopnet-sb3-policy-v1", "algo": "ppo", "policy": "CnnPolicy",
     "policy_kwargs": {...SB3's constructor parameters; classes as {"class": NAME}...},
     "observation_space": {"type": "Box", "shape": [C, H, W], "dtype": "uint8", "low": 0, "high": 255},
     "action_space": {"type": "Box", "shape": [2], ...} | {"type": "Discrete", "n": 5, "start": 0},
     "train": {...how it was trained: predictor, data_config, observation, action, ...}}

``SB3Policy.load`` rebuilds the policy class from that header (the algorithm's ``policy_aliases``,
classes only from the allow-list ``CLASSES``, the spaces from their JSON) and loads the tensors
strictly: nothing read from disk is unpickled. SB3's own ``model.zip`` (pickled classes and
schedules: loading one can run arbitrary code) is read only with ``trust_pickle=True``
(``--trust-pickle`` on the command line), and ``python -m planners.sb3_policy convert DIR
--trust-pickle`` turns a legacy DIR (``model.zip`` + ``config.json``) into the safe pair once.

``resolve_policy_dir``: ``sb3:NAME`` names a bundled policy folder ``planners/policies/NAME/``,
``sb3:PATH`` a user's run; ``python -m planners.sb3_policy bundle DIR NAME`` (or ``eval.train_sb3
--export NAME``) copies a run's policy there (``bundle_policy``; never over one without ``--overwrite``). ``python -m eval.train_sb3 ... --out DIR`` writes DIR; the closed-loop
harness takes it as ``--configs sb3:DIR``.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from gymnasium import spaces
from torch import nn

from planners.scoring import SCORING_UNRECORDED, ScoringConfig
from stopnet.checkpoint import load_tensors, save_tensors
from stopnet.config import DataConfig
from stopnet.errors import CheckpointError, ConfigError

log = logging.getLogger(__name__)
FORMAT = "stopnet-sb3-policy-v1"
WEIGHTS = "policy.safetensors"  # + its readable copy policy.json
LEGACY_ZIP, LEGACY_CONFIG = "model.zip", "config.json"  # SB3's pickle format, read only when trusted
POLICIES_DIR = Path(__file__).resolve().parent / "policies"  # bundled policies: POLICIES_DIR/NAME/
TRUST_PICKLE_HELP = (
    "also load SB3's model.zip format, which unpickles Python objects: a crafted file runs arbitrary "
    "code on this machine. Only for files you made yourself or fully trust; convert them once with "
    "`python -m planners.sb3_policy convert DIR --trust-pickle` instead"
)
_BOX_DTYPES = ("uint8", "int64", "float32", "float64")


@runtime_checkable
class ObservationPolicy(Protocol):
    """Anything that maps an env observation to an action (SB3 models, wrapped planners)."""

    def predict(self, observation: np.ndarray) -> np.ndarray: ...


def algorithms() -> dict[str, Any]:
    """SB3 algorithm classes by CLI name."""
    from stable_baselines3 import A2C, DQN, PPO, SAC, TD3

    return {"ppo": PPO, "a2c": A2C, "dqn": DQN, "sac": SAC, "td3": TD3}


def _classes() -> dict[str, type]:
    """The classes a policy header may name (``{"class": NAME}``): nothing else is ever built from a file."""
    from stable_baselines3.common.torch_layers import FlattenExtractor, NatureCNN

    from planners.features import OccupancyExtractor

    acts = (nn.ReLU, nn.Tanh, nn.ELU, nn.LeakyReLU, nn.SiLU, nn.GELU)
    opts = (torch.optim.Adam, torch.optim.AdamW, torch.optim.RMSprop, torch.optim.SGD)
    return {c.__name__: c for c in (OccupancyExtractor, NatureCNN, FlattenExtractor, *acts, *opts)}


# ---------------------------------------------------------------------- plain-JSON spaces and kwargs
def _bound(a: np.ndarray) -> float | list:
    """A Box bound as one number when uniform, else as nested lists."""
    a = np.asarray(a)
    return a.flat[0].item() if a.size and (a == a.flat[0]).all() else a.tolist()


def space_to_json(space: spaces.Space) -> dict:
    """A Box or Discrete space as plain JSON (ConfigError for other spaces)."""
    if isinstance(space, spaces.Discrete):
        return {"type": "Discrete", "n": int(space.n), "start": int(space.start)}
    if isinstance(space, spaces.Box) and str(space.dtype) in _BOX_DTYPES:
        return {
            "type": "Box",
            "shape": list(space.shape),
            "dtype": str(space.dtype),
            "low": _bound(space.low),
            "high": _bound(space.high),
        }
    raise ConfigError(f"an SB3 policy's space must be a Box ({', '.join(_BOX_DTYPES)}) or Discrete, got {space}")


def space_from_json(doc: object, where: str) -> spaces.Space:
    """The space ``space_to_json`` wrote; CheckpointError naming ``where`` for anything else."""
    try:
        if doc["type"] == "Discrete":
            return spaces.Discrete(int(doc["n"]), start=int(doc.get("start", 0)))
        if doc["type"] == "Box" and doc["dtype"] in _BOX_DTYPES:
            shape = tuple(int(n) for n in doc["shape"])
            dtype = np.dtype(doc["dtype"])
            low, high = (np.broadcast_to(np.asarray(doc[k], dtype), shape) for k in ("low", "high"))
            return spaces.Box(low, high, shape, dtype)
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{where}: malformed space {str(doc)[:200]} ({e!r})") from None
    raise CheckpointError(f"{where}: unsupported space {str(doc)[:200]}; Box ({', '.join(_BOX_DTYPES)}) or Discrete")


def _to_json(value: object, where: str) -> object:
    """SB3 constructor parameters as JSON: allowed classes become {"class": NAME}."""
    if isinstance(value, type):
        if _classes().get(value.__name__) is not value:
            raise ConfigError(
                f"{where}: class {value.__module__}.{value.__qualname__} is not in planners.sb3_policy's allow-list"
            )
        return {"class": value.__name__}
    if isinstance(value, dict):
        return {str(k): _to_json(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_to_json(v, where) for v in value]
    if value is None or isinstance(value, bool | int | float | str):
        return value
    raise ConfigError(f"{where}: {type(value).__name__} value {value!r} cannot be stored as JSON")


def _from_json(value: object, where: str) -> object:
    """Inverse of ``_to_json``: {"class": NAME} from the allow-list, nothing else is built."""
    if isinstance(value, dict):
        if set(value) == {"class"}:
            cls = _classes().get(str(value["class"]))
            if cls is None:
                raise CheckpointError(
                    f"{where}: class {value['class']!r} is not one a policy may name ({sorted(_classes())})"
                )
            return cls
        return {k: _from_json(v, where) for k, v in value.items()}
    if isinstance(value, list):
        return [_from_json(v, where) for v in value]
    return value


def policy_kwargs_json(policy: Any) -> dict:
    """The JSON form of an SB3 policy's constructor parameters (spaces and schedule left out)."""
    params = dict(policy._get_constructor_parameters())
    for k in ("observation_space", "action_space", "lr_schedule"):
        params.pop(k, None)
    return _to_json(params, "policy_kwargs")  # type: ignore[return-value]


# ---------------------------------------------------------------------- save / load
def save_policy(out: str | Path, algo: str, policy: Any, train: dict) -> Path:
    """Write OUT/policy.safetensors + OUT/policy.json for an SB3 ``policy`` (``model.policy``); returns the weights path.

    Args:
        out: the policy folder (created).
        algo: the algorithm's name in ``algorithms()``.
        policy: the SB3 policy network (an ``algorithms()[algo].policy_aliases`` class).
        train: JSON-serialisable training config (predictor, data_config, observation, action, ...).
    """
    cls = algorithms()[algo]
    alias = next((a for a, c in cls.policy_aliases.items() if type(policy) is c), None)
    if alias is None:
        raise ConfigError(f"{type(policy).__name__} is not one of {algo}'s policies {sorted(cls.policy_aliases)}")
    header = {
        "format": FORMAT,
        "algo": algo,
        "policy": alias,
        "policy_kwargs": policy_kwargs_json(policy),
        "observation_space": space_to_json(policy.observation_space),
        "action_space": space_to_json(policy.action_space),
        "train": train,
    }
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / WEIGHTS
    save_tensors(path, {f"policy/{k}": v for k, v in policy_state(policy).items()}, header)
    return path


def _tied_groups(module: nn.Module) -> list[list[str]]:
    """State-dict keys that share one tensor (PPO's shared features extractor: three names, one weight)."""
    groups: dict[tuple, list[str]] = {}
    for k, v in module.state_dict(keep_vars=True).items():
        groups.setdefault((v.data_ptr(), v.dtype, tuple(v.shape)), []).append(k)
    return [g for g in groups.values() if len(g) > 1]


def policy_state(module: nn.Module) -> dict[str, torch.Tensor]:
    """The state dict with each shared tensor once (safetensors refuses aliases), under its first name."""
    aliases = {k for g in _tied_groups(module) for k in g[1:]}
    return {k: v for k, v in module.state_dict().items() if k not in aliases}


def load_policy_state(policy: nn.Module, state: dict[str, torch.Tensor], where: str) -> None:
    """Load a ``policy_state`` into ``policy`` strictly (the shared names too); CheckpointError naming ``where``."""
    state = dict(state)
    for group in _tied_groups(policy):  # the names policy_state left out: the same tensor as the first
        if group[0] in state:
            state.update({k: state[group[0]] for k in group[1:] if k not in state})
    try:
        missing, unexpected = policy.load_state_dict(state, strict=False)
    except RuntimeError as e:  # shape mismatches
        raise CheckpointError(f"{where}: weights do not fit the policy its header describes ({e})"[:800]) from None
    if missing or unexpected:
        raise CheckpointError(
            f"{where}: weights do not fit the policy its header describes (missing {missing[:5]}, unexpected {unexpected[:5]})"
        )


def _dummy_schedule(_progress: float) -> float:
    return 0.0  # the optimizer a policy builds is never stepped when it only acts


def load_policy(path: str | Path, device: str = "cpu") -> tuple[Any, dict]:
    """(SB3 policy in eval mode, header) from a policy folder or its policy.safetensors; no pickle.

    CheckpointError naming the file when it is missing, not safetensors, of another format, names
    an unknown algorithm, policy or class, or when its tensors do not fit the policy it describes.
    """
    p = Path(path)
    weights = p / WEIGHTS if p.is_dir() else p.with_suffix(".safetensors")
    tensors, header = load_tensors(weights, FORMAT)
    where = str(weights)
    try:
        cls = algorithms()[header["algo"]]
        policy_cls = cls.policy_aliases[header["policy"]]
        kwargs = _from_json(header["policy_kwargs"], where)
        if not isinstance(kwargs, dict) or not isinstance(header.get("train"), dict):
            raise TypeError("policy_kwargs and train must be JSON objects")
        obs_space = space_from_json(header["observation_space"], where)
        act_space = space_from_json(header["action_space"], where)
    except (KeyError, TypeError) as e:
        if isinstance(e, CheckpointError):
            raise
        raise CheckpointError(f"{where}: malformed SB3 policy header ({e!r}); rewrite it with save_policy") from None
    try:
        policy = policy_cls(obs_space, act_space, _dummy_schedule, **kwargs)
    except (TypeError, ValueError, RuntimeError) as e:
        if isinstance(e, CheckpointError):
            raise
        raise CheckpointError(f"{where}: cannot build {header['algo']} {header['policy']} from its header ({e})") from e
    load_policy_state(policy, {k.removeprefix("policy/"): v for k, v in tensors.items()}, where)
    policy.set_training_mode(False)
    return policy.to(device), header


def resolve_policy_dir(spec: str | Path) -> Path:
    """``sb3:SPEC``'s folder: an existing path, else the bundled ``planners/policies/SPEC/``; ConfigError if neither."""
    p = Path(spec)
    if p.exists():
        return p if p.is_dir() else p.parent
    name = str(spec)
    if name and "/" not in name and "\\" not in name and not p.suffix and name not in (".", ".."):
        bundled = POLICIES_DIR / name
        if bundled.is_dir():
            return bundled
        available = sorted(q.name for q in POLICIES_DIR.glob("*/") if (q / WEIGHTS).is_file())
        raise ConfigError(
            f"SB3 policy {name!r}: no such folder, and no bundled policy {bundled} (bundled: {available or 'none'}); "
            "train one with python -m eval.train_sb3 --out DIR and pass sb3:DIR"
        )
    raise ConfigError(
        f"SB3 policy folder {p} does not exist; train one with python -m eval.train_sb3 --algo ppo --out DIR"
    )


class SB3Policy:
    """A trained SB3 policy network plus the config it was trained with (``header["train"]``)."""

    name = "sb3"

    def __init__(self, policy: Any, config: dict) -> None:
        self.policy = policy
        self.config = config

    @property
    def data_config(self) -> DataConfig:
        return DataConfig.from_dict(self.config["data_config"])

    @property
    def predictor(self) -> str:
        return self.config["predictor"]

    @property
    def observation(self) -> str:
        """The env observation mode it was trained on."""
        return self.config.get("observation", "predicted_occupancy")

    @property
    def action(self) -> str:
        """The env action mode it was trained on (``envs.actions``)."""
        return self.config.get("action", "continuous")

    @property
    def planner_scoring(self) -> ScoringConfig:
        """The scoring of the occupancy planner its action mode drives (``residual``), as it was in training."""
        return ScoringConfig().with_overrides(self.config.get("planner_scoring", SCORING_UNRECORDED))

    @classmethod
    def load(cls, path: str | Path, device: str = "cpu", trust_pickle: bool = False) -> SB3Policy:
        """Load a policy folder (``sb3:NAME`` or ``sb3:PATH``, see ``resolve_policy_dir``).

        Reads DIR/policy.safetensors + policy.json. A folder holding only SB3's pickle format
        (model.zip + config.json) is a CheckpointError unless ``trust_pickle`` (see TRUST_PICKLE_HELP).
        """
        run = resolve_policy_dir(path)
        if (run / WEIGHTS).is_file():
            policy, header = load_policy(run, device)
            return cls(policy, header["train"])
        zip_file = run / LEGACY_ZIP
        if not zip_file.is_file():
            raise CheckpointError(
                f"SB3 policy {path}: {run / WEIGHTS} does not exist; train one with "
                "python -m eval.train_sb3 --algo ppo --agents 100 --timesteps N --out DIR"
            )
        if not trust_pickle:
            raise CheckpointError(
                f"SB3 policy {path}: {run} holds only {zip_file.name}, SB3's pickle format, which can run arbitrary "
                f"code when loaded; refused. If you made it yourself, convert it once with "
                f"`python -m planners.sb3_policy convert {run} --trust-pickle` (writes {WEIGHTS}), or pass --trust-pickle"
            )
        model, config = _load_zip(run, device)
        model.policy.set_training_mode(False)
        return cls(model.policy, config)

    @property
    def obs_pool(self) -> int:
        """The P x P max-pooling of the env's image observation the policy was trained on (1: none)."""
        return int(self.config.get("obs_pool", 1))

    def predict(self, observation: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """The env action for one observation: float32 [2] (continuous) or an int64 scalar (discrete).

        The env's observation as it is; pooled first when the policy was trained with ``--obs-pool``.
        """
        if self.obs_pool > 1:
            from planners.features import pool_image

            observation = pool_image(np.asarray(observation), self.obs_pool)
        action, _ = self.policy.predict(observation, deterministic=deterministic)
        if isinstance(self.policy.action_space, spaces.Discrete):
            return np.asarray(action, np.int64)
        return np.asarray(action, np.float32)


def _load_zip(run: Path, device: str) -> tuple[Any, dict]:
    """(SB3 model, train config) of a legacy folder: UNPICKLES model.zip, callers check trust first."""
    config_file = run / LEGACY_CONFIG
    try:
        config = json.loads(config_file.read_text())
        algo = algorithms()[config["algo"]]
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as e:
        raise CheckpointError(f"SB3 policy {run}: {config_file} is not a train_sb3 config ({e!r})") from e
    return algo.load(run / LEGACY_ZIP, device=device), config


def convert_zip(run: str | Path, trust_pickle: bool) -> Path:
    """Write RUN/policy.safetensors + policy.json from a legacy RUN/model.zip + config.json (unpickles it)."""
    run = Path(run)
    if not trust_pickle:
        raise CheckpointError(f"converting {run / LEGACY_ZIP} unpickles it (arbitrary code); pass --trust-pickle")
    model, config = _load_zip(run, "cpu")
    return save_policy(run, config["algo"], model.policy, config)


def bundle_target(name: str, overwrite: bool = False, policies_dir: Path | None = None) -> Path:
    """The folder of bundled policy ``name``; ConfigError for a name that is not a plain folder name, or
    when a policy of that name is bundled and not ``overwrite``."""
    if not name or not all(c.isalnum() or c in "_-" for c in name):
        raise ConfigError(f"bundled policy name {name!r}: use letters, digits, '_' and '-' only (e.g. crowd)")
    dst = (POLICIES_DIR if policies_dir is None else Path(policies_dir)) / name
    if (dst / WEIGHTS).exists() and not overwrite:
        raise ConfigError(f"a bundled policy {name!r} exists ({dst}); pass --overwrite to replace it")
    return dst


def bundle_policy(run: str | Path, name: str, overwrite: bool = False, policies_dir: Path | None = None) -> Path:
    """Copy run folder ``run``'s policy (and its train.json) to the bundled policy ``name``
    (``POLICIES_DIR/NAME/``, which ``sb3:NAME`` loads); returns the new folder.

    The policy is loaded first (a broken one is refused) and rewritten with the same atomic writes.
    ConfigError for a name that is not a plain folder name, or a bundled policy of that name
    without ``overwrite``.
    """
    dst = bundle_target(name, overwrite, policies_dir)
    src = Path(run)
    load_policy(src)  # refuse a broken or foreign policy before writing anything
    tensors, header = load_tensors(src / WEIGHTS, FORMAT)
    dst.mkdir(parents=True, exist_ok=True)
    save_tensors(dst / WEIGHTS, tensors, header)
    record = src / "train.json"  # how it was trained and its final evaluation, if the run wrote one
    if record.is_file():
        from stopnet.scene_io import atomic_write_text

        atomic_write_text(dst / "train.json", record.read_text())
    return dst


def main(argv: list[str] | None = None) -> int:
    """``python -m planners.sb3_policy convert DIR --trust-pickle``: SB3 model.zip -> policy.safetensors + policy.json;
    ``python -m planners.sb3_policy bundle DIR NAME [--overwrite]``: DIR's policy as the bundled ``sb3:NAME``."""
    parser = argparse.ArgumentParser(
        prog="python -m planners.sb3_policy",
        description=main.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True)
    c = sub.add_parser("convert", help="write DIR/policy.safetensors + policy.json from DIR/model.zip + config.json")
    c.add_argument("dirs", nargs="+", type=Path, help="policy folders written by an older eval.train_sb3")
    c.add_argument("--trust-pickle", action="store_true", help=TRUST_PICKLE_HELP)
    b = sub.add_parser("bundle", help=f"copy DIR's policy (+ train.json) to {POLICIES_DIR}/NAME, loaded as sb3:NAME")
    b.add_argument("dir", type=Path, help="a run folder of python -m eval.train_sb3 --out DIR")
    b.add_argument("name", help="the bundled policy's name (e.g. crowd)")
    b.add_argument("--overwrite", action="store_true", help="replace a bundled policy of that name")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.command == "bundle":
        print(f"{args.dir}: bundled as sb3:{args.name} in {bundle_policy(args.dir, args.name, args.overwrite)}")
        return 0
    for d in args.dirs:
        print(f"{d}: wrote {convert_zip(d, args.trust_pickle)}")
    return 0


if __name__ == "__main__":
    from stopnet.cli import run_main

    run_main(main)
