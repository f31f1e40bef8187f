"""ETH/UCY pedestrian crowds: the 4-column Social-GAN files and the Social-GAN window protocol.

A file holds rows ``frame_id ped_id x y`` (tab or space separated, no header). One ``Log`` per
file: its steps are the file's unique frame ids, sorted (consecutive *annotated* frames, as
Social-GAN counts them, not frame_id + 10), 0.4 s apart; one track per pedestrian, type
PEDESTRIAN, extent 0.6 x 0.6 m, velocity and acceleration by finite differences, heading the
direction of the last displacement (kept while standing, 0 before the first move); no ego, no
map. Positions are rounded to 4 decimals, as Social-GAN's loader does.

``load_eth_ucy`` cuts the benchmark windows (see its docstring).

``load_4col_resampled`` reads the same files onto another time base (the model's 0.1 s) for
training with simulated scenes: time from the video frame ids (``frame_seconds``), positions
linearly interpolated between consecutive annotations (``stopnet.data.resample``), never
extrapolated past a track's first or last annotation nor across a gap in its annotations.
``benchmark_test_files`` names the files some leave-one-out fold tests on.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stopnet.config import DataConfig, data_preset
from stopnet.data.log import Log, build_states, no_map_fields
from stopnet.data.resample import resample_tracks, time_grid
from stopnet.errors import ConfigError, DataFormatError
from stopnet.scene import Scene
from stopnet.types import AgentType

ETH_UCY_DT = 0.4  # [s] one benchmark step (2.5 Hz)
SPLITS = ("train", "val", "test")
FRAME_SECONDS = 0.04  # [s] per video frame id (25 fps: annotations every 10 frames = 0.4 s)
# biwi_eth.txt was resampled every 10 frames of a 15 fps video (annotated every 6 = 0.4 s; see
# shared/data/eth_ucy/README.md): one of its steps is 0.667 s, not 0.4 s.
FRAME_SECONDS_BY_FILE = {"biwi_eth": 0.4 / 6}


def read_4col(path: str | Path) -> np.ndarray:
    """Rows float64 [N, 4] (frame_id, ped_id, x, y) of a 4-column file.

    Raises:
        DataFormatError: naming the file for an unreadable or empty file, a row without exactly 4
            numeric fields, non-finite values, or a pedestrian listed twice in one frame.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise DataFormatError(f"{path}: cannot read as a text file ({e})") from None
    lines = [(n, line.split()) for n, line in enumerate(text.splitlines(), 1) if line.strip()]
    if not lines:
        raise DataFormatError(f"{path}: the file is empty (expected rows 'frame_id ped_id x y')")
    rows = np.empty((len(lines), 4), np.float64)
    for i, (n, parts) in enumerate(lines):
        if len(parts) != 4:
            raise DataFormatError(f"{path}: line {n} has {len(parts)} columns, expected 4 (frame_id ped_id x y)")
        try:
            rows[i] = [float(p) for p in parts]
        except ValueError:
            raise DataFormatError(f"{path}: line {n} is not numeric: {' '.join(parts)[:60]!r}") from None
    bad = ~np.isfinite(rows).all(1)
    if bad.any():
        raise DataFormatError(f"{path}: line {lines[int(np.flatnonzero(bad)[0])][0]} has a NaN/inf value")
    if (rows[:, 1] != np.round(rows[:, 1])).any():
        raise DataFormatError(f"{path}: ped_id values must be integers (e.g. 1.0)")
    return rows


def load_4col(path: str | Path) -> Log:
    """One Log for a 4-column file (see the module docstring); current_index is step 7 (the
    first benchmark window's t = 0) or the last step of a shorter file."""
    path = Path(path)
    rows = read_4col(path)
    frames, step = np.unique(rows[:, 0], return_inverse=True)
    peds, track = np.unique(rows[:, 1].astype(np.int64), return_inverse=True)
    A, S = len(peds), len(frames)
    flat = track * S + step
    if len(np.unique(flat)) != len(flat):
        u, c = np.unique(flat, return_counts=True)
        a, s = divmod(int(u[c > 1][0]), S)
        raise DataFormatError(f"{path}: pedestrian {peds[a]} appears twice in frame {frames[s]:g}")
    xy = np.zeros((A, S, 2), np.float64)
    xy[track, step] = np.round(rows[:, 2:4], 4)
    valid = np.zeros((A, S), bool)
    valid[track, step] = True
    times = np.arange(S, dtype=np.float64) * ETH_UCY_DT
    extra = {"path": str(path), "first_frame": float(frames[0])}
    return _pedestrian_log(path, times, xy, valid, peds, ETH_UCY_DT, current_index=7, extra=extra)


def _pedestrian_log(
    path: Path,
    times: np.ndarray,
    xy: np.ndarray,
    valid: np.ndarray,
    peds: np.ndarray,
    dt: float,
    current_index: int,
    extra: dict,
) -> Log:
    """A Log of pedestrian tracks alone: ``xy`` [A, S, 2] where ``valid`` [A, S], ids ``peds`` [A]."""
    agent_type = np.full(len(peds), AgentType.PEDESTRIAN, np.int8)
    S = len(times)
    return Log(
        times=times,
        states=build_states(xy, valid, agent_type, dt),
        valid=valid,
        agent_type=agent_type,
        agent_id=peds.astype(np.int64),
        ego_index=None,
        **no_map_fields(S),
        source="eth_ucy",
        scene_id=path.stem,
        current_index=min(current_index, S - 1),
        dt=float(dt),
        extra=extra,
    ).validate()


