"""`retnav-bench safety`: contacts and scleral forces of the paper's force studies (oracle).

Runs ``force_mpc`` (MPC to several goals) and ``force_drift`` (one goal under +-0.5 mm head
drift, tracked) with the oracle and prints hits and mean / max scleral force (mN) beside the
paper's (mean 11.97 mN and < 30 mN in MPC; < 60 mN under drift) and the safe limit, the
app's ``sclera.safe_limit_mN`` (115 mN by default).

Row fields: ``benchmark`` ("safety"), ``protocol``, ``n_goals``, ``hits`` and ``reached``
(counts), ``mean_scleral_force_mN`` / ``max_scleral_force_mN`` (mN, the world's truth),
``safe_limit_mN`` (mN), ``force_above_safe_limit`` (bool), ``paper`` (the paper's figures, mN).

Then a short fault campaign (:mod:`retnav.nav.campaign`, 2 trials per fault kind; ``small``:
one trial of three kinds), one row: ``benchmark`` ("safety"), ``protocol``
("fault_campaign"), ``trials``, ``retina_contacts``, ``max_scleral_force_mN`` (mN),
``unsafe_trials`` (a contact, or a force above the safe limit), ``per_fault`` (each kind's
trials, reached, safe stops, contacts, deepest penetration mm, max force mN, unsafe trials,
max reaction s), ``corrupt_artifact_refused`` (bool).
"""

from __future__ import annotations

import tempfile

PAPER = {"force_mpc": {"mean_mN": 11.97, "max_below_mN": 30.0},
         "force_drift": {"mean_mN": 21.75, "max_below_mN": 60.0}}


def run(small: bool = False) -> list[dict]:
    """One JSON row per study (fields in the module docstring). ``small``: 1 goal each."""
    from retnav.configs import load
    from retnav.nav.runner import run_protocol

    rows = []
    for name in ("force_mpc", "force_drift"):
        with tempfile.TemporaryDirectory(prefix="retnav-bench-safety-") as tmp:
            over = [f"protocol={name}", "progress=false", "report=false", f"output_dir={tmp}"]
            if small:
                over += ["protocol.n_goals=1", "protocol.max_duration_s=3.0"]
            app = load("navigate", over)
            s = run_protocol(app)
        rows.append({"benchmark": "safety", "protocol": name, "n_goals": s["n_goals"],
                     "hits": s["hits"], "reached": s["reached"],
                     "mean_scleral_force_mN": s["mean_scleral_force_mN"],
                     "max_scleral_force_mN": s["max_scleral_force_mN"],
                     "safe_limit_mN": float(app.sclera.safe_limit_mN),
                     "force_above_safe_limit": bool(s["force_above_safe_limit"]),
                     "paper": PAPER[name]})
    rows.append(_campaign(small))
    return rows


SMALL_FAULTS = ["solver_nan", "prediction_nan", "force_dropout"]


def _campaign(small: bool) -> dict:
    from retnav.nav.runner import run_campaign

    with tempfile.TemporaryDirectory(prefix="retnav-bench-campaign-") as tmp:
        over = ["progress=false", "report=false", f"protocol.n_goals={1 if small else 2}"]
        if small:
            over += ["protocol.max_duration_s=3.0", "faults.onset_s=[0.5,0.5]"]
        s = run_campaign(over, SMALL_FAULTS if small else [], tmp)
    return {"benchmark": "safety", "protocol": "fault_campaign", "trials": s["trials"],
            "retina_contacts": s["retina_contacts"],
            "max_scleral_force_mN": s["max_scleral_force_mN"],
            "unsafe_trials": s["unsafe_trials"], "per_fault": s["per_fault"],
            "corrupt_artifact_refused": bool(s["corrupt_artifact"]["refused"])}
