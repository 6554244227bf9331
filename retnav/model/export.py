"""Export of a trained network to one artifact directory for navigation, and its loading.

Layout of an artifact directory::

    ARTIFACT/
      retnav_model.json   the sidecar (written last): everything needed to use the model
      model.ts            TorchScript (always)
      model.onnx          ONNX (optional; checked with onnxruntime at export)

Both graphs have the same signature: ``image`` uint8 (1, S, S, 3) RGB resized with
:func:`retnav.data.transforms.resize_frame`, ``goal_px`` float32 (N, 2) px in the resized
image -> ``d_mm`` (N, 3), ``std_mm`` (N, 3), ``logits_x`` (N, n_x), ``logits_y``,
``logits_z``. Normalisation, the goal layer and decoding are inside the graph. A fovea graph
takes each goal's views, ``image`` uint8 (N, K, S, S, 3), and full-frame ``goal_px``; a
light-conditioned one (``model.light_cond``) a third input, ``light`` float32 (N, 3)
(:func:`retnav.data.transforms.light_geometry`).

:func:`load_predictor` refuses (with :class:`DataError` naming the file and the problem) a
sidecar with missing keys or another schema version, a model file whose SHA-256 differs from
the sidecar's (corrupt or modified), and a model whose logit counts or decoding disagree with
the sidecar's bin spec.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import io
import json
import math
import os
import shutil
import uuid
import warnings
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch
from torch import Tensor, nn

import retnav
from retnav.atomic import atomic_write_text, locked
from retnav.data.bins import BinSpec
from retnav.errors import ConfigError, DataError
from retnav.model.config import BACKENDS, ModelConfig
from retnav.model.net import GoalNet, build_net
from retnav.model.predictor import NetworkPredictor, Runner

SCHEMA = "retnav.model.artifact"
SCHEMA_VERSION = 1
SIDECAR_NAME = "retnav_model.json"
FILE_NAMES = {"torchscript": "model.ts", "onnx": "model.onnx"}
# What load_predictor can load: the exported formats and the int8 graph that
# retnav.model.quantize adds afterwards.
LOAD_FILE_NAMES = {**FILE_NAMES, "onnx_int8": "model.int8.onnx"}
CHANNEL_ORDER = "RGB+goal"
INPUT_NAMES = ("image", "goal_px")
OUTPUT_NAMES = ("d_mm", "std_mm", "logits_x", "logits_y", "logits_z")
PARITY_TOL = 1e-4
ONNX_OPSET = 17
REQUIRED_KEYS = (
    "schema", "schema_version", "package_version", "arch", "fusion", "input_size",
    "channel_order", "normalisation", "mask", "decode", "bin_spec", "bin_spec_digest",
    "model_config", "cache_manifest_hash", "val_error_table", "sigma2_table", "inputs",
    "outputs", "files",
)


class NavigationGraph(nn.Module):
    """The exported computation: one resized image, N goals -> decoded vectors and logits."""

    def __init__(self, net: GoalNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, image: Tensor, goal_px: Tensor,
                light: Optional[Tensor] = None  # noqa: UP045 (TorchScript)
                ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """image uint8 (1, S, S, 3), goal_px float32 (N, 2) resized px (and, for a
        light-conditioned fovea, light (N, 3)) -> d_mm (N, 3), std_mm (N, 3) (mm, goal - tip,
        robot frame) and logits (N, n_x), (N, n_y), (N, n_z)."""
        lx, ly, lz = self.net.graph_logits(image, goal_px, light)
        d, s = self.net.decode(lx, ly, lz)
        return d, s, lx, ly, lz


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    # torch.jit and the TorchScript-based ONNX exporter warn that they are deprecated; the
    # warnings say nothing about this artifact.
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=FutureWarning)
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        warnings.filterwarnings("ignore", category=UserWarning, module=r"torch\..*")
        warnings.filterwarnings("ignore", message=r".*TracerWarning.*")
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        yield


def sha256_file(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _json_table(name: str, table: Mapping[str, Any] | None) -> Any:
    if table is None:
        return None
    if not isinstance(table, Mapping):
        raise ConfigError(name, table, "a dict (JSON-serialisable) or None")
    try:
        return json.loads(json.dumps(table, allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise ConfigError(name, table, f"a JSON-serialisable dict without NaN/inf ({exc})") from exc


def _check_sigma2(table: Any) -> None:
    # The geometry fit weights points by 1/sigma^2: a negative or non-finite variance there
    # would poison it, so check the documented layout when it is used.
    if table is None or "sigma2_mm2" not in table:
        return
    s2 = np.asarray(table["sigma2_mm2"], dtype=np.float64)
    if s2.ndim != 2 or s2.shape[1] != 3 or not np.isfinite(s2).all() or (s2 < 0).any():
        raise ConfigError("sigma2_table.sigma2_mm2", table["sigma2_mm2"],
                          "a (G, 3) list of finite variances >= 0 (mm^2)")
    if "edges_mm" in table and len(table["edges_mm"]) != s2.shape[0] + 1:
        raise ConfigError("sigma2_table.edges_mm", table["edges_mm"],
                          f"{s2.shape[0] + 1} edges for {s2.shape[0]} groups")


def graph_input_shape(cfg: ModelConfig) -> list[Any]:
    """The exported graph's ``image`` input: (1, S, S, 3), or the fovea's per-goal views
    ("n_goals", K, S, S, 3)."""
    s = cfg.input_size
    if cfg.fusion == "fovea":
        return ["n_goals", cfg.n_views, s, s, 3]
    return [1, s, s, 3]


def input_names(cfg: ModelConfig) -> list[str]:
    """The exported graph's inputs: ``image``, ``goal_px`` and, light-conditioned, ``light``."""
    return [*INPUT_NAMES, "light"] if cfg.light_cond else list(INPUT_NAMES)


