"""The one output discipline: every file the project writes goes through this module.

Files. :class:`AtomicFile` writes under a unique temporary name in the target folder
(``.{name}.{pid}.{token}.partial``), then flushes, fsyncs the file, renames it to the final name
and fsyncs the folder. A reader therefore sees either no file or a whole one under the final name:
an exception (Ctrl-C included) removes the temporary file, a hard kill (SIGKILL, power loss)
leaves only the hidden temporary file, never a truncated or 0-byte file under the final name. The
helpers :func:`atomic_write_bytes`, :func:`atomic_write_text`, :func:`atomic_write_json`,
:func:`atomic_copy` and :func:`atomic_path` (for libraries that write by file name: matplotlib,
SQLite, safetensors) are thin wrappers of it.

Folders. :class:`OutputSet` is the transaction of one run that writes several files into one
folder (a replay's fused.mcap, fused.tum, metrics.json, plots ...):

- it locks the folder (:class:`FolderLock`: ``.da4ad.lock`` holding the holder's pid, host,
  command and start time, taken with ``fcntl.flock``; O_EXCL where the file system has no
  flock). A second run into the same folder is refused with one line naming the holder; the lock
  of a run that died (the kernel drops a flock with its process) is taken over with a warning.
- every file of the run is staged under its temporary name and renamed into place only when the
  run commits, as one set: the commit first writes a journal (``.da4ad.commit.json``: which
  temporary file becomes which name, which files of the earlier run go), then renames, removes the
  earlier run's files that the new set does not have (those its manifest lists, and the set's
  ``owned`` names), writes the manifest (``.da4ad.outputs.json``: files, complete, reason) and
  removes the journal. A run killed inside those renames leaves the journal, and the next run
  that takes the folder completes that commit before it starts: the folder then holds the
  complete new set. A run that fails (an exception other than Ctrl-C, before it commits) removes
  what it staged: the earlier run's files stay as they were, as one set. A run killed before it
  commits leaves only hidden temporary files, which the next run removes.
- an interrupted run commits what it has, marked incomplete (``commit(complete=False, reason)``),
  and the caller marks the files themselves (MCAP metadata, metrics.json) the same way.

Ctrl-C. :data:`SIGINT_GUARD` defers a KeyboardInterrupt that lands inside a critical section
(a write that must not be cut in two, a commit) to the end of that section; outside one, Ctrl-C
raises at once as usual. A noted section (:func:`sigint_noted`: a run's closing stage, where
metrics and reports must still be written) only records a Ctrl-C, and an interruptible stretch
inside it (``SIGINT_GUARD.interruptible()``: the processing, the plots) raises at once again.
Only the main thread installs the handler (Python runs signal handlers there).

SIGTERM. :func:`handle_sigterm` (the CLI installs it for the length of a command) routes SIGTERM
into the same guard: it is deferred, noted or raised as a KeyboardInterrupt exactly as Ctrl-C,
so a terminated run closes its outputs valid or marks them incomplete. :func:`interrupt_name`
says which signal the latest interruption was ("SIGINT" or "SIGTERM") for messages and
reasons, :func:`interrupt_exit_code` the exit status it calls for (130 or 143).

Errors. Every OS failure (no space, file too large, no permission, a read-only file system) is an
:class:`~da4ad.io.errors.OutputError` with one line naming the file; no partial file is left under
a final name.
"""

from __future__ import annotations

import errno
import fcntl
import json
import logging
import os
import re
import secrets
import shlex
import shutil
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from types import FrameType, TracebackType
from typing import IO, Any

from .errors import InputError, OutputError

log = logging.getLogger(__name__)

PARTIAL_SUFFIX = ".partial"
# our temporary names, and the side files SQLite keeps beside one (a map being built)
_TEMP_RE = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)\.(?P<token>[0-9a-f]{8})\.partial"
                      r"(?:-journal|-wal|-shm)?$")


# --------------------------------------------------------------------------- deferred SIGINT

class SigintNote:
    """Set by :meth:`_SigintGuard.noted`: whether a Ctrl-C came during the section."""

    def __init__(self) -> None:
        self.received = False


