"""Batch runs: many independent tasks, each in its own results folder, on dask.distributed.

:func:`run_batch` runs ``function(folder, **arguments)`` for every named task, each in a
fresh Python process of its own (so a task that hangs past its time limit, or crashes the
interpreter, is ended without harming the others or the dask worker), scheduled by

- a ``LocalCluster`` of ``n_workers`` single-threaded (thread) workers (default),
- a running scheduler (``scheduler="tcp://host:8786"``: a lab cluster, dask-jobqueue on
  SLURM/PBS ...; the results folder must be on a file system the workers share),
- or one task after another in the calling process (``scheduler="serial"``), which gives
  the same records as a cluster.

Every task has the folder ``<results_dir>/<name>``; the function writes its files there
and returns a JSON-able dict (its outcome). The task's record ``<name>/task.json`` is
written last, atomically: status (``done``, ``failed``: the function raised or its process
ended abnormally, ``timeout``: ended after ``time_limit`` s), message, seconds, the
arguments and the outcome. A task whose record exists for the same arguments is finished
and is not run again (a run killed half-way resumes with the unfinished tasks); a failed
or timed-out one is run again only with ``retry_failed=True``. One task's failure never
stops the others. The task process's output goes to ``<name>/task.log``.
"""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time as _time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

from .errors import DataError, SettingsError
from .runtime import phase_logger, progress, write_json

RECORD = "task.json"
LOG = "task.log"
_OUTPUT = ".task_output.json"
STATUSES = ("done", "failed", "timeout")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def load_function(name: str, what: str = "function"):
    """The module-level function named ``"module:function"`` (a batch task's code is named,
    never taken from the tasks' data); SettingsError naming ``what`` and ``name`` when it
    is malformed or cannot be loaded."""
    import importlib

    module, _, function = str(name).partition(":")
    if not module or not function:
        raise SettingsError(f"{what} '{name}' must be 'module:function'")
    try:
        return getattr(importlib.import_module(module), function)
    except (ImportError, AttributeError) as exc:
        raise SettingsError(f"{what} '{name}' cannot be loaded ({exc})") from None


@dataclass
class TaskRecord:
    """One task's record (``task.json``): ``status`` in :data:`STATUSES`, ``message`` (why
    it failed; empty when done), ``seconds`` of wall time, ``outcome`` (the function's dict,
    None unless done), ``reused`` (True when read from an earlier run, not recomputed)."""
    name: str
    status: str
    message: str
    seconds: float
    arguments: dict
    outcome: dict | None = None
    reused: bool = False

    def as_dict(self) -> dict:
        return dict(name=self.name, status=self.status, message=self.message,
                    seconds=self.seconds, arguments=self.arguments, outcome=self.outcome)


@dataclass
class BatchResult:
    """Every task's :class:`TaskRecord` by name, in the order the tasks were given."""
    records: dict = field(default_factory=dict)

    @property
    def done(self) -> dict:
        return {k: r for k, r in self.records.items() if r.status == "done"}

    @property
    def failed(self) -> dict:
        return {k: r for k, r in self.records.items() if r.status != "done"}

    @property
    def recomputed(self) -> list:
        """Names of the tasks this run computed (not reused)."""
        return [k for k, r in self.records.items() if not r.reused]


def task_folder(results_dir, name) -> Path:
    return Path(results_dir) / name


