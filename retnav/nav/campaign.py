"""The fault-injection campaign: ``retnav-navigate protocol=fault_campaign`` (run by
:func:`retnav.nav.runner.run_campaign`; the figures and the report here).

For each fault kind (``protocol.rows``, default every kind of
:data:`retnav.nav.config.FAULT_KINDS` but ``none``), N trials (``protocol.n_goals``, 20 by
default) of the intact eye under ±0.25 mm head drift with the goal tracked
(``intact_drift_300um``, so that camera faults reach the tracker), one fault injected per trial
(``faults.kind``). Per fault it reports: trials, goals reached, safe stops, retina contacts,
the deepest penetration (mm), the largest scleral force (mN), the trials ended unsafe (a
contact or a force above ``sclera.safe_limit_mN``), and the time from the fault's first hit
to the loop's first reaction (a hold, a retraction, a rejected prediction; s). A corrupt
model artifact is tried at start-up: it must be refused before any motion.

Outputs: ``OUT/<fault>/`` (each fault's trials, as any protocol), ``OUT/summary.json`` with
``per_fault`` and ``OUT/report.md`` with the table.
"""

from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from retnav.atomic import atomic_write_text
from retnav.errors import RetnavError

#: The row each fault is injected into.
BASE_PROTOCOL = "intact_drift_300um"


def fault_row(summary: dict[str, Any], trials: list[dict[str, Any]], limit_mN: float,
              period_s: float) -> dict[str, Any]:
    """One fault's figures from its protocol summary and ``trials.csv`` rows."""
    reac = [float(t["fault_reaction_s"]) for t in trials
            if t["fault_reaction_s"] not in ("", "nan") and math.isfinite(
                float(t["fault_reaction_s"]))]
    hit = [t for t in trials if t["fault_first_s"] not in ("", "nan")
           and math.isfinite(float(t["fault_first_s"]))]
    unsafe = sum(1 for t in trials if t["hit"] == "True"
                 or float(t["max_scleral_force_mN"]) > limit_mN)
    return {
        "trials": summary["n_goals"], "faulted_trials": len(hit),
        "reached": summary["reached"], "landed": summary["landed"],
        "safe_stops": sum(1 for t in trials if t["status"] == "safe_stop"),
        "retina_contacts": summary["hits"],
        "deepest_penetration_mm": max((float(t["max_penetration_mm"]) for t in trials),
                                      default=0.0),
        "max_scleral_force_mN": summary["max_scleral_force_mN"],
        "unsafe_trials": unsafe,
        # trials in which the tool gave way in its mount (the load passed its preload)
        "mount_gave_way_trials": sum(1 for t in trials
                                     if float(t.get("max_mount_slip_mm") or 0.0) > 0.0),
        "reacted_trials": len(reac),
        "max_reaction_s": max(reac) if reac else None,
        "reaction_within_period": all(r <= period_s + 1e-9 for r in reac),
    }


def corrupt_artifact_refused() -> dict[str, Any]:
    """Write an artifact whose files are garbage and check ``load_predictor`` refuses it with
    a typed error (before any motion: the runner loads it in its constructor)."""
    from retnav.model.export import load_predictor

    with tempfile.TemporaryDirectory(prefix="retnav-corrupt-") as tmp:
        for name in ("model.ts", "model.onnx", "retnav_model.json"):
            Path(tmp, name).write_bytes(b"\x00garbage\xff" * 64)
        try:
            load_predictor(tmp)
        except RetnavError as exc:
            return {"refused": True, "error": f"{type(exc).__name__}: {exc}"[:300]}
        except Exception as exc:  # an untyped crash is a failure of the check
            return {"refused": False, "error": f"untyped {type(exc).__name__}: {exc}"[:300]}
    return {"refused": False, "error": "loaded"}


def campaign_summary(per_fault: dict[str, Any], limit_mN: float, period_s: float
                     ) -> dict[str, Any]:
    """The campaign's summary from each fault's :func:`fault_row`, with the start-up check."""
    rows = list(per_fault.values())
    return {
        "protocol": "fault_campaign", "base_protocol": BASE_PROTOCOL,
        "trials": int(sum(r["trials"] for r in rows)),
        "retina_contacts": int(sum(r["retina_contacts"] for r in rows)),
        "max_scleral_force_mN": float(max((r["max_scleral_force_mN"] for r in rows),
                                          default=0.0)),
        "unsafe_trials": int(sum(r["unsafe_trials"] for r in rows)),
        "safe_limit_mN": limit_mN, "control_period_s": period_s,
        "per_fault": per_fault, "corrupt_artifact": corrupt_artifact_refused(),
    }


def write_campaign(output_dir: str, summary: dict[str, Any]) -> None:
    """``summary.json`` and ``report.md`` under ``output_dir``."""
    Path(output_dir).mkdir(parents=True, exist_ok=True)
    atomic_write_text(Path(output_dir) / "summary.json",
                      json.dumps(summary, indent=1, default=_jsonable))
    atomic_write_text(Path(output_dir) / "report.md", report(summary))


def _jsonable(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


def report(summary: dict[str, Any]) -> str:
    """The campaign's table (Markdown)."""
    head = ("| fault | trials | reached | safe stops | retina contacts | deepest (mm) "
            "| max force (mN) | unsafe | reaction (s, max) |")
    lines = ["# Fault campaign", "",
             f"Base row: `{summary['base_protocol']}` (oracle unless predictor=network), "
             f"one fault per trial; safe limit {summary['safe_limit_mN']} mN, control period "
             f"{summary['control_period_s']:.4f} s.", "", head,
             "|" + "---|" * 9]
    for k, r in summary["per_fault"].items():
        rs = "—" if r["max_reaction_s"] is None else f"{r['max_reaction_s']:.3f}"
        lines.append(f"| {k} | {r['trials']} | {r['reached']} | {r['safe_stops']} | "
                     f"{r['retina_contacts']} | {r['deepest_penetration_mm']:.3f} | "
                     f"{r['max_scleral_force_mN']:.1f} | {r['unsafe_trials']} | {rs} |")
    c = summary["corrupt_artifact"]
    lines += ["", f"Corrupt artifact at start-up: {'refused' if c['refused'] else 'NOT refused'}"
              f" ({c['error']}).", "",
              f"Total: {summary['trials']} trials, {summary['retina_contacts']} retina contacts,"
              f" max scleral force {summary['max_scleral_force_mN']:.1f} mN, "
              f"{summary['unsafe_trials']} unsafe trials."]
    return "\n".join(lines) + "\n"