class _SigintGuard:
    """Process-wide: while any user holds it, Ctrl-C inside a critical section is deferred to the
    end of that section; inside a noted section it is only recorded; inside an interruptible
    section (nested in either) it raises at once. Reference counted so several open writers and
    sets share one handler."""

    def __init__(self) -> None:
        self._users = 0
        self._depth = 0
        self._pending = False
        self.signal: int = signal.SIGINT  # the latest interruption's signal
        self._notes: list[SigintNote] = []
        self._previous: Any = None
        self._lock = threading.Lock()

    def acquire(self) -> bool:
        """Install the handler (first user, main thread only); True when this call counts as a
        user (then :meth:`release` once)."""
        if threading.current_thread() is not threading.main_thread():
            return False
        with self._lock:
            if self._users == 0:
                self._previous = signal.getsignal(signal.SIGINT)
                signal.signal(signal.SIGINT, self._handler)
            self._users += 1
        return True

    def release(self) -> None:
        with self._lock:
            self._users -= 1
            if self._users == 0:
                signal.signal(signal.SIGINT, self._previous
                              if self._previous is not None else signal.default_int_handler)
                self._previous = None

    def _handler(self, signum: int, frame: FrameType | None) -> None:
        self.signal = signum
        if self._depth > 0:
            self._pending = True
            for note in self._notes:
                note.received = True
            return
        if signum != signal.SIGINT:  # SIGTERM (handle_sigterm): an interrupt like Ctrl-C
            raise KeyboardInterrupt
        previous = self._previous
        if callable(previous):
            previous(signum, frame)
        elif previous != signal.SIG_IGN:
            raise KeyboardInterrupt

    @contextmanager
    def critical(self) -> Iterator[None]:
        """A section a Ctrl-C must not cut in two; the interrupt is raised after it (only where
        the handler is installed: hold :meth:`acquire` or use :func:`deferred_sigint`)."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        self._depth += 1
        try:
            yield
        finally:
            self._depth -= 1
        if self._depth == 0 and self._pending:
            self._pending = False
            raise KeyboardInterrupt

    @contextmanager
    def noted(self) -> Iterator[SigintNote]:
        """A section a Ctrl-C never leaves: it is recorded in the yielded note (and in every
        enclosing note) instead of raised; an enclosing critical section still raises it."""
        note = SigintNote()
        if threading.current_thread() is not threading.main_thread():
            yield note
            return
        self._depth += 1
        self._notes.append(note)
        try:
            yield note
        finally:
            self._notes.remove(note)
            self._depth -= 1
            if self._depth == 0:
                self._pending = False  # consumed by the note

    @contextmanager
    def interruptible(self) -> Iterator[None]:
        """Inside a noted or critical section: a stretch where Ctrl-C raises KeyboardInterrupt at
        once (and at entry, when one is pending); critical sections nested in it still defer."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        depth, notes = self._depth, self._notes
        self._depth, self._notes = 0, []
        try:
            if self._pending:
                self._pending = False
                raise KeyboardInterrupt
            yield
        finally:
            self._depth, self._notes = depth, notes


SIGINT_GUARD = _SigintGuard()


@contextmanager
def handle_sigterm() -> Iterator[None]:
    """For the block (main thread only; elsewhere a no-op): SIGTERM goes through
    :data:`SIGINT_GUARD` as Ctrl-C does (deferred inside a critical section, noted inside a noted
    one, else a KeyboardInterrupt at once); the earlier SIGTERM handler is restored after it. A
    SIGTERM the process ignores stays ignored."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.getsignal(signal.SIGTERM)
    if previous == signal.SIG_IGN:
        yield
        return
    SIGINT_GUARD.signal = signal.SIGINT
    signal.signal(signal.SIGTERM, SIGINT_GUARD._handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)


def interrupt_name() -> str:
    """The latest interruption's signal: "SIGTERM" or "SIGINT" (Ctrl-C)."""
    return "SIGTERM" if SIGINT_GUARD.signal == signal.SIGTERM else "SIGINT"


def interrupt_exit_code() -> int:
    """The exit status of a command the latest interruption stopped: 128 + the signal (130 for
    SIGINT, 143 for SIGTERM)."""
    return 128 + int(SIGINT_GUARD.signal)


@contextmanager
def deferred_sigint() -> Iterator[None]:
    """A critical section with the handler installed for its duration: a Ctrl-C inside it is
    raised as KeyboardInterrupt when it ends."""
    guarded = SIGINT_GUARD.acquire()
    try:
        with SIGINT_GUARD.critical():
            yield
    finally:
        if guarded:
            SIGINT_GUARD.release()


