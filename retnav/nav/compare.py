"""Navigation runs side by side: ``retnav-compare``.

A researcher comparing networks, protocols or options (``geometry.shared_error_scale``, the
looks) has several ``retnav-navigate`` output folders. Their ``report.md`` files give one
table each; what decides between them is where every trial stopped and how low it went on
the way, which a mean hides. This module reads the folders' ``summary.json`` and
``trials.csv`` (the world's truth, written by the runner) and writes, into ``output_dir``:

- ``compare.png``: one column per run; each trial's height above the retina at the stop (a
  dot) and a line down to its lowest point, over the run's ``landed`` band (0, stop height +
  tolerance], with the landed and hit counts under each column;
- ``compare.csv`` and ``compare.md``: one row per run (reached, landed, hits, safe stops,
  time-outs, failed trials, mean X / Y error, final clearance mean and min, the lowest point,
  mean time, and which predictor, eye seed and protocol produced it), counted as the runner's
  ``summary.json`` counts; the CSV adds the run's command-line overrides (its ``run.json``)
  and the means of the stop's budget (:func:`retnav.nav.runner.stop_budget`);
- ``budget.png``, where a run's ``trials.csv`` has the stop's budget: per run, each trial's
  fitted retina's error, the constraint's margin and the tip's height over it, which add up
  to its stop's height, so that what lifts one run's stops over another's shows;
- ``config.yaml`` and ``run.json`` of the comparison itself.

    retnav-compare 'runs=[data/navigate/a,data/navigate/b]' 'labels=[paper,looks]'

A run is a folder holding ``summary.json`` and ``trials.csv`` (a one-protocol run), or a
folder whose protocol subfolders each hold them (``protocol=all``): each subfolder is then a
column, labelled ``<label>/<protocol>``.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from retnav.atomic import atomic_write_text
from retnav.errors import ConfigError, DataError
from retnav.nav.config import CompareApp
from retnav.nav.runner import LANDED_TOLERANCE_MM
from retnav.runinfo import write_run_files

if TYPE_CHECKING:
    import pandas as pd

log = logging.getLogger(__name__)

#: trials.csv columns the comparison reads.
TRIAL_COLUMNS = ("trial", "status", "reached", "landed", "hit", "x_error_mm", "y_error_mm",
                 "final_clearance_mm", "min_clearance_mm", "time_s")

#: compare.csv's columns, in order.
TABLE_COLUMNS = ("label", "protocol", "predictor", "predictor_path", "eye_kind", "eye_seed",
                 "trials", "reached", "landed", "hits", "safe_stops", "timeouts", "failed",
                 "mean_x_error_mm", "mean_y_error_mm", "final_clearance_mean_mm",
                 "final_clearance_min_mm", "lowest_mm", "mean_time_s", "stop_height_mm",
                 "landed_tolerance_mm", "fit_error_mean_mm", "margin_mean_mm",
                 "above_margin_mean_mm", "path", "overrides")

#: trials.csv's stop budget (newer runs; absent from older ones), in the order they add up.
BUDGET_COLUMNS = ("fit_error_mm", "margin_mm", "above_margin_mm")


def _is_run(p: Path) -> bool:
    return (p / "summary.json").is_file() and (p / "trials.csv").is_file()


def find_runs(paths: list[str], labels: list[str] | None = None) -> list[tuple[str, Path]]:
    """``(label, folder)`` per protocol run under ``paths`` (see the module's docstring).

    Raises:
        ConfigError: naming ``runs``, when a path holds neither a run nor protocol folders.
    """
    out: list[tuple[str, Path]] = []
    for i, s in enumerate(paths):
        p = Path(s)
        label = labels[i] if labels is not None else (p.name or str(p))
        subs = sorted(q for q in p.iterdir() if _is_run(q)) if p.is_dir() else []
        if _is_run(p):
            if subs:
                log.warning("runs[%d]=%s holds a run and protocol folders (%s): comparing "
                            "the run, not the folders", i, s, ", ".join(q.name for q in subs))
            out.append((str(label), p))
            continue
        if not subs:
            raise ConfigError(f"runs[{i}]", s,
                              "a retnav-navigate output folder holding summary.json and "
                              "trials.csv, or one whose protocol folders hold them")
        out.extend((f"{label}/{q.name}", q) for q in subs)
    return out


def load_run(path: Path) -> tuple[dict[str, Any], pd.DataFrame]:
    """A run's ``summary.json`` (dict) and ``trials.csv`` (a pandas DataFrame).

    Raises:
        DataError: naming the file, when it cannot be read or lacks a column of
            :data:`TRIAL_COLUMNS`.
    """
    import pandas as pd

    f = path / "summary.json"
    try:
        summary = json.loads(f.read_text())
    except (OSError, ValueError) as exc:
        raise DataError(f"{f}: not a readable summary ({exc}); run retnav-navigate again "
                        "into that folder") from exc
    f = path / "trials.csv"
    try:
        trials = pd.read_csv(f)
    except (OSError, ValueError) as exc:
        raise DataError(f"{f}: not a readable trials table ({exc})") from exc
    missing = [c for c in TRIAL_COLUMNS if c not in trials.columns]
    if missing:
        raise DataError(f"{f}: lacks the columns {missing}; it was written by an older "
                        "retnav-navigate, so run that protocol again")
    return summary, trials


def run_row(label: str, path: Path, summary: dict[str, Any], trials: pd.DataFrame
            ) -> dict[str, Any]:
    """One row of ``compare.csv`` (see :data:`TABLE_COLUMNS`), counted from ``trials``
    (heights in mm above the retina, errors in mm, robot frame) as the runner's summary
    counts them: over the trials that did not fail, NaNs left out."""
    done = trials[trials["status"] != "failed"]

    def mean(col: str) -> float:
        if col not in done.columns:
            return math.nan
        v = done[col].astype(float)
        return float(v.mean()) if v.notna().any() else math.nan

    def low(col: str) -> float:
        v = done[col].astype(float)
        return float(v.min()) if v.notna().any() else math.nan

    return {
        "label": label,
        "protocol": summary.get("protocol", ""),
        "predictor": summary.get("predictor", ""),
        "predictor_path": summary.get("predictor_path") or "",
        "eye_kind": summary.get("eye_kind", ""),
        "eye_seed": summary.get("eye_seed", ""),
        "trials": int(len(trials)),
        "reached": int(done["reached"].astype(bool).sum()),
        "landed": int(done["landed"].astype(bool).sum()),
        "hits": int(done["hit"].astype(bool).sum()),
        "safe_stops": int((done["status"] == "safe_stop").sum()),
        "timeouts": int((done["status"] == "timeout").sum()),
        "failed": int(len(trials) - len(done)),
        "mean_x_error_mm": mean("x_error_mm"),
        "mean_y_error_mm": mean("y_error_mm"),
        "final_clearance_mean_mm": mean("final_clearance_mm"),
        "final_clearance_min_mm": low("final_clearance_mm"),
        "lowest_mm": low("min_clearance_mm"),
        "mean_time_s": mean("time_s"),
        "stop_height_mm": float(summary.get("stop_height_mm", 0.0)),
        "landed_tolerance_mm": float(summary.get("landed_tolerance_mm", LANDED_TOLERANCE_MM)),
        "fit_error_mean_mm": mean("fit_error_mm"),
        "margin_mean_mm": mean("margin_mm"),
        "above_margin_mean_mm": mean("above_margin_mm"),
        "path": str(path),
        "overrides": _overrides(path),
    }


def _overrides(path: Path) -> str:
    """The command-line overrides the run was made with (its ``run.json``; the runner writes
    one into every protocol folder), without ``output_dir`` and ``progress``; '' when
    unknown."""
    try:
        cmd = json.loads((path / "run.json").read_text()).get("command") or []
    except (OSError, ValueError):
        return ""
    return " ".join(a for a in cmd[1:] if not a.startswith(("output_dir=", "progress=")))


def _cell(text: Any) -> str:
    """A Markdown table cell: its pipes escaped."""
    return str(text).replace("|", "\\|")


def _markdown(rows: list[dict[str, Any]]) -> str:
    head = ("| run | predictor, eye | reached | landed | hits | safe stops, time-outs, failed | "
            "X / Y (mm) | final clearance mean / min (mm) | lowest (mm) | time (s) |")
    lines = ["# Navigation runs compared (retnav-compare)", "",
             "Counted from each run's trials.csv (the world's truth) over the trials that did "
             "not fail; `landed`: within the run's tolerance (0.05 mm) of the goal in XY, "
             "above the retina and no higher than its stop height + that tolerance.", "",
             head, "|" + "---|" * 10]
    for r in rows:
        pred = r["predictor"] + (f" ({r['predictor_path']})" if r["predictor_path"] else "")
        lines.append(
            f"| {_cell(r['label'])} ({r['protocol']}) | {_cell(pred)}, {r['eye_kind']} "
            f"{r['eye_seed']} | {r['reached']}/{r['trials']} | {r['landed']} | {r['hits']} | "
            f"{r['safe_stops']}, {r['timeouts']}, {r['failed']} | "
            f"{r['mean_x_error_mm']:.3f} / {r['mean_y_error_mm']:.3f} | "
            f"{r['final_clearance_mean_mm']:.3f} / {r['final_clearance_min_mm']:.3f} | "
            f"{r['lowest_mm']:.3f} | {r['mean_time_s']:.2f} |")
    return "\n".join(lines) + "\n"


def _text(label: str) -> str:
    """``label`` for matplotlib: a $ is text, not math mode."""
    return label.replace("$", r"\$")


def compare_figure(out: Path, rows: list[dict[str, Any]], trials: list[pd.DataFrame],
                   ceiling_mm: float, title: str | None = None) -> None:
    """Write ``compare.png`` into ``out``: per run, each trial's stop height (dot, mm above
    the retina) and a line down to its lowest point, over the run's landed band."""
    from retnav.nav.report import _plt, _save

    plt = _plt()
    n = len(rows)
    fig, ax = plt.subplots(figsize=(max(5.0, 1.5 * n + 2.0), 5.2))
    floor = min([0.0] + [r["lowest_mm"] for r in rows if math.isfinite(r["lowest_mm"])])
    lo = min(-0.1, floor - 0.05)
    ax.axhline(0.0, color="k", lw=1)
    ax.text(-0.58, 0.005, "retina", va="bottom", fontsize=7)
    for i, (r, t) in enumerate(zip(rows, trials, strict=True)):
        top = r["stop_height_mm"] + r["landed_tolerance_mm"]
        ax.fill_between([i - 0.4, i + 0.4], 0.0, top, color="tab:green", alpha=0.14, lw=0)
        k = len(t)
        x = i + ((t["trial"].to_numpy() - (k - 1) / 2.0) / max(k, 1)) * 0.7
        stop = t["final_clearance_mm"].astype(float).to_numpy()
        lowest = t["min_clearance_mm"].astype(float).to_numpy()
        shown = stop.clip(max=ceiling_mm)
        above = stop > ceiling_mm
        landed = t["landed"].astype(bool).to_numpy() & ~above
        hit = t["hit"].astype(bool).to_numpy()
        ax.vlines(x, lowest.clip(max=ceiling_mm), shown, color="0.45", lw=0.8, zorder=2)
        ax.scatter(x[landed], shown[landed], s=18, color="tab:green", zorder=3)
        rest = ~landed & ~above
        ax.scatter(x[rest], shown[rest], s=18, color="tab:blue", zorder=3)
        ax.scatter(x[above], shown[above], s=26, color="tab:blue", marker="^", zorder=3)
        # a hit is where the tip went into the retina, at its lowest point, not at the stop
        ax.scatter(x[hit], lowest[hit], s=24, color="tab:red", marker="x", zorder=4)
        ax.text(i, lo + 0.01, f"{r['landed']} landed\n{r['hits']} hits", ha="center",
                va="bottom", fontsize=8)
    ax.set_xticks(range(n), [_text(r["label"]).replace("/", "/\n") for r in rows], fontsize=8)
    ax.set_xlim(-0.6, n - 0.4)
    ax.set_ylim(lo - 0.1, ceiling_mm + 0.05)
    ax.set_ylabel("height above the retina (mm)\ndot: at the stop; line: down to the lowest")
    if title is None:
        seen = dict.fromkeys(f"{r['predictor']}, {r['eye_kind']} eye {r['eye_seed']}"
                             for r in rows)
        title = "; ".join(seen)
    ax.set_title(f"{_text(title)}\ngreen: landed (band: 0 to stop height + tolerance); blue: "
                 f"not landed (too high or low, or off in XY); red x: a hit, at its lowest "
                 f"point; ^: stopped above {ceiling_mm:g} mm", fontsize=9)
    fig.tight_layout()
    _save(fig, out / "compare.png", dpi=110)


