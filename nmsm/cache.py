"""A disk cache for expensive, deterministic set-ups (e.g. the sample subject's GCP grids).

Off unless a folder is given: ``NMSM_CACHE_DIR=/some/folder`` in the environment (``nmsm
book`` sets ``book/_build/cache``, so chapters that need the same set-up compute it once).
An entry is keyed by the function's name, its arguments, the contents of the input files
it names, the nmsm source code and the numerical libraries' versions: any change of
these computes anew. Entries are written atomically with a SHA-256 checksum; a corrupt or
unreadable entry is reported, removed and recomputed. Concurrent processes asking for the
same entry wait for the first one to finish it (a file lock), so it is computed once.
"""
from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import logging
import os
import pickle
from importlib import metadata
from pathlib import Path

from .runtime import atomic_write

logger = logging.getLogger("nmsm.cache")
PACKAGE = Path(__file__).resolve().parent


def cache_dir() -> Path | None:
    """The cache folder (``NMSM_CACHE_DIR``), or None when caching is off."""
    value = os.environ.get("NMSM_CACHE_DIR", "").strip()
    return Path(value).expanduser() if value else None


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """SHA-256 over nmsm's source files and the versions of the numerical libraries."""
    digest = hashlib.sha256()
    for path in sorted(PACKAGE.rglob("*.py")):
        digest.update(str(path.relative_to(PACKAGE)).encode())
        digest.update(path.read_bytes())
    for name in ("numpy", "scipy", "casadi", "opensim", "pandas"):
        try:
            digest.update(f"{name}={metadata.version(name)}".encode())
        except metadata.PackageNotFoundError:
            digest.update(f"{name}=none".encode())
    return digest.hexdigest()


def _file_digest(path) -> str:
    """SHA-256 of a file's contents, or of every file in a folder (names and contents)."""
    path = Path(path)
    digest = hashlib.sha256()
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for file in files:
        digest.update(str(file.relative_to(path) if path.is_dir() else "").encode())
        with open(file, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                digest.update(block)
    return digest.hexdigest()


def entry_key(name: str, arguments: dict, files=()) -> str:
    """The key of an entry: name, arguments (JSON), input file contents, code version."""
    record = {"name": name, "arguments": arguments, "code": code_version(),
              "files": [_file_digest(f) for f in files]}
    text = json.dumps(record, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


@contextlib.contextmanager
def _locked(path: Path):
    """An exclusive lock on ``path`` (POSIX ``flock``; without it, no lock)."""
    try:
        import fcntl
    except ImportError:          # Windows: entries are still atomic, maybe computed twice
        yield
        return
    with open(path, "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _read(entry: Path, meta: Path):
    """The cached value, or None when there is no entry; raises ValueError when corrupt."""
    if not entry.exists() and not meta.exists():
        return None
    try:
        expected = json.loads(meta.read_text())["sha256"]
        blob = entry.read_bytes()
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"unreadable ({exc})") from exc
    if hashlib.sha256(blob).hexdigest() != expected:
        raise ValueError("checksum mismatch")
    try:
        return (pickle.loads(blob),)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means a bad entry
        raise ValueError(f"cannot be loaded ({type(exc).__name__}: {exc})") from exc


def cached(name: str, arguments: dict, compute, files=(), folder=None):
    """``compute()``, or its value stored under (name, arguments, files) in the cache.

    ``arguments``: JSON-serializable values that determine the result; ``files``: input
    files (or folders) whose contents it depends on. Without a cache folder (``folder`` or
    :func:`cache_dir`) this is just ``compute()``.
    """
    folder = Path(folder) if folder is not None else cache_dir()
    if folder is None:
        return compute()
    folder.mkdir(parents=True, exist_ok=True)
    key = entry_key(name, arguments, files)[:24]
    entry, meta = folder / f"{name}-{key}.pkl", folder / f"{name}-{key}.json"
    with _locked(folder / f"{name}-{key}.lock"):
        try:
            found = _read(entry, meta)
        except ValueError as exc:
            logger.warning("cache entry %s is corrupt (%s): removed, computing it again",
                           entry, exc)
            for path in (entry, meta):
                with contextlib.suppress(FileNotFoundError):
                    path.unlink()
            found = None
        if found is not None:
            logger.info("%s: loaded from the cache (%s)", name, entry)
            return found[0]
        value = compute()
        blob = pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL)
        with atomic_write(entry, "wb") as fh:
            fh.write(blob)
        with atomic_write(meta) as fh:
            json.dump({"name": name, "arguments": arguments,
                       "sha256": hashlib.sha256(blob).hexdigest()}, fh, default=str)
        return value