def probe_inputs(cfg: ModelConfig, n: int, seed: int = 0) -> tuple[Tensor, ...]:
    """Random graph inputs in :func:`input_names` order (n goals): the export's parity
    probes, and timing-only calibration data."""
    gen = torch.Generator().manual_seed(seed)
    s = cfg.input_size
    if cfg.fusion == "fovea":
        k = cfg.n_views
        image = torch.randint(0, 256, (n, k, s, s, 3), dtype=torch.uint8, generator=gen)
        hw = torch.tensor([cfg.frame_hw[1] - 1, cfg.frame_hw[0] - 1], dtype=torch.float32)
        goals = torch.rand((n, 2), generator=gen) * hw
        if cfg.light_cond:  # light_geometry's ranges: L / 10, H / 10, log(L / H)
            lo = torch.tensor([0.0, 0.1, -3.0])
            light = lo + torch.rand((n, 3), generator=gen) * torch.tensor([1.5, 1.0, 6.0])
            return image, goals, light
        return image, goals
    image = torch.randint(0, 256, (1, s, s, 3), dtype=torch.uint8, generator=gen)
    goals = torch.rand((n, 2), generator=gen) * (s - 1)
    return image, goals


def ort_session(path_or_bytes: str | bytes) -> Any:
    """An ONNX Runtime CPU session over a model file or its bytes, warnings silenced, on as
    many threads as torch uses (``OMP_NUM_THREADS`` or ``torch.set_num_threads``): ONNX
    Runtime's own default takes every core, which oversubscribes parallel runs."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.log_severity_level = 3
    opts.intra_op_num_threads = torch.get_num_threads()
    opts.inter_op_num_threads = 1
    return ort.InferenceSession(path_or_bytes, sess_options=opts,
                                providers=["CPUExecutionProvider"])


def _max_abs(a: tuple[np.ndarray, ...], b: tuple[np.ndarray, ...]) -> dict[str, float]:
    """Parity per output: the max abs difference for d_mm and std_mm (mm), and for the
    logits relative to their scale, max|a - b| / max(1, max|b|): a trained net's logits reach
    tens, where float32 kernels of different libraries differ by ~1e-6 relative."""
    out = {}
    for k, x, y in zip(OUTPUT_NAMES, a, b, strict=True):
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        diff = float(np.max(np.abs(x - y)))
        out[k] = diff / max(1.0, float(np.max(np.abs(y)))) if k.startswith("logits") else diff
    return out


def export_model(
    model: nn.Module,
    path: str | os.PathLike,
    *,
    cache_manifest_hash: str | None,
    val_error_table: Mapping[str, Any] | None = None,
    sigma2_table: Mapping[str, Any] | None = None,
    formats: tuple[str, ...] = ("torchscript", "onnx"),
    model_config: ModelConfig | None = None,
    overwrite: bool = True,
    training: Mapping[str, Any] | None = None,
) -> Path:
    """Export a network to an artifact directory (see the module docstring).

    Args:
        model: a :class:`retnav.model.module.RetNavModule` or a :class:`GoalNet`
            (then ``model_config`` is required).
        path: the artifact directory to create.
        cache_manifest_hash: the training cache's manifest hash (None for an untrained or
            synthetic model; stored as null).
        val_error_table: the validation error table of the evaluation (JSON dict).
        sigma2_table: per-distance-group error variances for the geometry fit, e.g.
            ``{"edges_mm": [0, 0.5, 1, 2, 4, inf], "sigma2_mm2": [[sx, sy, sz], ...]}``
            (inf written as the string "inf" since JSON has no infinity).
        formats: a non-empty subset of ("torchscript", "onnx"); TorchScript is always written.
        model_config: the config of a bare :class:`GoalNet`.
        overwrite: replace an existing artifact at ``path``.
        training: how the model was trained (data config, split, metrics; JSON dict),
            stored as the sidecar's ``training`` so evaluation can rebuild the same split.

    Returns:
        the artifact directory. Exported outputs are checked against the PyTorch model on
        random probes (max abs difference <= 1e-4, else :class:`DataError`) and the
        differences are recorded in the sidecar.
    """
    bad = [f for f in formats if f not in FILE_NAMES]
    if bad or not formats:
        raise ConfigError("formats", formats, "a non-empty subset of ('torchscript', 'onnx')")
    formats = tuple(dict.fromkeys(("torchscript", *formats)))
    net = getattr(model, "net", model)
    cfg = getattr(model, "cfg", model_config)
    if not isinstance(net, GoalNet) or not isinstance(cfg, ModelConfig):
        raise ConfigError("model", type(model).__name__,
                          "a RetNavModule, or a GoalNet together with model_config")
    cfg.validate()
    cfg.bin_spec()  # raises on a bad bin spec before anything is written
    vet = _json_table("val_error_table", val_error_table)
    train_info = _json_table("training", training)
    s2 = _json_table("sigma2_table", sigma2_table)
    _check_sigma2(s2)

    path = Path(path)
    tmp = _temp_dir_for(path, overwrite)
    # Export a CPU float32 copy in eval mode; the caller's model is left untouched.
    graph = NavigationGraph(_cpu_copy(net, cfg)).eval()
    try:
        parity = _write_graphs(graph, cfg, tmp, formats)
        for fmt, diffs in parity.items():
            worst = max(diffs.values())
            if not worst <= PARITY_TOL:  # also catches NaN
                raise DataError(
                    f"{path}: the {fmt} export differs from the PyTorch model by {worst:.3g} "
                    f"(> {PARITY_TOL}) on {max(diffs, key=diffs.get)}; not writing the artifact"
                )
        files: dict[str, dict[str, Any]] = {}
        for fmt in formats:
            fp = tmp / FILE_NAMES[fmt]
            files[fmt] = {"path": FILE_NAMES[fmt], "sha256": sha256_file(fp),
                          "bytes": fp.stat().st_size}
        meta = _sidecar(cfg, cache_manifest_hash, vet, s2, files, parity, train_info)
        text = json.dumps(meta, indent=2, allow_nan=False)
        (tmp / SIDECAR_NAME).write_text(text + "\n")
        _replace_dir(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def _temp_dir_for(path: Path, overwrite: bool) -> Path:
    """A fresh temporary folder beside ``path``, after checking ``path`` may be replaced."""
    if path.exists():
        if not overwrite:
            raise DataError(f"{path}: exists; pass overwrite=True to replace it")
        if not path.is_dir() or (any(path.iterdir()) and not (path / SIDECAR_NAME).exists()):
            raise DataError(f"{path}: exists and is not a retnav artifact; refusing to replace")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    return tmp


def _write_graphs(graph: NavigationGraph, cfg: ModelConfig, tmp: Path,
                  formats: tuple[str, ...]) -> dict[str, dict[str, float]]:
    """Write the TorchScript (and ONNX) graph into ``tmp``, reload each and compare it with
    the PyTorch graph on random probes; returns the worst differences per format."""
    parity: dict[str, dict[str, float]] = {}
    probes = [probe_inputs(cfg, n, seed) for seed, n in ((0, 3), (1, 7))]
    with torch.no_grad():
        refs = [tuple(o.numpy() for o in graph(*p)) for p in probes]
    with _quiet(), torch.no_grad():
        scripted = torch.jit.script(graph)
        ts_path = tmp / FILE_NAMES["torchscript"]
        torch.jit.save(scripted, str(ts_path))
        loaded = torch.jit.load(str(ts_path), map_location="cpu")
        parity["torchscript"] = _worst(
            [_max_abs(tuple(o.numpy() for o in loaded(*p)), r)
             for p, r in zip(probes, refs, strict=True)])
        if "onnx" in formats:
            buf = io.BytesIO()
            names = input_names(cfg)
            torch.onnx.export(
                graph, probes[0], buf, dynamo=False, opset_version=ONNX_OPSET,
                input_names=names, output_names=list(OUTPUT_NAMES),
                dynamic_axes={"goal_px": {0: "n_goals"},
                              **({"light": {0: "n_goals"}} if cfg.light_cond else {}),
                              **({"image": {0: "n_goals"}} if cfg.fusion == "fovea" else {}),
                              **{k: {0: "n_goals"} for k in OUTPUT_NAMES}},
            )
            onnx_path = tmp / FILE_NAMES["onnx"]
            onnx_path.write_bytes(buf.getvalue())
            sess = ort_session(str(onnx_path))
            parity["onnx"] = _worst(
                [_max_abs(tuple(sess.run(None, {k: v.numpy()
                                                for k, v in zip(names, p, strict=True)})), r)
                 for p, r in zip(probes, refs, strict=True)])
    return parity


def _sidecar(cfg: ModelConfig, cache_manifest_hash: str | None, vet: Any, s2: Any,
             files: dict[str, Any], parity: dict[str, Any], train_info: Any) -> dict[str, Any]:
    """The artifact's JSON sidecar (see the module docstring)."""
    fovea = cfg.fusion == "fovea"
    spec = cfg.bin_spec()
    return {
        "schema": SCHEMA,
        "schema_version": SCHEMA_VERSION,
        "package_version": retnav.__version__,
        "torch_version": torch.__version__,
        "created_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "arch": cfg.arch,
        "fusion": cfg.fusion,
        "input_size": cfg.input_size,
        "channel_order": CHANNEL_ORDER,
        "image": ("uint8 (N, K, S, S, 3) RGB goal-centred views at the shrink factors "
                  "fovea.factors, then tip-centred ones at fovea.tip_factors "
                  "(retnav.data.transforms.fovea_input)" if fovea else
                  "uint8 (1, S, S, 3) RGB, resized with cv2.INTER_AREA "
                  "(retnav.data.transforms.resize_frame)"),
        "goal_px_convention": "u right, v down, integer coordinates at pixel centres; "
                              + ("goal_px in full-frame px" if fovea else
                                 "source -> resized: (g + 0.5) * S / (W, H) - 0.5"),
        "fovea": ({"factors": [int(k) for k in cfg.fovea_factors],
                   "frame_hw": [int(v) for v in cfg.frame_hw],
                   "align": cfg.fovea_align, "light_cond": bool(cfg.light_cond),
                   "tip_factors": [int(k) for k in cfg.fovea_tip_factors]}
                  if fovea else None),
        "normalisation": {"scale": 1.0 / 255.0, "mean": list(cfg.mean), "std": list(cfg.std)},
        "mask": {"kind": cfg.mask, "sigma_px": cfg.mask_sigma_px},
        "decode": cfg.decode,
        "bin_spec": spec.to_dict(),
        "bin_spec_digest": spec.digest(),
        "model_config": cfg.to_dict(),
        "cache_manifest_hash": cache_manifest_hash,
        "val_error_table": vet,
        "sigma2_table": s2,
        "inputs": {"image": graph_input_shape(cfg), "goal_px": ["n_goals", 2],
                   **({"light": ["n_goals", 3]} if cfg.light_cond else {})},
        "outputs": list(OUTPUT_NAMES),
        "files": files,
        "parity_max_abs": parity,
        "training": train_info,
    }


