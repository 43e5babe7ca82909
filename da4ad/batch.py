"""Fleet runs: one command (replay, evaluate, localize, tune) over many logs, one task per log, on
Ray or, without it, a local process pool. ``da4ad batch COMMAND LOGS... --out DIR``. ``build-map``
takes mapping drives instead and builds one map ``DIR/map.db`` from them, one task per square
map tile (:func:`run_build_map`, :mod:`da4ad.visual_meas.tiles`); its tasks, keys, folders and
retries are the ones below, with a tile in place of a log.

Engines. By default ``ray.init()`` starts Ray inside this process on this machine (``--workers``
CPUs, no dashboard, Ray's logging quiet); ``--address`` joins a running cluster instead::

    ray start --head --num-cpus 16                      # on the head node
    ray start --address HEAD:6379 --num-cpus 16         # on every other node
    da4ad batch replay /data/logs --out /data/fleet --address auto     # on a node of the cluster
    ray job submit --address http://HEAD:8265 -- da4ad batch replay /data/logs --out /data/fleet --address auto

(``ray job submit`` talks to the head's job server, which comes with ``pip install "ray[default]"``
on the head node; the fleet itself needs only ``ray``.) Every node needs the same da4ad-fusion
installed and the logs, map, weights and DIR under the same paths (a shared file system). Without
Ray installed, or with ``--no-ray``, the same tasks run in a ``concurrent.futures`` process pool
of ``--workers`` processes on this machine, and the command says so on one line. Each task runs
the library function in its worker process (:func:`da4ad.replay.main` for replay,
:func:`da4ad.visual_meas.evaluate.localize_log` for localize, :func:`da4ad.visual_meas.evaluate.main`
for evaluate, :func:`da4ad.tune.main` on the one log for tune) with one CPU thread; the fleet's
parallelism is across tasks.

Inputs. LOGS are MCAP files, folders (their ``*.mcap``, not recursive), glob patterns (``'logs/*/*.mcap'``)
or manifests: a ``.txt`` file (one path a line, ``#`` comments) or a ``.json`` file (a list of
paths, ``{"logs": [...]}`` or the simulator's ``manifest.json``), paths relative to the manifest.
For ``evaluate`` each input is a simulated data folder (manifest.json + trial logs) and is one task.

Keys. Each task's output folder is ``DIR/<log stem>-<key[:12]>/``; the key is the SHA-256 of
its inputs: the log's content (streamed; a folder: every file of its manifest), the command, the
map file's content, the weights file's content (when the command uses them), the resolved
configs (the given file or the packaged default, with the presets it names: a change of a noise
model changes the key) and the package version. A folder exists under its final name only when
its task completed: the task writes into a hidden temporary folder beside it
(``.<name>.<pid>.<token>.partial``), writes the completion marker ``.da4ad.batch.json`` into it
and renames the folder into place in one step. A rerun skips every log whose folder holds the
marker (the log's hash is taken again only when its size or modification time changed since
``DIR/fleet.json``), and removes the temporary folders that killed workers left (the fleet holds
the lock ``DIR/.da4ad.lock`` for the run, so no live task owns one).

Faults. A task that fails (an error, or its worker process died) is submitted again, up to
``--max-retries`` times, and is then recorded as failed with its one-line error; the other tasks
go on. In the process pool a dying worker breaks the pool: every task then in flight is charged
an attempt and submitted again to a new pool. ``DIR/fleet.json`` lists every input log exactly
once, with status ``done`` (completed by this run), ``skipped`` (complete from an earlier run) or
``failed``, and is rewritten as tasks finish; at the end the fleet report
(:mod:`da4ad.fleet_report`) goes beside it. The exit status is 1 when a log failed.

Test hooks (fault injection; a ``KIND:SUBSTRING[:PATH]`` in the environment variable
``DA4AD_BATCH_FAULT``, read by the driver and applied to the logs whose path holds SUBSTRING):
``fail_once`` makes a task's first attempt raise; ``hang:SUBSTRING:PIDFILE`` makes a task, after
its outputs are written into its temporary folder and before its marker, write its pid into PIDFILE
and sleep, unless PIDFILE exists already (so a killed task's retry completes).
"""

from __future__ import annotations

import concurrent.futures as cf
import glob
import hashlib
import json
import logging
import multiprocessing
import os
import shutil
import socket
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from da4ad import __version__
from da4ad.io.errors import ConfigError, Da4adError, InputError, OutputError
from da4ad.io.outputs import (FolderLock, atomic_write_json, fsync_dir, parse_temp_name,
                              temp_path_for)

log = logging.getLogger(__name__)

COMMANDS = ("replay", "evaluate", "localize", "tune", "build-map")
NEEDS_MAP = ("evaluate", "localize", "tune")  # replay without a map: GNSS + IMU
MARKER = ".da4ad.batch.json"  # inside a task folder: it completed
FLEET_JSON = "fleet.json"
FAULT_ENV = "DA4AD_BATCH_FAULT"
FLEET_VERSION = 1
# What each command writes that the fleet report reads (relative to the task folder).
RESULT_FILE = {"replay": "metrics.json", "localize": "summary.json", "evaluate": "evaluation.json",
               "tune": "tuned.yaml", "build-map": "tile.db"}
