"""Benchmark of the sarcoma study's psoas sweep on dask (nmsm.sarcoma_sweep): the set-up
(chapter 9's modeled-contact study: right-leg muscles, foot contact, pre-surgery tracking;
cached for every case), one case in this process (the reference), and the sweep over the
strengths one after another (``scheduler="serial"``) and on a 2-worker LocalCluster, with
the ratios and whether both runs give the same outcomes. Writes bench/measured/
sarcoma_sweep.json.

Run: ``python bench/sarcoma_sweep.py [--strengths 0,0.5,1,1.5]`` (default the fine sweep
0-150 % in 10 % steps: about 30 minutes on 2 cores).
"""
import json
import os
import sys
import tempfile
import time
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import numpy as np  # noqa: E402

from nmsm.book import calibration_loop_seconds as calibration_loop  # noqa: E402
from nmsm import sarcoma_sweep as S  # noqa: E402

OUT = Path(__file__).resolve().parent / "measured" / "sarcoma_sweep.json"
KEYS = ("stride_time", "stride_length", "temporal_symmetry", "cost_of_transport")


def main(strengths):
    loops = [calibration_loop()]
    print(f"calibration loop: {loops[0]:.2f} s")
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        os.environ["NMSM_CACHE_DIR"] = str(folder / "cache")   # shared by every case
        t0 = time.perf_counter()
        S.contact_setup(folder / "cache")
        t_setup = time.perf_counter() - t0
        print(f"set-up (muscles, foot contact, pre-surgery tracking; cached): {t_setup:.1f} s")
        t0 = time.perf_counter()
        one = S.sweep_case(folder / "one", S.DEFAULT_SETUP, 0.5)
        t_ref = time.perf_counter() - t0
        print(f"one case in this process (psoas 50 %, reference): {t_ref:.1f} s; "
              f"{one['message']}, {one['outcomes']['iterations']:.0f} iterations")
        runs, seconds = {}, {}
        for label, options in (("serial", dict(scheduler="serial")),
                               ("cluster", dict(n_workers=2))):
            t0 = time.perf_counter()
            runs[label] = S.run_sweep(folder / label, strengths, show_progress=False,
                                      **options)
            seconds[label] = time.perf_counter() - t0
        a, b = runs["serial"].table, runs["cluster"].table
        same = list(a.index) == list(b.index) and bool(np.allclose(
            a[list(KEYS)].to_numpy(float), b[list(KEYS)].to_numpy(float), rtol=1e-6))
        n = len(strengths)
        print(f"{n} cases serial: {seconds['serial']:.1f} s = "
              f"{seconds['serial'] / (n * t_ref):.2f} x {n} reference cases; failed: "
              f"{runs['serial'].failed or 'none'}")
        print(f"the same on a 2-worker LocalCluster: {seconds['cluster']:.1f} s = "
              f"{seconds['cluster'] / seconds['serial']:.2f} x serial; same outcomes (1e-6): "
              f"{same}; failed: {runs['cluster'].failed or 'none'}")
        print(a[list(KEYS)].round(4).to_string())
    loops.append(calibration_loop())
    print(f"calibration loop: {loops[-1]:.2f} s")
    OUT.parent.mkdir(exist_ok=True)
    OUT.write_text(json.dumps(dict(
        calibration_loop_seconds=loops, strengths=list(strengths), setup_seconds=t_setup,
        one_case_seconds=t_ref, serial_seconds=seconds["serial"],
        cluster_seconds=seconds["cluster"], cluster_over_serial=seconds["cluster"] /
        seconds["serial"], same_outcomes=same,
        failed={str(k): v for k, v in runs["serial"].failed.items()},
        outcomes={str(k): {c: float(v) for c, v in row.items()}
                  for k, row in a[list(KEYS)].iterrows()}), indent=1) + "\n")
    print(f"written: {OUT}")


if __name__ == "__main__":
    args = sys.argv[1:]
    chosen = S.FINE_STRENGTHS
    if args[:1] == ["--strengths"] and len(args) == 2:
        chosen = [float(v) for v in args[1].split(",")]
    main(chosen)
