"""Shared run-time pieces of every phase: atomic file writes, logging, progress, checkpoints.

- :func:`atomic_write` writes to a temporary file next to the target and renames it into
  place only when writing succeeded, so no half-written output is ever left behind.
- :func:`phase_logger` logs to ``<results>/log.txt`` (and to the console at INFO).
- :func:`progress` is a tqdm progress bar that works in terminals and notebooks.
- :class:`Checkpoint` stores an optimization iterate (numpy arrays + JSON metadata) so a
  long run can resume where it stopped; an unusable checkpoint is named and ignored.
- :func:`lock_folder` lets one run at a time write a results folder.
"""
from __future__ import annotations

import atexit
import contextlib
import errno
import json
import logging
import os
import socket
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


TMP_SUFFIX = ".tmp"            # atomic_write's temporary files: .<name>.<random>.tmp
_UMASK = os.umask(0)
os.umask(_UMASK)


@contextlib.contextmanager
def atomic_write(path, mode="w", **kwargs):
    """Open a temporary file for writing; on success rename it to ``path``.

    On an exception the temporary file is removed and ``path`` is left untouched. A write
    the system refuses (a full disk or quota, a file-size limit, a read-only or forbidden
    location) raises :class:`~nmsm.errors.DataError` naming ``path``.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=TMP_SUFFIX, dir=path.parent)
    except OSError as exc:
        raise _write_error(path, exc) from None
    os.close(fd)
    os.chmod(tmp, 0o666 & ~_UMASK)   # mkstemp makes 0600; outputs get the usual permissions
    try:
        with open(tmp, mode, **kwargs) as fh:
            yield fh
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        if isinstance(exc, OSError) and exc.errno in _WRITE_ERRNOS:
            raise _write_error(path, exc) from None
        raise


#: errno values of a write the system refuses (not a bug of the caller)
_WRITE_ERRNOS = {errno.ENOSPC, errno.EFBIG, errno.EDQUOT, errno.EROFS, errno.EACCES,
                 errno.EPERM, errno.EIO}


def _write_error(path, exc: OSError):
    from .errors import DataError

    return DataError(f"cannot write this file ({exc.strerror or exc}); nothing half-written "
                     "was left", path=path)


def write_json(path, data) -> Path:
    """Write ``data`` as indented JSON atomically (numpy scalars/arrays converted)."""
    with atomic_write(path) as fh:
        json.dump(data, fh, indent=2, default=_json_default)
        fh.write("\n")
    return Path(path)


def _in_notebook() -> bool:
    """True inside a Jupyter kernel (its ``sys.stdout`` is ipykernel's cell stream)."""
    import sys

    return "ipykernel" in sys.modules and type(sys.stdout).__module__.startswith("ipykernel")


class _ConsoleHandler(logging.StreamHandler):
    """The console half of :func:`phase_logger`: in a notebook it writes to the cell's
    stdout, so a cell's log lines and prints form one output block in order (not one
    stderr box per line); elsewhere to ``sys.stderr``. The stream is looked up at each
    message, so redirected or captured streams are honoured."""

    @property
    def stream(self):
        import sys

        return sys.stdout if _in_notebook() else sys.stderr

    @stream.setter
    def stream(self, value):   # StreamHandler.__init__ assigns one; the lookup above wins
        pass


def phase_logger(name: str, results_dir=None, level=logging.INFO) -> logging.Logger:
    """Logger ``nmsm.<name>``; with ``results_dir`` it also writes ``results_dir/log.txt``.

    Console messages go to stderr in a terminal and to the cell's output (stdout) in a
    notebook."""
    logger = logging.getLogger(f"nmsm.{name}")
    logger.setLevel(level)
    if not any(isinstance(h, logging.StreamHandler) and not isinstance(h, logging.FileHandler)
               for h in logger.handlers):
        console = _ConsoleHandler()
        console.setFormatter(logging.Formatter("%(name)s: %(message)s"))
        logger.addHandler(console)
        logger.propagate = False
    if results_dir is not None:
        path = Path(results_dir) / "log.txt"
        path.parent.mkdir(parents=True, exist_ok=True)
        if not any(isinstance(h, logging.FileHandler) and Path(h.baseFilename) == path.resolve()
                   for h in logger.handlers):
            fh = logging.FileHandler(path)
            fh.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
            logger.addHandler(fh)
    return logger


def progress(iterable=None, total=None, desc=None, disable=None, **kwargs):
    """A tqdm progress bar (notebook widget when running in Jupyter, text otherwise)."""
    from tqdm.auto import tqdm

    if disable is None:
        disable = os.environ.get("NMSM_NO_PROGRESS") == "1"
    return tqdm(iterable, total=total, desc=desc, disable=disable, **kwargs)


def checkpoint_interval(default: int) -> int:
    """Iterations (or evaluations) between two checkpoints of a long run:
    ``NMSM_CHECKPOINT_EVERY`` when set (a positive integer: a laptop that may sleep
    mid-run loses less), else ``default``."""
    from .errors import SettingsError

    value = os.environ.get("NMSM_CHECKPOINT_EVERY", "").strip()
    if not value:
        return max(1, int(default))
    try:
        every = int(value)
    except ValueError:
        every = 0
    if every < 1:
        raise SettingsError(f"environment variable NMSM_CHECKPOINT_EVERY = {value!r}: a "
                            "positive integer (iterations between checkpoints) expected")
    return every


class Checkpoint:
    """An optimization checkpoint: ``<folder>/<name>.npz`` plus ``<name>.json``.

    ``save(arrays, meta)`` writes both atomically (the .npz holds the metadata too, so the
    pair can never disagree; the .json is its readable copy); ``load()`` returns
    ``(arrays, meta)``, or ``None`` when there is no checkpoint or only an unusable one (cut
    short, another checkpoint's file, not a checkpoint at all): that one is removed with a
    warning naming the file and why, and the run starts over. ``clear()`` removes it once a
    run has finished.
    """

    def __init__(self, folder, name="checkpoint", logger=None):
        self.folder = Path(folder)
        self.name = name
        self.logger = logger

    @property
    def npz_path(self) -> Path:
        return self.folder / f"{self.name}.npz"

    @property
    def json_path(self) -> Path:
        return self.folder / f"{self.name}.json"

    def save(self, arrays: dict, meta: dict | None = None) -> None:
        meta = dict(meta or {})
        stored = {k: np.asarray(v) for k, v in arrays.items()}
        if _META_KEY in stored:
            raise ValueError(f"checkpoint array name {_META_KEY!r} is reserved")
        text = json.dumps({"checkpoint": self.name, "arrays": sorted(stored), "meta": meta},
                          default=_json_default)
        with atomic_write(self.npz_path, "wb") as fh:
            np.savez(fh, **stored, **{_META_KEY: np.array(text)})
        write_json(self.json_path, meta)

    def load(self):
        if not self.npz_path.is_file():
            if self.json_path.is_file():
                self._discard("its arrays file is missing", self.json_path)
            return None
        try:
            with np.load(self.npz_path, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
        except Exception as exc:  # zipfile, numpy and OS errors of a cut or foreign file
            self._discard(f"not a readable checkpoint ({type(exc).__name__}: {exc})",
                          self.npz_path)
            return None
        header = arrays.pop(_META_KEY, None)
        if header is None:  # another program's .npz, or one from before nmsm 0.1
            self._discard("no checkpoint metadata inside", self.npz_path)
            return None
        try:
            header = json.loads(str(header))
            ok = (isinstance(header, dict) and isinstance(header.get("meta"), dict)
                  and header.get("arrays") == sorted(arrays))
        except (ValueError, TypeError):
            ok = False
        if not ok:
            self._discard("its metadata is corrupt", self.npz_path)
            return None
        if header.get("checkpoint") != self.name:
            self._discard(f"it is the checkpoint '{header.get('checkpoint')}', not "
                          f"'{self.name}'", self.npz_path)
            return None
        return arrays, header["meta"]

    def clear(self) -> None:
        for p in (self.npz_path, self.json_path):
            with contextlib.suppress(FileNotFoundError):
                p.unlink()

    def _discard(self, why: str, path: Path) -> None:
        logger = self.logger or logging.getLogger("nmsm.checkpoint")
        logger.warning("%s: ignoring an unusable checkpoint (%s); starting over", path, why)
        self.clear()


_META_KEY = "__checkpoint__"


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"cannot write {type(o).__name__} to JSON")


# ---- one run per results folder ----------------------------------------------------------

LOCK_FILE = ".nmsm.lock"
_held_locks: dict = {}       # resolved folder -> lock file, the folders this process holds


def lock_folder(folder) -> Path:
    """Claim the results ``folder`` for this process until it exits (or
    :func:`release_folder`): ``<folder>/.nmsm.lock``, created atomically, names the owner.

    A second run into the same folder raises :class:`~nmsm.errors.LockError` naming the
    folder and the owner's process id, host and command; a lock left by a process that no
    longer runs is taken over, with a warning (also appended to ``<folder>/log.txt``). The
    same process may claim a folder again. A folder that cannot be written raises
    :class:`~nmsm.errors.DataError` here, before any work starts. Returns the folder.
    """
    from .errors import DataError, LockError

    folder = Path(folder).expanduser().resolve()
    if folder in _held_locks and _owner(_held_locks[folder]).get("pid") == os.getpid():
        return folder
    path = folder / LOCK_FILE
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DataError(f"cannot create the results folder ({exc.strerror})",
                        path=folder) from None
    me = {"pid": os.getpid(), "host": socket.gethostname(),
          "started": time.strftime("%Y-%m-%d %H:%M:%S"), "command": " ".join(sys.argv)}
    for _ in range(20):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            owner = _owner(path)
            if owner.get("pid") == os.getpid() and owner.get("host") == me["host"]:
                break                       # this process's own lock (e.g. after a fork)
            if _stale(path, owner, me["host"]):
                if _take_over(path, owner):
                    swept = _sweep_temporary_files(folder)
                    msg = (f"{folder}: taking over the lock of process {owner.get('pid')} "
                           f"(no longer running)" + (f"; removed {swept} temporary file(s) "
                                                     "it left" if swept else ""))
                    logging.getLogger("nmsm.lock").warning(msg)
                    with contextlib.suppress(OSError), open(folder / "log.txt", "a") as fh:
                        fh.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} WARNING {msg}\n")
                continue
            who = (f"process {owner['pid']} on {owner.get('host', '?')}" if "pid" in owner
                   else "another process")
            since = f", started {owner['started']}" if "started" in owner else ""
            command = f", command: {owner['command']}" if owner.get("command") else ""
            raise LockError(f"{folder}: this results folder is in use by {who}{since}"
                            f"{command}; wait until that run ends or choose another "
                            f"results_dir (lock file {path.name})") from None
        except OSError as exc:
            raise DataError(f"cannot write to the results folder ({exc.strerror})",
                            path=folder) from None
        else:
            try:
                with os.fdopen(fd, "w") as fh:
                    json.dump(me, fh)
            except OSError as exc:   # e.g. a full disk: leave nothing behind
                with contextlib.suppress(OSError):
                    path.unlink()
                raise DataError(f"cannot write to the results folder ({exc.strerror})",
                                path=folder) from None
            break
    else:
        raise LockError(f"{folder}: could not take the lock {path.name} (other runs keep "
                        "claiming it)")
    if not _held_locks:
        atexit.register(_release_all)
    _held_locks[folder] = path
    return folder