MAP_DB = "map.db"  # build-map: the merged map in the fleet folder
PLAN_JSON = "plan.json"  # build-map: the drives' map frames (visual_meas.tiles.plan_map), keyed
TILE_SIZE_M = 200.0  # m, build-map's default tile edge
_THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS")
_REWRITE_S = 5.0  # fleet.json rewritten at most this often while tasks finish
Status = Literal["done", "skipped", "failed"]


@dataclass(frozen=True)
class BatchOptions:
    """How a fleet runs. ``workers``: CPUs Ray may use on this machine (its tasks at once), or the
    process pool's size; with ``address`` the cluster's resources decide and ``workers`` is unused."""

    command: str
    out_dir: Path
    map_path: Path | None = None
    config: Path | None = None
    weights: Path | None = None
    workers: int = 2
    address: str | None = None
    max_retries: int = 1
    use_ray: bool = True
    progress: bool = True
    compare: Path | None = None  # an earlier fleet.json for the report's comparison
    tile_size_m: float = TILE_SIZE_M  # build-map: edge of the square tiles, m


@dataclass(frozen=True)
class Task:
    """What a worker needs for one log (plain data: pickled to the worker)."""

    command: str
    log: str  # absolute path
    out_dir: str
    map_path: str | None
    weights: str | None
    config: str | None
    inputs_digest: str  # SHA-256 of everything but the log (see :func:`inputs_digest`)
    log_sha256: str = ""  # known from an earlier fleet.json (same size and mtime), else ""
    attempt: int = 1
    fault: str = ""  # a test hook (module docstring), "" for none
    tile: dict[str, Any] | None = None  # build-map: key, logs and frames of the tile (``log`` is its name)


@dataclass
class Entry:
    """One input log in fleet.json."""

    log: str
    status: Status | None = None
    name: str = ""  # the task folder under DIR ("" until the key is known)
    key: str = ""
    log_sha256: str = ""
    size: int = 0
    mtime_ns: int = 0
    attempts: int = 0
    error: str = ""
    errors: list[str] = field(default_factory=list)  # one line per failed attempt
    wall_s: float | None = None
    host: str = ""
    pid: int | None = None
    log_faults: dict[str, Any] | None = None  # the log's own fault metadata (simulated logs)


# --------------------------------------------------------------------------- inputs

def collect_logs(items: Sequence[str | Path], command: str = "replay") -> list[Path]:
    """The inputs, in the order given, each once (absolute paths). ``items``: files, folders,
    glob patterns or manifests (module docstring). For ``evaluate`` an input is a data folder."""
    found: list[Path] = []
    for item in items:
        found += _expand(Path(item), str(item), command)
    unique: dict[Path, None] = {}
    for path in found:
        if path in unique:
            log.warning("%s: given more than once; run once", path)
        unique[path] = None
    if not unique:
        raise InputError(f"{', '.join(map(str, items)) or '(none)'}: no logs to run "
                         f"({'data folders' if command == 'evaluate' else '*.mcap files'} expected)")
    return list(unique)


def _expand(path: Path, text: str, command: str) -> list[Path]:
    if command == "evaluate":
        if path.is_dir():
            if not (path / "manifest.json").is_file():
                raise InputError(f"{path}: no manifest.json (evaluate takes simulated data folders)")
            return [path.resolve()]
        if path.suffix in (".txt", ".json") and path.is_file():
            return [p for q in _manifest(path) for p in _expand(q, str(q), command)]
    elif path.is_dir():
        logs = sorted(path.glob("*.mcap"))
        if not logs:
            raise InputError(f"{path}: a folder without *.mcap logs")
        return [p.resolve() for p in logs]
    elif path.is_file():
        if path.suffix in (".txt", ".json"):
            return [p for q in _manifest(path) for p in _expand(q, str(q), command)]
        return [path.resolve()]
    if any(c in text for c in "*?["):
        matches = sorted(glob.glob(text, recursive=True))
        if not matches:
            raise InputError(f"{text}: the pattern matches nothing")
        return [p for m in matches for p in _expand(Path(m), m, command)]
    raise InputError(f"{path}: no such file or folder")


def _manifest(path: Path) -> list[Path]:
    """The paths a manifest lists, relative to its folder."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"{path}: cannot read the manifest: {err}") from None
    names: Any
    if path.suffix == ".txt":
        names = [n for n in (ln.split("#", 1)[0].strip() for ln in text.splitlines()) if n]
    else:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise InputError(f"{path}: not JSON ({err.msg} at line {err.lineno})") from None
        if isinstance(data, dict) and isinstance(data.get("trials"), list):  # the simulator's
            names = [t.get("path") for t in data["trials"] if isinstance(t, dict)]
        elif isinstance(data, dict):
            names = data.get("logs")
        else:
            names = data
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise InputError(f"{path}: expected a list of log paths, {{\"logs\": [...]}} or a "
                             f"simulator manifest with trials[].path")
    if not names:
        raise InputError(f"{path}: the manifest lists no logs")
    return [p if p.is_absolute() else path.parent / p for p in map(Path, names)]


def sha256_update(h: "hashlib._Hash", path: Path, block: int = 1 << 20) -> None:
    """Feed a file's bytes to ``h`` in blocks (a log may be larger than memory)."""
    try:
        with open(path, "rb") as f:
            while chunk := f.read(block):
                h.update(chunk)
    except OSError as err:
        raise InputError(f"{path}: cannot read: {err.strerror or err}") from None


