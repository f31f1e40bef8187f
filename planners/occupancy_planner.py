"""Occupancy-aware planner: candidates scored by the predicted occupancy under the ego footprint.

At each check time the ego box (grown by safety margins) of every candidate is covered with
points no farther apart than one occupancy cell; every point looks up, through
``stopnet.grid.Grid``, the predicted occupancy of each class at the prediction step nearest in
time. A candidate's risk at that time is the largest class-weighted occupancy under its
footprint (pedestrians weigh more), summed over the classes, each class's taken over the two
prediction steps around that time (the grids are 0.6 s apart: at 10 m/s the ego moves 6 m between
them while a crossing pedestrian moves 1.2 m, so one nearest step alone misses a pedestrian who is
beside the ego's path at both steps and in it between; ``ped_group`` seed 1000 with the oracle
drove into one that way) and over the steps within the class's time margin
(``ScoringConfig.time_margin``: for pedestrians a time gap, not only a space gap), each
probability first passed through the scoring config's soft threshold
(``ScoringConfig.calibrated``: low, diffuse probabilities count as none). The
footprint starts just behind the ego's centre (``ScoringConfig.rear_margin``). The work is M
candidates x S check times x P footprint points x C classes lookups: it reads only the grids,
never the agents, so its cost does not depend on how many agents the scene holds.

Vehicle cells that the ego's current box touches are not counted (``ScoringConfig.own_box_classes``):
the output grids are ego-free by contract, but a learned model can still put vehicle mass on the
ego itself (the ``crowd`` models give p ~ 0.9 there when the ego is slow or standing, spilling into
the cells along the box's edges, which the side and front margins of a standing ego reach); a
vehicle that enters them later drives into a standing ego from the side or behind (the ego's check
of the footprint ahead of it is unaffected). Pedestrian cells there still count: StopNet fills that
grid from the pedestrians' own trajectory modes, with no self-occupancy, and a pedestrian walking
into a standing ego can only be avoided by moving off (``follow`` seed 58, see
docs/closed_loop.md).

Predictions without occupancy (trajectory-only models) are first rendered into grids with
``stopnet.occupancy.trajectories_to_occupancy`` (the ego's own modes left out); that step does
scale with the agents and is timed separately as "convert".
"""

from __future__ import annotations

import time

import numpy as np

from planners.base import EgoState
from planners.candidates import Candidates
from planners.scoring import CandidatePlanner
from stopnet.errors import PredictionError
from stopnet.geometry import footprint_points, place_points, point_box_distance
from stopnet.occupancy import trajectories_to_occupancy
from stopnet.prediction import Prediction
from stopnet.scene import Scene


def prediction_occupancy(scene: Scene, prediction: Prediction, data_config) -> np.ndarray:
    """float32 [C, T, H, W]: the prediction's occupancy, rendered from its trajectories if it has none.

    When rendering, the ego's own modes are left out (the ego must not avoid itself).
    """
    if prediction.occupancy is not None:
        return prediction.occupancy
    if prediction.trajectories is None:
        raise PredictionError(f"prediction for scene {scene.meta.scene_id!r} has neither occupancy nor trajectories")
    probs = prediction.probabilities.copy()
    probs[scene.agent_is_ego] = 0.0
    return trajectories_to_occupancy(scene, prediction.trajectories, probs, data_config, stddevs=prediction.stddevs)


def own_box_cells(grid, state: EgoState) -> np.ndarray:
    """bool [H * W]: the cells the ego's current box touches (centre within half a cell diagonal of it).

    Only a window of cells around the ego is measured, so the cost does not grow with the grid.
    """
    own_box = np.array([*state.xy, state.heading, state.length, state.width])
    reach = 0.5 * np.hypot(state.length, state.width) + grid.cell_m
    ci, cj, _ = grid.cell_of(np.asarray(state.xy, np.float64))
    k = int(np.ceil(reach / grid.cell_m))
    rows = np.clip(np.arange(ci - k, ci + k + 1), 0, grid.size - 1)
    cols = np.clip(np.arange(cj - k, cj + k + 1), 0, grid.size - 1)
    ii, jj = np.meshgrid(rows, cols, indexing="ij")
    near = point_box_distance(grid.center_of(ii, jj), own_box) <= grid.cell_m * np.sqrt(0.5)
    mask = np.zeros(grid.size * grid.size, bool)
    mask[ii[near] * grid.size + jj[near]] = True
    return mask


class OccupancyPlanner(CandidatePlanner):
    """Scores candidates by the predicted occupancy under the ego footprint (see the module docstring)."""

    name = "occupancy"
    emergency_fallback = True

    def collision_risk(
        self, scene: Scene, prediction: Prediction | None, cands: Candidates, state: EgoState
    ) -> tuple[np.ndarray, dict[str, float]]:
        if prediction is None:
            raise PredictionError(
                f"the occupancy planner needs a prediction (scene {scene.meta.scene_id!r}); use no_prediction without one"
            )
        t0 = time.perf_counter()
        occ = prediction_occupancy(scene, prediction, self.data_config)
        t1 = time.perf_counter()
        grid = self.data_config.occupancy_grid
        C, T, H, W = occ.shape
        if (H, W) != grid.shape or C != len(self.class_weights):
            raise PredictionError(
                f"occupancy of shape {occ.shape} does not match the planner's grid {grid.shape} and {len(self.class_weights)} classes"
            )
        w = self.scoring
        pts = footprint_points(
            state.length, state.width, grid.cell_m, w.front_margin, w.rear_margin, w.side_margin
        )  # [P, 2]
        xy = place_points(pts.astype(np.float32), cands.poses[:, self.check_index].astype(np.float32))  # [M, S, P, 2]
        flat, inside = grid.flat_index(xy)  # [M, S, P]
        names = self.data_config.occupancy_class_names
        own = own_box_cells(grid, state)[flat] if set(w.own_box_classes) & set(names) else None  # [M, S, P]
        flat_occ = occ.reshape(C, T * H * W)
        risk = np.zeros(flat.shape[:2], np.float64)
        for c in range(C):  # C is 2 or 3
            risk_c = np.zeros(flat.shape[:2], np.float32)
            for step in self.check_steps(scene.meta.future_times, w.time_margin.get(names[c], 0.0)):  # [S] each
                idx = step[None, :, None] * (H * W) + flat  # [M, S, P] into one class's [T * H * W]
                r = w.calibrated(np.take(flat_occ[c], idx), self.class_weights[c])
                if own is not None and names[c] in w.own_box_classes:
                    r[own] = 0.0
                risk_c = np.maximum(risk_c, np.where(inside, r, 0.0).max(-1))  # [M, S]
            risk += risk_c
        return risk, {"convert": t1 - t0, "lookup": time.perf_counter() - t1}