def check_task_name(name) -> str:
    """A task name is a folder name: letters, digits, ``_ . -``, at most 64 characters,
    starting with a letter or digit (so a task can never name a folder outside its own)."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise SettingsError(f"task name {name!r} is not allowed: use 1-64 letters, digits, "
                            "'_', '.' or '-', starting with a letter or digit")
    return name


def read_record(folder) -> TaskRecord | None:
    """The record in ``folder`` (None when there is none); DataError naming the file when
    it is corrupt."""
    path = Path(folder) / RECORD
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
        return TaskRecord(data["name"], data["status"], data["message"],
                          float(data["seconds"]), data["arguments"], data.get("outcome"),
                          reused=True)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as exc:
        raise DataError(f"corrupt task record ({exc}); delete it to run the task again",
                        path=path) from None


def _payload(function, arguments) -> bytes:
    import cloudpickle

    return cloudpickle.dumps((function, arguments))


def _run_in_process(name, payload: bytes, folder: str, time_limit, sys_path) -> dict:
    """Run one task in a fresh interpreter (``python -m nmsm.batch``); returns the record's
    fields. The process (and any it started, e.g. an OpenSim worker) is ended at the time
    limit."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    output = folder / _OUTPUT
    output.unlink(missing_ok=True)
    header = json.dumps(dict(folder=str(folder), sys_path=list(sys_path))).encode() + b"\n"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(Path(__file__).resolve().parents[1])] + os.environ.get(
            "PYTHONPATH", "").split(os.pathsep)).rstrip(os.pathsep))
    t0 = _time.perf_counter()
    with open(folder / LOG, "wb") as log:
        proc = subprocess.Popen([sys.executable, "-m", "nmsm.batch"], stdin=subprocess.PIPE,
                                stdout=log, stderr=subprocess.STDOUT, env=env,
                                start_new_session=True)
        try:
            proc.stdin.write(header + payload)
            proc.stdin.close()
        except BrokenPipeError:
            pass
        try:
            code = proc.wait(timeout=time_limit)
        except subprocess.TimeoutExpired:
            _kill(proc)
            return dict(status="timeout", seconds=_time.perf_counter() - t0, outcome=None,
                        message=f"ended after the time limit of {time_limit:g} s")
    seconds = _time.perf_counter() - t0
    _kill(proc)  # anything the task left running in its process group
    if output.is_file():
        result = json.loads(output.read_text())
        output.unlink()
        return dict(result, seconds=seconds)
    tail = (folder / LOG).read_text(errors="replace").strip().splitlines()[-5:]
    return dict(status="failed", seconds=seconds, outcome=None,
                message=f"the task's process ended with exit status {code} without a result"
                        + (": " + " | ".join(tail) if tail else ""))


def _kill(proc):
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
    proc.wait()


def _watch_parent(parent: int, interval=1.0):
    """End this task's process group when the process that started it is gone (a killed
    batch run leaves no task behind)."""
    import threading

    def watch():
        while True:
            _time.sleep(interval)
            if os.getppid() != parent:
                os.killpg(os.getpgid(0), signal.SIGKILL)

    threading.Thread(target=watch, daemon=True).start()


def _task_main() -> int:
    """The task process: read the header line and the pickled (function, arguments) from
    stdin, run, write the outcome to ``<folder>/.task_output.json``."""
    _watch_parent(os.getppid())
    header = json.loads(sys.stdin.buffer.readline())
    for p in reversed(header["sys_path"]):
        if p not in sys.path:
            sys.path.insert(0, p)
    folder = Path(header["folder"])
    import cloudpickle

    try:
        function, arguments = cloudpickle.loads(sys.stdin.buffer.read())
        outcome = function(folder, **arguments)
        if outcome is not None and not isinstance(outcome, dict):
            raise TypeError(f"the task returned {type(outcome).__name__}, not a dict")
        result = dict(status="done", message="", outcome=outcome)
        json.dumps(result)  # JSON-able, else the task failed
    except Exception as exc:  # noqa: BLE001 - every failure is recorded, never raised
        traceback.print_exc()
        result = dict(status="failed", message=f"{type(exc).__name__}: {exc}", outcome=None)
    write_json(folder / _OUTPUT, result)
    return 0


def _client(scheduler, n_workers):
    from distributed import Client, LocalCluster

    if scheduler is None:
        # thread workers: each task runs in a process of its own anyway, and they start
        # in a fraction of the time process workers take (bench/challenge.py)
        cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=False,
                               dashboard_address=None)
        return Client(cluster), cluster
    return Client(scheduler), None


