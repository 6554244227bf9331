import os
import shutil

import numpy as np
import pytest

from retnav.data.bins import BinSpec
from retnav.data.cache import load_cache, prepare_cache
from retnav.data.config import PrepareConfig
from retnav.data.dataset import CacheDataset, split_by_trajectory
from retnav.data.mcap_io import read_recording
from retnav.data.transforms import scale_goal_px
from retnav.errors import DataError


def _cfg(**kw):
    return PrepareConfig(image_size=64, progress=False, **kw)


@pytest.fixture(scope="module")
def cache_dir(shard_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("cache") / "c"
    prepare_cache(str(shard_dir), str(out), _cfg())
    return out


def test_cache_holds_labels_of_the_recordings(cache_dir, shard_dir):
    cache = load_cache(str(cache_dir), image_size=64, bins=BinSpec())
    a = cache.arrays
    assert a["images"].shape[1:] == (64, 64, 3) and a["images"].dtype == np.uint8
    rec = read_recording(os.path.join(shard_dir, "open_sky", "eye_0000.mcap"))
    tips = np.array([s["tip_p"] for s in rec.states])
    first = [s["traj"] for s in rec.states]
    n0 = first.count(0)
    assert np.allclose(a["d"][:n0], tips[n0 - 1] - tips[:n0], atol=1e-6)
    end = next(e for e in rec.events if e["traj"] == 0 and e["event"] == "end")
    assert np.allclose(a["goal_px"][0], scale_goal_px(np.array([end["goal_px"]]), (480, 640),
                                                      64)[0], atol=1e-4)
    assert np.all(a["d"][n0 - 1] == 0)
    assert cache.manifest["n_trajectories"] == 4 and len(set(a["traj_id"].tolist())) == 4
    assert cache.manifest["sources"][0]["sha256"]


def test_cache_with_other_bins_or_size_is_refused(cache_dir):
    with pytest.raises(DataError, match="bins .* != expected"):
        load_cache(str(cache_dir), bins=BinSpec(width_mm=0.04, n_bins=(427, 444, 180)))
    with pytest.raises(DataError, match="image_size 64 != expected 128"):
        load_cache(str(cache_dir), image_size=128)


def test_truncated_and_foreign_files_are_listed_and_the_good_ones_used(shard_dir, tmp_path):
    src = tmp_path / "rec"
    shutil.copytree(shard_dir, src)
    good = src / "open_sky" / "eye_0000.mcap"
    data = good.read_bytes()
    cut = src / "open_sky" / "eye_0001.mcap"
    cut.write_bytes(data[: len(data) // 2])  # a file cut in half
    # a valid MCAP without the retnav channels
    from mcap.writer import Writer

    with open(src / "open_sky" / "eye_0009.mcap", "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        ch = w.register_channel("/other", "json", sid)
        w.add_message(ch, log_time=0, data=b"{}", publish_time=0)
        w.finish()
    m = prepare_cache(str(src), str(tmp_path / "cache"), _cfg())
    bad = {os.path.basename(b["path"]): b["error"] for b in m["bad_sources"]}
    assert set(bad) == {"eye_0001.mcap", "eye_0009.mcap"}
    assert "eye_0001.mcap" in bad["eye_0001.mcap"] and "corrupt" in bad["eye_0001.mcap"]
    assert "missing channel" in bad["eye_0009.mcap"] and "/camera/image" in bad["eye_0009.mcap"]
    assert m["n_eyes"] == 1 and m["n_samples"] > 0


def test_empty_folder_and_missing_file(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="no .mcap recordings"):
        prepare_cache(str(tmp_path / "empty"), str(tmp_path / "c"), _cfg())
    with pytest.raises(DataError, match="no such"):
        prepare_cache(str(tmp_path / "nope"), str(tmp_path / "c"), _cfg())
    with pytest.raises(DataError, match="not a training cache"):
        load_cache(str(tmp_path / "empty"))


def test_all_bad_files_is_an_error_listing_them(shard_dir, tmp_path):
    p = tmp_path / "half.mcap"
    data = (shard_dir / "open_sky" / "eye_0000.mcap").read_bytes()
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError, match="half.mcap"):
        prepare_cache(str(p), str(tmp_path / "c"), _cfg())


def test_split_never_leaks_a_trajectory(cache_dir):
    a = load_cache(str(cache_dir)).arrays
    traj = np.repeat(np.arange(40), 7)
    eye = np.repeat(np.arange(4), 70)
    tr, va, ho = split_by_trajectory(traj, eye, 0.25, seed=3, holdout_eyes=[3])
    assert not set(traj[tr]) & set(traj[va])
    assert set(eye[ho]) == {3} and not set(eye[tr]) & {3} and not set(eye[va]) & {3}
    assert len(set(traj[va])) == round(0.25 * 30)
    assert len(tr) + len(va) + len(ho) == len(traj)
    tr2, va2, _ = split_by_trajectory(a["traj_id"], a["eye_id"], 0.25)
    assert not set(a["traj_id"][tr2]) & set(a["traj_id"][va2])


def test_dataset_batches_match_the_cache(cache_dir):
    cache = load_cache(str(cache_dir))
    ds = CacheDataset(cache, np.arange(len(cache)))
    batch = ds.__getitems__([5, 1, 3])
    rows = ds.indices[[5, 1, 3]]
    assert np.array_equal(batch["image"].numpy(), cache.arrays["images"][rows])
    assert np.array_equal(batch["y"].numpy(), cache.arrays["y"][rows])
    assert batch["goal_px"].shape == (3, 2) and batch["d"].dtype.is_floating_point
