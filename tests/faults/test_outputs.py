"""Outputs under faults: two runs into one folder, Ctrl-C and SIGKILL at each stage of a replay,
a failed run over an earlier run's folder, a full disk. Every file under a final name is valid (a
decodable MCAP, a TUM of 8 columns, a parseable CSV/JSON, a PNG that decodes) or absent, and the
files in a folder are one run's set: the earlier one whole, or the new one whole."""

from __future__ import annotations

import csv
import errno
import hashlib
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader
from PIL import Image

from da4ad.io import outputs as O
from da4ad.io.errors import LogError, OutputError
from da4ad.io.outputs import AtomicFile, FolderLock, OutputSet, recover_folder
from da4ad.io.reader import LogReader
from da4ad.replay import REPLAY_OUTPUTS
from da4ad.sinks import FUSED_TOPIC
from da4ad.report import PLOT_FILES

END_S = "2.0"  # seconds of the online clip each replay processes
PLOTS = list(PLOT_FILES)  # the clip has truth: every plot


# --------------------------------------------------------------------------- fixtures, helpers

@pytest.fixture(scope="module")
def clip(tmp_path_factory) -> dict[str, Path]:
    """A 6 s mapping trial with its map and a 6 s online trial (replays use its first 2 s)."""
    from da4ad.sim.config import load_sim_config
    from da4ad.sim.drive import main as simulate
    from da4ad.visual_meas.config import load_mapping_config
    from da4ad.visual_meas.mapping import main as build_map

    root = tmp_path_factory.mktemp("outputs")
    cfg = load_sim_config(None, {"route": {"length_m": 400.0}, "drive": {"start_still_s": 1.0}})
    simulate(cfg, root / "logs", trials=[0, 1], duration_s=6.0, progress=False)
    mapping = sorted((root / "logs").glob("00_*.mcap"))[0]
    online = sorted((root / "logs").glob("01_*.mcap"))[0]
    return {"root": root, "online": online,
            "map": build_map(load_mapping_config(), mapping, root / "map.db", progress=False)}


def replay_args(clip: dict[str, Path], out: Path, *extra: str) -> list[str]:
    return ["replay", str(clip["online"]), "--map", str(clip["map"]), "--out", str(out), "-q",
            "--end", END_S, *extra]


@pytest.fixture(scope="module")
def earlier(clip) -> Path:
    """The folder of a complete earlier run (with plots): the set later runs must keep or replace."""
    from da4ad import cli
    out = clip["root"] / "earlier"
    assert cli.main(replay_args(clip, out)) == 0
    return out


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def snapshot(folder: Path) -> dict[str, str]:
    """name -> sha256 of every visible file."""
    return {p.name: sha(p) for p in sorted(folder.iterdir()) if p.is_file() and not p.name.startswith(".")}


def check_valid(path: Path) -> None:
    """Raise unless ``path`` is a whole file of its kind."""
    assert path.stat().st_size > 0, f"{path.name}: 0 bytes under a final name"
    kind = path.suffix
    if kind == ".mcap":
        info = LogReader(path).summary()  # our reader: summary, footer, CRCs
        with path.open("rb") as f:  # and the mcap library: every message, in file order
            n = sum(1 for _ in make_reader(f).iter_messages(log_time_order=False))
        assert n == info.message_count > 0
    elif kind == ".tum":
        for line in path.read_text().splitlines():
            assert len(line.split()) == 8, line
            [float(v) for v in line.split()]
    elif kind == ".csv":
        rows = list(csv.reader(path.open(newline="")))
        assert rows and all(len(r) == len(rows[0]) for r in rows)
    elif kind == ".json":
        json.loads(path.read_text())
    elif kind == ".md":
        assert path.read_text().startswith("# Replay report")
    elif kind == ".png":
        with Image.open(path) as im:
            im.load()
    else:
        raise AssertionError(f"unexpected output {path.name}")


def check_folder(folder: Path) -> dict[str, str]:
    """Every visible file is valid; the manifest (when there) names exactly the visible files.
    Returns the snapshot."""
    snap = snapshot(folder)
    for name in snap:
        check_valid(folder / name)
    manifest = folder / ".da4ad.outputs.json"
    if manifest.exists():
        assert sorted(json.loads(manifest.read_text())["files"]) == sorted(snap)
    return snap


