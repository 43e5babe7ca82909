"""Bad command lines: every numeric option is checked by argparse (finite, in range) and every
input path and time window before any work; the error is one line, exit 2, and nothing (no
``--out`` folder, no file) is left behind."""

from __future__ import annotations

from pathlib import Path

import pytest

from da4ad import cli
from da4ad.io.errors import InputError, LogError
from da4ad.source import log_window


def run(argv: list[str], capsys) -> tuple[int, list[str]]:
    """(exit code, stderr lines) of ``da4ad ARGV`` in this process (argparse exits, main returns)."""
    try:
        rc = cli.main(argv)
    except SystemExit as exc:
        rc = int(exc.code or 0)
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    return rc, err


NUMERIC = [
    ("replay L --map M --out O --start nan", "--start", "finite number of seconds >= 0"),
    ("replay L --map M --out O --start inf", "--start", "finite"),
    ("replay L --map M --out O --start -1", "--start", ">= 0"),
    ("replay L --map M --out O --start 3x", "--start", "got '3x'"),
    ("replay L --map M --out O --end 0", "--end", "> 0"),
    ("replay L --map M --out O --end nan", "--end", "finite"),
    ("simulate O --duration nan", "--duration", "finite number of seconds > 0"),
    ("simulate O --duration -5", "--duration", "> 0"),
    ("simulate O --duration 0", "--duration", "> 0"),
    ("simulate O --segment 0.5,0.2", "--segment", "0 <= U0 < U1 <= 1"),
    ("simulate O --segment nan,1", "--segment", "finite"),
    ("simulate O --segment 0,2", "--segment", "0 <= U0 < U1 <= 1"),
    ("simulate O --seed -1", "--seed", "integer >= 0"),
    ("simulate O --trials 0,0", "--trials", "distinct"),
    ("simulate O --trials -1", "--trials", ">= 0"),
    ("localize L --map M --out O --stride 0", "--stride", "integer >= 1"),
    ("localize L --map M --out O --stride 1.5", "--stride", "integer"),
    ("localize L --map M --out O --prior-drift nan,nan", "--prior-drift", "finite"),
    ("localize L --map M --out O --prior-drift=-1,0.05", "--prior-drift", ">= 0"),
    ("localize L --map M --out O --prior-drift 1", "--prior-drift", "two comma-separated"),
    ("localize L --map M --out O --tau nan", "--tau", "finite"),
    ("localize L --map M --out O --seed -3", "--seed", ">= 0"),
    ("evaluate D --map M --out O --frame-stride 0", "--frame-stride", ">= 1"),
    ("evaluate D --map M --out O --max-frames-per-trial 0", "--max-frames-per-trial", ">= 1"),
    ("build-map L --out O --spacing 0", "--spacing", "metres > 0"),
    ("build-map L --out O --spacing nan", "--spacing", "finite"),
    ("train D --out O --iterations 0", "--iterations", ">= 1"),
    ("tune L --map M --out O --start-s nan", "--start-s", "finite"),
    ("tune L --map M --out O --end-s -1", "--end-s", "> 0"),
    ("visualize L --map M --out O --frames 0", "--frames", ">= 1"),
    ("visualize L --map M --out O --stamps -5", "--stamps", ">= 0"),
]
NAMES = [
    ("localize L --map M --out O --cameras front,front", "--cameras", "front given more than once"),
    ("replay L --map M --out O --cameras ,", "--cameras", "expected comma-separated names"),
    ("evaluate D --map M --out O --methods da4ad_1cam,da4ad_1cam", "--methods", "given more than once"),
]


@pytest.mark.parametrize("line, flag, expected", NUMERIC)
def test_numeric_options_are_checked_by_argparse(tmp_path, monkeypatch, capsys, line, flag, expected):
    monkeypatch.chdir(tmp_path)
    rc, err = run(line.split(), capsys)
    assert rc == 2 and len(err) == 1, err
    assert f"argument {flag}: expected" in err[0] and expected in err[0] and "Traceback" not in err[0]
    assert list(tmp_path.iterdir()) == []  # nothing created


@pytest.mark.parametrize("line, flag, expected", NAMES)
def test_name_lists_are_checked_by_argparse(tmp_path, monkeypatch, capsys, line, flag, expected):
    monkeypatch.chdir(tmp_path)
    rc, err = run(line.split(), capsys)
    assert rc == 2 and len(err) == 1 and f"argument {flag}: " in err[0] and expected in err[0], err
    assert list(tmp_path.iterdir()) == []