def frame_seconds(path: str | Path) -> float:
    """Seconds per frame id of a 4-column file: 0.04 s, except biwi_eth's 1/15 s (its true rate)."""
    return FRAME_SECONDS_BY_FILE.get(Path(path).stem, FRAME_SECONDS)


def load_4col_resampled(path: str | Path, dt: float = 0.1) -> Log:
    """One Log of a 4-column file on the time base ``dt`` [s] (module docstring).

    Step k is at ``k * dt`` s after the file's first frame (frame id ``f`` is at
    ``(f - f0) * frame_seconds(path)``). A pedestrian is valid at step k only between two of its
    annotations at most 1.5 annotation intervals apart (the file's most common step between
    frame ids, 10 frames = 0.4 s), where its position is linear in time; exactly at an annotation
    it is the annotated position (rounded to 4 decimals as ``load_4col``). Velocity and
    acceleration are finite differences at ``dt``, heading the direction of motion (kept while
    standing), extent 0.6 x 0.6 m; no ego, no map; current index step 10 (or the last step).
    """
    path = Path(path)
    rows = read_4col(path)
    peds, track = np.unique(rows[:, 1].astype(np.int64), return_inverse=True)
    sec = frame_seconds(path)
    t = (rows[:, 0] - rows[:, 0].min()) * sec
    frames = np.unique(rows[:, 0])
    steps, counts = np.unique(np.diff(frames), return_counts=True)
    interval = float(steps[np.argmax(counts)]) * sec if steps.size else dt  # [s] between annotations
    grid = time_grid(0.0, float(t.max()), dt)
    xy, valid = resample_tracks(t, track, np.round(rows[:, 2:4], 4), grid, max_gap=1.5 * interval, where=str(path))
    extra = {"path": str(path), "first_frame": float(frames[0]), "annotation_interval_s": interval}
    return _pedestrian_log(path, grid, xy, valid, peds, dt, current_index=10, extra=extra)


def benchmark_test_files(data_dir: str | Path) -> list[str]:
    """Stems of the files in any ``<data_dir>/<scene>/test/`` folder (what the leave-one-out folds test on)."""
    return sorted({p.stem for p in Path(data_dir).glob("*/test/*.txt")})


def window_scenes(log: Log, config: DataConfig, min_peds: int = 2) -> list[Scene]:
    """The Social-GAN windows of one log.

    A window spans the frames from the first history step to the last future step of ``config``
    (8 + 12 = 20 consecutive frames for the ``eth_ucy`` preset), and starts at every frame (stride
    one). A pedestrian counts only if present at every frame of the window; windows with fewer
    than ``min_peds`` such pedestrians are skipped. Each window is a world-frame Scene holding just
    those pedestrians (scene id ``<file stem>@<step of t = 0>``).
    """
    hist_stride = log._stride(config.history_dt, "history_dt")
    back = (config.history_steps - 1) * hist_stride
    ahead = max(log._stride(t, "future time") for t in config.future_times)
    length = back + ahead + 1  # frames per window
    if log.num_steps < length:
        return []
    counts = np.concatenate([np.zeros((log.num_agents, 1), np.int64), np.cumsum(log.valid, axis=1)], axis=1)
    full = (counts[:, length:] - counts[:, :-length]) == length  # [A, windows]: present at all frames
    starts = np.flatnonzero(full.sum(0) >= min_peds)
    return [log.scene_at(int(s) + back, config, agents=np.flatnonzero(full[:, s])) for s in starts]


def load_eth_ucy(
    data_dir: str | Path,
    scene: str,
    split: str,
    config: DataConfig | None = None,
    min_peds: int = 2,
) -> list[Scene]:
    """Social-GAN benchmark windows of ``<data_dir>/<scene>/<split>/*.txt`` (files in name order).

    The protocol (Gupta et al. 2018, ``sgan/data/trajectories.py``): 8 observed + 12 predicted
    steps at 0.4 s, windows of 20 consecutive annotated frames with stride 1, a pedestrian counts
    only when present at all 20 frames, and a window needs at least 2 of them. Social-GAN writes
    the last rule as ``num_peds_considered > min_ped`` with ``min_ped=1``, i.e. the same "at least
    2"; ``min_peds`` here is that count.

    Args:
        data_dir: a folder laid out like ``shared/data/eth_ucy`` (scene/{train,val,test}/*.txt).
        scene: the held-out scene folder ("eth", "hotel", "univ", "zara1", ...).
        split: "train", "val" or "test".
        config: window sizes; default the ``eth_ucy`` preset.
        min_peds: fewest fully observed pedestrians a window needs.

    Returns:
        World-frame Scenes (meta.has_ego False), in file order then window order.

    Raises:
        ConfigError: unknown split; DataFormatError: a missing folder, no .txt files, or a bad file.
    """
    if split not in SPLITS:
        raise ConfigError(f"ETH/UCY split must be one of {SPLITS}, got {split!r}")
    config = data_preset("eth_ucy") if config is None else config
    folder = Path(data_dir) / scene / split
    if not folder.is_dir():
        raise DataFormatError(f"{folder}: no such ETH/UCY split folder (expected <data_dir>/<scene>/<split>/*.txt)")
    files = sorted(folder.glob("*.txt"))
    if not files:
        raise DataFormatError(f"{folder}: no 4-column .txt files")
    return [s for f in files for s in window_scenes(load_4col(f), config, min_peds)]