def _worst(rows: list[dict[str, float]]) -> dict[str, float]:
    return {k: max(r[k] for r in rows) for k in rows[0]}


def _cpu_copy(net: GoalNet, cfg: ModelConfig) -> GoalNet:
    copy = build_net(cfg)
    state = {k: v.detach().to("cpu", torch.float32) if v.is_floating_point() else v.cpu()
             for k, v in net.state_dict().items()}
    copy.load_state_dict(state)
    return copy.eval()


def _replace_dir(tmp: Path, path: Path) -> None:
    """Move the finished temporary directory into place (old artifact removed after)."""
    old = None
    if path.exists():
        old = path.parent / f".{path.name}.old-{uuid.uuid4().hex[:8]}"
        os.replace(path, old)
    os.replace(tmp, path)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def export_checkpoint(ckpt_path: str | os.PathLike, path: str | os.PathLike,
                      **kwargs: Any) -> Path:
    """Export a Lightning checkpoint of :class:`RetNavModule`; kwargs as :func:`export_model`."""
    from retnav.model.module import RetNavModule

    ckpt_path = Path(ckpt_path)
    if not ckpt_path.is_file():
        raise DataError(f"{ckpt_path}: checkpoint not found")
    module = RetNavModule.load_from_checkpoint(str(ckpt_path), map_location="cpu")
    return export_model(module, path, **kwargs)


