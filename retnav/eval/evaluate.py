"""``retnav-evaluate`` / ``evaluate.py``: an exported network on a cache, by distance group.

    retnav-evaluate artifact=data/runs/train/artifact [cache_dir=...] [output_dir=...]

On the training cache (the default: the one recorded in the artifact) it splits the samples
as the training did, into ``train``, ``val`` and (if the training held eyes out)
``holdout``. On a *foreign* cache, one whose manifest digest differs from the artifact's
``cache_manifest_hash``, all of it is one ``test`` split: none of it was seen in training,
and the training's trajectory rule would mislabel part of it "train". Each split is
predicted (or a random ``max_samples`` of it) through the artifact, exactly as navigation
does, and ``output_dir`` gets:

* ``errors.csv``: one row per sample: split, eye, trajectory, row, ``distance_mm`` = |d|,
  truth ``d_{x,y,z}_mm`` and error ``err_{x,y,z}_mm`` = prediction - truth (mm, robot frame);
* ``groups.csv``: per split, distance group and axis: n, mean |error|, median, bias, std,
  sigma^2 (mm, mm^2);
* ``slant.csv``: per split, within the last ``slant_within_mm``, Z error by the approach's
  slant |d_xy| / |d| (0 = coming straight down, as the navigation loop ends; 1 = sideways):
  n, bias and mean |error| (mm). A depth cue learnt from slanted approaches reads a vertical
  one differently (docs/perception.md);
* ``error_by_distance.png``: box plots of |error| by distance group per axis, the splits side
  by side (the paper's figure);
* ``report.md``: the mean errors per axis beside the paper's, within the last 2 mm, by group;
* ``config.yaml`` and ``run.json`` (:mod:`retnav.runinfo`) and ``summary.json``;
* with ``write_sidecar`` (default: on the training cache only), the artifact's sidecar gets
  ``val_error_table`` and ``sigma2_table`` (the geometry fit's weights, which navigation
  reads) from the ``val`` split (``test`` on a foreign cache).
"""

from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from retnav.atomic import atomic_target, atomic_write_text
from retnav.errors import ConfigError, DataError
from retnav.eval.config import EvaluateApp
from retnav.eval.metrics import (
    AXES,
    PAPER_MAE_MM,
    check_edges,
    error_table,
    group_index,
    group_labels,
    sigma2_table,
)
from retnav.runinfo import write_run_files

__all__ = ["EvaluateApp", "box_plot", "error_frame", "group_frame", "predict_indices",
           "run_evaluate", "write_report"]
log = logging.getLogger(__name__)
ERROR_COLUMNS = ["split", "eye", "traj_id", "row", "distance_mm", "d_x_mm", "d_y_mm", "d_z_mm",
                 "err_x_mm", "err_y_mm", "err_z_mm"]
GROUP_COLUMNS = ["split", "group_mm", "axis", "n", "mean_abs_mm", "median_abs_mm", "mean_mm",
                 "std_mm", "sigma2_mm2"]


def _subset(idx: np.ndarray, n: int, seed: int) -> np.ndarray:
    if idx.size <= n:
        return idx
    return np.sort(np.random.default_rng(seed).choice(idx, size=n, replace=False))


def predict_indices(predictor: Any, cache: Any, idx: np.ndarray, progress: bool = False,
                    desc: str = "") -> np.ndarray:
    """Predictions d_hat (N, 3) mm for cache rows ``idx`` (N,), one forward per sample."""
    a = cache.arrays
    out = np.empty((idx.size, 3), dtype=np.float64)
    it: Any = range(idx.size)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=desc, unit="sample", leave=False)
    angle = a.get("angle")
    light = a.get("light") if getattr(predictor, "light_cond", False) else None
    if getattr(predictor, "light_cond", False) and light is None:
        raise DataError(f"{cache.path}: the artifact is light-conditioned and reads the "
                        "cache's light.npy, which this cache lacks; prepare it again with this "
                        "version")
    for k in it:
        i = int(idx[k])
        d, _ = predictor.predict_resized(np.asarray(a["images"][i]),
                                         np.asarray(a["goal_px"][i], np.float32)[None],
                                         None if angle is None else angle[i:i + 1],
                                         None if light is None else light[i:i + 1])
        out[k] = d[0]
    return out


