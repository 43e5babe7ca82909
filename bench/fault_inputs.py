"""The fault-input table of issue 18: bad inputs and faults against the ``da4ad`` command line,
each run as a real CLI subprocess and classified by what it did.

World. One tiny world in a work folder, made with the project's own Python API: a short
simulated mapping clip with its map and an online clip (``CLIP_S`` seconds of the default
route), the online clip rewritten by the mcap library in small chunks (so that a damaged chunk
loses a fraction of a second, not half the log), and a small hand-written log of many chunks for
the ``info`` cases. A clean replay of the online clip is the reference: its horizontal RMS
(fused.tum against the log's ground truth) and its fused epochs. A complete earlier run's folder
is copied under the cases that write over one.

Cases. Every reproduction of the issue (two runs into one ``--out``, damaged chunks, byte flips,
``info --recover``, SIGINT while processing and while writing plots, SIGKILL, a killed or failed
run over a previous one, a full disk, map paths with ``%41`` and ``#``, damaged maps, alias bombs,
duplicate keys, camera lists, invalid UTF-8, bad numeric arguments, missing inputs, images not of
their camera, missing camera_info or /tf_static, crafted weights, the /tf_static timeline) and
more of each kind: truncations at several offsets, random files as logs, maps, configs and
weights, wrong types and unknown keys, negative and NaN values in configs, directories given as
files, unreadable files (a bench run as root drops CAP_DAC_OVERRIDE in the child), and
the other commands' outputs (simulate, build-map, localize) under faults. Each case builds its
faulty input in its own folder and runs ``python -m da4ad.cli ARGS`` with a timeout (a hang);
signals at a named stage come from a small hook module loaded before ``da4ad.cli.main`` in the
child (the same process otherwise), disk full from RLIMIT_FSIZE set in the child (SIGXFSZ
ignored: writes fail with EFBIG as on a full disk).

Outcomes.
- ``error``: exit 2, no traceback, one message line on stderr (log lines ``INFO``/``WARNING`` and
  Python warnings aside) starting with ``da4ad``, naming what the case says it must (the file,
  key, topic or byte offset), outputs valid or absent (absent when the case says the error must
  come before any output), an earlier run's set untouched.
- ``graceful``: the case's success exit (0; 1 for ``info --recover`` on data-losing damage), outputs
  valid, the fault counted where the case names the counter, and for replays the fused
  horizontal RMS within ``RMS_BOUND_M`` of the clean run's and at least ``MIN_COVERAGE`` of the
  window's IMU epochs fused, unless metrics.json counts a fault that explains it.
- ``interrupted``: exit 130 after SIGINT, 143 after SIGTERM (or the SIGKILL of a kill case), every file under a
  final name valid, metrics.json saying what was done; a kill case's next run into the folder
  exits 0 with a valid, complete set and no temporary file left.
- ``bad_error``: exit 2 but the message is not one line (or one of more than ``MAX_MESSAGE_CHARS``
  characters), does not name what it must, or the run
  left outputs behind (or changed an earlier set).
- ``silent_wrong``: a success (or interrupted) exit with invalid or inconsistent outputs, a fault
  not counted, an RMS or coverage far off the clean run without a fault counted, or a bad input
  accepted.
- ``traceback``, ``hang`` (no exit within the timeout), ``crash`` (any other exit).
A case lists the outcomes it accepts; any other is a bug (``as_expected`` false).

Outputs valid: every visible file under the output folder readable by its reader (MCAP by the
mcap library's reader and by da4ad's LogReader with every chunk verified, the message counts
equal; fused.tum by read_tum, 8 columns, finite; CSV rectangular; JSON parses; PNG decodes with
PIL; a map opens with MapDB), the folder manifest naming exactly the visible files, no temporary
file, lock or commit journal left (temporary files are allowed only after a SIGKILL, and the next
run must remove them), and for a replay the files agreeing with each other (metrics.json's
``complete`` / ``interrupted``, fused epochs in metrics.json, fused.mcap and fused.tum, camera
epochs in measurements.csv, the plots metrics.json lists).

    .venv/bin/python bench/fault_inputs.py [--jobs 2] [--only SUBSTRING ...] [--work DIR]
        [--out docs/results/fault_inputs.json] [--timeout-s 120] [--reuse-world] [--list]
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import math
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from provenance import provenance  # bench/provenance.py

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from log_testkit import Message, rewrite_log, simulated_clip  # noqa: E402  (tests/log_testkit.py)

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "docs" / "results" / "fault_inputs.json"
DEFAULT_WORK = Path(tempfile.gettempdir()) / "fault_inputs" / "work"
PY = sys.executable
CLIP_S = 4.0  # s of simulated drive in the mapping and the online clip
TIMEOUT_S = 120.0  # s a case may run before it counts as a hang
RMS_BOUND_M = 0.25  # m a graceful replay's fused horizontal RMS may exceed the clean run's by
MIN_COVERAGE = 0.75  # fused epochs / IMU samples in the replayed window (the clean run: ~0.95)
SEED = 18  # every random byte of every faulty input derives from it
MAX_MESSAGE_CHARS = 1000  # an error line longer than this is not a readable one-line message
KEPT_MESSAGE_CHARS = 2000  # characters of a message kept in the JSON
INTERRUPTED_CODES = (130, 143)  # exits after SIGINT, SIGTERM

IMU = "/imu/data"
IMAGE = "/camera/front/image/compressed"
INFO = "/camera/front/camera_info"
TF = "/tf_static"
GT = "/ground_truth/odometry"
FUSED = "/da4ad/odometry"
OUTCOMES = ("error", "graceful", "interrupted", "bad_error", "silent_wrong", "traceback", "hang", "crash")
GOOD = ("error", "graceful", "interrupted")
DEFINITIONS = {
    "error": f"exit 2, one message line (at most {MAX_MESSAGE_CHARS} characters) starting with 'da4ad' naming "
             "the file/key/topic/offset the case names, no traceback, outputs valid or absent (absent for input "
             "errors), an earlier set untouched",
    "graceful": f"success exit, outputs valid and consistent, the fault counted where the case names a "
                f"counter; replays: fused horizontal RMS within {RMS_BOUND_M} m of the clean run's and "
                f">= {MIN_COVERAGE:.0%} of the window's IMU epochs fused, unless a counted fault explains it",
    "interrupted": "exit 130 after SIGINT or 143 after SIGTERM (or killed by SIGKILL in a kill case), every file under a final "
                   "name valid, metrics.json saying what was processed; after a kill the next run into "
                   "the folder completes with a valid set and no temporary file",
    "bad_error": "exit 2 with a message of several lines or of an unreadable length, or not naming what it "
                 "must, or outputs left behind / an earlier set changed",
    "silent_wrong": "success or interrupted exit with invalid or inconsistent outputs, a fault not "
                    "counted, an RMS or coverage far off the clean run with no fault counted, or a bad "
                    "input accepted",
    "traceback": "a Python traceback on stderr",
    "hang": "no exit within the timeout (killed)",
    "crash": "any other exit status",
}

TEMP_RE = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)\.(?P<token>[0-9a-f]{8})\.partial(?:-journal|-wal|-shm)?$")
LOG_LINE_RE = re.compile(r"^(DEBUG|INFO|WARNING) \S+: ")
PY_WARNING_RE = re.compile(r"^\S.*:\d+: \w*Warning: ")
LOCK, JOURNAL, MANIFEST = ".da4ad.lock", ".da4ad.commit.json", ".da4ad.outputs.json"


# --------------------------------------------------------------------------- the world

@dataclass(frozen=True)
class Truth:
    """Ground truth of the online clip: stamps (ns) and horizontal positions (m)."""

    t_ns: np.ndarray
    xy: np.ndarray

    def horizontal_rms(self, tum: Path) -> tuple[float, int]:
        """(horizontal RMS in m, epochs compared) of a TUM file against this truth."""
        from da4ad.io.tum import read_tum

        t, p, _ = read_tum(tum)
        inside = (t >= self.t_ns[0]) & (t <= self.t_ns[-1])
        if not inside.any():
            return float("nan"), 0
        rel = (t[inside] - self.t_ns[0]).astype(float)
        ref = (self.t_ns - self.t_ns[0]).astype(float)
        ex = p[inside, 0] - np.interp(rel, ref, self.xy[:, 0])
        ey = p[inside, 1] - np.interp(rel, ref, self.xy[:, 1])
        return float(np.sqrt(np.mean(ex ** 2 + ey ** 2))), int(inside.sum())


@dataclass(frozen=True)
class Clip:
    mapping: Path
    online: Path
    map: Path
    chunked: Path  # the online clip rewritten by the mcap library in ~64 kB chunks
    truth: Truth
    imu_ns: np.ndarray  # the online clip's IMU stamps (coverage of a window)


@dataclass(frozen=True)
class Clean:
    """The reference replay of the online clip."""

    out: Path  # its folder: the earlier set of the cases that write over one
    rms_m: float
    epochs: int
    metrics: dict[str, Any]


class World:
    """The inputs every case derives from, each made on first use (thread-safe)."""

    def __init__(self, root: Path, reuse: bool = False, timeout_s: float = TIMEOUT_S) -> None:
        self.root = root
        self.reuse = reuse
        self.timeout_s = timeout_s
        self._lock = threading.RLock()
        self._cache: dict[str, Any] = {}

    def _get(self, key: str, make: Callable[[], Any]) -> Any:
        with self._lock:
            if key not in self._cache:
                self._cache[key] = make()
            return self._cache[key]

    @property
    def tiny(self) -> Path:
        """A 3 s hand-written log of a dozen small chunks (IMU, truth, 64x32 images)."""
        return self._get("tiny", lambda: write_tiny_log(self.root / "tiny" / "tiny.mcap"))

    @property
    def weights(self) -> Path:
        from da4ad.visual_meas.network import default_weights_path
        return default_weights_path()

    @property
    def clip(self) -> Clip:
        return self._get("clip", self._make_clip)

    @property
    def clean(self) -> Clean:
        return self._get("clean", self._make_clean)

    def _make_clip(self) -> Clip:
        from da4ad.io.reader import LogReader

        folder = self.root / "clip"
        ready = folder / "ready.json"
        if not (self.reuse and ready.exists()):
            shutil.rmtree(folder, ignore_errors=True)
            from da4ad.visual_meas.config import load_mapping_config
            from da4ad.visual_meas.mapping import main as build_map

            logs = simulated_clip(folder, CLIP_S)
            mapping, online = logs["mapping"], logs["online"]
            build_map(load_mapping_config(), mapping, folder / "map.db", progress=False)
            rewrite_log(online, folder / "online_chunked.mcap", chunk_size=64_000)
            ready.write_text(json.dumps({"mapping": str(mapping), "online": str(online)}))
        paths = json.loads(ready.read_text())
        online = Path(paths["online"])
        gt = [rec for _, rec in LogReader(online).messages([GT])]
        imu = [rec.stamp_ns for _, rec in LogReader(online).messages([IMU])]
        truth = Truth(np.array([g.stamp_ns for g in gt], dtype=np.int64),
                      np.array([[g.position[0], g.position[1]] for g in gt], dtype=float))
        return Clip(Path(paths["mapping"]), online, folder / "map.db", folder / "online_chunked.mcap",
                    truth, np.array(imu, dtype=np.int64))

    def _make_clean(self) -> Clean:
        clip = self.clip
        out = self.root / "clean" / "out"
        shutil.rmtree(out.parent, ignore_errors=True)
        out.parent.mkdir(parents=True)
        argv = ["replay", str(clip.online), "--map", str(clip.map), "--out", str(out), "-q"]
        proc = subprocess.run([PY, "-m", "da4ad.cli", *argv], capture_output=True, text=True,
                              timeout=self.timeout_s * 2, cwd=out.parent)
        if proc.returncode != 0:
            raise SystemExit(f"fault_inputs: the clean reference replay failed (exit {proc.returncode}): "
                             f"{proc.stderr.strip().splitlines()[-1:]}")
        rms, _ = clip.truth.horizontal_rms(out / "fused.tum")
        metrics = json.loads((out / "metrics.json").read_text())
        return Clean(out, rms, int(metrics["fused_epochs"]), metrics)


def write_tiny_log(path: Path, seconds: float = 3.0, seed: int = SEED) -> Path:
    """IMU 200 Hz, truth 100 Hz, 64x32 JPEG images and camera_info at 10 Hz, one static transform,
    in chunks of ~12 kB (a dozen or more), written by da4ad's LogWriter."""
    from da4ad.io.records import CameraFrame, CameraInfo, ImuSample, PoseStamped, StaticTransform
    from da4ad.io.writer import LogWriter

    path.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    K = np.array([[40.0, 0.0, 31.5], [0.0, 40.0, 15.5], [0.0, 0.0, 1.0]])
    info = CameraInfo("front", 64, 32, K, np.eye(4))
    t0 = 1_700_000_000_000_000_000
    with LogWriter(path, chunk_size=12_000) as w:
        w.write_tf_static([StaticTransform("base_link", "camera_front", np.eye(4), t0)], stamp_ns=t0)
        for i in range(int(seconds * 200)):
            t = t0 + i * 5_000_000
            w.write_imu(IMU, ImuSample(t, rng.normal(0, 0.1, 3), rng.normal(0, 1, 3)), 1e-6, 1e-4)
            if i % 2 == 0:
                w.write_odometry(GT, PoseStamped(t, rng.normal(0, 9, 3), np.array([0, 0, 0, 1.0]),
                                                 "map", "base_link"))
            if i % 20 == 0:
                w.write_camera_info(INFO, info, t, publish_tf=False)
                img = rng.integers(0, 255, (32, 64, 3), dtype=np.uint8)
                w.write_image(IMAGE, CameraFrame(t, "front", img, info), jpeg_quality=80)
    return path


# --------------------------------------------------------------------------- faulty inputs

def chunks(path: Path) -> list[tuple[int, int]]:
    """(offset, length) of every chunk record, in file order, from the summary's chunk index."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None, path
    return sorted((c.chunk_start_offset, c.chunk_length) for c in summary.chunk_indexes)


def summary_start(path: Path) -> int:
    """The footer's summary_start field (the byte where the summary section begins)."""
    data = path.read_bytes()
    return int.from_bytes(data[-8 - 12:-12], "little")