def content_sha256(path: Path) -> str:
    """SHA-256 of a file's bytes, or of a data folder (its manifest.json and every file that it
    lists, by name and content)."""
    h = hashlib.sha256()
    if path.is_dir():
        files = [path / "manifest.json"] + [path / t["path"] for t in
                                            json.loads((path / "manifest.json").read_text()).get("trials", [])
                                            if isinstance(t, dict) and isinstance(t.get("path"), str)]
        for f in files:
            h.update(f"{f.relative_to(path)}\0".encode())
            sha256_update(h, f)
            h.update(b"\0")
    else:
        sha256_update(h, path)
    return h.hexdigest()


def _config_digest(opts: BatchOptions) -> dict[str, Any]:
    """The resolved configs a command runs with (validated here: a bad config fails before any
    task), as JSON-able data."""
    cfg = None if opts.config is None else str(opts.config)
    if opts.command == "build-map":
        from da4ad.visual_meas.config import load_mapping_config

        return {"mapping": load_mapping_config(cfg).model_dump(mode="json")}
    if opts.command in ("replay", "tune"):
        from da4ad.pipeline import resolve_configs
        from da4ad.replay_config import load_replay_config

        replay_cfg = load_replay_config(cfg)
        fusion, localizer = resolve_configs(replay_cfg, mapless=opts.map_path is None)
        return {"replay": replay_cfg.model_dump(mode="json"), "fusion": fusion.model_dump(mode="json"),
                "localizer": localizer.model_dump(mode="json")}
    if opts.command == "localize":
        from da4ad.visual_meas.config import load_localizer_config

        return {"localizer": load_localizer_config(cfg).model_dump(mode="json")}
    from da4ad.visual_meas.config import load_evaluate_config

    return {"evaluate": load_evaluate_config(cfg).model_dump(mode="json")}


def _default_weights() -> Path:
    """The shipped weights' path, without importing the network module (torch)."""
    import importlib.util

    spec = importlib.util.find_spec("da4ad.visual_meas")
    assert spec is not None and spec.submodule_search_locations
    return Path(list(spec.submodule_search_locations)[0]) / "weights" / "da4ad_default.safetensors"


def inputs_digest(opts: BatchOptions) -> tuple[str, dict[str, Any]]:
    """(SHA-256 of every input but the log, what went into it: for fleet.json)."""
    uses_weights = opts.command != "replay" or opts.map_path is not None
    weights = (opts.weights or _default_weights()) if uses_weights else None
    inputs: dict[str, Any] = {
        "command": opts.command, "da4ad_version": __version__,
        "map": None if opts.map_path is None else str(opts.map_path),
        "map_sha256": None if opts.map_path is None else content_sha256(opts.map_path),
        "weights": None if weights is None else str(weights),
        "weights_sha256": None if weights is None or not weights.is_file() else content_sha256(weights),
        "config": None if opts.config is None else str(opts.config),
        "config_sha256": hashlib.sha256(json.dumps(_config_digest(opts), sort_keys=True).encode()).hexdigest(),
    }
    keyed = {k: v for k, v in inputs.items() if k not in ("map", "weights", "config")}  # contents, not paths
    return hashlib.sha256(json.dumps(keyed, sort_keys=True).encode()).hexdigest(), inputs


def task_key(log_sha256: str, digest: str) -> str:
    return hashlib.sha256(f"{log_sha256}:{digest}".encode()).hexdigest()


def folder_name(log_path: str | Path, key: str) -> str:
    return f"{Path(log_path).stem}-{key[:12]}"


def is_complete(folder: Path) -> bool:
    return (folder / MARKER).is_file()


def completed_fields(folder: Path) -> dict[str, Any]:
    """What a complete folder's marker says of the run that made it (wall_s, host, pid, the
    log's faults), for the entry of a log skipped now."""
    try:
        marker = json.loads((folder / MARKER).read_text())
    except (OSError, ValueError):
        return {}
    return {k: marker[k] for k in ("wall_s", "host", "pid", "log_faults") if k in marker}


# --------------------------------------------------------------------------- the task (in a worker)

def _one_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    msg = text[0] if text else ""
    return msg if isinstance(err, Da4adError) else f"{type(err).__name__}: {msg}".rstrip(": ")


def _limit_threads(n: int = 1) -> None:
    """One CPU thread per task in a pool worker (set before numpy / torch load; Ray sets
    OMP_NUM_THREADS to a task's CPUs itself)."""
    for var in _THREAD_ENV:
        os.environ.setdefault(var, str(n))
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(n)