# ---------------------------------------------------------------------------- loading
def _sidecar_path(path: str | os.PathLike) -> Path:
    p = Path(path)
    if p.is_dir():
        return p / SIDECAR_NAME
    if p.suffix == ".json":
        return p
    if p.name in LOAD_FILE_NAMES.values():
        return p.parent / SIDECAR_NAME
    return p


def read_sidecar(path: str | os.PathLike) -> dict[str, Any]:
    """Read and check an artifact's sidecar (the directory, the JSON or a model file path).

    Raises:
        DataError: naming the file, when it is missing, not JSON, of another schema or
            version, lacks keys, or carries an invalid bin spec or a wrong bin-spec digest.
    """
    sc = _sidecar_path(path)
    if not sc.is_file():
        raise DataError(f"{sc}: artifact sidecar not found (expected {SIDECAR_NAME} in the "
                        "artifact directory)")
    try:
        meta = json.loads(sc.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"{sc}: unreadable or not valid JSON ({exc})") from exc
    if not isinstance(meta, dict):
        raise DataError(f"{sc}: expected a JSON object, got {type(meta).__name__}")
    if meta.get("schema") != SCHEMA:
        raise DataError(f"{sc}: schema is {meta.get('schema')!r}; expected {SCHEMA!r}")
    if meta.get("schema_version") != SCHEMA_VERSION:
        raise DataError(f"{sc}: schema_version is {meta.get('schema_version')!r}; this retnav "
                        f"reads version {SCHEMA_VERSION}")
    missing = [k for k in REQUIRED_KEYS if k not in meta]
    if missing:
        raise DataError(f"{sc}: missing keys {missing}")
    try:
        spec = BinSpec.from_dict(meta["bin_spec"])
    except (DataError, ConfigError) as exc:
        raise DataError(f"{sc}: invalid bin_spec: {exc}") from exc
    if spec.digest() != meta["bin_spec_digest"]:
        raise DataError(f"{sc}: bin_spec_digest {meta['bin_spec_digest']!r} does not match the "
                        f"bin_spec ({spec.digest()!r}); the sidecar was edited or is corrupt")
    if meta["channel_order"] != CHANNEL_ORDER:
        raise DataError(f"{sc}: channel_order is {meta['channel_order']!r}; expected "
                        f"{CHANNEL_ORDER!r}")
    size = meta["input_size"]
    if isinstance(size, bool) or not isinstance(size, int) or size < 1:
        raise DataError(f"{sc}: input_size is {size!r}; expected a positive integer")
    if not isinstance(meta["files"], dict) or not meta["files"]:
        raise DataError(f"{sc}: 'files' lists no model file")
    meta["_sidecar_path"] = str(sc)
    return meta


