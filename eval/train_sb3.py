"""Train an SB3 policy on StopNetCrowd-v0's predicted-occupancy observations.

    python -m eval.train_sb3 --algo ppo --agents 100 --timesteps 20000 --out runs/sb3
    python -m eval.train_sb3 --out runs/sb3 --resume --timesteps 40000   # continue it

``--action`` picks what the policy's action means (``planners.action_modes``: continuous controls,
highway-env's discrete meta-actions, one of the occupancy planner's candidates, or a residual on
that planner; ``eval.sb3_actions`` wraps the env, or for the residual the batched VecEnv); PPO and
A2C train any of them, DQN the discrete ones (meta, pick), SAC and TD3 the continuous ones. The env
observes ``observation="predicted_occupancy"`` (uint8 [C, H, W]: predicted occupancy per class and
future step, current occupancy, drivable area) from ``--predictor`` (constant_velocity by default;
``stopnet`` uses the bundled model, with the harness's ``--trajectory-classes``). Episodes are the
harness's (``eval.closed_loop_episode.env_options``: its crowd, time budget and families):
``--suite`` (default hard, as the harness) cycles them through the suite's scenario families, on
seeds from ``--env-seed-start`` (10**6) on, which the harness never evaluates (it runs seeds 0, 1,
...; ``envs.scenarios.schedule``); policy.json records both. The policy is SB3's CnnPolicy with
``planners.features.OccupancyExtractor`` (``--obs-pool P``: on the image max-pooled P x P).
``--n-envs N`` steps N envs (``--vec subproc``: each in its own process) and predicts their N
scenes in one batch per step (``envs.vector``: one StopNet forward of batch size N).

The run folder DIR (``--out``; one that holds files is refused without ``--resume`` or
``--overwrite``) gets, every ``--save-every`` steps and at the end (also on SIGTERM / Ctrl-C):
DIR/policy.safetensors + policy.json (the policy network, its SB3 class, spaces and how it was
trained, which the harness reads; ``planners.sb3_policy``) and DIR/checkpoint.safetensors +
checkpoint.json (optimizer state, counters, RNG, episode schedule: ``eval.sb3_checkpoint``), from
which ``--resume`` continues the run exactly where it stopped. Nothing is pickled; SB3's
model.zip is not written. At the end: DIR/learning_curve.png (the Monitor's training episodes:
return, length, collision rate), TensorBoard logs under DIR/tb, and DIR/train.json with
``env_steps_per_s``, ``timesteps``, the modes, predictor, suite, seeds, the commands run on DIR and
``final_evaluation``: ``--eval-episodes`` held-out episodes of the suite through the harness's
episode code for the policy and for no_prediction on the same seeds (collision rate, progress,
score with 95% intervals). Evaluate it further with
``python -m eval.closed_loop --configs sb3:DIR,no_prediction``.
"""

from __future__ import annotations

import argparse
import functools
import json
import logging
import shutil
import signal
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnvWrapper

from envs.scenarios import SUITES, suite_families
from envs.scenarios.schedule import MIN_TRAIN_SEED, TRAIN_SEED_START, EpisodeSchedule
from envs.vector import VEC_KINDS
from eval import sb3_checkpoint
from eval.closed_loop_episode import (
    CROWD_DEFAULTS,
    STOPNET_TRAJECTORY_CLASSES,
    EpisodeSpec,
    build_predictor,
    env_options,
    run_episode,
)
from eval.closed_loop_report import summary
from eval.closed_loop_stats import ci95
from eval.sb3_actions import vec_env_wrapper, wrap_vec_actions
from eval.sb3_checkpoint import CHECKPOINT, EPISODE_FIELDS
from planners.action_modes import ACTION_MODES, action_space
from planners.features import OccupancyExtractor, pool_image, pooled_shape
from planners.sb3_policy import algorithms, bundle_policy, bundle_target, save_policy
from planners.scoring import SCORING_UNRECORDED, ScoringConfig
from stopnet.cli import float_in, int_in, int_list, name_list, positive_float, positive_int, run_main, seed_int
from stopnet.config import DataConfig, data_preset
from stopnet.errors import ConfigError
from stopnet.fast import hardware_record
from stopnet.scene_io import atomic_write_bytes, atomic_write_text, output_dir