def damaged(src: Path, dst: Path, edit: Callable[[bytearray], bytearray | None]) -> Path:
    data = bytearray(src.read_bytes())
    data = edit(data) or data
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.write_bytes(bytes(data))
    return dst


def zero(a: int, b: int) -> Callable[[bytearray], None]:
    def edit(d: bytearray) -> None:
        d[a:b] = bytes(b - a)
    return edit


def flips(positions: Sequence[int], mask: int = 0x5A) -> Callable[[bytearray], None]:
    def edit(d: bytearray) -> None:
        for p in positions:
            d[p] ^= mask
    return edit


def cut(at: int) -> Callable[[bytearray], bytearray]:
    return lambda d: d[:at]


def insert(at: int, junk: bytes) -> Callable[[bytearray], bytearray]:
    return lambda d: d[:at] + bytearray(junk) + d[at:]


def random_bytes(n: int, seed: int) -> bytes:
    return np.random.default_rng(seed).integers(0, 256, n, dtype=np.uint8).tobytes()


def write(path: Path, data: str | bytes) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data.encode() if isinstance(data, str) else data)
    return path


def reencoded(data: bytes, change: Callable[[np.ndarray], tuple[str, bytes]]) -> bytes:
    """A CompressedImage (CDR) with its picture changed: ``change(bgr) -> (format, bytes)``."""
    import cv2
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    typename = "sensor_msgs/msg/CompressedImage"
    msg = store.deserialize_cdr(data, typename)
    bgr = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_COLOR)
    fmt, buf = change(bgr)
    new = store.types[typename](header=msg.header, format=fmt, data=np.frombuffer(buf, np.uint8).copy())
    return bytes(store.serialize_cdr(new, typename))


def jpeg(img: np.ndarray) -> bytes:
    import cv2
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()


def image_change(kind: str) -> Callable[[np.ndarray], tuple[str, bytes]]:
    import cv2

    return {
        "640x480": lambda bgr: ("jpeg", jpeg(cv2.resize(bgr, (640, 480)))),
        "grey": lambda bgr: ("jpeg", jpeg(cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))),
        "png": lambda bgr: ("png", cv2.imencode(".png", bgr)[1].tobytes()),
        "garbage": lambda bgr: ("jpeg", random_bytes(2000, SEED)),
    }[kind]


def billion_laughs(levels: int = 9) -> str:
    lines = ['a0: &a0 ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]']
    for i in range(1, levels):
        lines.append(f"a{i}: &a{i} [" + ",".join([f"*a{i - 1}"] * 9) + "]")
    return "\n".join(lines) + "\n"


def crafted_weights(src: Path, dst: Path, edit_meta: Callable[[dict[str, Any]], None] | None = None,
                    edit_state: Callable[[dict[str, Any]], None] | None = None) -> Path:
    """A copy of a safetensors weights file with its metadata (``*_conf`` entries as JSON) or
    tensors edited; the JSON beside it copied."""
    from safetensors import safe_open
    from safetensors.torch import save_file

    with safe_open(str(src), framework="pt") as f:
        state = {k: f.get_tensor(k) for k in f.keys()}
        meta: dict[str, Any] = dict(f.metadata() or {})
    meta = {k: json.loads(v) if k.endswith("_conf") else v for k, v in meta.items()}
    if edit_meta:
        edit_meta(meta)
    if edit_state:
        edit_state(state)
    dst.parent.mkdir(parents=True, exist_ok=True)
    save_file(state, str(dst), metadata={k: v if isinstance(v, str) else json.dumps(v) for k, v in meta.items()})
    if src.with_suffix(".json").exists():
        shutil.copyfile(src.with_suffix(".json"), dst.with_suffix(".json"))
    return dst


def map_with_sqlite_edit(src: Path, dst: Path, sql: str) -> Path:
    import sqlite3

    shutil.copyfile(src, dst)
    con = sqlite3.connect(dst)
    con.executescript(sql)
    con.close()
    return dst


# --------------------------------------------------------------------------- running a case

@dataclass
class Run:
    """One case's command and what its outcome must be."""

    argv: list[str]  # arguments after ``da4ad``
    out: Path | None = None  # the folder the command writes (inspected after the run)
    expect: tuple[str, ...] = ("error",)
    needles: tuple[str, ...] = ()  # strings an error line must hold (file, key, topic, offset)
    stage: str | None = None  # hook stages ("processing:300", "plots", ...; "+"-joined)
    action: str = "int"  # int (SIGINT) | term (SIGTERM) | kill (SIGKILL) at the stage
    fsize: int | None = None  # RLIMIT_FSIZE of the child, bytes
    modes_bind: bool = False  # file modes bind the command (as root: without CAP_DAC_OVERRIDE)
    earlier: bool = False  # out starts as a copy of the clean run's folder
    no_out: bool = False  # an error must leave no output folder
    must_count: tuple[str, ...] = ()  # metrics.json faults that must be > 0 on success
    window: tuple[float | None, float | None] = (None, None)  # --start / --end (coverage)
    rms: bool = False  # compare fused.tum with the clip's ground truth
    ok_codes: tuple[int, ...] = (0,)  # success exits
    stdout_needles: tuple[str, ...] = ()  # a success must print these
    sigint_on: str | None = None  # a real SIGINT (or ``sig``) once this glob exists under out ...
    sigint_delay_s: float = 0.0  # ... and this many seconds have passed
    sig: int = signal.SIGINT  # the signal sigint_on sends (SIGINT or SIGTERM)
    held: Path | None = None  # a damaged log: coverage counts the IMU samples it still holds
    alongside: list[str] | None = None  # a first run into out; this one starts once it holds the lock
    # (the first pauses after 300 log messages until this one has exited)
    then: list[str] | None = None  # a follow-up run into out (after a kill): must succeed, whole
    check: Callable[[Path], list[str]] | None = None  # extra problems found after the run
    unchanged: tuple[Path, ...] = ()  # files the run must not change
    require: tuple[str, ...] = ()  # files out must hold after a success or an interruption (replays:
    # REPLAY_CORE, or INTERRUPTED_REPLAY after exit 130 / 143)


@dataclass(frozen=True)
class Case:
    name: str
    group: str
    build: Callable[["World", Path], Run]
    needs: str = "clip"  # what of the world it needs: none | tiny | clip (the logs) | clean


@dataclass
class Row:
    case: str
    group: str
    command: str
    exit_code: int | None
    outcome: str
    as_expected: bool
    expected: list[str]
    message: str
    outputs: str  # valid | absent | invalid | earlier set kept | n/a
    rms_m: float | None = None
    clean_rms_m: float | None = None
    epochs: int | None = None
    faults_counted: dict[str, Any] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)  # degraded results that counted faults explain
    wall_s: float = 0.0


HOOKS = textwrap.dedent('''
    """Stops a da4ad command at named stages (bench/fault_inputs.py):
    python hook_run.py STAGES ACTION ARGS... ; STAGES "+"-joined; ACTION int (SIGINT) | term | kill."""
    import os, signal, sys

    stages, action, argv = sys.argv[1].split("+"), sys.argv[2], sys.argv[3:]

    def hit():
        os.kill(os.getpid(), {"kill": signal.SIGKILL, "term": signal.SIGTERM}.get(action, signal.SIGINT))

    for stage in stages:
        if stage.startswith(("processing", "hold")):  # after N log messages: the signal, or
            # (hold:N:PATH) a pause until PATH exists (at most 300 s), the output folder held
            import time
            from da4ad.io.reader import LogReader
            parts = stage.split(":", 2)
            n, real = int(parts[1]), LogReader.messages
            def act(_parts=parts):
                if _parts[0] == "processing":
                    return hit()
                t0 = time.monotonic()
                while not os.path.exists(_parts[2]) and time.monotonic() - t0 < 300:
                    time.sleep(0.05)
            def messages(self, *a, _n=n, _real=real, _act=act, **k):
                for i, item in enumerate(_real(self, *a, **k)):
                    if i == _n:
                        _act()
                    yield item
            LogReader.messages = messages
        elif stage == "closing":  # the log processed, the Foxglove file closing
            from da4ad import foxglove
            real_finish = foxglove.FoxgloveOutput.finish
            def finish(self, *a, **k):
                hit()
                return real_finish(self, *a, **k)
            foxglove.FoxgloveOutput.finish = finish
        elif stage == "plots":  # inside the second PNG's savefig, part of it written
            from matplotlib.figure import Figure
            real_save, count = Figure.savefig, [0]
            def savefig(self, fname, *a, **k):
                count[0] += 1
                if count[0] == 2:
                    partial = b"\\x89PNG\\r\\n\\x1a\\n" + bytes(100)
                    if hasattr(fname, "write"):
                        fname.write(partial)
                        fname.flush()
                    else:
                        with open(fname, "wb") as f:
                            f.write(partial)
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
        elif stage == "commit":  # after the third rename of the output set's commit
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
            raise SystemExit(f"hook_run: unknown stage {stage}")

    from da4ad.cli import main
    sys.exit(main(argv))
''')

# Runs a command with a file size limit (SIGXFSZ ignored: writes past it fail with EFBIG) and/or
# without root's permission override (CAP_DAC_OVERRIDE and CAP_DAC_READ_SEARCH dropped from the
# bounding set, so that file modes bind root too), by exec: the limits hold for the command itself.
LIMITED_EXEC = textwrap.dedent('''
    import ctypes, os, resource, signal, sys
    fsize, drop_dac, argv = int(sys.argv[1]), sys.argv[2] == "1", sys.argv[3:]
    if fsize > 0:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))
    if drop_dac:
        libc = ctypes.CDLL(None, use_errno=True)
        for cap in (1, 2):  # CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH
            if libc.prctl(24, cap, 0, 0, 0) != 0:  # PR_CAPBSET_DROP
                raise SystemExit(f"limited_exec: cannot drop capability {cap}: errno {ctypes.get_errno()}")
    os.execv(argv[0], argv)
''')


@dataclass
class Proc:
    rc: int | None  # None: timed out (killed)
    stdout: str
    stderr: str
    wall_s: float


_RUNNING: set[subprocess.Popen] = set()  # children alive: killed if the bench itself stops
_RUNNING_LOCK = threading.Lock()


def kill_running() -> None:
    """SIGKILL the process group of every child still running (each was started in its own)."""
    with _RUNNING_LOCK:
        for proc in list(_RUNNING):
            if proc.poll() is None:
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass


class Launch:
    """One child process of a case, its stdout/stderr in files of the case folder."""

    def __init__(self, run: Run, argv: list[str], case_dir: Path, tag: str, plain: bool = False,
                 stage: str | None = None) -> None:
        """``plain``: without the case's stage hooks and limits; ``stage``: these hooks instead."""
        cmd = [PY, "-m", "da4ad.cli", *argv]
        stages = stage or (None if plain else run.stage)
        if stages:
            cmd = [PY, str(case_dir.parent.parent / "hook_run.py"), stages, run.action, *argv]
        drop_dac = run.modes_bind and not plain and os.geteuid() == 0
        fsize = 0 if plain or not run.fsize else run.fsize
        if fsize or drop_dac:
            cmd = [PY, "-c", LIMITED_EXEC, str(fsize), "1" if drop_dac else "0", *cmd]
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.out_path, self.err_path = case_dir / f"{tag}.stdout", case_dir / f"{tag}.stderr"
        self.t0 = time.perf_counter()
        with open(self.out_path, "wb") as o, open(self.err_path, "wb") as e:
            self.proc = subprocess.Popen(cmd, stdout=o, stderr=e, stdin=subprocess.DEVNULL, cwd=case_dir,
                                         env=env, start_new_session=True)
        with _RUNNING_LOCK:
            _RUNNING.add(self.proc)

    def wait(self, timeout_s: float) -> Proc:
        try:
            rc: int | None = self.proc.wait(timeout=max(0.0, timeout_s - (time.perf_counter() - self.t0)))
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
            rc = None
        with _RUNNING_LOCK:
            _RUNNING.discard(self.proc)
        wall = time.perf_counter() - self.t0
        return Proc(rc, self.out_path.read_text(errors="replace"), self.err_path.read_text(errors="replace"),
                    wall)


def message_lines(stderr: str) -> list[str]:
    """The lines of stderr a user reads as the command's message: log records (INFO/WARNING)
    and Python warnings (with their source line) aside."""
    lines, skip_next = [], False
    for line in stderr.splitlines():
        if skip_next and line.startswith(" "):
            skip_next = False
            continue
        skip_next = False
        if not line.strip() or LOG_LINE_RE.match(line):
            continue
        if PY_WARNING_RE.match(line):
            skip_next = True
            continue
        lines.append(line)
    return lines


def classify(expect: Sequence[str], rc: int | None, stderr: str, needles: Sequence[str],
             problems: list[str], ok_codes: Sequence[int] = (0,), kill: bool = False) -> tuple[str, str]:
    """(outcome, message) of one run; ``problems`` (output and consistency problems found) is
    extended with what the classification itself finds."""
    lines = message_lines(stderr)
    if rc is None:
        return "hang", " / ".join(lines[-2:])[:300]
    if "Traceback (most recent call last)" in stderr:
        tail = [ln for ln in stderr.strip().splitlines() if ln.strip()]
        return "traceback", (tail[-1] if tail else "")[:300]
    message = lines[0] if len(lines) == 1 else " / ".join(lines[:3])
    if kill and rc == -signal.SIGKILL:
        return ("interrupted" if not problems else "silent_wrong"), message
    if rc in INTERRUPTED_CODES:
        return ("interrupted" if not problems else "silent_wrong"), message
    if rc == 2:
        if len(lines) != 1:
            problems.append(f"{len(lines)} message lines on stderr")
        elif not lines[0].startswith("da4ad"):
            problems.append("the message does not start with 'da4ad'")
        elif len(lines[0]) > MAX_MESSAGE_CHARS:
            problems.append(f"a message line of {len(lines[0])} characters")
        for needle in needles:
            if needle not in message:
                problems.append(f"the message does not name {needle!r}")
        return ("error" if not problems else "bad_error"), message
    if rc in ok_codes:
        if "graceful" not in expect:
            problems.insert(0, f"exit {rc}: a bad input accepted")
        return ("graceful" if not problems else "silent_wrong"), message
    return "crash", message or f"exit {rc}"


