import hashlib
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from datahelpers import tiny_collect, world_cfg

from retnav.data.collect import collect, shard_path
from retnav.data.mcap_io import iter_recordings, read_recording, verify_recording


def test_recordings_decode_with_plain_mcap_and_foxglove(shard_dir):
    # Only the mcap reader and the published Foxglove schema classes: no retnav code.
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
    from mcap.reader import make_reader

    path = os.path.join(shard_dir, "open_sky", "eye_0000.mcap")
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        summary = reader.get_summary()
        schemas = {s.name for s in summary.schemas.values()}
        assert {"foxglove.CompressedImage", "foxglove.PoseInFrame",
                "foxglove.FrameTransform", "foxglove.CameraCalibration"} <= schemas
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert meta["retnav"]["eye_seed"] == "0" and "K" in meta["camera"]
        n_img = n_pose = 0
        for _s, ch, msg in reader.iter_messages(topics=["/camera/image", "/tip/pose", "/state"]):
            if ch.topic == "/camera/image":
                img = CompressedImage.FromString(msg.data)
                assert img.format == "jpeg" and img.data[:2] == b"\xff\xd8"
                n_img += 1
            elif ch.topic == "/tip/pose":
                pose = PoseInFrame.FromString(msg.data)
                assert pose.frame_id == "robot"
                n_pose += 1
            else:
                assert {"traj", "frame", "tip_p", "force_mN", "clearance_mm"} <= json.loads(
                    msg.data).keys()
        assert n_img == n_pose > 10


def test_trajectories_are_straight_rcm_lines_to_a_hover_goal(shard_dir):
    rec = read_recording(os.path.join(shard_dir, "open_sky", "eye_0001.mcap"))
    states = rec.states
    for traj in {s["traj"] for s in states}:
        st = [s for s in states if s["traj"] == traj]
        p = np.array([s["tip_p"] for s in st])
        direction = (p[-1] - p[0]) / np.linalg.norm(p[-1] - p[0])
        off = (p - p[0]) - ((p - p[0]) @ direction)[:, None] * direction
        assert np.abs(off).max() < 1e-9  # a straight line
        steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
        assert np.allclose(steps, steps[0]) and 4.0 / 15 - 1e-9 <= steps[0] <= 6.0 / 15 + 1e-9
        assert p[0, 2] > p[-1, 2]  # descending
        clear = np.array([s["clearance_mm"] for s in st])
        assert clear.min() > 0 and 0.015 < clear[-1] < 0.11  # hovering without contact
        force = np.array([s["force_mN"] for s in st])
        assert force.max() < 1e-6  # the shaft passes through the port: no scleral force
        end = next(e for e in rec.events if e["traj"] == traj and e["event"] == "end")
        assert np.allclose(end["goal_p"], p[-1])


def test_verify_and_counts(shard_dir):
    paths = list(iter_recordings(str(shard_dir)))
    assert len(paths) == 2
    for p in paths:
        info = verify_recording(p)
        assert info["n_trajectories"] == 2 and info["n_frames"] > 10


def test_same_seed_same_recording_bytes(tmp_path, shard_dir):
    collect(world_cfg("open_sky", 0), tiny_collect(), str(tmp_path), 0)

    def digest(p):
        return hashlib.sha256(open(p, "rb").read()).hexdigest()

    assert digest(tmp_path / "open_sky" / "eye_0000.mcap") == digest(
        shard_dir / "open_sky" / "eye_0000.mcap")