def error_frame(split: str, pred: np.ndarray, truth: np.ndarray, eye: np.ndarray,
                traj: np.ndarray, rows: np.ndarray) -> pd.DataFrame:
    """One ``errors.csv`` row per sample (:data:`ERROR_COLUMNS`).

    Args:
        split: the split's name.
        pred, truth: (N, 3) predicted and true tip-to-goal vectors d (mm, robot frame).
        eye, traj, rows: (N,) eye seed, trajectory id and cache row of each sample.
    """
    err = pred - truth
    df = pd.DataFrame({"split": split, "eye": eye.astype(int), "traj_id": traj.astype(int),
                       "row": rows.astype(int),
                       "distance_mm": np.linalg.norm(truth, axis=1)})
    for a, ax in enumerate(AXES):
        df[f"d_{ax}_mm"] = truth[:, a]
    for a, ax in enumerate(AXES):
        df[f"err_{ax}_mm"] = err[:, a]
    return df[ERROR_COLUMNS]


def group_frame(errors: pd.DataFrame, edges_mm: np.ndarray) -> pd.DataFrame:
    """The error statistics by split, distance group and axis (:data:`GROUP_COLUMNS`).

    Args:
        errors: an :func:`error_frame` (several splits concatenated).
        edges_mm: (G + 1,) group edges (mm); a group with no sample has n = 0 and NaN figures.

    Returns:
        one row per (split, group, axis), splits in their order of appearance: n, mean
        |error|, median |error|, mean (bias), std (population) and sigma^2 = mean squared
        error, all mm or mm^2; the same figures as :func:`error_table`'s groups.
    """
    labels = group_labels(edges_mm)
    g = group_index(errors["distance_mm"].to_numpy(), edges_mm)
    long = errors.assign(group_mm=pd.Categorical.from_codes(g, labels)).melt(
        id_vars=["split", "group_mm"], value_vars=[f"err_{ax}_mm" for ax in AXES],
        var_name="axis", value_name="err")
    long["axis"] = pd.Categorical(long["axis"].str[4], categories=list(AXES))
    long["split"] = pd.Categorical(long["split"], categories=list(dict.fromkeys(errors["split"])))
    long["abs"] = long["err"].abs()
    long["sq"] = long["err"] ** 2
    grouped = long.groupby(["split", "group_mm", "axis"], observed=False)
    out = pd.DataFrame({
        "n": grouped["err"].size(),
        "mean_abs_mm": grouped["abs"].mean(),
        "median_abs_mm": grouped["abs"].median(),
        "mean_mm": grouped["err"].mean(),
        "std_mm": grouped["err"].std(ddof=0),
        "sigma2_mm2": grouped["sq"].mean(),
    }).reset_index()
    return out[GROUP_COLUMNS]


SLANT_EDGES = (0.0, 0.3, 0.6, 0.85, 1.0)
SLANT_COLUMNS = ["split", "slant", "n", "mean_z_mm", "mean_abs_z_mm"]