def _run_command(task: Task, temp: Path) -> None:
    """The library call of ``task.command`` writing into ``temp``."""
    log_path = Path(task.log)
    map_path = None if task.map_path is None else Path(task.map_path)
    if task.command == "replay":
        from da4ad.replay import main as replay
        from da4ad.replay_config import load_replay_config

        replay(log_path, map_path, temp, load_replay_config(task.config), task.weights, progress=False)
    elif task.command == "localize":
        from da4ad.visual_meas.evaluate import localize_log

        assert map_path is not None
        localize_log(log_path, map_path, temp, config=task.config, weights=task.weights, progress=False)
    elif task.command == "evaluate":
        from da4ad.visual_meas.config import load_evaluate_config
        from da4ad.visual_meas.evaluate import main as evaluate

        assert map_path is not None
        evaluate(load_evaluate_config(task.config), log_path, map_path, temp, task.weights, progress=False)
    elif task.command == "tune":
        from da4ad.replay_config import load_replay_config
        from da4ad.tune import main as tune

        assert map_path is not None
        tune([log_path], map_path, temp / RESULT_FILE["tune"], load_replay_config(task.config), task.weights)
    elif task.command == "build-map":
        from da4ad.visual_meas.config import load_mapping_config
        from da4ad.visual_meas.tiles import PlannedFrame, build_tile

        assert task.tile is not None
        build_tile(load_mapping_config(task.config), task.tile["logs"],
                   [PlannedFrame(*f) for f in task.tile["frames"]], temp / RESULT_FILE["build-map"], task.log,
                   task.weights)
    else:
        raise InputError(f"batch: unknown command {task.command!r}; known: {', '.join(COMMANDS)}")


def _log_faults(task: Task) -> dict[str, Any] | None:
    """The log's own fault metadata (``da4ad.faults``: preset, severity, scheduled events), or None."""
    if task.command in ("evaluate", "build-map"):
        return None
    try:
        from da4ad.io.reader import LogReader

        meta = LogReader(task.log).summary().metadata.get("da4ad.faults")
    except Da4adError:
        return None
    if not meta:
        return None
    try:
        events = len(json.loads(meta.get("schedule", "{}")).get("events", []))
    except (json.JSONDecodeError, AttributeError):
        events = None
    return {"preset": meta.get("preset", ""), "severity": meta.get("severity", ""), "events": events}


def _fault_hook(task: Task, stage: str) -> None:
    if not task.fault:
        return
    kind, _, path = task.fault.partition(":")
    if kind == "fail_once" and stage == "start" and task.attempt == 1:
        raise RuntimeError(f"injected failure ({FAULT_ENV}) of {Path(task.log).name}, attempt 1")
    if kind == "hang" and stage == "outputs" and path and not Path(path).exists():
        Path(path).write_text(str(os.getpid()))
        time.sleep(3600)


