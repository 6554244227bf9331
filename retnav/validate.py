"""One set of value checkers for every config schema.

Each raises :class:`retnav.errors.ConfigError` naming the dotted field, quoting the value and
saying what would be valid. One rule for booleans everywhere: ``True``/``False`` are never
numbers (``isinstance(True, int)`` holds in Python, so a YAML ``yes`` would otherwise pass as
1), and only a real ``bool`` passes :func:`boolean`.

A schema may declare a field's rule beside it with :func:`spec` and apply them all with
:func:`check_fields`; rules that relate two fields stay in its ``validate``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any

from retnav.errors import ConfigError


def is_number(value: Any) -> bool:
    """True for a finite int or float that is not a bool."""
    return (
        isinstance(value, int | float)
        and not isinstance(value, bool)
        and math.isfinite(float(value))
    )


def number(
    field: str,
    value: Any,
    lo: float = -math.inf,
    hi: float = math.inf,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
    unit: str = "",
) -> float:
    """Check a finite number in [lo, hi] (open ends on request); returns it as float.

    ``unit`` is appended to the message, e.g. ``" mm"``.
    """
    ok = is_number(value)
    if ok:
        v = float(value)
        ok = (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
    if not ok:
        raise ConfigError(field, value, f"a finite number in {_interval(lo, hi, lo_open, hi_open)}"
                          f"{unit}")
    return float(value)


def positive(field: str, value: Any, unit: str = "") -> float:
    """A finite number > 0."""
    if not is_number(value) or value <= 0:
        raise ConfigError(field, value, f"a positive finite number{unit}")
    return float(value)


def nonneg(field: str, value: Any, unit: str = "") -> float:
    """A finite number >= 0."""
    if not is_number(value) or value < 0:
        raise ConfigError(field, value, f"a non-negative finite number{unit}")
    return float(value)


def optional(field: str, value: Any, rule: Callable[..., Any], *args: Any,
             **kwargs: Any) -> Any:
    """None, or a value that ``rule(field, value, *args, **kwargs)`` accepts (the message then
    says that null is valid too: pass it in ``unit``)."""
    return None if value is None else rule(field, value, *args, **kwargs)


def integer(field: str, value: Any, lo: int | None = None, hi: int | None = None) -> int:
    """An int (not a bool) in [lo, hi] where given."""
    ok = isinstance(value, int) and not isinstance(value, bool)
    ok = ok and (lo is None or value >= lo) and (hi is None or value <= hi)
    if not ok:
        lo_s = "-inf" if lo is None else str(lo)
        hi_s = "inf" if hi is None else str(hi)
        raise ConfigError(field, value, f"an integer in [{lo_s}, {hi_s}]")
    return int(value)


def boolean(field: str, value: Any) -> bool:
    """A real bool: true or false (not 0/1, not a string)."""
    if not isinstance(value, bool):
        raise ConfigError(field, value, "true or false")
    return value


def choice(field: str, value: Any, options: Sequence[str]) -> str:
    """One of ``options``."""
    if value not in options:
        raise ConfigError(field, value, "one of " + ", ".join(repr(o) for o in options))
    return str(value)


def vector(field: str, value: Any, n: int, unit: str = "") -> list[float]:
    """A list/tuple of ``n`` finite numbers."""
    vals = list(value) if isinstance(value, list | tuple) or _is_listlike(value) else None
    if vals is None or len(vals) != n or not all(is_number(v) for v in vals):
        raise ConfigError(field, value, f"{n} finite numbers{unit}")
    return [float(v) for v in vals]


def factors(field: str, value: Any, hi: int = 16) -> list[int]:
    """Increasing, distinct integers in [1, hi] (the fovea's shrink factors, e.g. [1, 2, 4])."""
    vals = list(value) if isinstance(value, list | tuple) or _is_listlike(value) else None
    ok = bool(vals) and all(isinstance(k, int) and not isinstance(k, bool) and 1 <= k <= hi
                            for k in vals) and vals == sorted(set(vals))
    if not ok:
        raise ConfigError(field, value, f"increasing distinct integers in [1, {hi}], "
                          "e.g. [1, 2, 4]")
    return [int(k) for k in vals]


def tip_factors(field: str, value: Any, fovea: Any) -> list[int]:
    """The tip-centred views' shrink factors: empty (no tip views), or increasing distinct
    factors that are also in the fovea's ``fovea`` (they share its pyramid)."""
    if _is_listlike(value) and not len(value):
        return []
    vals = factors(field, value)
    if not set(vals) <= set(fovea):
        raise ConfigError(field, value, f"a subset of the fovea's factors {list(fovea)}, "
                          "e.g. [1, 2], or [] for no tip-centred views")
    return vals


def interval(
    field: str,
    value: Any,
    lo: float = -math.inf,
    hi: float = math.inf,
    *,
    positive_low: bool = False,
    unit: str = "",
) -> tuple[float, float]:
    """A pair [low, high] of finite numbers with lo <= low <= high <= hi (low > 0 if asked)."""
    vals = vector(field, value, 2, unit)
    a, b = vals
    if a > b or a < lo or b > hi or (positive_low and a <= 0):
        within = "" if math.isinf(lo) and math.isinf(hi) else \
            f" within {_interval(lo, hi, False, False)}"
        extra = " and low > 0" if positive_low else ""
        raise ConfigError(field, value,
                          f"a pair [low, high] with low <= high{within}{extra}{unit}")
    return a, b


def decreasing(field: str, value: Any, first: float, first_field: str, lo: float = 0.0,
               unit: str = " mm") -> list[float]:
    """A list of finite numbers, each in (lo, the one before), the one before the first being
    ``first`` (the value of the field named ``first_field``); returns them as floats ([] for
    an empty list). The looks nearer the goal (``geometry.refit_then_mm``,
    ``replan_then_mm``) follow this rule. Only a list or tuple passes (a set has no order)."""
    ok = isinstance(value, list | tuple) and all(is_number(v) for v in value)
    vals = [float(v) for v in value] if ok else []
    if ok and vals:
        ok = all(lo < b < a for a, b in zip((float(first), *vals[:-1]), vals, strict=True))
    if not ok:
        raise ConfigError(field, list(value) if isinstance(value, tuple) else value,
                          f"a list of numbers decreasing from {first_field} ({first}{unit}), "
                          f"each under the one before and above {lo}{unit}, or [] for none")
    return vals


def spec(default: Any, rule: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """A dataclass field defaulting to ``default`` whose value ``rule(name, value, *args,
    **kwargs)`` checks (``rule`` one of this module's checkers), so that the range is read
    where the field is declared: ``width: int = spec(640, integer, 32, 4096)``."""
    return dataclasses.field(default=default, metadata={"rule": (rule, args, kwargs)})


def check_fields(obj: Any, prefix: str) -> None:
    """Apply the rule of every :func:`spec` field of the dataclass instance ``obj``, naming
    each ``prefix + field name`` (e.g. ``"camera.width"``); raises ConfigError."""
    for f in dataclasses.fields(obj):
        rule = f.metadata.get("rule")
        if rule is not None:
            fn, args, kwargs = rule
            fn(prefix + f.name, getattr(obj, f.name), *args, **kwargs)


def _is_listlike(value: Any) -> bool:
    # OmegaConf's ListConfig is a Sequence but not a list.
    return isinstance(value, Sequence) and not isinstance(value, str | bytes)


def _interval(lo: float, hi: float, lo_open: bool, hi_open: bool) -> str:
    left = "(" if lo_open or lo == -math.inf else "["
    right = ")" if hi_open or hi == math.inf else "]"
    return f"{left}{lo:g}, {hi:g}{right}"