def slant_frame(errors: pd.DataFrame, within_mm: float = 1.0,
                edges: tuple[float, ...] = SLANT_EDGES) -> pd.DataFrame:
    """Z error near the goal by approach slant (:data:`SLANT_COLUMNS`).

    Args:
        errors: an :func:`error_frame`; samples with 0 < ``distance_mm`` < ``within_mm``
            count (at the goal itself the slant is undefined).
        edges: slant-group edges in [0, 1], slant = |d_xy| / |d| (the last group includes 1).

    Returns:
        one row per (split, slant group): n, mean Z error (bias; + = the goal read too high)
        and mean |Z error|, mm; groups with no sample have n = 0 and NaN figures.
    """
    dist = errors["distance_mm"]
    near = errors[(dist < within_mm) & (dist > 1e-6)]
    slant = np.hypot(near["d_x_mm"], near["d_y_mm"]) / near["distance_mm"]
    labels = group_labels(np.asarray(edges))
    g = np.clip(np.searchsorted(np.asarray(edges), slant.to_numpy(), side="right") - 1,
                0, len(labels) - 1)
    df = pd.DataFrame({
        "split": pd.Categorical(near["split"], categories=list(dict.fromkeys(errors["split"]))),
        "slant": pd.Categorical.from_codes(g, labels),
        "err": near["err_z_mm"].to_numpy()})
    df["abs"] = df["err"].abs()
    grouped = df.groupby(["split", "slant"], observed=False)
    out = pd.DataFrame({"n": grouped["err"].size(), "mean_z_mm": grouped["err"].mean(),
                        "mean_abs_z_mm": grouped["abs"].mean()})
    return out.reset_index()[SLANT_COLUMNS]


def _slant_section(slant: pd.DataFrame, within_mm: float) -> list[str]:
    lines = [f"## Z error within the last {within_mm:g} mm by approach slant", "",
             "slant = |d_xy| / |d|: 0 is straight down (how the navigation loop ends its "
             "approach), 1 sideways. Bias + = the goal read too high.", "",
             "| split | slant | n | Z bias | Z mean abs |", "|---|---|---|---|---|"]
    for r in slant.itertuples(index=False):
        lines.append(f"| {r.split} | {r.slant} | {r.n} | "
                     f"{_fmt(None if pd.isna(r.mean_z_mm) else r.mean_z_mm)} | "
                     f"{_fmt(None if pd.isna(r.mean_abs_z_mm) else r.mean_abs_z_mm)} |")
    return lines + [""]


def _write_csv(path: Path, df: pd.DataFrame, decimals: int) -> None:
    with atomic_target(path) as tmp:
        df.round(decimals).to_csv(tmp, index=False)


