"""One /state message for collection and the navigation rollouts (``frame_state``)."""

from __future__ import annotations

import os
from types import SimpleNamespace

import numpy as np

from retnav.data.mcap_io import _STATE_SCHEMA, frame_state, read_recording

SCHEMA_FIELDS = list(_STATE_SCHEMA["properties"])


def _values() -> dict:
    return dict(
        traj=3, frame=7, t=0.5, tip_p=np.array([1.0, 2.0, 3.0]), tip_R=np.eye(3),
        encoder_p=np.array([1.0, 2.0, 3.1]), offset=np.zeros(3), tip_px=np.array([320.0, 240.0]),
        force_xy_mN=np.array([0.5, -0.5]), force_mN=0.7, clearance_mm=1.25, contact=False,
    )


def test_frame_state_holds_the_schema_fields_in_order_then_the_extras() -> None:
    v = _values()
    state = frame_state(**v, status="running", goal_px=np.array([1.0, 2.0]))
    assert list(state) == SCHEMA_FIELDS + ["status", "goal_px"]
    assert state["clearance_mm"] == 1.25 and state["tip_p"] is v["tip_p"]  # values as given
    assert list(frame_state(**v)) == SCHEMA_FIELDS


def test_collected_states_are_exactly_the_schema_fields(shard_dir) -> None:
    rec = read_recording(os.path.join(shard_dir, "open_sky", "eye_0000.mcap"), with_images=False)
    assert rec.states and all(list(s) == SCHEMA_FIELDS for s in rec.states)
    first = rec.states[0]
    assert first["traj"] == 0 and first["frame"] == 0 and first["t"] == 0.0
    assert len(first["tip_R"]) == 9 and len(first["tip_px"]) == 2


def test_rollout_recorder_writes_the_collection_fields_first(tmp_path) -> None:
    from retnav.configs import load
    from retnav.nav.runner import Navigator, TrialRecorder

    app = load("navigate", ["protocol=intact_mpc_300um", "predictor=oracle",
                            f"output_dir={tmp_path}", "progress=false"]).validate()
    w = Navigator(app).world
    goal_px = np.array([320.0, 240.0])
    path = str(tmp_path / "trial.mcap")
    rec = TrialRecorder(path, app, 0, goal_px)
    cmd = SimpleNamespace(plan=np.zeros((25, 3)), status="running")
    image = np.zeros((w.camera.height, w.camera.width, 3), np.uint8)
    for k in range(2):
        rec.frame(w, image, k, goal_px, np.ones(3), cmd, np.full(3, 2.0))
    rec.close(SimpleNamespace(status="reached"))
    states = read_recording(path, with_images=False).states
    extras = ["goal_px", "predicted_goal_p", "true_goal_p", "plan", "status"]
    assert [list(s) for s in states] == [SCHEMA_FIELDS + extras] * 2
    assert [s["frame"] for s in states] == [0, 1] and len(states[0]["plan"]) == 13 * 3
    assert states[0]["status"] == "running" and states[0]["true_goal_p"] == [2.0, 2.0, 2.0]