def temps(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if O.parse_temp_name(p.name))


def fused_log_record(out: Path) -> dict[str, str]:
    return LogReader(out / "fused.mcap").summary().metadata["da4ad.log"]


def one_line_error(stderr: str, needle: str) -> str:
    lines = [ln for ln in stderr.strip().splitlines() if ln.strip() and not ln.startswith(("WARNING", "INFO"))]
    assert "Traceback" not in stderr, stderr[-3000:]
    assert len(lines) == 1 and lines[0].startswith("da4ad: error: ") and needle in lines[0], stderr[-3000:]
    return lines[0]


# Hooks that stop a run at a named stage: `hit()` sends this process SIGINT, SIGTERM or SIGKILL.
HOOKS = textwrap.dedent('''
    import os, signal, sys
    def install(stage, action):
        def hit():
            os.kill(os.getpid(), {"kill": signal.SIGKILL, "term": signal.SIGTERM}.get(action, signal.SIGINT))
        if stage.startswith("processing"):  # after N log messages
            from da4ad.io.reader import LogReader
            n, real = int(stage.split(":")[1]), LogReader.messages
            def messages(self, *a, **k):
                for i, item in enumerate(real(self, *a, **k)):
                    if i == n:
                        hit()
                    yield item
            LogReader.messages = messages
        elif stage == "closing":  # after the log, while the streams are closed
            from da4ad import foxglove
            real_finish = foxglove.FoxgloveOutput.finish
            def finish(self, *a, **k):
                hit()
                return real_finish(self, *a, **k)
            foxglove.FoxgloveOutput.finish = finish
        elif stage == "plots":  # inside the second PNG's savefig, with part of it written
            from matplotlib.figure import Figure
            real_save, count = Figure.savefig, [0]
            def savefig(self, fname, *a, **k):
                count[0] += 1
                if count[0] == 2:
                    fname.write(b"\\x89PNG\\r\\n\\x1a\\n" + bytes(100))
                    fname.flush()
                    hit()
                return real_save(self, fname, *a, **k)
            Figure.savefig = savefig
        elif stage == "report":  # while report.md is made
            import da4ad.report as R
            real_md = R.report_markdown
            def report_markdown(*a, **k):
                hit()
                return real_md(*a, **k)
            R.report_markdown = report_markdown
        elif stage == "commit":  # after the third rename of the set's commit
            from da4ad.io.outputs import OutputSet
            real_apply, real_replace = OutputSet._apply, os.replace
            def apply(self, journal):
                count = [0]
                def replace(a, b):
                    real_replace(a, b)
                    count[0] += 1
                    if count[0] == 3:
                        hit()
                os.replace = replace
                try:
                    return real_apply(self, journal)
                finally:
                    os.replace = real_replace
            OutputSet._apply = apply
        else:
            raise SystemExit(f"unknown stage {stage}")
''')


def run_cli(args: list[str], stage: str | None = None, action: str = "int", limit_bytes: int | None = None,
            timeout: float = 300) -> subprocess.CompletedProcess:
    """``da4ad ARGS`` in a subprocess, stopped at ``stage`` by ``action`` (int: SIGINT, term:
    SIGTERM, kill: SIGKILL), with files limited to ``limit_bytes`` (RLIMIT_FSIZE, SIGXFSZ ignored: writes past it
    fail with EFBIG as on a full disk)."""
    code = HOOKS + textwrap.dedent(f'''
        if {stage!r} is not None:
            install({stage!r}, {action!r})
        from da4ad.cli import main
        sys.exit(main({args!r}))
    ''')

    def limit() -> None:
        # the child starts as from a terminal: SIGINT at its default and no signal blocked,
        # whatever the test process (pytest and the libraries it loaded) did to its own
        signal.pthread_sigmask(signal.SIG_SETMASK, [])
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        if limit_bytes is not None:
            import resource
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))

    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout,
                          preexec_fn=limit)