log = logging.getLogger("eval.train_sb3")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m eval.train_sb3", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--algo", choices=sorted(algorithms()), default="ppo", help="SB3 algorithm (default ppo)")
    p.add_argument("--agents", type=positive_int, default=100, help="background agents of the env (default 100)")
    p.add_argument(
        "--timesteps", type=positive_int, default=20_000, help="environment steps to train for (default 20000)"
    )
    p.add_argument(
        "--out",
        type=Path,
        required=True,
        help="run folder: policy.safetensors + policy.json (the policy), checkpoint.safetensors + checkpoint.json "
        "(the resumable run), train.json, learning_curve.png, tb/ (TensorBoard). A folder that holds files is "
        "refused without --resume or --overwrite",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue --out's run where its last save stopped (policy, optimizer, timestep counter, RNG, the next "
        "scheduled episodes; eval.sb3_checkpoint), with its flags; --timesteps may raise the total",
    )
    p.add_argument(
        "--overwrite", action="store_true", help="start --out's run over (removes only this command's outputs there)"
    )
    p.add_argument(
        "--save-every",
        type=positive_int,
        default=10_000,
        help="save the run (checkpoint + policy, atomically) every this many environment steps, between rollouts, "
        "and at the end or on SIGTERM / Ctrl-C (default 10000)",
    )
    p.add_argument(
        "--export",
        metavar="NAME",
        default=None,
        help="after training, copy the policy (+ train.json) to the bundled planners/policies/NAME/, which the "
        "harness loads as --configs sb3:NAME (planners.sb3_policy.bundle_policy; never over an existing one "
        "without --overwrite-export)",
    )
    p.add_argument("--overwrite-export", action="store_true", help="with --export: replace a bundled policy NAME")
    p.add_argument(
        "--eval-episodes",
        type=int_in(0),
        default=20,
        help="after training, this many held-out episodes of the suite (the harness's seeds 0, 1, ... in its "
        "order) for the policy and no_prediction through the harness's episode code, into train.json "
        "(default 20; 0: none)",
    )
    p.add_argument(
        "--predictor",
        default="constant_velocity",
        help="predictor behind the observation: constant_velocity (default), stopnet, oracle",
    )
    p.add_argument(
        "--action",
        choices=ACTION_MODES,
        default="continuous",
        help="what the policy's action means (planners.action_modes): continuous (normalised acceleration, "
        "steering; default), meta (highway-env's 5 discrete meta-actions, tracked by the controller), "
        "pick (one of the occupancy planner's 49 candidates, tracked), residual (a correction to the occupancy "
        "planner's control)",
    )
    p.add_argument(
        "--buffer-size",
        type=positive_int,
        default=10_000,
        help="replay buffer of dqn/sac/td3 in transitions (default 10000; each holds two uint8 observations, "
        "2 x 23 x 100 x 100 bytes at the small preset: about 4.6 GB at the default)",
    )
    p.add_argument("--model", default="crowd", help="StopNet model with --predictor stopnet (default crowd)")
    p.add_argument(
        "--trajectory-classes",
        type=name_list,
        default=STOPNET_TRAJECTORY_CLASSES,
        help="with --predictor stopnet: classes also rendered from its trajectory head, as the harness's flag "
        f"(default {','.join(STOPNET_TRAJECTORY_CLASSES)}, the harness's default: the policy observes what it will be "
        "evaluated on)",
    )
    p.add_argument(
        "--suite",
        default="hard",
        help=f"scenario suite the episodes cycle through, family by family, as in the harness's --suite "
        f"({', '.join(sorted(SUITES))}; default hard), or 'none' for the plain crowd with a random route",
    )
    p.add_argument(
        "--difficulty", type=float_in(0.0, 1.0), default=0.5, help="difficulty of the families in [0, 1] (default 0.5)"
    )
    p.add_argument(
        "--env-seed-start",
        type=int_in(MIN_TRAIN_SEED),
        default=TRAIN_SEED_START,
        help=f"seed of the first training episode; episode k (over all envs) has seed START + k (default "
        f"{TRAIN_SEED_START}, at least {MIN_TRAIN_SEED}: the harness evaluates seeds 0, 1, ..., so no training "
        "episode is an evaluation episode; recorded in policy.json)",
    )
    p.add_argument("--seed", type=seed_int, default=0, help="seed of the policy network and its sampling (default 0)")
    p.add_argument(
        "--n-envs",
        type=positive_int,
        default=1,
        help="envs stepped together (default 1); their scenes are predicted in one batch per step (envs.vector)",
    )
    p.add_argument(
        "--vec",
        choices=VEC_KINDS,
        default="workers",
        help="with --n-envs > 1: workers (the envs split over --workers processes, each predicting its own "
        "batch; default), subproc (each env in its own process, one batch predicted here) or dummy (all in "
        "this process); envs.vector",
    )
    p.add_argument(
        "--workers",
        type=positive_int,
        default=None,
        help="processes of --vec workers (default: the CPUs, at most --n-envs)",
    )
    p.add_argument(
        "--n-steps",
        type=int_in(2),
        default=256,
        help="rollout length per env per update for ppo/a2c (default 256; an update sees n-steps x n-envs steps)",
    )
    p.add_argument("--batch-size", type=int_in(2), default=64, help="minibatch size for ppo (default 64)")
    p.add_argument("--n-epochs", type=positive_int, default=10, help="ppo epochs per update (default 10)")
    p.add_argument(
        "--cnn-channels",
        type=int_list(),
        default=(32, 64, 64, 64),
        help="channels of the extractor's strided conv stages (default 32,64,64,64)",
    )
    p.add_argument("--features-dim", type=positive_int, default=256, help="extractor output size (default 256)")
    p.add_argument(
        "--obs-pool",
        type=positive_int,
        default=1,
        help="the policy observes the occupancy image max-pooled P x P (planners.features.pool_image; default 1: "
        "the full 100 x 100 cells; 4: 25 x 25, which trains several times faster, eval/README.md 'SB3 throughput'); "
        "the harness pools the same way for this policy",
    )
    p.add_argument("--learning-rate", type=positive_float, default=3e-4, help="learning rate (default 3e-4)")
    p.add_argument(
        "--policy-frequency",
        type=positive_int,
        default=10,
        help="actions per second [Hz] (default 10, as the harness, which refuses a policy trained at another rate)",
    )
    p.add_argument("--duration", type=positive_float, default=30.0, help="episode length [s] (default 30)")
    p.add_argument("--goal-m", type=positive_float, default=100.0, help="route distance to the goal [m] (default 100)")
    p.add_argument(
        "--map-grid", type=positive_int, default=3, help="intersections per side of the map (default 3, as the harness)"
    )
    p.add_argument("--device", default="cpu", help="torch device (default cpu)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def episode_template(args: argparse.Namespace, data_config: DataConfig) -> EpisodeSpec:
    """The harness's EpisodeSpec of this run's episodes (each episode's family and seed: the schedule's)."""
    return EpisodeSpec(
        planner="sb3:" + str(args.out),
        predictor=args.predictor,
        agents=args.agents,
        seed=0,
        max_steps=max(1, round(args.duration * args.policy_frequency)),
        data_config=data_config.to_dict(),
        model=args.model,
        trajectory_classes=tuple(args.trajectory_classes) if args.predictor == "stopnet" else (),
        device=args.device,
        policy_frequency=args.policy_frequency,
        goal_m=args.goal_m,
        map_grid=args.map_grid,
        suite=None if args.suite == "none" else args.suite,
        difficulty=args.difficulty,
        env_kwargs=dict(CROWD_DEFAULTS),
    )


def schedule_of(args: argparse.Namespace) -> EpisodeSchedule:
    """Which family and seed each training episode gets (``envs.scenarios.schedule``)."""
    families = (None,) if args.suite == "none" else suite_families(args.suite)
    return EpisodeSchedule(tuple(families), args.env_seed_start, args.n_envs)


def make_env(args: argparse.Namespace):
    """(The training VecEnv, its DataConfig): the harness's env of ``episode_template`` on predicted
    occupancy, its episodes from ``schedule_of``, each env in a Monitor for episode stats.

    ``--n-envs`` envs whose scenes are predicted in one batch per step (``envs.vector.make_vec_env``).
    """
    from envs.vector import make_vec_env

    stopnet = args.predictor == "stopnet"
    classes = tuple(args.trajectory_classes) if stopnet else ()
    # A picklable recipe: with --vec workers every worker builds its own predictor from it.
    make_predictor = functools.partial(
        build_predictor, args.predictor, None if stopnet else data_preset("small"), args.model, args.device, classes
    )
    data_config = make_predictor().data_config
    env_kwargs = env_options(episode_template(args, data_config), data_config)  # family: the schedule's
    vec = args.vec if args.n_envs > 1 else "dummy"
    venv = make_vec_env(
        args.n_envs,
        vec,
        make_predictor,
        env_kwargs,
        wrap=vec_env_wrapper(args.action, data_config),
        schedule=schedule_of(args),
        wrap_vec=functools.partial(
            wrap_vec_actions, mode=args.action, data_config=data_config, scoring=planner_scoring(args)
        ),
        workers=args.workers if vec == "workers" else None,
    )
    env = PooledObservation(venv, args.obs_pool) if args.obs_pool > 1 else venv
    return env, data_config


class PooledObservation(VecEnvWrapper):
    """The VecEnv's uint8 [N, C, H, W] observations max-pooled P x P (``planners.features.pool_image``),
    terminal observations too."""

    def __init__(self, venv, pool: int) -> None:
        space = venv.observation_space
        shape = pooled_shape(space.shape, pool)
        super().__init__(venv, observation_space=spaces.Box(0, 255, shape, space.dtype))
        self.pool = pool

    def reset(self):
        return pool_image(self.venv.reset(), self.pool)

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        for info in infos:
            if "terminal_observation" in info:
                info["terminal_observation"] = pool_image(info["terminal_observation"], self.pool)
        return pool_image(obs, self.pool), rewards, dones, infos


def build_model(args: argparse.Namespace):
    """(SB3 algorithm on its envs, the envs, their DataConfig) as ``args`` (``build_parser``) describe them."""
    import torch

    discrete = isinstance(action_space(args.action), spaces.Discrete)
    if (args.algo == "dqn" and not discrete) or (args.algo in ("sac", "td3") and discrete):
        raise ConfigError(
            f"--algo {args.algo} with --action {args.action}: dqn needs a discrete action (--action meta or pick), "
            "sac and td3 a continuous one (continuous, residual); ppo and a2c take any"
        )
    algo = algorithms()[args.algo]
    env, data_config = make_env(args)
    channels = tuple(args.cnn_channels)
    policy_kwargs = dict(
        features_extractor_class=OccupancyExtractor,
        features_extractor_kwargs=dict(features_dim=args.features_dim, channels=channels),
    )
    kwargs = dict(
        learning_rate=args.learning_rate,
        seed=args.seed,
        device=args.device,
        verbose=0,
        tensorboard_log=str(args.out / "tb"),
        policy_kwargs=policy_kwargs,
    )
    if args.algo in ("ppo", "a2c"):
        kwargs["n_steps"] = args.n_steps
    if args.algo == "ppo":
        kwargs.update(batch_size=args.batch_size, n_epochs=args.n_epochs)
    if args.algo in ("dqn", "sac", "td3"):
        kwargs["buffer_size"] = max(min(args.buffer_size, args.timesteps), args.batch_size)  # never more than used
    if args.algo == "dqn":
        kwargs.update(learning_starts=min(1_000, args.timesteps // 4), batch_size=args.batch_size)
    torch.manual_seed(args.seed)
    return algo("CnnPolicy", env, **kwargs), env, data_config


# ---------------------------------------------------------------------- the run folder
OUTPUTS = ("policy.safetensors", "policy.json", CHECKPOINT, "checkpoint.json", "train.json", "learning_curve.png", "tb")
# Flags a --resume may change; any other flag given must equal the run's.
RESUME_MAY_CHANGE = {"out", "resume", "overwrite", "timesteps", "save_every", "no_progress", "eval_episodes", "device"}
RESUME_MAY_CHANGE |= {"export", "overwrite_export"}
RESUME_MAY_CHANGE |= {"vec", "workers"}  # where the envs run, not what they run


def _args_json(args: argparse.Namespace) -> dict:
    return {
        k: (str(v) if isinstance(v, Path) else list(v) if isinstance(v, tuple) else v) for k, v in vars(args).items()
    }


def _given(argv: list[str]) -> dict:
    """The flags ``argv`` sets explicitly, parsed (defaults left out)."""
    p = build_parser()
    for action in p._actions:
        action.default = argparse.SUPPRESS
    return vars(p.parse_args(argv))


def prepare_out(args: argparse.Namespace, argv: list[str]) -> tuple[argparse.Namespace, tuple | None]:
    """(the run's flags, (tensors, header) of its checkpoint or None); creates nothing.

    ``--resume``: DIR's checkpoint and flags, updated by those of ``RESUME_MAY_CHANGE`` given now;
    another flag given with a different value is a ConfigError. Without it, a DIR that holds
    anything is a ConfigError unless ``--overwrite`` (which removes only ``OUTPUTS``).
    """
    out = args.out
    if args.resume and args.overwrite:
        raise ConfigError("give --resume (continue DIR's run) or --overwrite (start it over), not both")
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a folder")
    if args.resume:
        tensors, header = sb3_checkpoint.load(out)
        stored = dict(header["args"])
        given = _args_json(argparse.Namespace(**_given(argv)))
        differ = sorted(k for k, v in given.items() if k not in RESUME_MAY_CHANGE and stored.get(k) != v)
        if differ:
            was = ", ".join(f"--{k.replace('_', '-')} {stored.get(k)!r} (given {given[k]!r})" for k in differ)
            raise ConfigError(
                f"--resume: {out} was trained with {was}; a resumed run keeps its flags (only "
                f"{', '.join('--' + k.replace('_', '-') for k in sorted(RESUME_MAY_CHANGE))} may change)"
            )
        may_change = {k: v for k, v in vars(args).items() if k in given and k in RESUME_MAY_CHANGE}
        merged = {**vars(args), **stored, **may_change}  # flags newer than the run: their defaults
        merged.update(out=out, resume=True, overwrite=False)
        merged.setdefault("planner_scoring", dict(SCORING_UNRECORDED))  # a run begun before it was recorded
        for k in ("cnn_channels", "trajectory_classes"):
            merged[k] = tuple(merged[k])
        return argparse.Namespace(**merged), (tensors, header)
    if out.is_dir() and any(out.iterdir()):
        if not args.overwrite:
            raise ConfigError(
                f"--out {out} already holds files; --resume continues its run, --overwrite starts it over "
                "(removing only this command's outputs), or give another --out"
            )
        for name in OUTPUTS:
            target = out / name
            if target.is_dir():
                shutil.rmtree(target)
            elif target.exists():
                target.unlink()
    args.planner_scoring = ScoringConfig().scalars()  # recorded in the checkpoint: a resume keeps it
    return args, None


def planner_scoring(args: argparse.Namespace) -> ScoringConfig:
    """The residual mode's occupancy planner: the run's recorded scoring (``prepare_out``), else the defaults."""
    return ScoringConfig().with_overrides(vars(args).get("planner_scoring", {}))


def train_config(args: argparse.Namespace, model, data_config: DataConfig, sessions: list[dict]) -> dict:
    """How the policy was trained: policy.json's ``train`` (the harness reads it) and the base of train.json."""
    seconds = sum(s["seconds"] for s in sessions)
    return {
        "algo": args.algo,
        "agents": args.agents,
        "timesteps": args.timesteps,
        "timesteps_done": int(model.num_timesteps),
        "interrupted": bool(sessions and sessions[-1]["interrupted"]),
        "observation": "predicted_occupancy",
        "action": args.action,
        "planner_scoring": planner_scoring(args).scalars(),  # the residual mode's occupancy planner
        "predictor": args.predictor,
        "model": args.model if args.predictor == "stopnet" else None,
        "seed": args.seed,
        "suite": None if args.suite == "none" else args.suite,
        "difficulty": args.difficulty,
        "trajectory_classes": list(args.trajectory_classes) if args.predictor == "stopnet" else [],
        "episodes": schedule_of(args).to_dict(),  # families and seeds of the training episodes
        "crowd": dict(CROWD_DEFAULTS),
        "policy_frequency": args.policy_frequency,
        "duration": args.duration,
        "goal_m": args.goal_m,
        "map_grid": args.map_grid,
        "cnn_channels": list(args.cnn_channels),
        "features_dim": args.features_dim,
        "obs_pool": args.obs_pool,
        "n_envs": args.n_envs,
        "vec": args.vec if args.n_envs > 1 else "dummy",
        "workers": args.workers if args.n_envs > 1 and args.vec == "workers" else None,
        "n_steps": args.n_steps,
        "n_epochs": args.n_epochs,
        "env_steps_per_s": sessions[-1]["env_steps_per_s"] if sessions else None,  # of the last command
        "data_config": data_config.to_dict(),
        "train_seconds": seconds,
        "command": sessions[-1]["command"] if sessions else None,
    }


class RunCallback(BaseCallback):
    """Collects the Monitor's finished episodes and saves the run (checkpoint + policy) every ``save_every`` steps.

    Saves happen between rollouts (``_on_rollout_start``), where SB3 holds no half-collected rollout.
    ``request_stop`` (the SIGTERM / Ctrl-C handler) makes the next ``_on_step`` end training: the
    step has finished, so no subprocess env still owes a reply, and the run can be saved. A second
    signal stops at once (KeyboardInterrupt), leaving the last periodic save as the run.
    """

    def __init__(
        self, model, args: argparse.Namespace, data_config: DataConfig, episodes: np.ndarray, sessions: list[dict]
    ) -> None:
        super().__init__()
        self.init_callback(model)
        self.args, self.data_config = args, data_config
        self.episodes = [tuple(row) for row in episodes]
        self.sessions = sessions  # the last one is this command's, updated at each save
        self.t0 = time.perf_counter()
        self.start = self.last_save = self.rollout_start = model.num_timesteps
        self.stop_requested = False

    def request_stop(self, signum, frame) -> None:
        """Signal handler: end training after the env step in flight; a second signal stops at once."""
        if self.stop_requested:
            raise KeyboardInterrupt
        self.stop_requested = True
        log.warning("signal %d: stopping after this env step and saving the run (again: stop at once)", signum)

    def _on_step(self) -> bool:
        for info in self.locals.get("infos", ()):
            ep = info.get("episode")
            if ep is not None:
                row = (self.num_timesteps, ep["r"], ep["l"], float(ep.get("collision", 0.0)), ep.get("progress_m", 0.0))
                self.episodes.append(tuple(float(v) for v in row))
        return not self.stop_requested

    def _on_rollout_start(self) -> None:
        self.rollout_start = self.model.num_timesteps
        if self.model.num_timesteps - self.last_save >= self.args.save_every:
            self.save()

    def save(self, interrupted: bool = False) -> Path:
        """Write the checkpoint and the policy of the model now (each file atomically); returns the policy's path.

        ``interrupted``: mid-rollout; the steps of the unfinished rollout were never learnt from, so the
        timestep counter goes back to that rollout's start.
        """
        model, seconds = self.model, time.perf_counter() - self.t0
        if interrupted:
            model.num_timesteps = self.rollout_start
        steps = model.num_timesteps - self.start
        self.sessions[-1].update(
            timesteps_to=int(model.num_timesteps),
            seconds=seconds,
            env_steps_per_s=steps / max(seconds, 1e-9),
            interrupted=interrupted,
        )
        env_episodes = model.get_env().get_attr("episode_in_progress")  # restarted by a resume
        episodes = np.asarray(self.episodes, np.float64).reshape(-1, len(EPISODE_FIELDS))
        sb3_checkpoint.save(self.args.out, model, _args_json(self.args), env_episodes, episodes, self.sessions)
        self.last_save = model.num_timesteps
        config = train_config(self.args, model, self.data_config, self.sessions)
        return save_policy(self.args.out, self.args.algo, model.policy, config)


def plot_learning_curve(path: Path, episodes: np.ndarray, window: int = 20) -> None:
    """PNG of the training episodes float64 [E, 5] (``EPISODE_FIELDS``): return, length, collision rate vs timestep,
    each with its running mean over ``window`` episodes."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    t = episodes[:, 0]
    for ax, col, label in zip(axes, (1, 2, 3), ("episode return", "episode length [steps]", "collision")):
        y = episodes[:, col]
        if col != 3:
            ax.plot(t, y, ".", ms=3, alpha=0.4, color="tab:blue")
        if len(y):
            w = min(window, len(y))
            mean = np.convolve(y, np.ones(w) / w, mode="valid")
            ax.plot(t[w - 1 :], mean, color="tab:red", label=f"mean of {w} episodes")
            ax.legend(loc="best", fontsize=8)
        ax.set_ylabel(label if col != 3 else f"collision rate ({min(window, max(len(y), 1))} ep.)")
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("environment steps")
    axes[0].set_title(f"training episodes ({len(episodes)})")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def evaluation_specs(args: argparse.Namespace, template: EpisodeSpec, n: int) -> list[EpisodeSpec]:
    """The first ``n`` episodes of the harness's seed-major order over the suite (seed 0 of every family,
    then seed 1, ...: what ``eval.closed_loop --suite S`` runs first), for the policy and no_prediction."""
    families = (None,) if args.suite == "none" else suite_families(args.suite)
    configs = (("sb3:" + str(args.out), args.predictor), ("no_prediction", "none"))
    return [
        replace(
            template, planner=planner, predictor=predictor, seed=k // len(families), family=families[k % len(families)]
        )
        for k in range(n)
        for planner, predictor in configs
    ]


def final_evaluation(args: argparse.Namespace, template: EpisodeSpec, progress: bool) -> dict:
    """``--eval-episodes`` held-out episodes through the harness's episode code (``eval.closed_loop_episode``),
    the policy and no_prediction on the same (family, seed): the harness's rows with 95% intervals."""
    from tqdm import tqdm

    specs = evaluation_specs(args, template, args.eval_episodes)
    rows = [run_episode(s) for s in tqdm(specs, desc="final evaluation", disable=not progress)]
    report = summary(rows)
    keys = ("planner", "predictor", "episodes", "errors", "collision_rate", "collision_rate_ci95")
    keys += ("at_fault_collision_rate", "progress_m", "success_rate", "score", "score_ci95", "family_rates")
    runs = [{k: r.get(k) for k in keys} for r in report["runs"]]
    for r in runs:
        progress = [e["progress_m"] for e in rows if e["planner"] == r["planner"] and e["status"] == "ok"]
        r["progress_m_ci95"] = ci95(progress)
    return {
        "episodes": args.eval_episodes,
        "seeds": sorted({s.seed for s in specs}),
        "families": sorted({str(s.family) for s in specs}),
        "runs": runs,
        "pairwise": report["pairwise"],
        "rows": [
            {k: e.get(k) for k in ("planner", "family", "seed", "status", "collision", "progress_m", "error")}
            for e in rows
        ],
    }


def train(args: argparse.Namespace, argv: list[str]) -> Path:
    """Train (or resume), save, evaluate; returns DIR/policy.safetensors."""
    args, resumed = prepare_out(args, argv)
    schedule_of(args)  # an unknown suite fails now, before a model loads
    if args.export:
        bundle_target(args.export, args.overwrite_export)  # a bad or taken name fails now, not after training
    model, env, data_config = build_model(args)
    output_dir(args.out, "--out")
    episodes, sessions = np.zeros((0, len(EPISODE_FIELDS))), []
    if resumed is not None:
        tensors, header = resumed
        episodes = sb3_checkpoint.restore(model, tensors, header, str(args.out / CHECKPOINT))
        sessions = list(header["sessions"])
        for i, n in enumerate(header["env_episodes"]):
            env.env_method("continue_from", int(n), indices=[i])
        log.info("resuming %s at %d of %d timesteps", args.out, model.num_timesteps, args.timesteps)
    sessions.append(
        {"command": "python -m eval.train_sb3 " + " ".join(argv), "timesteps_from": int(model.num_timesteps)}
    )
    callback = RunCallback(model, args, data_config, episodes, sessions)
    remaining = args.timesteps - model.num_timesteps
    # SIGTERM (e.g. `timeout`) and Ctrl-C stop training after the env step in flight; the run so far
    # is saved and resumable. Stopping inside a step instead would leave SubprocVecEnv replies unread
    # in its pipes, and the save's own queries to the envs would read those.
    previous = {sig: signal.signal(sig, callback.request_stop) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        if remaining > 0:
            model.learn(
                total_timesteps=remaining,
                callback=callback,
                progress_bar=not args.no_progress,
                tb_log_name=args.algo,
                reset_num_timesteps=resumed is None,
            )
    except KeyboardInterrupt:  # the envs may owe replies: no env.close() (its workers are daemons)
        log.error(
            "training stopped at once by a second signal; %s holds its last periodic save (timestep %d), "
            "which --resume continues",
            args.out,
            callback.last_save,
        )
        raise SystemExit(130) from None
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    interrupted = callback.stop_requested
    if interrupted:
        log.warning("training stopped after %d timesteps; saving the run so far", model.num_timesteps)
    path = callback.save(interrupted)
    env.close()
    episodes = np.asarray(callback.episodes, np.float64).reshape(-1, len(EPISODE_FIELDS))
    plot_learning_curve(args.out / "learning_curve.png", episodes)
    doc = {"format": "stopnet-sb3-train-v1", **train_config(args, model, data_config, sessions)}
    doc.update(sessions=sessions, training_episodes=len(episodes), hardware=hardware_record())
    doc["final_evaluation"] = None
    if args.eval_episodes and not interrupted:
        template = episode_template(args, data_config)
        doc["final_evaluation"] = final_evaluation(args, template, not args.no_progress)
    atomic_write_text(args.out / "train.json", json.dumps(doc, indent=1))
    if args.export and not interrupted:
        log.info("bundled as sb3:%s in %s", args.export, bundle_policy(args.out, args.export, args.overwrite_export))
    return path


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    path = train(args, argv)
    log.info("saved %s", path)
    return 0


if __name__ == "__main__":
    run_main(main)
