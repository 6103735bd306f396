"""Mesh convergence of the sarcoma study (chapter 9's modeled-contact study): every case
(psoas 0 / 50 / 100 / 150 %) and the pre-surgery tracking at two or more collocation
meshes, each run as a sweep (nmsm.sarcoma_sweep), and per outcome whether consecutive
meshes agree within its tolerance (:data:`TOLERANCES`). The gait events are taken at the
study's threshold and at 20 N, so a swing-phase scuff (a short vertical-force blip) that
the threshold hides shows up as a difference. Writes bench/measured/sarcoma_mesh.json,
which chapter 9 reads.

Run: ``python bench/sarcoma_mesh.py [--meshes 25,50,100] [--workers N] [--results DIR]
[--setup MODULE:FUNCTION] [--resected M1,M2,...] [--out FILE]``
(DIR keeps the cases: a rerun resumes; ``--workers``: cases at a time on a LocalCluster,
default 1 = one after another; about an hour on 2 cores). ``--setup``: the study's set-up
(default chapter 9's ``nmsm.sarcoma_sweep:contact_setup``; the full-body, left-operated
study: ``nmsm.sarcoma_actuation:full_body_setup``); ``--resected``: the removed muscles
(default the set-up's); ``--out``: the JSON written (default bench/measured/sarcoma_mesh.json;
give another name for another set-up, so chapter 9's file stays).
"""
import json
import os
import sys
import tempfile
import time
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

from nmsm.book import calibration_loop_seconds as calibration_loop  # noqa: E402
from nmsm import ocp, sarcoma, sarcoma_sweep as S  # noqa: E402
from nmsm.errors import DataError  # noqa: E402

OUT = Path(__file__).resolve().parent / "measured" / "sarcoma_mesh.json"
#: outcome: (relative tolerance, absolute tolerance) for "the meshes agree"
TOLERANCES = {"stride_time": (0.01, 0.0), "stride_length": (0.01, 0.0),
              "cadence": (0.01, 0.0), "stance_width": (0.0, 0.005),
              "spatial_symmetry": (0.0, 0.005), "temporal_symmetry": (0.0, 0.005),
              "metabolic_cost": (0.02, 0.0), "cost_of_transport": (0.02, 0.0),
              "peak_activation_psoas_r": (0.0, 0.02)}


def tolerances(psoas="psoas_r") -> dict:
    """:data:`TOLERANCES` with the peak activation of the set-up's scaled ``psoas``."""
    return {("peak_activation_" + psoas if k == "peak_activation_psoas_r" else k): v
            for k, v in TOLERANCES.items()}


def agree(a, b, rtol, atol) -> bool:
    return abs(a - b) <= atol + rtol * max(abs(a), abs(b))