@contextmanager
def sigint_noted() -> Iterator[SigintNote]:
    """A noted section (:meth:`_SigintGuard.noted`) with the handler installed for its
    duration: a Ctrl-C inside it sets ``note.received`` and raises nothing."""
    guarded = SIGINT_GUARD.acquire()
    try:
        with SIGINT_GUARD.noted() as note:
            yield note
    finally:
        if guarded:
            SIGINT_GUARD.release()


# --------------------------------------------------------------------------- helpers

def output_error(path: str | Path, what: str, err: OSError) -> OutputError:
    """The one-line OutputError of an OS failure on ``path`` (``what``: e.g. "write")."""
    reason = err.strerror or str(err) or type(err).__name__
    if err.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
        reason += " (out of disk space or over a file size limit)"
    return OutputError(f"{path}: cannot {what}: {reason}")


def temp_path_for(final: str | Path) -> Path:
    """A unique temporary name beside ``final``: ``.{name}.{pid}.{token}.partial``."""
    final = Path(final)
    return final.with_name(f".{final.name}.{os.getpid()}.{secrets.token_hex(4)}{PARTIAL_SUFFIX}")


def parse_temp_name(name: str) -> tuple[str, int] | None:
    """(final name, writer pid) of one of our temporary names, else None."""
    m = _TEMP_RE.match(name)
    return None if m is None else (m["name"], int(m["pid"]))


def fsync_dir(folder: str | Path) -> None:
    """fsync a folder (so a rename in it survives a power loss); file systems that cannot
    fsync a folder are skipped."""
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError as err:
        raise output_error(folder, "open the folder", err) from None
    try:
        os.fsync(fd)
    except OSError as err:
        if err.errno not in (errno.EINVAL, errno.ENOTSUP, errno.EBADF, errno.EPERM):
            raise output_error(folder, "sync the folder", err) from None
    finally:
        os.close(fd)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_temps(final: str | Path, any_pid: bool = False) -> list[Path]:
    """Remove our temporary files of ``final`` left by writers that died (their pid is not
    running here; every pid with ``any_pid``, for a caller holding the folder's lock). Returns
    what was removed."""
    final = Path(final)
    removed: list[Path] = []
    try:
        entries = list(os.scandir(final.parent))
    except FileNotFoundError:
        return removed
    except OSError as err:
        raise output_error(final.parent, "list the folder", err) from None
    for entry in entries:
        parsed = parse_temp_name(entry.name)
        if parsed is None or parsed[0] != final.name or not entry.is_file(follow_symlinks=False):
            continue
        if not any_pid and (parsed[1] == os.getpid() or _pid_alive(parsed[1])):
            continue
        try:
            os.unlink(entry.path)
            removed.append(Path(entry.path))
        except FileNotFoundError:
            pass
        except OSError as err:
            raise output_error(entry.path, "remove a stale temporary file", err) from None
    return removed


def default_command() -> str:
    """This process's command line, for lock files and manifests."""
    argv = list(sys.argv) or ["python"]
    argv[0] = Path(argv[0]).name
    return " ".join(shlex.quote(a) for a in argv)


# --------------------------------------------------------------------------- one file