# --------------------------------------------------------------------------- output checks

def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def snapshot(folder: Path) -> dict[str, str]:
    """name -> sha256 of every visible file of a folder ({} when it does not exist)."""
    if not folder.is_dir():
        return {}
    return {p.name: sha(p) for p in sorted(folder.iterdir()) if p.is_file() and not p.name.startswith(".")}


def check_file(path: Path) -> str:
    """"" when ``path`` is a whole file of its kind, else what is wrong."""
    try:
        if path.stat().st_size == 0 and path.suffix != ".tum":  # a TUM file of no epochs is empty
            return f"{path.name}: 0 bytes under a final name"
        kind = path.suffix
        if kind == ".mcap":
            from mcap.reader import make_reader
            from da4ad.io.reader import LogReader

            info = LogReader(path).summary(verify=True)
            with path.open("rb") as f:
                n = sum(1 for _ in make_reader(f).iter_messages(log_time_order=False))
            if n != info.message_count:
                return f"{path.name}: the mcap library reads {n} messages, LogReader {info.message_count}"
        elif kind == ".tum":
            from da4ad.io.tum import read_tum

            _, p, q = read_tum(path)
            if not (np.isfinite(p).all() and np.isfinite(q).all()):
                return f"{path.name}: non-finite values"
        elif kind == ".csv":
            with path.open(newline="") as f:
                rows = list(csv.reader(f))
            if not rows or any(len(r) != len(rows[0]) for r in rows):
                return f"{path.name}: not a rectangular CSV"
        elif kind == ".json":
            json.loads(path.read_text())
        elif kind == ".md":
            if not path.read_text(encoding="utf-8").strip():
                return f"{path.name}: empty"
        elif kind == ".png":
            from PIL import Image

            with Image.open(path) as im:
                im.load()
        elif kind == ".db":
            from da4ad.visual_meas.mapdb import MapDB

            with MapDB.open(path) as db:
                if len(db) == 0:
                    return f"{path.name}: a map without frames"
        elif kind in (".yaml", ".yml"):
            import yaml

            yaml.safe_load(path.read_text())
        else:
            return f"{path.name}: unexpected output"
    except Exception as err:  # any reader's failure is what this check reports
        return f"{path.name}: {type(err).__name__}: {str(err).splitlines()[0][:200] if str(err) else ''}"
    return ""


@dataclass
class Inspection:
    exists: bool
    files: dict[str, str]
    problems: list[str]
    metrics: dict[str, Any] | None = None
    temps: list[str] = field(default_factory=list)

    @property
    def state(self) -> str:
        if not self.exists:
            return "absent"
        return "invalid" if self.problems else "valid"


def inspect(out: Path, allow_temps: bool = False) -> Inspection:
    """Every file under the output folder: valid, one set, consistent."""
    if not out.exists():
        return Inspection(False, {}, [])
    if out.is_file():
        problem = check_file(out)
        return Inspection(True, {out.name: sha(out)}, [problem] if problem else [])
    problems: list[str] = []
    temps = sorted(p.name for p in out.iterdir() if TEMP_RE.match(p.name))
    if temps and not allow_temps:
        problems.append(f"temporary files left: {', '.join(temps)}")
    for name in (LOCK, JOURNAL):
        if (out / name).exists() and not allow_temps:
            problems.append(f"{name} left behind")
    files = snapshot(out)
    for name in files:
        problem = check_file(out / name)
        if problem:
            problems.append(problem)
    for sub in sorted(p.name for p in out.iterdir() if p.is_dir()):
        problems.append(f"unexpected folder {sub}/")
    manifest: dict[str, Any] | None = None
    if (out / MANIFEST).exists():
        try:
            manifest = json.loads((out / MANIFEST).read_text())
            if sorted(manifest.get("files", [])) != sorted(files) and not (out / JOURNAL).exists():
                problems.append(f"the manifest lists {sorted(manifest.get('files', []))}, the folder holds "
                                f"{sorted(files)}")
        except (OSError, ValueError) as err:
            problems.append(f"{MANIFEST}: {err}")
    metrics = None
    if "metrics.json" in files and not check_file(out / "metrics.json"):
        metrics = json.loads((out / "metrics.json").read_text())
        if not any(check_file(out / n) for n in files):  # each file readable: do they agree?
            problems += replay_consistency(out, metrics, manifest)
    return Inspection(True, files, problems, metrics, temps)


def replay_consistency(out: Path, m: dict[str, Any], manifest: dict[str, Any] | None) -> list[str]:
    """A replay folder's files agree with each other."""
    from da4ad.io.reader import LogReader

    problems = []
    if "complete" not in m or "interrupted" not in m:
        return ["metrics.json lacks complete / interrupted"]
    if bool(m["complete"]) == bool(m["interrupted"]):
        problems.append(f"metrics.json: complete={m['complete']} with interrupted={m['interrupted']}")
    if manifest is not None and bool(manifest.get("complete")) != bool(m["complete"]):
        problems.append(f"manifest complete={manifest.get('complete')}, metrics.json complete={m['complete']}")
    epochs = m.get("fused_epochs")
    if (out / "fused.mcap").exists():
        info = LogReader(out / "fused.mcap").summary()
        n = info.topics[FUSED].message_count if FUSED in info.topics else 0
        record = info.metadata.get("da4ad.log", {})
        if n != epochs:
            problems.append(f"fused.mcap holds {n} fused epochs, metrics.json says {epochs}")
        if m["complete"] and record.get("complete") != "true":
            problems.append(f"metrics.json complete but fused.mcap says complete={record.get('complete')}")
        if record.get("complete") == "true" and m.get("interrupted_stage") == "processing":
            problems.append("fused.mcap says complete=true of a run interrupted while processing")
    elif m["complete"]:
        problems.append("metrics.json complete without fused.mcap")
    if (out / "fused.tum").exists():
        lines = [ln for ln in (out / "fused.tum").read_text().splitlines() if ln.strip() and not ln.startswith("#")]
        if len(lines) != epochs:
            problems.append(f"fused.tum holds {len(lines)} epochs, metrics.json says {epochs}")
    if (out / "measurements.csv").exists():
        with (out / "measurements.csv").open(newline="") as f:
            rows = len(list(csv.reader(f))) - 1
        if rows != m.get("camera_epochs"):
            problems.append(f"measurements.csv holds {rows} camera epochs, metrics.json says {m.get('camera_epochs')}")
    pngs = sorted(p.name for p in out.glob("*.png"))
    if "plots" in m and sorted(m["plots"]) != pngs:
        problems.append(f"metrics.json lists plots {sorted(m['plots'])}, the folder holds {pngs}")
    if m.get("interrupted_stage") == "processing" and (out / "report.md").exists():
        if "incomplete" not in (out / "report.md").read_text():
            problems.append("report.md of an interrupted run does not say incomplete")
    return problems


FAULT_KEYS = ("image_mismatches", "undecodable_images", "missing_camera_frames", "no_prior", "prior_errors",
              "log_damage")
ESTIMATOR_FAULT_KEYS = ("imu_nonfinite", "imu_duplicates", "imu_out_of_order", "imu_too_old", "imu_gaps",
                        "time_jumps", "imu_out_of_range", "imu_spikes", "imu_stuck", "imu_interpolated",
                        "imu_degraded", "clock_steps", "measurements_too_old", "recoveries",
                        "reinitializations", "divergence_resets")


def counted_faults(m: dict[str, Any], clean: dict[str, Any] | None) -> dict[str, Any]:
    """The faults metrics.json counts beyond the clean run's (a count, or the damage list)."""
    f = m.get("faults", {})
    base = (clean or {}).get("faults", {})  # the clean run's own counts are the baseline
    out: dict[str, Any] = {}
    for k in FAULT_KEYS:
        v, b = f.get(k), base.get(k)
        if isinstance(v, list):
            if len(v) > len(b or []):
                out[k] = len(v)
        elif isinstance(v, (int, float)) and v > (b or 0):
            out[k] = v
    est, best = f.get("estimator", {}), base.get("estimator", {})
    for k in ESTIMATOR_FAULT_KEYS:
        if isinstance(est.get(k), (int, float)) and est[k] > (best.get(k) or 0):
            out[f"estimator.{k}"] = est[k]
    na, nb = f.get("na_reasons", {}), base.get("na_reasons", {})
    extra = {r: n for r, n in na.items() if n > nb.get(r, 0)}
    if extra:
        out["na_reasons"] = extra
    return out


def held_imu(log: Path) -> int:
    """IMU samples a damaged log still holds (what da4ad's recover reader salvages)."""
    from da4ad.io.reader import LogReader

    return sum(1 for _ in LogReader(log, recover=True).messages([IMU]))


def window_imu(clip: Clip, start_s: float | None, end_s: float | None) -> int:
    t0 = int(clip.imu_ns[0])
    lo = t0 + int((start_s or 0.0) * 1e9)
    hi = t0 + int(end_s * 1e9) if end_s is not None else int(clip.imu_ns[-1])
    return int(((clip.imu_ns >= lo) & (clip.imu_ns <= hi)).sum())


def run_case(case: Case, world: World, work: Path, timeout_s: float) -> Row:
    case_dir = work / "cases" / slug(case.name)
    shutil.rmtree(case_dir, ignore_errors=True)
    case_dir.mkdir(parents=True)
    t0 = time.perf_counter()
    try:
        run = case.build(world, case_dir)
    except Exception as err:  # a case that cannot be built is the bench's bug: shown as such
        return Row(case.name, case.group, "", None, "crash", False, [], f"bench: cannot build the case: "
                   f"{type(err).__name__}: {err}", "n/a", problems=["the bench could not build this case"])
    before: dict[str, str] = {}
    if run.earlier and run.out is not None:
        shutil.copytree(world.clean.out, run.out)
        before = snapshot(run.out)
    unchanged = {p: sha(p) for p in run.unchanged if p.exists()}
    problems: list[str] = []
    first: Launch | None = None
    release = case_dir / "release_first"  # the first run holds its folder until this exists
    if run.alongside is not None:
        first = Launch(run, run.alongside, case_dir, "first", plain=True, stage=f"hold:300:{release}")
        lock = (run.out or case_dir) / LOCK
        deadline = time.perf_counter() + timeout_s
        while not (lock.exists() and lock.stat().st_size > 0):
            if first.proc.poll() is not None or time.perf_counter() > deadline:
                problems.append("the first run never took the output folder")
                break
            time.sleep(0.05)
    launch = Launch(run, run.argv, case_dir, "run")
    if run.sigint_on is not None and run.out is not None:
        deadline = time.perf_counter() + timeout_s
        while launch.proc.poll() is None and time.perf_counter() < deadline:
            if list(run.out.glob(run.sigint_on)):
                time.sleep(run.sigint_delay_s)
                if launch.proc.poll() is None:
                    os.kill(launch.proc.pid, run.sig)
                break
            time.sleep(0.02)
    proc = launch.wait(timeout_s)
    if first is not None:
        release.touch()
        p1 = first.wait(timeout_s)
        if p1.rc != 0 or "Traceback" in p1.stderr:
            problems.append(f"the first run exited {p1.rc}: {' / '.join(message_lines(p1.stderr)[-2:])[:200]}")
    kill = run.action == "kill" and run.stage is not None
    outputs, rms, epochs, faults = "n/a", None, None, {}
    notes: list[str] = []
    if run.out is not None:
        ins = inspect(run.out, allow_temps=kill)
        problems += ins.problems
        outputs = ins.state
        if before:
            if ins.files == before:
                outputs = "earlier set kept" if not ins.problems else outputs
            elif proc.rc == 2:
                problems.append("a failed run changed the earlier run's set")
            elif "metrics.json" in ins.files and ins.files.get("metrics.json") == before.get("metrics.json") \
                    and not (run.out / JOURNAL).exists():
                problems.append("the earlier run's metrics.json kept beside the new run's files")
        if run.no_out and proc.rc == 2 and ins.exists:
            problems.append(f"the refused run left {run.out.name}/ behind ({len(ins.files)} files)")
        if ins.metrics is not None and not (before and ins.files == before):
            clean = world._cache.get("clean")
            faults = counted_faults(ins.metrics, None if clean is None else clean.metrics)
            epochs = ins.metrics.get("fused_epochs")
            for key in run.must_count if proc.rc in run.ok_codes else ():
                if not ins.metrics.get("faults", {}).get(key):
                    problems.append(f"fault not counted: metrics.json faults.{key} = "
                                    f"{ins.metrics.get('faults', {}).get(key)!r}")
            if run.rms and (run.out / "fused.tum").exists() and proc.rc in (*run.ok_codes, *INTERRUPTED_CODES):
                rms, _ = world.clip.truth.horizontal_rms(run.out / "fused.tum")
                clean_rms = world.clean.rms_m
                if proc.rc in run.ok_codes and not ins.metrics.get("interrupted"):
                    if not math.isfinite(rms) or rms > clean_rms + RMS_BOUND_M:
                        (notes if faults else problems).append(
                            f"fused RMS {rms:.3f} m vs the clean run's {clean_rms:.3f} m"
                            + ("" if faults else " with no fault counted"))
                    need = window_imu(world.clip, *run.window)
                    if run.held is not None:  # what a damaged log still holds is what can be fused
                        need = min(need, held_imu(run.held))
                    if epochs is not None and epochs < MIN_COVERAGE * need:
                        (notes if faults else problems).append(
                            f"{epochs} fused epochs of {need} IMU samples in the window"
                            + ("" if faults else ", no fault counted"))
        required = run.require
        if not required and run.argv[:1] == ["replay"]:  # every replay: its files, whole or interrupted
            required = INTERRUPTED_REPLAY if proc.rc in INTERRUPTED_CODES else REPLAY_CORE
        if proc.rc in (*run.ok_codes, *INTERRUPTED_CODES) and ins.exists:
            missing = [n for n in required if n not in ins.files]
            if missing:
                problems.append(f"missing after the run: {', '.join(missing)}")
        if proc.rc in INTERRUPTED_CODES and ins.metrics is not None and ins.metrics.get("complete"):
            clean = world._cache.get("clean")
            if clean is not None and run.window == (None, None) and (epochs or 0) < clean.epochs:
                problems.append(f"metrics.json says complete with {epochs} of the clean run's {clean.epochs} "
                                "fused epochs")
    if run.check is not None and proc.rc is not None:
        problems += run.check(case_dir)
    for path, digest in unchanged.items():
        if not path.exists() or sha(path) != digest:
            problems.append(f"{path.name} changed by the run")
    if proc.rc in run.ok_codes:
        for needle in run.stdout_needles:
            if needle not in proc.stdout:
                problems.append(f"stdout does not say {needle!r}")
    if run.then is not None and proc.rc is not None and run.out is not None:
        after = Launch(run, run.then, case_dir, "then", plain=True).wait(timeout_s)
        ins2 = inspect(run.out)
        if after.rc != 0:
            problems.append(f"follow-up run exited {after.rc}: {' / '.join(message_lines(after.stderr)[-2:])[:200]}")
        problems += [f"follow-up run: {p}" for p in ins2.problems]
        if ins2.metrics is not None and not ins2.metrics.get("complete"):
            problems.append("follow-up run: metrics.json not complete")
    outcome, message = classify(run.expect, proc.rc, proc.stderr, run.needles, problems, run.ok_codes, kill)
    clean_rms = world.clean.rms_m if rms is not None else None
    if len(message) > KEPT_MESSAGE_CHARS:
        message = message[:KEPT_MESSAGE_CHARS] + f" ... [{len(message)} characters in all]"
    return Row(case.name, case.group, command_text(run, work), proc.rc, outcome, outcome in run.expect,
               list(run.expect), message, outputs + (" (degraded)" if notes else ""), rms, clean_rms, epochs,
               faults, problems, notes, round(time.perf_counter() - t0, 1))


def slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", name).strip("_")[:80]


def command_text(run: Run, work: Path) -> str:
    words = ["da4ad", *run.argv]
    text = " ".join(shlex.quote(w) for w in words).replace(str(work) + "/", "")
    extras = []
    if run.stage:
        extras.append(f"{ {'kill': 'SIGKILL', 'term': 'SIGTERM'}.get(run.action, 'SIGINT')} at {run.stage}")
    if run.sigint_on:
        extras.append(f"{signal.Signals(run.sig).name} {run.sigint_delay_s:g} s after {run.sigint_on} appears")
    if run.fsize:
        extras.append(f"RLIMIT_FSIZE {run.fsize} B")
    if run.modes_bind:
        extras.append("file modes binding (root's override dropped)")
    if run.earlier:
        extras.append("over an earlier run's folder")
    if run.alongside:
        extras.append("while another replay writes the same --out")
    return text + (f"  [{'; '.join(extras)}]" if extras else "")


# --------------------------------------------------------------------------- the cases

CASES: list[Case] = []


Build = Callable[[World, Path], Run]


def add(name: str, group: str, needs: str = "clip") -> Callable[[Build], Build]:
    """Register a case: ``build(world, case_dir) -> Run`` makes its inputs and says what it runs."""
    def register(build: Build) -> Build:
        CASES.append(Case(name, group, build, needs))
        return build
    return register


def replay(log: Path, out: Path, *extra: str, map_path: Path | None = None, no_map: bool = False) -> list[str]:
    argv = ["replay", str(log)]
    if not no_map:
        argv += ["--map", str(map_path)]
    return argv + ["--out", str(out), "-q", *extra]


def rp(w: World, d: Path, *extra: str, log: Path | None = None, map_path: Path | None = None) -> list[str]:
    """A replay of the online clip (or ``log``) against the map (or ``map_path``) into d/out."""
    return replay(log or w.clip.online, d / "out", *extra, map_path=map_path or w.clip.map)


# ---- outputs: concurrent runs, signals, kills, full disks

# what a replay writes whole (plots aside: none without fused epochs), and what an interrupted one
# must still write (issue 18: metrics.json and report.md for what was processed)
REPLAY_CORE = ("fused.mcap", "fused_foxglove.mcap", "foxglove_layout.json", "fused.tum", "measurements.csv",
               "metrics.json", "report.md")
INTERRUPTED_REPLAY = ("metrics.json", "report.md")


@add("outputs: clean replay", "outputs", "clean")
def _(w: World, d: Path) -> Run:
    return Run(rp(w, d), d / "out", ("graceful",), rms=True)


@add("outputs: replay of the clip rewritten in 64 kB chunks (mcap library)", "outputs", "clean")
def _(w: World, d: Path) -> Run:
    return Run(rp(w, d, log=w.clip.chunked), d / "out", ("graceful",), rms=True)


@add("outputs: replay without --map (GNSS + IMU)", "outputs")
def _(w: World, d: Path) -> Run:
    return Run(replay(w.clip.online, d / "out", no_map=True), d / "out", ("graceful",))


@add("outputs: replay --start 1 --end 3", "outputs", "clean")
def _(w: World, d: Path) -> Run:
    return Run(rp(w, d, "--start", "1", "--end", "3"), d / "out", ("graceful",), rms=True, window=(1.0, 3.0))


@add("outputs: two runs, one --out (the second refused)", "outputs")
def _(w: World, d: Path) -> Run:
    return Run(rp(w, d, "--start", "1"), d / "out", ("error",), needles=(str(d / "out"), "in use"),
               alongside=rp(w, d))


@add("outputs: SIGINT while processing (a real signal)", "outputs", "clean")
def _(w: World, d: Path) -> Run:
    return Run(rp(w, d), d / "out", ("interrupted", "graceful"), sigint_on=".fused.mcap.*.partial",
               sigint_delay_s=1.0, rms=True)


def says_sigterm(out: Path) -> Callable[[Path], list[str]]:
    """Problems of a SIGTERM case: the message and the incomplete files must name SIGTERM."""
    def check(case_dir: Path) -> list[str]:
        problems = []
        err = (case_dir / "run.stderr").read_text() if (case_dir / "run.stderr").exists() else ""
        if "interrupted (SIGTERM)" not in err:
            problems.append("stderr does not say interrupted (SIGTERM)")
        try:
            m = json.loads((out / "metrics.json").read_text())
        except (OSError, ValueError):
            m = None  # missing or unreadable: the output checks say so
        if isinstance(m, dict) and m.get("interrupted") and "SIGTERM" not in str(m.get("reason")):
            problems.append(f"metrics.json reason {m.get('reason')!r} does not name SIGTERM")
        return problems
    return check


@add("outputs: SIGTERM while processing (a real signal)", "outputs", "clean")
def _(w: World, d: Path) -> Run:
    return Run(rp(w, d), d / "out", ("interrupted", "graceful"), sigint_on=".fused.mcap.*.partial",
               sigint_delay_s=1.0, sig=signal.SIGTERM, rms=True, check=says_sigterm(d / "out"))


for _stage in ("processing:300", "plots", "commit"):
    @add(f"outputs: SIGTERM at {_stage}, over an earlier run", "outputs", "clean")
    def _(w: World, d: Path, stage: str = _stage) -> Run:
        return Run(rp(w, d), d / "out", ("interrupted",), stage=stage, action="term", earlier=True,
                   check=says_sigterm(d / "out"))


for _stage in ("processing:300", "closing", "plots", "report", "commit", "processing:300+plots"):
    @add(f"outputs: SIGINT at {_stage}, over an earlier run", "outputs", "clean")
    def _(w: World, d: Path, stage: str = _stage) -> Run:
        return Run(rp(w, d), d / "out", ("interrupted",), stage=stage, earlier=True)

    @add(f"outputs: SIGKILL at {_stage}, over an earlier run, then a rerun", "outputs", "clean")
    def _(w: World, d: Path, stage: str = _stage) -> Run:
        return Run(rp(w, d), d / "out", ("interrupted",), stage=stage, action="kill", earlier=True,
                   then=rp(w, d))


@add("outputs: SIGINT at processing:300, fresh folder", "outputs")
def _(w: World, d: Path) -> Run:
    return Run(rp(w, d), d / "out", ("interrupted",), stage="processing:300")


@add("outputs: SIGKILL at processing:300, fresh folder, then a rerun", "outputs")
def _(w: World, d: Path) -> Run:
    return Run(rp(w, d), d / "out", ("interrupted",), stage="processing:300", action="kill", then=rp(w, d))


