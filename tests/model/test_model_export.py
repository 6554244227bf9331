"""Export to TorchScript + ONNX, parity with PyTorch, sidecar checks, the NetworkPredictor."""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch

from retnav.data.bins import BinSpec
from retnav.data.transforms import resize_frame, scale_goal_px
from retnav.errors import ConfigError, DataError
from retnav.model import Predictor, load_predictor
from retnav.model.config import ModelConfig
from retnav.model.export import SIDECAR_NAME, export_model, read_sidecar
from retnav.model.module import RetNavModule

torch.set_num_threads(1)
S = 32
SIGMA2 = {"edges_mm": [0, 0.5, 1, 2, 4, "inf"],
          "sigma2_mm2": [[1e-4, 1e-4, 2e-4]] * 5}
TABLE = {"mae_mm": {"x": 0.05, "y": 0.04, "z": 0.08}}


def _peaky(fusion: str) -> RetNavModule:
    # Scaled heads give peaked, large logits, so parity is tested where it is hard (an
    # untrained net's near-uniform softmax would hide differences).
    torch.manual_seed(0)
    m = RetNavModule(ModelConfig(input_size=S, fusion=fusion))
    with torch.no_grad():
        for h in (m.net.head_x, m.net.head_y, m.net.head_z):
            h.weight.mul_(40.0)
    return m.eval()


@pytest.fixture(scope="module", params=["early", "late"])
def exported(request, tmp_path_factory) -> tuple[RetNavModule, Path]:
    m = _peaky(request.param)
    path = tmp_path_factory.mktemp(request.param) / "artifact"
    export_model(m, path, cache_manifest_hash="cafe1234", val_error_table=TABLE,
                 sigma2_table=SIGMA2)
    return m, path


