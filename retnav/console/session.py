"""The console's worker: one simulated world stepped in real time, and the navigation loop.

:class:`ConsoleSession` owns a :class:`retnav.nav.runner.Navigator` and steps its world in a
worker thread, one control period at a time, at the camera rate. The web server talks to it
only through thread-safe calls: :meth:`~ConsoleSession.request` (click, retract, resume,
drift, configure: answered by the worker, or refused with :class:`ConsoleRefused`),
:meth:`~ConsoleSession.stop` (an event the worker reads at the start of every period) and
:meth:`~ConsoleSession.latest` (the newest frame and state). Nothing the server does can make
the worker wait: a viewer that is slow skips frames, the controller never does.

The loop itself is the runner's (:meth:`Navigator.begin`, :func:`control_periods`): it reads
the world only through its sensors. The console's own additions read no truth either: the
click is checked against the calibrated camera, the anatomical prior sphere and the image;
the hold, stop and retraction commands use the encoders. The world's truth appears only in
the state's ``truth`` block (for the page's "simulator truth" plots and the tests) and in the
scored ``trials.csv`` rows.
"""

from __future__ import annotations

import logging
import math
import os
import queue
import re
import threading
import time
from collections import deque
from collections.abc import Iterator
from concurrent.futures import Future
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from retnav.console.config import EYE_PROTOCOLS, ConsoleApp, ConsoleRefused, load_console
from retnav.control.mpc import MPCCommand, zero_velocity_command
from retnav.control.problem import project_control
from retnav.errors import RetnavError
from retnav.nav.runner import Navigator, TrialRecorder, TrialResult, TrialTrace, write_trials_csv
from retnav.nav.sensors import Sensors
from retnav.runinfo import write_run_files

log = logging.getLogger(__name__)

#: The phases the page shows. ``sampling`` and ``fit`` are the geometry step after a click;
#: a navigation ends ``reached``, ``stopped`` (by the user), ``safe_stop``, ``timeout`` or
#: ``failed``; ``retracting`` draws the tip back along the shaft.
PHASES = ("idle", "sampling", "fit", "navigating", "reached", "stopped", "safe_stop",
          "timeout", "failed", "retracting")
#: Phases during which the loop owns the robot: a click is refused (stop first).
BUSY = ("sampling", "fit", "navigating", "retracting")
#: What a predictor_path from the page may look like (no Hydra syntax: , $ { } = ' ").
PLAIN_PATH = re.compile(r"[A-Za-z0-9._/\-]+")
#: The requests the worker answers (``stop`` is an event, not a request).
REQUESTS = ("click", "retract", "resume", "drift", "configure")
#: A click is taken only with the tip at rest: a new trial's sensors start from rest.
REST_MM_S = 0.05
#: Image pixels darker than this (mean of a 5 x 5 patch, 0-255) are outside the lens's view.
DARK_DN = 12.0


def prior_retina_point(camera: Any, uv: np.ndarray, center: np.ndarray,
                       radius: float) -> np.ndarray | None:
    """Where the camera ray of pixel ``uv`` (2,) meets the far side of the prior sphere
    (``center`` (3,) mm, ``radius`` mm, robot frame): the retina as the robot knows it
    before any fit, or None when the ray misses the sphere."""
    o = np.asarray(camera.center, float)
    d = np.asarray(camera.pixel_rays(np.asarray(uv, float)[None])[0], float)
    d = d / np.linalg.norm(d)
    oc = o - center
    b = float(oc @ d)
    disc = b * b - float(oc @ oc - radius * radius)
    if disc < 0.0:
        return None
    return o + (-b + math.sqrt(disc)) * d