class AtomicFile:
    """One output file written under a unique temporary name in its folder and renamed to the
    final name by :meth:`commit` (after flush + fsync; the folder is fsynced after the rename).

    ``mode``: "wb" (binary) or "w" (text, with ``encoding`` / ``newline``): :attr:`file` is the
    open stream; None: nothing is opened and a library writes :attr:`temp_path` by name (commit
    then fsyncs what it wrote). Used as a context manager it commits when the block ends normally
    and removes the temporary file when the block is left by an exception (Ctrl-C included).

    Inside an :class:`OutputSet`, get one from :meth:`OutputSet.open`: commit then stages the file
    and the set renames it at its own commit.
    """

    def __init__(self, path: str | Path, mode: str | None = "wb", *, encoding: str | None = None,
                 newline: str | None = None,
                 on_commit: Callable[["AtomicFile"], None] | None = None) -> None:
        if mode not in ("wb", "w", None):
            raise InputError(f"{path}: AtomicFile mode must be 'wb', 'w' or None, got {mode!r}")
        self.path = Path(path)
        self.temp_path = temp_path_for(self.path)
        self.state = "open"  # open -> finished -> committed | aborted
        self._on_commit = on_commit
        self.file: IO[Any] | None = None
        if mode is not None:
            try:
                self.file = open(self.temp_path, mode.replace("w", "x"),  # noqa: SIM115
                                 encoding=encoding if "b" not in mode else None,
                                 newline=newline if "b" not in mode else None)
            except OSError as err:
                raise output_error(self.temp_path, "create", err) from None

    def __enter__(self) -> "AtomicFile":
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()

    def write(self, data: Any) -> int:
        """Write to the stream; an OS failure aborts the file and is an OutputError."""
        if self.file is None or self.state != "open":
            raise OutputError(f"{self.path}: write after the file was closed")
        try:
            return self.file.write(data)
        except OSError as err:
            self.abort()
            raise output_error(self.path, "write", err) from None

    def fail(self, err: OSError, what: str = "write") -> OutputError:
        """Abort after an OS failure the caller met while writing :attr:`file`; returns the
        OutputError to raise."""
        self.abort()
        return output_error(self.path, what, err)

    def finish(self) -> None:
        """Flush and fsync the data under the temporary name and close it (idempotent)."""
        if self.state != "open":
            return
        try:
            if self.file is not None:
                self.file.flush()
                os.fsync(self.file.fileno())
                self.file.close()
            else:
                fd = os.open(self.temp_path, os.O_RDONLY)
                try:
                    os.fsync(fd)
                finally:
                    os.close(fd)
        except FileNotFoundError:
            self.abort()
            raise OutputError(f"{self.path}: nothing was written (no {self.temp_path.name})") from None
        except OSError as err:
            raise self.fail(err, "finish") from None
        self.state = "finished"

    def commit(self) -> Path:
        """Finish, then rename to the final name (or stage it in the owning set). Returns the
        final path."""
        if self.state == "committed":
            return self.path
        if self.state == "aborted":
            raise OutputError(f"{self.path}: cannot commit a file that was abandoned")
        self.finish()
        if self._on_commit is not None:
            self._on_commit(self)
        else:
            try:
                os.replace(self.temp_path, self.path)
            except OSError as err:
                raise self.fail(err, "rename into place") from None
            fsync_dir(self.path.parent)
        self.state = "committed"
        return self.path

    def abort(self) -> None:
        """Close and remove the temporary file (idempotent; never raises for a missing file)."""
        if self.state in ("aborted", "committed"):
            return
        self.state = "aborted"
        if self.file is not None:
            try:
                self.file.close()
            except OSError:
                pass  # a failed flush of data we discard anyway
        try:
            os.unlink(self.temp_path)
        except FileNotFoundError:
            pass
        except OSError as err:
            log.warning("%s: cannot remove %s: %s", self.path, self.temp_path.name, err.strerror)


def as_atomic(target: "str | Path | AtomicFile", mode: str = "wb", *, encoding: str | None = None,
              newline: str | None = None) -> AtomicFile:
    """``target`` itself when it is an open AtomicFile (e.g. staged in an OutputSet), else a new
    AtomicFile for that final path."""
    if isinstance(target, AtomicFile):
        if target.file is None or target.state != "open":
            raise InputError(f"{target.path}: expected an open AtomicFile (mode {mode!r})")
        return target
    return AtomicFile(target, mode, encoding=encoding, newline=newline)


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns ``path``."""
    with AtomicFile(path, "wb") as f:
        f.write(data)
    return Path(path)


def atomic_write_text(path: str | Path, text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically; returns ``path``."""
    return atomic_write_bytes(path, text.encode(encoding))


def atomic_write_json(path: str | Path, data: Any, indent: int | None = 2,
                      default: Callable[[Any], Any] | None = None) -> Path:
    """Write ``data`` as JSON (``allow_nan=False``: NaN is not JSON) to ``path`` atomically."""
    return atomic_write_text(path, json_text(data, indent, default))


def json_text(data: Any, indent: int | None = 2, default: Callable[[Any], Any] | None = None
              ) -> str:
    """The JSON text every JSON output gets: ``allow_nan=False`` (NaN is not JSON), a final
    newline."""
    return json.dumps(data, indent=indent, default=default, allow_nan=False) + "\n"


def atomic_copy(src: str | Path, dst: str | Path) -> Path:
    """Copy ``src`` to ``dst`` atomically; returns ``dst``."""
    with atomic_path(dst) as tmp:
        try:
            shutil.copyfile(src, tmp)
        except OSError as err:
            raise output_error(dst, f"copy {src}", err) from None
    return Path(dst)


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """For a library that writes a file by name: yields a unique temporary path beside ``path``;
    when the block ends normally the file written there is fsynced and renamed to ``path``, when
    it is left by an exception the file is removed."""
    with AtomicFile(path, None) as f:
        try:
            yield f.temp_path
        except OSError as err:
            raise f.fail(err) from None