def release_folder(folder) -> None:
    """Give up this process's claim on ``folder`` (see :func:`lock_folder`)."""
    folder = Path(folder).expanduser().resolve()
    path = _held_locks.pop(folder, None)
    if path is not None and _owner(path).get("pid") == os.getpid():
        with contextlib.suppress(FileNotFoundError):
            path.unlink()


def _release_all() -> None:
    for folder in list(_held_locks):
        release_folder(folder)


def _owner(path) -> dict:
    """The owner recorded in a lock file ({} when it is unreadable or still being written)."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return {}
    return data if isinstance(data, dict) and isinstance(data.get("pid"), int) else {}


def _stale(path, owner: dict, host: str) -> bool:
    if not owner:                        # unreadable: stale unless it is being written now
        with contextlib.suppress(OSError):
            return time.time() - Path(path).stat().st_mtime > 5.0
        return True
    if owner.get("host") not in (None, host):
        return False                     # another machine's process: cannot tell
    return not pid_alive(owner["pid"])


def _sweep_temporary_files(folder: Path) -> int:
    """Remove the temporary files of :func:`atomic_write` that a killed run left in
    ``folder`` (and its subfolders); only called once its lock has been taken over."""
    count = 0
    for p in folder.rglob(f".*{TMP_SUFFIX}"):
        if p.is_file():
            with contextlib.suppress(OSError):
                p.unlink()
                count += 1
    return count


def _take_over(path: Path, owner: dict) -> bool:
    """Remove a stale lock, one process at a time (a guard file created atomically)."""
    guard = path.with_name(path.name + ".takeover")
    try:
        fd = os.open(guard, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        with contextlib.suppress(OSError):   # a guard left by a process killed right here
            if time.time() - guard.stat().st_mtime > 10.0:
                guard.unlink()
        time.sleep(0.05)
        return False
    os.close(fd)
    try:
        if _owner(path) == owner:            # still the same stale lock
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
            return True
        return False
    finally:
        with contextlib.suppress(FileNotFoundError):
            guard.unlink()


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` runs on this machine."""
    if pid <= 0:
        return False
    if os.name == "nt":
        import ctypes

        kernel32 = ctypes.windll.kernel32
        handle = kernel32.OpenProcess(0x1000, False, pid)  # PROCESS_QUERY_LIMITED_INFORMATION
        if not handle:
            return False
        code = ctypes.c_ulong()
        kernel32.GetExitCodeProcess(handle, ctypes.byref(code))
        kernel32.CloseHandle(handle)
        return code.value == 259                           # STILL_ACTIVE
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
