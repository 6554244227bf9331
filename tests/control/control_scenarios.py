"""Shared scenario for the control tests (a helper module, not a test file).

A 12 mm spherical eye with the goal near the posterior pole.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from retnav.control.constraints import EllipsoidLevelConstraint
from retnav.dynamics import TipState

EYE_RADIUS_MM = 12.0


def frame_from_axis(axis: np.ndarray) -> np.ndarray:
    """A rotation whose third column is the unit vector along axis (3,)."""
    a = axis / np.linalg.norm(axis)
    t = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(t, a)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(a, x), a])


@dataclass
class Scenario:
    x0: TipState
    goal: np.ndarray  # on the retina, mm
    hover: np.ndarray  # 0.05 mm above it
    p_s: np.ndarray
    chance: EllipsoidLevelConstraint


def make_scenario(start_offset=(0.5, -0.3, 3.0), v0=(0.0, 0.0, 0.0)) -> Scenario:
    """Tip at hover + start_offset (mm) with velocity v0 (mm/s), shaft through the incision."""
    c = np.zeros(3)
    n = np.array([0.05, 0.03, -1.0])
    goal = c + EYE_RADIUS_MM * n / np.linalg.norm(n)
    hover = goal + np.array([0.0, 0.0, 0.05])
    p0 = hover + np.asarray(start_offset, dtype=float)
    p_s = c + EYE_RADIUS_MM * np.array([0.6, 0.0, 0.8])
    x0 = TipState(p=p0, R=frame_from_axis(p0 - p_s), v=np.asarray(v0, dtype=float), w=np.zeros(3))
    return Scenario(x0, goal, hover, p_s, EllipsoidLevelConstraint.sphere(c, EYE_RADIUS_MM))
