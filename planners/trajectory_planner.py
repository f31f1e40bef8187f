"""Trajectory-aware planner: candidates checked against every agent's predicted modes.

The classic agent-centric approach, kept as the comparison for the occupancy planner: at each
check time every candidate's ego box (the same margins) is tested for overlap with every
agent's box on every predicted mode (positions linearly interpolated between prediction steps,
heading along the motion, extent from the last observation). A hit counts with the mode's
probability; agents combine per class as 1 - prod(1 - p) and classes by the same weights as the
occupancy planner. The work is M x S x A x K box tests (a bounding-circle test first, the
separating-axis test on the close pairs), so its cost grows with the number of agents A.
"""

from __future__ import annotations

import numpy as np

from planners.base import EgoState
from planners.candidates import Candidates
from planners.scoring import CandidatePlanner
from stopnet.errors import PredictionError
from stopnet.geometry import boxes_overlap
from stopnet.occupancy import agent_occupancy_class, heading_along, last_extent
from stopnet.prediction import Prediction
from stopnet.scene import HEADING, Scene, X, Y

_AGENT_CHUNK = 128  # agents per vectorised block (bounds memory at M x S x 128 x K)


class TrajectoryPlanner(CandidatePlanner):
    """Scores candidates by probability-weighted box overlaps with every agent's modes."""

    name = "trajectory"

    def collision_risk(
        self, scene: Scene, prediction: Prediction | None, cands: Candidates, state: EgoState
    ) -> tuple[np.ndarray, dict[str, float]]:
        if prediction is None or prediction.trajectories is None:
            raise PredictionError(
                f"the trajectory planner needs predicted trajectories (scene {scene.meta.scene_id!r})"
            )
        cls = agent_occupancy_class(scene, self.data_config)
        keep = np.flatnonzero(scene.current_valid & ~scene.agent_is_ego & (cls >= 0))
        M, S = cands.num, self.check_index.size
        C = len(self.class_weights)
        log_free = np.zeros((M, S, C))  # sum of log(1 - p) per class
        if keep.size:
            cur = scene.agent_history[keep, -1]
            traj = prediction.trajectories[keep].astype(np.float64)  # [A, K, T, 2]
            prob = prediction.probabilities[keep].astype(np.float64)  # [A, K]
            heading = heading_along(traj, cur[:, [X, Y]], cur[:, HEADING])  # [A, K, T]
            ext = last_extent(scene)[keep].astype(np.float64)  # [A, 2]
            A, K, T, _ = traj.shape
            # Interpolate the modes at the check times: [A, K, S, 2], heading of the segment in use.
            times = np.concatenate([[0.0], np.asarray(scene.meta.future_times, np.float64)])
            pos = np.concatenate(
                [np.broadcast_to(cur[:, None, None, [X, Y]], (A, K, 1, 2)), traj], axis=2
            )  # [A, K, T+1, 2]
            f = np.interp(self.check_times, times, np.arange(T + 1))
            i0 = np.minimum(np.floor(f).astype(int), T - 1)
            frac = (f - i0)[None, None, :, None]
            xy = pos[:, :, i0] * (1 - frac) + pos[:, :, i0 + 1] * frac
            hd = heading[:, :, i0]  # [A, K, S]
            w = self.scoring
            # Ego boxes grown by the margins (centre shifted by the front/rear difference).
            ego = cands.poses[:, self.check_index]  # [M, S, 3]
            shift = (w.front_margin - w.rear_margin) / 2
            ego_box = np.stack(
                [
                    ego[..., 0] + shift * np.cos(ego[..., 2]),
                    ego[..., 1] + shift * np.sin(ego[..., 2]),
                    ego[..., 2],
                    np.full((M, S), state.length + w.front_margin + w.rear_margin),
                    np.full((M, S), state.width + 2 * w.side_margin),
                ],
                -1,
            )
            r_ego = 0.5 * np.hypot(ego_box[0, 0, 3], ego_box[0, 0, 4])
            onehot = np.eye(C)[cls[keep]]  # [A, C]
            for a0 in range(0, A, _AGENT_CHUNK):
                sl = slice(a0, a0 + _AGENT_CHUNK)
                axy, ah, ae = xy[sl], hd[sl], ext[sl]  # [a, K, S, 2], [a, K, S], [a, 2]
                r = r_ego + 0.5 * np.hypot(ae[:, 0], ae[:, 1])  # [a]
                d2 = ((ego_box[:, :, None, None, :2] - axy.transpose(2, 0, 1, 3)[None]) ** 2).sum(-1)  # [M, S, a, K]
                close = d2 < (r**2)[None, None, :, None]
                hit = np.zeros(close.shape)
                m, s, ai, k = np.nonzero(close)
                if m.size:
                    other = np.concatenate([axy[ai, k, s], ah[ai, k, s, None], ae[ai]], -1)
                    hit[m, s, ai, k] = boxes_overlap(ego_box[m, s], other)
                p_agent = np.minimum((hit * prob[sl][None, None]).sum(-1), 1.0 - 1e-6)  # [M, S, a]
                log_free += np.log1p(-p_agent) @ onehot[sl]
        risk = (1.0 - np.exp(log_free)) @ self.class_weights  # [M, S]
        return risk, {}
