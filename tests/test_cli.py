import argparse

import pytest

from stopnet.cli import (
    float_in,
    int_list,
    non_negative_float,
    non_negative_int,
    plain_name,
    positive_float,
    positive_int,
    rss_mb,
    run_main,
    seed_int,
)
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


def test_argument_types_name_the_option_and_the_rule(capsys):
    p = argparse.ArgumentParser()
    p.add_argument("--n", type=positive_int)
    p.add_argument("--lr", type=positive_float)
    p.add_argument("--share", type=float_in(0.0, 1.0, hi_open=True))
    p.add_argument("--seed", type=seed_int)
    p.add_argument("--ch", type=int_list())
    p.add_argument("--name", type=plain_name)
    p.add_argument("--k", type=non_negative_int)
    p.add_argument("--w", type=non_negative_float)
    good = p.parse_args(["--n", "3", "--lr", "1e-3", "--share", "0", "--seed", "0", "--ch", "8, 16", "--name", "m_1-b"])
    assert (good.n, good.lr, good.share, good.seed, good.ch, good.name) == (3, 1e-3, 0.0, 0, (8, 16), "m_1-b")
    assert p.parse_args(["--k", "0", "--w", "0"]).k == 0
    for flag, value, rule in [
        ("--n", "0", "must be an integer >= 1, got '0'"),
        ("--n", "2.5", "must be an integer >= 1, got '2.5'"),
        ("--lr", "nan", "must be a finite number > 0, got 'nan'"),
        ("--lr", "-1", "must be a finite number > 0"),
        ("--lr", "abc", "must be a finite number > 0"),
        ("--share", "1", "must be a finite number in [0, 1), got '1'"),
        ("--seed", str(2**64), "must be an integer in [0, 18446744073709551615]"),
        ("--ch", "8,-1", "'8,-1': each comma-separated value must be an integer >= 1"),
        ("--name", "../x", "must be a plain name"),
        ("--name", "-x", "must be a plain name"),
        ("--k", "-1", "must be an integer >= 0"),
        ("--w", "-inf", "must be a finite number >= 0"),
    ]:
        with pytest.raises(SystemExit):
            p.parse_args([flag, value] if not value.startswith("-") else [f"{flag}={value}"])
        err = capsys.readouterr().err
        assert f"argument {flag}: {rule}" in err, err
