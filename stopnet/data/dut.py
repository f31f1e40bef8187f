"""DUT vehicle-crowd interaction dataset (Yang et al., IV 2019): drone-view clips -> 10 Hz ``Log``s.

Layout (``shared/data/dut_vci``): ``trajectories_filtered/<clip>_traj_ped_filtered.csv`` with
header ``id,frame,label,x_est,y_est,vx_est,vy_est`` and ``<clip>_traj_veh_filtered.csv`` with
``id,frame,label,x_est,y_est,psi_est,vel_est``; metres, m/s, rad, one local frame per clip,
``frame`` the video frame at 23.98 fps (every frame annotated, Kalman/EKF-smoothed by the authors).

What becomes what (one ``Log`` per clip, scene id the clip name, ``source`` "dut"):

* Time: frame ``f`` is at ``(f - f0) / 23.98`` s, ``f0`` the clip's first frame. The log's steps
  are ``k * dt`` (default 0.1 s, the model's time base); every column is linearly interpolated
  between the two bracketing video frames (``stopnet.data.resample``, consecutive frames only:
  a track is valid from its first to its last frame, never extrapolated; a missing frame
  would leave the grid times around it invalid).
* Pedestrians: PEDESTRIAN, velocity the authors' ``vx_est, vy_est``; heading the direction of
  that velocity while faster than 0.2 m/s, else the last such heading (0 before it first moves).
* Vehicles: VEHICLE, heading ``psi_est``, velocity ``vel_est * (cos psi, sin psi)``; track id
  ``VEHICLE_ID_OFFSET + id`` (pedestrian and vehicle ids overlap in the files).
* Extents: the files have none, so ``stopnet.data.log.DEFAULT_EXTENTS`` apply (car 4.5 x 2.0 m,
  pedestrian 0.6 x 0.6 m). Accelerations are finite differences of the 10 Hz velocities.
* No ego (drone view), no map and no traffic lights (the dataset ships none; ``ratios/`` only
  holds the pixel-per-metre scale of the video).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from stopnet.data.log import Log, build_states, heading_from_motion, no_map_fields
from stopnet.data.resample import resample_tracks, time_grid
from stopnet.errors import DataFormatError
from stopnet.types import AgentType

DUT_FPS = 23.98  # [1/s] video frame rate of every clip
VEHICLE_ID_OFFSET = 100_000  # vehicle track id = offset + the file's id
MIN_HEADING_SPEED = 0.2  # [m/s] below this a pedestrian keeps its last heading
PED_SUFFIX = "_traj_ped_filtered.csv"
VEH_SUFFIX = "_traj_veh_filtered.csv"
_HEADERS = {
    PED_SUFFIX: ("id", "frame", "label", "x_est", "y_est", "vx_est", "vy_est"),
    VEH_SUFFIX: ("id", "frame", "label", "x_est", "y_est", "psi_est", "vel_est"),
}


def read_dut_csv(path: str | Path) -> np.ndarray:
    """Rows float64 [N, 6] of one DUT csv: id, frame and the four value columns of its header.

    Raises:
        DataFormatError: naming the file for an unreadable file, a header other than the
            pedestrian / vehicle one, a row with the wrong field count, a non-numeric or
            non-finite value, or no rows.
    """
    path = Path(path)
    suffix = next((s for s in _HEADERS if path.name.endswith(s)), None)
    if suffix is None:
        raise DataFormatError(
            f"{path}: not a DUT trajectory file (expected a name ending {PED_SUFFIX} or {VEH_SUFFIX})"
        )
    try:
        with open(path, newline="", encoding="utf-8") as f:
            lines = list(csv.reader(f))
    except (OSError, UnicodeDecodeError) as e:
        raise DataFormatError(f"{path}: cannot read as a csv file ({e})") from None
    want = _HEADERS[suffix]
    if not lines or tuple(c.strip() for c in lines[0]) != want:
        got = ",".join(lines[0])[:80] if lines else "nothing"
        raise DataFormatError(f"{path}: header must be {','.join(want)}, got {got!r}")
    body = [(n, r) for n, r in enumerate(lines[1:], 2) if r]
    if not body:
        raise DataFormatError(f"{path}: the file has a header but no rows")
    rows = np.empty((len(body), 6), np.float64)
    for i, (n, r) in enumerate(body):
        if len(r) != len(want):
            raise DataFormatError(f"{path}: line {n} has {len(r)} fields, expected {len(want)}")
        try:
            rows[i] = [float(r[0]), float(r[1]), *(float(v) for v in r[3:])]
        except ValueError:
            raise DataFormatError(f"{path}: line {n} is not numeric: {','.join(r)[:60]!r}") from None
    if not np.isfinite(rows).all():
        raise DataFormatError(f"{path}: line {int(np.flatnonzero(~np.isfinite(rows).all(1))[0]) + 2} has a NaN/inf")
    if (rows[:, :2] != np.round(rows[:, :2])).any():
        raise DataFormatError(f"{path}: id and frame must be integers")
    return rows


def load_dut_clip(ped_csv: str | Path, dt: float = 0.1) -> Log:
    """The Log of one clip from its pedestrian csv (and the vehicle csv beside it, if present)."""
    ped_csv = Path(ped_csv)
    clip = ped_csv.name.removesuffix(PED_SUFFIX)
    veh_csv = ped_csv.with_name(clip + VEH_SUFFIX)
    ped = read_dut_csv(ped_csv)
    veh = read_dut_csv(veh_csv) if veh_csv.is_file() else np.zeros((0, 6))
    # One value layout for both kinds: x, y, vx, vy, heading (nan for pedestrians: derived later).
    speed, psi = veh[:, 5], veh[:, 4]
    veh_vals = np.column_stack([veh[:, 2:4], speed * np.cos(psi), speed * np.sin(psi), psi])
    ped_vals = np.column_stack([ped[:, 2:6], np.zeros(len(ped))])
    ped_ids, ped_track = np.unique(ped[:, 0].astype(np.int64), return_inverse=True)
    veh_ids, veh_track = np.unique(veh[:, 0].astype(np.int64), return_inverse=True)
    track = np.concatenate([ped_track, veh_track + len(ped_ids)])
    frames = np.concatenate([ped[:, 1], veh[:, 1]])
    t = (frames - frames.min()) / DUT_FPS
    grid = time_grid(0.0, float(t.max()), dt)
    vals, valid = resample_tracks(
        t, track, np.concatenate([ped_vals, veh_vals]), grid, max_gap=1.5 / DUT_FPS, angle_cols=(4,), where=str(ped_csv)
    )
    agent_type = np.array([AgentType.PEDESTRIAN] * len(ped_ids) + [AgentType.VEHICLE] * len(veh_ids), np.int8)
    is_ped = agent_type == AgentType.PEDESTRIAN
    velocity = vals[..., 2:4]
    ped_heading = heading_from_motion(velocity * dt, valid, min_step=MIN_HEADING_SPEED * dt)
    heading = np.where(is_ped[:, None], ped_heading, vals[..., 4])
    S = len(grid)
    return Log(
        times=grid,
        states=build_states(vals[..., :2], valid, agent_type, dt, heading=heading, velocity=velocity),
        valid=valid,
        agent_type=agent_type,
        agent_id=np.concatenate([ped_ids, VEHICLE_ID_OFFSET + veh_ids]).astype(np.int64),
        ego_index=None,
        **no_map_fields(S),
        source="dut",
        scene_id=clip,
        current_index=min(10, S - 1),
        dt=float(dt),
        extra={"path": str(ped_csv), "first_frame": int(frames.min()), "fps": DUT_FPS},
    ).validate()


def dut_clip_files(path: str | Path) -> list[Path]:
    """The pedestrian csv of every clip under ``path`` (the dataset folder, its
    ``trajectories_filtered/``, or one clip's csv), sorted by clip name."""
    path = Path(path)
    if path.is_file():
        if path.name.endswith(VEH_SUFFIX):
            path = path.with_name(path.name.removesuffix(VEH_SUFFIX) + PED_SUFFIX)
        return [path]
    files = sorted(path.rglob("*" + PED_SUFFIX))
    if not files:
        raise DataFormatError(f"{path}: no DUT clip files (*{PED_SUFFIX})")
    return files


def load_dut(path: str | Path, dt: float = 0.1) -> list[Log]:
    """One Log per clip under ``path`` (see ``dut_clip_files``), resampled to ``dt`` [s].

    Raises:
        DataFormatError: a missing path, no clip files, or a bad file (``read_dut_csv``).
    """
    if not Path(path).exists():
        raise DataFormatError(f"{path}: no such file or folder")
    return [load_dut_clip(f, dt) for f in dut_clip_files(path)]