def box_plot(per_split: dict[str, tuple[np.ndarray, np.ndarray]], edges: np.ndarray,
             path: Path, title: str) -> None:
    """Box plots of |error| (mm) by distance group, one panel per axis, splits side by side.

    Args:
        per_split: split name -> (err (N, 3) mm, distance (N,) mm).
        edges: (G + 1,) group edges (mm).
        path: PNG to write (atomically).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = group_labels(edges)
    names = list(per_split)
    colours = {"train": "#4C72B0", "val": "#DD8452", "holdout": "#55A868",
               "test": "#8172B3"}
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.2), sharey=True)
    width = 0.8 / max(1, len(names))
    for a, ax in enumerate(axes):
        for s, name in enumerate(names):
            err, dist = per_split[name]
            g = group_index(dist, edges)
            data = [np.abs(err[g == i, a]) for i in range(len(labels))]
            pos = np.arange(len(labels)) + (s - (len(names) - 1) / 2) * width
            keep = [i for i, d in enumerate(data) if d.size]
            if not keep:
                continue
            bp = ax.boxplot([data[i] for i in keep], positions=pos[keep], widths=width * 0.9,
                            patch_artist=True, showfliers=False)
            for patch in bp["boxes"]:
                patch.set_facecolor(colours.get(name, "#999999"))
                patch.set_alpha(0.75)
            for med in bp["medians"]:
                med.set_color("black")
        ax.set_xticks(np.arange(len(labels)), labels)
        ax.set_xlabel("tip-to-goal distance |d| (mm)")
        ax.set_title(f"{AXES[a].upper()} error")
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("|prediction - truth| (mm)")
    handles = [plt.Rectangle((0, 0), 1, 1, color=colours.get(n, "#999999"), alpha=0.75)
               for n in names]
    fig.legend(handles, names, loc="upper right")
    fig.suptitle(title)
    fig.tight_layout()
    with atomic_target(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def _fmt(v: Any) -> str:
    return "—" if v is None else f"{v:.3f}"


def _group_section(groups: pd.DataFrame) -> list[str]:
    """Markdown tables, one per split: mean |error| and sigma^2 by distance group."""
    lines: list[str] = []
    for split, g in groups.groupby("split", observed=True, sort=False):
        wide = g.pivot(index="group_mm", columns="axis", values=["mean_abs_mm", "sigma2_mm2"])
        n = g.groupby("group_mm", observed=False)["n"].first()
        lines += [f"### {split}", "", "| distance (mm) | n | X | Y | Z | sigma² X | sigma² Y | "
                  "sigma² Z |", "|---|---|---|---|---|---|---|---|"]
        for label in wide.index:
            m = [wide.loc[label, ("mean_abs_mm", ax)] for ax in AXES]
            s2 = [wide.loc[label, ("sigma2_mm2", ax)] for ax in AXES]
            lines.append(f"| {label} | {int(n[label])} | "
                         + " | ".join(_fmt(None if pd.isna(v) else v) for v in m) + " | "
                         + " | ".join("—" if pd.isna(v) else f"{v:.2e}" for v in s2) + " |")
        lines.append("")
    return lines


def write_report(path: Path, tables: dict[str, dict[str, Any]], groups: pd.DataFrame,
                 kind: str, meta: dict[str, Any], png: str,
                 slant: pd.DataFrame | None = None, slant_within_mm: float = 1.0) -> None:
    """The Markdown report: mean errors beside the paper's, last-mm errors, group tables.

    Args:
        tables: split -> :func:`error_table` (mm).
        groups: the :func:`group_frame` of the same errors.
        kind: the eye kind(s) of the cache, for the paper's row.
        meta: ``artifact``, ``cache_dir``, ``max_samples``, ``wall_s`` and, for a foreign
            cache, ``note``.
        png: the box plot's file name (relative to the report).
        slant: the :func:`slant_frame` of the same errors, if any, within
            ``slant_within_mm``.
    """
    paper = PAPER_MAE_MM.get(kind)
    lines = [f"# Depth-perception evaluation ({kind})", "",
             f"Artifact: `{meta['artifact']}`  ", f"Cache: `{meta['cache_dir']}`  ",
             f"Samples predicted per split: at most {meta['max_samples']}; "
             f"evaluated in {meta['wall_s']:.0f} s.", ""]
    if meta.get("note"):
        lines += [meta["note"], ""]
    lines += ["## Mean absolute error per axis (mm)", "",
              "| split | n | X | Y | Z | X last | Y last | Z last |",
              "|---|---|---|---|---|---|---|---|"]
    for name, t in tables.items():
        m = t["mean_abs_mm"] or [None] * 3
        ml = t["mean_abs_last_mm"] or [None] * 3
        lines.append(f"| {name} | {t['n']} | " + " | ".join(_fmt(v) for v in m) + " | "
                     + " | ".join(_fmt(v) for v in ml) + " |")
    if paper:
        lines.append(f"| paper (validation) | — | {paper[0]:.3f} | {paper[1]:.3f} | "
                     f"{paper[2]:.3f} | — | — | — |")
    last = next(iter(tables.values()))["last_mm"]
    lines += ["", f"'last' columns: samples with |d| < {last:g} mm.", ""]
    if paper and "val" in tables and tables["val"]["mean_abs_mm"]:
        v = tables["val"]["mean_abs_mm"]
        ok = all(a <= b for a, b in zip(v, paper, strict=True))
        lines.append(f"Validation error <= the paper's on every axis: "
                     f"**{'met' if ok else 'not met'}**.")
        vl = tables["val"]["mean_abs_last_mm"]
        if vl is not None:
            lines.append(f"Validation error within the last {last:g} mm <= 0.05 mm per axis "
                         f"(issue target, paper-scale data): "
                         f"**{'met' if max(vl) <= 0.05 else 'not met'}**; <= 0.1 mm (CPU "
                         f"recipe target): **{'met' if max(vl) <= 0.1 else 'not met'}**.")
        lines.append("")
    lines += [f"![error by distance]({png})", "", "## By distance group (mean |error|, mm)", ""]
    lines += _group_section(groups)
    if slant is not None:
        lines += _slant_section(slant, slant_within_mm)
    atomic_write_text(path, "\n".join(lines) + "\n")


def _is_foreign(app: EvaluateApp, meta: dict[str, Any], digest: str | None,
                training_cache: str | None) -> bool:
    """Whether the evaluated cache is not the one the artifact was trained on."""
    recorded = meta.get("cache_manifest_hash")
    if recorded:
        return digest != recorded
    # no digest recorded: only the recorded path can vouch for the cache
    if app.cache_dir is None or training_cache is None:
        return app.cache_dir is not None
    return Path(app.cache_dir).resolve() != Path(training_cache).resolve()


def resolved_output_dir(app: EvaluateApp) -> Path:
    """``app.output_dir``, or ``<artifact>/../eval`` when null."""
    return Path(app.output_dir or Path(app.artifact).resolve().parent / "eval")


def _splits(app: EvaluateApp, cache: Any, data: dict[str, Any],
            foreign: bool) -> dict[str, np.ndarray]:
    """Split name -> (M,) in-range cache rows: ``test`` (all) on a foreign cache, else the
    training's ``train``/``val``/``holdout`` by its trajectory rule."""
    from retnav.data.dataset import split_by_trajectory

    a = cache.arrays
    in_range = np.asarray(a["in_range"])
    if foreign:
        splits = {"test": np.arange(in_range.size)}
    else:
        tr, va, ho = split_by_trajectory(a["traj_id"], a["eye_id"],
                                         data.get("val_fraction", 0.25),
                                         data.get("split_seed", 0),
                                         data.get("holdout_eyes", []))
        splits = {"train": tr, "val": va, "holdout": ho}
    return {k: v[in_range[v]] for k, v in splits.items()}


