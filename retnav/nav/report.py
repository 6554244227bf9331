"""Figures and the Markdown report of navigation runs (Table I beside the paper's).

Per protocol folder: ``landing.png`` (goals in white, landing positions in green, over the
microscope image, as the paper's figure), ``forces.png`` (scleral force against time for each
trial, with the safe limit ``sclera.safe_limit_mN``, 115 mN by default), ``side.png``
(side-view tip paths over the retina, and the clearance against time). ``report.md`` holds
Table I and the issue's targets.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from retnav.atomic import atomic_target, atomic_write_text
from retnav.nav.config import PAPER_TABLE_I


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: Path, dpi: int = 100) -> None:
    with atomic_target(path) as tmp:
        fig.savefig(tmp, dpi=dpi)
    _plt().close(fig)


def protocol_figures(out: Path, app: Any, world: Any, goals: np.ndarray, results: list[Any],
                     traces: list[Any]) -> None:
    """Write landing.png, forces.png and side.png for one protocol run into ``out``.

    ``goals``: (N, 2) goal pixels; ``results``, ``traces``: the runner's per-trial outcome
    and time series (robot frame, mm, mN, s).
    """
    _landing_figure(out, app, world, goals, results, traces)
    _forces_figure(out, app, results, traces)
    _side_figure(out, world, results, traces)


def _landing_figure(out: Path, app: Any, world: Any, goals: np.ndarray, results: list[Any],
                    traces: list[Any]) -> None:
    """``landing.png``: goals and landing positions (px) over the image, tip lifted away."""
    plt = _plt()
    world.stage = type(world.stage)(type(app.drift)())  # no drift for the picture
    world.reset(t=0.0)
    c = goals.mean(axis=0)
    tip = world.default_tip(4.0, tuple(world.retina_at_pixels(c[None])[0][0, :2] + [3.0, -3.0]))
    world.reset(world.rcm_state(tip), t=0.0)
    img = world.render(noise=False)
    fig, ax = plt.subplots(figsize=(7, 5.4))
    ax.imshow(img)
    ax.scatter(goals[:, 0], goals[:, 1], s=30, facecolors="none", edgecolors="white",
               linewidths=1.2, label="goal")
    land = []
    for r, tr in zip(results, traces, strict=True):
        if r.status == "failed" or tr.goal_p is None or tr.landing_px is None:
            continue
        g_px = world.project(tr.goal_p[None])[0]
        land.append(tr.goal_px + (tr.landing_px - g_px))  # relative to the (moved) goal
    if land:
        land = np.asarray(land)
        ax.scatter(land[:, 0], land[:, 1], s=14, c="lime", label="landing")
    half = max(60.0, 0.9 * float(np.ptp(goals, axis=0).max() if len(goals) > 1 else 60.0))
    ax.set_xlim(c[0] - 1.6 * half, c[0] + 1.6 * half)
    ax.set_ylim(c[1] + 1.2 * half, c[1] - 1.2 * half)
    hits = sum(r.hit for r in results)
    ax.set_title(f"{app.protocol.name}: {sum(r.reached for r in results)}/{len(results)} "
                 f"reached, {sum(r.landed for r in results)} landed, {hits} hits")
    ax.legend(loc="lower right", fontsize=8)
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")
    _save(fig, out / "landing.png")


#: The paper's scleral-force figure (Fig. 7): mean and the level no trial exceeded, mN.
PAPER_FORCES_MN = {"force_mpc": (11.97, 30.0), "force_drift": (21.75, 60.0)}


def _forces_figure(out: Path, app: Any, results: list[Any], traces: list[Any]) -> None:
    """``forces.png``: the scleral force (mN) against time (s), with the safe limit and, for
    the paper's two force studies, the paper's measured mean and maximum beside it."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 3.8))
    for r, tr in zip(results, traces, strict=True):
        if tr.t:
            ax.plot(tr.t, tr.force_mN, lw=1, label=f"trial {r.trial}")
    limit = float(app.sclera.safe_limit_mN)
    ax.axhline(limit, color="red", ls="--", lw=1.2, label=f"{limit:g} mN safe limit")
    if app.protocol.name in PAPER_FORCES_MN:
        mean, most = PAPER_FORCES_MN[app.protocol.name]
        ax.axhline(mean, color="black", ls=":", lw=1.2, label=f"paper: mean {mean:g} mN")
        ax.axhline(most, color="grey", ls="-.", lw=1.0, label=f"paper: all below {most:g} mN")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("scleral force (mN)")
    top = max([max(tr.force_mN) for tr in traces if tr.force_mN] + [1.0])
    ax.set_ylim(0, max(limit * 1.1, top * 1.1))
    ax.set_title(f"{app.protocol.name}: scleral force per trial")
    ax.grid(alpha=0.3)
    if len(results) <= 12:
        ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    _save(fig, out / "forces.png")