@add("outputs: a failed run (damaged log) over an earlier run", "outputs", "clean")
def _(w: World, d: Path) -> Run:
    off, n = chunks(w.clip.chunked)[-2]
    bad = damaged(w.clip.chunked, d / "flipped.mcap", flips(range(off + n // 2, off + n // 2 + 64, 8)))
    return Run(rp(w, d, log=bad), d / "out", ("error",), needles=(str(bad), "byte"), earlier=True)


for _limit in (20_000, 100_000, 200_000, 600_000):
    @add(f"outputs: disk full (RLIMIT_FSIZE {_limit} B), fresh folder", "outputs")
    def _(w: World, d: Path, limit: int = _limit) -> Run:
        return Run(rp(w, d), d / "out", ("error",), needles=(str(d / "out"), "File too large"), fsize=limit,
                   no_out=True)


@add("outputs: disk full (RLIMIT_FSIZE 200000 B) over an earlier run", "outputs", "clean")
def _(w: World, d: Path) -> Run:
    return Run(rp(w, d), d / "out", ("error",), needles=(str(d / "out"), "File too large"), fsize=200_000,
               earlier=True)


@add("outputs: --out is an existing file", "outputs")
def _(w: World, d: Path) -> Run:
    target = write(d / "out", "not a folder\n")
    return Run(rp(w, d), None, ("error",), needles=(str(target),), unchanged=(target,))


@add("outputs: --out inside a read-only folder (mode 555)", "outputs")
def _(w: World, d: Path) -> Run:
    ro = d / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    return Run(replay(w.clip.online, ro / "out", map_path=w.clip.map), ro / "out", ("error",),
               needles=(str(ro / "out"),), modes_bind=True, no_out=True)


@add("outputs: --out with missing parent folders", "outputs")
def _(w: World, d: Path) -> Run:
    out = d / "a" / "b" / "out"
    return Run(replay(w.clip.online, out, map_path=w.clip.map), out, ("graceful",))


@add("outputs: simulate one 1 s trial", "outputs", "none")
def _(w: World, d: Path) -> Run:
    return Run(["simulate", str(d / "sim"), "--trials", "1", "--duration", "1", "--seed", "3", "-q"],
               d / "sim", ("graceful",))


@add("outputs: simulate, disk full (RLIMIT_FSIZE 300000 B)", "outputs", "none")
def _(w: World, d: Path) -> Run:
    return Run(["simulate", str(d / "sim"), "--trials", "1", "--duration", "2", "-q"], d / "sim",
               ("error",), needles=(str(d / "sim"), "File too large"), fsize=300_000)


@add("outputs: build-map", "outputs")
def _(w: World, d: Path) -> Run:
    return Run(["build-map", str(w.clip.mapping), "--out", str(d / "maps" / "map.db"), "-q"], d / "maps",
               ("graceful",))


@add("outputs: build-map, disk full (RLIMIT_FSIZE 100000 B)", "outputs")
def _(w: World, d: Path) -> Run:
    (d / "maps").mkdir()
    return Run(["build-map", str(w.clip.mapping), "--out", str(d / "maps" / "map.db"), "-q"], d / "maps",
               ("error",), needles=(str(d / "maps" / "map.db"),), fsize=100_000)


@add("outputs: build-map SIGKILL at processing:200, then a rerun", "outputs")
def _(w: World, d: Path) -> Run:
    argv = ["build-map", str(w.clip.mapping), "--out", str(d / "maps" / "map.db"), "-q"]
    (d / "maps").mkdir()
    return Run(argv, d / "maps", ("interrupted",), stage="processing:200", action="kill", then=argv)


@add("outputs: build-map over a file that is not a map", "outputs")
def _(w: World, d: Path) -> Run:
    target = write(d / "maps" / "notes.db", "my notes\n")
    return Run(["build-map", str(w.clip.mapping), "--out", str(target), "-q"], None, ("error",),
               needles=(str(target),), unchanged=(target,))


@add("outputs: localize", "outputs")
def _(w: World, d: Path) -> Run:
    return Run(["localize", str(w.clip.online), "--map", str(w.clip.map), "--out", str(d / "out"), "-q"],
               d / "out", ("graceful",))


@add("outputs: localize SIGINT at processing:300", "outputs")
def _(w: World, d: Path) -> Run:
    return Run(["localize", str(w.clip.online), "--map", str(w.clip.map), "--out", str(d / "out"), "-q"],
               d / "out", ("interrupted",), stage="processing:300")


@add("timeline: fused.mcap /tf_static at the log's start", "outputs")
def _(w: World, d: Path) -> Run:
    def check(_: Path) -> list[str]:
        from da4ad.io.reader import LogReader

        fused = d / "out" / "fused.mcap"
        if not fused.exists():
            return []
        log, out = LogReader(w.clip.online).summary(), LogReader(fused).summary()
        tf = out.topics.get(TF)
        problems = []
        if tf is None or tf.first_ns != log.start_ns:
            problems.append(f"/tf_static at {None if tf is None else tf.first_ns} ns, the log starts at "
                            f"{log.start_ns} ns")
        if out.duration_s > log.duration_s + 0.5:
            problems.append(f"fused.mcap spans {out.duration_s:.1f} s, the log {log.duration_s:.1f} s")
        return problems
    return Run(rp(w, d), d / "out", ("graceful",), check=check)


# ---- damaged logs

def _mid(path: Path) -> tuple[int, int]:
    rows = chunks(path)
    return rows[len(rows) // 2]


@add("log: zeroed chunk, replay", "log")
def _(w: World, d: Path) -> Run:
    off, n = _mid(w.clip.chunked)
    bad = damaged(w.clip.chunked, d / "zeroed.mcap", zero(off, off + n))
    return Run(rp(w, d, log=bad), d / "out", ("error",), needles=(str(bad), f"byte {off}"), no_out=True)


@add("log: zeroed chunk, replay --recover", "log", "clean")
def _(w: World, d: Path) -> Run:
    off, n = _mid(w.clip.chunked)
    bad = damaged(w.clip.chunked, d / "zeroed.mcap", zero(off, off + n))
    return Run(rp(w, d, "--recover", log=bad), d / "out", ("graceful",), must_count=("log_damage",), rms=True, held=bad)


@add("log: zeroed chunk of the simulator's own log (2 chunks), replay --recover", "log", "clean")
def _(w: World, d: Path) -> Run:
    off, n = chunks(w.clip.online)[-1]
    bad = damaged(w.clip.online, d / "zeroed.mcap", zero(off, off + n))
    return Run(rp(w, d, "--recover", log=bad), d / "out", ("graceful",), must_count=("log_damage",), rms=True, held=bad)


@add("log: two zeroed chunks, replay --recover", "log", "clean")
def _(w: World, d: Path) -> Run:
    rows = chunks(w.clip.chunked)
    (a, na), (b, nb) = rows[3], rows[-4]
    bad = damaged(w.clip.chunked, d / "zeroed2.mcap", lambda x: (zero(a, a + na)(x), zero(b, b + nb)(x)) and None)
    return Run(rp(w, d, "--recover", log=bad), d / "out", ("graceful",), must_count=("log_damage",), rms=True, held=bad)


@add("log: first chunk zeroed, replay --recover", "log", "clean")
def _(w: World, d: Path) -> Run:
    off, n = chunks(w.clip.chunked)[0]
    bad = damaged(w.clip.chunked, d / "zeroed_first.mcap", zero(off, off + n))
    return Run(rp(w, d, "--recover", log=bad), d / "out", ("graceful", "error"), must_count=("log_damage",),
               needles=(str(bad),), rms=True, held=bad)


@add("log: last chunk zeroed, replay --recover", "log", "clean")
def _(w: World, d: Path) -> Run:
    off, n = chunks(w.clip.chunked)[-1]
    bad = damaged(w.clip.chunked, d / "zeroed_last.mcap", zero(off, off + n))
    return Run(rp(w, d, "--recover", log=bad), d / "out", ("graceful",), must_count=("log_damage",), rms=True, held=bad)


@add("log: byte flips in a chunk, replay", "log")
def _(w: World, d: Path) -> Run:
    off, n = _mid(w.clip.chunked)
    bad = damaged(w.clip.chunked, d / "flipped.mcap", flips(range(off + n // 2, off + n // 2 + 40, 8)))
    return Run(rp(w, d, log=bad), d / "out", ("error",), needles=(str(bad), "byte"), no_out=True)


@add("log: byte flips in a chunk, replay --recover", "log", "clean")
def _(w: World, d: Path) -> Run:
    off, n = _mid(w.clip.chunked)
    bad = damaged(w.clip.chunked, d / "flipped.mcap", flips(range(off + n // 2, off + n // 2 + 40, 8)))
    return Run(rp(w, d, "--recover", log=bad), d / "out", ("graceful",), must_count=("log_damage",), rms=True, held=bad)


@add("log: one bit flipped in an uncompressed chunk, replay", "log")
def _(w: World, d: Path) -> Run:
    plain = rewrite_log(w.clip.online, d / "plain.mcap", chunk_size=64_000, compression="none")
    off, n = _mid(plain)
    bad = damaged(plain, d / "bit.mcap", flips([off + n // 2], mask=0x01))
    return Run(rp(w, d, log=bad), d / "out", ("error",), needles=(str(bad), "byte"), no_out=True)


@add("log: one bit flipped in an uncompressed chunk, replay --recover", "log", "clean")
def _(w: World, d: Path) -> Run:
    plain = rewrite_log(w.clip.online, d / "plain.mcap", chunk_size=64_000, compression="none")
    off, n = _mid(plain)
    bad = damaged(plain, d / "bit.mcap", flips([off + n // 2], mask=0x01))
    return Run(rp(w, d, "--recover", log=bad), d / "out", ("graceful",), must_count=("log_damage",), rms=True, held=bad)


for _frac in (0.1, 0.5, 0.9, 0.99):
    @add(f"log: truncated at {_frac:.0%}, replay", "log")
    def _(w: World, d: Path, frac: float = _frac) -> Run:
        src = w.clip.chunked
        bad = damaged(src, d / "cut.mcap", cut(int(src.stat().st_size * frac)))
        return Run(rp(w, d, log=bad), d / "out", ("error",), needles=(str(bad), "byte"), no_out=True)

    @add(f"log: truncated at {_frac:.0%}, replay --recover", "log", "clean")
    def _(w: World, d: Path, frac: float = _frac) -> Run:
        src = w.clip.chunked
        bad = damaged(src, d / "cut.mcap", cut(int(src.stat().st_size * frac)))
        return Run(rp(w, d, "--recover", log=bad), d / "out", ("graceful", "error"), needles=(str(bad),),
                   must_count=("log_damage",) if frac < 0.95 else (), rms=True, held=bad)


@add("log: truncated at 50%, its metadata (datum) written after the messages, replay --recover", "log", "clean")
def _(w: World, d: Path) -> Run:
    last = rewrite_log(w.clip.online, d / "metadata_last.mcap", chunk_size=64_000, metadata_last=True)
    bad = damaged(last, d / "cut.mcap", cut(int(last.stat().st_size * 0.5)))
    # the datum is lost with the file's end: GNSS fixes have no ENU position (counted), nothing is fused
    return Run(rp(w, d, "--recover", log=bad), d / "out", ("graceful", "error"), needles=(str(bad),),
               must_count=("log_damage",), rms=True, held=bad)


@add("log: summary section cut off, replay --recover", "log", "clean")
def _(w: World, d: Path) -> Run:
    src = w.clip.chunked
    bad = damaged(src, d / "nosummary.mcap", cut(summary_start(src)))
    return Run(rp(w, d, "--recover", log=bad), d / "out", ("graceful",), rms=True, held=bad)


@add("log: summary section zeroed, replay", "log", "clean")
def _(w: World, d: Path) -> Run:
    src = w.clip.chunked
    s = summary_start(src)
    bad = damaged(src, d / "zeroed_summary.mcap", zero(s, src.stat().st_size - 40))
    return Run(rp(w, d, log=bad), d / "out", ("error", "graceful"), needles=(str(bad), "byte"), rms=True,
               no_out=True)


@add("log: 1 kB of garbage between two chunks, replay --recover", "log", "clean")
def _(w: World, d: Path) -> Run:
    off, _n = _mid(w.clip.chunked)
    bad = damaged(w.clip.chunked, d / "garbage_inside.mcap", insert(off, random_bytes(1000, SEED)))
    return Run(rp(w, d, "--recover", log=bad), d / "out", ("graceful",), rms=True, held=bad)


@add("log: 1 kB of garbage between two chunks, replay", "log")
def _(w: World, d: Path) -> Run:
    off, _n = _mid(w.clip.chunked)
    bad = damaged(w.clip.chunked, d / "garbage_inside.mcap", insert(off, random_bytes(1000, SEED)))
    return Run(rp(w, d, log=bad), d / "out", ("error",), needles=(str(bad), "byte"), no_out=True)


@add("log: a chunk's length field 2^40, replay", "log")
def _(w: World, d: Path) -> Run:
    off, _n = _mid(w.clip.chunked)

    def edit(x: bytearray) -> None:
        x[off + 1:off + 9] = (1 << 40).to_bytes(8, "little")
    bad = damaged(w.clip.chunked, d / "length.mcap", edit)
    return Run(rp(w, d, log=bad), d / "out", ("error",), needles=(str(bad), "byte"), no_out=True)


@add("log: random bytes as a log, replay", "log")
def _(w: World, d: Path) -> Run:
    bad = write(d / "random.mcap", random_bytes(100_000, SEED + 1))
    return Run(rp(w, d, log=bad), d / "out", ("error",), needles=(str(bad),), no_out=True)


@add("log: MCAP magic then random bytes, replay", "log")
def _(w: World, d: Path) -> Run:
    bad = write(d / "magic_random.mcap", b"\x89MCAP0\r\n" + random_bytes(50_000, SEED + 2))
    return Run(rp(w, d, log=bad), d / "out", ("error",), needles=(str(bad),), no_out=True)


@add("log: empty file, replay", "log")
def _(w: World, d: Path) -> Run:
    bad = write(d / "empty.mcap", b"")
    return Run(rp(w, d, log=bad), d / "out", ("error",), needles=(str(bad),), no_out=True)


@add("log: a text file, replay", "log")
def _(w: World, d: Path) -> Run:
    bad = write(d / "notes.mcap", "this is not a log\n" * 100)
    return Run(rp(w, d, log=bad), d / "out", ("error",), needles=(str(bad),), no_out=True)


@add("log: a directory, replay", "log")
def _(w: World, d: Path) -> Run:
    (d / "dir.mcap").mkdir()
    return Run(rp(w, d, log=d / "dir.mcap"), d / "out", ("error",), needles=(str(d / "dir.mcap"),), no_out=True)


@add("log: the map database given as the log, replay", "log")
def _(w: World, d: Path) -> Run:
    return Run(rp(w, d, log=w.clip.map), d / "out", ("error",), needles=(str(w.clip.map),), no_out=True)


@add("log: unreadable (mode 000), replay", "log")
def _(w: World, d: Path) -> Run:
    bad = d / "locked.mcap"
    shutil.copyfile(w.clip.online, bad)
    bad.chmod(0o000)
    return Run(rp(w, d, log=bad), d / "out", ("error",), needles=(str(bad),), modes_bind=True, no_out=True)


@add("log: the IMU topic dropped, replay", "log")
def _(w: World, d: Path) -> Run:
    bad = rewrite_log(w.clip.online, d / "no_imu.mcap", lambda m: None if m.topic == IMU else m)
    return Run(rp(w, d, log=bad), d / "out", ("error",), needles=(str(bad), IMU), no_out=True)


@add("log: the image topic dropped, replay", "log")
def _(w: World, d: Path) -> Run:
    bad = rewrite_log(w.clip.online, d / "no_images.mcap", lambda m: None if m.topic == IMAGE else m)
    return Run(rp(w, d, log=bad), d / "out", ("error",), needles=(str(bad), IMAGE), no_out=True)


@add("log: IMU messages with garbage payloads, replay", "log", "clean")
def _(w: World, d: Path) -> Run:
    bad = rewrite_log(w.clip.online, d / "imu_garbage.mcap",
                      lambda m: replace(m, data=random_bytes(len(m.data), SEED + m.index))
                      if m.topic == IMU and 300 <= m.index < 310 else m)
    return Run(rp(w, d, log=bad), d / "out", ("graceful", "error"), needles=(str(bad), IMU), rms=True)


# info on the tiny log (many chunks)

@add("info: clean tiny log", "info", "tiny")
def _(w: World, d: Path) -> Run:
    return Run(["info", str(w.tiny)], None, ("graceful",), stdout_needles=("complete: yes",))


def _tiny(w: World, d: Path, name: str, edit: Callable[[bytearray], bytearray | None]) -> Path:
    return damaged(w.tiny, d / name, edit)


def _tiny_mid(w: World) -> tuple[int, int]:
    return _mid(w.tiny)


# (label, the edit, what the error must name besides the file, whether the damage loses messages:
# yes, no, or unknown: garbage between records, which may have held messages, all others kept)
_INFO_DAMAGE: list[tuple[str, Callable[[World], Callable[[bytearray], bytearray | None]], str, str]] = [
    ("zeroed chunk", lambda w: zero(_tiny_mid(w)[0], sum(_tiny_mid(w))), "byte", "yes"),
    ("first chunk zeroed", lambda w: zero(chunks(w.tiny)[0][0], sum(chunks(w.tiny)[0])), "byte", "yes"),
    ("byte flips in a chunk", lambda w: flips(range(_tiny_mid(w)[0] + _tiny_mid(w)[1] // 2,
                                                     _tiny_mid(w)[0] + _tiny_mid(w)[1] // 2 + 40, 8)), "byte", "yes"),
    ("truncated at 60%", lambda w: cut(int(w.tiny.stat().st_size * 0.6)), "byte", "yes"),
    ("footer cut (last 10 bytes)", lambda w: cut(w.tiny.stat().st_size - 10), "byte", "no"),
    ("summary section cut off", lambda w: cut(summary_start(w.tiny)), "byte", "no"),
    ("garbage inserted before a chunk", lambda w: insert(_tiny_mid(w)[0], random_bytes(3000, SEED + 3)), "byte",
     "unknown"),
]

for _label, _edit, _needle, _loses in _INFO_DAMAGE:
    @add(f"info: {_label}", "info", "tiny")
    def _(w: World, d: Path, edit: Any = _edit, needle: str = _needle) -> Run:
        bad = _tiny(w, d, "bad.mcap", edit(w))
        return Run(["info", str(bad)], None, ("error",), needles=(str(bad), needle))

    @add(f"info --recover: {_label}", "info", "tiny")
    def _(w: World, d: Path, edit: Any = _edit, loses: str = _loses) -> Run:
        """Data-losing damage (or bytes that may have held data): exit 1, 'complete: no';
        lossless damage (every message salvaged): exit 0 with the damage named."""
        bad = _tiny(w, d, "bad.mcap", edit(w))
        return Run(["info", "--recover", str(bad)], None, ("graceful",), ok_codes=(0,) if loses == "no" else (1,),
                   stdout_needles=("damage: ",) if loses == "no" else ("complete: no", "damage: "),
                   check=_info_recover_check(w.tiny, loses))


def _info_recover_check(clean: Path, loses: str) -> Callable[[Path], list[str]]:
    """info --recover's message count: below the clean log's when data was lost, equal when not."""
    from da4ad.io.reader import LogReader

    total = LogReader(clean).summary().message_count

    def check(case_dir: Path) -> list[str]:
        text = (case_dir / "run.stdout").read_text()
        m = re.search(r"MB, (\d+) messages", text)
        if m is None:
            return ["info --recover printed no message count"]
        n = int(m.group(1))
        if loses == "yes" and n >= total:
            return [f"{n} messages reported of a log of {total} that lost some"]
        if loses != "yes" and n != total:
            return [f"{n} messages reported, the damaged log still holds all {total}"]
        return []
    return check


@add("info: random bytes", "info", "none")
def _(w: World, d: Path) -> Run:
    bad = write(d / "random.mcap", random_bytes(20_000, SEED + 4))
    return Run(["info", str(bad)], None, ("error",), needles=(str(bad),))


@add("info --recover: random bytes", "info", "none")
def _(w: World, d: Path) -> Run:
    bad = write(d / "random.mcap", random_bytes(20_000, SEED + 4))
    return Run(["info", "--recover", str(bad)], None, ("error", "graceful"), needles=(str(bad),), ok_codes=(1,),
               stdout_needles=("complete: no",))


@add("info: empty file", "info", "none")
def _(w: World, d: Path) -> Run:
    bad = write(d / "empty.mcap", b"")
    return Run(["info", str(bad)], None, ("error",), needles=(str(bad),))


@add("info: missing file", "info", "none")
def _(w: World, d: Path) -> Run:
    return Run(["info", str(d / "missing.mcap")], None, ("error",), needles=(str(d / "missing.mcap"),))


# ---- maps

@add("map: path with %41 (mapA.db beside it is garbage)", "map", "clean")
def _(w: World, d: Path) -> Run:
    (d / "maps").mkdir()
    write(d / "maps" / "mapA.db", random_bytes(50_000, SEED + 5))
    target = d / "maps" / "map%41.db"
    shutil.copyfile(w.clip.map, target)
    return Run(rp(w, d, map_path=target), d / "out", ("graceful",), rms=True)


@add("map: path with # (map#1.db)", "map", "clean")
def _(w: World, d: Path) -> Run:
    (d / "maps").mkdir()
    target = d / "maps" / "map#1.db"
    shutil.copyfile(w.clip.map, target)

    def check(_: Path) -> list[str]:
        names = sorted(p.name for p in (d / "maps").iterdir())
        return [] if names == ["map#1.db"] else [f"the maps folder now holds {names}"]
    return Run(rp(w, d, map_path=target), d / "out", ("graceful",), rms=True, check=check,
               unchanged=(target,))


@add("map: path with ?mode=rwc", "map", "clean")
def _(w: World, d: Path) -> Run:
    (d / "maps").mkdir()
    target = d / "maps" / "map?mode=rwc.db"
    shutil.copyfile(w.clip.map, target)
    return Run(rp(w, d, map_path=target), d / "out", ("graceful",), rms=True, unchanged=(target,))


@add("map: path with spaces, & ; = and é", "map", "clean")
def _(w: World, d: Path) -> Run:
    (d / "maps").mkdir()
    target = d / "maps" / "a b&c=d;é.db"
    shutil.copyfile(w.clip.map, target)
    return Run(rp(w, d, map_path=target), d / "out", ("graceful",), rms=True, unchanged=(target,))


def _map_flips(src: Path, n: int, seed: int) -> Callable[[bytearray], None]:
    size = src.stat().st_size
    positions = np.random.default_rng(seed).choice(np.arange(100, size), n, replace=False)
    return flips([int(p) for p in positions])


for _n_flips in (300, 30, 3):
    @add(f"map: {_n_flips} flipped bytes, replay", "map", "clean")
    def _(w: World, d: Path, n: int = _n_flips) -> Run:
        bad = damaged(w.clip.map, d / "flipped.db", _map_flips(w.clip.map, n, SEED + n))
        return Run(rp(w, d, map_path=bad), d / "out", ("error", "graceful"), needles=(str(bad),), rms=True,
                   no_out=True)


@add("map: zeroed mid-file (8 kB), replay", "map")
def _(w: World, d: Path) -> Run:
    size = w.clip.map.stat().st_size
    bad = damaged(w.clip.map, d / "zeroed.db", zero(size // 2, size // 2 + 8192))
    return Run(rp(w, d, map_path=bad), d / "out", ("error",), needles=(str(bad),), no_out=True)


@add("map: SQLite header zeroed, replay", "map")
def _(w: World, d: Path) -> Run:
    bad = damaged(w.clip.map, d / "header.db", zero(0, 100))
    return Run(rp(w, d, map_path=bad), d / "out", ("error",), needles=(str(bad),), no_out=True)


for _frac in (0.5, 0.01):
    @add(f"map: truncated at {_frac:.0%}, replay", "map")
    def _(w: World, d: Path, frac: float = _frac) -> Run:
        bad = damaged(w.clip.map, d / "cut.db", cut(int(w.clip.map.stat().st_size * frac)))
        return Run(rp(w, d, map_path=bad), d / "out", ("error",), needles=(str(bad),), no_out=True)


@add("map: random bytes, replay", "map")
def _(w: World, d: Path) -> Run:
    bad = write(d / "random.db", random_bytes(60_000, SEED + 6))
    return Run(rp(w, d, map_path=bad), d / "out", ("error",), needles=(str(bad),), no_out=True)


@add("map: empty file, replay", "map")
def _(w: World, d: Path) -> Run:
    bad = write(d / "empty.db", b"")
    return Run(rp(w, d, map_path=bad), d / "out", ("error",), needles=(str(bad),), no_out=True)


@add("map: a directory, replay", "map")
def _(w: World, d: Path) -> Run:
    (d / "dir.db").mkdir()
    return Run(rp(w, d, map_path=d / "dir.db"), d / "out", ("error",), needles=(str(d / "dir.db"),), no_out=True)


@add("map: the log given as the map, replay", "map")
def _(w: World, d: Path) -> Run:
    return Run(rp(w, d, map_path=w.clip.online), d / "out", ("error",), needles=(str(w.clip.online),),
               no_out=True)


@add("map: missing, replay", "map")
def _(w: World, d: Path) -> Run:
    return Run(rp(w, d, map_path=d / "missing.db"), d / "out", ("error",), needles=(str(d / "missing.db"),),
               no_out=True)


@add("map: an SQLite file of another program, replay", "map")
def _(w: World, d: Path) -> Run:
    import sqlite3

    con = sqlite3.connect(d / "other.db")
    con.execute("CREATE TABLE t (a)")
    con.commit()
    con.close()
    return Run(rp(w, d, map_path=d / "other.db"), d / "out", ("error",), needles=(str(d / "other.db"),),
               no_out=True)


@add("map: the keypoints table dropped, replay", "map")
def _(w: World, d: Path) -> Run:
    bad = map_with_sqlite_edit(w.clip.map, d / "nokp.db", "DROP TABLE keypoints;")
    return Run(rp(w, d, map_path=bad), d / "out", ("error",), needles=(str(bad), "keypoints"), no_out=True)


@add("map: every keypoint row deleted, replay", "map", "clean")
def _(w: World, d: Path) -> Run:
    bad = map_with_sqlite_edit(w.clip.map, d / "nokprows.db", "DELETE FROM keypoints;")
    return Run(rp(w, d, map_path=bad), d / "out", ("error", "graceful"), needles=(str(bad),), rms=True,
               no_out=True)


@add("map: unreadable (mode 000), replay", "map")
def _(w: World, d: Path) -> Run:
    bad = d / "locked.db"
    shutil.copyfile(w.clip.map, bad)
    bad.chmod(0o000)
    return Run(rp(w, d, map_path=bad), d / "out", ("error",), needles=(str(bad),), modes_bind=True, no_out=True)


@add("map: zeroed mid-file, localize", "map")
def _(w: World, d: Path) -> Run:
    size = w.clip.map.stat().st_size
    bad = damaged(w.clip.map, d / "zeroed.db", zero(size // 2, size // 2 + 8192))
    return Run(["localize", str(w.clip.online), "--map", str(bad), "--out", str(d / "out"), "-q"], d / "out",
               ("error",), needles=(str(bad),), no_out=True)


@add("map: 300 flipped bytes, localize", "map")
def _(w: World, d: Path) -> Run:
    bad = damaged(w.clip.map, d / "flipped.db", _map_flips(w.clip.map, 300, SEED + 300))
    return Run(["localize", str(w.clip.online), "--map", str(bad), "--out", str(d / "out"), "-q"], d / "out",
               ("error", "graceful"), needles=(str(bad),), no_out=True)


# ---- configs (replay --config unless named)

# (label, the config text, what the message must name, whether it must name the config file too:
# not when the fault shows only in the log it is checked against, "{log}" standing for the log)
_REPLAY_CONFIGS: list[tuple[str, Callable[[], str | bytes], tuple[str, ...], bool]] = [
    ("billion-laughs YAML (nested aliases)", billion_laughs, ("alias",), True),
    ("duplicate keys", lambda: "gnss: true\ngnss: false\n", ("'gnss'",), True),
    ("cameras: []", lambda: "cameras: []\n", ("cameras",), True),
    ("the same camera nine times", lambda: "cameras: [" + ", ".join(["front"] * 9) + "]\n", ("cameras",), True),
    ("empty file", lambda: "", ("empty",), True),
    ("only a comment", lambda: "# nothing here\n", ("empty",), True),
    ("invalid UTF-8", lambda: b"gnss: true  # caf\xe9\n", ("byte",), True),
    ("unknown key", lambda: "gnsss: true\n", ("gnsss",), True),
    ("unknown nested key", lambda: "latency:\n  mdoe: fixed\n", ("mdoe",), True),
    ("wrong type (gnss: maybe)", lambda: "gnss: maybe\n", ("gnss",), True),
    ("wrong type (gnss_init_after_s: soon)", lambda: "gnss_init_after_s: soon\n", ("gnss_init_after_s",), True),
    ("wrong type (cameras: 5)", lambda: "cameras: 5\n", ("cameras",), True),
    ("negative bootstrap_max_distance_m", lambda: "bootstrap_max_distance_m: -5\n", ("bootstrap_max_distance_m",),
     True),
    ("NaN gnss_init_after_s", lambda: "gnss_init_after_s: .nan\n", ("gnss_init_after_s",), True),
    ("infinite latency.fixed_ms", lambda: "latency: {mode: fixed, fixed_ms: .inf}\n", ("fixed_ms",), True),
    ("negative latency.scale", lambda: "latency:\n  scale: -1.0\n", ("scale",), True),
    ("outputs.odometry_every: 0", lambda: "outputs:\n  odometry_every: 0\n", ("odometry_every",), True),
    ("estimator: kalman", lambda: "estimator: kalman\n", ("estimator",), True),
    ("fusion: a preset that does not exist", lambda: "fusion: no_such_preset\n", ("fusion/no_such_preset",), False),
    ("localizer: a preset that does not exist", lambda: "localizer: no_such_localizer\n",
     ("visual_meas/no_such_localizer",), False),
    ("topics.imu: a topic the log lacks", lambda: "topics:\n  imu: /no/such/imu\n", ("{log}", "/no/such/imu"), False),
    ("a top-level list", lambda: "- gnss\n- true\n", ("mapping",), True),
    ("a YAML syntax error", lambda: "cameras: [front\ngnss: true\n", ("line",), True),
    ("tabs for indentation", lambda: "latency:\n\tscale: 1.0\n", ("line",), True),
    ("a recursive alias", lambda: "cameras: &a [front, *a]\n", ("alias",), True),
    ("nesting 200 deep", lambda: "x: " + "[" * 200 + "]" * 200 + "\n", ("deeper",), True),
    ("larger than the size cap (200 kB)", lambda: "gnss: true\n" + "#" * 200_000 + "\n", ("larger",), True),
    ("a !!python/object tag", lambda: "gnss: !!python/object/apply:os.system ['true']\n", ("line 1",), True),
    ("random bytes", lambda: random_bytes(2000, SEED + 7), (), True),
    ("a 10000-element camera list", lambda: "cameras: [" + ", ".join(f"c{i}" for i in range(10_000)) + "]\n",
     ("{log}", "camera topic"), False),
]

for _label, _text, _needles, _names_config in _REPLAY_CONFIGS:
    @add(f"config: {_label}", "config")
    def _(w: World, d: Path, text: Callable[[], str | bytes] = _text, needles: tuple[str, ...] = _needles,
          names_config: bool = _names_config) -> Run:
        cfg = write(d / "bad.yaml", text())
        named = tuple(n.replace("{log}", str(w.clip.online)) for n in needles)
        return Run(rp(w, d, "--config", str(cfg)), d / "out", ("error",),
                   needles=((str(cfg),) if names_config else ()) + named, no_out=True)


_FUSION_EDITS: list[tuple[str, str, str]] = [
    # (case, a fusion YAML of deviations from the model's defaults, the key the error must name)
    ("negative accelerometer_noise_density", "imu:\n  accelerometer_noise_density: -2.0e-3\n",
     "accelerometer_noise_density"),
    ("NaN gyroscope_noise_density", "imu:\n  gyroscope_noise_density: .nan\n", "gyroscope_noise_density"),
    ("unknown key in imu", "imu:\n  lever_arm: [0.0, 0.0, 0.0]\n  levr_arm: 1.0\n", "levr_arm"),
    ("lever_arm of two values", "imu:\n  lever_arm: [0.0, 0.0]\n", "lever_arm"),
    ("gravity as text", "propagation:\n  gravity: lots\n", "gravity"),
    ("integration: euler", "propagation:\n  integration: euler\n", "integration"),
]

for _label, _text, _key in _FUSION_EDITS:
    @add(f"config: fusion YAML with {_label}", "config")
    def _(w: World, d: Path, text: str = _text, key: str = _key) -> Run:
        fusion = write(d / "fusion.yaml", text)
        cfg = write(d / "replay.yaml", f"fusion: {fusion}\n")
        return Run(rp(w, d, "--config", str(cfg)), d / "out", ("error",), needles=(str(fusion), key), no_out=True)


@add("config: localizer YAML with cameras: []", "config")
def _(w: World, d: Path) -> Run:
    loc = write(d / "loc.yaml", "cameras: []\n")
    cfg = write(d / "replay.yaml", f"localizer: {loc}\n")
    return Run(rp(w, d, "--config", str(cfg)), d / "out", ("error",), needles=(str(loc), "cameras"), no_out=True)


@add("config: localizer YAML with negative max_map_distance_m, localize", "config")
def _(w: World, d: Path) -> Run:
    loc = write(d / "loc.yaml", "max_map_distance_m: -10.0\n")
    return Run(["localize", str(w.clip.online), "--map", str(w.clip.map), "--out", str(d / "out"),
                "--config", str(loc), "-q"], d / "out", ("error",), needles=(str(loc), "max_map_distance_m"),
               no_out=True)


@add("config: a directory as --config", "config")
def _(w: World, d: Path) -> Run:
    (d / "conf.yaml").mkdir()
    return Run(rp(w, d, "--config", str(d / "conf.yaml")), d / "out", ("error",), needles=(str(d / "conf.yaml"),),
               no_out=True)


@add("config: missing --config", "config")
def _(w: World, d: Path) -> Run:
    return Run(rp(w, d, "--config", str(d / "missing.yaml")), d / "out", ("error",),
               needles=(str(d / "missing.yaml"),), no_out=True)


@add("config: unreadable (mode 000)", "config")
def _(w: World, d: Path) -> Run:
    cfg = write(d / "locked.yaml", "gnss: true\n")
    cfg.chmod(0o000)
    return Run(rp(w, d, "--config", str(cfg)), d / "out", ("error",), needles=(str(cfg),), modes_bind=True,
               no_out=True)


@add("config: simulate --config with duplicate keys", "config", "none")
def _(w: World, d: Path) -> Run:
    cfg = write(d / "sim.yaml", "seed: 1\nseed: 2\n")
    return Run(["simulate", str(d / "sim"), "--config", str(cfg), "-q"], d / "sim", ("error",),
               needles=(str(cfg), "'seed'"), no_out=True)


@add("config: simulate --config billion laughs", "config", "none")
def _(w: World, d: Path) -> Run:
    cfg = write(d / "sim.yaml", billion_laughs())
    return Run(["simulate", str(d / "sim"), "--config", str(cfg), "-q"], d / "sim", ("error",),
               needles=(str(cfg), "alias"), no_out=True)


@add("config: simulate --config with an empty camera list", "config", "none")
def _(w: World, d: Path) -> Run:
    cfg = write(d / "sim.yaml", "cameras: []\ntrials: [{name: t, condition: noon}]\n")
    return Run(["simulate", str(d / "sim"), "--config", str(cfg), "-q"], d / "sim", ("error",),
               needles=(str(cfg), "cameras"), no_out=True)


@add("config: simulate --config with a negative IMU noise", "config", "none")
def _(w: World, d: Path) -> Run:
    cfg = write(d / "sim.yaml", "imu:\n  noise:\n    accelerometer_noise_density: -2.0e-3\n")
    return Run(["simulate", str(d / "sim"), "--config", str(cfg), "--duration", "1", "-q"], d / "sim",
               ("error",), needles=(str(cfg), "accelerometer_noise_density"), no_out=True)


@add("config: build-map --config with an unknown key", "config")
def _(w: World, d: Path) -> Run:
    cfg = write(d / "mapping.yaml", "spacing: 3.0\n")
    return Run(["build-map", str(w.clip.mapping), "--out", str(d / "maps" / "map.db"), "--config", str(cfg),
                "-q"], d / "maps", ("error",), needles=(str(cfg), "spacing"), no_out=True)


@add("config: build-map --config with spacing_m: 0", "config")
def _(w: World, d: Path) -> Run:
    cfg = write(d / "mapping.yaml", "spacing_m: 0\n")
    return Run(["build-map", str(w.clip.mapping), "--out", str(d / "maps" / "map.db"), "--config", str(cfg),
                "-q"], d / "maps", ("error",), needles=(str(cfg), "spacing_m"), no_out=True)


# ---- arguments

_ARGUMENTS: list[tuple[str, Callable[[World, Path], list[str]], tuple[str, ...], bool]] = [
    ("replay --start nan", lambda w, d: rp(w, d, "--start", "nan"), ("--start",), False),
    ("replay --start inf", lambda w, d: rp(w, d, "--start", "inf"), ("--start",), False),
    ("replay --start -1", lambda w, d: rp(w, d, "--start", "-1"), ("--start",), False),
    ("replay --start 3x", lambda w, d: rp(w, d, "--start", "3x"), ("--start",), False),
    ("replay --end 0", lambda w, d: rp(w, d, "--end", "0"), ("--end",), False),
    ("replay --end nan", lambda w, d: rp(w, d, "--end", "nan"), ("--end",), False),
    ("replay --start 100 (past the log's end)", lambda w, d: rp(w, d, "--start", "100"),
     ("past the log's end",), True),
    ("replay --start 50 --end 10", lambda w, d: rp(w, d, "--start", "50", "--end", "10"), ("--end 10 s",), False),
    ("replay --start 2 --end 2", lambda w, d: rp(w, d, "--start", "2", "--end", "2"), ("--end 2 s",), False),
    ("replay --cameras rear (not in the log)", lambda w, d: rp(w, d, "--cameras", "rear"), ("rear",), False),
    ("replay --cameras front,front", lambda w, d: rp(w, d, "--cameras", "front,front"), ("--cameras",), False),
    ("replay --cameras ,", lambda w, d: rp(w, d, "--cameras", ","), ("--cameras",), False),
    ("replay --estimator kalman", lambda w, d: rp(w, d, "--estimator", "kalman"), ("--estimator",), False),
    ("replay --baseline without --map",
     lambda w, d: replay(w.clip.online, d / "out", "--baseline", no_map=True), ("--baseline",), False),
    ("replay without --out", lambda w, d: ["replay", str(w.clip.online), "--map", str(w.clip.map)],
     ("--out",), False),
    ("replay: missing log", lambda w, d: rp(w, d, log=d / "missing.mcap"), ("missing.mcap",), False),
    ("replay: missing --weights", lambda w, d: rp(w, d, "--weights", str(d / "missing.safetensors")),
     ("missing.safetensors",), False),
    ("simulate --duration nan", lambda w, d: ["simulate", str(d / "out"), "--duration", "nan"], ("--duration",),
     False),
    ("simulate --duration -5", lambda w, d: ["simulate", str(d / "out"), "--duration", "-5"], ("--duration",),
     False),
    ("simulate --duration 0", lambda w, d: ["simulate", str(d / "out"), "--duration", "0"], ("--duration",), False),
    ("simulate --trials 99", lambda w, d: ["simulate", str(d / "out"), "--trials", "99", "-q"], ("99",), False),
    ("simulate --trials 0,0", lambda w, d: ["simulate", str(d / "out"), "--trials", "0,0"], ("--trials",), False),
    ("simulate --cameras rear", lambda w, d: ["simulate", str(d / "out"), "--cameras", "rear", "-q"], ("rear",),
     False),
    ("simulate --segment 0.5,0.2", lambda w, d: ["simulate", str(d / "out"), "--segment", "0.5,0.2"],
     ("--segment",), False),
    ("simulate --seed -1", lambda w, d: ["simulate", str(d / "out"), "--seed", "-1"], ("--seed",), False),
    ("simulate --faults no_such_preset", lambda w, d: ["simulate", str(d / "out"), "--faults", "no_such_preset",
                                                       "-q"], ("no_such_preset",), False),
    ("localize --stride 0", lambda w, d: ["localize", str(w.clip.online), "--map", str(w.clip.map), "--out",
                                          str(d / "out"), "--stride", "0"], ("--stride",), False),
    ("localize --prior-drift nan,nan", lambda w, d: ["localize", str(w.clip.online), "--map", str(w.clip.map),
                                                     "--out", str(d / "out"), "--prior-drift", "nan,nan"],
     ("--prior-drift",), False),
    ("localize --tau nan", lambda w, d: ["localize", str(w.clip.online), "--map", str(w.clip.map), "--out",
                                         str(d / "out"), "--tau", "nan"], ("--tau",), False),
    ("localize --seed -3", lambda w, d: ["localize", str(w.clip.online), "--map", str(w.clip.map), "--out",
                                         str(d / "out"), "--seed", "-3"], ("--seed",), False),
    ("localize: missing map", lambda w, d: ["localize", str(w.clip.online), "--map", str(d / "missing.db"),
                                            "--out", str(d / "out"), "-q"], ("missing.db",), False),
    ("build-map --spacing nan", lambda w, d: ["build-map", str(w.clip.mapping), "--out", str(d / "out" / "m.db"),
                                              "--spacing", "nan"], ("--spacing",), False),
    ("visualize --frames 0", lambda w, d: ["visualize", str(w.clip.online), "--map", str(w.clip.map), "--out",
                                           str(d / "out"), "--frames", "0"], ("--frames",), False),
    ("tune --start-s 2 --end-s 2", lambda w, d: ["tune", str(w.clip.online), "--map", str(w.clip.map), "--out",
                                                 str(d / "out" / "t.yaml"), "--start-s", "2", "--end-s", "2"],
     ("--end-s 2 s",), False),
    ("an unknown command", lambda w, d: ["frobnicate", str(d / "out")], ("frobnicate",), False),
]

for _label, _argv, _needles, _names_log in _ARGUMENTS:
    @add(f"args: {_label}", "args", "none" if _label.startswith(("simulate", "an unknown")) else "clip")
    def _(w: World, d: Path, argv: Any = _argv, needles: tuple[str, ...] = _needles,
          names_log: bool = _names_log) -> Run:
        words = argv(w, d)
        extra = (str(w.clip.online),) if names_log else ()
        return Run(words, d / "out", ("error",), needles=(*needles, *extra), no_out=True)


# ---- images and camera data

for _kind, _counter in (("640x480", "image_mismatches"), ("grey", "image_mismatches"), ("png", "image_mismatches"),
                        ("garbage", "undecodable_images")):
    @add(f"images: {_kind} images in a 384x192 log", "images", "clean")
    def _(w: World, d: Path, kind: str = _kind, counter: str = _counter) -> Run:
        change = image_change(kind)
        bad = rewrite_log(w.clip.online, d / f"{kind}.mcap",
                          lambda m: replace(m, data=reencoded(m.data, change))
                          if m.topic == IMAGE and m.index in (5, 10, 15) else m)
        return Run(rp(w, d, log=bad), d / "out", ("graceful",), must_count=(counter,), rms=True)


@add("images: 640x480, grey and PNG images together, localize", "images")
def _(w: World, d: Path) -> Run:
    changes = {5: image_change("640x480"), 10: image_change("grey"), 15: image_change("png")}
    bad = rewrite_log(w.clip.online, d / "mixed.mcap",
                      lambda m: replace(m, data=reencoded(m.data, changes[m.index]))
                      if m.topic == IMAGE and m.index in changes else m)

    def check(_: Path) -> list[str]:
        path = d / "out" / "localize.csv"
        if not path.exists():
            return []
        with path.open(newline="") as f:
            rows = list(csv.DictReader(f))
        flagged = [r for r in rows if "does not match" in " ".join(str(v) for v in r.values())]
        return [] if len(flagged) >= 3 else [f"localize.csv flags {len(flagged)} of the 3 mismatched images"]
    return Run(["localize", str(bad), "--map", str(w.clip.map), "--out", str(d / "out"), "-q"], d / "out",
               ("graceful",), check=check)


for _topic in (INFO, TF):
    for _cmd in ("replay", "localize"):
        @add(f"images: no {_topic}, {_cmd}", "images")
        def _(w: World, d: Path, topic: str = _topic, cmd: str = _cmd) -> Run:
            bad = rewrite_log(w.clip.online, d / "dropped.mcap", lambda m: None if m.topic == topic else m)
            argv = [cmd, str(bad), "--map", str(w.clip.map), "--out", str(d / "out"), "-q"]
            return Run(argv, d / "out", ("error",), needles=(str(bad), topic), no_out=True)


@add("images: camera_info of another size (640x480), replay", "images", "clean")
def _(w: World, d: Path) -> Run:
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    typename = "sensor_msgs/msg/CameraInfo"

    def edit(m: Message) -> Message:
        if m.topic != INFO:
            return m
        msg = store.deserialize_cdr(m.data, typename)
        msg.width, msg.height = 640, 480
        return replace(m, data=bytes(store.serialize_cdr(msg, typename)))
    bad = rewrite_log(w.clip.online, d / "info640.mcap", edit)
    return Run(rp(w, d, log=bad), d / "out", ("graceful", "error"), needles=(str(bad), INFO),
               must_count=("image_mismatches",), rms=True, no_out=True)


# ---- foreign logs through a sensor profile: what a profile names must be there, one line naming it

PROFILE = ROOT / "configs" / "profiles" / "sim.yaml"


def edited_profile(d: Path, *pairs: tuple[str, str]) -> Path:
    """The packaged sensor profile with each (old, new) text replaced once."""
    text = PROFILE.read_text()
    for old, new in pairs:
        assert text.count(old) == 1, old
        text = text.replace(old, new)
    return write(d / "profile.yaml", text)


def raw_image_log(src: Path, dst: Path, encoding: str) -> Path:
    """A copy of ``src`` with its front camera as sensor_msgs/msg/Image on /camera/front/image
    (the JPEG decoded to BGR, 3 bytes a pixel) whose encoding field says ``encoding``."""
    import cv2
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    Image = store.types["sensor_msgs/msg/Image"]
    schema_text, _ = store.generate_msgdef("sensor_msgs/msg/Image")

    def raw(m: Message) -> Message:
        if m.topic != IMAGE:
            return m
        jpeg = store.deserialize_cdr(m.data, "sensor_msgs/msg/CompressedImage")
        bgr = cv2.imdecode(np.frombuffer(bytes(jpeg.data), np.uint8), cv2.IMREAD_COLOR)
        h, wd = bgr.shape[:2]
        image = Image(header=jpeg.header, height=h, width=wd, encoding=encoding, is_bigendian=0, step=wd * 3,
                      data=bgr.reshape(-1))
        return replace(m, topic="/camera/front/image", data=bytes(store.serialize_cdr(image, "sensor_msgs/msg/Image")),
                       schema="sensor_msgs/msg/Image", schema_encoding="ros2msg", schema_data=schema_text.encode())
    return rewrite_log(src, dst, raw)


@add("profile: a required IMU topic the log lacks, replay --profile", "profile")
def _(w: World, d: Path) -> Run:
    prof = edited_profile(d, ("topic: /imu/data", "topic: /imu/missing"))
    return Run(rp(w, d, "--profile", str(prof)), d / "out", ("error",), needles=(str(w.clip.online), "/imu/missing"),
               no_out=True)


@add("profile: a camera frame missing from the tf tree, replay --profile", "profile")
def _(w: World, d: Path) -> Run:
    prof = edited_profile(d, ("frame_id: camera_{camera}  #", "frame_id: camera_{camera}_x  #"))
    return Run(rp(w, d, "--profile", str(prof)), d / "out", ("error",), needles=(str(w.clip.online), "camera_front_x"),
               no_out=True)


@add("profile: CameraInfo plumb_bob with 3 distortion coefficients, replay", "profile")
def _(w: World, d: Path) -> Run:
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)

    def edit(m: Message) -> Message:
        if m.topic != INFO:
            return m
        msg = store.deserialize_cdr(m.data, "sensor_msgs/msg/CameraInfo")
        msg.distortion_model, msg.d = "plumb_bob", np.zeros(3)
        return replace(m, data=bytes(store.serialize_cdr(msg, "sensor_msgs/msg/CameraInfo")))
    bad = rewrite_log(w.clip.online, d / "d3.mcap", edit)
    return Run(rp(w, d, log=bad), d / "out", ("error",), needles=(str(bad), INFO), no_out=True)


@add("profile: sensor_msgs/Image of an unsupported encoding (nv21), replay --profile", "profile")
def _(w: World, d: Path) -> Run:
    bad = raw_image_log(w.clip.online, d / "nv21.mcap", "nv21")
    prof = edited_profile(d, ("image_topic: /camera/{camera}/image/compressed", "image_topic: /camera/{camera}/image"))
    return Run(rp(w, d, "--profile", str(prof), log=bad), d / "out", ("error", "graceful"),
               needles=(str(bad), "nv21"), must_count=("undecodable_images",), rms=True, no_out=True)


# ---- weights

def _meta_del(key: str) -> Callable[[dict[str, Any]], None]:
    return lambda m: m.pop(key)


def _meta_set(sub: str, value: Any, *keys: Any) -> Callable[[dict[str, Any]], None]:
    def edit(m: dict[str, Any]) -> None:
        node = m[sub]
        for k in keys[:-1]:
            node = node[k]
        node[keys[-1]] = value
    return edit


_WEIGHTS: list[tuple[str, Callable[[dict[str, Any]], None], str]] = [
    ("lfe_conf missing", _meta_del("lfe_conf"), "lfe_conf"),
    ("format 'pt'", lambda m: m.update(format="pt"), "format"),
    ("an unknown metadata field", lambda m: m.update(extra="x"), "extra"),
    ("lfe_conf not JSON", lambda m: m.update(lfe_conf="{not json"), "lfe_conf"),
    ("encoder_channels of 10^9", _meta_set("lfe_conf", [8, 16, 32, 10 ** 9], "encoder_channels"),
     "encoder_channels"),
    ("descriptor_dim '8' (text)", _meta_set("lfe_conf", "8", "descriptor_dim"), "descriptor_dim"),
    ("wfm levels []", _meta_set("wfm_conf", [], "levels"), "levels"),
    ("wfm n_x 100000", _meta_set("wfm_conf", 100000, "levels", 0, "n_x"), "n_x"),
]

for _label, _edit_meta, _field in _WEIGHTS:
    @add(f"weights: crafted metadata, {_label}", "weights")
    def _(w: World, d: Path, edit: Any = _edit_meta, key: str = _field) -> Run:
        bad = crafted_weights(w.weights, d / "crafted.safetensors", edit_meta=edit)
        return Run(rp(w, d, "--weights", str(bad)), d / "out", ("error",), needles=(str(bad), key), no_out=True)


@add("weights: a NaN tensor", "weights")
def _(w: World, d: Path) -> Run:
    import torch

    def nan(state: dict[str, Any]) -> None:
        name = next(k for k in state if k.startswith("lfe.") and state[k].is_floating_point())
        state[name] = torch.full_like(state[name], float("nan"))
    bad = crafted_weights(w.weights, d / "nan.safetensors", edit_state=nan)
    return Run(rp(w, d, "--weights", str(bad)), d / "out", ("error",), needles=(str(bad),), no_out=True)


@add("weights: random bytes", "weights")
def _(w: World, d: Path) -> Run:
    bad = write(d / "random.safetensors", random_bytes(30_000, SEED + 8))
    return Run(rp(w, d, "--weights", str(bad)), d / "out", ("error",), needles=(str(bad),), no_out=True)


@add("weights: empty file", "weights")
def _(w: World, d: Path) -> Run:
    bad = write(d / "empty.safetensors", b"")
    return Run(rp(w, d, "--weights", str(bad)), d / "out", ("error",), needles=(str(bad),), no_out=True)


@add("weights: a pickle (never unpickled)", "weights")
def _(w: World, d: Path) -> Run:
    marker = d / "ran"
    # a pickle that would create ``marker`` if anything unpickled it
    bad = write(d / "evil.safetensors", b"cos\nsystem\n(S'touch " + str(marker).encode() + b"'\ntR.")

    def check(_: Path) -> list[str]:
        return [f"{marker} exists: the weights were unpickled"] if marker.exists() else []
    return Run(rp(w, d, "--weights", str(bad)), d / "out", ("error",), needles=(str(bad),), no_out=True,
               check=check)


@add("weights: JSON calibration factor -1", "weights")
def _(w: World, d: Path) -> Run:
    bad = crafted_weights(w.weights, d / "cal.safetensors")
    side = json.loads(bad.with_suffix(".json").read_text())
    side.setdefault("calibration", {})["factor"] = -1.0
    bad.with_suffix(".json").write_text(json.dumps(side))
    return Run(rp(w, d, "--weights", str(bad)), d / "out", ("error",),
               needles=(str(bad.with_suffix(".json")), "factor"), no_out=True)


@add("weights: JSON beside them not JSON", "weights")
def _(w: World, d: Path) -> Run:
    bad = crafted_weights(w.weights, d / "badjson.safetensors")
    bad.with_suffix(".json").write_text("{calibration: ")
    return Run(rp(w, d, "--weights", str(bad)), d / "out", ("error",), needles=(str(bad.with_suffix(".json")),),
               no_out=True)


@add("weights: a directory", "weights")
def _(w: World, d: Path) -> Run:
    (d / "dir.safetensors").mkdir()
    return Run(rp(w, d, "--weights", str(d / "dir.safetensors")), d / "out", ("error",),
               needles=(str(d / "dir.safetensors"),), no_out=True)


@add("weights: unreadable (mode 000)", "weights")
def _(w: World, d: Path) -> Run:
    bad = d / "locked.safetensors"
    shutil.copyfile(w.weights, bad)
    shutil.copyfile(w.weights.with_suffix(".json"), bad.with_suffix(".json"))
    bad.chmod(0o000)
    return Run(rp(w, d, "--weights", str(bad)), d / "out", ("error",), needles=(str(bad),), modes_bind=True,
               no_out=True)


@add("weights: crafted metadata, localize", "weights")
def _(w: World, d: Path) -> Run:
    bad = crafted_weights(w.weights, d / "crafted.safetensors", edit_meta=_meta_del("wfm_conf"))
    return Run(["localize", str(w.clip.online), "--map", str(w.clip.map), "--out", str(d / "out"),
                "--weights", str(bad), "-q"], d / "out", ("error",), needles=(str(bad), "wfm_conf"), no_out=True)


# --------------------------------------------------------------------------- table, JSON, main

def fmt_rms(row: Row) -> str:
    if row.rms_m is None or row.clean_rms_m is None:
        return ""
    if not math.isfinite(row.rms_m):
        return f"no fused epoch vs {row.clean_rms_m:.3f} m"
    return f"{row.rms_m:.3f} vs {row.clean_rms_m:.3f} m"


def cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def table(rows: list[Row]) -> str:
    lines = ["| case | exit | outcome | as expected | message (first 100 chars) | outputs valid | RMS vs clean |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {cell(r.case)} | {'' if r.exit_code is None else r.exit_code} | {r.outcome} | "
                     f"{'yes' if r.as_expected else '**NO**'} | {cell(r.message[:100])} | {r.outputs} | "
                     f"{fmt_rms(r)} |")
    return "\n".join(lines)


def summarize(rows: list[Row]) -> dict[str, Any]:
    counts = {o: sum(r.outcome == o for r in rows) for o in OUTCOMES}
    errors = [r for r in rows if r.outcome in ("error", "bad_error")]
    return {"cases": len(rows), "outcomes": counts,
            "as_expected": sum(r.as_expected for r in rows),
            "degraded": [r.case for r in rows if r.notes],
            "unexpected": [r.case for r in rows if not r.as_expected],
            "targets": {"silent_wrong": counts["silent_wrong"], "traceback": counts["traceback"],
                        "hang": counts["hang"],
                        "errors_one_line_naming": f"{sum(r.outcome == 'error' for r in errors)} of {len(errors)}"}}


def finite(data: Any) -> Any:
    """``data`` with NaN / infinite floats as None (JSON has no NaN)."""
    if isinstance(data, float):
        return data if math.isfinite(data) else None
    if isinstance(data, dict):
        return {k: finite(v) for k, v in data.items()}
    if isinstance(data, (list, tuple)):
        return [finite(v) for v in data]
    return data


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="fault_inputs", description=__doc__.splitlines()[0])
    p.add_argument("--jobs", type=int, default=2, choices=[1, 2], help="cases run at once (at most 2)")
    p.add_argument("--only", action="append", metavar="SUBSTRING",
                   help="run only the cases whose name holds this (repeatable)")
    p.add_argument("--work", type=Path, default=DEFAULT_WORK, help="work folder (world and case folders)")
    p.add_argument("--out", type=Path, help=f"JSON to write (default: {DEFAULT_OUT.relative_to(ROOT)}; "
                                            "with --only: WORK/fault_inputs.json)")
    p.add_argument("--timeout-s", type=float, default=TIMEOUT_S, help="seconds per case before it is a hang")
    p.add_argument("--reuse-world", action="store_true", help="keep the simulated clip of an earlier run in WORK")
    p.add_argument("--list", action="store_true", help="print the case names and exit")
    return p.parse_args(argv)


def _terminate(signum: int, frame: Any) -> None:
    raise SystemExit(f"fault_inputs: stopped by signal {signum}")


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    if threading.current_thread() is not threading.main_thread():
        return run_bench(args, argv)
    # SIGTERM stops the bench and its cases; children get SIGINT as the default (Python's
    # KeyboardInterrupt) even when the bench runs in the background (nohup ... &), where the shell
    # starts it with SIGINT ignored, which exec keeps. Both restored on return (a test's process).
    previous = signal.signal(signal.SIGTERM, _terminate), signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        return run_bench(args, argv)
    finally:
        signal.signal(signal.SIGTERM, previous[0])
        signal.signal(signal.SIGINT, previous[1])


def run_bench(args: argparse.Namespace, argv: Sequence[str] | None) -> int:
    cases = [c for c in CASES if not args.only or any(s in c.name for s in args.only)]
    if args.list:
        print("\n".join(f"{c.group:8s} {c.name}" for c in cases))
        return 0
    if not cases:
        print(f"fault_inputs: no case matches {args.only}", file=sys.stderr)
        return 2
    names = [c.name for c in CASES]
    if len(set(names)) != len(names):
        raise SystemExit("fault_inputs: two cases share a name")
    out_json = args.out or (args.work / "fault_inputs.json" if args.only else DEFAULT_OUT)
    args.work.mkdir(parents=True, exist_ok=True)
    (args.work / "hook_run.py").write_text(HOOKS)
    world = World(args.work / "world", reuse=args.reuse_world, timeout_s=args.timeout_s)
    meta = provenance(__file__, sys.argv[1:] if argv is None else list(argv))
    t0 = time.perf_counter()
    # the world first (serially), so that the cases' timing is theirs
    needs = {c.needs for c in cases}
    if "tiny" in needs:
        world.tiny
    if needs & {"clip", "clean"}:
        world.clip
        world.clean
    print(f"world ready in {time.perf_counter() - t0:.0f} s; {len(cases)} cases, {args.jobs} at a time",
          flush=True)
    rows: list[Row] = []
    pool = ThreadPoolExecutor(max_workers=args.jobs)
    try:
        futures = [pool.submit(run_case, c, world, args.work, args.timeout_s) for c in cases]
        for c, fut in zip(cases, futures):
            row = fut.result()
            rows.append(row)
            flag = "" if row.as_expected else "   <-- NOT AS EXPECTED"
            print(f"[{len(rows)}/{len(cases)}] {row.outcome:12s} exit {row.exit_code!s:>4}  {row.wall_s:5.1f} s  "
                  f"{c.name}{flag}", flush=True)
    except BaseException:  # Ctrl-C or SIGTERM of the bench: no case process left running
        pool.shutdown(wait=False, cancel_futures=True)
        kill_running()
        raise
    pool.shutdown()
    summary = summarize(rows)
    print()
    print(table(rows))
    print()
    print("outcomes: " + ", ".join(f"{k} {v}" for k, v in summary["outcomes"].items()))
    print(f"as expected: {summary['as_expected']} of {summary['cases']}; targets: silent_wrong "
          f"{summary['targets']['silent_wrong']}, traceback {summary['targets']['traceback']}, hang "
          f"{summary['targets']['hang']}, errors one line naming what they must "
          f"{summary['targets']['errors_one_line_naming']}")
    for r in rows:
        if not r.as_expected:
            print(f"NOT AS EXPECTED: {r.case}: {r.outcome} (exit {r.exit_code}): {r.message[:300]}"
                  + (f"; problems: {'; '.join(r.problems)}" if r.problems else ""))
    for r in rows:
        if r.notes:
            print(f"degraded (faults counted: {r.faults_counted}): {r.case}: {'; '.join(r.notes)}")
    clean = world._cache.get("clean")
    doc = {**meta, "settings": {"clip_s": CLIP_S, "timeout_s": args.timeout_s, "rms_bound_m": RMS_BOUND_M,
                                "min_coverage": MIN_COVERAGE, "jobs": args.jobs, "seed": SEED,
                                "only": args.only},
           "clean": None if clean is None else {"rms_m": clean.rms_m, "fused_epochs": clean.epochs},
           "definitions": DEFINITIONS, "wall_s": round(time.perf_counter() - t0, 1),
           "rows": [finite(vars(r)) for r in rows], "summary": summary}
    from da4ad.io.outputs import atomic_write_json

    out_json.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out_json, doc, default=str)
    print(f"\nwrote {out_json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
