"""The commands' output-path checks (stopnet.scene_io.output_dir / output_file): clear errors, nothing lost."""

from __future__ import annotations

import pytest

from stopnet.errors import ConfigError
from stopnet.scene_io import output_dir, output_file


def test_output_dir_creates_a_folder_and_rejects_what_cannot_hold_files(tmp_path):
    assert output_dir(tmp_path / "a" / "b", "--out").is_dir()
    mine = tmp_path / "mine.txt"
    mine.write_text("keep")
    for path, match in [
        (mine, r"--out .*mine.txt: .*mine.txt exists and is not a folder"),
        (mine / "sub", "cannot create the folder"),
        ("/proc", "cannot create files in /proc"),
    ]:
        with pytest.raises(ConfigError, match=match):
            output_dir(path, "--out")
    assert mine.read_text() == "keep" and list(tmp_path.glob(".write-check-*")) == []


def test_output_file_accepts_a_file_and_rejects_folders_devices_and_unwritable_places(tmp_path):
    assert output_file(tmp_path / "new" / "x.json", "--json") == tmp_path / "new" / "x.json"
    assert (tmp_path / "new").is_dir()
    mine = tmp_path / "mine.txt"
    mine.write_text("keep")
    assert output_file(mine, "--json") == mine  # an existing file is replaced atomically by the writer
    for path, match in [
        (tmp_path, "is a folder; name a file"),
        ("/dev/null", "not a regular file"),
        (mine / "x.json", "is not a folder"),
        ("/proc/x.json", "cannot create files in /proc"),
    ]:
        with pytest.raises(ConfigError, match=rf"--json {path}: .*{match}"):
            output_file(path, "--json")
    assert mine.read_text() == "keep"