# --------------------------------------------------------------------------- folder lock

class FolderLock:
    """An exclusive lock on an output folder: the file ``folder/name`` holding the holder's pid,
    host, command and start time (JSON), locked with ``fcntl.flock`` (created with O_EXCL where
    the file system has no flock). :meth:`acquire` refuses a folder another live run holds with an
    OutputError naming that run; the lock of a run that died is taken over with a warning."""

    def __init__(self, folder: str | Path, name: str = ".da4ad.lock", command: str | None = None
                 ) -> None:
        self.folder = Path(folder)
        self.path = self.folder / name
        self.command = command or default_command()
        self._fd: int | None = None
        self._exclusive_file = False  # the O_EXCL fallback

    @property
    def held(self) -> bool:
        return self._fd is not None

    def holder(self) -> dict[str, Any]:
        """What this process writes into the lock file."""
        return {"pid": os.getpid(), "host": socket.gethostname(), "command": self.command,
                "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}

    @staticmethod
    def describe(holder: dict[str, Any] | None) -> str:
        if not holder:
            return "a run that left no details"
        return (f"pid {holder.get('pid', '?')} on {holder.get('host', '?')} since "
                f"{holder.get('started', '?')}: {holder.get('command', '?')}")

    def _refuse(self, holder: dict[str, Any] | None) -> OutputError:
        return OutputError(f"{self.folder}: output folder in use by another run "
                           f"({self.describe(holder)}); wait for it to end or choose another "
                           f"output folder")

    def acquire(self) -> None:
        if self.held:
            return
        for _ in range(50):  # a holder releasing between our open and our flock: try again
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
            except OSError as err:
                raise output_error(self.path, "create the lock file", err) from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as err:
                holder = _read_json_fd(fd)
                os.close(fd)
                if err.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    raise self._refuse(holder) from None
                if err.errno in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL):
                    self._acquire_exclusive()
                    return
                raise output_error(self.path, "lock", err) from None
            try:
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if not same:  # the previous holder removed the file we locked: lock the new one
                os.close(fd)
                continue
            self._fd = fd
            self._take_over(_read_json_fd(fd))
            self._write_holder()
            return
        raise OutputError(f"{self.path}: cannot lock: the lock file keeps changing")

    def _acquire_exclusive(self) -> None:
        """No flock on this file system: the lock file itself, created with O_EXCL."""
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o644)
            except FileExistsError:
                holder = _read_json_path(self.path)
                alive = (holder is not None and holder.get("host") == socket.gethostname()
                         and isinstance(holder.get("pid"), int) and _pid_alive(holder["pid"]))
                if alive or (holder is not None and holder.get("host") != socket.gethostname()):
                    raise self._refuse(holder) from None
                self._take_over(holder)
                try:
                    os.unlink(self.path)
                except FileNotFoundError:
                    pass
                continue
            except OSError as err:
                raise output_error(self.path, "create the lock file", err) from None
            self._fd = fd
            self._exclusive_file = True
            self._write_holder()
            return
        raise OutputError(f"{self.path}: cannot lock: the lock file keeps changing")

    def _take_over(self, previous: dict[str, Any] | None) -> None:
        if previous:
            log.warning("%s: took over the stale lock of %s (that run ended without releasing "
                        "it)", self.folder, self.describe(previous))

    def _write_holder(self) -> None:
        assert self._fd is not None
        data = json.dumps(self.holder()).encode()
        try:
            os.ftruncate(self._fd, 0)
            os.pwrite(self._fd, data, 0)
            os.fsync(self._fd)
        except OSError as err:
            self.release()
            raise output_error(self.path, "write the lock file", err) from None

    def release(self) -> None:
        """Remove the lock file and drop the lock (idempotent)."""
        if self._fd is None:
            return
        try:
            os.unlink(self.path)
        except FileNotFoundError:
            pass
        except OSError as err:
            log.warning("%s: cannot remove the lock file: %s", self.path, err.strerror)
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> "FolderLock":
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def _read_json_fd(fd: int) -> dict[str, Any] | None:
    try:
        data = os.pread(fd, 1 << 16, 0)
        value = json.loads(data.decode()) if data else None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return value if isinstance(value, dict) else None


def _read_json_path(path: Path) -> dict[str, Any] | None:
    try:
        value = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return value if isinstance(value, dict) else None