def _side_figure(out: Path, world: Any, results: list[Any], traces: list[Any]) -> None:
    """``side.png``: height over the goal (mm) along each path, and clearance against time."""
    plt = _plt()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4))
    for r, tr in zip(results, traces, strict=True):
        if not tr.t or tr.goal_p is None:
            continue
        P = np.asarray(tr.tip_p)
        horiz = np.linalg.norm(P[:, :2] - tr.goal_p[:2], axis=1)
        a1.plot(horiz, P[:, 2] - tr.goal_p[2], lw=1)
        a2.plot(tr.t, tr.clearance_mm, lw=1)
        if r.trial == 0:
            xs = np.linspace(0, max(horiz.max(), 0.5), 80)
            d = (P[0, :2] - tr.goal_p[:2])
            d = d / (np.linalg.norm(d) + 1e-12)
            xy = tr.goal_p[:2] + xs[:, None] * d
            a1.plot(xs, world.surface_z(xy) - tr.goal_p[2], "k-", lw=2,
                    label="retina (trial 0's path)")
    a1.set_xlabel("horizontal distance to the goal (mm)")
    a1.set_ylabel("height above the goal (mm)")
    a1.set_title("side view of the tip paths")
    a1.legend(fontsize=8)
    a1.grid(alpha=0.3)
    a2.axhline(0.0, color="red", lw=1, ls="--", label="contact")
    a2.set_xlabel("time (s)")
    a2.set_ylabel("clearance above the retina (mm)")
    a2.set_yscale("symlog", linthresh=0.05)
    a2.set_title("clearance")
    a2.legend(fontsize=8)
    a2.grid(alpha=0.3)
    fig.tight_layout()
    _save(fig, out / "side.png")


def rebuild_report(folder: Path) -> Path:
    """Rewrite ``folder/report.md`` from the ``summary.json`` of its protocol subfolders."""
    import json

    from retnav.nav.config import ALL_PROTOCOLS

    subs = [folder / n / "summary.json" for n in ALL_PROTOCOLS]
    summaries = [json.loads(p.read_text()) for p in subs if p.is_file()]
    return write_report(folder, summaries, folder)


def _f(v: Any, nd: int = 4) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    return f"{v:.{nd}f}" if isinstance(v, float) else str(v)


def _paper(v: Any, nd: int = 4) -> str:
    if v is None:
        return "N/A"
    if isinstance(v, tuple):
        return " / ".join(_f(float(x), nd) if isinstance(x, float) else str(x) for x in v)
    return _f(float(v), nd) if isinstance(v, float) else str(v)


def targets(s: dict[str, Any]) -> list[str]:
    """The issue's targets that apply to a summary, each 'met' or 'not met'."""
    out = []
    name = s["protocol"]

    def check(label: str, ok: bool) -> None:
        out.append(f"{label}: **{'met' if ok else 'not met'}**")

    x, y, t = s["mean_x_error_mm"], s["mean_y_error_mm"], s["mean_time_s"]
    if name == "intact_mpc_300um":
        check("X and Y error <= 0.02 mm", x is not None and y is not None and max(x, y) <= 0.02)
        check("0 hits", s["hits"] == 0)
        check("mean time <= 5 s", t is not None and t <= 5.0)
    if name == "intact_mpc_100um":
        check("X and Y error <= 0.025 mm", x is not None and y is not None and max(x, y) <= 0.025)
        check("0 hits", s["hits"] == 0)
    if name.startswith("intact_drift"):
        check("all goals reached", s["reached"] == s["n_goals"])
        check("error <= 0.03 mm", x is not None and y is not None and max(x, y) <= 0.03)
        check("0 hits", s["hits"] == 0)
    if name == "force_mpc":
        m, mx = s["mean_scleral_force_mN"], s["max_scleral_force_mN"]
        check("mean scleral force <= 10 mN", m is not None and m <= 10.0)
        check("max scleral force <= 30 mN", mx is not None and mx <= 30.0)
    if name == "force_drift":
        mx = s["max_scleral_force_mN"]
        check("max scleral force <= 60 mN", mx is not None and mx <= 60.0)
    if s.get("max_scleral_force_mN") is not None:
        check(f"never above {s.get('safe_limit_mN', 115.0):g} mN", not s["force_above_safe_limit"])
    return out