def run_task(task: Task) -> dict[str, Any]:
    """One log (or one map tile), in the worker process: hash it (unless known), skip it when its
    folder is complete, else run the command into a temporary folder, write the marker and rename the folder
    into place. Returns the entry's fields; every error becomes ``status: failed`` with its one
    line (nothing raises)."""
    t0 = time.perf_counter()
    out: dict[str, Any] = {"host": socket.gethostname(), "pid": os.getpid(), "attempt": task.attempt}
    temp: Path | None = None
    try:
        if task.tile is not None:  # a map tile: keyed by the driver (its logs' hashes and frames)
            sha, key = "", str(task.tile["key"])
        else:
            st = os.stat(task.log)
            out.update(size=st.st_size, mtime_ns=st.st_mtime_ns)
            sha = task.log_sha256 or content_sha256(Path(task.log))
            key = task_key(sha, task.inputs_digest)
        name = folder_name(task.log, key)
        out.update(log_sha256=sha, key=key, name=name)
        final = Path(task.out_dir) / name
        if is_complete(final):
            return {**out, **completed_fields(final), "status": "skipped"}
        _fault_hook(task, "start")
        temp = temp_path_for(final)
        temp.mkdir()
        _run_command(task, temp)
        _fault_hook(task, "outputs")
        wall = time.perf_counter() - t0
        faults = _log_faults(task)
        out.update(log_faults=faults, wall_s=wall)
        marker = {"version": FLEET_VERSION, "log": task.log, "command": task.command, "key": key,
                  "log_sha256": sha, "inputs_digest": task.inputs_digest, "result": RESULT_FILE[task.command],
                  "wall_s": wall, "attempt": task.attempt, "host": out["host"], "pid": out["pid"],
                  "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "log_faults": faults}
        atomic_write_json(temp / MARKER, marker)
        try:
            os.rename(temp, final)  # atomic: the folder appears complete or not at all
        except OSError:
            if not is_complete(final):  # not a twin task's complete folder: a real failure
                raise
            shutil.rmtree(temp, ignore_errors=True)
            return {**out, **completed_fields(final), "status": "skipped"}
        temp = None
        fsync_dir(final.parent)
        return {**out, "status": "done"}
    except Exception as err:  # noqa: BLE001 - recorded as the task's one-line error
        return {**out, "status": "failed", "error": _one_line(err), "wall_s": time.perf_counter() - t0}
    finally:
        if temp is not None:
            shutil.rmtree(temp, ignore_errors=True)


# --------------------------------------------------------------------------- engines

class _Engine:
    """Submits tasks and yields (task, result) as they finish; a lost worker's result is a failed
    entry naming what happened."""

    label = ""

    def submit(self, task: Task) -> None:
        raise NotImplementedError

    def pending(self) -> int:
        raise NotImplementedError

    def finished(self) -> Iterator[tuple[Task, dict[str, Any]]]:
        """Blocks until at least one task finished; yields those that did."""
        raise NotImplementedError

    def close(self, cancel: bool = False) -> None:
        raise NotImplementedError


class RayEngine(_Engine):
    """Ray tasks (one CPU each). ``ray.init`` here unless Ray is already initialized in this
    process (then it is used and left running)."""

    def __init__(self, workers: int, address: str | None) -> None:
        import ray

        self.ray = ray
        self.owned = not ray.is_initialized()
        if self.owned:
            kw: dict[str, Any] = {"include_dashboard": False, "logging_level": logging.WARNING,
                                  "log_to_driver": False}
            if address:
                ray.init(address=address, **kw)
            else:  # workers at the driver's priority (Ray's default niceness is 15)
                ray.init(num_cpus=workers, _system_config={"worker_niceness": 0}, **kw)
        self.remote = ray.remote(run_task).options(num_cpus=1, max_retries=0, retry_exceptions=False)
        self.refs: dict[Any, Task] = {}
        cpus = int(ray.cluster_resources().get("CPU", 0))
        where = f"cluster {address}" if address else "in this process"
        self.label = f"ray {ray.__version__} ({where}, {cpus} CPUs)"

    def submit(self, task: Task) -> None:
        self.refs[self.remote.remote(task)] = task

    def pending(self) -> int:
        return len(self.refs)

    def finished(self) -> Iterator[tuple[Task, dict[str, Any]]]:
        ready, rest = self.ray.wait(list(self.refs), num_returns=1)
        if rest:  # and every other one that is ready by now
            ready += self.ray.wait(rest, num_returns=len(rest), timeout=0)[0]
        for ref in ready:
            task = self.refs.pop(ref)
            try:
                result = self.ray.get(ref)
            except self.ray.exceptions.RayError as err:  # the worker died, the node was lost
                result = {"status": "failed", "attempt": task.attempt,
                          "error": f"{type(err).__name__}: the task's worker process or node was lost"}
            yield task, result

    def close(self, cancel: bool = False) -> None:
        if cancel:
            for ref in self.refs:
                self.ray.cancel(ref, force=True)
        if self.owned:
            self.ray.shutdown()


def _pool_init() -> None:
    _limit_threads(1)


class PoolEngine(_Engine):
    """A ``concurrent.futures.ProcessPoolExecutor`` (spawned processes). A worker that dies
    breaks the pool: the tasks in flight come back failed and a new pool takes the next ones."""

    def __init__(self, workers: int, reason: str) -> None:
        self.workers = workers
        self.pool = self._new_pool()
        self.futures: dict[cf.Future, Task] = {}
        self.label = f"process pool of {workers} worker{'s' * (workers != 1)} ({reason})"

    def _new_pool(self) -> cf.ProcessPoolExecutor:
        return cf.ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"),
                                      initializer=_pool_init)

    def submit(self, task: Task) -> None:
        try:
            fut = self.pool.submit(run_task, task)
        except cf.process.BrokenProcessPool:
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.pool = self._new_pool()
            fut = self.pool.submit(run_task, task)
        self.futures[fut] = task

    def pending(self) -> int:
        return len(self.futures)

    def finished(self) -> Iterator[tuple[Task, dict[str, Any]]]:
        done, _ = cf.wait(list(self.futures), return_when=cf.FIRST_COMPLETED)
        broken = False
        for fut in done:
            task = self.futures.pop(fut)
            try:
                result = fut.result()
            except cf.process.BrokenProcessPool:
                broken = True
                result = {"status": "failed", "attempt": task.attempt,
                          "error": "BrokenProcessPool: a worker process died while this task was in flight"}
            yield task, result
        if broken:
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.pool = self._new_pool()

    def close(self, cancel: bool = False) -> None:
        self.pool.shutdown(wait=True, cancel_futures=cancel)


def make_engine(opts: BatchOptions) -> _Engine:
    """Ray when wanted and installed, else the process pool (the label says which and why)."""
    if not opts.use_ray:
        if opts.address:
            raise InputError("--address names a Ray cluster; it cannot go with --no-ray")
        return PoolEngine(opts.workers, "--no-ray")
    try:
        import ray  # noqa: F401
    except ImportError:
        if opts.address:
            raise InputError(f"--address {opts.address}: Ray is not installed "
                             f"(pip install 'da4ad-fusion[fleet]')") from None
        return PoolEngine(opts.workers, "Ray is not installed")
    return RayEngine(opts.workers, opts.address)


# --------------------------------------------------------------------------- the driver

def _previous_hashes(path: Path) -> dict[str, tuple[int, int, str]]:
    """log -> (size, mtime_ns, sha256) from an earlier fleet.json in the same folder."""
    try:
        data = json.loads(path.read_text())
        return {e["log"]: (int(e["size"]), int(e["mtime_ns"]), str(e["log_sha256"]))
                for e in data.get("logs", []) if e.get("log_sha256")}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return {}


def remove_stale_temps(out_dir: Path) -> list[Path]:
    """Remove the temporary task folders in ``out_dir`` (the caller holds its lock, so no live
    task of another run owns one); returns what was removed."""
    removed = []
    for entry in os.scandir(out_dir):
        parsed = parse_temp_name(entry.name)
        if parsed is not None and entry.is_dir(follow_symlinks=False):
            shutil.rmtree(entry.path, ignore_errors=True)
            removed.append(Path(entry.path))
    return removed


