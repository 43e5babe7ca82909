"""da4ad batch: keyed outputs skipped on a rerun, retries then a recorded failure, a killed worker
that leaves no partial output under a final name, the process-pool fallback, the fleet report."""

from __future__ import annotations

import json
import os
import shutil
import signal
import sys
import threading
import time
from pathlib import Path

import pytest

from da4ad.batch import (FAULT_ENV, MARKER, BatchOptions, Task, collect_logs, inputs_digest,
                         make_engine, run_batch, run_task)
from da4ad.fleet_report import compare, noise_threshold, write_fleet_report
from da4ad.io.errors import InputError

try:
    import ray
except ImportError:  # the process pool alone
    ray = None
ENGINES = ["pool"] + (["ray"] if ray is not None else [])


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three short mapless-replayable logs (two trials, one copied under another name)."""
    from da4ad.sim.config import load_sim_config
    from da4ad.sim.drive import main as simulate

    root = tmp_path_factory.mktemp("batch")
    cfg = load_sim_config(None, {"route": {"length_m": 400.0}, "drive": {"start_still_s": 0.5}})
    simulate(cfg, root / "sim", trials=[1, 2], duration_s=2.0, progress=False)
    folder = root / "logs"
    folder.mkdir()
    sims = sorted((root / "sim").glob("*.mcap"))
    shutil.copy(sims[0], folder / "a.mcap")
    shutil.copy(sims[1], folder / "b.mcap")
    shutil.copy(sims[0], folder / "c.mcap")
    return folder


@pytest.fixture(scope="module")
def ray_session():
    """Ray started once for the module (its start is the slow part); run_batch uses it."""
    if ray is None:
        yield None
        return
    import logging

    ray.init(num_cpus=2, include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False,
             _system_config={"worker_niceness": 0})
    yield ray
    ray.shutdown()


def _opts(out: Path, engine: str, **kw) -> BatchOptions:
    return BatchOptions("replay", out, workers=2, use_ray=engine == "ray", progress=False, **kw)


def _status(data: dict) -> dict[str, str]:
    return {Path(e["log"]).name: e["status"] for e in data["logs"]}


def _engine(request: pytest.FixtureRequest, engine: str) -> None:
    if engine == "ray":
        request.getfixturevalue("ray_session")


@pytest.mark.parametrize("engine", ENGINES[-1:])
def test_rerun_skips_the_logs_whose_keyed_folder_is_complete(logs, tmp_path, request, engine):
    _engine(request, engine)
    out = tmp_path / "fleet"
    first = run_batch([logs / "a.mcap", logs / "b.mcap"], _opts(out, engine), say=lambda s: None)
    assert _status(first) == {"a.mcap": "done", "b.mcap": "done"}
    folders = {e["name"] for e in first["logs"]}
    assert folders == {p.name for p in out.iterdir() if p.is_dir()}
    assert all((out / f / MARKER).is_file() and (out / f / "metrics.json").is_file() for f in folders)
    stamps = {f: (out / f / "metrics.json").stat().st_mtime_ns for f in folders}
    # c.mcap: a's content under another name; the glob takes a and b again
    second = run_batch([str(logs / "*.mcap")], _opts(out, engine), say=lambda s: None)
    assert _status(second) == {"a.mcap": "skipped", "b.mcap": "skipped", "c.mcap": "done"}
    assert {f: (out / f / "metrics.json").stat().st_mtime_ns for f in folders} == stamps
    keys = {Path(e["log"]).name: e["key"] for e in second["logs"]}
    assert keys["a.mcap"] == keys["c.mcap"] != keys["b.mcap"]
    assert json.loads((out / "fleet.json").read_text())["counts"] == \
        {"done": 1, "skipped": 2, "failed": 0, "total": 3, "unfinished": 0}


def test_the_key_covers_config_map_and_command(tmp_path):
    base = BatchOptions("replay", tmp_path)
    d0, inputs = inputs_digest(base)
    assert inputs["weights"] is None  # a mapless replay uses no weights
    cfg = tmp_path / "replay.yaml"
    cfg.write_text("estimator: smoother\n")
    d1, _ = inputs_digest(BatchOptions("replay", tmp_path, config=cfg))
    cfg.write_text("estimator: eskf\n")
    d2, _ = inputs_digest(BatchOptions("replay", tmp_path, config=cfg))
    assert len({d0, d1, d2}) == 3


@pytest.mark.parametrize("engine", ENGINES[-1:])
def test_a_failing_task_is_retried_then_recorded_without_stopping_the_others(logs, tmp_path, request,
                                                                          engine, monkeypatch):
    _engine(request, engine)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not a log at all")
    monkeypatch.setenv(FAULT_ENV, "fail_once:a.mcap")
    data = run_batch([bad, logs / "a.mcap"], _opts(tmp_path / "fleet", engine, max_retries=2),
                     say=lambda s: None)
    e = {Path(x["log"]).name: x for x in data["logs"]}
    assert e["bad.mcap"]["status"] == "failed" and e["bad.mcap"]["attempts"] == 3
    assert len(e["bad.mcap"]["errors"]) == 3 and "\n" not in e["bad.mcap"]["error"]
    assert str(bad) in e["bad.mcap"]["error"] and "MCAP" in e["bad.mcap"]["error"]
    assert e["a.mcap"]["status"] == "done" and e["a.mcap"]["attempts"] == 2
    assert "injected failure" in e["a.mcap"]["errors"][0]
    assert not e["bad.mcap"]["name"] or not (tmp_path / "fleet" / e["bad.mcap"]["name"]).exists()


def _kill_when_written(pidfile: Path, timeout_s: float = 300.0) -> threading.Thread:
    def kill() -> None:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            if pidfile.is_file() and pidfile.read_text().strip():
                os.kill(int(pidfile.read_text()), signal.SIGKILL)
                return
            time.sleep(0.05)

    thread = threading.Thread(target=kill, daemon=True)
    thread.start()
    return thread


@pytest.mark.parametrize("engine", ENGINES)
def test_a_killed_worker_leaves_no_partial_output_and_the_rerun_completes_only_the_missing(
        logs, tmp_path, request, engine, monkeypatch):
    _engine(request, engine)
    out, pidfile = tmp_path / "fleet", tmp_path / "hang.pid"
    monkeypatch.setenv(FAULT_ENV, f"hang:b.mcap:{pidfile}")
    killer = _kill_when_written(pidfile)
    first = run_batch([logs / "a.mcap", logs / "b.mcap"], _opts(out, engine, max_retries=0), say=lambda s: None)
    killer.join(5)
    st = _status(first)
    assert st["b.mcap"] == "failed" and len(first["logs"]) == 2
    if engine == "ray":  # a lost Ray worker costs only its own task
        assert st["a.mcap"] == "done"
    # under a final name only complete folders; no temporary folder left behind
    for p in out.iterdir():
        assert not p.name.startswith("."), p
        if p.is_dir():
            assert (p / MARKER).is_file() and (p / "metrics.json").is_file()
    assert not any(p.name.startswith("b-") for p in out.iterdir())
    monkeypatch.delenv(FAULT_ENV)
    second = run_batch([logs / "a.mcap", logs / "b.mcap"], _opts(out, engine), say=lambda s: None)
    ran = {k for k, v in _status(second).items() if v == "done"}
    assert ran == {k for k, v in st.items() if v == "failed"}
    assert set(_status(second).values()) <= {"done", "skipped"} and len(second["logs"]) == 2


@pytest.mark.parametrize("engine", ENGINES[-1:])
def test_a_killed_worker_is_retried_within_the_run(logs, tmp_path, request, engine, monkeypatch):
    _engine(request, engine)
    out, pidfile = tmp_path / "fleet", tmp_path / "hang.pid"
    monkeypatch.setenv(FAULT_ENV, f"hang:b.mcap:{pidfile}")
    killer = _kill_when_written(pidfile)
    data = run_batch([logs / "b.mcap"], _opts(out, engine, max_retries=1), say=lambda s: None)
    killer.join(5)
    (e,) = data["logs"]
    assert e["status"] == "done" and e["attempts"] == 2
    assert ("lost" if engine == "ray" else "BrokenProcessPool") in e["errors"][0]


def test_the_process_pool_gives_the_same_results(logs, tmp_path, request):
    other = "ray" if ray is not None else "in-process"
    pool = run_batch([logs / "a.mcap"], _opts(tmp_path / "pool", "pool"), say=lambda s: None)
    (p,) = pool["logs"]
    if other == "ray":
        request.getfixturevalue("ray_session")
        (o,) = run_batch([logs / "a.mcap"], _opts(tmp_path / "other", "ray"), say=lambda s: None)["logs"]
    else:
        digest, _ = inputs_digest(_opts(tmp_path / "other", "pool"))
        (tmp_path / "other").mkdir()
        o = run_task(Task("replay", str(logs / "a.mcap"), str(tmp_path / "other"), None, None, None, digest))
    assert p["status"] == o["status"] == "done" and p["name"] == o["name"] and p["key"] == o["key"]
    mp, mo = (json.loads((tmp_path / d / p["name"] / "metrics.json").read_text()) for d in ("pool", "other"))
    assert mp["table1"] == mo["table1"] and mp["fused_epochs"] == mo["fused_epochs"]
    assert (tmp_path / "pool" / p["name"] / "fused.tum").read_bytes() == \
        (tmp_path / "other" / o["name"] / "fused.tum").read_bytes()


def test_without_ray_the_pool_runs_and_says_so(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    engine = make_engine(BatchOptions("replay", tmp_path, workers=1))
    try:
        assert engine.label == "process pool of 1 worker (Ray is not installed)"
    finally:
        engine.close()
    with pytest.raises(InputError, match="Ray is not installed"):
        make_engine(BatchOptions("replay", tmp_path, address="auto"))


def test_inputs_from_folders_globs_and_manifests(logs, tmp_path):
    (tmp_path / "list.txt").write_text(f"# fleet\n{logs / 'b.mcap'}\n{logs / 'a.mcap'}  # again below\n")
    (tmp_path / "list.json").write_text(json.dumps({"logs": [str(logs / "c.mcap")]}))
    got = collect_logs([tmp_path / "list.txt", str(logs / "a*.mcap"), tmp_path / "list.json"])
    assert [p.name for p in got] == ["b.mcap", "a.mcap", "c.mcap"]
    assert [p.name for p in collect_logs([logs])] == ["a.mcap", "b.mcap", "c.mcap"]
    with pytest.raises(InputError, match="matches nothing"):
        collect_logs([str(tmp_path / "none*.mcap")])


def test_cli_batch_errors_are_one_line(tmp_path, capsys):
    from da4ad.cli import main

    assert main(["batch", "localize", str(tmp_path), "--out", str(tmp_path / "o"), "--no-ray"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "da4ad: error: batch localize needs --map (a map database)"
    assert not (tmp_path / "o").exists()


# --------------------------------------------------------------------------- the fleet report

def _row(log: str, rms: float | None, status: str = "done") -> dict:
    return {"log": f"/logs/{log}", "log_sha256": log * 4, "status": status, "horizontal_rms": rms,
            "report": f"{log}-k/report.md"}


def test_comparison_flags_the_logs_beyond_noise():
    old = [_row("a", 0.100), _row("b", 0.100), _row("c", 0.050), _row("d", 0.200), _row("e", 0.02, "failed"),
           _row("f", 0.001)]
    new = [_row("a", 0.120), _row("b", 0.105), _row("c", 0.030), _row("d", None, "failed"), _row("e", 0.02),
           _row("f", 0.0055), _row("g", 0.3)]
    c = compare(old, new)
    verdict = {Path(x["log"]).name: x["verdict"] for x in c["changes"]}
    assert verdict == {"a": "worse", "b": "same", "c": "better", "d": "worse", "e": "better", "f": "same"}
    assert c["counts"] == {"worse": 2, "better": 2, "same": 2, "new_logs": 1, "gone_logs": 0}
    assert noise_threshold(0.001) == 0.005 and noise_threshold(0.2) == pytest.approx(0.02)


def test_fleet_report_files_with_a_comparison(tmp_path):
    def fleet(folder: Path, rms: dict[str, float]) -> Path:
        entries = []
        for name, value in rms.items():
            d = folder / f"{name}-k"
            d.mkdir(parents=True)
            row = {"horizontal_rms": value, "horizontal_max": 2 * value, "lateral_rms": value / 2}
            (d / "metrics.json").write_text(json.dumps({"table1": {"fused": row}, "real_time_factor": 50.0,
                                                        "fused_nees": {"mean": 3.1}, "visual_na_pct": 0.0}))
            (d / "report.md").write_text("# report\n")
            entries.append({"log": f"/logs/{name}.mcap", "name": d.name, "status": "done",
                            "log_sha256": name * 8, "wall_s": 1.0,
                            "log_faults": {"preset": "realistic", "severity": "low", "events": 2}})
        data = {"command": "replay", "counts": {"total": len(entries)}, "logs": entries, "engine": "test"}
        (folder / "fleet.json").write_text(json.dumps(data))
        return folder / "fleet.json"

    old = fleet(tmp_path / "old", {"x": 0.10, "y": 0.10})
    new = fleet(tmp_path / "new", {"x": 0.10, "y": 0.25})
    md = write_fleet_report(tmp_path / "new", json.loads(new.read_text()), compare_to=old)
    text = md.read_text()
    assert "1 worse, 0 better, 1 within noise" in text and "| [y.mcap](y-k/report.md) | 0.100 | 0.250 |" in text
    rep = json.loads((tmp_path / "new" / "fleet_report.json").read_text())
    assert rep["distributions"]["horizontal_rms"] == {"logs": 2, "median": pytest.approx(0.175),
                                                      "p90": pytest.approx(0.235), "max": 0.25}
    assert rep["worst"][0] == "/logs/y.mcap" and rep["rows"][0]["faults"] == "realistic/low, 2 events"
    assert (tmp_path / "new" / "fleet_report.png").stat().st_size > 10_000
