"""Real-data loaders: Waymo Open Motion, Argoverse 2 motion forecasting, ETH/UCY, DUT.

``load_logs(path)`` reads any supported file or folder into ``Log`` objects (a whole recorded
scene over time); ``load_scenes(path, config)`` cuts each log at its own current index into a
world-frame ``Scene``. Formats are detected by content first, then by file name:

| format                         | detected by                                   | reader                        |
| ------------------------------ | --------------------------------------------- | ----------------------------- |
| WOMD Scenario TFRecord         | a TFRecord header with a valid length CRC, or | ``womd.load_womd``            |
|                                | a name containing ``.tfrecord``               |                               |
| AV2 motion-forecasting scenario| parquet magic ``PAR1`` or ``.parquet``; a     | ``av2.load_av2``              |
|                                | folder with one ``scenario_*.parquet``        |                               |
| ETH/UCY 4-column text          | ``.txt``                                      | ``eth_ucy.load_4col``         |
| DUT vehicle-crowd clip (10 Hz) | ``*_traj_ped_filtered.csv`` (or ``_veh_``)    | ``dut.load_dut_clip``         |

A folder is searched recursively for these files (AV2 map jsons, READMEs and other files are
skipped; a DUT clip is read once, from its pedestrian csv). Anything else, or a corrupt, truncated or empty file, raises ``DataFormatError`` naming
the file. For the ETH/UCY benchmark windows use ``eth_ucy.load_eth_ucy``.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from stopnet.config import DataConfig
from stopnet.data.log import Log
from stopnet.errors import DataFormatError, SceneError
from stopnet.scene import Scene

__all__ = ["Log", "detect_format", "load_logs", "load_scenes", "supported_files"]

_PARQUET_MAGIC = b"PAR1"


def detect_format(path: str | Path) -> str:
    """ "womd", "av2", "eth_ucy" or "dut" for a file or AV2 scenario folder; DataFormatError otherwise."""
    from stopnet.data.tfrecord import looks_like_tfrecord

    path = Path(path)
    if path.is_dir():
        if list(path.glob("scenario_*.parquet")):
            return "av2"
        raise DataFormatError(f"{path}: a folder, but not an AV2 scenario folder (no scenario_*.parquet)")
    try:
        with open(path, "rb") as f:
            head = f.read(12)
    except OSError as e:
        raise DataFormatError(f"{path}: cannot open ({e.strerror})") from None
    if not head:
        raise DataFormatError(f"{path}: the file is empty")
    if looks_like_tfrecord(head):
        return "womd"
    if head.startswith(_PARQUET_MAGIC):
        return "av2"
    name = path.name.lower()
    if ".tfrecord" in name:
        return "womd"
    if name.endswith(".parquet"):
        return "av2"
    if name.endswith(".txt"):
        return "eth_ucy"
    if name.endswith(("_traj_ped_filtered.csv", "_traj_veh_filtered.csv")):
        return "dut"
    if name.endswith(".json"):
        raise DataFormatError(f"{path}: a JSON file on its own is not a scenario (pass the AV2 scenario folder)")
    raise DataFormatError(
        f"{path}: unknown data format (expected a WOMD Scenario TFRecord, an AV2 scenario parquet or folder, "
        "an ETH/UCY 4-column .txt, or a DUT *_traj_ped_filtered.csv)"
    )


def _readers() -> dict[str, Callable[[Path], list[Log]]]:
    from stopnet.data import av2, dut, eth_ucy, womd

    return {
        "womd": womd.load_womd,
        "av2": lambda p: [av2.load_av2(p)],
        "eth_ucy": lambda p: [eth_ucy.load_4col(p)],
        "dut": lambda p: [dut.load_dut_clip(dut.dut_clip_files(p)[0])],
    }


def supported_files(folder: str | Path) -> list[Path]:
    """Every loadable input under ``folder`` (recursive, sorted): TFRecords, AV2 scenario folders, .txt,
    DUT pedestrian csvs (one per clip)."""
    folder = Path(folder)
    found: list[Path] = []
    for p in sorted(folder.rglob("*")):
        name = p.name.lower()
        skip = name.startswith("readme") or name.endswith("_ratio_pixel2meter.txt")  # DUT's video scales
        if p.is_file() and (".tfrecord" in name or name.endswith(".txt")) and not skip:
            found.append(p)
        elif p.is_file() and name.endswith("_traj_ped_filtered.csv"):
            found.append(p)
        elif p.is_file() and name.startswith("scenario_") and name.endswith(".parquet"):
            found.append(p.parent)
    return sorted(set(found))


def load_logs(path: str | Path) -> list[Log]:
    """Read a supported file, an AV2 scenario folder, or every supported file under a folder.

    Raises:
        DataFormatError: naming the file for a missing path, an unknown format, or a corrupt,
            truncated, empty or wrong-format file.
    """
    path = Path(path)
    if not path.exists():
        raise DataFormatError(f"{path}: no such file or folder")
    if path.is_dir() and not list(path.glob("scenario_*.parquet")):
        files = supported_files(path)
        if not files:
            raise DataFormatError(f"{path}: no supported data files in this folder")
        return [log for f in files for log in load_logs(f)]
    return _readers()[detect_format(path)](path)


def load_scenes(path: str | Path, config: DataConfig) -> list[Scene]:
    """World-frame Scenes, one per log, each cut at the log's own current index.

    Raises:
        DataFormatError: as ``load_logs``, and when a log's own current index gives no valid Scene
            (e.g. its ego is not observed then), naming the file.
        ConfigError: the config's strides are not whole multiples of a log's time step.
    """
    scenes = []
    for log in load_logs(path):
        try:
            scenes.append(log.scene_at(log.current_index, config))
        except SceneError as e:
            raise DataFormatError(
                f"{log.where}: no valid scene at its current index {log.current_index}: {e}"
            ) from None
    return scenes