def _parse_fault(logs: Sequence[Path]) -> dict[str, str]:
    """log -> fault hook from ``DA4AD_BATCH_FAULT`` (module docstring)."""
    spec = os.environ.get(FAULT_ENV, "")
    if not spec:
        return {}
    kind, _, rest = spec.partition(":")
    needle, _, path = rest.partition(":")
    if kind not in ("fail_once", "hang") or not needle or (kind == "hang" and not path):
        raise InputError(f"{FAULT_ENV}={spec!r}: expected fail_once:SUBSTRING or hang:SUBSTRING:PIDFILE")
    return {str(p): f"{kind}:{path}" for p in logs if needle in str(p)}


class Fleet:
    """The fleet's entries and fleet.json (rewritten as tasks finish, at most every few s)."""

    def __init__(self, opts: BatchOptions, logs: Sequence[str | Path], inputs: dict[str, Any], digest: str,
                 engine: str) -> None:
        self.opts, self.inputs, self.digest, self.engine = opts, inputs, digest, engine
        self.entries = {str(p): Entry(str(p)) for p in logs}
        self.t0 = time.perf_counter()
        self.started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        self._written = 0.0
        self.extra: dict[str, Any] = {}  # more top-level fields of fleet.json (build-map: its map)

    def apply(self, log_path: str, result: dict[str, Any]) -> None:
        e = self.entries[log_path]
        for k in ("name", "key", "log_sha256", "size", "mtime_ns", "wall_s", "host", "pid", "log_faults"):
            if k in result:
                setattr(e, k, result[k])
        e.attempts = max(e.attempts, int(result.get("attempt", 1)))
        if result["status"] == "failed":
            e.errors.append(result.get("error", ""))

    def finish(self, log_path: str, status: Status) -> None:
        e = self.entries[log_path]
        e.status = status
        e.error = e.errors[-1] if status == "failed" and e.errors else ""

    def counts(self) -> dict[str, int]:
        c = {s: sum(e.status == s for e in self.entries.values()) for s in ("done", "skipped", "failed")}
        return {**c, "total": len(self.entries), "unfinished": sum(e.status is None for e in self.entries.values())}

    def data(self) -> dict[str, Any]:
        return {"version": FLEET_VERSION, "command": self.opts.command, "engine": self.engine,
                "workers": self.opts.workers, "address": self.opts.address,
                "max_retries": self.opts.max_retries, "started": self.started,
                "wall_s": time.perf_counter() - self.t0, "inputs": self.inputs, "inputs_digest": self.digest,
                "counts": self.counts(), "logs": [asdict(e) for e in self.entries.values()], **self.extra}

    def write(self, force: bool = False) -> Path:
        path = self.opts.out_dir / FLEET_JSON
        if force or time.perf_counter() - self._written > _REWRITE_S:
            atomic_write_json(path, self.data())
            self._written = time.perf_counter()
        return path


def _check(opts: BatchOptions) -> None:
    if opts.command not in COMMANDS:
        raise InputError(f"batch: unknown command {opts.command!r}; known: {', '.join(COMMANDS)}")
    if opts.command in NEEDS_MAP and opts.map_path is None:
        raise InputError(f"batch {opts.command} needs --map (a map database)")
    if opts.command == "build-map" and opts.map_path is not None:
        raise InputError(f"batch build-map takes no --map: it writes {MAP_DB} into --out")
    for flag, path in (("--map", opts.map_path), ("--config", opts.config), ("--weights", opts.weights),
                       ("--compare", opts.compare)):
        if path is not None and not Path(path).is_file():
            raise InputError(f"{path}: no such file ({flag})")
    if opts.workers < 1 or opts.max_retries < 0:
        raise InputError(f"batch: --workers must be >= 1 and --max-retries >= 0 "
                         f"(got {opts.workers}, {opts.max_retries})")


def _resolved(opts: BatchOptions) -> BatchOptions:
    """The options with absolute paths (the workers may run elsewhere)."""
    return replace(opts, out_dir=Path(opts.out_dir).resolve(),
                   map_path=None if opts.map_path is None else Path(opts.map_path).resolve(),
                   config=None if opts.config is None else Path(opts.config).resolve(),
                   weights=None if opts.weights is None else Path(opts.weights).resolve())


def _make_out_dir(folder: Path) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OutputError(f"{folder}: cannot create the output folder: {err.strerror}") from None


def _run_tasks(engine: _Engine, tasks: Iterable[Task], fleet: Fleet, opts: BatchOptions, bar: Any) -> bool:
    """Submit ``tasks``, resubmit a failed one up to ``max_retries`` times, record every result
    in ``fleet`` (fleet.json rewritten as they finish); closes the bar and the engine. Returns
    whether SIGINT stopped it (the unfinished entries are then failed)."""
    interrupted = False
    try:
        for task in tasks:
            engine.submit(task)
        while engine.pending():
            for task, result in engine.finished():
                fleet.apply(task.log, result)
                if result["status"] == "failed" and task.attempt <= opts.max_retries:
                    log.info("%s: attempt %d failed (%s); retrying", task.log, task.attempt, result.get("error"))
                    engine.submit(replace(task, attempt=task.attempt + 1))
                    continue
                fleet.finish(task.log, result["status"])
                bar.update(1)
            fleet.write()
    except KeyboardInterrupt:
        interrupted = True
        for e in fleet.entries.values():
            if e.status is None:
                e.errors.append("interrupted (SIGINT) before the task finished")
                fleet.finish(e.log, "failed")
    finally:
        bar.close()
        engine.close(cancel=interrupted)
    return interrupted


