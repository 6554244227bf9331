"""Discretisation of the tip-to-goal vector into classification bins.

The paper labels d = goal - tip (robot frame, mm) with 0.02 mm bins, 854/887/360 along X/Y/Z,
and trains three cross-entropy heads on the bin indices. :class:`BinSpec` is the single
description of those bins that the labeller, the training cache, the network heads, the
decoder and the exported artifact's sidecar all share; its :meth:`BinSpec.digest` lets each of
them check that they agree.

Edge convention: bin ``k`` of an axis is the half-open interval
``[lo + k * w, lo + (k + 1) * w)``, so a value exactly on an edge belongs to the upper bin and
the covered range of an axis is ``[lo, hi)``. Values outside are never clipped: they are
flagged so that callers count and report them.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from retnav.errors import ConfigError, DataError

AXES = ("x", "y", "z")

#: Index stored for rows that fall outside the covered range (see :meth:`BinSpec.to_index`).
OUT_OF_RANGE_INDEX = -1


@dataclass(frozen=True)
class BinSpec:
    """Uniform bins along the three axes of d = goal - tip (robot frame, mm).

    Attributes:
        lo_mm: lower edge of bin 0 along x, y, z (mm).
        width_mm: bin width (mm), the same on every axis; the paper's 0.02 mm.
        n_bins: number of bins along x, y, z; the paper's (854, 887, 360).

    The defaults cover x in [-8.54, 8.54), y in [-8.87, 8.87) and z in [-7.0, 0.2) mm.
    Values are checked on construction (:meth:`validate`); lists are accepted and stored as
    tuples so that a spec read from JSON or YAML compares equal to one built in code.
    """

    lo_mm: tuple[float, float, float] = (-8.54, -8.87, -7.0)
    width_mm: float = 0.02
    n_bins: tuple[int, int, int] = (854, 887, 360)

    def __post_init__(self) -> None:
        # Coerce before validating so that BinSpec(lo_mm=[...]) from a config behaves.
        try:
            object.__setattr__(self, "lo_mm", tuple(float(v) for v in self.lo_mm))
        except (TypeError, ValueError) as exc:
            raise ConfigError("bins.lo_mm", self.lo_mm, "three finite numbers (mm)") from exc
        try:
            object.__setattr__(self, "width_mm", float(self.width_mm))
        except (TypeError, ValueError) as exc:
            raise ConfigError("bins.width_mm", self.width_mm, "a positive number of mm") from exc
        try:
            n = tuple(self.n_bins)
            if any(isinstance(v, bool) or int(v) != v for v in n):
                raise ValueError
            object.__setattr__(self, "n_bins", tuple(int(v) for v in n))
        except (TypeError, ValueError) as exc:
            raise ConfigError("bins.n_bins", self.n_bins, "three positive integers") from exc
        self.validate()

    # ------------------------------------------------------------------ checks and geometry
    def validate(self) -> None:
        """Raise :class:`ConfigError` unless the spec describes three non-empty bin ranges."""
        if len(self.lo_mm) != 3 or not all(math.isfinite(v) for v in self.lo_mm):
            raise ConfigError("bins.lo_mm", self.lo_mm, "three finite numbers (mm)")
        if not (math.isfinite(self.width_mm) and self.width_mm > 0.0):
            raise ConfigError("bins.width_mm", self.width_mm, "a positive finite number of mm")
        if len(self.n_bins) != 3 or any(v <= 0 for v in self.n_bins):
            raise ConfigError("bins.n_bins", self.n_bins, "three positive integers")

    @property
    def hi_mm(self) -> tuple[float, float, float]:
        """Upper (excluded) edge of the covered range along x, y, z (mm)."""
        return tuple(float(self.edges(a)[-1]) for a in range(3))  # type: ignore[return-value]

    @property
    def total_bins(self) -> int:
        """Sum of the bins over the three axes (the number of logits of the network)."""
        return int(sum(self.n_bins))

    def _axis(self, axis: int | str) -> int:
        if isinstance(axis, str) and axis in AXES:
            return AXES.index(axis)
        if isinstance(axis, int | np.integer) and 0 <= int(axis) < 3:
            return int(axis)
        raise ConfigError("axis", axis, "0, 1, 2 or one of 'x', 'y', 'z'")

    def edges(self, axis: int | str) -> np.ndarray:
        """Bin edges of one axis: (n + 1,) float64 mm, ``lo + k * width`` for k = 0..n."""
        a = self._axis(axis)
        return self.lo_mm[a] + np.arange(self.n_bins[a] + 1, dtype=np.float64) * self.width_mm

    def centers(self, axis: int | str) -> np.ndarray:
        """Bin centres of one axis: (n,) float64 mm, ``lo + (k + 0.5) * width``."""
        a = self._axis(axis)
        return self.lo_mm[a] + (np.arange(self.n_bins[a], dtype=np.float64) + 0.5) * self.width_mm

    # ------------------------------------------------------------------ conversion
    def to_index(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bin indices of tip-to-goal vectors.

        Args:
            d: (N, 3) mm, d = goal - tip in the robot frame.

        Returns:
            idx: (N, 3) int64 bin indices; rows that are out of range carry
                :data:`OUT_OF_RANGE_INDEX` (-1) on every axis so that they can never be used as
                a valid label by accident (cross-entropy rejects -1).
            in_range: (N,) bool, True where every axis lies in its ``[lo, hi)``. Non-finite
                rows are out of range. Nothing is clipped: the caller counts and reports the
                rows flagged False.
        """
        d = np.asarray(d, dtype=np.float64)
        if d.ndim != 2 or d.shape[1] != 3:
            raise DataError(f"to_index: d has shape {d.shape}; expected (N, 3) mm")
        lo = np.asarray(self.lo_mm)
        n = np.asarray(self.n_bins)
        finite = np.isfinite(d).all(axis=1)
        safe = np.where(np.isfinite(d), d, 0.0)
        k = np.floor((safe - lo) / self.width_mm)
        # Division rounding can put a value that sits exactly on edge lo + k*w one bin low
        # (or high); correct against the very edges returned by edges() so that "on an edge
        # goes to the upper bin" holds bit for bit.
        lower = lo + k * self.width_mm
        upper = lo + (k + 1.0) * self.width_mm
        k = np.where(safe >= upper, k + 1.0, k)
        k = np.where(safe < lower, k - 1.0, k)
        in_range = finite & ((k >= 0) & (k < n)).all(axis=1)
        idx = np.where(in_range[:, None], k, OUT_OF_RANGE_INDEX).astype(np.int64)
        return idx, in_range

    def from_index(self, idx: np.ndarray) -> np.ndarray:
        """Bin centres of bin indices.

        Args:
            idx: (N, 3) integer bin indices, each in ``[0, n_bins[axis])``.

        Returns:
            (N, 3) float64 mm, the centre of each bin (robot frame, d = goal - tip).

        Raises:
            DataError: an index is out of range (including the -1 of out-of-range rows).
        """
        idx = np.asarray(idx)
        if idx.ndim != 2 or idx.shape[1] != 3 or not np.issubdtype(idx.dtype, np.integer):
            raise DataError(
                f"from_index: idx has shape {idx.shape} and dtype {idx.dtype}; "
                "expected an (N, 3) integer array"
            )
        n = np.asarray(self.n_bins)
        bad = (idx < 0) | (idx >= n)
        if bad.any():
            row = int(np.argwhere(bad)[0, 0])
            raise DataError(
                f"from_index: row {row} has bin index {idx[row].tolist()}; valid indices are "
                f"0..{(n - 1).tolist()} per axis"
            )
        return np.asarray(self.lo_mm) + (idx.astype(np.float64) + 0.5) * self.width_mm

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict[str, Any]:
        """Plain JSON/YAML-friendly dict: ``{"lo_mm": [...], "width_mm": w, "n_bins": [...]}``."""
        return {"lo_mm": list(self.lo_mm), "width_mm": self.width_mm, "n_bins": list(self.n_bins)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> BinSpec:
        """Inverse of :meth:`to_dict`; raises :class:`DataError` on missing or unknown keys."""
        if not isinstance(data, Mapping):
            raise DataError(f"bin spec must be a mapping, got {type(data).__name__}: {data!r}")
        keys = {"lo_mm", "width_mm", "n_bins"}
        missing, extra = keys - set(data), set(data) - keys
        if missing or extra:
            raise DataError(
                f"bin spec {dict(data)!r}: missing keys {sorted(missing)}, unknown keys "
                f"{sorted(extra)}; expected exactly {sorted(keys)}"
            )
        return cls(lo_mm=data["lo_mm"], width_mm=data["width_mm"], n_bins=data["n_bins"])

    def digest(self) -> str:
        """Stable 16-hex-digit SHA-256 digest of the spec (same on every platform and run)."""
        # repr() of a float round-trips exactly, so equal specs give equal text.
        text = json.dumps(
            {
                "lo_mm": [repr(v) for v in self.lo_mm],
                "width_mm": repr(self.width_mm),
                "n_bins": list(self.n_bins),
            },
            sort_keys=True,
            separators=(",", ":"),
        )
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    # ------------------------------------------------------------------ construction
    @classmethod
    def covering(
        cls, d: np.ndarray, width_mm: float = 0.02, margin_mm: float = 0.1
    ) -> BinSpec:
        """The smallest grid-aligned spec that covers every row of ``d`` with a margin.

        Edges are multiples of ``width_mm`` (so specs built from different data sets with the
        same width share edges), and each axis spans at least ``[min - margin, max + margin]``.

        Args:
            d: (N, 3) mm, d = goal - tip, robot frame; must be finite and non-empty.
            width_mm: bin width (mm), positive.
            margin_mm: extra range on both sides of the data (mm), non-negative.
        """
        if not (math.isfinite(width_mm) and width_mm > 0):
            raise ConfigError("width_mm", width_mm, "a positive finite number of mm")
        if not (math.isfinite(margin_mm) and margin_mm >= 0):
            raise ConfigError("margin_mm", margin_mm, "a non-negative finite number of mm")
        d = np.asarray(d, dtype=np.float64)
        if d.ndim != 2 or d.shape[1] != 3 or d.shape[0] == 0:
            raise DataError(f"covering: d has shape {d.shape}; expected (N >= 1, 3) mm")
        if not np.isfinite(d).all():
            bad = int(np.argwhere(~np.isfinite(d).all(axis=1))[0, 0])
            raise DataError(f"covering: row {bad} of d is not finite: {d[bad].tolist()}")
        lo_k = np.floor((d.min(axis=0) - margin_mm) / width_mm)
        # floor + 1, not ceil: the range is half-open, so a maximum on an edge needs the bin
        # above it.
        hi_k = np.floor((d.max(axis=0) + margin_mm) / width_mm) + 1.0
        n = hi_k - lo_k
        # Round lo to 12 decimals so that e.g. -427 * 0.02 is stored as -8.54, not
        # -8.540000000000001; the coverage check below repairs any resulting gap.
        lo = tuple(float(np.round(v * width_mm, 12)) for v in lo_k)
        n_bins = tuple(int(v) for v in n)
        spec = cls(lo_mm=lo, width_mm=width_mm, n_bins=n_bins)
        if spec.to_index(d)[1].all():
            return spec
        # Only a rounding artefact at an edge can get here: widen by one bin on each side.
        return cls(
            lo_mm=tuple(v - width_mm for v in lo),
            width_mm=width_mm,
            n_bins=tuple(v + 2 for v in n_bins),
        )
