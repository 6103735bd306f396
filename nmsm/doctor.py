"""``nmsm doctor``: is this installation healthy?

    nmsm doctor [--data DIR] [--write-checksums]

Prints one line per check and exits 0 when every required check passes, 1 otherwise:

- the versions of Python, nmsm and the libraries it runs on;
- the OpenSim worker starts (under ``NMSM_OPENSIM_PYTHON`` when that names another
  interpreter) and loads the sample model; the line says which interpreter and which
  OpenSim version;
- CasADi's IPOPT solves a small problem with a known answer;
- the sample data are intact: every file listed in ``data/SHA256SUMS`` exists in ``DIR``
  (default: the sample data folder) with that SHA-256 checksum;
- optional: Chromium is present (for the viewer's screenshot test); its absence is
  reported, not counted as a failure.

``--write-checksums`` (re)writes ``data/SHA256SUMS`` from the sample data folder; run it
after the sample data change on purpose. The file has the format of ``sha256sum``, so
``cd data && sha256sum -c SHA256SUMS`` checks it too.
"""
from __future__ import annotations

import argparse
import hashlib
import importlib.metadata
import os
import platform
import shutil
import sys
from pathlib import Path

from . import __version__
from .errors import NmsmError

CHECKSUMS = "SHA256SUMS"
LIBRARIES = ("numpy", "scipy", "pandas", "casadi", "matplotlib", "tqdm", "ezc3d")
CHROMIUM = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


def _data_root() -> Path:
    from .datasets import data_root

    return data_root()


def sha256(path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def data_files(root) -> list:
    """The sample data files under ``root`` (relative, POSIX), without the checksum file."""
    root = Path(root)
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*")
                  if p.is_file() and p.name != CHECKSUMS and not p.name.startswith("."))


def write_checksums(root=None) -> Path:
    """Write ``<root>/SHA256SUMS`` (default root: the sample data folder)."""
    from .runtime import atomic_write

    root = Path(root) if root is not None else _data_root()
    with atomic_write(root / CHECKSUMS) as fh:
        for name in data_files(root):
            fh.write(f"{sha256(root / name)}  {name}\n")
    return root / CHECKSUMS


def read_checksums(path) -> dict:
    """relative name -> SHA-256 of a ``sha256sum`` file; DataError naming a bad line."""
    from .errors import DataError

    out = {}
    for i, line in enumerate(Path(path).read_text().splitlines(), start=1):
        if not line.strip():
            continue
        digest, sep, name = line.partition("  ")
        if not sep or len(digest) != 64 or not name:
            raise DataError("not a 'checksum  name' line", path=path, line=i)
        out[name] = digest
    return out


def check_data(data_dir, manifest) -> tuple:
    """(problems, number of files checked): missing files and checksum mismatches."""
    data_dir = Path(data_dir)
    problems = []
    expected = read_checksums(manifest)
    for name, digest in expected.items():
        path = data_dir / name
        if not path.is_file():
            problems.append(f"missing: {path}")
        elif sha256(path) != digest:
            problems.append(f"changed (checksum differs): {path}")
    return problems, len(expected)


def worker_interpreter() -> str:
    """The interpreter the OpenSim worker runs under."""
    from .opensim_bridge import worker_python

    return worker_python()


def _worker_line() -> str:
    """Which interpreter the OpenSim worker runs under, and why."""
    import os

    configured = os.environ.get("NMSM_OPENSIM_PYTHON", "").strip()
    try:
        python = worker_interpreter()
    except NmsmError as exc:
        return f"OpenSim worker interpreter: none ({exc})"
    why = "NMSM_OPENSIM_PYTHON" if configured else "this interpreter; NMSM_OPENSIM_PYTHON not set"
    return f"OpenSim worker interpreter: {python} ({why})"


def _versions() -> list:
    lines = [f"Python {platform.python_version()} ({sys.executable}) on {platform.platform()}",
             f"nmsm {__version__} ({Path(__file__).resolve().parent})"]
    found = []
    for name in LIBRARIES:
        try:
            found.append(f"{name} {importlib.metadata.version(name)}")
        except importlib.metadata.PackageNotFoundError:
            found.append(f"{name} (not installed)")
    lines.append(", ".join(found))
    return lines