def test_window_order_is_in_seconds_and_before_any_output(input_clip, tmp_path, capsys):
    out = tmp_path / "out"
    rc, err = run(["replay", str(input_clip["online"]), "--map", str(input_clip["map"]), "--out", str(out),
                   "--start", "50", "--end", "10", "-q"], capsys)
    assert rc == 2 and err == ["da4ad: error: --end 10 s is not after --start 50 s"]
    rc, err = run(["tune", str(input_clip["online"]), "--map", str(input_clip["map"]), "--out",
                   str(tmp_path / "t.yaml"), "--start-s", "2", "--end-s", "2"], capsys)
    assert rc == 2 and err == ["da4ad: error: --end-s 2 s is not after --start-s 2 s"]
    assert list(tmp_path.iterdir()) == []


def test_start_past_the_log_end_names_its_span(input_clip, tmp_path, capsys):
    out = tmp_path / "out"
    rc, err = run(["replay", str(input_clip["online"]), "--map", str(input_clip["map"]), "--out", str(out),
                   "--start", "100", "-q"], capsys)
    assert rc == 2 and len(err) == 1
    assert str(input_clip["online"]) in err[0] and "past the log's end" in err[0] and "0 to 3.0" in err[0]
    assert not out.exists()


@pytest.mark.parametrize("which", ["log", "map", "config", "weights"])
def test_missing_inputs_leave_no_out_folder(input_clip, tmp_path, capsys, which):
    paths = {"log": str(input_clip["online"]), "map": str(input_clip["map"])}
    paths[which] = str(tmp_path / f"missing_{which}")
    extra = ["--" + which, paths[which]] if which in ("config", "weights") else []
    for command in (["replay", paths["log"], "--map", paths["map"], "--out", str(tmp_path / "out")],
                    ["localize", paths["log"], "--map", paths["map"], "--out", str(tmp_path / "out")]):
        rc, err = run(command + extra + ["-q"], capsys)
        assert rc == 2 and len(err) == 1 and err[0].startswith("da4ad: error: ")
        assert f"missing_{which}: no such file" in err[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_bad_inputs_found_late_still_leave_no_out_folder(input_clip, tmp_path, capsys):
    """Inputs only their reader can judge (a damaged map, a config with a bad key, a camera the
    log lacks): the error comes before the output folder is made."""
    data = bytearray(input_clip["map"].read_bytes())
    data[len(data) // 2:len(data) // 2 + 8192] = bytes(8192)
    damaged = tmp_path / "damaged.db"
    damaged.write_bytes(bytes(data))
    bad_config = tmp_path / "bad.yaml"
    bad_config.write_text("cameras: [front, front]\n")
    log, good_map = str(input_clip["online"]), str(input_clip["map"])
    cases = [
        (["replay", log, "--map", str(damaged)], "damaged.db"),
        (["replay", log, "--map", good_map, "--config", str(bad_config)], "bad.yaml: cameras"),
        (["replay", log, "--map", good_map, "--cameras", "rear"], "rear"),
        (["localize", log, "--map", str(damaged)], "damaged.db"),
        (["localize", log, "--map", good_map, "--cameras", "rear"], "rear"),
    ]
    for args, needle in cases:
        out = tmp_path / "out"
        rc, err = run(args + ["--out", str(out), "-q"], capsys)
        assert rc == 2 and len(err) == 1 and needle in err[0], (args, err)
        assert not out.exists(), args


def test_simulate_checks_before_making_its_folder(tmp_path, capsys):
    out = tmp_path / "sim"
    for args, needle in ((["--trials", "99"], "no trial 99"), (["--cameras", "rear"], "unknown camera 'rear'")):
        rc, err = run(["simulate", str(out), *args, "-q"], capsys)
        assert rc == 2 and len(err) == 1 and needle in err[0]
        assert not out.exists()


def test_log_window_for_library_callers():
    t0, t1 = 1_000_000_000_000, 1_003_000_000_000  # a log of 3 s
    assert log_window("x.mcap", t0, t1, None, None) == (None, None)
    assert log_window("x.mcap", t0, t1, 1.0, 2.5) == (t0 + 1_000_000_000, t0 + 2_500_000_000)
    with pytest.raises(InputError, match=r"x\.mcap: window end 1 s is not after its start 2 s"):
        log_window("x.mcap", t0, t1, 2.0, 1.0)
    with pytest.raises(InputError, match="finite number of seconds"):
        log_window("x.mcap", t0, t1, float("nan"), None)
    with pytest.raises(LogError, match=r"starts at 3 s, past the log's end \(the log spans 0 to 3.000 s\)"):
        log_window("x.mcap", t0, t1, 3.0, None)
    with pytest.raises(LogError, match="holds no messages"):
        log_window("x.mcap", None, None, 0.0, None)
