"""bench/fault_inputs.py: its classification of a run (pure), its output checks on hand-made
folders, and three real cases end to end (CLI subprocesses on the small hand-written log)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import fault_inputs as FI  # noqa: E402  (bench/fault_inputs.py)

ERROR = "da4ad: error: /x/bad.yaml: cameras: empty camera list\n"
TRACEBACK = ("Traceback (most recent call last):\n  File \"x.py\", line 1, in <module>\n"
             "KeyError: 'lfe_conf'\n")


@pytest.mark.parametrize("expect, rc, stderr, needles, problems, outcome", [
    (("error",), 2, ERROR, ("/x/bad.yaml", "cameras"), [], "error"),
    (("error",), 2, "INFO da4ad.fusion: started\n" + ERROR, ("cameras",), [], "error"),  # log lines aside
    (("error",), 2, ERROR, ("byte",), [], "bad_error"),  # does not name what it must
    (("error",), 2, ERROR + "usage: da4ad ...\n", (), [], "bad_error"),  # two lines
    (("error",), 2, "da4ad: error: x.mcap: topics " + "/t, " * 400 + "\n", ("x.mcap",), [], "bad_error"),  # unreadable
    (("error",), 2, ERROR, (), ["the refused run left out/ behind (3 files)"], "bad_error"),
    (("error",), 0, "", (), [], "silent_wrong"),  # a bad input accepted
    (("graceful",), 0, "", (), [], "graceful"),
    (("graceful",), 0, "", (), ["fused.tum holds 10 epochs, metrics.json says 12"], "silent_wrong"),
    (("graceful",), 1, "", (), [], "crash"),
    (("interrupted",), 130, "da4ad: interrupted; outputs written so far are closed and valid\n", (), [],
     "interrupted"),
    (("interrupted",), 130, "", (), ["trajectory.png: UnidentifiedImageError"], "silent_wrong"),
    (("error",), 1, TRACEBACK, (), [], "traceback"),
    (("error",), None, "", (), [], "hang"),
])
def test_classify(expect, rc, stderr, needles, problems, outcome):
    got, message = FI.classify(expect, rc, stderr, needles, list(problems))
    assert got == outcome
    if outcome == "traceback":
        assert message == "KeyError: 'lfe_conf'"
    if outcome == "error":
        assert message == ERROR.strip()


def test_a_kill_case_is_interrupted_only_with_valid_outputs():
    assert FI.classify(("interrupted",), -9, "", (), [], kill=True)[0] == "interrupted"
    assert FI.classify(("interrupted",), -9, "", (), ["errors.png: 0 bytes under a final name"],
                       kill=True)[0] == "silent_wrong"


def test_message_lines_skip_log_records_and_python_warnings():
    stderr = ("WARNING da4ad.io.reader: damaged log\n"
              "/venv/lib/x.py:12: UserWarning: something\n  warnings.warn(msg)\n"
              "da4ad: error: x.mcap: corrupt chunk at byte 12\n")
    assert FI.message_lines(stderr) == ["da4ad: error: x.mcap: corrupt chunk at byte 12"]


def test_inspect_finds_partial_files_temps_and_a_stale_manifest(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    assert FI.inspect(tmp_path / "missing").state == "absent"
    (out / "report.md").write_text("# Replay report\n")
    (out / "notes.csv").write_text("a,b\n1,2\n")
    assert FI.inspect(out).state == "valid"
    (out / "errors.png").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(100))  # a cut PNG
    (out / ".fused.tum.123.0123abcd.partial").write_text("1 2 3\n")
    (out / ".da4ad.outputs.json").write_text(json.dumps({"files": ["report.md"], "complete": True}))
    ins = FI.inspect(out)
    text = " | ".join(ins.problems)
    assert ins.state == "invalid"
    assert "errors.png" in text and "temporary files left: .fused.tum.123.0123abcd.partial" in text
    assert "the manifest lists ['report.md']" in text
    assert "temporary files left" not in " ".join(FI.inspect(out, allow_temps=True).problems)


def test_three_cases_end_to_end(tmp_path, capsys):
    """A bad argument, an alias bomb and a damaged log read with --recover, as CLI subprocesses."""
    out = tmp_path / "fi.json"
    cases = ["args: simulate --duration nan", "config: simulate --config billion laughs",
             "info --recover: zeroed chunk"]
    argv = ["--work", str(tmp_path / "work"), "--out", str(out), "--jobs", "2"]
    for name in cases:
        argv += ["--only", name]
    assert FI.main(argv) == 0
    doc = json.loads(out.read_text())
    for key in ("commit", "date", "machine", "command", "settings", "definitions", "summary"):
        assert key in doc
    rows = {r["case"]: r for r in doc["rows"]}
    assert set(rows) == set(cases)
    nan = rows["args: simulate --duration nan"]
    assert (nan["outcome"], nan["exit_code"], nan["as_expected"]) == ("error", 2, True)
    assert "argument --duration" in nan["message"] and nan["outputs"] == "absent"
    bomb = rows["config: simulate --config billion laughs"]
    assert bomb["outcome"] == "error" and "alias" in bomb["message"] and "sim.yaml" in bomb["message"]
    rec = rows["info --recover: zeroed chunk"]
    assert (rec["outcome"], rec["exit_code"]) == ("graceful", 1) and rec["problems"] == []
    assert doc["summary"]["outcomes"]["error"] == 2 and doc["summary"]["unexpected"] == []
    printed = capsys.readouterr().out
    assert "| args: simulate --duration nan | 2 | error | yes |" in printed
