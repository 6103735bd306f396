"""Sweeps of the pelvic sarcoma study's operated-side psoas strength on dask.distributed:
each strength is one task of :func:`nmsm.batch.run_batch` (the runner the Grand
Challenge's scorer uses) in its own process and results folder.

A sweep names its **set-up**, ``"module:function"`` (never user data): a function of the
cache folder that returns the :class:`SweepSetup` - model, gait data, pre-surgery
tracking, muscles, body mass, the design options and the event threshold. Every task
calls it; the expensive parts are cached (:mod:`nmsm.cache`, in ``NMSM_CACHE_DIR`` or the
sweep's ``_setup`` folder, under a lock), so they are computed once per sweep and the
cases wait for them. :data:`DEFAULT_SETUP` is chapter 9's main study (right leg
muscle-driven, modeled contact of both feet, 20 mesh intervals).

:func:`run_sweep` runs the cases on a ``LocalCluster`` of ``n_workers`` by default, on any
running scheduler (``scheduler="tcp://host:8786"``: a lab cluster, dask-jobqueue on
SLURM/PBS) or one after another (``scheduler="serial"``); a finished case is not
recomputed on a rerun (resume after a crash); a case that fails or exceeds
``time_limit`` is recorded with its reason and never stops the others. The outcomes
(:func:`nmsm.sarcoma.outcomes`) of the converged cases form the table, one row per
strength, and ``sweep.csv`` in the results folder. Units: strengths as fractions of the
pre-surgery psoas (1.0 = 100 %), SI otherwise.

Command: ``nmsm sarcoma-sweep RESULTS_DIR [--strengths 0,0.5,1] [--setup MODULE:FUNCTION]
[--mesh-intervals N] [--scheduler ADDRESS|serial] [--workers N] [--time-limit S]
[--retry-failed]`` (default: the fine sweep
:data:`FINE_STRENGTHS` of :data:`DEFAULT_SETUP` on a 2-worker LocalCluster).
"""
from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from . import batch
from .cache import cache_dir, cached
from .errors import SettingsError
from .runtime import atomic_write

#: chapter 9's main study: :func:`contact_setup`
DEFAULT_SETUP = "nmsm.sarcoma_sweep:contact_setup"
#: the fine sweep: 0-150 % in 10 % steps
FINE_STRENGTHS = tuple(k / 10 for k in range(16))
#: chapter 9's design options (the synergy activations change as little as possible)
DESIGN_OPTIONS = dict(synergy_activation_error=0.05, control_error=5.0,
                      coordinate_error_deg=3.0)


@dataclass
class SweepSetup:
    """Everything a case needs: the torque-driven ``model`` and gait ``data``
    (:func:`nmsm.ocp.load_sample_gait_data`), the pre-surgery synergy-driven tracking
    ``reference``, its ``muscles`` (:class:`nmsm.ocp.MuscleActuation`), ``body_mass`` (kg),
    the ``design_options`` of :func:`nmsm.ocp.design` (contact included), the
    vertical-force ``threshold`` (N) of the gait events and ``outcome_function(result,
    post_surgery_muscles, body_mass) -> dict`` (default :func:`nmsm.sarcoma.outcomes` at
    ``threshold``)."""
    model: object
    data: object
    reference: object
    muscles: object
    body_mass: float
    design_options: dict = field(default_factory=dict)
    threshold: float = 20.0
    outcome_function: object = None
    resected: list = None
    psoas: str = "psoas_r"

    def outcomes(self, result, post_surgery_muscles) -> dict:
        from . import sarcoma

        if self.outcome_function is not None:
            return dict(self.outcome_function(result, post_surgery_muscles, self.body_mass))
        return sarcoma.outcomes(result, post_surgery_muscles, self.body_mass,
                                threshold=self.threshold)


def sample_contact_model(cache_folder=None):
    """The sample subject's torque-driven model, gait data, modeled foot contact of both
    feet (quick GCP stages, cached in ``cache_folder``) and body mass (kg):
    ``(model, data, contact, body_mass)``, shared by the studies' set-ups."""
    from . import ocp
    from .datasets import uf_subject_3
    from .model import Model

    model_path, data = ocp.load_sample_gait_data()
    model = ocp.TorqueDrivenModel(model_path, data.load_bodies)
    gcp = cached("sarcoma_foot_contact", {"quick": True},
                 lambda: ocp.sample_foot_contact(quick=True), files=[uf_subject_3()],
                 folder=cache_folder)
    return model, data, ocp.ContactModel(model, gcp), Model.load(model_path).mass