def run_batch(function, tasks: dict, results_dir, *, scheduler=None, n_workers=2,
              client=None, time_limit=None, retry_failed=False,
              show_progress=True) -> BatchResult:
    """Run ``function(folder, **arguments)`` for every ``{name: arguments}`` of ``tasks``
    (see the module docstring). ``function`` must be picklable (a module-level function);
    ``arguments`` JSON-able. ``scheduler``: None (a LocalCluster of ``n_workers``
    workers), ``"serial"``, or a scheduler address; ``client``: an existing
    ``distributed.Client`` to use instead. ``time_limit``: seconds per task (None: no
    limit). Progress: a bar over the tasks and one line per task in
    ``<results_dir>/log.txt``. Returns a :class:`BatchResult`; writes ``batch.json`` (every
    record) into ``results_dir``."""
    results_dir = Path(results_dir)
    if time_limit is not None and not time_limit > 0:
        raise SettingsError(f"time_limit must be > 0 s, got {time_limit}")
    log = phase_logger("batch", results_dir)
    records, todo = {}, []
    for name, arguments in tasks.items():
        check_task_name(name)
        arguments = json.loads(json.dumps(arguments))  # as it will be stored
        old = read_record(task_folder(results_dir, name))
        if old is not None and old.arguments == arguments and old.status in STATUSES and \
                (old.status == "done" or not retry_failed):
            records[name] = old
        else:
            records[name] = None
            todo.append((name, arguments))
    log.info("%d tasks, %d finished before, %d to run", len(tasks), len(tasks) - len(todo),
             len(todo))
    bar = progress(total=len(todo), desc="tasks", disable=not show_progress or None)

    def finish(name, arguments, fields):
        record = TaskRecord(name, fields["status"], fields["message"],
                            float(fields["seconds"]), arguments, fields["outcome"])
        write_json(task_folder(results_dir, name) / RECORD, record.as_dict())
        records[name] = record
        log.info("%s: %s (%.1f s)%s", name, record.status, record.seconds,
                 f": {record.message}" if record.message else "")
        bar.update(1)

    sys_path = [p for p in sys.path if p]
    try:
        if todo and scheduler == "serial" and client is None:
            for name, arguments in todo:
                finish(name, arguments, _run_in_process(
                    name, _payload(function, arguments), str(task_folder(results_dir, name)),
                    time_limit, sys_path))
        elif todo:
            own, cluster = (None, None) if client is not None else _client(scheduler,
                                                                           n_workers)
            use = client if client is not None else own
            try:
                _run_on(use, function, todo, results_dir, time_limit, sys_path, finish)
            finally:
                if own is not None:
                    own.close()
                if cluster is not None:
                    cluster.close()
    finally:
        bar.close()
    batch = BatchResult({name: records[name] for name in tasks})
    write_json(results_dir / "batch.json",
               {name: r.as_dict() for name, r in batch.records.items()})
    return batch


def _run_on(client, function, todo, results_dir, time_limit, sys_path, finish):
    import uuid

    from distributed import as_completed

    futures = {}
    for name, arguments in todo:
        future = client.submit(_run_in_process, name, _payload(function, arguments),
                               str(task_folder(results_dir, name).resolve()), time_limit,
                               sys_path, pure=False, key=f"nmsm-task-{name}-{uuid.uuid4().hex}")
        futures[future] = (name, arguments)
    for future in as_completed(futures):
        name, arguments = futures[future]
        try:
            fields = future.result()
        except Exception as exc:  # noqa: BLE001 - a lost worker: recorded, never raised
            fields = dict(status="failed", seconds=0.0, outcome=None,
                          message=f"the task was lost on the cluster: "
                                  f"{type(exc).__name__}: {exc}")
        finish(name, arguments, fields)


if __name__ == "__main__":
    sys.exit(_task_main())