def _torchscript_runner(path: Path, device: str) -> Runner:
    with _quiet():
        module = torch.jit.load(str(path), map_location=device)
    module.eval()

    def run(image: np.ndarray, goal_px: np.ndarray, light: np.ndarray | None = None
            ) -> tuple[np.ndarray, ...]:
        args = [torch.from_numpy(image).to(device), torch.from_numpy(goal_px).to(device)]
        if light is not None:
            args.append(torch.from_numpy(light).to(device))
        with torch.inference_mode():
            out = module(*args)
        return tuple(o.cpu().numpy() for o in out)

    return run


def _has_onnxruntime() -> bool:
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        return False
    return True


def _onnx_runner(path: Path) -> Runner:
    sess = ort_session(str(path))

    def run(image: np.ndarray, goal_px: np.ndarray, light: np.ndarray | None = None
            ) -> tuple[np.ndarray, ...]:
        feed = {"image": image, "goal_px": goal_px}
        if light is not None:
            feed["light"] = light
        return tuple(sess.run(None, feed))

    return run


def _decode_np(logits: np.ndarray, centers: np.ndarray, argmax: bool) -> np.ndarray:
    z = logits.astype(np.float64)
    p = np.exp(z - z.max(axis=-1, keepdims=True))
    p /= p.sum(axis=-1, keepdims=True)
    return centers[np.argmax(z, axis=-1)] if argmax else p @ centers


