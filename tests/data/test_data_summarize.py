"""``python -m stopnet.data summarize``: table + JSON per scene, on the real samples."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

from stopnet.data.__main__ import main

KEYS = {
    "scene_id",
    "source",
    "file",
    "agents",
    "agents_by_type",
    "road_points",
    "light_points",
    "history_steps",
    "future_steps",
}


def test_womd_file(shared_data, tmp_path, capsys):
    out = tmp_path / "s.json"
    assert (
        main(["summarize", str(shared_data / "womd_sample" / "motion_data_one_scenario.tfrecord"), "--json", str(out)])
        == 0
    )
    (row,) = json.loads(out.read_text())["scenes"]
    assert set(row) == KEYS
    assert row["scene_id"] == "637f20cafde22ff8" and row["source"] == "womd"
    assert row["agents"] == 83 and row["agents_by_type"] == {"vehicle": 70, "pedestrian": 10, "cyclist": 3}
    assert (row["history_steps"], row["future_steps"]) == (11, 80)
    assert row["light_points"] == 12 and row["road_points"] > 0
    assert "637f20cafde22ff8" in capsys.readouterr().out


def test_womd_folder_and_a_bad_file(shared_data, tmp_path, capsys):
    folder = tmp_path / "womd"
    folder.mkdir()
    for f in (shared_data / "womd_sample").glob("*.tfrecord"):
        (folder / f.name).write_bytes(f.read_bytes())
    out = tmp_path / "s.json"
    assert main(["summarize", str(folder), "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert [r["agents"] for r in result["scenes"]] == [128, 83, 257] and result["errors"] == []
    assert result["scenes"][2]["agents_by_type"] == {"vehicle": 189, "pedestrian": 68, "cyclist": 0}
    (folder / "broken.tfrecord").write_bytes(b"\x01" * 20)
    assert main(["summarize", str(folder), "--json", str(out)]) == 1
    (err,) = json.loads(out.read_text())["errors"]
    assert err["file"].endswith("broken.tfrecord") and "length CRC mismatch" in err["error"]
    assert "ERROR" in capsys.readouterr().out


def test_av2_and_eth(shared_data, tmp_path):
    out = tmp_path / "a.json"
    assert main(["summarize", str(shared_data / "av2_sample" / "motion_forecasting"), "--json", str(out)]) == 0
    (row,) = json.loads(out.read_text())["scenes"]
    assert row["agents"] == 58 and (row["history_steps"], row["future_steps"]) == (50, 60)
    assert row["agents_by_type"] == {"vehicle": 32, "pedestrian": 12, "cyclist": 4, "unknown": 10}
    assert row["light_points"] == 0
    assert main(["summarize", str(shared_data / "eth_ucy" / "eth" / "test" / "biwi_eth.txt"), "--json", str(out)]) == 0
    (row,) = json.loads(out.read_text())["scenes"]
    assert row["agents_by_type"] == {"vehicle": 0, "pedestrian": 360, "cyclist": 0}
    assert (row["history_steps"], row["future_steps"], row["road_points"]) == (8, 868, 0)


def test_bad_path_and_module_entry(tmp_path, capsys):
    assert main(["summarize", str(tmp_path / "missing")]) == 1
    assert "no such file or folder" in capsys.readouterr().err
    r = subprocess.run([sys.executable, "-m", "stopnet.data", "summarize", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "--json" in r.stdout


def test_a_bad_av2_file_is_reported_and_the_rest_summarised(shared_data, tmp_path, capsys):
    """One AV2 parquet with a string in a numeric column aborted the whole folder's summary."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    scenario = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
    src = shared_data / "av2_sample" / "motion_forecasting" / scenario
    folder = tmp_path / "av2"
    shutil.copytree(src, folder / "good" / scenario)
    bad = folder / "bad" / scenario
    shutil.copytree(src, bad)
    parquet = bad / f"scenario_{scenario}.parquet"
    table = pq.read_table(parquet)
    i = table.schema.get_field_index("heading")
    table = table.set_column(i, "heading", pa.array(["north"] * table.num_rows))
    pq.write_table(table, parquet)
    out = tmp_path / "s.json"
    assert main(["summarize", str(folder), "--json", str(out)]) == 1  # some file was bad
    result = json.loads(out.read_text())
    assert [r["agents"] for r in result["scenes"]] == [58]
    (err,) = result["errors"]
    assert err["file"] == str(bad) and "column 'heading' must hold a number" in err["error"]
    assert "ERROR" in capsys.readouterr().out
