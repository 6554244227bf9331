"""Error statistics of depth predictions by distance group (pure numpy).

The paper reports per-axis mean absolute errors and shows box plots of the error against the
tip-to-goal distance; the geometry fit weights each sample by 1/sigma^2 of its distance
group. Here sigma^2 is the mean squared error of the group (variance about zero, so a bias
counts as error too), measured on the validation set.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from retnav.errors import ConfigError, DataError

AXES = ("x", "y", "z")
#: The paper's mean validation errors (X, Y, Z) in mm, by eye kind (its Section IV).
PAPER_MAE_MM = {"open_sky": (0.058, 0.044, 0.087), "intact": (0.152, 0.102, 0.157)}
DEFAULT_EDGES_MM = (0.0, 0.5, 1.0, 2.0, 4.0, math.inf)


def check_edges(edges_mm: Sequence[float], name: str = "groups_mm") -> np.ndarray:
    """Distance-group edges: (G + 1,) increasing, >= 0, only the last may be inf."""
    e = np.asarray([float(v) for v in edges_mm], dtype=np.float64)
    if e.size < 2 or np.isnan(e).any() or e[0] < 0 or (np.diff(e) <= 0).any() or (
        not np.isfinite(e[:-1]).all()
    ):
        raise ConfigError(name, list(edges_mm),
                          "at least two increasing edges >= 0 mm (only the last may be inf)")
    return e


def group_labels(edges_mm: np.ndarray) -> list[str]:
    """Human labels of the groups, e.g. ``"0-0.5"``, ``"4+"``."""
    out = []
    for lo, hi in zip(edges_mm[:-1], edges_mm[1:], strict=True):
        out.append(f"{lo:g}+" if not math.isfinite(hi) else f"{lo:g}-{hi:g}")
    return out


def group_index(distance_mm: np.ndarray, edges_mm: np.ndarray) -> np.ndarray:
    """(N,) group of each distance; -1 below the first edge or at/after a finite last."""
    g = np.searchsorted(edges_mm, distance_mm, side="right") - 1
    g[(distance_mm < edges_mm[0]) | (g >= edges_mm.size - 1)] = -1
    return g


def error_table(err_mm: np.ndarray, distance_mm: np.ndarray, edges_mm: Sequence[float],
                last_mm: float = 2.0) -> dict[str, Any]:
    """Statistics of signed errors ``err_mm`` (N, 3) = prediction - truth (mm, robot frame)
    against the true tip-to-goal distances ``distance_mm`` (N,) mm.

    Returns a JSON-able dict: ``n``, ``mean_abs_mm`` (3,), ``median_abs_mm`` (3,),
    ``rmse_mm`` (3,), ``last_mm`` with ``mean_abs_last_mm`` (3,) over |d| < last_mm, and
    ``groups``: one dict per group with ``label``, ``lo_mm``, ``hi_mm``, ``n``,
    ``mean_abs_mm``, ``median_abs_mm``, ``mean_mm`` (signed bias), ``std_mm`` and
    ``sigma2_mm2`` (mean squared error), each (3,) and null where the group is empty.
    """
    err = np.asarray(err_mm, dtype=np.float64)
    dist = np.asarray(distance_mm, dtype=np.float64).reshape(-1)
    if err.ndim != 2 or err.shape[1] != 3 or err.shape[0] != dist.size:
        raise DataError(f"errors of shape {err.shape} and distances of shape {dist.shape}; "
                        "expected (N, 3) and (N,)")
    if not (np.isfinite(err).all() and np.isfinite(dist).all()):
        raise DataError("error_table: a non-finite error or distance")
    e = check_edges(edges_mm)
    ab = np.abs(err)

    def stats(rows: np.ndarray) -> dict[str, Any]:
        if not rows.any():
            return {"n": 0, "mean_abs_mm": None, "median_abs_mm": None, "mean_mm": None,
                    "std_mm": None, "sigma2_mm2": None}
        x = err[rows]
        return {
            "n": int(rows.sum()),
            "mean_abs_mm": np.abs(x).mean(axis=0).tolist(),
            "median_abs_mm": np.median(np.abs(x), axis=0).tolist(),
            "mean_mm": x.mean(axis=0).tolist(),
            "std_mm": x.std(axis=0).tolist(),
            "sigma2_mm2": (x ** 2).mean(axis=0).tolist(),
        }

    g = group_index(dist, e)
    groups = []
    for i, label in enumerate(group_labels(e)):
        row = {"label": label, "lo_mm": float(e[i]),
               "hi_mm": float(e[i + 1]) if math.isfinite(e[i + 1]) else "inf"}
        row.update(stats(g == i))
        groups.append(row)
    near = dist < last_mm
    n = int(dist.size)
    return {
        "n": n,
        "mean_abs_mm": ab.mean(axis=0).tolist() if n else None,
        "median_abs_mm": np.median(ab, axis=0).tolist() if n else None,
        "rmse_mm": np.sqrt((err ** 2).mean(axis=0)).tolist() if n else None,
        "last_mm": float(last_mm),
        "n_last": int(near.sum()),
        "mean_abs_last_mm": ab[near].mean(axis=0).tolist() if near.any() else None,
        "edges_mm": [float(v) if math.isfinite(v) else "inf" for v in e],
        "groups": groups,
    }


def sigma2_table(table: dict[str, Any]) -> dict[str, Any]:
    """The geometry weights from an :func:`error_table`: ``{"edges_mm", "sigma2_mm2"}``.

    An empty group takes the value of the nearest non-empty group (a distance with no
    validation data is given the nearest measured variance rather than none).
    """
    s2 = [g["sigma2_mm2"] for g in table["groups"]]
    filled = [i for i, v in enumerate(s2) if v is not None]
    if not filled:
        raise DataError("sigma2_table: every distance group is empty")
    out = []
    for i, v in enumerate(s2):
        j = min(filled, key=lambda k: abs(k - i))
        out.append(v if v is not None else s2[j])
    return {"edges_mm": table["edges_mm"], "sigma2_mm2": out}