# --------------------------------------------------------------------------- a run's set of files

class Outputs:
    """Where a run's files go, by name: :meth:`open` an AtomicFile, or use the helpers below.
    :class:`Folder` commits each file on its own; :class:`OutputSet` stages them for one commit."""

    folder: Path

    def open(self, name: str, mode: str | None = "wb", *, encoding: str | None = None,
             newline: str | None = None) -> AtomicFile:
        raise NotImplementedError

    def path(self, name: str) -> Path:
        """The final path of ``name`` in the folder."""
        if not _plain(name):
            raise InputError(f"{self.folder}: output name must be a plain file name without a "
                             f"leading dot, got {name!r}")
        return self.folder / name

    @contextmanager
    def temp_path(self, name: str) -> Iterator[Path]:
        """For a library that writes by file name: a temporary path committed as ``name`` when
        the block ends normally, removed when it is left by an exception."""
        with self.open(name, None) as f:
            try:
                yield f.temp_path
            except OSError as err:
                raise f.fail(err) from None

    def write_bytes(self, name: str, data: bytes) -> Path:
        with self.open(name, "wb") as f:
            f.write(data)
        return self.folder / name

    def write_text(self, name: str, text: str, encoding: str = "utf-8") -> Path:
        return self.write_bytes(name, text.encode(encoding))

    def write_json(self, name: str, data: Any, indent: int | None = 2,
                   default: Callable[[Any], Any] | None = None) -> Path:
        """JSON as :func:`json_text` writes it."""
        return self.write_text(name, json_text(data, indent, default))

    def copy(self, src: str | Path, name: str) -> Path:
        with self.temp_path(name) as tmp:
            shutil.copyfile(src, tmp)
        return self.folder / name


class Folder(Outputs):
    """A plain folder: every file is renamed into place when it is committed, on its own (no
    lock, no set). For library callers that hand a folder path."""

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)

    def open(self, name: str, mode: str | None = "wb", *, encoding: str | None = None,
             newline: str | None = None) -> AtomicFile:
        return AtomicFile(self.path(name), mode, encoding=encoding, newline=newline)


def as_outputs(out: "str | Path | Outputs") -> Outputs:
    """An Outputs for ``out``: itself, or a :class:`Folder` of a path."""
    return out if isinstance(out, Outputs) else Folder(out)


