"""The training cache: what training reads fast, written once from the MCAP recordings.

Layout of a cache folder (memory-mappable ``.npy`` arrays plus a manifest)::

    images.npy    (N, S, S, 3) uint8 RGB, resized to the network input (input "frame"), or
                  (N, K, S, S, 3) goal-centred views at K scales (input "fovea"), then
                  any tip-centred ones (``prepare.fovea_tip_factors``)
    goal_px.npy   (N, 2) float32 px (u right, v down) in the resized image ("frame") or in
                  the full-resolution frame ("fovea")
    d.npy         (N, 3) float32 mm, d = goal - tip, robot frame
    y.npy         (N, 3) int64 bin indices (-1 where out of range)
    in_range.npy  (N,) bool
    traj_id.npy   (N,) int64, unique across the cache
    eye_id.npy    (N,) int64, the eye's seed
    clearance.npy (N,) float32 mm, the tip's true clearance
    angle.npy     (N,) float32 rad, light-aligned fovea only: each sample's view turn
                  (:func:`retnav.data.transforms.light_angle`); ``y`` and ``in_range`` are
                  then of d turned into the view frame, ``d`` stays in the robot frame
    light.npy     (N, 3) float32, light-aligned fovea only: the light pipe relative to the
                  sample's tip (:func:`retnav.data.transforms.light_geometry`), the input of
                  networks with ``model.light_cond``
    manifest.json schema version, bin spec, image size, sources and their SHA-256, counts

It is written to ``<dir>.tmp`` and renamed when complete. Loading checks the manifest against
what the caller expects and says what differs.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

import retnav
from retnav.data.bins import BinSpec
from retnav.data.config import PrepareConfig
from retnav.data.labels import bin_labels, trajectory_labels
from retnav.data.mcap_io import iter_recordings, read_recording
from retnav.data.transforms import (
    fovea_input,
    light_angle,
    light_geometry,
    resize_frame,
    scale_goal_px,
    to_view_frame,
)
from retnav.errors import DataError

CACHE_SCHEMA_VERSION = 1
ARRAYS = ("images", "goal_px", "d", "y", "in_range", "traj_id", "eye_id", "clearance")
#: Arrays only some caches hold (light-aligned fovea: ``angle`` and ``light``).
OPTIONAL_ARRAYS = ("angle", "light")


def light_mm_from_metadata(meta: dict[str, Any], source: str = "recording") -> np.ndarray:
    """The light pipe's tip (3,) mm, robot frame, from a recording's "eye" metadata."""
    try:
        light = np.asarray(json.loads(meta["eye"]["light_mm"]), np.float64).reshape(-1)
    except (KeyError, TypeError, ValueError) as exc:
        raise DataError(f"{source}: no light pipe in its metadata ({exc}); record it again "
                        "with retnav-collect") from exc
    if light.shape != (3,) or not np.isfinite(light).all():
        raise DataError(f"{source}: eye.light_mm is {light.tolist()}; expected 3 finite mm")
    return light


def light_px_from_metadata(meta: dict[str, Any], source: str = "recording") -> np.ndarray:
    """The light pipe's tip (2,) px in the frame, from a recording's "eye" and "camera"
    metadata (:func:`retnav.data.collect.shard_metadata`): its robot-frame position projected
    with the recorded intrinsics, distortion and camera pose (looking down -z, v along -y)."""
    try:
        light = np.asarray(json.loads(meta["eye"]["light_mm"]), np.float64)
        K = np.asarray(json.loads(meta["camera"]["K"]), np.float64)
        dist = np.asarray(json.loads(meta["camera"]["dist"]), np.float64)
        centre = np.asarray(json.loads(meta["camera"]["center_mm"]), np.float64)
    except (KeyError, TypeError, ValueError) as exc:
        raise DataError(f"{source}: no light pipe or camera in its metadata ({exc}); "
                        "record it again with retnav-collect") from exc
    rot = np.diag([1.0, -1.0, -1.0])  # robot -> camera axes (x, -y, -z)
    rvec, _ = cv2.Rodrigues(rot)
    uv, _ = cv2.projectPoints(light.reshape(1, 1, 3), rvec, -rot @ centre, K, dist)
    return uv.reshape(2)


def sha256_file(path: str, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


def _sources(inputs: str | list[str]) -> list[str]:
    paths: list[str] = []
    for item in [inputs] if isinstance(inputs, str) else inputs:
        if os.path.isdir(item):
            paths.extend(iter_recordings(item))
        elif os.path.isfile(item):
            paths.append(item)
        else:
            raise DataError(f"{item}: no such recording or folder")
    if not paths:
        raise DataError(f"{inputs}: no .mcap recordings found")
    return paths


def prepare_cache(inputs: str | list[str], out_dir: str, cfg: PrepareConfig) -> dict[str, Any]:
    """Build the cache at ``out_dir`` from recordings (files or folders). Returns the manifest.

    Bad recordings (truncated, corrupt, missing channels) are skipped and listed in the
    manifest's ``bad_sources``; if none is usable, a :class:`DataError` lists them all.
    """
    cfg.validate()
    spec = cfg.bin_spec()
    good, bad = _scan(_sources(inputs), cfg)
    n_total = sum(n for _, n in good)
    tmp = out_dir.rstrip("/") + ".tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    arr = _allocate(tmp, n_total, cfg)
    sources, reports = [], []
    row, traj_base = 0, 0
    bar = None
    if cfg.progress:
        from tqdm import tqdm

        bar = tqdm(total=n_total, desc="prepare", unit="frame", dynamic_ncols=True)
    for p, n_planned in good:
        try:
            rec = read_recording(p, with_images=True)
            source, report = _write_recording(p, rec, n_planned, arr, row, traj_base, cfg,
                                              spec, bar)
        except DataError as exc:  # changed or damaged between the passes
            bad.append({"path": p, "error": str(exc)})
            continue
        sources.append(source)
        reports.append(report)
        row += source["n_frames"]
        traj_base += source.pop("_n_trajectories")
    if bar is not None:
        bar.close()
    _save_arrays(tmp, arr, row, n_total)
    manifest = _manifest(cfg, spec, row, traj_base, sources, bad, reports)
    with open(os.path.join(tmp, "manifest.json"), "w") as fh:
        json.dump(manifest, fh, indent=1)
    _install(tmp, out_dir)
    return manifest


def _scan(paths: list[str], cfg: PrepareConfig) -> tuple[list[tuple[str, int]], list[dict]]:
    """Pass 1, states only: (path, number of samples) of each usable recording, and the bad
    ones with their errors; raises :class:`DataError` if none is usable."""
    good, bad = [], []
    for p in paths:
        try:
            rec = read_recording(p, with_images=False)
            if not rec.states:
                raise DataError(f"{p}: the recording holds no frames")
            good.append((p, len(_sample_plan(_labels(p, rec), cfg, rec)[0])))
        except DataError as exc:
            bad.append({"path": p, "error": str(exc)})
    if not good:
        raise DataError("no usable recording; problems:\n  " + "\n  ".join(b["error"] for b in bad))
    return good, bad


def _allocate(tmp: str, n: int, cfg: PrepareConfig) -> dict[str, np.ndarray]:
    """The cache's arrays for ``n`` samples: images memory-mapped in ``tmp``, the rest in
    memory (see the module docstring for shapes)."""
    s = cfg.image_size
    k = len(cfg.fovea_factors) + len(cfg.fovea_tip_factors)
    img_shape = (k, s, s, 3) if cfg.input == "fovea" else (s, s, 3)
    mm = np.lib.format.open_memmap
    return {
        "images": mm(os.path.join(tmp, "images.npy"), "w+", np.uint8, (n, *img_shape)),
        "goal_px": np.zeros((n, 2), np.float32),
        "d": np.zeros((n, 3), np.float32),
        "y": np.zeros((n, 3), np.int64),
        "in_range": np.zeros(n, bool),
        "traj_id": np.zeros(n, np.int64),
        "eye_id": np.zeros(n, np.int64),
        "clearance": np.zeros(n, np.float32),
        **({"angle": np.zeros(n, np.float32), "light": np.zeros((n, 3), np.float32)}
           if cfg.fovea_align == "light" else {}),
    }


def _write_recording(p: str, rec: Any, n_planned: int, arr: dict[str, np.ndarray], row: int,
                     traj_base: int, cfg: PrepareConfig, spec: BinSpec, bar: Any
                     ) -> tuple[dict[str, Any], Any]:
    """Pass 2 for one recording: its samples into ``arr`` from ``row`` on. Returns its
    manifest ``sources`` entry (with ``_n_trajectories``, to be popped) and its label report.
    """
    meta = rec.metadata
    src_hw = (int(meta["camera"]["height"]), int(meta["camera"]["width"]))
    eye_seed = int(meta["retnav"]["eye_seed"])
    labels = _labels(p, rec)
    keep, d, goal = _sample_plan(labels, cfg, rec)
    if len(keep) != n_planned:
        raise DataError(f"{p}: changed between the passes")
    fovea, s = cfg.input == "fovea", cfg.image_size
    n = len(keep)
    angle = None
    if cfg.fovea_align == "light":
        angle = light_angle(goal, light_px_from_metadata(meta, p))
    # The network learns d in its views' frame; d.npy keeps the robot frame for scoring.
    idx, ok, report = bin_labels(d if angle is None else to_view_frame(d, angle), spec)
    tip_c = _tip_centres(rec, keep, cfg, eye_seed)
    last, rgb = -1, None
    for i, src in enumerate(keep):  # sorted by frame: each frame is decoded once
        if src != last:
            bgr = cv2.imdecode(np.frombuffer(rec.images[src], np.uint8), cv2.IMREAD_COLOR)
            if bgr is None:
                raise DataError(f"{p}: frame {src} does not decode as {rec.fmt[src]}")
            rgb, last = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), src
        if fovea:
            arr["images"][row + i] = fovea_input(
                rgb, goal[i:i + 1], s, cfg.fovea_factors,
                None if angle is None else angle[i:i + 1],
                cfg.fovea_tip_factors, None if tip_c is None else tip_c[i])[0]
        else:
            arr["images"][row + i] = resize_frame(rgb, s)
        if bar is not None and i % 50 == 49:
            bar.update(50)
    if bar is not None:
        bar.update(n % 50)
    sl = slice(row, row + n)
    arr["goal_px"][sl] = goal if fovea else scale_goal_px(goal, src_hw, s)
    arr["d"][sl] = d
    arr["y"][sl] = idx
    arr["in_range"][sl] = ok
    _, inv = np.unique(labels[0][keep], return_inverse=True)
    arr["traj_id"][sl] = traj_base + inv
    arr["eye_id"][sl] = eye_seed
    arr["clearance"][sl] = [rec.states[i]["clearance_mm"] for i in keep]
    if angle is not None:
        arr["angle"][sl] = angle
        arr["light"][sl] = light_geometry(labels[1][keep], light_mm_from_metadata(meta, p))
    source = {
        "path": os.path.abspath(p),
        "sha256": sha256_file(p),
        "n_frames": n,
        "eye_kind": meta["retnav"]["eye_kind"],
        "eye_seed": eye_seed,
        "config_hash": meta["retnav"]["config_hash"],
        "src_hw": list(src_hw),
        "_n_trajectories": int(inv.max()) + 1,
    }
    return source, report


def _tip_centres(rec: Any, keep: np.ndarray, cfg: PrepareConfig, eye_seed: int
                 ) -> np.ndarray | None:
    """The tip views' centres (M, 2) px: each kept frame's recorded tip projection plus a
    Gaussian calibration error of ``cfg.tip_jitter_px`` per axis (seeded by the eye), or
    None without tip views."""
    if not len(cfg.fovea_tip_factors):
        return None
    tip = np.array([rec.states[i]["tip_px"] for i in keep], np.float64).reshape(-1, 2)
    rng = np.random.default_rng(np.random.SeedSequence([eye_seed, 0x71B5]))
    return tip + rng.normal(0.0, cfg.tip_jitter_px, tip.shape)


def _save_arrays(tmp: str, arr: dict[str, np.ndarray], row: int, n_total: int) -> None:
    arr["images"].flush()
    del arr["images"]
    for name, a in arr.items():
        np.save(os.path.join(tmp, f"{name}.npy"), a[:row])
    if row != n_total:  # a file failed in pass 2: shrink the image array to the rows written
        imgs = np.load(os.path.join(tmp, "images.npy"), mmap_mode="r")[:row]
        np.save(os.path.join(tmp, "images_trim.npy"), imgs)
        os.replace(os.path.join(tmp, "images_trim.npy"), os.path.join(tmp, "images.npy"))


def _manifest(cfg: PrepareConfig, spec: BinSpec, n: int, n_traj: int, sources: list[dict],
              bad: list[dict], reports: list[Any]) -> dict[str, Any]:
    total = {
        k: sum(getattr(r, k) for r in reports) for k in ("n", "out_x", "out_y", "out_z", "out_any")
    }
    manifest = {
        "schema_version": CACHE_SCHEMA_VERSION,
        "package_version": retnav.__version__,
        "created_unix": time.time(),
        "image_size": cfg.image_size,
        "input": cfg.input_spec(),
        "bins": spec.to_dict(),
        "bins_digest": spec.digest(),
        "n_samples": n,
        "n_trajectories": n_traj,
        "n_eyes": len(sources),
        "labels": {
            "n": total["n"],
            "out_of_range_x": total["out_x"],
            "out_of_range_y": total["out_y"],
            "out_of_range_z": total["out_z"],
            "out_of_range_any": total["out_any"],
        },
        "sources": sources,
        "bad_sources": bad,
        "config": dataclasses.asdict(cfg),
    }
    manifest["digest"] = hashlib.sha256(
        json.dumps(
            {k: manifest[k] for k in ("schema_version", "image_size", "input", "bins", "sources")},
            sort_keys=True,
        ).encode()
    ).hexdigest()[:16]
    return manifest


def _install(tmp: str, out_dir: str) -> None:
    """Move the finished ``tmp`` folder to ``out_dir``, replacing an old cache last."""
    if os.path.exists(out_dir):
        old = out_dir.rstrip("/") + ".old"
        shutil.rmtree(old, ignore_errors=True)
        os.replace(out_dir, old)
        os.replace(tmp, out_dir)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.makedirs(os.path.dirname(os.path.abspath(out_dir)), exist_ok=True)
        os.replace(tmp, out_dir)


def _labels(p: str, rec: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per frame of a recording: trajectory (n,), tip (n, 3) mm, d = p_last - p_t (n, 3) mm
    (robot frame) and the trajectory's goal pixel (n, 2) px in the full-resolution frame."""
    states = rec.states
    traj = np.array([st["traj"] for st in states])
    tips = np.array([st["tip_p"] for st in states], float)
    d = np.zeros((len(states), 3))
    goal = np.zeros((len(states), 2))
    goal_by_traj = {e["traj"]: e["goal_px"] for e in rec.events if e["event"] == "end"}
    for t in np.unique(traj):
        sel = np.flatnonzero(traj == t)
        d[sel] = trajectory_labels(tips[sel])
        if int(t) not in goal_by_traj:
            raise DataError(f"{p}: trajectory {t} has no end event with its goal")
        goal[sel] = goal_by_traj[int(t)]
    return traj, tips, d, goal