def run_in_process(args: list[str], stage: str, monkeypatch, action: str = "int") -> int:
    """``da4ad.cli.main(ARGS)`` here, with a real SIGINT (or SIGTERM: ``action`` "term") at
    ``stage`` (the hooks above)."""
    from da4ad import cli
    namespace: dict = {}
    exec(HOOKS, namespace)  # noqa: S102 - the hook code of this module
    # the hooks patch classes and modules: undo them with monkeypatch afterwards
    import matplotlib.figure
    from da4ad import foxglove
    import da4ad.report as R
    for obj, attr in [(LogReader, "messages"), (foxglove.FoxgloveOutput, "finish"),
                      (matplotlib.figure.Figure, "savefig"), (R, "report_markdown"),
                      (OutputSet, "_apply")]:
        monkeypatch.setattr(obj, attr, getattr(obj, attr))
    namespace["install"](stage, action)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        return cli.main(args)
    finally:
        signal.signal(signal.SIGINT, previous)


# --------------------------------------------------------------------------- the library pieces

def test_atomic_file_temp_names_commit_and_abort(tmp_path):
    a, b = AtomicFile(tmp_path / "x.bin"), AtomicFile(tmp_path / "x.bin")
    assert a.temp_path != b.temp_path and a.temp_path.parent == tmp_path  # one per writer
    assert O.parse_temp_name(a.temp_path.name) == ("x.bin", os.getpid())
    a.write(b"first")
    assert not (tmp_path / "x.bin").exists()  # nothing under the final name until committed
    a.commit()
    b.abort()
    assert (tmp_path / "x.bin").read_bytes() == b"first" and temps(tmp_path) == []
    with pytest.raises(RuntimeError):
        with AtomicFile(tmp_path / "x.bin") as f:
            f.write(b"second, never whole")
            raise RuntimeError
    assert (tmp_path / "x.bin").read_bytes() == b"first" and temps(tmp_path) == []
    with O.atomic_path(tmp_path / "lib.txt") as tmp:  # a library writing by name
        tmp.write_text("by name")
    assert (tmp_path / "lib.txt").read_text() == "by name" and temps(tmp_path) == []
    with pytest.raises(OutputError, match="nothing was written"):
        with O.atomic_path(tmp_path / "never.txt"):
            pass


def test_output_set_replaces_an_earlier_set_whole_or_keeps_it(tmp_path, caplog):
    owned = ["a.txt", "b.txt", "c.txt"]
    (tmp_path / "c.txt").write_text("older, from a run without a manifest")
    (tmp_path / "mine.txt").write_text("not an output: never touched")
    with OutputSet(tmp_path, owned=owned) as s:
        s.write_text("a.txt", "1")
        s.write_text("b.txt", "1")
        assert snapshot(tmp_path).keys() == {"c.txt", "mine.txt"}  # staged, not yet in place
    assert {n: (tmp_path / n).read_text() for n in ["a.txt", "b.txt"]} == {"a.txt": "1", "b.txt": "1"}
    assert not (tmp_path / "c.txt").exists() and (tmp_path / "mine.txt").exists()
    manifest = json.loads((tmp_path / ".da4ad.outputs.json").read_text())
    assert manifest["files"] == ["a.txt", "b.txt"] and manifest["complete"] is True

    before = snapshot(tmp_path)
    with pytest.raises(LogError):  # a failed run: what it staged goes, the earlier set stays
        with OutputSet(tmp_path, owned=owned) as s:
            s.write_text("a.txt", "2")
            raise LogError("boom")
    assert snapshot(tmp_path) == before and temps(tmp_path) == []

    with OutputSet(tmp_path, owned=owned) as s:  # an interrupted run: its set, marked
        s.write_text("a.txt", "3")
        unfinished = s.open("c.txt")
        unfinished.write(b"half")
        s.commit(complete=False, reason="interrupted (SIGINT)")
    assert snapshot(tmp_path).keys() == {"a.txt", "mine.txt"} and (tmp_path / "a.txt").read_text() == "3"
    manifest = json.loads((tmp_path / ".da4ad.outputs.json").read_text())
    assert manifest["complete"] is False and manifest["reason"] == "interrupted (SIGINT)"
    assert temps(tmp_path) == [] and not (tmp_path / ".da4ad.lock").exists()