def load_predictor(path: str | os.PathLike, backend: str = "auto", device: str = "cpu",
                   max_batch: int = 256, verify: bool = True) -> NetworkPredictor:
    """Load an exported artifact as a :class:`NetworkPredictor`.

    Args:
        path: the artifact directory (or its sidecar or one of its model files).
        backend: ``"torchscript"``, ``"onnx"``, ``"onnx_int8"`` (the int8 graph of
            :func:`retnav.model.quantize.quantize_artifact`) or ``"auto"`` (float32 ONNX
            Runtime on CPU when the artifact has an ONNX file and onnxruntime is installed,
            else TorchScript; never the int8 graph).
        device: torch device of the TorchScript backend (``"cpu"``, ``"cuda"``).
        max_batch: the most goals per forward.
        verify: run a probe through the graph and check its logit counts and decoding
            against the sidecar's bin spec.

    Raises:
        DataError: naming the file and the problem, for a missing, corrupt (SHA-256
            mismatch) or mismatched artifact.
    """
    meta = read_sidecar(path)
    sc = Path(meta["_sidecar_path"])
    files = meta["files"]
    if backend == "auto":
        # On CPU, ONNX Runtime ran the graph ~1.6-2x faster than TorchScript (see
        # `retnav-bench infer`); on an accelerator, TorchScript runs on the device.
        use_onnx = "onnx" in files and str(device) == "cpu" and _has_onnxruntime()
        backend = "onnx" if use_onnx or "torchscript" not in files else "torchscript"
    if backend not in LOAD_FILE_NAMES:
        raise ConfigError("backend", backend, " or ".join(repr(b) for b in BACKENDS))
    if backend not in files:
        hint = (" (add one with `retnav-quantize artifact=...`)" if backend == "onnx_int8"
                else "")
        raise DataError(f"{sc}: the artifact has no {backend} file (it has {sorted(files)})"
                        + hint)
    entry = files[backend]
    if not isinstance(entry, dict) or "path" not in entry or "sha256" not in entry:
        raise DataError(f"{sc}: files.{backend} must name a path and a sha256, got {entry!r}")
    model_path = sc.parent / entry["path"]
    if not model_path.is_file():
        raise DataError(f"{model_path}: model file named by {sc} not found")
    digest = sha256_file(model_path)
    if digest != entry["sha256"]:
        raise DataError(f"{model_path}: SHA-256 {digest[:16]}... does not match the sidecar's "
                        f"{str(entry['sha256'])[:16]}...; the file is corrupt or was modified")
    try:
        runner = (_torchscript_runner(model_path, device) if backend == "torchscript"
                  else _onnx_runner(model_path))
    except Exception as exc:  # a loader error on a file whose hash matched: wrong format
        raise DataError(f"{model_path}: cannot be loaded as {backend}: {exc}") from exc
    predictor = NetworkPredictor(runner, meta, max_batch=max_batch)
    if verify:
        _verify(predictor, model_path)
    return predictor


