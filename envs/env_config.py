"""StopNetCrowd-v0's options, highway-env style: every option with its default, and their checks.

``StopNetCrowdEnv.default_config()`` returns ``default_config()``; ``configure`` and the constructor
run ``check_config`` on the merged options before anything is built.
"""

from __future__ import annotations

import numpy as np

from envs.background import CROWD_REACTIONS
from envs.observations import OBSERVATIONS
from envs.urban_map import MAX_MAP_GRID
from envs.world import WorldConfig
from stopnet.errors import ConfigError

REWARD_WEIGHTS = {"progress": 1.0, "collision": 10.0, "comfort": 0.1, "off_route": 5.0}


def default_config() -> dict:
    """Every option and its default (a fresh dict). The options:

    agents: target number of background agents (0 .. 5000); ``info["agents"]`` is how many are
        there, ``info["agents_requested"]`` this target (a full map holds fewer: warned at reset).
    pedestrian_share, cyclist_share: shares of pedestrians and cyclists in [0, 1].
    jaywalker_share: share of pedestrians who sometimes cross mid-block.
    duration: episode length [s] (truncation).
    simulation_frequency: simulation steps per second [Hz] (1 .. 100); history is recorded
        every ``data_config.history_dt``, which must be a whole number of sim steps.
    policy_frequency: actions per second [Hz]; must divide simulation_frequency.
    observation: "kinematics" | "occupancy" | "predicted_occupancy" (see envs.observations).
    predictor: a Predictor or a registered name (required for "predicted_occupancy").
    predictor_kwargs: keyword arguments for ``make_predictor`` when ``predictor`` is a name.
    data_config: DataConfig or preset name; default the predictor's, else "small" (a predictor
        named by ``predictor`` is built for it).
    render_size: (width, height) of rgb_array frames [px].
    scenario: a Waymo Scenario TFRecord or AV2 scenario folder to replay (non-reactive);
        default a fresh synthetic crowd every episode.
    scenario_family: a scenario family of ``envs.scenarios`` (e.g. "jaywalker"): every episode
        is one encounter of that family inside the crowd, its route and goal set by the family
        (``goal_distance`` is not used); None: the plain crowd.
    difficulty: the family's difficulty in [0, 1] (later, closer threats when higher).
    goal_distance: route distance to the goal [m] (synthetic map).
    kinematics_agents: agents in the kinematics observation.
    map_grid: intersections per side (default from ``agents``, see ``envs.urban_map.auto_grid``).
    warmup: simulated seconds before the episode starts (>= the history span) [s].
    reward_weights: weights of the reward terms; a partial dict overrides those terms only.
    defer_prediction: with "predicted_occupancy", leave the predicted block of the observation 0
        and put the Scene the predictor reads into ``info["scene"]`` (at reset and every step), for
        a caller that predicts many envs' scenes in one batch and writes the block itself
        (``envs.vector``; ``envs.observations.write_predicted``). ``predictor`` may then be None
        (the current scene); one that reads the future (the oracle) gets ``oracle_scene()``.
    timing_in_info: put the predictor's wall time "predictor_latency_ms" into info (off by
        default: wall time differs between two runs, which gymnasium's check_env determinism
        test rejects; ``env.unwrapped.predictor_latency_ms`` always has it).
    crowd_reaction: how the background agents react to the ego after the warm-up (also in
        ``oracle_scene``'s rollout). "all": they see and avoid it (vehicles brake for it,
        pedestrians step around it). "follow": vehicles behind it in its lane still follow
        it as their IDM leader (no rear-ends), but nobody yields to it otherwise
        (crossing / turning vehicles and pedestrians ignore it), so the ego's predictions
        decide collisions. "none": the non-reactive mode of nuPlan / log replay, the crowd
        ignores the ego entirely (followers too).

    ``render_mode`` (None or "rgb_array") is gymnasium's constructor argument, not an option.
    """
    return {
        "agents": 200,
        "pedestrian_share": 0.4,
        "cyclist_share": 0.05,
        "jaywalker_share": 0.1,
        "duration": 40.0,  # [s]
        "simulation_frequency": 10,  # [Hz]
        "policy_frequency": 5,  # [Hz]
        "observation": "kinematics",
        "predictor": None,
        "predictor_kwargs": {},
        "data_config": None,
        "render_size": (600, 600),  # [px]
        "scenario": None,
        "scenario_family": None,
        "difficulty": 0.5,
        "goal_distance": 200.0,  # [m]
        "kinematics_agents": 16,
        "map_grid": None,
        "warmup": 3.0,  # [s]
        "reward_weights": dict(REWARD_WEIGHTS),
        "timing_in_info": False,
        "defer_prediction": False,
        "crowd_reaction": "all",
    }


