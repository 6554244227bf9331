"""An int8 copy of an artifact's ONNX graph, for the geometry step's batch of goals.

The geometry fit predicts d at >= 200 goal pixels around the user's goal, one backbone pass
per goal: on this 2-core CPU that batch took 0.53-0.74 s (a fast day) to 1.04-1.18 s (slower
days) in float32 ONNX Runtime, against a target of 1 s. Static int8 quantization of the convolutions
(weights per output channel, activations per tensor, ranges calibrated on the artifact's own
training cache) runs it about twice as fast on CPUs with int8 dot products (AVX-512 VNNI
here: 0.24-0.36 s). The heads and the decoding stay float32.

``quantize_artifact`` writes ``model.int8.onnx`` beside the float32 graph, measures the int8
graph against the float32 one on cache samples it did not calibrate on, and records the file
(path, SHA-256) and those differences in the sidecar. ``load_predictor(backend="onnx_int8")``
then loads it; nothing picks it by default, since the sidecar's validation variances belong to
the float32 graph (``docs/perception.md``, "The int8 graph").
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from retnav import validate as check
from retnav.atomic import atomic_target
from retnav.data.bins import BinSpec
from retnav.data.cache import load_cache
from retnav.data.config import input_spec
from retnav.errors import ConfigError, DataError
from retnav.model.export import (
    LOAD_FILE_NAMES,
    ort_session,
    read_sidecar,
    sha256_file,
    sidecar_update,
)

INT8_FILE = LOAD_FILE_NAMES["onnx_int8"]
CALIBRATION_BATCH = 32


def _feeds(arrays: dict[str, np.ndarray], idx: np.ndarray, fovea: bool, light: bool,
           batch: int) -> Iterator[dict[str, np.ndarray]]:
    """The graph's inputs for cache rows ``idx``: fovea views (B, K, S, S, 3) uint8 with
    (B, 2) full-frame goal px (and (B, 3) light planes), in batches; a frame artifact's
    graph takes one (1, S, S, 3) image with its (1, 2) resized-px goal at a time."""
    step = batch if fovea else 1
    for i in range(0, len(idx), step):
        j = idx[i:i + step]
        feed = {"image": np.ascontiguousarray(arrays["images"][j], dtype=np.uint8),
                "goal_px": np.ascontiguousarray(arrays["goal_px"][j], dtype=np.float32)}
        if light:
            feed["light"] = np.ascontiguousarray(arrays["light"][j], dtype=np.float32)
        yield feed


def quantize_onnx(src: str | os.PathLike, dst: str | os.PathLike,
                  feeds: list[dict[str, np.ndarray]]) -> None:
    """Quantize the convolutions of ONNX graph ``src`` to int8 (QDQ) and write ``dst``
    atomically.

    Args:
        src: a float32 ONNX file (an artifact's ``model.onnx``).
        dst: the int8 file to write.
        feeds: calibration inputs, each a dict of the graph's input names to arrays; the
            activation ranges are their min / max.
    """
    try:
        from onnxruntime.quantization import (
            CalibrationDataReader,
            CalibrationMethod,
            QuantFormat,
            QuantType,
            quantize_static,
        )
        from onnxruntime.quantization.shape_inference import quant_pre_process
    except ImportError as exc:
        raise DataError(f"quantizing {src} needs onnx and onnxruntime ({exc}); install them "
                        "with `pip install -e '.[onnx]'`") from exc

    if not feeds:
        raise DataError(f"{src}: no calibration samples to quantize with")

    class _Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self._it = iter(feeds)

        def get_next(self) -> dict[str, np.ndarray] | None:
            return next(self._it, None)

    with tempfile.TemporaryDirectory() as tmp:
        pre = os.path.join(tmp, "pre.onnx")
        quant_pre_process(str(src), pre, skip_symbolic_shape=True)
        with atomic_target(dst) as out:
            quantize_static(pre, str(out), _Reader(), quant_format=QuantFormat.QDQ,
                            per_channel=True, op_types_to_quantize=["Conv"],
                            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                            calibrate_method=CalibrationMethod.MinMax)


def _parity(ref: Any, q: Any, feeds: Iterator[dict[str, np.ndarray]]) -> dict[str, Any]:
    diffs = [np.abs(np.asarray(q.run(["d_mm"], f)[0], np.float64)
                    - np.asarray(ref.run(["d_mm"], f)[0], np.float64)) for f in feeds]
    a = np.concatenate(diffs)  # (N, 3) mm
    return {"n_samples": int(len(a)),
            "mean_abs_mm": np.round(a.mean(axis=0), 5).tolist(),
            "p99_abs_mm": np.round(np.quantile(a, 0.99, axis=0), 5).tolist(),
            "max_abs_mm": np.round(a.max(axis=0), 5).tolist()}


def quantize_artifact(artifact: str | os.PathLike, cache_dir: str | None = None,
                      n_calibration: int = 512, n_check: int = 500,
                      seed: int = 0) -> dict[str, Any]:
    """Add an int8 ONNX graph to an artifact and record it in the sidecar.

    Args:
        artifact: the artifact directory (or its sidecar); it must hold an ONNX file.
        cache_dir: the calibration cache; None = the training cache recorded in the
            sidecar. Its input (kind, size, views, alignment) and bins must be the
            artifact's, or it is refused.
        n_calibration: cache samples (random, seeded) whose activation ranges set the
            int8 scales.
        n_check: other cache samples on which the int8 d is compared with float32's.
        seed: the sample draw's seed.

    Returns:
        the sidecar's new ``quantization`` entry: the calibration cache and sample count, and
        per axis the mean, 99th-percentile and max |d_int8 - d_float32| (mm) on the check
        samples.
    """
    check.integer("n_calibration", n_calibration, lo=1)
    check.integer("n_check", n_check, lo=1)
    check.integer("seed", seed, lo=0)
    meta = read_sidecar(artifact)
    sc = Path(meta.pop("_sidecar_path"))
    if "onnx" not in meta["files"]:
        raise DataError(f"{sc}: the artifact has no ONNX file to quantize (it has "
                        f"{sorted(meta['files'])}); export it with export_formats "
                        "[torchscript, onnx]")
    src = sc.parent / meta["files"]["onnx"]["path"]
    if sha256_file(src) != meta["files"]["onnx"]["sha256"]:
        raise DataError(f"{src}: SHA-256 does not match the sidecar's; the file is corrupt "
                        "or was modified")
    cdir = cache_dir or (meta.get("training") or {}).get("data", {}).get("cache_dir")
    if not cdir:
        raise ConfigError("cache_dir", cache_dir, "a training cache (the artifact's sidecar "
                          "names none)")
    fovea = meta.get("fusion") == "fovea"
    fov = meta.get("fovea") or {}
    light = bool(fov.get("light_cond"))
    size = int(meta["input_size"])
    # The artifact's own input, views and bins: a cache that differs in any is refused, saying
    # how, as training refuses it (calibrating on other views would go unnoticed: the parity
    # check reads the same views).
    want = input_spec("fovea" if fovea else "frame", size, fov.get("factors", []),
                      fov.get("align", "none"), fov.get("tip_factors", []))
    cache = load_cache(str(cdir), image_size=size, bins=BinSpec.from_dict(meta["bin_spec"]),
                       input_spec=want)
    if light and "light" not in cache.arrays:
        raise DataError(f"{cdir}: the artifact is light-conditioned but the cache has no "
                        "light.npy")
    n = len(cache)
    if n < 2:
        raise DataError(f"{cdir}: {n} samples; at least 2 are needed")
    rng = np.random.default_rng(seed)
    order = rng.permutation(n)
    n_cal = min(n_calibration, n - 1)
    cal, chk = np.sort(order[:n_cal]), np.sort(order[n_cal:n_cal + n_check])
    dst = sc.parent / INT8_FILE
    # The new graph replaces the artifact's int8 file only once it reads finite d: a failure
    # leaves the previous graph, and the sidecar's record of it, as they were.
    with atomic_target(dst) as new:
        quantize_onnx(src, new, list(_feeds(cache.arrays, cal, fovea, light,
                                            CALIBRATION_BATCH)))
        sessions = [ort_session(str(p)) for p in (src, new)]
        parity = _parity(*sessions, _feeds(cache.arrays, chk, fovea, light, 100))
        if not np.isfinite(parity["max_abs_mm"]).all():
            raise DataError(f"{dst}: the int8 graph reads non-finite d on {cdir}'s samples "
                            f"(max |d_int8 - d_float32| {parity['max_abs_mm']} mm); the "
                            "artifact keeps its previous int8 graph, if any")
    entry = {"method": "onnxruntime static QDQ: Conv int8 (weights per channel, "
                       "activations uint8 per tensor, min/max), heads and decoding float32",
             "calibration_cache": str(cdir),
             "cache_manifest_hash": cache.manifest.get("digest"),
             "n_calibration": int(len(cal)), "seed": seed,
             "vs_float32": parity}
    record_int8(sc, entry)
    return entry


def record_int8(artifact: str | os.PathLike, entry: dict[str, Any]) -> Path:
    """Name the artifact's ``model.int8.onnx`` (path, SHA-256, bytes) in its sidecar, with
    how it was made (``entry``, JSON), atomically; returns the sidecar path."""
    with sidecar_update(artifact) as meta:
        dst = Path(meta["_sidecar_path"]).parent / INT8_FILE
        if not dst.is_file():
            raise DataError(f"{dst}: no int8 graph to record (write it with quantize_onnx)")
        meta["files"]["onnx_int8"] = {"path": INT8_FILE, "sha256": sha256_file(dst),
                                      "bytes": dst.stat().st_size}
        meta["quantization"] = entry
    return Path(meta["_sidecar_path"])
