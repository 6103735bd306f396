"""``nmsm lab``: open the chapters live in JupyterLab.

    nmsm lab [DIR] [--port N] [--no-browser]   JupyterLab on the chapters (default: the
                                               source tree's notebooks/ folder)
    nmsm lab --check                           start a server, run ``import nmsm`` in a
                                               kernel, stop: is this installation ready?

The same as ``jupyter lab notebooks/`` from the repository root, with one addition: the
chapters' expensive set-ups are cached (:mod:`nmsm.cache`, in ``~/.cache/nmsm`` unless
``NMSM_CACHE_DIR`` says otherwise; empty turns it off), as ``nmsm book`` caches them. The kernel is this
Python (``sys.executable``), so it imports this nmsm; the ipywidgets controls of the
chapters need the ``jupyterlab_widgets`` extension, installed with ``ipywidgets``.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import os
import secrets
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
import uuid
from pathlib import Path

from .errors import NmsmError

#: Python packages a live course needs: the lab, its kernel, the widgets' extension.
REQUIRED = {"jupyterlab": "JupyterLab", "ipykernel": "the Python kernel",
            "jupyterlab_widgets": "the ipywidgets extension of JupyterLab"}
#: The lab extension that draws the chapters' sliders and drop-downs (as the server
#: lists it: ``@jupyter-widgets/jupyterlab-manager`` becomes this name).
WIDGETS_EXTENSION = "jupyter-widgets-jupyterlab-manager"


def notebooks_dir() -> Path:
    """The chapters of the source tree (``notebooks/`` beside the package), else the
    current folder."""
    folder = Path(__file__).resolve().parents[1] / "notebooks"
    return folder if folder.is_dir() else Path.cwd()


def user_cache_folder() -> Path:
    """The learner's cache folder of a live session: ``$XDG_CACHE_HOME/nmsm``, else
    ``~/.cache/nmsm``."""
    base = os.environ.get("XDG_CACHE_HOME", "").strip()
    return (Path(base).expanduser() if base else Path.home() / ".cache") / "nmsm"


def lab_environment(environ=None) -> dict:
    """The environment of the lab's server and kernels: ``environ`` (default this
    process's) with the :mod:`nmsm.cache` turned on in :func:`user_cache_folder` unless
    ``NMSM_CACHE_DIR`` is set already (empty: off), so that a chapter's expensive set-up
    computed once is loaded by the next chapter and the next session."""
    env = dict(os.environ if environ is None else environ)
    env.setdefault("NMSM_CACHE_DIR", str(user_cache_folder()))
    return env


def missing_packages() -> list:
    """Descriptions of the packages of :data:`REQUIRED` that are not installed."""
    return [f"{name} ({what})" for name, what in REQUIRED.items()
            if importlib.util.find_spec(name) is None]


def lab_command(notebook_dir, port=None, open_browser=True, token=None) -> list:
    """The command line that starts JupyterLab on ``notebook_dir`` with this Python."""
    cmd = [sys.executable, "-m", "jupyter", "lab", f"--ServerApp.root_dir={notebook_dir}"]
    if port is not None:
        cmd += [f"--ServerApp.port={int(port)}", "--ServerApp.port_retries=0"]
    if not open_browser:
        cmd.append("--no-browser")
    if token is not None:
        cmd.append(f"--IdentityProvider.token={token}")
    if hasattr(os, "geteuid") and os.geteuid() == 0:     # containers, CI: root is the user
        cmd.append("--ServerApp.allow_root=True")
    return cmd


def free_port() -> int:
    """A TCP port on localhost that nothing listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _request(url, method="GET", body=None, timeout=10.0):
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, method=method,
                                 headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=timeout) as response:
        text = response.read().decode()
    return json.loads(text) if text.strip() else None


def _execute(ws_url, code, timeout) -> dict:
    """Run ``code`` in the kernel behind ``ws_url`` (Jupyter messaging over the server's
    websocket): {"status", "stdout", "error"}."""
    import websocket   # websocket-client, a dependency of jupyter_server

    ws = websocket.create_connection(ws_url, timeout=timeout)
    try:
        msg_id, session = uuid.uuid4().hex, uuid.uuid4().hex
        ws.send(json.dumps({
            "header": {"msg_id": msg_id, "session": session, "username": "nmsm",
                       "msg_type": "execute_request", "version": "5.3"},
            "parent_header": {}, "metadata": {}, "channel": "shell", "buffers": [],
            "content": {"code": code, "silent": False, "store_history": False,
                        "user_expressions": {}, "allow_stdin": False}}))
        stdout, error, status, deadline = [], "", None, time.monotonic() + timeout
        idle = False
        while time.monotonic() < deadline and not (status and idle):
            # short socket timeouts: the server's websocket pings would otherwise keep one
            # long recv() waiting past the deadline
            ws.settimeout(min(1.0, max(0.1, deadline - time.monotonic())))
            try:
                msg = json.loads(ws.recv())
            except websocket.WebSocketTimeoutException:
                continue
            if msg.get("parent_header", {}).get("msg_id") != msg_id:
                continue
            kind = msg["header"]["msg_type"]
            if kind == "stream":
                stdout.append(msg["content"]["text"])
            elif kind == "error":
                error = f"{msg['content']['ename']}: {msg['content']['evalue']}"
            elif kind == "execute_reply":
                status = msg["content"]["status"]
            elif kind == "status" and msg["content"]["execution_state"] == "idle":
                idle = True    # iopub's idle may arrive before or after the shell's reply
        return {"status": status or "timeout", "stdout": "".join(stdout), "error": error}
    finally:
        ws.close()


