"""The XYZ stage under the eye: head drift as smooth minimum-jerk moves in x and y.

The eye (retina, texture, incision point, light pipe) moves with the stage; the camera and
the robot's base do not. Offsets are in mm, robot frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from retnav.sim.config import DriftConfig


@dataclass(frozen=True)
class Move:
    """One move from ``start`` to ``end`` (3,) mm over [t0, t0 + duration] s."""

    t0: float
    duration: float
    start: np.ndarray
    end: np.ndarray


#: Jumps of a ``jumps`` drift come at least this far apart (s).
JUMP_SEPARATION_S = 1.0


def _min_jerk(s: np.ndarray) -> np.ndarray:
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10 - 15 * s + 6 * s * s)


class Stage:
    """Piecewise minimum-jerk offset o(t); no move -> o = 0.

    ``random``: ``n_moves`` moves to uniform targets in +-amplitude (x, y), drawn from
    ``cfg.seed``; ``jumps``: ``n_moves`` jumps of length amplitude in random directions;
    ``custom``: one move per waypoint [t_start, x, y].
    """

    def __init__(self, cfg: DriftConfig) -> None:
        cfg.validate()
        self.cfg = cfg
        self.moves: list[Move] = []
        if cfg.kind == "random":
            rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 0xD81F7]))
            starts = np.sort(rng.uniform(*cfg.window_s, size=cfg.n_moves))
            for t0 in starts:
                target = np.zeros(3)
                target[:2] = rng.uniform(-cfg.amplitude_mm, cfg.amplitude_mm, 2)
                self.add_move(float(t0), float(rng.uniform(*cfg.move_duration_s)), target)
        elif cfg.kind == "jumps":
            rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 0x5ACC]))
            starts = np.sort(rng.uniform(*cfg.window_s, size=cfg.n_moves))
            # separate jumps (saccades are): two within a frame would be one jump of up to
            # twice the amplitude
            starts = starts + JUMP_SEPARATION_S * np.arange(cfg.n_moves)
            o = np.zeros(3)
            for t0 in starts:
                a = rng.uniform(0.0, 2.0 * np.pi)
                o = o + cfg.amplitude_mm * np.array([np.cos(a), np.sin(a), 0.0])
                self.add_move(float(t0), float(rng.uniform(*cfg.move_duration_s)), o.copy())
        elif cfg.kind == "custom":
            dur = float(np.mean(cfg.move_duration_s))
            for t0, x, y in sorted(cfg.waypoints):
                self.add_move(float(t0), dur, np.array([x, y, 0.0]))

    def add_move(self, t0: float, duration: float, target: np.ndarray) -> None:
        """Append a move to ``target`` (3,) mm starting at ``t0`` s (after earlier moves)."""
        if self.moves:
            last = self.moves[-1]
            t0 = max(t0, last.t0 + last.duration)
        start = self.offset(t0)
        self.moves.append(Move(t0, max(duration, 1e-3), start, np.asarray(target, float)))

    def offset(self, t: float) -> np.ndarray:
        """o(t) (3,) mm, robot frame."""
        o = np.zeros(3)
        for m in self.moves:
            if t <= m.t0:
                break
            o = m.start + (m.end - m.start) * float(_min_jerk(np.array((t - m.t0) / m.duration)))
        return o

    def offsets(self, t: np.ndarray) -> np.ndarray:
        """o(t) for times t (n,) s -> (n, 3) mm."""
        t = np.asarray(t, float)
        o = np.zeros((len(t), 3))
        for m in self.moves:
            act = t > m.t0
            s = _min_jerk((t[act] - m.t0) / m.duration)
            o[act] = m.start + (m.end - m.start) * s[:, None]
        return o

    def moving(self, t: float) -> bool:
        """True while a move is under way at time t."""
        return any(m.t0 < t < m.t0 + m.duration for m in self.moves)
