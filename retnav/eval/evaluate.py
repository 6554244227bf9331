"""``retnav-evaluate`` / ``evaluate.py``: an exported network on its training cache.

    retnav-evaluate artifact=data/runs/train/artifact [cache_dir=...] [output_dir=...]

For the training and validation splits (and held-out eyes, if the training held some out)
it predicts every sample (or a random ``max_samples`` of each split) through the artifact,
exactly as navigation does, and writes to ``output_dir``:

* ``errors.csv``: one row per sample (split, eye, trajectory, |d|, truth and error per axis);
* ``groups.csv``: per split, distance group and axis: n, mean |error|, median, bias, std,
  sigma^2;
* ``error_by_distance.png``: box plots of |error| by distance group per axis, train beside
  validation (the paper's figure);
* ``report.md``: the mean errors per axis beside the paper's, within the last 2 mm, by group;
* the artifact's sidecar gets ``val_error_table`` and ``sigma2_table`` (the geometry fit's
  weights), so the navigation runner uses the measured variances.
"""

from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from retnav.atomic import atomic_target, atomic_write_text
from retnav.errors import ConfigError, DataError
from retnav.eval.metrics import (
    AXES,
    DEFAULT_EDGES_MM,
    PAPER_MAE_MM,
    check_edges,
    error_table,
    group_index,
    group_labels,
    sigma2_table,
)


@dataclass
class EvaluateApp:
    """Top-level config of ``retnav-evaluate`` (``configs/evaluate.yaml``).

    Attributes:
        artifact: the exported model directory.
        cache_dir: the training cache; null = the one recorded in the artifact.
        output_dir: where the report goes; null = ``<artifact>/../eval``.
        groups_mm: distance-group edges (mm); the last group is open (to infinity).
        max_samples: most samples predicted per split (a random subset; seed ``seed``).
        last_mm: "within the last N mm" metrics use |d| < last_mm.
        write_sidecar: write ``val_error_table`` and ``sigma2_table`` into the artifact.
        backend: ``auto``, ``torchscript`` or ``onnx`` (see ``load_predictor``).
        seed: subset seed.
        progress: show a progress bar.
    """

    artifact: str = "data/runs/train/artifact"
    cache_dir: str | None = None
    output_dir: str | None = None
    groups_mm: list[float] = field(default_factory=lambda: list(DEFAULT_EDGES_MM[:-1]))
    max_samples: int = 3000
    last_mm: float = 2.0
    write_sidecar: bool = True
    backend: str = "auto"
    seed: int = 0
    progress: bool = True

    def validate(self) -> EvaluateApp:
        """Check every field; raises :class:`ConfigError`."""
        if not self.artifact:
            raise ConfigError("artifact", self.artifact, "the exported model's directory")
        check_edges([*self.groups_mm, math.inf], "groups_mm")
        if isinstance(self.max_samples, bool) or not isinstance(self.max_samples, int) or (
            self.max_samples < 1
        ):
            raise ConfigError("max_samples", self.max_samples, "a positive integer")
        if not (isinstance(self.last_mm, int | float) and self.last_mm > 0):
            raise ConfigError("last_mm", self.last_mm, "a positive distance in mm")
        if self.backend not in ("auto", "torchscript", "onnx"):
            raise ConfigError("backend", self.backend, "auto, torchscript or onnx")
        return self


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
    for k in it:
        i = int(idx[k])
        d, _ = predictor.predict_resized(np.asarray(a["images"][i]),
                                         np.asarray(a["goal_px"][i], np.float32)[None])
        out[k] = d[0]
    return out


def _write_csv(path: Path, header: list[str], rows: list[list[Any]]) -> None:
    with atomic_target(path) as tmp, open(tmp, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)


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
    colours = {"train": "#4C72B0", "val": "#DD8452", "holdout": "#55A868"}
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