def _predict_splits(app: EvaluateApp, predictor: Any, cache: Any,
                    splits: dict[str, np.ndarray], edges: np.ndarray
                    ) -> tuple[pd.DataFrame, dict[str, dict[str, Any]],
                               dict[str, tuple[np.ndarray, np.ndarray]]]:
    """Predict each split (a ``max_samples`` subset) and tabulate its errors.

    Returns:
        the :func:`error_frame` of all splits; split -> :func:`error_table`; split ->
        (err (N, 3) mm, distance (N,) mm) for the box plot. Empty splits are left out.
    """
    a = cache.arrays
    d_all = np.asarray(a["d"], dtype=np.float64)
    frames: list[pd.DataFrame] = []
    tables: dict[str, dict[str, Any]] = {}
    per_split: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for s_i, (name, idx) in enumerate(splits.items()):
        if idx.size == 0:
            continue
        idx = _subset(idx, app.max_samples, app.seed + s_i)
        pred = predict_indices(predictor, cache, idx, app.progress, f"evaluate {name}")
        truth = d_all[idx]
        df = error_frame(name, pred, truth, np.asarray(a["eye_id"])[idx],
                         np.asarray(a["traj_id"])[idx], idx)
        frames.append(df)
        dist = df["distance_mm"].to_numpy()
        tables[name] = error_table(pred - truth, dist, edges, app.last_mm)
        per_split[name] = (pred - truth, dist)
    errors = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(
        columns=ERROR_COLUMNS)
    return errors, tables, per_split