def _sample_plan(labels: tuple[np.ndarray, ...], cfg: PrepareConfig, rec: Any
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The samples a recording contributes: (frame index (M,), d (M, 3) mm, goal (M, 2) px),
    sorted by frame.

    Each kept frame (:func:`_keep_rows`) with its own trajectory's goal, and, with
    ``cross_goals`` > 0, up to that many *cross-goal* samples per frame: the same frame
    paired with the goal of another trajectory of the same eye whose hover point lies within
    ``cross_radius_mm`` of the tip, labelled d = that hover point - tip (the eye does not
    move during collection, so the hover point is where it was). Along one straight-line
    trajectory d_z is a fixed multiple of the XY offset, so a network can read depth off the
    XY offset once it recognises the goal's surroundings, instead of off the shadow; pairing
    one goal with tips of many trajectories, at many heights, takes that shortcut away.
    """
    traj, tips, d, goal = labels
    keep = _keep_rows(d, cfg)
    if cfg.cross_goals <= 0:
        return keep, d[keep], goal[keep]
    ends = {int(t): int(np.flatnonzero(traj == t)[-1]) for t in np.unique(traj)}
    hover = np.array([tips[i] for i in ends.values()])  # (T, 3) mm, p_last per trajectory
    hover_goal = np.array([goal[i] for i in ends.values()])
    hover_traj = np.array(list(ends))
    seed = int(rec.metadata["retnav"]["eye_seed"])
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xC205]))
    src, dd, gg = [keep], [d[keep]], [goal[keep]]
    for i in keep:
        cand = np.flatnonzero((np.linalg.norm(hover - tips[i], axis=1) < cfg.cross_radius_mm)
                              & (hover_traj != traj[i]))
        if len(cand) == 0:
            continue
        pick = rng.choice(cand, size=min(cfg.cross_goals, len(cand)), replace=False)
        src.append(np.full(len(pick), i))
        dd.append(hover[pick] - tips[i])
        gg.append(hover_goal[pick])
    s_all = np.concatenate(src)
    order = np.argsort(s_all, kind="stable")
    return s_all[order], np.concatenate(dd)[order], np.concatenate(gg)[order]


def _keep_rows(d: np.ndarray, cfg: PrepareConfig) -> np.ndarray:
    """Indices of the frames to cache: all within ``far_mm`` of the goal, every
    ``far_stride``-th beyond."""
    r = np.linalg.norm(d, axis=1)
    far = r >= cfg.far_mm
    rank = np.cumsum(far) - 1
    return np.flatnonzero(~far | (rank % cfg.far_stride == 0))


@dataclass
class Cache:
    """A loaded cache: ``arrays[name]`` memory-mapped, ``manifest`` its JSON, ``spec`` bins."""

    path: str
    manifest: dict[str, Any]
    arrays: dict[str, np.ndarray]
    spec: BinSpec

    def __len__(self) -> int:
        return int(self.manifest["n_samples"])


def cache_input(manifest: dict[str, Any]) -> dict[str, Any]:
    """The manifest's input spec; caches from before the fovea hold whole frames."""
    return manifest.get("input") or {"kind": "frame", "size": manifest.get("image_size")}


def load_cache(path: str, *, image_size: int | None = None, bins: BinSpec | None = None,
               input_spec: dict[str, Any] | None = None) -> Cache:
    """Open a cache; with ``image_size``/``bins``/``input_spec``, refuse one that differs,
    saying how."""
    mpath = os.path.join(path, "manifest.json")
    if not os.path.exists(mpath):
        raise DataError(
            f"{path}: not a training cache (no manifest.json); build one with "
            "`retnav-prepare` or `retnav-collect stage=prepare`"
        )
    try:
        with open(mpath) as fh:
            manifest = json.load(fh)
    except json.JSONDecodeError as exc:
        raise DataError(f"{mpath}: corrupt manifest ({exc})") from exc
    diffs = []
    if manifest.get("schema_version") != CACHE_SCHEMA_VERSION:
        diffs.append(f"schema_version {manifest.get('schema_version')} != {CACHE_SCHEMA_VERSION}")
    if image_size is not None and manifest.get("image_size") != image_size:
        diffs.append(f"image_size {manifest.get('image_size')} != expected {image_size}")
    if input_spec is not None and cache_input(manifest) != input_spec:
        diffs.append(f"input {cache_input(manifest)} != expected {input_spec}")
    spec = BinSpec.from_dict(manifest["bins"])
    if bins is not None and spec != bins:
        diffs.append(f"bins {spec.to_dict()} != expected {bins.to_dict()}")
    if diffs:
        raise DataError(
            f"{path}: cache does not match: "
            + "; ".join(diffs)
            + ". Rebuild it with the expected settings."
        )
    arrays = {}
    aligned = cache_input(manifest).get("align", "none") != "none"
    for name in ARRAYS + (OPTIONAL_ARRAYS if aligned else ()):
        f = os.path.join(path, f"{name}.npy")
        if name == "light" and not os.path.exists(f):
            continue  # caches before light conditioning; a model that needs it says so
        if not os.path.exists(f):
            raise DataError(f"{f}: missing array of the cache")
        arrays[name] = np.load(f, mmap_mode="r")
        if len(arrays[name]) != manifest["n_samples"]:
            raise DataError(f"{f}: {len(arrays[name])} rows, manifest says {manifest['n_samples']}")
    return Cache(path, manifest, arrays, spec)