def write_report(path: Path, tables: dict[str, dict[str, Any]], kind: str,
                 meta: dict[str, Any], png: str) -> None:
    """The Markdown report: mean errors beside the paper's, last-mm errors, group table."""
    paper = PAPER_MAE_MM.get(kind)
    lines = [f"# Depth-perception evaluation ({kind})", "",
             f"Artifact: `{meta['artifact']}`  ", f"Cache: `{meta['cache_dir']}`  ",
             f"Samples predicted per split: at most {meta['max_samples']}; "
             f"evaluated in {meta['wall_s']:.0f} s.", "",
             "## Mean absolute error per axis (mm)", "",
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
    for name, t in tables.items():
        lines += [f"### {name}", "", "| distance (mm) | n | X | Y | Z | sigma² X | sigma² Y | "
                  "sigma² Z |", "|---|---|---|---|---|---|---|---|"]
        for g in t["groups"]:
            m = g["mean_abs_mm"] or [None] * 3
            s2 = g["sigma2_mm2"] or [None] * 3
            lines.append(f"| {g['label']} | {g['n']} | " + " | ".join(_fmt(v) for v in m)
                         + " | " + " | ".join("—" if v is None else f"{v:.2e}" for v in s2)
                         + " |")
        lines.append("")
    atomic_write_text(path, "\n".join(lines) + "\n")


def run_evaluate(app: EvaluateApp) -> dict[str, Any]:
    """Evaluate as ``app`` says (see the module docstring). Returns a JSON-able summary."""
    from retnav.data.cache import load_cache
    from retnav.data.dataset import split_by_trajectory
    from retnav.model.export import load_predictor, read_sidecar, update_sidecar

    app.validate()
    t0 = time.perf_counter()
    meta = read_sidecar(app.artifact)
    training = meta.get("training") or {}
    data = training.get("data") or {}
    cache_dir = app.cache_dir or data.get("cache_dir")
    if not cache_dir:
        raise ConfigError("cache_dir", cache_dir,
                          "the training cache's folder (the artifact does not record one)")
    predictor = load_predictor(app.artifact, backend=app.backend)
    cache = load_cache(cache_dir, image_size=predictor.input_size, bins=predictor.bins)
    if meta.get("cache_manifest_hash") and cache.manifest.get("digest") != meta[
        "cache_manifest_hash"
    ]:
        print(f"[evaluate] note: {cache_dir} is not the cache the model was trained on "
              f"(manifest {cache.manifest.get('digest')} != {meta['cache_manifest_hash']}); "
              "the splits are still by trajectory but 'train' may not be training data")
    a = cache.arrays
    tr, va, ho = split_by_trajectory(a["traj_id"], a["eye_id"], data.get("val_fraction", 0.25),
                                     data.get("split_seed", 0), data.get("holdout_eyes", []))
    in_range = np.asarray(a["in_range"])
    splits = {"train": tr, "val": va, "holdout": ho}
    edges = check_edges([*app.groups_mm, math.inf])
    out = Path(app.output_dir or Path(app.artifact).resolve().parent / "eval")
    out.mkdir(parents=True, exist_ok=True)
    d_all = np.asarray(a["d"], dtype=np.float64)
    rows: list[list[Any]] = []
    tables: dict[str, dict[str, Any]] = {}
    per_split: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for s_i, (name, idx) in enumerate(splits.items()):
        idx = idx[in_range[idx]]
        if idx.size == 0:
            continue
        idx = _subset(idx, app.max_samples, app.seed + s_i)
        pred = predict_indices(predictor, cache, idx, app.progress, f"evaluate {name}")
        truth = d_all[idx]
        err = pred - truth
        dist = np.linalg.norm(truth, axis=1)
        tables[name] = error_table(err, dist, edges, app.last_mm)
        per_split[name] = (err, dist)
        for k, i in enumerate(idx):
            rows.append([name, int(a["eye_id"][i]), int(a["traj_id"][i]), int(i),
                         round(float(dist[k]), 5), *np.round(truth[k], 5).tolist(),
                         *np.round(err[k], 5).tolist()])
    if not tables:
        raise DataError(f"{cache_dir}: no in-range samples to evaluate")
    _write_csv(out / "errors.csv", ["split", "eye", "traj_id", "row", "distance_mm", "d_x_mm",
                                    "d_y_mm", "d_z_mm", "err_x_mm", "err_y_mm", "err_z_mm"],
               rows)
    grows = []
    for name, t in tables.items():
        for g in t["groups"]:
            for a_i, ax in enumerate(AXES):
                grows.append([name, g["label"], ax, g["n"]] + [
                    None if g[k] is None else round(g[k][a_i], 6)
                    for k in ("mean_abs_mm", "median_abs_mm", "mean_mm", "std_mm", "sigma2_mm2")
                ])
    _write_csv(out / "groups.csv", ["split", "group_mm", "axis", "n", "mean_abs_mm",
                                    "median_abs_mm", "mean_mm", "std_mm", "sigma2_mm2"], grows)
    kinds = training.get("cache_eye_kinds") or sorted(
        {s.get("eye_kind", "?") for s in cache.manifest.get("sources", [])})
    kind = kinds[0] if len(kinds) == 1 else "+".join(kinds)
    png = "error_by_distance.png"
    box_plot(per_split, edges, out / png, f"{kind}: error by tip-to-goal distance")
    wall = time.perf_counter() - t0
    info = {"artifact": str(Path(app.artifact).resolve()), "cache_dir": str(cache_dir),
            "max_samples": app.max_samples, "wall_s": wall}
    write_report(out / "report.md", tables, kind, info, png)
    ref = "val" if "val" in tables else next(iter(tables))
    if app.write_sidecar:
        update_sidecar(app.artifact, val_error_table={"split": ref, **tables[ref]},
                       sigma2_table=sigma2_table(tables[ref]),
                       evaluation={"output_dir": str(out), "splits": list(tables),
                                   "cache_manifest_hash": cache.manifest.get("digest")})
    summary = {
        "report": str(out / "report.md"),
        "plot": str(out / png),
        "eye_kind": kind,
        "mean_abs_mm": {n: t["mean_abs_mm"] for n, t in tables.items()},
        "mean_abs_last_mm": {n: t["mean_abs_last_mm"] for n, t in tables.items()},
        "n": {n: t["n"] for n, t in tables.items()},
        "wall_s": round(wall, 1),
    }
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=1))
    print(f"[evaluate] report: {out / 'report.md'}", flush=True)
    return summary


def main() -> Any:
    """Console entry point ``retnav-evaluate``."""
    from retnav.configs import entry_point

    @entry_point("evaluate")
    def _run(app: EvaluateApp) -> None:
        print(json.dumps(run_evaluate(app)))

    return _run()