def main(meshes, results, workers=1, setup_name=S.DEFAULT_SETUP, resected=None, out_path=OUT):
    loops = [calibration_loop()]
    print(f"calibration loop: {loops[0]:.2f} s")
    os.environ.setdefault("NMSM_CACHE_DIR", str(results / "cache"))
    make_setup = S.load_setup(setup_name)
    out = dict(meshes=list(meshes), strengths=list(sarcoma.PSOAS_STRENGTHS),
               tolerances=TOLERANCES, outcomes={}, events_20N={}, seconds={}, failed={},
               solver={})
    if setup_name != S.DEFAULT_SETUP or resected is not None:
        out.update(setup=setup_name, resected=resected)
    for mesh in meshes:
        t0 = time.perf_counter()
        setup = make_setup(mesh_intervals=mesh)
        t_setup = time.perf_counter() - t0
        tol = tolerances(setup.psoas)
        out["tolerances"] = tol
        removed = setup.resected if resected is None else resected
        side = setup.psoas[-1]
        pre = setup.outcomes(setup.reference, setup.muscles)
        t0 = time.perf_counter()
        sweep = S.run_sweep(results / f"mesh_{mesh}", sarcoma.PSOAS_STRENGTHS, setup_name,
                            setup_options={"mesh_intervals": mesh}, resected=resected,
                            scheduler="serial" if workers == 1 else None, n_workers=workers,
                            show_progress=False)
        t_sweep = time.perf_counter() - t0
        rows = {"pre-surgery": pre, **{f"psoas {100 * s:.0f} %": row for s, row in
                                       sweep.table.to_dict(orient="index").items()}}
        def low_threshold(result, muscles):
            """The outcomes with events at 20 N, or the reason there are none (a scuff
            can break the event sequence: e.g. no toe-off inside the cycle)."""
            try:
                v = sarcoma.outcomes(result, muscles, setup.body_mass, operated_side=side,
                                     threshold=20.0)
            except DataError as exc:
                return {"error": str(exc)}
            return {c: float(v[c]) for c in tol}

        low = {"pre-surgery": low_threshold(setup.reference, setup.muscles)}
        for s in sweep.table.index:
            result = ocp.load_result(results / f"mesh_{mesh}" / S.task_name(s) / "design")
            low[f"psoas {100 * s:.0f} %"] = low_threshold(
                result, sarcoma.post_surgery_actuation(setup.muscles, s, removed, setup.psoas))
        out["outcomes"][str(mesh)] = {k: {c: float(v[c]) for c in tol} for k, v in
                                      rows.items()}
        out["events_20N"][str(mesh)] = low
        out["seconds"][str(mesh)] = dict(setup=t_setup, sweep=t_sweep)
        out["failed"][str(mesh)] = {str(k): v for k, v in sweep.failed.items()}
        out["solver"][str(mesh)] = {
            "pre-surgery": dict(status=setup.reference.solver["status"],
                                iterations=int(setup.reference.solver["iterations"])),
            **{f"psoas {100 * s:.0f} %": dict(iterations=int(r["iterations"]),
                                              max_constraint_violation=float(
                                                  r["max_constraint_violation"]))
               for s, r in sweep.table.to_dict(orient="index").items()}}
        print(f"mesh {mesh}: set-up {t_setup:.0f} s, {len(sweep.table)} cases {t_sweep:.0f} s, "
              f"failed: {sweep.failed or 'none'}")
    out["agree"] = {}
    for m1, m2 in zip(meshes[:-1], meshes[1:]):
        a, b = out["outcomes"][str(m1)], out["outcomes"][str(m2)]
        tol = out["tolerances"]
        verdict = {case: {c: agree(a[case][c], b[case][c], *tol[c]) for c in tol}
                   for case in a if case in b}
        out["agree"][f"{m1}-{m2}"] = verdict
        for case, row in verdict.items():
            bad = [c for c, ok in row.items() if not ok]
            print(f"{m1} vs {m2}, {case}: " + ("all outcomes agree" if not bad else "differ: "
                  + ", ".join(f"{c} {a[case][c]:.4g} vs {b[case][c]:.4g}" for c in bad)))
    loops.append(calibration_loop())
    out["calibration_loop_seconds"] = loops
    print(f"calibration loop: {loops[-1]:.2f} s")
    out_path = Path(out_path)
    out_path.parent.mkdir(exist_ok=True)
    out_path.write_text(json.dumps(out, indent=1) + "\n")
    print(f"written: {out_path}")


if __name__ == "__main__":
    args = dict(zip(sys.argv[1::2], sys.argv[2::2]))
    chosen = [int(v) for v in args.get("--meshes", "25,50,100").split(",")]
    folder = Path(args["--results"]) if "--results" in args else Path(tempfile.mkdtemp())
    main(chosen, folder, int(args.get("--workers", 1)), args.get("--setup", S.DEFAULT_SETUP),
         [m for m in args["--resected"].split(",") if m] if "--resected" in args else None,
         Path(args["--out"]) if "--out" in args else OUT)