def _inputs(n: int, seed: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return (torch.randint(0, 256, (1, S, S, 3), dtype=torch.uint8, generator=g),
            torch.rand((n, 2), generator=g) * (S - 1))


def test_sidecar_contents(exported) -> None:
    m, path = exported
    meta = read_sidecar(path)
    assert meta["channel_order"] == "RGB+goal" and meta["input_size"] == S
    assert meta["fusion"] == m.cfg.fusion and meta["mask"] == {"kind": "gaussian",
                                                              "sigma_px": 1.0}
    assert BinSpec.from_dict(meta["bin_spec"]) == BinSpec()
    assert meta["cache_manifest_hash"] == "cafe1234"
    assert meta["val_error_table"] == TABLE and meta["sigma2_table"] == SIGMA2
    assert meta["normalisation"]["mean"] == m.cfg.mean
    for fmt, name in (("torchscript", "model.ts"), ("onnx", "model.onnx")):
        data = (path / name).read_bytes()
        assert meta["files"][fmt]["sha256"] == hashlib.sha256(data).hexdigest()
    assert not list(path.parent.glob(".artifact.tmp-*"))  # no temporary left behind


def test_torchscript_and_onnx_match_pytorch_within_1e4(exported) -> None:
    m, path = exported
    image, goals = _inputs(9)
    with torch.no_grad():
        lx, ly, lz = m.net.logits_multi(image, goals.unsqueeze(0))
        d, s = m.net.decode(lx[0], ly[0], lz[0])
    ref = [d, s, lx[0], ly[0], lz[0]]
    assert float(lx.abs().max()) > 5.0  # the logits are not trivially small
    ts = torch.jit.load(str(path / "model.ts"))
    with torch.no_grad():
        out_ts = ts(image, goals)
    sess = ort.InferenceSession(str(path / "model.onnx"), providers=["CPUExecutionProvider"])
    out_onnx = sess.run(None, {"image": image.numpy(), "goal_px": goals.numpy()})
    for r, a, b in zip(ref, out_ts, out_onnx, strict=True):
        np.testing.assert_allclose(a.numpy(), r.numpy(), atol=1e-4, rtol=0)
        np.testing.assert_allclose(b, r.numpy(), atol=1e-4, rtol=0)


@pytest.mark.parametrize("backend", ["torchscript", "onnx"])
def test_predictor_matches_the_module_on_a_full_frame(exported, backend: str) -> None:
    m, path = exported
    pred = load_predictor(path, backend=backend)
    assert isinstance(pred, Predictor)
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    goals = rng.uniform([0, 0], [159, 119], (300, 2))
    pred.max_batch = 128  # several chunks
    d, s = pred.predict(frame, goals)
    assert d.shape == (300, 3) and s.shape == (300, 3) and d.dtype == np.float64
    small = torch.from_numpy(resize_frame(frame, S))[None]
    gs = torch.from_numpy(scale_goal_px(goals, frame.shape[:2], S)).float()
    with torch.no_grad():
        d_ref, s_ref = m.predict_mm(small.expand(300, S, S, 3), gs)
    np.testing.assert_allclose(d, d_ref.numpy(), atol=1e-4, rtol=0)
    np.testing.assert_allclose(s, s_ref.numpy(), atol=1e-4, rtol=0)
    empty = pred.predict(frame, np.zeros((0, 2)))
    assert empty[0].shape == (0, 3)
    with pytest.raises(ConfigError, match="inside the 160x120 frame"):
        pred.predict(frame, np.array([[160.0, 3.0]]))
    with pytest.raises(DataError, match="uint8"):
        pred.predict(frame.astype(np.float32), goals[:2])


def _copy(path: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "copy"
    shutil.copytree(path, dst)
    return dst


def _edit(art: Path, fn) -> Path:
    sc = art / SIDECAR_NAME
    meta = json.loads(sc.read_text())
    fn(meta)
    sc.write_text(json.dumps(meta))
    return sc


def test_corrupt_model_file_is_refused(exported, tmp_path) -> None:
    art = _copy(exported[1], tmp_path)
    model = art / "model.ts"
    data = bytearray(model.read_bytes())
    data[len(data) // 2] ^= 0xFF
    model.write_bytes(bytes(data))
    with pytest.raises(DataError, match="corrupt") as exc:
        load_predictor(art, backend="torchscript")
    assert str(model) in str(exc.value)
    load_predictor(art, backend="onnx")  # the intact file still loads
    (art / "model.onnx").unlink()
    with pytest.raises(DataError, match="not found"):
        load_predictor(art, backend="onnx")


def test_wrong_bins_are_refused(exported, tmp_path) -> None:
    art = _copy(exported[1], tmp_path)
    wrong = BinSpec(n_bins=(854, 887, 361))

    def sizes(meta: dict) -> None:
        meta["bin_spec"] = wrong.to_dict()
        meta["bin_spec_digest"] = wrong.digest()

    _edit(art, sizes)
    with pytest.raises(DataError, match="360 z logits but the sidecar's bin spec has 361"):
        load_predictor(art)
    # Edited without updating the digest: caught before the model is even loaded.
    _edit(art, lambda meta: meta.__setitem__("bin_spec_digest", BinSpec().digest()))
    with pytest.raises(DataError, match="bin_spec_digest"):
        load_predictor(art)
    # Same sizes, shifted range: the model decodes to other millimetres than the sidecar.
    shifted = BinSpec(lo_mm=(-8.0, -8.87, -7.0))

    def shift(meta: dict) -> None:
        meta["bin_spec"] = shifted.to_dict()
        meta["bin_spec_digest"] = shifted.digest()

    _edit(art, shift)
    with pytest.raises(DataError, match="lo_mm/width_mm mismatch"):
        load_predictor(art)


def test_missing_key_wrong_version_and_bad_json_are_refused(exported, tmp_path) -> None:
    art = _copy(exported[1], tmp_path)
    sc = _edit(art, lambda meta: meta.pop("cache_manifest_hash"))
    with pytest.raises(DataError, match=r"missing keys \['cache_manifest_hash'\]") as exc:
        load_predictor(art)
    assert str(sc) in str(exc.value)
    _edit(art, lambda meta: meta.update(cache_manifest_hash=None, schema_version=2))
    with pytest.raises(DataError, match="schema_version is 2"):
        load_predictor(art)
    sc.write_text("{not json")
    with pytest.raises(DataError, match="not valid JSON"):
        load_predictor(art)
    sc.unlink()
    with pytest.raises(DataError, match="sidecar not found"):
        load_predictor(art)


def test_export_refuses_bad_tables_and_foreign_directories(tmp_path) -> None:
    m = RetNavModule(ModelConfig(input_size=S)).eval()
    with pytest.raises(ConfigError, match="sigma2_table"):
        export_model(m, tmp_path / "a", cache_manifest_hash=None,
                     sigma2_table={"sigma2_mm2": [[1.0, -1.0, 1.0]]})
    with pytest.raises(ConfigError, match="val_error_table"):
        export_model(m, tmp_path / "a", cache_manifest_hash=None,
                     val_error_table={"x": float("nan")})
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    with pytest.raises(DataError, match="not a retnav artifact"):
        export_model(m, foreign, cache_manifest_hash=None, formats=("torchscript",))
    assert (foreign / "notes.txt").read_text() == "keep me"
    assert not list(tmp_path.glob(".*tmp-*"))


def test_a_sidecar_with_non_finite_numbers_is_refused_and_nothing_written(tmp_path) -> None:
    from retnav.model.export import write_sidecar

    sc = tmp_path / SIDECAR_NAME
    sc.write_text('{"ok": 1}\n')
    with pytest.raises(DataError, match="non-finite"):
        write_sidecar(sc, {"sigma2_table": {"z": [float("nan")]}})
    assert sc.read_text() == '{"ok": 1}\n' and [p.name for p in tmp_path.iterdir()] == [sc.name]
    write_sidecar(sc, {"ok": 2})
    assert json.loads(sc.read_text()) == {"ok": 2}


def test_onnx_sessions_run_on_torchs_thread_count(tmp_path):
    # ONNX Runtime's default takes every core, whatever OMP_NUM_THREADS says: two runs side
    # by side (the test workers, two navigation rows) would each spin a pool per session.
    from retnav.model.export import ort_session

    path = tmp_path / "id.onnx"
    torch.onnx.export(torch.nn.Identity(), (torch.zeros(1, 3),), str(path), dynamo=False)
    before = torch.get_num_threads()
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            assert ort_session(str(path)).get_session_options().intra_op_num_threads == n
    finally:
        torch.set_num_threads(before)


def test_sidecar_updates_at_the_same_time_keep_each_others_entries(tmp_path, monkeypatch):
    # An evaluation and a quantization finishing together each read, change and write the
    # sidecar; a slow write makes the two reads overlap, which without the lock loses one.
    import threading

    import retnav.model.export as ex

    art = export_model(_peaky("early"), tmp_path / "a", cache_manifest_hash=None,
                       formats=("torchscript",))
    slow_write = ex.write_sidecar

    def write(sc, meta):
        time.sleep(0.3)
        return slow_write(sc, meta)

    monkeypatch.setattr(ex, "write_sidecar", write)

    def quantized() -> None:
        with ex.sidecar_update(art) as meta:
            meta["quantization"] = {"by": "thread"}

    threads = [threading.Thread(target=ex.update_sidecar, args=(art,),
                                kwargs={"evaluation": {"by": "thread"}}),
               threading.Thread(target=quantized)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    meta = read_sidecar(art)
    assert meta["evaluation"] == {"by": "thread"} == meta["quantization"]
    assert "_sidecar_path" not in json.loads(Path(meta["_sidecar_path"]).read_text())
    with pytest.raises(DataError, match="sidecar not found"):  # refused before any lock file
        with ex.sidecar_update(tmp_path / "nowhere"):
            pass
    assert not (tmp_path / "nowhere").exists()
