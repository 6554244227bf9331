"""Data collection: the paper's straight-line trajectories, recorded as MCAP shards.

For each eye (seed S, S+1, ...) the needle starts at a random reachable point above the
retina inside the view and moves in a straight line through the RCM, at a random speed, to a
random hover point just above the retina; frames and states are recorded at 15 fps. A
fraction ``collect.descent_fraction`` of the lines instead bend, at a point above the goal,
into a near-vertical final descent: the way the navigation loop ends its approach, which
straight lines from starts up to 5 mm aside almost never show. One shard
(MCAP file) per eye, written atomically; a rerun skips complete shards with the same config
hash and redoes incomplete ones. Shards run in parallel over local processes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import multiprocessing as mp
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

import retnav
from retnav.data.config import CollectConfig
from retnav.data.mcap_io import RecordingWriter, frame_state, read_metadata
from retnav.errors import DataError, SimulationError
from retnav.sim.config import WorldConfig


@dataclass(frozen=True)
class PlannedTrajectory:
    """start, goal (3,) mm robot frame; goal_px (2,) the goal's pixel; speed mm/s; hover mm;
    via (3,) mm robot frame, the bend above the goal of a descending path, or None for a
    straight line."""

    start: np.ndarray
    goal: np.ndarray
    goal_px: np.ndarray
    speed: float
    hover: float
    via: np.ndarray | None = None

    def waypoints(self) -> np.ndarray:
        """The path's corners (k, 3) mm robot frame, start first and goal last."""
        return _corners(self.start, self.via, self.goal)

    def positions(self, fps: float) -> np.ndarray:
        """Tip positions (n, 3) mm at ``fps``, equally spaced in arc length along the path,
        start and goal included."""
        if self.via is None:  # the straight line, computed as before the bend existed
            length = float(np.linalg.norm(self.goal - self.start))
            n = max(2, int(math.ceil(length / (self.speed / fps))) + 1)
            return self.start + np.linspace(0.0, 1.0, n)[:, None] * (self.goal - self.start)
        corners = self.waypoints()
        seg = np.linalg.norm(np.diff(corners, axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        n = max(2, int(math.ceil(cum[-1] / (self.speed / fps))) + 1)
        s = np.linspace(0.0, cum[-1], n)
        return np.stack([np.interp(s, cum, corners[:, i]) for i in range(3)], axis=1)


def plan_trajectory(
    world: Any, cfg: CollectConfig, rng: np.random.Generator, tries: int = 200
) -> PlannedTrajectory:
    """Draw a collision-free, descending, in-view straight line (robot frame, mm)."""
    cam = world.camera
    m = cfg.view_margin_px
    for _ in range(tries):
        uv = rng.uniform([m, m], [cam.width - 1 - m, cam.height - 1 - m])
        hover = float(rng.uniform(*cfg.hover_mm))
        goals, ok = world.goal_points(uv[None], hover)
        if not ok[0]:
            continue
        goal = goals[0]
        ang = rng.uniform(0, 2 * np.pi)
        lateral = cfg.max_lateral_mm * math.sqrt(rng.uniform())
        xy = goal[:2] + lateral * np.array([math.cos(ang), math.sin(ang)])
        start = np.array([xy[0], xy[1], 0.0])
        start[2] = float(world.surface_z(xy[None])[0]) + rng.uniform(*cfg.start_clearance_mm)
        if start[2] < goal[2] + 0.3 or not cam.in_view(cam.project(start), m):
            continue
        via = None
        # Drawn only when enabled, so that shards recorded without the option keep their bytes.
        if cfg.descent_fraction > 0 and rng.uniform() < cfg.descent_fraction:
            via = _descent_via(goal, start, cfg, rng)
        corners = _corners(goal, via, start)  # from the goal, as the straight check always was
        s = np.linspace(0, 1, 24)[:, None]
        path = np.concatenate([a + s * (b - a)
                               for a, b in zip(corners[:-1], corners[1:], strict=True)])
        if np.min(world.clearance(path[1:])) < 0.5 * cfg.hover_mm[0]:
            continue
        speed = float(rng.uniform(*cfg.speed_mm_s))
        return PlannedTrajectory(start, goal, cam.project(goal), speed, hover, via)
    raise SimulationError(f"no valid trajectory found in {tries} tries; relax collect.* ranges")


def _corners(a: np.ndarray, via: np.ndarray | None, b: np.ndarray) -> np.ndarray:
    """(k, 3) mm: a, the bend if any, b."""
    return np.stack([a] + ([via] if via is not None else []) + [b])


def _descent_via(goal: np.ndarray, start: np.ndarray, cfg: CollectConfig,
                 rng: np.random.Generator) -> np.ndarray:
    """The bend (3,) mm robot frame of a descending path: ``descent_mm`` above the goal (at
    most 90 % of the start's height over it) and within ``descent_lateral_mm`` of its vertical."""
    h = min(float(rng.uniform(*cfg.descent_mm)), 0.9 * float(start[2] - goal[2]))
    ang = rng.uniform(0, 2 * np.pi)
    r = cfg.descent_lateral_mm * math.sqrt(rng.uniform())
    return goal + np.array([r * math.cos(ang), r * math.sin(ang), h])


def content_config(cfg: CollectConfig) -> dict[str, Any]:
    """The collect settings that change a shard's bytes (not workers, progress, eye count)."""
    c = dataclasses.asdict(cfg)
    for k in ("workers", "progress", "num_eyes"):
        c.pop(k)
    # Off, the bend draws nothing and a shard's bytes are what they were before the option
    # existed: its settings stay out of the hash, so older shards stay valid.
    if c["descent_fraction"] == 0.0:
        for k in ("descent_fraction", "descent_mm", "descent_lateral_mm"):
            c.pop(k)
    return c


def config_hash(world_cfg: WorldConfig, cfg: CollectConfig) -> str:
    """Stable short hash of everything that changes a shard's content."""
    c = content_config(cfg)
    payload = json.dumps({"world": dataclasses.asdict(world_cfg), "collect": c}, sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


def shard_path(output_dir: str, kind: str, seed: int) -> str:
    return os.path.join(output_dir, kind, f"eye_{seed:04d}.mcap")


def shard_is_complete(path: str, digest: str) -> bool:
    """True when ``path`` is a closed recording made with the same config hash."""
    if not os.path.exists(path):
        return False
    try:
        meta = read_metadata(path)
    except DataError:
        return False
    return meta.get("retnav", {}).get("config_hash") == digest and "summary" in meta


def _encode(frame_rgb: np.ndarray, cfg: CollectConfig) -> bytes:
    bgr = cv2.cvtColor(frame_rgb, cv2.COLOR_RGB2BGR)
    if cfg.image_format == "jpeg":
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality])
    else:
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise DataError("image encoding failed")
    return buf.tobytes()


def shard_metadata(
    world: Any, world_cfg: WorldConfig, cfg: CollectConfig, digest: str
) -> dict[str, dict[str, Any]]:
    """The MCAP metadata of one eye's shard: provenance, the eye's truth and the camera.

    Args:
        world: the shard's ``World``; world_cfg, cfg: its configs; digest: ``config_hash``.
    Returns:
        name -> record: "retnav" (version, config hash, eye, fps, image format), "eye"
        (semi-axes, centre, incision and light in mm, robot frame; rotation), "camera"
        (K px, OpenCV distortion, size px, centre mm; frame convention), "collect" (config).
    """
    eye = world.eye
    K, dist = world.camera.opencv_model()
    return {
        "retnav": {
            "package_version": retnav.__version__,
            "schema_version": 1,
            "config_hash": digest,
            "eye_kind": world_cfg.eye.kind,
            "eye_seed": world_cfg.eye.seed,
            "fps": cfg.fps,
            "image_format": cfg.image_format,
        },
        "eye": {
            "semi_axes_mm": json.dumps(eye.semi_axes.tolist()),
            "center_mm": json.dumps(eye.center.tolist()),
            "rotation": json.dumps(eye.rotation.tolist()),
            "incision_mm": json.dumps(eye.incision.tolist()),
            "light_mm": json.dumps(eye.light_pos.tolist()),
            "config": json.dumps(dataclasses.asdict(world_cfg.eye)),
        },
        "camera": {
            "K": json.dumps(K.tolist()),
            "dist": json.dumps(dist.tolist()),
            "width": str(world.camera.width),
            "height": str(world.camera.height),
            "center_mm": json.dumps(world.camera.center.tolist()),
            "frame": "camera x = robot x, camera y = -robot y, camera z = -robot z",
        },
        "collect": {"config": json.dumps(content_config(cfg))},
    }


def record_trajectory(
    writer: RecordingWriter,
    world: Any,
    cfg: CollectConfig,
    traj: int,
    plan: PlannedTrajectory,
    minutes: float,
    clock_ns: int,
) -> tuple[int, int]:
    """Drive the tip along ``plan`` and record its start event, frames and end event.

    Args:
        writer: the shard's open writer; world: its ``World``; cfg: the collect config.
        traj: the trajectory's index in the shard.
        plan: the path to follow (robot frame, mm).
        minutes: minutes since the eye's preparation (the tissue's clouding).
        clock_ns: ns from the shard's start at the first frame.
    Returns:
        the number of frames and the end event's time, ns from the shard's start.
    """
    pts = plan.positions(cfg.fps)
    dt = 1.0 / cfg.fps
    world.reset(world.rcm_state(pts[0]))
    writer.write_event(
        clock_ns,
        {
            "traj": traj,
            "event": "start",
            "goal_p": plan.goal,
            "goal_px": plan.goal_px,
            "speed_mm_s": plan.speed,
            "hover_mm": plan.hover,
            "n_frames": len(pts),
            "minutes_since_preparation": minutes,
        },
    )
    for k, p in enumerate(pts):
        info = world.set_tip(p, dt=dt)
        t_ns = clock_ns + int(round(k * dt * 1e9))
        frame = world.render(noise=True, minutes=minutes)
        s = world.state
        state = frame_state(
            traj=traj,
            frame=k,
            t=k * dt,
            tip_p=s.p,
            tip_R=s.R,
            encoder_p=info.encoder_p,
            offset=world.offset,
            tip_px=world.project(s.p),
            force_xy_mN=info.force_xy,
            force_mN=info.force_max_mN,
            clearance_mm=info.clearance_mm,
            contact=info.contact,
        )
        writer.write_frame(t_ns, _encode(frame, cfg), cfg.image_format, state, s.R, info.encoder_R)
    end_ns = clock_ns + int(round((len(pts) - 1) * dt * 1e9))
    writer.write_event(
        end_ns,
        {
            "traj": traj,
            "event": "end",
            "n_frames": len(pts),
            "goal_p": plan.goal,
            "goal_px": plan.goal_px,
        },
    )
    return len(pts), end_ns


def record_shard(
    world_cfg: WorldConfig, cfg: CollectConfig, path: str, digest: str, progress: Any = None
) -> dict[str, Any]:
    """Record one eye's trajectories into ``path``; returns counts and timing.

    ``progress``: optional queue receiving (path, trajectories_done, frames_done).
    """
    from retnav.sim.world import World

    t_start = time.perf_counter()
    world = World(world_cfg)
    rng = np.random.default_rng(np.random.SeedSequence([world_cfg.eye.seed, 0xC011EC7]))
    writer = RecordingWriter(path, shard_metadata(world, world_cfg, cfg, digest))
    clock_ns = 0
    n_frames = 0
    try:
        K, dist = world.camera.opencv_model()
        writer.write_calibration(0, K, dist, world.camera.width, world.camera.height)
        base_minutes = world_cfg.eye.optics.minutes_since_preparation
        for traj in range(cfg.trajectories_per_eye):
            plan = plan_trajectory(world, cfg, rng)
            minutes = base_minutes + traj * cfg.lab_minutes_per_trajectory
            n, end_ns = record_trajectory(writer, world, cfg, traj, plan, minutes, clock_ns)
            n_frames += n
            clock_ns = end_ns + 1_000_000_000  # a second between trajectories
            if progress is not None:
                progress.put((path, 1, n))
        writer.close({"n_trajectories": cfg.trajectories_per_eye, "n_frames": n_frames})
    except BaseException:
        writer.abort()
        raise
    return {
        "path": path,
        "n_frames": n_frames,
        "n_trajectories": cfg.trajectories_per_eye,
        "seconds": time.perf_counter() - t_start,
        "skipped": False,
    }


def _worker(args: tuple) -> dict[str, Any]:
    cv2.setNumThreads(1)
    return record_shard(*args)


def collect(
    world_cfg: WorldConfig,
    cfg: CollectConfig,
    output_dir: str,
    first_seed: int,
    num_eyes: int | None = None,
) -> list[dict[str, Any]]:
    """Record ``num_eyes`` shards (seeds first_seed, first_seed + 1, ...) under output_dir.

    Complete shards with the same config hash are skipped; leftover ``.tmp`` files of a killed
    run are removed and their shards redone.
    """
    cfg.validate()
    kind = world_cfg.eye.kind
    n_eyes = cfg.eyes_for(kind) if num_eyes is None else num_eyes
    jobs, results = [], []
    for i in range(n_eyes):
        wc = dataclasses.replace(
            world_cfg, eye=dataclasses.replace(world_cfg.eye, seed=first_seed + i)
        )
        wc.validate()
        digest = config_hash(wc, cfg)
        path = shard_path(output_dir, kind, first_seed + i)
        if os.path.exists(path + ".tmp"):
            os.remove(path + ".tmp")  # a killed run's partial shard
        if shard_is_complete(path, digest):
            results.append({"path": path, "skipped": True, "n_frames": 0, "n_trajectories": 0})
            continue
        jobs.append((wc, cfg, path, digest))
    if not jobs:
        return results
    workers = cfg.workers or os.cpu_count() or 1
    workers = max(1, min(workers, len(jobs)))
    total = len(jobs) * cfg.trajectories_per_eye
    bar = _progress(total, cfg.progress, f"collect {kind}")
    t0 = time.perf_counter()
    frames = 0
    if workers == 1:
        q = _LocalQueue(bar, t0)
        for job in jobs:
            results.append(record_shard(*job, progress=q))
        frames = q.frames
    else:
        # forkserver, not fork: a fork after OpenCV or BLAS started their threads (e.g. after
        # rendering in the same process) can deadlock the child.
        method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
        ctx = mp.get_context(method)
        with mp.Manager() as manager:
            queue = manager.Queue()
            with ProcessPoolExecutor(workers, mp_context=ctx) as pool:
                futures = [pool.submit(_worker, (*job, queue)) for job in jobs]
                pending = set(futures)
                while pending:
                    while not queue.empty():
                        _, n_t, n_f = queue.get()
                        frames += n_f
                        _tick(bar, n_t, frames, t0)
                    done = {f for f in pending if f.done()}
                    for f in done:
                        results.append(f.result())  # re-raises a worker's error
                    pending -= done
                    time.sleep(0.05)
                for f in as_completed(futures):
                    f.result()
            while not queue.empty():
                _, n_t, n_f = queue.get()
                frames += n_f
                _tick(bar, n_t, frames, t0)
    if bar is not None:
        bar.close()
    return results


class _LocalQueue:
    def __init__(self, bar: Any, t0: float) -> None:
        self.bar, self.t0, self.frames = bar, t0, 0

    def put(self, item: tuple) -> None:
        self.frames += item[2]
        _tick(self.bar, item[1], self.frames, self.t0)


def _progress(total: int, enabled: bool, desc: str) -> Any:
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="traj", dynamic_ncols=True)


def _tick(bar: Any, n: int, frames: int, t0: float) -> None:
    if bar is None:
        return
    bar.update(n)
    bar.set_postfix(frames=frames, fps=f"{frames / max(time.perf_counter() - t0, 1e-9):.0f}")
