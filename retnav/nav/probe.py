"""The predictor's error at the geometry step's goal patch, along navigated trials.

A truth-side tool, like the runner's scoring: it runs trials through the sensor boundary and,
each time the tip's true distance to the goal first falls to one of ``marks`` (mm), predicts
the goal patch (``n_px`` pixels within ``radius_px`` of the goal) from that period's frame
and compares it with the world's retina. This is how docs/perception.md measured that the
network's depth is biased where the geometry step first runs (about 3 mm away) and much
less so 1 mm away, which is what ``geometry.refit_distance_mm`` answers.

    retnav-probe protocol=intact_mpc_300um protocol.n_goals=6 predictor=network \\
        predictor.path=data/runs/cpu_small_intact/artifact eye.seed=100

(the navigate config, ``protocol.n_goals`` trials) writes ``probe.csv`` (one row per trial
and mark) and ``probe.png`` into ``output_dir``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

#: The true tip-to-goal distances (mm) at which the patch is probed, farthest first.
DEFAULT_MARKS_MM = (3.0, 2.5, 2.0, 1.5, 1.0, 0.7, 0.5)


def probe_trials(nav: Any, n_trials: int, marks_mm: tuple[float, ...] = DEFAULT_MARKS_MM,
                 n_px: int = 50, radius_px: float = 30.0, predictor: Any = None) -> Any:
    """Navigate ``n_trials`` goals of ``nav``'s protocol (a :class:`Navigator`) and probe the
    patch at each mark.

    Args:
        marks_mm: true tip-to-goal distances (mm), decreasing; each is probed once, at the
            first period at or below it.
        n_px, radius_px: the patch: pixels drawn uniformly in a square of half-side
            ``radius_px`` around the goal (seeded, the same for every trial).
        predictor: wraps the trial's predictor when given (a callable predictor -> predictor),
            e.g. to probe a modelled error; None probes the trial's own.
    Returns:
        A pandas DataFrame, one row per (trial, mark reached): ``trial``, ``mark_mm``,
        ``distance_mm`` (the true distance when probed), ``bias_{x,y,z}_mm`` (mean of
        prediction - truth over the patch, robot frame) and ``mae_z_mm``.
    """
    import pandas as pd

    from retnav.nav.loop import last_command
    from retnav.nav.runner import TrialResult, TrialTrace, protocol_goals

    marks = [float(m) for m in marks_mm]
    if any(b >= a for a, b in zip(marks, marks[1:], strict=False)):
        from retnav.errors import ConfigError
        raise ConfigError("marks_mm", marks, "strictly decreasing distances (mm)")
    pr = nav.app.protocol
    goals = protocol_goals(pr, nav.world.camera)
    offsets = np.random.default_rng(0).uniform(-radius_px, radius_px, (n_px, 2))
    rows: list[dict[str, float]] = []
    for i in range(min(n_trials, len(goals))):
        g = goals[i]
        res, tr = TrialResult(pr.name, i, *g), TrialTrace(goal_px=g)
        inner = nav.predictor_for_trial(i)
        run = nav.begin(i, g, res, tr, predictor=predictor(inner) if predictor else None)
        nav.finish(run, last_command(_probed(nav.world, run, i, g, g + offsets, marks, rows)))
    return pd.DataFrame(rows, columns=["trial", "mark_mm", "distance_mm", "bias_x_mm",
                                       "bias_y_mm", "bias_z_mm", "mae_z_mm"])


def _probed(w: Any, run: Any, trial: int, goal_px: np.ndarray, patch_px: np.ndarray,
            marks: list[float], rows: list[dict[str, float]]) -> Any:
    """``run``'s periods, passed through; at each mark reached, one row onto ``rows``.

    Each period's frame is rendered before its command moves the tip (by up to a few
    hundredths of a mm at 15 Hz), so the truth it is scored against is the world as it was
    when that frame was taken, kept from the end of the period before."""
    todo = list(marks)

    def world_now() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        goal_pt, ok = w.retina_at_pixels(goal_px[None])
        pts, seen = w.retina_at_pixels(patch_px)
        return w.state.p.copy(), (goal_pt[0] if ok[0] else None), pts, seen

    tip, goal_pt, pts, seen = world_now()  # the first period's frame sees this world
    for cmd in run.periods:
        dist = float(np.linalg.norm(goal_pt - tip)) if goal_pt is not None else np.inf
        if todo and dist <= todo[0]:
            mark = todo[0]
            while todo and dist <= todo[0]:
                todo.pop(0)
            d_hat, _ = run.loop.predictor.predict(run.loop.frame, patch_px[seen])
            e = d_hat - (pts[seen] - tip)
            rows.append(dict(trial=trial, mark_mm=mark, distance_mm=dist,
                             bias_x_mm=float(e[:, 0].mean()), bias_y_mm=float(e[:, 1].mean()),
                             bias_z_mm=float(e[:, 2].mean()),
                             mae_z_mm=float(np.abs(e[:, 2]).mean())))
        yield cmd
        tip, goal_pt, pts, seen = world_now()  # what the next period's frame will see


def plot_probe(df: Any, path: Path, title: str) -> None:
    """Z bias (mm) against the true distance (mm), one line per trial, to ``path`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from retnav.atomic import atomic_target

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for t, g in df.groupby("trial"):
        ax.plot(g["distance_mm"], g["bias_z_mm"], "o-", alpha=0.6, label=f"trial {t}")
    m = df.groupby("mark_mm")[["distance_mm", "bias_z_mm"]].mean()
    ax.plot(m["distance_mm"], m["bias_z_mm"], "k-", lw=2.5, label="mean")
    ax.axhline(0.0, color="0.5", lw=0.8)
    ax.invert_xaxis()
    ax.set_xlabel("true tip-to-goal distance (mm)")
    ax.set_ylabel("Z bias at the goal patch (mm)\n+ : retina predicted too high")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    with atomic_target(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)


def run_probe(app: Any) -> dict[str, Any]:
    """Probe ``app``'s protocol (a validated ``NavigateApp``) on its ``protocol.n_goals``
    goals; writes ``probe.csv`` and ``probe.png`` into ``app.output_dir`` and returns the
    summary: per mark (mm), the mean true distance, Z bias and Z error (mm)."""
    from retnav.atomic import atomic_target
    from retnav.nav.runner import Navigator

    df = probe_trials(Navigator(app), app.protocol.n_goals)
    out = Path(app.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    with atomic_target(out / "probe.csv") as tmp:
        df.to_csv(tmp, index=False)
    plot_probe(df, out / "probe.png", f"{app.protocol.name}, {app.predictor.kind}, "
               f"eye {app.eye.kind} seed {app.eye.seed}")
    means = df.groupby("mark_mm")[["distance_mm", "bias_z_mm", "mae_z_mm"]].mean()
    return {"probe": str(out / "probe.csv"), "trials": int(df["trial"].nunique()),
            "by_mark_mm": {f"{m:g}": {k: round(float(v), 4) for k, v in row.items()}
                           for m, row in means.sort_index(ascending=False).iterrows()}}