def has_budget(trials: pd.DataFrame) -> bool:
    """Whether a run's trials carry the stop's budget (:data:`BUDGET_COLUMNS`), finite for at
    least one trial (rows without a retina constraint have NaN)."""
    return all(c in trials.columns for c in BUDGET_COLUMNS) and bool(
        trials[list(BUDGET_COLUMNS)].astype(float).notna().all(axis=1).any())


def budget_figure(out: Path, rows: list[dict[str, Any]], trials: list[pd.DataFrame]) -> bool:
    """Write ``budget.png`` into ``out`` for the runs whose trials carry the stop's budget:
    per run, three strips (mm) of the trials' fitted retina's error, margin and height over
    it, each with its mean. Returns False (and writes nothing) when no run has one."""
    from retnav.nav.report import _plt, _save

    keep = [(r, t) for r, t in zip(rows, trials, strict=True) if has_budget(t)]
    if not keep:
        return False
    plt = _plt()
    names = ("fitted retina's error\n(+: read high)", "constraint's margin",
             "tip over the margin")
    colours = ("tab:orange", "tab:purple", "tab:gray")
    fig, ax = plt.subplots(figsize=(max(5.0, 1.9 * len(keep) + 2.0), 4.6))
    ax.axhline(0.0, color="k", lw=0.8)
    values = [t[list(BUDGET_COLUMNS)].astype(float).dropna() for _, t in keep]
    floor = min(0.0, *(float(v.to_numpy().min()) for v in values)) - 0.08  # room for counts
    rng = np.random.default_rng(0)  # the strips' jitter, the same on every drawing
    for i, ((r, t), v) in enumerate(zip(keep, values, strict=True)):
        for j, (col, c) in enumerate(zip(BUDGET_COLUMNS, colours, strict=True)):
            x0 = i + (j - 1) * 0.27
            y = v[col].to_numpy()
            ax.scatter(x0 + rng.uniform(-0.07, 0.07, len(y)), y, s=12, color=c, alpha=0.7,
                       label=names[j] if i == 0 else None, zorder=3)
            ax.hlines(float(np.mean(y)), x0 - 0.11, x0 + 0.11, color="k", lw=2, zorder=4)
        clear = t["final_clearance_mm"].astype(float)
        ax.text(i, floor + 0.005, f"stop {clear.mean():.3f} mm\n{r['landed']} landed",
                ha="center", va="bottom", fontsize=8)
    ax.set_xticks(range(len(keep)), [_text(r["label"]).replace("/", "/\n") for r, _ in keep],
                  fontsize=8)
    ax.set_xlim(-0.6, len(keep) - 0.4)
    ax.set_ylim(bottom=floor)
    ax.set_ylabel("mm (the three add up to the stop's height\nabove the retina; bar: mean)")
    ax.set_title("What sets each stop's height: the stop's budget per trial", fontsize=9)
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    _save(fig, out / "budget.png", dpi=110)
    return True


def run_compare(app: CompareApp) -> dict[str, Any]:
    """Compare the runs of ``app`` (validated here) and write compare.png, compare.csv and
    compare.md into ``app.output_dir``; returns the JSON summary (``output_dir``, ``files``
    and one :func:`run_row` per run)."""
    import pandas as pd

    app.validate()
    found = find_runs(app.runs, app.labels)
    rows, trials = [], []
    for label, path in found:
        summary, t = load_run(path)
        rows.append(run_row(label, path, summary, t))
        trials.append(t)
    out = Path(app.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    table = pd.DataFrame(rows, columns=list(TABLE_COLUMNS))
    atomic_write_text(out / "compare.csv", table.to_csv(index=False))
    atomic_write_text(out / "compare.md", _markdown(rows))
    compare_figure(out, rows, trials, app.ceiling_mm, app.title)
    files = ["compare.png", "compare.csv", "compare.md"]
    if budget_figure(out, rows, trials):
        files.append("budget.png")
    return {"output_dir": str(out.resolve()), "files": files, "runs": rows,
            **write_run_files(out, app)}


def json_safe(obj: Any) -> Any:
    """``obj`` with every non-finite float as None, so that the printed summary is JSON."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    return obj