def _log_hashes(logs: Sequence[Path], plan_file: Path) -> list[str]:
    """The logs' SHA-256, reused from an earlier plan.json while a log's size and modification
    time are unchanged."""
    known: dict[str, Any] = {}
    try:
        known = {d["log"]: d for d in json.loads(plan_file.read_text()).get("log_files", [])}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        pass
    out = []
    for p in logs:
        st, k = p.stat(), known.get(str(p)) or {}
        same = (k.get("size"), k.get("mtime_ns")) == (st.st_size, st.st_mtime_ns) and k.get("sha256")
        out.append(str(k["sha256"]) if same else content_sha256(p))
    return out


def run_build_map(items: Sequence[str | Path], opts: BatchOptions,
                  say: Callable[[str], None] = print) -> dict[str, Any]:
    """``batch build-map``: the mapping drives ``items`` name as one map, built in square tiles
    of ``opts.tile_size_m`` (one task each) and merged into ``DIR/map.db``
    (:mod:`da4ad.visual_meas.tiles`). The plan (the drives' map frames) is made here once and
    kept in ``DIR/plan.json`` under its key; each tile's folder is keyed by its logs' hashes, its
    frames and the inputs; the map is merged only from a complete set of tiles (a failed tile:
    no map, exit status 1) and kept on a rerun whose tiles are the same. Returns fleet.json's
    data (its entries are the tiles; ``map`` says what became of the map)."""
    from tqdm import tqdm

    from da4ad.visual_meas.config import load_mapping_config
    from da4ad.visual_meas.mapdb import MapDB
    from da4ad.visual_meas.mapping import read_report
    from da4ad.visual_meas.tiles import MapPlan, assign_tiles, merge_tiles, plan_key, plan_map, tile_name

    _check(opts)
    if not opts.tile_size_m > 0:
        raise InputError(f"batch build-map: --tile-size must be > 0 m (got {opts.tile_size_m})")
    t0 = time.perf_counter()
    logs = collect_logs(items, opts.command)
    opts = _resolved(opts)
    conf = load_mapping_config(opts.config)
    digest, inputs = inputs_digest(opts)
    _make_out_dir(opts.out_dir)
    with FolderLock(opts.out_dir):
        stale = remove_stale_temps(opts.out_dir)
        if stale:
            log.warning("%s: removed %d unfinished tile folder(s) of an earlier run", opts.out_dir, len(stale))
        plan_file = opts.out_dir / PLAN_JSON
        hashes = _log_hashes(logs, plan_file)
        pkey = plan_key({"logs": hashes, "config_sha256": inputs["config_sha256"], "version": __version__})
        try:
            old = json.loads(plan_file.read_text())
            plan = MapPlan.from_dict(old["plan"]) if old.get("key") == pkey else None
        except (OSError, ValueError, KeyError, TypeError):
            plan = None
        t = time.perf_counter()
        if plan is None or plan.logs != [str(p) for p in logs]:
            plan = plan_map(conf, logs)
        plan_s = time.perf_counter() - t
        atomic_write_json(plan_file, {"key": pkey, "plan": plan.as_dict(), "log_files": [
            {"log": str(p), "size": p.stat().st_size, "mtime_ns": p.stat().st_mtime_ns, "sha256": h}
            for p, h in zip(logs, hashes)]})
        tiles = assign_tiles(plan.frames, opts.tile_size_m)
        names = [tile_name(t) for t in tiles]
        faults = _parse_fault([Path(n) for n in names])
        tasks = []
        for name, frames in zip(names, tiles.values()):
            spec: dict[str, Any] = {"logs": plan.logs, "frames": [[f.index, f.drive, f.stamp_ns, f.x, f.y] for f in frames]}
            spec["key"] = plan_key({**spec, "log_sha256": hashes, "inputs": digest})
            tasks.append(Task(opts.command, name, str(opts.out_dir), None,
                              None if opts.weights is None else str(opts.weights),
                              None if opts.config is None else str(opts.config), digest, fault=faults.get(name, ""),
                              tile=spec))
        engine = make_engine(opts)
        say(f"batch build-map: {len(logs)} log(s), {len(plan.frames)} map frames in {len(tasks)} tiles of "
            f"{opts.tile_size_m:g} m on {engine.label}")
        fleet = Fleet(opts, names, inputs, digest, engine.label)
        bar = tqdm(total=len(tasks), desc="batch build-map", unit="tile", disable=not opts.progress,
                   dynamic_ncols=True)
        todo = []
        for task in tasks:  # a tile whose keyed folder is complete is not submitted
            assert task.tile is not None
            folder = opts.out_dir / folder_name(task.log, task.tile["key"])
            if is_complete(folder):
                fleet.apply(task.log, {"status": "skipped", "name": folder.name, "key": task.tile["key"],
                                       "attempt": 0, **completed_fields(folder)})
                fleet.finish(task.log, "skipped")
                bar.update(1)
            else:
                todo.append(task)
        interrupted = _run_tasks(engine, todo, fleet, opts, bar)
        remove_stale_temps(opts.out_dir)
        out = opts.out_dir / MAP_DB
        mkey = plan_key({"tiles": sorted(t.tile["key"] for t in tasks if t.tile)})
        result: dict[str, Any] = {"path": str(out), "frames": len(plan.frames), "tiles": len(tasks),
                                  "tile_size_m": opts.tile_size_m, "key": mkey, "plan_s": plan_s}
        failed = [e for e in fleet.entries.values() if e.status == "failed"]
        if failed or interrupted:
            result.update(status="failed", error=f"{len(failed)} of {len(tasks)} tiles failed: no map written")
        else:
            try:
                with MapDB.open(out) as db:
                    kept = db.meta.get("complete") and (db.meta.get("tiles") or {}).get("key") == mkey
            except Da4adError:
                kept = False
            t = time.perf_counter()
            if kept:
                result["status"] = "kept"
            else:
                try:
                    merge_tiles(plan, [opts.out_dir / fleet.entries[n].name / RESULT_FILE["build-map"] for n in names],
                                out, conf, opts.weights, run={"tile_size_m": opts.tile_size_m, "tiles": len(tasks),
                                                              "key": mkey, "engine": engine.label,
                                                              "wall_s": time.perf_counter() - t0})
                    result["status"] = "merged"
                except Da4adError as err:
                    result.update(status="failed", error=_one_line(err))
            result["merge_s"] = time.perf_counter() - t
        fleet.extra["map"] = result
        path = fleet.write(force=True)
        data = fleet.data()
    _say_counts(data, say, " tiles", str(path))
    say(read_report(out).text() if result["status"] in ("merged", "kept") else f"map: {result['error']}")
    if interrupted:
        raise KeyboardInterrupt
    return data