def _verify(pred: NetworkPredictor, model_path: Path) -> None:
    spec = pred.bins
    s = pred.input_size
    image = np.zeros((1, s, s, 3), dtype=np.uint8)
    goals = np.array([[0.5 * (s - 1), 0.5 * (s - 1)], [0.0, s - 1.0]], dtype=np.float32)
    if pred.fusion == "fovea":
        image = np.zeros((2, pred.n_views, s, s, 3), dtype=np.uint8)
    light = np.zeros((2, 3), np.float32) if pred.light_cond else None
    try:
        out = pred.runner(image, goals, light)
    except Exception as exc:
        raise DataError(f"{model_path}: the graph does not run on a ({s}, {s}) input as the "
                        f"sidecar's input_size says: {exc}") from exc
    if len(out) != len(OUTPUT_NAMES):
        raise DataError(f"{model_path}: the graph returns {len(out)} outputs; expected "
                        f"{list(OUTPUT_NAMES)}")
    for a, name in enumerate(("x", "y", "z")):
        got = tuple(out[2 + a].shape)
        if got != (2, spec.n_bins[a]):
            raise DataError(
                f"{model_path}: the model has {got[-1]} {name} logits but the sidecar's bin "
                f"spec has {spec.n_bins[a]} {name} bins; mismatched artifact"
            )
    argmax = pred.meta.get("decode") == "argmax"
    d_np = np.stack([_decode_np(out[2 + a], spec.centers(a), argmax) for a in range(3)], axis=1)
    gap = float(np.max(np.abs(d_np - out[0])))
    if not (math.isfinite(gap) and gap <= 10 * PARITY_TOL + 1e-6 * float(np.abs(d_np).max())):
        raise DataError(
            f"{model_path}: the model's decoded d differs by {gap:.3g} mm from decoding its "
            "logits with the sidecar's bin spec (lo_mm/width_mm mismatch); mismatched artifact"
        )


def update_sidecar(path: str | os.PathLike, *, val_error_table: Mapping[str, Any] | None = None,
                   sigma2_table: Mapping[str, Any] | None = None,
                   evaluation: Mapping[str, Any] | None = None) -> Path:
    """Write an evaluation's tables into an artifact's sidecar (atomically, by rename).

    Args:
        path: the artifact directory (or its sidecar).
        val_error_table: the validation error table (JSON dict), replaces the sidecar's.
        sigma2_table: ``{"edges_mm": [...], "sigma2_mm2": (G, 3)}``, the geometry weights.
        evaluation: where and when the tables were measured (JSON dict).

    Returns:
        the sidecar path. The model files are not touched, so their SHA-256 still match.
    """
    with sidecar_update(path) as meta:
        if val_error_table is not None:
            meta["val_error_table"] = _json_table("val_error_table", val_error_table)
        if sigma2_table is not None:
            s2 = _json_table("sigma2_table", sigma2_table)
            _check_sigma2(s2)
            meta["sigma2_table"] = s2
        if evaluation is not None:
            meta["evaluation"] = _json_table("evaluation", evaluation)
    return Path(meta["_sidecar_path"])


@contextlib.contextmanager
def sidecar_update(path: str | os.PathLike) -> Iterator[dict[str, Any]]:
    """Read an artifact's sidecar, let the block change it, and write it back atomically, all
    under the sidecar's lock: an evaluation and a quantization finishing at the same time
    both keep their entries. Nothing is written if the block raises. The dict keeps
    ``_sidecar_path`` (it is not written)."""
    sc = Path(read_sidecar(path)["_sidecar_path"])  # a missing sidecar is refused, unlocked
    with locked(sc):
        meta = read_sidecar(sc)
        yield meta
        write_sidecar(sc, {k: v for k, v in meta.items() if k != "_sidecar_path"})


def write_sidecar(sc: str | os.PathLike, meta: Mapping[str, Any]) -> Path:
    """Write ``meta`` (a sidecar as :func:`read_sidecar` gave it, ``_sidecar_path`` removed)
    to the sidecar file ``sc``, atomically (a temporary name, then a rename)."""
    sc = Path(sc)
    try:
        text = json.dumps(meta, indent=2, allow_nan=False) + "\n"
    except ValueError as exc:  # NaN or inf somewhere in the tables
        raise DataError(f"{sc}: refusing to write a sidecar with non-finite numbers ({exc})") \
            from exc
    atomic_write_text(sc, text)
    return sc
