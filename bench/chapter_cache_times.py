"""Cold and warm cache run times of the chapters that use the nmsm cache.

Each chapter is executed by its own kernel (``nmsm.book.execute_notebook``, as ``nmsm
book`` runs it), one chapter at a time: first with an empty ``NMSM_CACHE_DIR`` (cold), then
again with the cache that first run filled (warm); the calibration loop is timed before
and after each run and its mean is recorded beside it. The cached steps are the
functions of ``nmsm/samples.py`` that store their result with ``cached("name", ...)``; a
chapter that calls none of them has nothing to cache (warm = cold).

Run: ``python bench/chapter_cache_times.py [OUT.json] [CHAPTER ...]`` (default: every
chapter with a cached step, written to ``book/chapter_warm_times.json``; tens of minutes
on 2 cores). The book states ``nmsm.workshop.run_time_line`` from that file.
"""
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from nmsm.book import calibration_loop_seconds, chapter_paths  # noqa: E402


def cached_steps() -> list:
    """Names of the cached set-ups (``return cached("name", ...)`` in nmsm/samples.py)."""
    return re.findall(r'cached\("(\w+)"', (ROOT / "nmsm" / "samples.py").read_text())


def chapters_with_cached_steps(steps) -> tuple:
    """(chapters calling a cached step, chapters calling none), by their code cells."""
    uses, none = [], []
    for path in chapter_paths(ROOT):
        if not re.fullmatch(r"\d\d[a-z]?_.*", path.stem):
            continue
        code = "".join("".join(c["source"]) for c in json.loads(path.read_text())["cells"]
                       if c["cell_type"] == "code")
        (uses if any(re.search(rf"\b{s}\(", code) for s in steps) else none).append(path.stem)
    return uses, none


def run(stem: str, cache: Path, executed: Path) -> tuple:
    """(seconds, calibration loop seconds) of one execution of chapter ``stem``."""
    env = dict(os.environ, NMSM_CACHE_DIR=str(cache), OPENBLAS_NUM_THREADS="1",
               NMSM_NO_PROGRESS="1", MPLBACKEND="module://matplotlib_inline.backend_inline",
               PYTHONPATH=str(ROOT))
    code = ("import sys; from nmsm.book import execute_notebook; "
            "print(execute_notebook(sys.argv[1], sys.argv[2]))")
    before = calibration_loop_seconds()
    proc = subprocess.run([sys.executable, "-c", code, str(ROOT / "notebooks" / f"{stem}.ipynb"),
                           str(executed / f"{stem}.ipynb")], env=env, capture_output=True,
                          text=True)
    if proc.returncode:
        sys.exit(f"{stem}: the chapter failed:\n{proc.stderr[-3000:]}")
    seconds = float(proc.stdout.strip().splitlines()[-1])
    return seconds, (before + calibration_loop_seconds()) / 2


def main(argv) -> None:
    out = Path(argv[0]) if argv else ROOT / "book" / "chapter_warm_times.json"
    steps = cached_steps()
    uses, none = chapters_with_cached_steps(steps)
    chapters = argv[1:] or uses
    record = json.loads(out.read_text()) if out.is_file() else {"chapters": {}}
    record.update(cached_steps=steps, nothing_to_cache=none, jobs=os.cpu_count())
    with tempfile.TemporaryDirectory() as tmp:
        for stem in chapters:
            cache = Path(tmp) / f"cache_{stem}"
            row = {}
            for kind in ("cold", "warm"):
                t0 = time.perf_counter()
                seconds, loop = run(stem, cache, Path(tmp) / kind)
                row[kind], row[f"{kind}_loop_seconds"] = round(seconds, 1), round(loop, 3)
                print(f"{stem} {kind}: {seconds:.1f} s (calibration loop {loop:.2f} s; "
                      f"{time.perf_counter() - t0:.0f} s with the loops)", flush=True)
            row["cache_entries"] = sorted(p.stem.rsplit("-", 1)[0] for p in cache.glob("*.pkl"))
            record["chapters"][stem] = row
            out.write_text(json.dumps(record, indent=1) + "\n")
            shutil.rmtree(cache, ignore_errors=True)
    print(f"written: {out}")


if __name__ == "__main__":
    main(sys.argv[1:])