def contact_setup(cache_folder=None, mesh_intervals: int = 20) -> SweepSetup:
    """Chapter 9's main study: the 43 right-leg muscles under 5 synergies
    (:func:`nmsm.sarcoma.whole_leg_actuation`), modeled foot contact (quick GCP stages),
    the pre-surgery tracking at ``mesh_intervals``; cached in ``cache_folder``."""
    from . import ocp, sarcoma
    from .datasets import uf_subject_3

    root = uf_subject_3()
    control = cached("sarcoma_whole_leg", dict(n_synergies=5, n_samples=400, max_degree=4,
                                               mtp_iterations=25),
                     lambda: sarcoma.whole_leg_actuation(n_synergies=5, n_samples=400,
                                                         max_degree=4, mtp_iterations=25),
                     files=[root], folder=cache_folder)
    model, data, contact, body_mass = sample_contact_model(cache_folder)

    def track():
        return ocp.track(model, data, mesh_intervals=int(mesh_intervals), show_progress=False,
                         muscles=control.muscles,
                         synergy_activations=control.synergy_activations, contact=contact,
                         coordinate_error_deg=1.5)

    reference = cached("sarcoma_pre_surgery", {"mesh_intervals": int(mesh_intervals),
                                               "contact": "quick"}, track, files=[root],
                       folder=cache_folder)
    return SweepSetup(model, data, reference, control.muscles, body_mass,
                      dict(DESIGN_OPTIONS, contact=contact), sarcoma.CONTACT_EVENT_THRESHOLD)


def load_setup(name: str):
    """The set-up function named ``"module:function"``; SettingsError naming it when it
    cannot be loaded."""
    return batch.load_function(name, "sweep set-up")


def task_name(psoas_strength: float) -> str:
    """The case's task and folder name, e.g. ``psoas_050`` for 0.5."""
    return f"psoas_{round(100 * float(psoas_strength)):03d}"


def sweep_case(folder, setup: str, psoas_strength: float, resected=None,
               setup_options=None) -> dict:
    """One batch task: the post-surgery design at ``psoas_strength`` (results in
    ``folder``) and its outcomes, or ``converged`` False with the solver's message;
    ``setup_options``: keyword arguments of the set-up function (e.g. ``mesh_intervals``);
    ``resected`` None: the set-up's (:attr:`SweepSetup.resected`); the set-up's psoas is
    scaled."""
    from . import ocp, sarcoma
    from .errors import SolverError

    folder = Path(folder)
    s = load_setup(setup)(cache_dir() or folder.parent / "_setup", **(setup_options or {}))
    resected = s.resected if resected is None else resected
    post = sarcoma.post_surgery_actuation(s.muscles, psoas_strength, resected, s.psoas)
    try:
        result = ocp.design(s.model, s.data, s.reference, muscles=s.muscles,
                            strength=sarcoma.surgery_scales(psoas_strength, resected, s.psoas),
                            results_dir=folder / "design", show_progress=False,
                            **s.design_options)
    except SolverError as exc:
        return dict(converged=False, message=str(exc))
    row = s.outcomes(result, post)
    row.update(iterations=int(result.solver.get("iterations", -1)),
               max_constraint_violation=float(result.solver.get("max_constraint_violation",
                                                                math.nan)))
    return dict(converged=True, message=f"IPOPT {result.solver['status']}",
                outcomes={k: v if isinstance(v, str) else float(v) for k, v in row.items()})


@dataclass
class SweepResult:
    """The converged cases' ``table`` (one row per psoas strength, fraction), the cases
    that failed or did not converge {strength: reason}, and the batch's ``records``."""
    table: pd.DataFrame
    failed: dict
    records: dict


