"""Saving and loading lists of Scenes as ``.npz`` shards (the simulated-data format).

A shard holds N scenes, their arrays concatenated along the first axis with per-scene offsets,
plus a JSON list of SceneMeta. Files are written atomically (temp file + rename), and loading
never unpickles anything (``allow_pickle=False``).

Also the commands' output checks (``output_dir``, ``output_file``): every ``--out`` / ``--json`` /
``--plot-dir`` is checked before any work, so a path that cannot be written is a one-line
ConfigError naming the option, not a traceback after the run.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from stopnet.errors import ConfigError, DataFormatError
from stopnet.scene import _DTYPES, Scene, SceneMeta

_FORMAT = "stopnet-scenes-v1"


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temp file in the same folder and an atomic rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        # mkstemp creates 0600 files; give the result the usual permissions (0666 minus umask).
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


# ---------------------------------------------------------------------- output paths of the commands
def _writable_folder(folder: Path) -> str | None:
    """Create ``folder`` if missing; why files cannot be created in it (None when they can: a probe file is made)."""
    if folder.exists() and not folder.is_dir():
        return f"{folder} exists and is not a folder"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".write-check-")
    except OSError as e:
        what = "create files in" if folder.is_dir() else "create the folder"
        return f"cannot {what} {folder} ({e.strerror or e})"
    os.close(fd)
    Path(probe).unlink(missing_ok=True)
    return None


def output_dir(path: str | Path, option: str) -> Path:
    """The output folder ``path`` of command option ``option`` (e.g. "--out"), created if missing.

    Raises:
        ConfigError: naming the option and path when it is an existing file, cannot be created
            (a parent is a file, no permission, /proc) or files cannot be written in it.
    """
    path = Path(path)
    problem = _writable_folder(path)
    if problem:
        raise ConfigError(f"{option} {path}: {problem}")
    return path


def output_file(path: str | Path, option: str) -> Path:
    """The output file ``path`` of command option ``option`` (e.g. "--json"); its folder is created if missing.

    An existing regular file is fine (it is replaced atomically, as the option asks).

    Raises:
        ConfigError: naming the option and path when it is a folder or another non-regular file
            (a device, /proc entry), or its folder cannot be created or written.
    """
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"{option} {path}: is a folder; name a file to write")
    if path.exists() and not path.is_file():
        raise ConfigError(f"{option} {path}: exists and is not a regular file")
    problem = _writable_folder(path.parent)
    if problem:
        raise ConfigError(f"{option} {path}: {problem}")
    return path


def save_scenes(path: str | Path, scenes: list[Scene]) -> None:
    """Write scenes to one ``.npz`` shard atomically."""
    import io

    arrays: dict[str, np.ndarray] = {}
    for name in _DTYPES:
        parts = [getattr(s, name) for s in scenes]
        arrays[name] = np.concatenate(parts, axis=0) if parts else np.zeros((0,), _DTYPES[name][0])
        arrays[f"{name}__len"] = np.array([p.shape[0] for p in parts], np.int64)
    metas = [dataclasses.asdict(s.meta) for s in scenes]
    arrays["__meta__"] = np.frombuffer(json.dumps({"format": _FORMAT, "meta": metas}).encode(), np.uint8)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def load_scenes(path: str | Path) -> list[Scene]:
    """Read a shard written by ``save_scenes``; raise DataFormatError naming the file if it is bad."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            header = json.loads(bytes(z["__meta__"]).decode())
            if header.get("format") != _FORMAT:
                raise DataFormatError(f"{path}: not a {_FORMAT} shard (format {header.get('format')!r})")
            data = {name: z[name] for name in _DTYPES}
            lens = {name: z[f"{name}__len"] for name in _DTYPES}
    except DataFormatError:
        raise
    except (OSError, KeyError, ValueError, zipfile.BadZipFile, EOFError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DataFormatError(f"{path}: cannot read scene shard ({type(e).__name__}: {e})") from e
    metas = header["meta"]
    scenes = []
    offsets = {name: np.concatenate([[0], np.cumsum(lens[name])]) for name in _DTYPES}
    for k, m in enumerate(metas):
        fields = {name: data[name][offsets[name][k] : offsets[name][k + 1]] for name in _DTYPES}
        m = dict(m)
        m["future_times"] = tuple(m["future_times"])
        m["origin_xy"] = tuple(m["origin_xy"])
        scenes.append(Scene(**fields, meta=SceneMeta(**m)))
    return scenes