def _check_worker() -> str:
    from . import opensim_bridge
    from .datasets import uf_subject_3

    model = uf_subject_3() / "models" / "UF_Subject_3_reduced_muscles.osim"
    version = opensim_bridge.call("version")
    info = opensim_bridge.call("model_info", str(model))
    if len(info["coordinates"]) != 41:
        raise NmsmError(f"the sample model has {len(info['coordinates'])} coordinates, "
                        "41 expected")
    return (f"OpenSim {version} in the worker ({worker_interpreter()}); sample model: "
            f"{len(info['coordinates'])} coordinates, {len(info['muscles'])} muscles")


def _check_ipopt() -> str:
    """min (x - 1)^2 + (y - 2)^2 subject to x + y = 1: x = 0, y = 1 (analytical)."""
    import casadi as ca
    import numpy as np

    from . import ipopt

    x = ca.SX.sym("x", 2)
    nlp = {"x": x, "f": (x[0] - 1) ** 2 + (x[1] - 2) ** 2, "g": x[0] + x[1]}
    solver = ipopt.nlp_solver("doctor", nlp, tolerance=1e-10)
    sol = ipopt.check(ipopt.solve(solver, x0=[5.0, 5.0], lbg=1.0, ubg=1.0), "doctor")
    error = float(np.abs(sol.x - [0.0, 1.0]).max())
    if error > 1e-6:
        raise NmsmError(f"IPOPT's answer is off by {error:.2e} (x = {sol.x.tolist()})")
    return f"CasADi {ca.__version__} / IPOPT: {sol.iterations} iterations, error {error:.1e}"


def run_checks(data_dir=None, out=print) -> bool:
    """Run every check, printing one line each through ``out``; True when all required
    checks pass."""
    healthy = True

    def report(ok, name, text):
        out(f"{'ok  ' if ok else 'FAIL'}  {name}: {text}")

    for line in _versions():
        out(f"      {line}")
    out(f"      {_worker_line()}")
    for name, check in (("opensim worker", _check_worker), ("ipopt", _check_ipopt)):
        try:
            report(True, name, check())
        except Exception as exc:  # noqa: BLE001 - a doctor reports every failure
            healthy = False
            report(False, name, f"{type(exc).__name__}: {exc}")
    try:
        root = _data_root()
        data_dir = Path(data_dir) if data_dir is not None else root
        manifest = root / CHECKSUMS
        if not manifest.is_file():
            raise NmsmError(f"{manifest} is missing (nmsm doctor --write-checksums makes it)")
        problems, n = check_data(data_dir, manifest)
        if problems:
            healthy = False
            shown = problems[:10] + ([f"... and {len(problems) - 10} more"]
                                     if len(problems) > 10 else [])
            report(False, "sample data", f"{len(problems)} of {n} files are not as shipped: "
                   + "; ".join(shown))
        else:
            report(True, "sample data", f"{n} files in {data_dir} match {manifest.name}")
    except Exception as exc:  # noqa: BLE001
        healthy = False
        report(False, "sample data", f"{type(exc).__name__}: {exc}")
    browser = next((shutil.which(b) for b in CHROMIUM if shutil.which(b)), None)
    out(f"{'ok  ' if browser else 'note'}  chromium (optional, for the viewer's screenshot "
        f"test): {browser or 'not found (apt-get install chromium, or your package manager)'}")
    out("healthy" if healthy else "something is wrong: see the FAIL lines above")
    return healthy


def cli_main(argv) -> int:
    """``nmsm doctor [--data DIR] [--write-checksums]``; returns the exit status."""
    parser = argparse.ArgumentParser(prog="nmsm doctor", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", default=os.environ.get("NMSM_DOCTOR_DATA"),
                        help="folder to check against data/SHA256SUMS (default: the sample "
                             "data; environment variable NMSM_DOCTOR_DATA)")
    parser.add_argument("--write-checksums", action="store_true",
                        help="rewrite data/SHA256SUMS from the sample data folder")
    try:
        args = parser.parse_args(list(argv))
    except SystemExit as exc:
        return int(exc.code or 0)
    if args.write_checksums:
        path = write_checksums()
        print(f"wrote {path} ({len(read_checksums(path))} files)")
        return 0
    return 0 if run_checks(args.data) else 1


if __name__ == "__main__":
    sys.exit(cli_main(sys.argv[1:]))