class _PhaseProbe:
    """The trial's predictor, reporting the geometry step's phases to the session: a call
    with many goal pixels is the sampling, and the fit follows its return (or, while
    navigating, the re-fit near the goal, within the period)."""

    def __init__(self, inner: Any, session: ConsoleSession) -> None:
        self._inner = inner
        self._session = session

    def predict(self, frame: np.ndarray, goal_px: np.ndarray) -> Any:
        many = len(goal_px) > 1
        # a batch while navigating is the re-fit near the goal (geometry.refit_distance_mm):
        # the period goes on once it is fitted, so the phase must return to navigating
        again = self._session.phase == "navigating"
        if many:
            self._session._set_phase("sampling", f"predicting {len(goal_px)} sampled goals"
                                     + (" again, near the goal" if again else ""))
        out = self._inner.predict(frame, goal_px)
        if many:
            self._session._set_phase(*(("navigating", "re-fitting the retina near the goal")
                                       if again else
                                       ("fit", "fitting the retina and its uncertainty")))
        return out

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)


class ConsoleSession:
    """The simulated world, the navigation loop and the console's controls.

    Args:
        app: the validated console config.
        overrides: the Hydra overrides it was composed with (``configure`` adds to them).
    """

    def __init__(self, app: ConsoleApp, overrides: list[str] | None = None) -> None:
        self._overrides = [o for o in (overrides or []) if not o.startswith("protocol=")]
        self._cmds: queue.Queue[tuple[str, dict[str, Any], Future[dict[str, Any]]]] = \
            queue.Queue()
        self._stop_event = threading.Event()
        self._closing = threading.Event()
        self._lock = threading.Lock()
        self._latest: tuple[int, bytes, dict[str, Any]] = (0, b"", {})
        self._seq = 0
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None
        self._base = Path(app.output_dir)
        self._builds = 0
        self.results: list[TrialResult] = []
        self._build(app)

    # ------------------------------------------------------------------ set-up
    def _build(self, app: ConsoleApp) -> None:
        """A fresh world for ``app``: the tip at the protocol's start height over the view's
        centre, at rest; idle."""
        nav = Navigator(app)  # first: a refused artifact leaves the session as it was
        self.app, self.nav = app, nav
        w = nav.world  # fresh: reset at construction
        cam = w.camera
        centre = np.array([cam.width / 2.0, cam.height / 2.0])
        pts, ok = w.retina_at_pixels(centre[None])  # set-up, as the runner places the tool
        xy = (float(pts[0, 0]), float(pts[0, 1])) if ok[0] else (0.0, 0.0)
        w.reset(w.rcm_state(w.default_tip(app.protocol.start_clearance_mm, xy)), t=0.0)
        self.sensors = Sensors(w, noise=app.noise)
        self.sensors.start()
        self.frame = self.sensors.frame()
        self.run: Any = None
        self.recorder: TrialRecorder | None = None
        self.cmd: Any = None
        self.phase, self.reason = "idle", "click a goal on the image"
        self.goal_px: np.ndarray | None = None
        self.stop_info: dict[str, float | None] = {"requested_t": None, "applied_t": None,
                                                   "latency_ms": None}
        self._stop_wall = 0.0
        self._retract: dict[str, Any] | None = None
        self._last_goal: np.ndarray | None = None
        self._walls: deque[float] = deque(maxlen=30)  # ms, the last periods
        self._series_t0 = w.t
        # each world its own folder: nothing from an earlier run or eye is overwritten
        self._builds += 1
        self.out = self._base / f"{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}-{self._builds}"
        self.out.mkdir(parents=True, exist_ok=True)
        self.results = []
        write_run_files(self.out, app)
        self._publish()

    # ------------------------------------------------------------------ thread-safe API
    def start(self) -> None:
        """Start the worker thread (the world steps from now on)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._work, name="retnav-console-world",
                                            daemon=True)
            self._thread.start()

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop the worker and close an open recording; returns when the thread has ended."""
        self._closing.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():  # pragma: no cover - a wedged period
                log.error("the console's world thread did not stop within %.0f s", timeout_s)

    @property
    def alive(self) -> bool:
        """True while the worker thread runs."""
        return self._thread is not None and self._thread.is_alive()

    def request(self, kind: str, args: dict[str, Any] | None = None,
                timeout_s: float = 60.0) -> dict[str, Any]:
        """Ask the worker for ``kind`` (click, retract, resume, drift, configure) with the
        arguments ``args`` and wait for its answer (a dict for the page). Raises
        :class:`ConsoleRefused` (503 when the world is not running, 504 when it does not
        answer within ``timeout_s``: the request is then dropped, never run late)."""
        if kind not in REQUESTS:
            raise ConsoleRefused(f"unknown request {kind!r}: " + " | ".join(REQUESTS), 404)
        if not isinstance(args, dict | None):
            raise ConsoleRefused(f"the arguments of {kind} must be a JSON object, got {args!r}")
        if not self.alive:
            raise ConsoleRefused("the console's world is not running", 503)
        fut: Future[dict[str, Any]] = Future()
        self._cmds.put((kind, dict(args or {}), fut))
        try:
            return fut.result(timeout_s)
        except TimeoutError:
            fut.cancel()
            raise ConsoleRefused(f"the console's world did not answer {kind} within "
                                 f"{timeout_s} s", 504) from None

    def stop(self) -> dict[str, Any]:
        """Stop the needle: honoured at the start of the next control period (at most one
        period from now). Stopping when nothing moves is refused (409)."""
        if self.phase not in BUSY:
            raise ConsoleRefused(f"nothing to stop: the console is {self.phase}", 409)
        self._stop_wall = time.perf_counter()
        self.stop_info = {"requested_t": float(self.nav.world.t), "applied_t": None,
                          "latency_ms": None}
        self._stop_event.set()
        return {"ok": True, "requested_t": self.stop_info["requested_t"]}

    def latest(self) -> tuple[int, bytes, dict[str, Any]]:
        """The newest (sequence number, JPEG frame, state dict)."""
        with self._lock:
            return self._latest

    # ------------------------------------------------------------------ the worker
    def _work(self) -> None:
        t0, k = time.perf_counter(), 0
        try:
            while not self._closing.is_set():
                tw = time.perf_counter()
                if self._stop_event.is_set():  # first: a stop never leaks into a new goal
                    self._apply_stop()
                self._serve_requests()
                self._period()
                self._walls.append((time.perf_counter() - tw) * 1e3)
                self._publish()
                k += 1
                if self.app.realtime:
                    lag = t0 + k * self.nav.period_s - time.perf_counter()
                    if lag > 0:
                        time.sleep(lag)
                    elif lag < -self.nav.period_s:  # behind by over a period: do not burst
                        t0, k = time.perf_counter(), 0
        except BaseException as exc:  # the page says so; the server stays up to show it
            self.error = exc
            log.exception("the console's world thread failed")
            self._set_phase("failed", f"{type(exc).__name__}: {exc}")
        finally:
            if self.run is not None:
                status = "failed" if self.error is not None else "stopped"
                self._end_trial(status, "the console closed" if self.error is None
                                else f"the world's thread failed: {self.error}")
            self._refuse_pending()

    def _queued(self) -> Iterator[tuple[str, dict[str, Any], Future[dict[str, Any]]]]:
        """The requests queued now, taken off the queue one by one."""
        while True:
            try:
                yield self._cmds.get_nowait()
            except queue.Empty:
                return

    def _refuse_pending(self) -> None:
        """Answer every queued request: the world has stopped."""
        for _, _, fut in self._queued():
            if fut.set_running_or_notify_cancel():
                fut.set_exception(ConsoleRefused("the console's world is not running", 503))

    def _serve_requests(self) -> None:
        for kind, args, fut in self._queued():
            if not fut.set_running_or_notify_cancel():
                continue  # its caller gave up (504): never run a request late
            try:
                fut.set_result(getattr(self, f"_do_{kind}")(**args))
            except ConsoleRefused as exc:
                fut.set_exception(exc)
            except RetnavError as exc:
                fut.set_exception(ConsoleRefused(str(exc), 400))
            except TypeError as exc:
                fut.set_exception(ConsoleRefused(f"bad arguments for {kind}: {exc}", 400))
            except Exception as exc:  # e.g. Hydra's own errors on an override: refuse it
                log.warning("console request %s %s refused: %s", kind, args, exc)
                fut.set_exception(ConsoleRefused(f"{kind} refused: {type(exc).__name__}: "
                                                 f"{exc}", 400))

    def _period(self) -> None:
        """One control period: the loop's, the retraction's, or a hold at rest."""
        if self.phase == "navigating" and self.run is not None:
            try:
                cmd = next(self.run.periods, None)
            except RetnavError as exc:  # e.g. the tracked goal left the view: this trial fails
                self.frame = self.sensors.frame()
                self._end_trial("failed", f"{type(exc).__name__}: {exc}")
                return
            self.cmd = cmd if cmd is not None else self.cmd
            self.frame = self.run.loop.frame if self.run.loop.frame is not None else self.frame
            if cmd is None or cmd.done:
                status = cmd.status if cmd is not None and cmd.done else "timeout"
                self._end_trial(status, cmd.reason if cmd is not None else "time is up", cmd)
            return
        if self.phase == "retracting":
            self._retract_step()
        else:
            self.sensors.command(self._hold())
        self.frame = self.sensors.frame()

    def _hold(self) -> np.ndarray:
        r = self.app.robot
        return zero_velocity_command(self.sensors.tip_state(), self.nav.period_s,
                                     r.a_max_mm_s2, r.alpha_max_rad_s2)

    def _apply_stop(self) -> None:
        self._stop_event.clear()
        self.stop_info["applied_t"] = float(self.nav.world.t)
        self.stop_info["latency_ms"] = (time.perf_counter() - self._stop_wall) * 1e3
        if self.phase == "navigating":
            self.phase, self.reason = "stopped", "stopped by the user (resume goes on)"
        elif self.phase == "retracting":
            self._retract = None
            self.phase, self.reason = "stopped", "retraction stopped by the user"

    # ------------------------------------------------------------------ requests
    def _check_click(self, uv: np.ndarray) -> None:
        cam, g = self.sensors.camera, self.app.geometry
        if not bool(cam.in_view(uv)):
            raise ConsoleRefused(f"the click ({uv[0]:.0f}, {uv[1]:.0f}) px is outside the "
                                 f"{cam.width}x{cam.height} view")
        u, v = int(round(uv[0])), int(round(uv[1]))
        patch = self.frame[max(v - 2, 0):v + 3, max(u - 2, 0):u + 3]
        if float(patch.mean()) < DARK_DN:
            raise ConsoleRefused(f"the click ({u}, {v}) px is off the retina (outside the "
                                 "lens's view)")
        c, r = np.asarray(g.prior_center_eye_mm, float), float(g.prior_radius_mm)
        p = prior_retina_point(cam, uv, c, r)
        if p is None:
            raise ConsoleRefused(f"the click ({u}, {v}) px is off the retina")
        mid = prior_retina_point(cam, np.array([cam.width / 2.0, cam.height / 2.0]), c, r)
        reach = float(np.hypot(*(p[:2] - mid[:2]))) if mid is not None else math.inf
        if reach > self.app.reach_radius_mm:
            raise ConsoleRefused(f"the click ({u}, {v}) px is {reach:.2f} mm from the view's "
                                 f"centre, beyond the reachable {self.app.reach_radius_mm} mm "
                                 "(reach_radius_mm)")

    def _do_click(self, u: Any, v: Any) -> dict[str, Any]:
        if not all(isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)
                   for x in (u, v)):
            raise ConsoleRefused(f"a click needs finite numbers u, v (px); got u={u!r}, v={v!r}")
        if self.phase in BUSY:
            raise ConsoleRefused(f"the console is {self.phase}: press stop before a new goal "
                                 "(a click while navigating does not re-target)", 409)
        uv = np.array([float(u), float(v)])
        self._check_click(uv)
        speed = float(np.linalg.norm(self.sensors.tip_state().v))
        if speed > REST_MM_S:
            raise ConsoleRefused(f"the tip is still moving ({speed:.2f} mm/s): click again once "
                                 "it is at rest", 409)
        if self.run is not None:  # a stopped navigation: it ends here
            self._end_trial("stopped", "stopped by the user; a new goal was clicked")
        self._begin(uv)
        return {"ok": True, "trial": len(self.results), "phase": self.phase}

    def _begin(self, uv: np.ndarray) -> None:
        app, i = self.app, len(self.results)
        res = TrialResult(app.protocol.name, i, float(uv[0]), float(uv[1]))
        trace = TrialTrace(goal_px=uv.copy())
        self.recorder = TrialRecorder(str(self.out / "recordings" / f"trial_{i:03d}.mcap"),
                                      app, i, uv)
        self.goal_px = uv
        self._stop_event.clear()
        self.stop_info = {"requested_t": None, "applied_t": None, "latency_ms": None}
        probe = _PhaseProbe(self.nav.predictor_for_trial(i), self)
        try:
            self.run = self.nav.begin(i, uv, res, trace, self.recorder, place=False,
                                      render=True, predictor=probe)
        except BaseException:
            self.recorder.writer.abort()
            self.recorder, self.run = None, None
            self._set_phase("idle", "the goal was refused")
            raise
        self.sensors = self.run.sensors
        self.phase, self.reason = "navigating", f"to ({uv[0]:.0f}, {uv[1]:.0f}) px"

    def _end_trial(self, status: str, reason: str, cmd: Any = None) -> None:
        """Score the open trial, record it and append its trials.csv row."""
        run = self.run
        if cmd is None or not cmd.done:
            cmd = MPCCommand(u=np.zeros(6), done=True, reason=reason, status=status)
        self.nav.finish(run, cmd)
        res = run.res
        self._last_goal = np.asarray(run.trace.goal_p, float).copy()
        if self.recorder is not None:
            self.recorder.close(res)
        self.results.append(res)
        write_trials_csv(self.out / "trials.csv", self.results)
        self.sensors.set_on_step(None)  # the trial's scorer is done with it
        self.run, self.recorder = None, None
        self.phase = status if status in PHASES else "failed"
        self.reason = reason
        log.info("console trial %d: %s (%s), XY error %.4f mm, clearance %.3f mm", res.trial,
                 res.status, res.reason, res.xy_error_mm, res.final_clearance_mm)

    def _do_resume(self) -> dict[str, Any]:
        if self.phase != "stopped" or self.run is None:
            raise ConsoleRefused(f"nothing to resume: the console is {self.phase} (resume "
                                 "goes on with a navigation that stop interrupted)", 409)
        self.phase, self.reason = "navigating", "resumed"
        return {"ok": True, "phase": self.phase}

    def _do_retract(self) -> dict[str, Any]:
        if self.phase in BUSY:
            raise ConsoleRefused(f"the console is {self.phase}: press stop first", 409)
        if self.run is not None:
            self._end_trial("stopped", "stopped by the user; then retracted")
        p, R = self.sensors.encoders()
        # it gives up (idle, says so) if the tip has not got there in twice the time it needs
        limit = self.nav.world.t + 2.0 * self.app.retract_mm / self.app.retract_speed_mm_s + 1.0
        self._retract = {"start": p.copy(), "axis": R[:, 2].copy(), "until_t": limit}
        self.phase, self.reason = "retracting", f"{self.app.retract_mm} mm along the shaft"
        return {"ok": True, "phase": self.phase}

    def _retract_step(self) -> None:
        """Draw the tip back along the shaft (toward the incision, which keeps the RCM) at
        ``retract_speed_mm_s``, braking to rest at ``retract_mm`` (encoders only)."""
        r, cfg, T = self._retract, self.app.robot, self.nav.period_s
        st = self.sensors.tip_state()
        back = -r["axis"]
        done = float((st.p - r["start"]) @ back)
        left = self.app.retract_mm - done
        speed = min(self.app.retract_speed_mm_s, math.sqrt(2.0 * cfg.a_max_mm_s2 * max(left, 0.0)))
        u = np.concatenate([(speed * back - st.v) / T, -st.w / T])
        self.sensors.command(project_control(u, cfg.a_max_mm_s2, cfg.alpha_max_rad_s2))
        if left <= 0.005 and float(np.linalg.norm(st.v)) < 0.02:
            self._retract = None
            self.phase, self.reason = "idle", f"retracted {done:.2f} mm along the shaft"
        elif self.nav.world.t > r["until_t"]:
            self._retract = None
            self.phase, self.reason = "idle", (f"retraction incomplete: {done:.2f} of "
                                               f"{self.app.retract_mm} mm in the time allowed")

    def _do_drift(self, dx_mm: Any = None, dy_mm: Any = None) -> dict[str, Any]:
        """Move the eye (the head-drift stage: the patient, not the robot) by (dx, dy) mm,
        or by ``drift_demo_mm`` in a random direction, over 0.6 s."""
        w = self.nav.world
        if dx_mm is None and dy_mm is None:
            a = np.random.default_rng().uniform(0.0, 2.0 * math.pi)
            dx_mm, dy_mm = (self.app.drift_demo_mm * math.cos(a),
                            self.app.drift_demo_mm * math.sin(a))
        step = np.array([dx_mm, dy_mm], dtype=float) if all(
            isinstance(x, int | float) and not isinstance(x, bool) for x in (dx_mm, dy_mm)
        ) else None
        if step is None or not np.all(np.isfinite(step)) or np.hypot(*step) > 3.0:
            raise ConsoleRefused(f"a drift needs finite dx_mm, dy_mm within 3 mm; got "
                                 f"dx_mm={dx_mm!r}, dy_mm={dy_mm!r}")
        target = w.stage.offset(w.t) + np.array([step[0], step[1], 0.0])
        w.stage.add_move(w.t + self.nav.period_s, 0.6, target)
        return {"ok": True, "target_mm": target[:2].tolist()}

    def _do_configure(self, eye: Any = None, seed: Any = None, predictor: Any = None,
                      predictor_path: Any = None) -> dict[str, Any]:
        if self.phase in BUSY:
            raise ConsoleRefused(f"the console is {self.phase}: stop first", 409)
        extra: list[str] = []
        if eye is not None:
            if eye not in EYE_PROTOCOLS:
                raise ConsoleRefused(f"unknown eye kind {eye!r}: " + " | ".join(EYE_PROTOCOLS))
            extra.append(f"protocol={EYE_PROTOCOLS[eye]}")
        elif not any(o.startswith("protocol=") for o in self._overrides):
            extra.append(f"protocol={self.app.protocol.name}")
        if seed is not None:
            if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
                raise ConsoleRefused(f"eye seed must be a non-negative integer, got {seed!r}")
            extra.append(f"eye.seed={seed}")
        if predictor is not None:
            if predictor not in ("oracle", "network"):
                raise ConsoleRefused(f"unknown predictor {predictor!r}: oracle | network")
            extra.append(f"predictor={predictor}")
        if predictor_path is not None:
            if not isinstance(predictor_path, str) or not PLAIN_PATH.fullmatch(predictor_path):
                raise ConsoleRefused(f"predictor_path must be a plain folder path (letters, "
                                     f"digits, . _ - /), got {predictor_path!r}")
            extra.append(f"predictor.path={predictor_path}")
        replaced = [key for key, given in (("eye.seed=", seed), ("predictor=", predictor),
                                           ("predictor.path=", predictor_path))
                    if given is not None]
        if predictor == "oracle":
            replaced.append("predictor.path=")
        keep = [o for o in self._overrides if not o.startswith(tuple(replaced) or ("\0",))]
        try:
            app = load_console([*keep, *extra])
        except RetnavError as exc:
            raise ConsoleRefused(str(exc)) from exc
        if self.run is not None:
            self._end_trial("stopped", "stopped by the user; the eye was changed")
        self._build(app)
        self._overrides = [*keep, *[e for e in extra if not e.startswith("protocol=")]]
        return {"ok": True, "eye": app.eye.kind, "seed": app.eye.seed,
                "predictor": app.predictor.kind, "protocol": app.protocol.name}

    # ------------------------------------------------------------------ the snapshot
    def _set_phase(self, phase: str, reason: str) -> None:
        self.phase, self.reason = phase, reason
        self._publish()

    def _publish(self) -> None:
        import cv2

        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(self.frame, cv2.COLOR_RGB2BGR),
                               [cv2.IMWRITE_JPEG_QUALITY, int(self.app.jpeg_quality)])
        state = _plain(self.state())
        with self._lock:
            self._seq += 1
            state["seq"] = self._seq
            self._latest = (self._seq, buf.tobytes() if ok else b"", state)

    def state(self) -> dict[str, Any]:
        """What the page shows: the phase, the overlays (px), the plots' newest values and,
        apart, the simulator's truth (``truth``) and the last scored trial."""
        w, cam, app = self.nav.world, self.sensors.camera, self.app
        p, R = self.sensors.encoders()
        proj = cam.project
        s: dict[str, Any] = {
            "t": float(w.t), "phase": self.phase, "reason": self.reason,
            "eye": {"kind": app.eye.kind, "seed": app.eye.seed},
            "predictor": app.predictor.kind, "protocol": app.protocol.name,
            "period_s": self.nav.period_s,
            "period_wall_ms": float(np.median(self._walls)) if self._walls else None,
            "size": [cam.width, cam.height],
            "tip_px": proj(p[None])[0].tolist(),
            "goal_px": None if self.goal_px is None else self.goal_px.tolist(),
            "force_mN": float(np.linalg.norm(self.sensors.force_xy())),
            "force_limit_mN": float(self.sensors.force_limit_mN),
            "stop": dict(self.stop_info), "trials": len(self.results),
            "error": None if self.error is None else str(self.error),
        }
        loop = self.run.loop if self.run is not None else None
        if loop is not None:
            if loop.belief_goal is not None:
                s["predicted_goal_px"] = proj(loop.belief_goal[None])[0].tolist()
                s["predicted_height_mm"] = float(p[2] - loop.belief_goal[2])
            if loop.goal_px is not None and loop.tracker is not None:
                s["tracked_goal_px"] = np.asarray(loop.goal_px, float).tolist()
            if loop.tracker is not None:
                s["tracked_drift_mm"] = np.asarray(loop.tracker.displacement_mm()).tolist()
            if loop.p_s is not None:  # the loop's RCM estimate: registered, tracked, refined
                s["rcm_mm"] = loop.p_s.tolist()
                s["rcm_px"] = proj(loop.p_s[None])[0].tolist()
            plan = getattr(self.cmd, "plan", None)
            if plan is not None and self.phase == "navigating":
                s["plan_px"] = proj(np.asarray(plan))[::2].round(1).tolist()
        truth: dict[str, Any] = {
            "tip_p": w.state.p.tolist(),
            "speed_mm_s": float(np.linalg.norm(w.state.v)),
            "clearance_mm": float(w.clearance(w.state.p[None])[0]),
            "eye_offset_mm": w.offset.tolist(),
        }
        if self.run is not None:
            truth["goal_p"] = (self.run.goal_eye + w.offset).tolist()
        if self._last_goal is not None:
            truth["last_goal_p"] = self._last_goal.tolist()  # where the last trial was scored
        s["truth"] = truth
        if self.results:
            s["last_trial"] = asdict(self.results[-1])
        return s


def _plain(v: Any) -> Any:
    """JSON-safe, recursively: NaN and inf become None, numpy scalars Python numbers."""
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v