def run_sweep(results_dir, strengths=FINE_STRENGTHS, setup: str = DEFAULT_SETUP, *,
              setup_options=None, resected=None, scheduler=None, n_workers=2, client=None,
              time_limit=None, retry_failed=False, show_progress=True) -> SweepResult:
    """Every psoas strength of ``strengths`` as one batch task (see the module docstring);
    ``setup_options`` (JSON-able keyword arguments of the set-up function, e.g.
    ``{"mesh_intervals": 40}``) and ``resected`` (muscle names; default the study's) are
    the same for every case; a case that failed or timed out in an earlier run into
    ``results_dir`` is run again only with ``retry_failed``; writes ``sweep.csv`` (the
    table) into ``results_dir``."""
    strengths = [float(v) for v in strengths]
    bad = [v for v in strengths if not (math.isfinite(v) and v >= 0)]
    if bad or not strengths:
        raise SettingsError(f"psoas strengths must be finite and >= 0 (1 = pre-surgery), "
                            f"got {bad or 'none'}")
    names = [task_name(v) for v in strengths]
    if len(set(names)) != len(names):
        raise SettingsError(f"psoas strengths closer than 0.5 % share a folder: {strengths}")
    load_setup(setup)                                   # fail before any work
    tasks = {task_name(v): dict(setup=setup, psoas_strength=v,
                                resected=None if resected is None else list(resected),
                                setup_options=dict(setup_options or {}))
             for v in strengths}
    run = batch.run_batch(sweep_case, tasks, results_dir, scheduler=scheduler,
                          n_workers=n_workers, client=client, time_limit=time_limit,
                          retry_failed=retry_failed, show_progress=show_progress)
    rows, failed = {}, {}
    for v in strengths:
        record = run.records[task_name(v)]
        if record.status != "done":
            failed[v] = f"{record.status}: {record.message}"
        elif not record.outcome["converged"]:
            failed[v] = record.outcome["message"]
        else:
            rows[v] = record.outcome["outcomes"]
    table = pd.DataFrame.from_dict(rows, orient="index")
    table.index.name = "psoas_strength"
    with atomic_write(Path(results_dir) / "sweep.csv") as fh:
        table.to_csv(fh)
    return SweepResult(table, failed, run.records)


USAGE = ("usage: nmsm sarcoma-sweep RESULTS_DIR [--strengths S1,S2,...] [--setup "
         "MODULE:FUNCTION] [--mesh-intervals N] [--scheduler ADDRESS|serial] [--workers N] "
         "[--time-limit S] [--retry-failed]")


def _strengths(text: str) -> list:
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise SettingsError(f"--strengths must be numbers separated by commas (fractions of "
                            f"the pre-surgery psoas), got '{text}'") from None


def cli_main(argv) -> int:
    """``nmsm sarcoma-sweep``: run the sweep, print its table; exit status 1 when a case
    failed or did not converge (each listed with its reason)."""
    from .errors import NmsmError

    parser = argparse.ArgumentParser(prog="nmsm sarcoma-sweep", description=USAGE)
    parser.add_argument("results_dir")
    parser.add_argument("--strengths", default=None)
    parser.add_argument("--setup", default=DEFAULT_SETUP)
    parser.add_argument("--scheduler", default=None)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--time-limit", type=float, default=None)
    parser.add_argument("--mesh-intervals", type=int, default=None)
    parser.add_argument("--retry-failed", action="store_true")
    try:
        args = parser.parse_args(list(argv))
    except SystemExit as exc:
        if exc.code == 0:
            return 0
        raise NmsmError(USAGE) from None
    if args.workers < 1:
        raise NmsmError(f"nmsm sarcoma-sweep: --workers must be at least 1 (got {args.workers})")
    strengths = FINE_STRENGTHS if args.strengths is None else _strengths(args.strengths)
    options = {} if args.mesh_intervals is None else {"mesh_intervals": args.mesh_intervals}
    sweep = run_sweep(args.results_dir, strengths, args.setup, setup_options=options,
                      scheduler=args.scheduler, n_workers=args.workers,
                      time_limit=args.time_limit, retry_failed=args.retry_failed)
    with pd.option_context("display.width", 160, "display.max_columns", 12):
        print(sweep.table)
    for strength, reason in sweep.failed.items():
        print(f"psoas {100 * strength:.0f} %: {reason}")
    print(f"table: {Path(args.results_dir) / 'sweep.csv'}")
    return 1 if sweep.failed else 0