def run_batch(items: Sequence[str | Path], opts: BatchOptions,
              say: Callable[[str], None] = print) -> dict[str, Any]:
    """Run ``opts.command`` over the logs ``items`` name (:func:`collect_logs`) into
    ``opts.out_dir``; returns fleet.json's data (also written there, with the fleet report)."""
    from tqdm import tqdm

    if opts.command == "build-map":
        return run_build_map(items, opts, say)
    _check(opts)
    logs = collect_logs(items, opts.command)
    opts = _resolved(opts)
    digest, inputs = inputs_digest(opts)
    faults = _parse_fault(logs)
    _make_out_dir(opts.out_dir)
    with FolderLock(opts.out_dir):
        stale = remove_stale_temps(opts.out_dir)
        if stale:
            log.warning("%s: removed %d unfinished task folder(s) of an earlier run", opts.out_dir, len(stale))
        known = _previous_hashes(opts.out_dir / FLEET_JSON)
        engine = make_engine(opts)
        say(f"batch {opts.command}: {len(logs)} logs on {engine.label}")
        fleet = Fleet(opts, logs, inputs, digest, engine.label)
        bar = tqdm(total=len(logs), desc=f"batch {opts.command}", unit="log", disable=not opts.progress,
                   dynamic_ncols=True)

        def tasks() -> Iterator[Task]:
            """The logs' tasks; a log whose keyed folder is complete is recorded as skipped instead."""
            for path in logs:
                task = Task(opts.command, str(path), str(opts.out_dir),
                            None if opts.map_path is None else str(opts.map_path),
                            None if opts.weights is None else str(opts.weights),
                            None if opts.config is None else str(opts.config), digest,
                            fault=faults.get(str(path), ""))
                prev = known.get(str(path)) if path.is_file() else None  # a data folder: hashed anew
                st = path.stat()
                if prev is not None and prev[:2] == (st.st_size, st.st_mtime_ns):
                    key = task_key(prev[2], digest)
                    folder = opts.out_dir / folder_name(path, key)
                    if is_complete(folder):
                        fleet.apply(str(path), {"status": "skipped", "name": folder.name, "key": key,
                                                "log_sha256": prev[2], "size": st.st_size,
                                                "mtime_ns": st.st_mtime_ns, "attempt": 0,
                                                **completed_fields(folder)})
                        fleet.finish(str(path), "skipped")
                        bar.update(1)
                        continue
                    task = replace(task, log_sha256=prev[2])
                yield task

        interrupted = _run_tasks(engine, tasks(), fleet, opts, bar)
        remove_stale_temps(opts.out_dir)  # of attempts whose worker was killed
        path = fleet.write(force=True)
        data = fleet.data()
        from da4ad.fleet_report import write_fleet_report

        report = write_fleet_report(opts.out_dir, data, compare_to=opts.compare)
    _say_counts(data, say, "", f"{path} and {report}")
    if interrupted:
        raise KeyboardInterrupt
    return data


def _say_counts(data: dict[str, Any], say: Callable[[str], None], unit: str, written: str) -> None:
    """The run's counts on one line, then a line per failed entry."""
    c = data["counts"]
    say(f"{c['done']} done, {c['skipped']} skipped, {c['failed']} failed of {c['total']}{unit} "
        f"in {data['wall_s']:.1f} s: {written}")
    for e in data["logs"]:
        if e["status"] == "failed":
            say(f"failed: {e['error'] if e['log'] in e['error'] else e['log'] + ': ' + e['error']}")
