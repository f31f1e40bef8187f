"""The rerun recording of one closed-loop episode (``--rerun FILE.rrd``), built on ``stopnet.rerun_log``.

At the start: the blueprint, the scalar timelines' legend, and the env's whole map once, statically,
in the world frame. Then, per step at ``time`` = step / policy frequency [s]: the Scene's pose in the
world (``world/scene``), its agents as Boxes2D by class, trails and lights, the prediction
(trajectories and occupancy images), the planner's candidates and chosen plan, and the timelines
``metrics/ego_speed``, ``metrics/plan_risk`` (the chosen plan's peak class-weighted occupancy risk,
``Plan.info["max_risk"]``; occupancy and trajectory planners), ``latency/predictor_ms`` and
``latency/planner_ms``. An SB3 configuration has no Prediction or Plan to log: its recording holds
the observation its policy sees, one image per channel (``policy/observation/<channel>``, named by
``envs.observations.occupancy_channels``), the predicted occupancy in it also in the scene frame
(``world/scene/occupancy/<class>/t=<t>s``, as a predictor's occupancy, so the ego view shows what the
policy saw), and its action as scalars named by its action mode
(``planners.action_modes.action_names``: ``policy/action/accel``, ``.../steer`` normalised to
[-1, 1]; ``policy/action/meta``, the meta-action's index; ``policy/action/pick``, the candidate's; ``.../residual_accel``,
``.../residual_steer``). Entity layout and frames: ``stopnet.rerun_log``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stopnet import rerun_log
from stopnet.config import DataConfig
from stopnet.prediction import Prediction
from stopnet.scene import Scene


class EpisodeRecording:
    """A .rrd recording of one episode: ``step(...)`` per policy step, then ``close()``."""

    def __init__(
        self, path: str | Path, env, config: DataConfig, observation: str | None = None, action: str | None = None
    ) -> None:
        """Open the recording and log what never changes.

        Args:
            path: the .rrd file.
            env: the StopNetCrowd env (unwrapped) after ``reset``: its ``static`` map (world frame).
            config: the data config of the episode (field of view, occupancy classes).
            observation: the env's observation mode when a policy reads images
                ("predicted_occupancy" / "occupancy"), else None.
            action: the policy's action mode (``planners.action_modes.ACTION_MODES``; default
                "continuous" with an observation).
        """
        self.config = config
        self.rec = rerun_log.open_recording(path)
        self.channels: list[str] = []
        self.action_names: tuple[str, ...] = ()
        self.observation = observation
        if observation is not None:
            from envs.observations import occupancy_channels
            from planners.action_modes import action_names

            self.channels = occupancy_channels(observation, config)
            self.action_names = action_names(action or "continuous")
        rerun_log.send_blueprint(
            self.rec,
            fov_m=config.fov_m,
            policy_channels=self.channels,
            policy_actions=self.action_names,
        )
        rerun_log.log_series_styles(self.rec)
        static = env.static
        rerun_log.log_road(static.road_points, static.road_type, self.rec, static=True)
        self._shown: set[str] = set()

    def step(
        self,
        t: float,
        scene: Scene,
        ego_speed: float,
        prediction: Prediction | None = None,
        plan=None,
        predictor_ms: float | None = None,
        planner_ms: float | None = None,
        observation: np.ndarray | None = None,
        action: np.ndarray | None = None,
    ) -> None:
        """Log one step at time ``t`` [s] (see the module docstring); ``plan`` is a ``planners.base.Plan``."""
        rec = self.rec
        rerun_log.set_time(t, rec)
        rerun_log.log_scene_pose(scene, rec)
        self._shown = rerun_log.log_scene(scene, rec, shown=self._shown)
        if prediction is not None:
            rerun_log.log_prediction(prediction, scene, self.config, rec)
        if plan is not None:
            rerun_log.log_plan(plan.trajectory, rec, candidates=getattr(plan, "candidates", None))
            rerun_log.log_scalar("metrics/plan_risk", plan.info.get("max_risk"), rec)
        rerun_log.log_scalar("metrics/ego_speed", ego_speed, rec)
        rerun_log.log_scalar("latency/predictor_ms", predictor_ms, rec)
        rerun_log.log_scalar("latency/planner_ms", planner_ms, rec)
        if observation is not None and self.channels:
            rerun_log.log_policy_observation(observation, self.channels, rec)
            if self.observation == "predicted_occupancy":
                from planners.action_modes import observed_occupancy

                occ = observed_occupancy(observation, self.config)
                rerun_log.log_occupancy(occ, self.config, self.config.future_times, recording=rec)
        if action is not None and self.channels:
            rerun_log.log_policy_action(action, self.action_names, rec)

    def close(self) -> None:
        rerun_log.close_recording(self.rec)
