"""Cross-goal samples of the training cache (prepare.cross_goals)."""

from __future__ import annotations

import hashlib

import numpy as np

from retnav.configs import load


def test_cross_goal_samples_pair_a_frame_with_other_hover_points(tmp_path) -> None:
    from retnav.data.cache import load_cache, prepare_cache
    from retnav.data.collect import collect
    from retnav.data.mcap_io import iter_recordings, read_recording

    app = load("collect", ["eye=open_sky", "eye.seed=5", "collect.num_eyes=1",
                           "collect.trajectories_per_eye=5", "collect.workers=1",
                           "collect.progress=false", "collect.speed_mm_s=[3.0,5.0]",
                           "prepare.image_size=32", "prepare.progress=false"])
    collect(app.world_config(), app.collect, str(tmp_path), app.eye.seed)
    plain = prepare_cache(str(tmp_path / "open_sky"), str(tmp_path / "plain"), app.prepare)
    app.prepare.cross_goals = 2
    app.prepare.cross_radius_mm = 6.0
    cross = prepare_cache(str(tmp_path / "open_sky"), str(tmp_path / "cross"), app.prepare)
    assert cross["n_samples"] > plain["n_samples"]
    assert cross["digest"] != plain["digest"]

    rec = read_recording(next(iter(iter_recordings(str(tmp_path / "open_sky")))),
                         with_images=False)
    traj = np.array([s["traj"] for s in rec.states])
    tips = np.array([s["tip_p"] for s in rec.states])
    hover = np.array([tips[np.flatnonzero(traj == t)[-1]] for t in np.unique(traj)])
    c = load_cache(str(tmp_path / "cross"))
    imgs, d = np.asarray(c.arrays["images"]), np.asarray(c.arrays["d"])
    tid = np.asarray(c.arrays["traj_id"])  # the frame's own trajectory, in np.unique order

    def recorded(p: np.ndarray) -> bool:
        return bool(np.linalg.norm(tips - p, axis=1).min() < 1e-4)

    # A frame's own sample: its trajectory's hover point minus a recorded tip. A cross-goal
    # sample: another trajectory's hover point minus a recorded tip, the same tip as its
    # frame's own sample (same image bytes here: frame input).
    own: dict[str, list] = {}
    crossed = []
    for i in range(len(d)):
        key = hashlib.sha1(imgs[i].tobytes()).hexdigest()
        if recorded(hover[tid[i]] - d[i]):
            own.setdefault(key, []).append(hover[tid[i]] - d[i])
            continue
        others = [k for k in range(len(hover)) if k != tid[i] and recorded(hover[k] - d[i])]
        assert others, f"row {i}: d is no hover point minus a recorded tip"
        crossed.append((key, [hover[k] - d[i] for k in others]))
    assert len(crossed) == cross["n_samples"] - plain["n_samples"] > 0
    assert all(any(np.allclose(t, o, atol=1e-4) for t in ts for o in own[key])
               for key, ts in crossed)
