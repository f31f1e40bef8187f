"""Output options of eval.scaling, eval.tables and stopnet.data summarize: clear errors before any work.

(eval.closed_loop's and eval.open_loop's are tested beside their other tests.)
"""

from __future__ import annotations

import json

import pytest

from stopnet.errors import ConfigError


@pytest.fixture
def a_file(tmp_path):
    f = tmp_path / "mine.txt"
    f.write_text("keep")
    return f


def test_scaling_json_and_plot_dir(tmp_path, a_file, monkeypatch):
    from eval import scaling

    monkeypatch.setattr(scaling, "tune_malloc", lambda: pytest.fail("work started"))
    for flags, match in [
        (["--json", str(tmp_path)], "--json .*: is a folder"),
        (["--json", "/proc/s.json"], "cannot create files in /proc"),
        (["--json", str(a_file / "s.json")], "is not a folder"),
        (["--json", str(tmp_path / "s.json"), "--plot-dir", str(a_file)], "--plot-dir .*exists and is not a folder"),
    ]:
        with pytest.raises(ConfigError, match=match):
            scaling.main(flags)
    assert a_file.read_text() == "keep"


def test_tables_out(tmp_path, a_file, caplog):
    from eval import tables

    runs = tmp_path / "runs.json"
    runs.write_text(json.dumps({}))
    for out, match in [
        (tmp_path, "--out .*: is a folder"),
        ("/proc/t.md", "cannot create files in /proc"),
        (a_file / "t.md", "is not a folder"),
        (tmp_path / "t.json", "its JSON is written beside it"),
    ]:
        caplog.clear()
        assert tables.main(["--runs", str(runs), "--out", str(out)]) == 2
        assert match.split(".*")[-1] in caplog.text
    assert a_file.read_text() == "keep"


def test_summarize_json(tmp_path, a_file, capsys):
    from stopnet.data.__main__ import main

    for out, match in [(tmp_path, "is a folder"), ("/proc/x.json", "cannot create files in /proc")]:
        with pytest.raises(ConfigError, match=f"--json {out}: .*{match}"):
            main(["summarize", str(a_file), "--json", str(out)])
    assert capsys.readouterr().out == ""  # refused before reading the data