class OutputSet(Outputs):
    """The files one run writes into ``folder``, committed together (see the module docstring).

    Args:
        folder: the output folder (created on entry, with its parents).
        owned: every file name a run of this kind may write: at commit, any of them that the new
            set lacks is removed too (the earlier run's files, whatever wrote them), so the folder
            never holds a mix of two runs.
        label: prefix of the bookkeeping files ``.{label}.lock``, ``.{label}.commit.json`` and
            ``.{label}.outputs.json`` (several sets may share a folder under different labels).
        manifest: write ``.{label}.outputs.json`` (files, complete, reason, command, times).
        command: recorded in the lock and the manifest (default: this process's command line).

    Usage::

        with OutputSet(out, owned=["a.json", "b.png"]) as outputs:
            outputs.write_json("a.json", {...})
            with outputs.temp_path("b.png") as tmp:
                fig.savefig(tmp, format="png")
            outputs.commit(complete=not interrupted, reason="interrupted (SIGINT)")

    Leaving the block normally commits (complete) if :meth:`commit` was not called; leaving it
    by an exception before a commit discards what was staged (the earlier set stays).
    """

    def __init__(self, folder: str | Path, *, owned: Iterable[str] = (), label: str = "da4ad",
                 manifest: bool = True, command: str | None = None) -> None:
        self.folder = Path(folder)
        self.label = label
        self.command = command or default_command()
        self.owned = tuple(owned)
        self.lock = FolderLock(self.folder, f".{label}.lock", self.command)
        self.journal_path = self.folder / f".{label}.commit.json"
        self.manifest_path = self.folder / f".{label}.outputs.json"
        self.write_manifest = manifest
        self.committed = False
        self.started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        self._staged: dict[str, AtomicFile] = {}
        self._open: dict[str, list[AtomicFile]] = {}
        self._guarded = False
        self._entered = False
        self._created: list[Path] = []
        for name in self.owned:
            self._check_name(name)

    # -- lifetime

    def __enter__(self) -> "OutputSet":
        self._created = []  # folders this set creates (deepest first): removed again on abort
        parent = self.folder
        while not parent.exists() and parent != parent.parent:
            self._created.append(parent)
            parent = parent.parent
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise output_error(self.folder, "create the output folder", err) from None
        if not self.folder.is_dir():
            raise OutputError(f"{self.folder}: not a folder")
        self.lock.acquire()
        try:
            self._recover()
        except BaseException:
            self.lock.release()
            self._remove_created()
            raise
        self._guarded = SIGINT_GUARD.acquire()
        self._entered = True
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        try:
            if not self.committed:
                if exc_type is None:
                    self.commit()
                else:
                    self.abort()
        finally:
            self._close()
            if not self.committed:
                self._remove_created()

    def _close(self) -> None:
        if self._guarded:
            self._guarded = False
            SIGINT_GUARD.release()
        self.lock.release()
        self._entered = False

    def _remove_created(self) -> None:
        """A run that committed nothing leaves no folder it created (when they are empty)."""
        for folder in self._created:
            try:
                folder.rmdir()
            except OSError:
                return

    def _check_name(self, name: str) -> None:
        self.path(name)

    def _check_usable(self, name: str) -> None:
        if not self._entered:
            raise OutputError(f"{self.folder}: the output set is not open (use it in a with block)")
        if self.committed:
            raise OutputError(f"{self.folder / name}: the output set was already committed")
        self._check_name(name)

    # -- staging files

    def open(self, name: str, mode: str | None = "wb", *, encoding: str | None = None,
             newline: str | None = None) -> AtomicFile:
        """A staged file: write it, then :meth:`AtomicFile.commit` stages it (renamed into place
        at the set's commit); :meth:`AtomicFile.abort` drops it."""
        self._check_usable(name)
        f = AtomicFile(self.folder / name, mode, encoding=encoding, newline=newline,
                       on_commit=self._stage)
        self._open.setdefault(name, []).append(f)
        return f

    def _stage(self, f: AtomicFile) -> None:
        name = f.path.name
        if self.committed:
            raise OutputError(f"{f.path}: the output set was already committed")
        previous = self._staged.get(name)
        if previous is not None and previous is not f:  # written again: the newest counts
            _unlink_quiet(previous.temp_path)
        self._staged[name] = f
        opened = self._open.get(name, [])
        if f in opened:
            opened.remove(f)

    @property
    def staged(self) -> list[str]:
        """Names staged so far (sorted)."""
        return sorted(self._staged)

    # -- commit / abort / recovery

    def commit(self, complete: bool = True, reason: str = "", info: dict[str, Any] | None = None
               ) -> list[Path]:
        """Rename every staged file into place as one set (see the module docstring); files still
        open (unfinished) are dropped. Returns the final paths. A Ctrl-C during the commit is
        deferred to its end."""
        if not self._entered:
            raise OutputError(f"{self.folder}: the output set is not open (use it in a with block)")
        if self.committed:
            raise OutputError(f"{self.folder}: the output set was already committed")
        with SIGINT_GUARD.critical():
            for name, files in list(self._open.items()):
                for f in list(files):
                    if f.state == "open":
                        log.warning("%s: not finished when the run ended; left out", f.path)
                    f.abort()
                self._open.pop(name, None)
            old = self._read_manifest()
            new = set(self._staged)
            stale = set(old.get("files", []) if isinstance(old.get("files"), list) else [])
            stale |= {n for n in self.owned if (self.folder / n).exists()}
            stale = {n for n in stale if isinstance(n, str) and _plain(n)} - new
            manifest = {"files": sorted(new), "complete": bool(complete), "reason": reason,
                        "command": self.command, "started": self.started,
                        "committed": time.strftime("%Y-%m-%dT%H:%M:%S%z"), **(info or {})}
            journal = {"rename": {f.temp_path.name: n for n, f in sorted(self._staged.items())},
                       "remove": sorted(stale),
                       "manifest": manifest if self.write_manifest else None}
            try:
                atomic_write_json(self.journal_path, journal)
            except OutputError:
                self.abort()  # nothing moved: the earlier set stays
                raise
            self.committed = True
            self._staged.clear()
            try:
                self._apply(journal)
            except OutputError as err:  # the journal stands: the next run completes the commit
                raise OutputError(f"{err} (the commit of {self.folder} is completed by the next "
                                  f"run into it)") from None
        return [self.folder / n for n in sorted(new)]

    def abort(self) -> None:
        """Drop everything staged or open (the folder keeps the earlier run's set)."""
        for files in self._open.values():
            for f in files:
                f.abort()
        self._open.clear()
        for f in self._staged.values():
            _unlink_quiet(f.temp_path)
        self._staged.clear()

    def _apply(self, journal: dict[str, Any]) -> None:
        """Carry out a commit journal (also one an earlier, killed run left); idempotent."""
        for tmp, name in journal.get("rename", {}).items():
            if not (_plain(tmp, hidden=True) and _plain(name)):
                continue
            src = self.folder / tmp
            try:
                os.replace(src, self.folder / name)
            except FileNotFoundError:
                if not (self.folder / name).exists():
                    log.warning("%s: %s of the commit is missing", self.folder / name, tmp)
            except OSError as err:
                raise output_error(self.folder / name, "rename into place", err) from None
        for name in journal.get("remove", []):
            if _plain(name):
                _unlink_quiet(self.folder / name)
        fsync_dir(self.folder)
        manifest = journal.get("manifest")
        if manifest is not None:
            atomic_write_json(self.manifest_path, manifest)
        elif not self.write_manifest:
            _unlink_quiet(self.manifest_path)
        _unlink_quiet(self.journal_path)
        fsync_dir(self.folder)

    def _read_manifest(self) -> dict[str, Any]:
        return _read_json_path(self.manifest_path) or {}

    def _recover(self) -> None:
        """Under the lock: finish a commit an earlier run was killed in, then remove the
        temporary files earlier runs of this set left."""
        if self.journal_path.exists():
            journal = _read_json_path(self.journal_path)
            if journal is None:
                log.warning("%s: unreadable commit journal of an earlier run, removed",
                            self.journal_path)
                _unlink_quiet(self.journal_path)
            else:
                log.warning("%s: completing the commit of an earlier run that was killed in it",
                            self.folder)
                self._apply(journal)
        names = set(self.owned) | set(self._read_manifest().get("files", []) or [])
        names |= {self.journal_path.name, self.manifest_path.name}
        removed: list[Path] = []
        for name in sorted(n for n in names if isinstance(n, str)):
            removed += remove_stale_temps(self.folder / name, any_pid=True)
        if removed:
            log.warning("%s: removed %d temporary file(s) of an earlier run that did not finish "
                        "(%s)", self.folder, len(removed), ", ".join(p.name for p in removed))