def check_config(c: dict) -> WorldConfig:
    """The value checks that need nothing built (ConfigError naming the option); the crowd's WorldConfig."""
    observation, sim_f, pol_f = c["observation"], c["simulation_frequency"], c["policy_frequency"]
    if observation not in OBSERVATIONS:
        raise ConfigError(f"unknown observation {observation!r}; choose one of {list(OBSERVATIONS)}")
    if not isinstance(sim_f, (int, np.integer)) or not 1 <= sim_f <= 100:
        raise ConfigError(f"simulation_frequency must be an integer in [1, 100] Hz, got {sim_f!r}")
    if not isinstance(pol_f, (int, float)) or not 0 < pol_f <= sim_f:
        raise ConfigError(f"policy_frequency must be in (0, simulation_frequency={sim_f}] Hz, got {pol_f!r}")
    ratio = sim_f / pol_f
    if abs(ratio - round(ratio)) > 1e-9:
        raise ConfigError(f"policy_frequency {pol_f} Hz must divide simulation_frequency {sim_f} Hz")
    duration, render_size, goal = c["duration"], c["render_size"], c["goal_distance"]
    if not (isinstance(duration, (int, float)) and 0 < duration <= 3600):
        raise ConfigError(f"duration must be in (0, 3600] s, got {duration!r}")
    if len(render_size) != 2 or not all(isinstance(v, (int, np.integer)) and 32 <= v <= 4096 for v in render_size):
        raise ConfigError(f"render_size must be (width, height) with 32 .. 4096 px each, got {render_size!r}")
    if not (isinstance(goal, (int, float)) and 0 < goal <= 5000):
        raise ConfigError(f"goal_distance must be in (0, 5000] m, got {goal!r}")
    if not 1 <= int(c["kinematics_agents"]) <= 512:
        raise ConfigError(f"kinematics_agents must be in [1, 512], got {c['kinematics_agents']!r}")
    grid = c["map_grid"]
    if grid is not None and (
        len(grid) != 2
        or not all(isinstance(v, (int, np.integer)) and 1 <= v <= MAX_MAP_GRID for v in grid)
        or max(grid) < 2
    ):
        raise ConfigError(
            f"map_grid must be None or (columns, rows) intersections, 1 .. {MAX_MAP_GRID} each and not (1, 1) "
            f"(no road for the ego's route), got {grid!r}"
        )
    if c["scenario_family"] is not None:
        from envs.scenarios import check_family

        check_family(c["scenario_family"])
        if c["scenario"] is not None:
            raise ConfigError(
                "scenario_family runs on the synthetic crowd; it cannot be combined with scenario (a log)"
            )
    d = c["difficulty"]
    if isinstance(d, bool) or not (isinstance(d, (int, float)) and 0.0 <= d <= 1.0):
        raise ConfigError(f"difficulty must be a number in [0, 1], got {d!r}")
    if c["crowd_reaction"] not in CROWD_REACTIONS:
        raise ConfigError(f"crowd_reaction must be one of {list(CROWD_REACTIONS)}, got {c['crowd_reaction']!r}")
    unknown = set(c["reward_weights"] or {}) - set(REWARD_WEIGHTS)
    if unknown:
        raise ConfigError(f"unknown reward_weights {sorted(unknown)}; choose from {sorted(REWARD_WEIGHTS)}")
    if not isinstance(c["defer_prediction"], bool):
        raise ConfigError(f"defer_prediction must be True or False, got {c['defer_prediction']!r}")
    if c["defer_prediction"] and observation != "predicted_occupancy":
        raise ConfigError(f"defer_prediction needs observation='predicted_occupancy', got observation={observation!r}")
    if c["predictor"] is None and observation == "predicted_occupancy" and not c["defer_prediction"]:
        raise ConfigError("observation='predicted_occupancy' needs a predictor (a Predictor or a registered name)")
    if c["predictor"] is not None and observation != "predicted_occupancy":
        raise ConfigError(
            f"a predictor is only used with observation='predicted_occupancy', got observation={observation!r}"
        )
    return WorldConfig(
        agents=c["agents"],
        pedestrian_share=c["pedestrian_share"],
        cyclist_share=c["cyclist_share"],
        jaywalker_share=c["jaywalker_share"],
    )