def predictor_label(s: dict[str, Any]) -> str:
    """Which predictor produced a summary's row: ``oracle`` or ``network (`path`)``."""
    if s.get("predictor") == "network":
        return f"network (`{s.get('predictor_path')}`)"
    return str(s.get("predictor", "?"))


def write_report(folder: Path, summaries: list[dict[str, Any]], fig_root: Path) -> Path:
    """``report.md`` in ``folder``: Table I (ours beside the paper's), targets, figures."""
    folder.mkdir(parents=True, exist_ok=True)
    lines = ["# Navigation benchmark (the paper's Table I in simulation)", ""]
    lines += ["Eye seed " + ", ".join(sorted({str(s["eye_seed"]) for s in summaries})) + ".", "",
              "| protocol | predictor | goals | reached | landed | mean X error (mm) | "
              "mean Y error (mm) | final clearance mean / min (mm) | mean time (s) | hits | "
              "mean / max scleral force (mN) | paper X | paper Y | paper time | paper hits |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in summaries:
        p = PAPER_TABLE_I.get(s["protocol"]) or {}
        lines.append(
            f"| {s['protocol']} | {predictor_label(s)} | {s['n_goals']} | {s['reached']} | "
            f"{s.get('landed', '—')} | {_f(s['mean_x_error_mm'])} "
            f"| {_f(s['mean_y_error_mm'])} | {_f(s.get('final_clearance_mean_mm'), 3)} / "
            f"{_f(s.get('final_clearance_min_mm'), 3)} | {_f(s['mean_time_s'], 2)} | "
            f"{s['hits']} | "
            f"{_f(s['mean_scleral_force_mN'], 1)} / {_f(s['max_scleral_force_mN'], 1)} | "
            f"{_paper(p.get('x'))} | {_paper(p.get('y'))} | {_paper(p.get('time'), 3)} | "
            f"{_paper(p.get('hits'))} |")
    lines += ["", "Errors are |tip - goal| in X and Y at the stop, in the world's truth (the "
              "goal moves with the eye under drift); a hit is any contact with the retina "
              "during the trial; forces are the scleral force at the incision. "
              "*Reached* is the controller's own belief (its stop rule on the predicted "
              "distance); *landed* is the truth's: the tip ended within 0.05 mm of the goal "
              "in XY (the norm of the X and Y errors), above the retina, and no higher than "
              "the protocol's stop distance plus 0.05 mm (0.3 mm for the rows with the "
              "loose 300 um stop). The final clearance is the tip's "
              "height above the retina at the stop.", ""]
    budget = [s for s in summaries if s.get("fit_error_mean_mm") is not None]
    if budget:
        lines += ["The stop's budget, mean over the trials (mm): the final clearance is the "
                  "fitted retina's error (+: read high) plus the chance constraint's margin "
                  "over it plus the tip's height over that margin.", ""]
        lines += [f"- {s['protocol']}: {_f(s.get('final_clearance_mean_mm'), 3)} = "
                  f"{_f(s['fit_error_mean_mm'], 3)} + {_f(s.get('margin_mean_mm'), 3)} + "
                  f"{_f(s.get('above_margin_mean_mm'), 3)}" for s in budget]
        lines.append("")
    extra = [s for s in summaries if s["failed"] or s["timeouts"] or s["safe_stops"]]
    for s in extra:
        lines.append(f"- {s['protocol']}: {s['failed']} failed, {s['timeouts']} timeouts, "
                     f"{s['safe_stops']} safe stops. " + "; ".join(s["errors"][:3]))
    lines += ["", "## Targets", ""]
    for s in summaries:
        t = targets(s)
        if t:
            lines.append(f"- **{s['protocol']}**: " + "; ".join(t))
    by = {s["protocol"]: s for s in summaries}
    if "open_sky_no_cc" in by and "open_sky_cc" in by:
        a, b = by["open_sky_no_cc"]["hits"], by["open_sky_cc"]["hits"]
        lines.append(f"- **open sky**: the chance constraint reduces hits ({a} → {b}): "
                     f"**{'met' if b < a else 'not met'}**")
    lines += ["", "## Figures", ""]
    for s in summaries:
        sub = Path(os.path.relpath(fig_root / s["protocol"], folder)) if len(summaries) > 1 \
            else Path(".")
        lines += [f"### {s['protocol']}", "",
                  f"![landing]({sub / 'landing.png'}) ", f"![forces]({sub / 'forces.png'})",
                  f"![side]({sub / 'side.png'})", ""]
    path = folder / "report.md"
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path