def run_evaluate(app: EvaluateApp) -> dict[str, Any]:
    """Evaluate as ``app`` says (see the module docstring).

    Returns:
        a JSON-able summary (also ``summary.json``): report and plot paths, eye kind,
        whether the cache is foreign, the splits, per split mean |error| and within the
        last ``last_mm`` (3,) mm, sample counts, whether the sidecar was written, wall time.
    """
    from retnav.data.cache import load_cache
    from retnav.model.export import load_predictor, read_sidecar, update_sidecar

    app.validate()
    t0 = time.perf_counter()
    out = resolved_output_dir(app)
    meta = read_sidecar(app.artifact)
    training = meta.get("training") or {}
    data = training.get("data") or {}
    cache_dir = app.cache_dir or data.get("cache_dir")
    if not cache_dir:
        raise ConfigError("cache_dir", cache_dir,
                          "the cache's folder (the artifact does not record its training cache)")
    predictor = load_predictor(app.artifact, backend=app.backend)
    cache = load_cache(cache_dir, image_size=predictor.input_size, bins=predictor.bins)
    digest = cache.manifest.get("digest")
    foreign = _is_foreign(app, meta, digest, data.get("cache_dir"))
    # The sidecar's variances are the float32 graph's, which navigation's "auto" loads; an
    # int8 evaluation writes them only when asked.
    default_write = not foreign and app.backend != "onnx_int8"
    write_sidecar = default_write if app.write_sidecar is None else app.write_sidecar
    files = write_run_files(out, app)
    note = None
    if foreign:
        note = (f"This cache is not the one the model was trained on (manifest {digest}, "
                f"trained on {meta.get('cache_manifest_hash')}): all of it is the `test` split.")
        log.info("%s", note)
    edges = check_edges([*app.groups_mm, math.inf])
    errors, tables, per_split = _predict_splits(app, predictor, cache,
                                                _splits(app, cache, data, foreign), edges)
    if not tables:
        raise DataError(f"{cache_dir}: no in-range samples to evaluate")
    groups = group_frame(errors, edges)
    _write_csv(out / "errors.csv", errors, 5)
    _write_csv(out / "groups.csv", groups, 6)
    slant = slant_frame(errors, app.slant_within_mm)
    _write_csv(out / "slant.csv", slant, 6)
    kinds = sorted({s.get("eye_kind", "?") for s in cache.manifest.get("sources", [])}) \
        if foreign else training.get("cache_eye_kinds") or sorted(
            {s.get("eye_kind", "?") for s in cache.manifest.get("sources", [])})
    kind = kinds[0] if len(kinds) == 1 else "+".join(kinds)
    png = "error_by_distance.png"
    box_plot(per_split, edges, out / png, f"{kind}: error by tip-to-goal distance")
    wall = time.perf_counter() - t0
    info = {"artifact": str(Path(app.artifact).resolve()), "cache_dir": str(cache_dir),
            "max_samples": app.max_samples, "wall_s": wall, "note": note}
    write_report(out / "report.md", tables, groups, kind, info, png, slant, app.slant_within_mm)
    ref = "val" if "val" in tables else next(iter(tables))
    if write_sidecar:
        if app.backend == "onnx_int8":  # navigation's float32 graph reads them too
            log.warning("%s: writing the int8 graph's variances into the sidecar", app.artifact)
        update_sidecar(app.artifact, val_error_table={"split": ref, **tables[ref]},
                       sigma2_table=sigma2_table(tables[ref]),
                       evaluation={"output_dir": str(out), "splits": list(tables),
                                   "foreign_cache": foreign, "cache_manifest_hash": digest,
                                   "backend": app.backend})
    summary = {
        "report": str(out / "report.md"),
        "plot": str(out / png),
        "eye_kind": kind,
        "foreign_cache": foreign,
        "splits": list(tables),
        "mean_abs_mm": {n: t["mean_abs_mm"] for n, t in tables.items()},
        "mean_abs_last_mm": {n: t["mean_abs_last_mm"] for n, t in tables.items()},
        "n": {n: t["n"] for n, t in tables.items()},
        "sidecar_written": bool(write_sidecar),
        "wall_s": round(wall, 1),
        **files,
    }
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=1))
    log.info("report: %s", out / "report.md")
    return summary


def main() -> Any:
    """The former console entry point, kept for console scripts installed before it moved to
    :func:`retnav.cli.evaluate_main` (a reinstall, ``pip install -e .``, regenerates them)."""
    import importlib

    # Looked up at run time: the CLI sits above this stage (see pyproject's contract).
    return importlib.import_module("retnav.cli").evaluate_main()
