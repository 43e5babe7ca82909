"""bench/fault_matrix.py: a tiny run end to end (one fault class x one severity x ESKF, GNSS + IMU on a
20 s clip), its checkpoint and resume, its recovery scoring, and one-line errors."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import fault_matrix as FM  # noqa: E402  (bench/fault_matrix.py)

TINY = ["--presets", "imu_spikes", "--severities", "high", "--estimators", "eskf", "--sensors", "gnss1",
        "--seeds", "1", "--window-s", "15", "--warmup-s", "5", "--quiet-s", "3", "--no-references",
        "--no-gtsam"]


def test_tiny_matrix_runs_scores_checkpoints_and_resumes(tmp_path, capsys):
    out, ckpt = tmp_path / "fm.json", tmp_path / "fm.runs.jsonl"
    assert FM.main(TINY + ["--out", str(out), "--checkpoint", str(ckpt)]) == 0
    doc = json.loads(out.read_text())
    for key in ("commit", "date", "machine", "command", "definitions", "targets"):
        assert key in doc
    assert doc["command"].startswith("python bench/fault_matrix.py --presets imu_spikes")
    root = Path(__file__).resolve().parents[1]
    assert all((root / p).exists() or (root / p).parent.exists() for p in doc["uncommitted"])
    assert len(doc["sessions"]) == 1 and doc["wall_s"] > 0
    (row,) = doc["runs"]
    assert row["key"] == "gnss1/eskf/imu_spikes/high/t1" and "error" not in row
    assert row["clip"]["window_s"] == pytest.approx(15.0, abs=0.01)
    assert row["clip"]["warmup_s"] == pytest.approx(5.0, abs=0.01)
    assert row["epochs"] > 0.9 * 15 * 200 and row["emitted_share"] > 0.9
    assert 0 < row["rms_m"] <= row["max_m"] < 5.0  # GNSS + IMU on a clean drive: metres at most
    assert row["counts"]["initializations"] >= 1
    # the spikes of the schedule (twenty at high) were seen and dropped at the intake; those
    # closer than MAX_GAP_S to the next are not scored apart
    assert row["clip"]["schedule_events"] == 20
    assert set(row["faults"]["kinds"]) == {"spike"} and 10 <= row["faults"]["events"] <= 20
    assert row["counts"]["imu_spikes"] >= 1
    assert [t["status"] for t in doc["targets"]][-1] == "NOT MEASURED"  # no GTSAM run asked
    printed = capsys.readouterr().out
    assert "| gnss1 | eskf | imu_spikes | high | 1 |" in printed
    lines = ckpt.read_text().splitlines()
    kinds = [next(iter(json.loads(line))) for line in lines]
    assert kinds == ["header", "provenance", "name", "session_wall_s"]
    assert json.loads(lines[2])["name"] == row["key"]
    # --resume: nothing left to run, the same figures
    assert FM.main(TINY + ["--out", str(out), "--checkpoint", str(ckpt), "--resume"]) == 0
    assert "1 already in" in capsys.readouterr().out
    resumed = json.loads(out.read_text())
    assert len(resumed["sessions"]) == 1 and resumed["date"] == doc["date"]  # nothing ran again
    again = resumed["runs"][0]
    assert again["rms_m"] == row["rms_m"] and again["faults"] == row["faults"]
    # the saved epochs score the same again (float32 errors)
    again = FM.rescore(FM.epochs_file(ckpt.with_suffix(".epochs"), row["key"]))
    assert again["rms_m"] == pytest.approx(row["rms_m"], rel=1e-5)
    assert again["faults"]["events"] == row["faults"]["events"]
    assert again["silent_epochs"] == row["silent_epochs"]
    # other settings on --resume: a one-line error, not a mix of two benches
    assert FM.main(TINY + ["--out", str(out), "--checkpoint", str(ckpt), "--resume",
                           "--warmup-s", "6"]) == 2
    assert "written with other settings" in capsys.readouterr().err


def test_recovery_is_measured_from_the_fault_end_to_the_next_fault():
    t = np.arange(0, 20_000_000_000, 5_000_000, dtype=np.int64)  # 20 s at 200 Hz
    err = np.full(t.size, 0.2)
    err[(t >= 5e9) & (t < 8.5e9)] = 3.0  # lost from 5 s to 8.5 s; bound 0.5 m
    ep = FM.Epochs(t, err, np.full(t.size, 0.5), np.full(t.size, 0.3), np.full(t.size, 3))
    end = int(t[-1])
    assert FM.recovery_s(ep, 6_000_000_000, end) == pytest.approx(2.5, abs=0.01)
    assert FM.recovery_s(ep, 10_000_000_000, end) == 0.0
    err[(t >= 12e9) & (t < 12.5e9)] = 3.0  # lost again later, before the next fault
    assert FM.recovery_s(ep, 10_000_000_000, end) == pytest.approx(2.5, abs=0.01)
    assert FM.recovery_s(ep, 10_000_000_000, 11_000_000_000) == 0.0  # the next fault at 11 s
    err[t >= 15e9] = 3.0  # lost for good
    assert FM.recovery_s(ep, 13_000_000_000, end) is None
    gap = FM.Epochs(*(a[(t < 5e9) | (t > 6e9)] for a in (t, err, ep.bound, ep.three_sigma, ep.status)))
    assert FM.recovery_s(gap, 4_000_000_000, 10_000_000_000) == pytest.approx(2.0 + 2.5, abs=0.01)
    # outputs stop 0.2 s before the next fault (a batch a reset dropped): still back at 8.5 s;
    # stopping 1 s before it: not known to be back
    cut = FM.Epochs(*(a[t < 9.6e9] for a in (t, err, ep.bound, ep.three_sigma, ep.status)))
    assert FM.recovery_s(cut, 6_000_000_000, 9_800_000_000) == pytest.approx(2.5, abs=0.01)
    assert FM.recovery_s(gap, 4_000_000_000, 6_000_000_000) is None
    # the per-run figures: one 1 s fault at 4 s (back at 8.5 s), a bias-step-like event at
    # 11 s (lost at 12 s and for good at 15 s: judged to the window's end), RMS and silence
    events = [("outage", 3_000_000_000, 4_000_000_000, 10.0), ("bias_step", 11_000_000_000,
                                                               11_000_000_000, 10.0)]
    out = FM.score_epochs(ep, events, (0, end + 1), 200.0)
    assert out["never_recovered"] and out["faults"]["events"] == 2
    slow = {ev["kind"]: ev["recovery_s"] for ev in out["faults"]["slowest"]}
    assert slow["outage"] == pytest.approx(4.5, abs=0.01) and slow["bias_step"] is None
    assert out["faults"]["late"] == 1 and out["faults"]["unrecovered"] == 1
    assert out["silent_share"] == pytest.approx(float((err > 0.5).mean()), abs=1e-9)


def test_bad_arguments_are_one_line_errors(tmp_path, capsys):
    assert FM.main(["--presets", "imu_nothing", "--out", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --presets: unknown 'imu_nothing'") and err.count("\n") == 1
    assert FM.main(["--seeds", "1,x", "--out", str(tmp_path / "x.json")]) == 2
    assert "--seeds" in capsys.readouterr().err
    assert FM.main(["--seeds", "99", "--sensors", "gnss1", "--estimators", "eskf", "--presets",
                    "imu_spikes", "--out", str(tmp_path / "x.json")]) == 2
    assert "no trial 99" in capsys.readouterr().err
