"""Train an SB3 policy on StopNetCrowd-v0's predicted-occupancy observations.

    python -m eval.train_sb3 --algo ppo --agents 100 --timesteps 20000 --out runs/sb3

``--action`` picks what the policy's action means (``planners.action_modes``: continuous controls,
highway-env's discrete meta-actions, or a residual on the occupancy planner; ``eval.sb3_actions``
wraps the env); PPO and A2C train any of them, DQN the meta-actions, SAC and TD3 the continuous
ones. The env observes ``observation="predicted_occupancy"`` (uint8 [C, H, W]: predicted occupancy per
class and future step, current occupancy, drivable area) from ``--predictor`` (constant_velocity
by default; ``stopnet`` uses the bundled model, with the harness's ``--trajectory-classes``). Episodes
are the harness's (``eval.closed_loop_episode.env_options``: its crowd, time budget and families):
``--suite`` (default hard, as the harness) cycles them through the suite's scenario families, on
seeds from ``--env-seed-start`` (10**6) on, which the harness never evaluates (it runs seeds 0, 1,
...; ``envs.scenarios.schedule``); policy.json records both. The policy is SB3's CnnPolicy with
``planners.features.OccupancyExtractor`` (``--obs-pool P``: on the image max-pooled P x P).
``--n-envs N`` steps N envs (``--vec subproc``: each in its own process) and predicts their N
scenes in one batch per step (``envs.vector``: one StopNet forward of batch size N). Writes the policy network as DIR/policy.safetensors +
DIR/policy.json (its SB3 class, spaces and how it was trained, which the harness reads; loading it
unpickles nothing: ``planners.sb3_policy``), TensorBoard logs under DIR/tb and a progress bar.
SB3's pickle format (model.zip) is not written. Evaluate it with
``python -m eval.closed_loop --configs sb3:DIR,no_prediction``.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import time
from pathlib import Path

from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnvWrapper

from envs.scenarios import SUITES, suite_families
from envs.scenarios.schedule import MIN_TRAIN_SEED, TRAIN_SEED_START, EpisodeSchedule
from envs.vector import VEC_KINDS
from eval.closed_loop_episode import (
    CROWD_DEFAULTS,
    STOPNET_TRAJECTORY_CLASSES,
    EpisodeSpec,
    build_predictor,
    env_options,
)
from eval.sb3_actions import vec_env_wrapper, wrap_vec_actions
from planners.action_modes import ACTION_MODES, action_space
from planners.features import OccupancyExtractor, pool_image, pooled_shape
from planners.sb3_policy import algorithms, save_policy
from stopnet.cli import float_in, int_in, int_list, name_list, positive_float, positive_int, run_main, seed_int
from stopnet.config import DataConfig, data_preset
from stopnet.errors import ConfigError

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
        "--out", type=Path, required=True, help="output folder: policy.safetensors, policy.json, tb/ (TensorBoard)"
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
        default="subproc",
        help="with --n-envs > 1: subproc (each env in its own process; default) or dummy (all in this process)",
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
    p.add_argument("--policy-frequency", type=positive_int, default=5, help="actions per second [Hz] (default 5)")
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
    """(The training VecEnv, its DataConfig, the episode template): the harness's env of ``episode_template``
    on predicted occupancy, its episodes from ``schedule_of``, each env in a Monitor for episode stats.

    ``--n-envs`` envs whose scenes are predicted in one batch per step (``envs.vector.make_vec_env``).
    """
    from envs.vector import make_vec_env

    stopnet = args.predictor == "stopnet"
    classes = tuple(args.trajectory_classes) if stopnet else ()
    predictor = build_predictor(
        args.predictor, None if stopnet else data_preset("small"), args.model, args.device, classes
    )
    data_config = predictor.data_config
    template = episode_template(args, data_config)
    env_kwargs = env_options(template, data_config)  # scenario_family: the schedule's, per reset
    vec = args.vec if args.n_envs > 1 else "dummy"
    wrap = vec_env_wrapper(args.action, data_config)
    venv = make_vec_env(args.n_envs, vec, predictor, env_kwargs, wrap=wrap, schedule=schedule_of(args))
    venv = wrap_vec_actions(venv, args.action, data_config)
    env = PooledObservation(venv, args.obs_pool) if args.obs_pool > 1 else venv
    return env, data_config, template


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


def _raise_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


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
    env, data_config, _ = make_env(args)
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


def train(args: argparse.Namespace) -> Path:
    """Train and save; returns DIR/policy.safetensors."""
    model, env, data_config = build_model(args)
    channels = tuple(args.cnn_channels)
    t0 = time.perf_counter()
    # SIGTERM (e.g. `timeout`) and Ctrl-C stop training early; the model trained so far is saved.
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    interrupted = False
    try:
        model.learn(total_timesteps=args.timesteps, progress_bar=not args.no_progress, tb_log_name=args.algo)
    except KeyboardInterrupt:
        interrupted = True
        log.warning("training interrupted after %d timesteps; saving the model so far", model.num_timesteps)
    finally:
        signal.signal(signal.SIGTERM, previous)
    config = {
        "algo": args.algo,
        "agents": args.agents,
        "timesteps": args.timesteps,
        "timesteps_done": int(model.num_timesteps),
        "interrupted": interrupted,
        "observation": "predicted_occupancy",
        "action": args.action,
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
        "cnn_channels": list(channels),
        "features_dim": args.features_dim,
        "obs_pool": args.obs_pool,
        "n_envs": args.n_envs,
        "vec": args.vec if args.n_envs > 1 else "dummy",
        "n_steps": args.n_steps,
        "n_epochs": args.n_epochs,
        "env_steps_per_s": int(model.num_timesteps) / max(time.perf_counter() - t0, 1e-9),
        "data_config": data_config.to_dict(),
        "train_seconds": time.perf_counter() - t0,
        "command": "python -m eval.train_sb3 " + " ".join(sys.argv[1:]),
    }
    path = save_policy(args.out, args.algo, model.policy, config)
    env.close()
    return path


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    path = train(args)
    log.info("saved %s", path)
    return 0


if __name__ == "__main__":
    run_main(main)
