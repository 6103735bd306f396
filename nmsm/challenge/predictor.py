"""The organizer's predictor, named ``"module:function"`` (never by a submission), and the
batch task that runs it on one entry (kept light to import: each entry runs in a fresh
process). The contract is in :mod:`nmsm.challenge.evaluate`."""
from __future__ import annotations

from pathlib import Path

from ..errors import DataError
from .measures import MEASURES

#: the official predictor (:func:`nmsm.challenge.prediction.predict`): the design problem
#: with modeled contact on the challenge subject; ``--predictor`` names another for tests
DEFAULT_PREDICTOR = "nmsm.challenge.prediction:predict"


def load_predictor(name: str):
    """The function named ``"module:function"``; SettingsError naming it when absent."""
    from ..batch import load_function

    return load_function(name, "predictor")


def predict_entry(folder, predictor, intervention) -> dict:
    """One batch task: the predictor's result for ``intervention``, its form checked."""
    out = load_predictor(predictor)(Path(folder), intervention)
    if not isinstance(out, dict) or not isinstance(out.get("converged"), bool):
        raise DataError(f"predictor '{predictor}' must return a dict with a bool 'converged'")
    if out["converged"]:
        missing = [k for k in MEASURES if k not in out.get("measures", {})]
        if missing:
            raise DataError(f"predictor '{predictor}' returned no {', '.join(missing)}")
    return dict(converged=out["converged"], message=str(out.get("message", "")),
                measures={k: float(v) for k, v in out.get("measures", {}).items()},
                exoskeleton_positive_power=out.get("exoskeleton_positive_power"))