KILL_IN_COMMIT = textwrap.dedent('''
    import os, signal, sys
    from da4ad.io.outputs import OutputSet
    folder = sys.argv[1]
    real = os.replace
    count = [0]
    def replace(a, b):
        real(a, b)
        if str(b).endswith(".txt"):
            count[0] += 1
            if count[0] == 2:
                os.kill(os.getpid(), signal.SIGKILL)
    os.replace = replace
    with OutputSet(folder, owned=["a.txt", "b.txt", "c.txt", "d.txt"]) as s:
        for name in ["a.txt", "b.txt", "c.txt"]:
            s.write_text(name, "new")
''')


def test_a_commit_killed_midway_is_completed_by_the_next_run(tmp_path, caplog):
    with OutputSet(tmp_path, owned=["a.txt", "b.txt", "c.txt", "d.txt"]) as s:
        for name in ["a.txt", "b.txt", "c.txt", "d.txt"]:
            s.write_text(name, "old")
    proc = subprocess.run([sys.executable, "-c", KILL_IN_COMMIT, str(tmp_path)], timeout=60)
    assert proc.returncode == -signal.SIGKILL
    assert (tmp_path / ".da4ad.commit.json").exists()  # the journal of the cut commit
    for name in snapshot(tmp_path):
        assert (tmp_path / name).read_text() in ("old", "new")  # each file whole
    with caplog.at_level(logging.WARNING):
        recover_folder(tmp_path)
    assert "completing the commit of an earlier run" in caplog.text
    assert {n: (tmp_path / n).read_text() for n in snapshot(tmp_path)} == {n: "new" for n in ["a.txt", "b.txt", "c.txt"]}
    assert temps(tmp_path) == [] and not (tmp_path / ".da4ad.commit.json").exists()


HOLD_LOCK = textwrap.dedent('''
    import sys, time
    from da4ad.io.outputs import FolderLock
    lock = FolderLock(sys.argv[1], command="holder --of this folder")
    lock.acquire()
    print("locked", flush=True)
    time.sleep(60)
''')