def recover_folder(folder: str | Path, owned: Iterable[str] = (), label: str = "da4ad") -> None:
    """Take the folder's lock and do what :class:`OutputSet` does on entry (complete a commit a
    killed run left, remove stale temporary files), then release it; writes nothing else."""
    outputs = OutputSet(folder, owned=owned, label=label)
    if not outputs.folder.is_dir():
        return
    with outputs.lock:
        outputs._recover()


def committed_files(folder: str | Path, label: str = "da4ad") -> list[str]:
    """The names of the files the last :class:`OutputSet` committed into ``folder`` (its
    manifest ``.{label}.outputs.json``) that are there, sorted; [] when it has none."""
    folder = Path(folder)
    files = (_read_json_path(folder / f".{label}.outputs.json") or {}).get("files")
    if not isinstance(files, list):
        return []
    return sorted(n for n in files if _plain(n) and (folder / n).is_file())


def outputs_line(folder: str | Path, label: str = "da4ad") -> str:
    """``outputs: FOLDER (file, file, ...)``: what the last run committed into ``folder``."""
    return f"outputs: {folder} ({', '.join(committed_files(folder, label)) or 'none'})"


def _plain(name: str, hidden: bool = False) -> bool:
    return (isinstance(name, str) and bool(name) and Path(name).name == name
            and name not in (".", "..") and (hidden or not name.startswith(".")))


def _unlink_quiet(path: Path) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass
    except OSError as err:
        log.warning("%s: cannot remove: %s", path, err.strerror)


__all__ = ["AtomicFile", "Folder", "FolderLock", "OutputSet", "Outputs", "as_outputs", "SIGINT_GUARD", "PARTIAL_SUFFIX",
           "as_atomic", "atomic_copy", "handle_sigterm", "interrupt_exit_code", "interrupt_name", "atomic_path", "atomic_write_bytes", "atomic_write_json",
           "atomic_write_text", "deferred_sigint", "json_text", "recover_folder", "sigint_noted", "SigintNote", "fsync_dir", "output_error", "parse_temp_name",
           "remove_stale_temps", "temp_path_for"]
