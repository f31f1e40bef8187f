"""Every loader on truncated, bit-flipped and empty files: a DataFormatError naming the file, or
(for flips that keep the file parseable, e.g. inside a float) scenes that pass Scene.validate."""

from __future__ import annotations

import tempfile
import warnings
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from stopnet.config import data_preset
from stopnet.data import detect_format, load_logs, load_scenes
from stopnet.data.tfrecord import encode_record, read_records
from stopnet.errors import DataFormatError

SETTINGS = settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
AV2_ID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"


def flip(raw: bytes, bit: int) -> bytes:
    b = bytearray(raw)
    b[bit // 8] ^= 1 << (bit % 8)
    return bytes(b)


def check_outcome(path: Path, name_in_error: str, config_name: str = "paper") -> str:
    """Load ``path``: a DataFormatError naming the file, or valid scenes; never anything else."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no stray numpy warnings either
            scenes = load_scenes(path, data_preset(config_name))
    except DataFormatError as e:
        assert name_in_error in str(e), str(e)
        return "error"
    assert scenes
    for s in scenes:
        s.validate()
    return "scenes"


@pytest.fixture
def womd_raw(shared_data) -> bytes:
    return (shared_data / "womd_sample" / "motion_data_one_scenario.tfrecord").read_bytes()


@SETTINGS
@given(data=st.data())
def test_womd_file_truncated_or_flipped_fails_the_crc(womd_raw, data):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "s.tfrecord"
        path.write_bytes(womd_raw[: data.draw(st.integers(0, len(womd_raw) - 1), label="cut")])
        assert check_outcome(path, "s.tfrecord") == "error"
        path.write_bytes(flip(womd_raw, data.draw(st.integers(0, 8 * len(womd_raw) - 1), label="bit")))
        with pytest.raises(DataFormatError, match=r"s\.tfrecord.*(CRC mismatch|truncated)"):
            load_logs(path)


@pytest.mark.parametrize("name", ["motion_data_one_scenario", "motion_data_one_example"])
@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_womd_payload_corruption_behind_valid_crcs(shared_data, name, data):
    """Flip bits *inside* the payload (a Scenario, a tf.Example) and re-frame it with valid CRCs:
    the decoder itself must then refuse it or produce valid scenes."""
    payload = next(read_records(shared_data / "womd_sample" / f"{name}.tfrecord"))
    bits = data.draw(st.lists(st.integers(0, 8 * len(payload) - 1), min_size=1, max_size=8), label="bits")
    for bit in bits:
        payload = flip(payload, bit)
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "p.tfrecord"
        path.write_bytes(encode_record(payload))
        check_outcome(path, "p.tfrecord")


@pytest.fixture
def av2_raw(shared_data) -> tuple[bytes, bytes]:
    folder = shared_data / "av2_sample" / "motion_forecasting" / AV2_ID
    return (folder / f"scenario_{AV2_ID}.parquet").read_bytes(), (
        folder / f"log_map_archive_{AV2_ID}.json"
    ).read_bytes()


@SETTINGS
@given(data=st.data(), which=st.sampled_from(["parquet", "json"]), how=st.sampled_from(["truncate", "flip"]))
def test_av2_truncated_or_flipped(av2_raw, data, which, how):
    parquet, js = av2_raw
    raw = parquet if which == "parquet" else js
    bad = (
        raw[: data.draw(st.integers(0, len(raw) - 1))]
        if how == "truncate"
        else flip(raw, data.draw(st.integers(0, 8 * len(raw) - 1)))
    )
    with tempfile.TemporaryDirectory() as d:
        folder = Path(d) / AV2_ID
        folder.mkdir()
        (folder / f"scenario_{AV2_ID}.parquet").write_bytes(bad if which == "parquet" else parquet)
        (folder / f"log_map_archive_{AV2_ID}.json").write_bytes(bad if which == "json" else js)
        outcome = check_outcome(folder, f"{which}")
        if how == "truncate":
            assert outcome == "error"


def test_av2_timestamps_off_10_hz_are_a_format_error(av2_raw, tmp_path):
    # A flipped bit in end_timestamp (found by the test above) once gave a 0.048 s step, and the
    # scenes cut from it failed later with a ConfigError about history_dt instead.
    import pyarrow as pa
    import pyarrow.parquet as pq

    parquet, js = av2_raw
    src = tmp_path / "src.parquet"
    src.write_bytes(parquet)
    table = pq.read_table(src)
    start = table.column("start_timestamp")[0].as_py()
    steps = int(pa.compute.max(table.column("timestep")).as_py())
    end = pa.array([start + int(0.048e9 * steps)] * table.num_rows, table.schema.field("end_timestamp").type)
    table = table.set_column(table.schema.get_field_index("end_timestamp"), "end_timestamp", end)
    folder = tmp_path / AV2_ID
    folder.mkdir()
    pq.write_table(table, folder / f"scenario_{AV2_ID}.parquet")
    (folder / f"log_map_archive_{AV2_ID}.json").write_bytes(js)
    with pytest.raises(DataFormatError, match=r"scenario_.*\.parquet: start/end timestamps give a 0.048 s step"):
        load_scenes(folder, data_preset("paper"))


def test_av2_json_missing_keys(av2_raw, tmp_path):
    parquet, _ = av2_raw
    folder = tmp_path / AV2_ID
    folder.mkdir()
    (folder / f"scenario_{AV2_ID}.parquet").write_bytes(parquet)
    (folder / f"log_map_archive_{AV2_ID}.json").write_text('{"lane_segments": {}}')
    with pytest.raises(
        DataFormatError, match=r"log_map_archive_.*missing keys \['drivable_areas', 'pedestrian_crossings'\]"
    ):
        load_logs(folder)
    (folder / f"log_map_archive_{AV2_ID}.json").write_text(
        '{"lane_segments": {"1": {"centerline": [{"x": 1}]}}, "drivable_areas": {}, "pedestrian_crossings": {}}'
    )
    with pytest.raises(DataFormatError, match="log_map_archive_.*not {'x': .., 'y': ..}"):
        load_logs(folder)


@pytest.fixture
def eth_raw(shared_data) -> bytes:
    return (shared_data / "eth_ucy" / "all_data" / "crowds_zara01.txt").read_bytes()[:20_000]


@SETTINGS
@given(data=st.data(), how=st.sampled_from(["truncate", "flip"]))
def test_eth_ucy_truncated_or_flipped(eth_raw, data, how):
    raw = (
        eth_raw[: data.draw(st.integers(0, len(eth_raw) - 1))]
        if how == "truncate"
        else flip(eth_raw, data.draw(st.integers(0, 8 * len(eth_raw) - 1)))
    )
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "zara.txt"
        path.write_bytes(raw)
        check_outcome(path, "zara.txt", "eth_ucy")


@pytest.mark.parametrize("name", ["a.tfrecord", "b.parquet", "c.txt", "d.bin", "e.json"])
def test_empty_files(tmp_path, name):
    path = tmp_path / name
    path.write_bytes(b"")
    with pytest.raises(DataFormatError, match=f"{name}: the file is empty"):
        load_logs(path)


def test_wrong_formats(tmp_path, shared_data):
    junk = tmp_path / "junk.bin"
    junk.write_bytes(b"\x00\x01garbage" * 10)
    with pytest.raises(DataFormatError, match="junk.bin: unknown data format"):
        load_logs(junk)
    txt_as_tfrecord = tmp_path / "t.tfrecord"
    txt_as_tfrecord.write_text("0\t1.0\t1.0\t1.0\n" * 5)
    with pytest.raises(DataFormatError, match="t.tfrecord: corrupt TFRecord at byte offset 0: length CRC mismatch"):
        load_logs(txt_as_tfrecord)
    tfrecord_as_txt = tmp_path / "w.txt"
    tfrecord_as_txt.write_bytes((shared_data / "womd_sample" / "womd_scenario_input.tfrecord").read_bytes())
    assert detect_format(tfrecord_as_txt) == "womd"  # content wins over the extension
    parquet_as_txt = tmp_path / "p.txt"
    parquet_as_txt.write_bytes(b"PAR1" + b"\x00" * 40)
    with pytest.raises(DataFormatError, match="p.txt: not a readable parquet file"):
        load_logs(parquet_as_txt)
    with pytest.raises(DataFormatError, match="nope: no such file or folder"):
        load_logs(tmp_path / "nope")
    empty_dir = tmp_path / "empty_dir"
    empty_dir.mkdir()
    with pytest.raises(DataFormatError, match="empty_dir: no supported data files"):
        load_logs(empty_dir)
    other = tmp_path / "x.parquet"
    import pyarrow as pa
    import pyarrow.parquet as pq

    pq.write_table(pa.table({"a": [1, 2]}), other)
    with pytest.raises(
        DataFormatError, match=r"x.parquet: not an AV2 motion-forecasting scenario, missing columns \['track_id'"
    ):
        load_logs(other)


def _av2_with(av2_raw, folder: Path, column: str, values) -> Path:
    """An AV2 scenario folder whose parquet has ``column`` replaced by ``values`` (a pyarrow array)."""
    import pyarrow.parquet as pq

    parquet, js = av2_raw
    folder.mkdir(parents=True)
    src = folder / "src.parquet"
    src.write_bytes(parquet)
    table = pq.read_table(src)
    src.unlink()
    table = table.set_column(table.schema.get_field_index(column), column, values(table.column(column).to_pylist()))
    pq.write_table(table, folder / f"scenario_{AV2_ID}.parquet")
    (folder / f"log_map_archive_{AV2_ID}.json").write_bytes(js)
    return folder


@pytest.mark.parametrize(
    "column, values, message",
    [
        ("position_x", lambda v: [str(x) for x in v[:-1]] + ["abc"], "column 'position_x' must hold a number"),
        ("heading", lambda v: [[x] for x in v], r"column 'heading' must hold a number per row, got type list"),
        ("timestep", lambda v: [str(x) for x in v], "column 'timestep' must hold a number"),
        ("timestep", lambda v: [x + 0.5 for x in v], "column 'timestep' holds values that are not whole numbers"),
        ("velocity_y", lambda v: [None] + v[1:], r"column 'velocity_y' has 1 missing \(null\) values"),
        ("end_timestamp", lambda v: ["soon"] * len(v), "column 'end_timestamp' must hold a number"),
        ("object_type", lambda v: [1] * len(v), "column 'object_type' must hold a string"),
    ],
)
def test_av2_columns_of_the_wrong_type_name_file_and_column(av2_raw, tmp_path, column, values, message):
    """A string in a numeric column, or a list-typed heading, was a ValueError traceback."""
    import pyarrow as pa

    folder = _av2_with(av2_raw, tmp_path / AV2_ID, column, lambda v: pa.array(values(v)))
    with pytest.raises(DataFormatError, match=rf"scenario_{AV2_ID}\.parquet: {message}"):
        load_logs(folder)