def test_lock_refuses_a_second_run_and_takes_over_a_dead_ones(tmp_path, caplog):
    holder = subprocess.Popen([sys.executable, "-c", HOLD_LOCK, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(OutputError) as err:
            FolderLock(tmp_path).acquire()
        msg = str(err.value)
        assert "\n" not in msg and f"pid {holder.pid}" in msg and "holder --of this folder" in msg
        assert msg.startswith(f"{tmp_path}: output folder in use by another run")
    finally:
        holder.kill()
        holder.wait()
    with caplog.at_level(logging.WARNING):  # SIGKILL left the lock file: the kernel dropped the lock
        with FolderLock(tmp_path) as lock:
            assert lock.held
    assert f"took over the stale lock of pid {holder.pid}" in caplog.text
    assert not (tmp_path / ".da4ad.lock").exists()


def test_lock_without_flock_uses_an_exclusive_file(tmp_path, monkeypatch, caplog):
    def no_flock(fd, op):
        raise OSError(errno.ENOLCK, "No locks available")
    monkeypatch.setattr(O.fcntl, "flock", no_flock)
    with FolderLock(tmp_path):
        with pytest.raises(OutputError, match=f"pid {os.getpid()}"):
            FolderLock(tmp_path).acquire()  # this process is alive: refused
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    (tmp_path / ".da4ad.lock").write_text(json.dumps({"pid": int(dead), "host": O.socket.gethostname(),
                                                      "command": "gone", "started": "then"}))
    with caplog.at_level(logging.WARNING):
        with FolderLock(tmp_path) as lock:
            assert lock.held
    assert f"took over the stale lock of pid {dead}" in caplog.text


DISK_FULL_WRITERS = textwrap.dedent('''
    import resource, signal, sys
    import numpy as np
    from da4ad.io.errors import OutputError
    from da4ad.io.records import ImuSample
    from da4ad.io.writer import LogWriter, TumWriter
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (20000, 20000))
    kind, path = sys.argv[1], sys.argv[2]
    rng = np.random.default_rng(0)
    try:
        if kind == "mcap":
            with LogWriter(path, chunk_size=4096, compression="none") as w:
                for i in range(5000):
                    w.write_imu("/imu", ImuSample(10**18 + i, rng.normal(size=3), rng.normal(size=3)), 0.0, 0.0)
        else:
            with TumWriter(path) as w:
                for i in range(5000):
                    w.write(10**18 + i, rng.normal(size=3), np.array([0.0, 0.0, 0.0, 1.0]))
    except OutputError as err:
        print(err)
        sys.exit(2)
''')


@pytest.mark.parametrize("kind", ["mcap", "tum"])
def test_writers_on_a_full_disk_fail_in_one_line_and_leave_nothing(tmp_path, kind):
    path = tmp_path / f"out.{kind}"
    proc = subprocess.run([sys.executable, "-c", DISK_FULL_WRITERS, kind, str(path)], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert proc.stdout.strip() == f"{path}: cannot write: File too large (out of disk space or over a file size limit)"
    assert list(tmp_path.iterdir()) == []  # no final name, no temp file


# --------------------------------------------------------------------------- replays

def test_tf_static_is_stamped_at_the_start_of_the_replayed_log(clip, earlier):
    log_info = LogReader(clip["online"]).summary()
    reader = LogReader(earlier / "fused.mcap")
    info = reader.summary()
    tf = info.topics["/tf_static"]
    assert tf.first_ns == log_info.start_ns == info.start_ns  # not 0: the span is the replay's
    assert info.duration_s < 3.0
    stamps = [t.stamp_ns for t in reader.static_transforms()]
    assert stamps and set(stamps) == {log_info.start_ns}


@pytest.mark.slow
def test_two_replays_into_one_folder(clip, tmp_path, capsys):
    """The second run is refused at once naming the first; the first completes valid."""
    from da4ad import cli
    out = tmp_path / "out"
    first = subprocess.Popen([sys.executable, "-m", "da4ad.cli", *replay_args(clip, out)],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 240
        while not (out / ".da4ad.lock").exists() or not (out / ".da4ad.lock").read_text():
            assert first.poll() is None and time.monotonic() < deadline, "the first run never took the folder"
            time.sleep(0.05)
        rc = cli.main(replay_args(clip, out, "--start", "1.0"))
        line = capsys.readouterr().err.strip()
        assert rc == 2 and "\n" not in line
        assert line.startswith(f"da4ad: error: {out}: output folder in use by another run (pid {first.pid} ")
        assert "replay" in line
        assert first.wait(timeout=240) == 0, first.stderr.read()[-3000:]
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
    snap = check_folder(out)
    assert set(snap) == set(REPLAY_OUTPUTS) and temps(out) == []
    assert json.loads((out / "metrics.json").read_text())["complete"] is True
    assert fused_log_record(out)["complete"] == "true"


@pytest.mark.parametrize("stage, plots_left", [("processing:300", PLOTS), ("closing", []), ("plots", PLOTS[:1]),
                                               ("report", PLOTS), ("commit", PLOTS)])
def test_sigint_at_each_stage(clip, earlier, tmp_path, monkeypatch, capsys, stage, plots_left):
    """Ctrl-C in each stage of a replay over an earlier run's folder: exit 130, one line,
    metrics.json and report.md written, every output valid or absent, one set (none of the
    earlier run's files left), and whatever is incomplete says so."""
    out = tmp_path / "out"
    shutil.copytree(earlier, out)
    rc = run_in_process(replay_args(clip, out), stage, monkeypatch)
    assert rc == 130 and "interrupted" in capsys.readouterr().err
    snap = check_folder(out)
    assert temps(out) == [] and not (out / ".da4ad.lock").exists()
    assert set(snap) == set(REPLAY_OUTPUTS) - set(PLOTS) | set(plots_left)
    assert all(snap[n] != sha(earlier / n) for n in ["metrics.json", "report.md"])  # the new run's set
    m = json.loads((out / "metrics.json").read_text())
    manifest = json.loads((out / ".da4ad.outputs.json").read_text())
    record = fused_log_record(out)
    if stage.startswith("processing"):
        assert m["interrupted"] is True and m["complete"] is False and m["interrupted_stage"] == "processing"
        assert record["complete"] == "false" and "during processing" in record["reason"]
        assert 0 < int(record["epochs"]) == LogReader(out / "fused.mcap").summary().topics[FUSED_TOPIC].message_count
        assert m["log_span_s"] < float(END_S) - 0.2 and manifest["complete"] is False
        assert "**incomplete**" in (out / "report.md").read_text()
    elif stage in ("closing", "plots"):  # the log was processed whole; the plots were cut short
        assert m["interrupted"] is True and m["interrupted_stage"] == "plots" and m["complete"] is False
        assert m["plots"] == plots_left and "plots not finished are absent" in m["reason"]
        assert record["complete"] == "true" and manifest["complete"] is False
    else:  # Ctrl-C while the last files were written: they were finished first, then it acted
        assert m["complete"] is True and m["interrupted"] is False and manifest["complete"] is True
        assert record["complete"] == "true" and m["plots"] == PLOTS


@pytest.mark.parametrize("stage", ["processing:300", "plots", "commit"])
def test_sigterm_at_each_stage(clip, earlier, tmp_path, monkeypatch, capsys, stage):
    """SIGTERM is handled as Ctrl-C: exit 143 with one line naming SIGTERM, every output valid,
    one set, no temporary file or lock left, and what is incomplete says so (with SIGTERM as
    the reason)."""
    out = tmp_path / "out"
    shutil.copytree(earlier, out)
    rc = run_in_process(replay_args(clip, out), stage, monkeypatch, "term")
    err = capsys.readouterr().err
    assert rc == 143 and "Traceback" not in err
    assert [ln for ln in err.splitlines() if ln.startswith("da4ad")] == [
        "da4ad: interrupted (SIGTERM); outputs written so far are closed and valid (an unfinished one is "
        "marked incomplete)"]
    snap = check_folder(out)
    assert temps(out) == [] and not (out / ".da4ad.lock").exists()
    assert all(snap[n] != sha(earlier / n) for n in ["metrics.json", "report.md"])  # the new run's set
    m = json.loads((out / "metrics.json").read_text())
    record = fused_log_record(out)
    if stage.startswith("processing"):
        assert m["complete"] is False and m["interrupted_stage"] == "processing"
        assert "(SIGTERM) during processing" in m["reason"] and "(SIGTERM)" in record["reason"]
        assert record["complete"] == "false" and "**incomplete**" in (out / "report.md").read_text()
    elif stage == "plots":
        assert m["complete"] is False and m["interrupted_stage"] == "plots" and "(SIGTERM)" in m["reason"]
        assert record["complete"] == "true"
    else:  # in the commit: deferred to its end, the set is whole
        assert m["complete"] is True and record["complete"] == "true"
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL  # the CLI put the handler back


@pytest.mark.slow
def test_sigterm_from_outside_a_real_process(clip, tmp_path):
    """``kill PID`` (SIGTERM) from another process while a replay runs: exit 143, one line, and
    every file under a final name whole (valid, or marked incomplete); no temporary file left."""
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "da4ad.cli", *replay_args(clip, out)[:-2]],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while proc.poll() is None and time.monotonic() < deadline:  # fused epochs are being written
        tum = [p for p in out.glob(".fused.tum.*") if O.parse_temp_name(p.name)] if out.is_dir() else []
        if tum and tum[0].stat().st_size > 0:  # the first buffer of poses flushed
            break
        time.sleep(0.02)
    proc.send_signal(signal.SIGTERM)
    _stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 143, stderr[-3000:]
    assert "Traceback" not in stderr and "interrupted (SIGTERM)" in stderr
    check_folder(out)
    assert temps(out) == [] and not (out / ".da4ad.lock").exists()
    m = json.loads((out / "metrics.json").read_text())
    assert m["interrupted"] is True and "SIGTERM" in m["reason"]
    assert json.loads((out / ".da4ad.outputs.json").read_text())["complete"] is False


@pytest.mark.slow
def test_sigint_to_a_real_process(clip, tmp_path):
    out = tmp_path / "out"
    proc = run_cli(replay_args(clip, out), "processing:300")
    assert proc.returncode == 130, proc.stderr[-3000:]
    assert "interrupted" in proc.stderr and "Traceback" not in proc.stderr
    check_folder(out)
    assert json.loads((out / "metrics.json").read_text())["interrupted"] is True
    assert fused_log_record(out)["complete"] == "false"


@pytest.mark.slow
@pytest.mark.parametrize("stage", ["processing:300", "plots", "report", "commit"])
def test_sigkill_at_each_stage(clip, earlier, tmp_path, stage):
    """SIGKILL over an earlier run's folder: no invalid file under a final name. Before the
    commit the earlier set is untouched (only hidden temporary files beside it); in the commit
    the next run into the folder completes it: then the folder is the new set, whole."""
    out = tmp_path / "out"
    shutil.copytree(earlier, out)
    before = snapshot(out)
    proc = run_cli(replay_args(clip, out), stage, "kill")
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-3000:]
    for name in snapshot(out):
        check_valid(out / name)
    if stage == "commit":
        assert (out / ".da4ad.commit.json").exists()
        recover_folder(out, REPLAY_OUTPUTS)
        snap = check_folder(out)
        assert set(snap) == set(REPLAY_OUTPUTS)
        assert all(snap[n] != before[n] for n in ["metrics.json", "report.md"])
        assert json.loads((out / "metrics.json").read_text())["complete"] is True
    else:
        assert snapshot(out) == before and temps(out)  # the earlier set whole, the new one's temps
        recover_folder(out, REPLAY_OUTPUTS)
        assert temps(out) == [] and snapshot(out) == before
    assert not (out / ".da4ad.commit.json").exists()


def test_a_failed_run_keeps_the_earlier_set(clip, earlier, tmp_path, monkeypatch, capsys):
    """A run that fails mid-log (here the reader meets a damaged log after 300 messages) over an
    earlier run's folder: exit 2, one line, the earlier set untouched, nothing left behind."""
    from da4ad import cli
    out = tmp_path / "out"
    shutil.copytree(earlier, out)
    before = snapshot(out)
    real = LogReader.messages

    def messages(self, *args, **kwargs):
        for k, item in enumerate(real(self, *args, **kwargs)):
            if k == 300:
                raise LogError(f"{self.path}: corrupt chunk at byte 12345")
            yield item

    monkeypatch.setattr(LogReader, "messages", messages)
    assert cli.main(replay_args(clip, out)) == 2
    one_line_error(capsys.readouterr().err, "corrupt chunk at byte 12345")
    assert snapshot(out) == before and temps(out) == [] and not (out / ".da4ad.lock").exists()


@pytest.mark.slow
@pytest.mark.parametrize("over_earlier", [False, True])
def test_disk_full_replay(clip, earlier, tmp_path, over_earlier):
    """Files limited to 200 kB (the Foxglove file with images outgrows it): exit 2 with one line
    naming the file, no traceback; no partial file under a final name (the earlier set whole)."""
    out = tmp_path / "out"
    if over_earlier:
        shutil.copytree(earlier, out)
    before = snapshot(out) if over_earlier else {}
    proc = run_cli(replay_args(clip, out), limit_bytes=200_000)
    assert proc.returncode == 2
    line = one_line_error(proc.stderr, "File too large (out of disk space or over a file size limit)")
    assert f"{out / 'fused_foxglove.mcap'}: cannot " in line
    if over_earlier:
        assert snapshot(out) == before and temps(out) == []
    else:
        assert not out.exists()  # the run created the folder and committed nothing


@pytest.mark.slow
def test_disk_full_on_a_tiny_tmpfs(clip, tmp_path):
    """A real ENOSPC: --out on a 300 kB tmpfs in a private mount namespace (skipped where the
    machine does not allow one)."""
    mnt = tmp_path / "tiny"
    mnt.mkdir()
    probe = subprocess.run(["unshare", "-m", "sh", "-c", f"mount -t tmpfs -o size=300k tmpfs {mnt}"],
                           capture_output=True, text=True)
    if probe.returncode != 0:
        pytest.skip(f"no private tmpfs here: {probe.stderr.strip()}")
    argv = [sys.executable, "-m", "da4ad.cli", *replay_args(clip, mnt / "out")]
    script = f"mount -t tmpfs -o size=300k tmpfs {mnt} && " + " ".join(f"'{a}'" for a in argv) + \
        f"; rc=$?; find {mnt} -mindepth 1 > {tmp_path}/listing 2>&1; exit $rc"
    proc = subprocess.run(["unshare", "-m", "sh", "-c", script], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr[-3000:]
    one_line_error(proc.stderr, "No space left on device")
    assert (tmp_path / "listing").read_text().split() == []  # no file, no temp, no folder left
