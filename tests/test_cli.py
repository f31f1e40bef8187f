import pytest

from stopnet.cli import rss_mb, run_main
from stopnet.errors import DataFormatError


def test_run_main_turns_project_errors_into_one_line(capsys):
    def bad() -> int:
        raise DataFormatError("x.tfrecord: truncated record at byte 12")

    with pytest.raises(SystemExit) as e:
        run_main(bad)
    assert e.value.code == 2
    assert capsys.readouterr().err.strip() == "error: x.tfrecord: truncated record at byte 12"
    with pytest.raises(SystemExit) as e:
        run_main(lambda: 0)
    assert e.value.code == 0


def test_rss_is_positive():
    assert rss_mb() > 1.0