def test_rerun_skips_complete_and_redoes_incomplete_shards(tmp_path):
    wc, cfg = world_cfg("open_sky", 0), tiny_collect(trajectories_per_eye=1, num_eyes=3)
    collect(wc, tiny_collect(trajectories_per_eye=1, num_eyes=1), str(tmp_path), 0)
    p0, p1, p2 = (shard_path(str(tmp_path), "open_sky", s) for s in (0, 1, 2))
    mtime0 = os.stat(p0).st_mtime_ns
    with open(p1 + ".tmp", "wb") as fh:  # a killed run's partial file
        fh.write(b"\x89MCAP0\r\n partial")
    data = open(p0, "rb").read()
    with open(p2, "wb") as fh:  # a final-named but truncated file
        fh.write(data[: len(data) // 2])
    res = collect(wc, cfg, str(tmp_path), 0)
    skipped = {r["path"] for r in res if r["skipped"]}
    assert skipped == {p0} and os.stat(p0).st_mtime_ns == mtime0
    assert not os.path.exists(p1 + ".tmp")
    for p in (p1, p2):
        verify_recording(p)


def test_resume_after_a_killed_run(tmp_path):
    code = (
        "from datahelpers import tiny_collect, world_cfg\n"
        "from retnav.data.collect import collect\n"
        f"collect(world_cfg('open_sky', 0), tiny_collect(num_eyes=2, trajectories_per_eye=10), "
        f"{str(tmp_path)!r}, 0)\n"
    )
    env = dict(os.environ, PYTHONPATH=os.path.dirname(__file__))
    proc = subprocess.Popen([sys.executable, "-c", code], env=env)
    first = shard_path(str(tmp_path), "open_sky", 0)
    deadline = time.time() + 60
    while not os.path.exists(first + ".tmp") and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert os.path.exists(first + ".tmp") and not os.path.exists(first)  # killed mid-shard
    res = collect(world_cfg("open_sky", 0), tiny_collect(num_eyes=2, trajectories_per_eye=10),
                  str(tmp_path), 0)
    assert len(res) == 2
    for p in (first, shard_path(str(tmp_path), "open_sky", 1)):
        assert verify_recording(p)["n_trajectories"] == 10
    assert not any(f.endswith(".tmp") for f in os.listdir(tmp_path / "open_sky"))


@pytest.mark.slow
def test_hydra_multirun_joblib_one_job_per_eye(tmp_path):
    cmd = [sys.executable, "-c", "from retnav.cli import collect_main; collect_main()", "-m",
           "hydra/launcher=joblib", "hydra.launcher.n_jobs=2", "eye.seed=0,1",
           "collect.num_eyes=1", "collect.trajectories_per_eye=1", "collect.speed_mm_s=[5,6]",
           "collect.progress=false", f"output_dir={tmp_path}"]
    subprocess.run(cmd, check=True, capture_output=True, cwd=tmp_path)
    for s in (0, 1):
        verify_recording(shard_path(str(tmp_path), "open_sky", s))


def test_descending_paths_bend_above_the_goal_and_end_vertical():
    from retnav.data.collect import PlannedTrajectory, config_hash, plan_trajectory
    from retnav.sim.world import World

    wc = world_cfg("open_sky", 0)
    world = World(wc)
    cfg = tiny_collect(descent_fraction=1.0, descent_mm=[0.5, 1.0], descent_lateral_mm=0.1)
    rng = np.random.default_rng(3)
    for _ in range(10):
        plan = plan_trajectory(world, cfg, rng)
        assert plan.via is not None
        lateral = np.linalg.norm(plan.via[:2] - plan.goal[:2])
        height = plan.via[2] - plan.goal[2]
        assert lateral <= 0.1 + 1e-12 and 0.5 * 0.9 - 1e-12 <= height <= 1.0 + 1e-12
        assert plan.start[2] > plan.via[2]
        p = plan.positions(15.0)
        steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
        # constant speed along the polyline: every step equal but the one cutting the corner
        arc = steps.max()
        assert arc <= plan.speed / 15.0 + 1e-9
        assert np.sum(~np.isclose(steps, arc, rtol=0, atol=1e-9)) <= 1
        assert np.allclose(p[0], plan.start) and np.allclose(p[-1], plan.goal)
        # the last frames come straight down: slant |xy| / |d| below the bend's
        near = p[np.linalg.norm(p - plan.goal, axis=1) < 0.9 * height]
        d = plan.goal - near
        assert np.all(np.linalg.norm(d[:, :2], axis=1) <= 0.2 * np.linalg.norm(d, axis=1) + 1e-9)
        # the path passes through its bend (within one step)
        assert np.min(np.linalg.norm(p - plan.via, axis=1)) <= steps.max()
    # a straight plan and the default config are what they were before the option existed
    st = PlannedTrajectory(np.array([0.0, 0, 3]), np.array([1.0, 0, 0]), np.zeros(2), 1.5, 0.05)
    q = st.positions(15.0)
    assert np.allclose(np.diff(q, axis=0), (q[1] - q[0])[None])
    assert config_hash(wc, tiny_collect()) != config_hash(wc, cfg)
    assert config_hash(wc, tiny_collect()) == config_hash(
        wc, tiny_collect(descent_mm=[0.4, 1.0], descent_lateral_mm=0.3))


def test_descent_fraction_is_validated():
    from retnav.errors import ConfigError

    with pytest.raises(ConfigError, match="collect.descent_fraction"):
        tiny_collect(descent_fraction=1.5).validate()
