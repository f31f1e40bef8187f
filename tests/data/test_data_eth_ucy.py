"""ETH/UCY: the Social-GAN window protocol on a hand-written file, and the real benchmark counts."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from stopnet.config import data_preset
from stopnet.data import load_logs
from stopnet.data.eth_ucy import load_4col, load_eth_ucy, window_scenes
from stopnet.errors import ConfigError, DataFormatError
from stopnet.scene import HEADING, LENGTH, VX, WIDTH, X, Y
from stopnet.types import AgentType

# 22 annotated frames; ids step by 10 except a jump 100 -> 150 (the protocol counts annotated
# frames, so that is still one step). Pedestrian p is present over frame indices PRESENT[p].
FRAME_IDS = [10 * i for i in range(11)] + [150 + 10 * i for i in range(11)]
PRESENT = {
    1: range(0, 22),
    2: range(0, 20),
    3: range(1, 22),
    4: [*range(0, 10), *range(11, 22)],
    5: range(2, 22),
    6: range(0, 22),
}


def _position(p: int, k: int) -> tuple[float, float]:
    if p == 6:  # stands still from frame 5 on, after walking along +y
        return 0.0, float(min(k, 5))
    return float(k) + 0.5 * p, float(p)  # walks along +x, 1 m per frame


def write_tiny(folder: Path, name: str = "tiny.txt") -> Path:
    rows = [(FRAME_IDS[k], p, *_position(p, k)) for k in range(22) for p in PRESENT if k in PRESENT[p]]
    path = folder / name
    path.write_text("".join(f"{f:.1f}\t{p:.1f}\t{x:.2f}\t{y:.2f}\n" for f, p, x, y in rows))
    return path


def test_tiny_file_windows(tmp_path):
    log = load_4col(write_tiny(tmp_path))
    assert log.num_steps == 22 and log.num_agents == 6 and log.current_index == 7
    np.testing.assert_allclose(np.diff(log.times), 0.4)
    scenes = window_scenes(log, data_preset("eth_ucy"))
    # Windows of 20 frames start at 0, 1, 2. Fully present: start 0 -> 1, 2, 6; start 1 -> 1, 3, 6;
    # start 2 -> 1, 3, 5, 6. Pedestrian 4 misses frame 10, so it never counts.
    assert [s.agent_id.tolist() for s in scenes] == [[1, 2, 6], [1, 3, 6], [1, 3, 5, 6]]
    assert [s.meta.scene_id for s in scenes] == ["tiny@7", "tiny@8", "tiny@9"]
    assert [len(window_scenes(log, data_preset("eth_ucy"), min_peds=k)) for k in (3, 4, 5)] == [3, 1, 0]
    s = scenes[1]
    assert s.history_steps == 8 and s.future_steps == 12 and s.meta.future_times[-1] == pytest.approx(4.8)
    assert s.agent_history_valid.all() and s.agent_future_valid.all()
    # Pedestrian 1 in the window starting at frame 1: history frames 1..8, future 9..20.
    np.testing.assert_allclose(s.agent_history[0, :, X], np.arange(1, 9) + 0.5)
    np.testing.assert_allclose(s.agent_future[0, :, 0], np.arange(9, 21) + 0.5)
    np.testing.assert_allclose(s.agent_history[0, :, VX], 1 / 0.4, rtol=1e-6)
    np.testing.assert_allclose(s.agent_history[0, :, HEADING], 0.0, atol=1e-7)
    # Pedestrian 6 walked along +y until frame 5, then stood: it keeps heading pi/2.
    np.testing.assert_allclose(s.agent_history[2, :, HEADING], np.pi / 2, rtol=1e-6)
    np.testing.assert_allclose(s.agent_history[2, -1, Y], 5.0)
    assert (s.agent_history[..., [LENGTH, WIDTH]] == np.float32(0.6)).all()
    assert (s.agent_type == AgentType.PEDESTRIAN).all() and not s.meta.has_ego and not s.agent_is_ego.any()
    assert s.meta.frame == "world" and s.meta.history_dt == pytest.approx(0.4)


def test_load_eth_ucy_layout(tmp_path):
    split = tmp_path / "myscene" / "test"
    split.mkdir(parents=True)
    write_tiny(split, "a.txt")
    write_tiny(split, "b.txt")
    scenes = load_eth_ucy(tmp_path, "myscene", "test")
    assert [s.meta.scene_id for s in scenes] == ["a@7", "a@8", "a@9", "b@7", "b@8", "b@9"]
    with pytest.raises(ConfigError, match="split must be one of"):
        load_eth_ucy(tmp_path, "myscene", "testing")
    with pytest.raises(DataFormatError, match="no such ETH/UCY split folder"):
        load_eth_ucy(tmp_path, "other", "test")
    assert [log.scene_id for log in load_logs(split)] == ["a", "b"]


@pytest.mark.parametrize(
    "line, message",
    [
        ("10\t1.0\t2.0\n", "line 2 has 3 columns, expected 4"),
        ("10\t1.0\tabc\t2.0\n", "line 2 is not numeric"),
        ("10\t1.0\tnan\t2.0\n", "line 2 has a NaN/inf"),
        ("10\t1.5\t1.0\t2.0\n", "ped_id values must be integers"),
        ("0\t1.0\t5.0\t5.0\n", "pedestrian 1 appears twice in frame 0"),
    ],
)
def test_bad_rows(tmp_path, line, message):
    path = tmp_path / "bad.txt"
    path.write_text("0\t1.0\t1.0\t1.0\n" + line)
    with pytest.raises(DataFormatError, match=f"bad.txt: {message}"):
        load_4col(path)


def test_empty_file(tmp_path):
    path = tmp_path / "empty.txt"
    path.write_text("\n\n")
    with pytest.raises(DataFormatError, match="empty.txt: the file is empty"):
        load_4col(path)


# Per fold: (test windows, pedestrian trajectories in them). The trajectory counts for eth,
# hotel and zara1 (181, 1053, 2253) equal the Social-GAN-protocol test sample counts quoted in
# google/next-prediction issue #42; the window counts (and univ) are this loader's own output,
# pinned here (no published window count was found to check them against).
TEST_COUNTS = {"eth": (70, 181), "hotel": (301, 1053), "univ": (947, 24334), "zara1": (602, 2253)}


@pytest.mark.parametrize("scene", sorted(TEST_COUNTS))
def test_benchmark_test_split_counts(shared_data, scene):
    scenes = load_eth_ucy(shared_data / "eth_ucy", scene, "test")
    assert (len(scenes), sum(s.num_agents for s in scenes)) == TEST_COUNTS[scene]
    for s in scenes[:: max(1, len(scenes) // 20)]:
        s.validate()
        assert s.num_agents >= 2 and s.agent_history_valid.all() and s.agent_future_valid.all()


def test_readme_pedestrian_counts(shared_data):
    logs = {log.scene_id: log for log in load_logs(shared_data / "eth_ucy" / "all_data")}
    expected = {
        "biwi_eth": (360, 876),
        "biwi_hotel": (389, 1168),
        "crowds_zara01": (148, 872),
        "crowds_zara03": (137, 754),
        "students001": (415, 444),
        "students003": (434, 541),
        "uni_examples": (118, 734),
    }
    assert {k: (v.num_agents, v.num_steps) for k, v in logs.items()} == expected