def smoke_test(notebook_dir=None, code="import nmsm\nprint(nmsm.__file__)",
               timeout: float = 60.0) -> dict:
    """Start JupyterLab on a free port (no browser), start a kernel, run ``code``, stop.

    Returns {"status": "ok" | "error" | "timeout", "stdout", "error", "extensions" (the
    lab extensions the server lists), "seconds"}. Raises :class:`NmsmError` when the
    server does not answer within ``timeout`` s (its log is quoted)."""
    start = time.monotonic()
    port, token = free_port(), secrets.token_hex(16)
    folder = Path(notebook_dir) if notebook_dir is not None else notebooks_dir()
    base = f"http://127.0.0.1:{port}"
    log = tempfile.TemporaryFile(mode="w+")
    runtime = tempfile.TemporaryDirectory(prefix="nmsm_lab_")   # connection files, cookie
    env = {**lab_environment(), "JUPYTER_RUNTIME_DIR": runtime.name}
    server = subprocess.Popen(lab_command(folder, port, open_browser=False, token=token)
                              + ["--ServerApp.ip=127.0.0.1"],
                              stdout=log, stderr=subprocess.STDOUT, env=env)
    try:
        while True:
            try:
                _request(f"{base}/api/status?token={token}", timeout=2.0)
                break
            except (urllib.error.URLError, ConnectionError, OSError):
                if server.poll() is not None or time.monotonic() - start > timeout:
                    log.seek(0)
                    raise NmsmError("JupyterLab did not start (exit code "
                                    f"{server.poll()}); its log:\n{log.read()[-3000:]}") from None
                time.sleep(0.2)
        try:
            extensions = _request(f"{base}/lab/api/extensions?token={token}") or []
            extensions = sorted(e.get("name", "") for e in extensions)
        except (urllib.error.URLError, OSError, ValueError):
            extensions = []
        kernel = _request(f"{base}/api/kernels?token={token}", "POST", {"name": "python3"})
        remaining = max(5.0, timeout - (time.monotonic() - start))
        result = _execute(f"ws://127.0.0.1:{port}/api/kernels/{kernel['id']}/channels"
                          f"?token={token}", code, remaining)
        _request(f"{base}/api/kernels/{kernel['id']}?token={token}", "DELETE")
        result["extensions"] = extensions
        return {**result, "seconds": time.monotonic() - start}
    finally:
        try:
            _request(f"{base}/api/shutdown?token={token}", "POST", timeout=5.0)
            server.wait(timeout=10)
        except (urllib.error.URLError, OSError, subprocess.TimeoutExpired):
            server.terminate()
            try:
                server.wait(timeout=10)
            except subprocess.TimeoutExpired:
                server.kill()
                server.wait()
        log.close()
        runtime.cleanup()


def cli_main(argv) -> int:
    """``nmsm lab [DIR] [--port N] [--no-browser] [--check]``."""
    parser = argparse.ArgumentParser(prog="nmsm lab", description="open the chapters live "
                                     "in JupyterLab")
    parser.add_argument("folder", nargs="?", default=None,
                        help="folder to open (default: the chapters, notebooks/)")
    parser.add_argument("--port", type=int, default=None, help="port (default: 8888 or the next free)")
    parser.add_argument("--no-browser", action="store_true", help="print the address, open no browser")
    parser.add_argument("--check", action="store_true", help="start a server and a kernel, "
                        "run `import nmsm`, stop, and report")
    args = parser.parse_args(list(argv))
    missing = missing_packages()
    if missing:
        print("nmsm lab: not installed: " + "; ".join(missing) + "\n  install the course's "
              "packages with: pip install -c requirements-lock.txt -e \".[book,test]\"",
              file=sys.stderr)
        return 1
    folder = Path(args.folder) if args.folder else notebooks_dir()
    if not folder.is_dir():
        print(f"nmsm lab: {folder}: no such folder", file=sys.stderr)
        return 1
    if args.check:
        try:
            result = smoke_test(folder)
        except NmsmError as exc:
            print(f"nmsm lab --check: {exc}", file=sys.stderr)
            return 1
        widgets = WIDGETS_EXTENSION in result["extensions"]
        print(f"JupyterLab started, kernel ran `import nmsm` ({result['status']}"
              f"{': ' + result['error'] if result['error'] else ''}) -> {result['stdout'].strip()}; "
              f"widgets extension {'found' if widgets else 'MISSING'}; {result['seconds']:.1f} s")
        return 0 if result["status"] == "ok" and widgets else 1
    try:
        print(f"nmsm lab: cache of the chapters' set-ups: {lab_environment()['NMSM_CACHE_DIR'] or 'off'}")
        return subprocess.call(lab_command(folder, args.port, not args.no_browser),
                               env=lab_environment())
    except KeyboardInterrupt:
        return 0
