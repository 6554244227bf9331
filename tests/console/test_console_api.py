"""The console's session and HTTP API: refusals that move nothing, the stop honoured within a
control period, each navigation recorded, the static folder sealed, loopback by default, a
clean Ctrl-C."""

from __future__ import annotations

import csv
import math
import socket
import time
from pathlib import Path

import numpy as np
import pytest
from consolehelpers import ConsoleProcess, wait_for
from starlette.testclient import TestClient

from retnav.console.config import ConsoleRefused, load_console
from retnav.console.server import make_app
from retnav.console.session import BUSY, ConsoleSession
from retnav.data.mcap_io import verify_recording
from retnav.errors import ConfigError

# The console steps its world in real time: measured alone, not beside another worker.
pytestmark = pytest.mark.serial

GOAL = (335.0, 250.0)  # a goal pixel near the view's centre, on the retina


def _end_phase(s: ConsoleSession, timeout_s: float = 60.0) -> dict:
    """The first state, published after this call, of a navigation that has ended."""
    seq0 = s.latest()[0]
    return wait_for(lambda: (st := s.latest()[2])["seq"] > seq0 + 1 and st["phase"] not in
                    BUSY and st, timeout_s, "the navigation's end")


def test_the_console_config_binds_loopback_unless_told_otherwise() -> None:
    app = load_console([])
    assert app.host == "127.0.0.1" and app.loopback
    assert app.protocol.name == "console_intact" and app.protocol.track_drift
    assert not load_console(["host=0.0.0.0"]).loopback
    with pytest.raises(ConfigError, match="host"):
        load_console(["host=my laptop"])
    with pytest.raises(ConfigError, match="retract_speed_mm_s"):
        load_console(["retract_speed_mm_s=50"])


def test_bad_clicks_are_refused_with_a_message_and_nothing_moves(tmp_path: Path) -> None:
    app = load_console([f"output_dir={tmp_path}", "reach_radius_mm=0.5"])
    s = ConsoleSession(app)
    s.start()
    try:
        with TestClient(make_app(s)) as client:
            before = s.latest()[2]["truth"]["tip_p"]
            cases = [
                (b"not json", 400, "not JSON"),
                (b"[1, 2]", 400, "JSON object"),
                (b'{"u": 300}', 400, "bad arguments"),
                (b'{"u": "a", "v": 2}', 400, "finite numbers"),
                (b'{"u": true, "v": 2}', 400, "finite numbers"),
                (b'{"u": -5, "v": 10}', 400, "outside the 640x480 view"),
                (b'{"u": 4, "v": 4}', 400, "off the retina"),
                (b'{"u": 390, "v": 240}', 400, "beyond the reachable 0.5 mm"),
            ]
            for body, status, words in cases:
                r = client.post("/api/click", content=body,
                                headers={"Content-Type": "application/json"})
                assert r.status_code == status, (body, r.text)
                assert words in r.json()["error"], (body, r.json())
            st = s.latest()[2]
            assert st["phase"] == "idle" and st["trials"] == 0
            # held at rest: it moves no more than the encoders' micrometre noise lets it
            np.testing.assert_allclose(st["truth"]["tip_p"], before, atol=5e-3)
            assert st["truth"]["speed_mm_s"] < 0.05
            assert client.post("/api/fly", json={}).status_code == 404
            r = client.post("/api/click", content=b'{"u": 335, "v": 250}')  # no Content-Type
            assert r.status_code == 415 and "application/json" in r.json()["error"]
    finally:
        s.close()


def test_a_click_while_navigating_is_refused_and_stop_when_idle_too(session) -> None:
    with TestClient(make_app(session)) as client:
        r = client.post("/api/stop", json={})
        assert r.status_code == 409 and "nothing to stop" in r.json()["error"]
        assert client.post("/api/resume", json={}).status_code == 409
        r = client.post("/api/click", json={"u": GOAL[0], "v": GOAL[1]})
        assert r.status_code == 200 and r.json()["phase"] == "navigating", r.text
        r = client.post("/api/click", json={"u": 300.0, "v": 230.0})
        assert r.status_code == 409 and "press stop" in r.json()["error"]
        assert client.post("/api/configure", json={"seed": 2}).status_code == 409
        assert client.post("/api/stop", json={}).status_code == 200
        wait_for(lambda: session.latest()[2]["phase"] == "stopped", 5, "the stopped phase")
        assert client.post("/api/resume", json={}).status_code == 200
        st = _end_phase(session)
        assert st["phase"] == "reached", st["reason"]


def test_unknown_eye_kind_seed_and_artifact_are_refused(session, tmp_path: Path) -> None:
    with TestClient(make_app(session)) as client:
        r = client.post("/api/configure", json={"eye": "pig"})
        assert r.status_code == 400 and "intact | open_sky" in r.json()["error"]
        r = client.post("/api/configure", json={"seed": -1})
        assert r.status_code == 400 and "non-negative integer" in r.json()["error"]
        r = client.post("/api/configure", json={"predictor": "crystal ball"})
        assert r.status_code == 400 and "oracle | network" in r.json()["error"]
        missing = tmp_path / "no_such_artifact"
        r = client.post("/api/configure", json={"predictor": "network",
                                                "predictor_path": str(missing)})
        assert r.status_code == 400 and "no_such_artifact" in r.json()["error"]
        assert session.latest()[2]["eye"] == {"kind": "intact", "seed": 0}  # unchanged
        r = client.post("/api/configure", json={"eye": "open_sky", "seed": 3})
        assert r.status_code == 200, r.text
        st = wait_for(lambda: (x := session.latest()[2])["eye"]["kind"] == "open_sky" and x, 10,
                      "the open-sky eye")
        assert st["eye"]["seed"] == 3 and st["protocol"] == "open_sky_cc"
        r = client.post("/api/configure", json={"predictor": "oracle"})  # the rest is kept
        assert r.status_code == 200 and r.json()["seed"] == 3 and r.json()["eye"] == "open_sky"


def test_frames_arrive_and_differ_and_the_static_folder_is_sealed(session) -> None:
    with TestClient(make_app(session)) as client:
        assert "retnav console" in client.get("/").text
        assert client.get("/static/console.js").status_code == 200
        for path in ("/static/%2e%2e/session.py", "/static/..%2fsession.py",
                     "/static/%2e%2e/%2e%2e/console/config.py", "/static//etc/passwd"):
            r = client.get(path)
            assert r.status_code == 404, path
            assert "ConsoleSession" not in r.text and "root:" not in r.text
        a = client.get("/api/frame.jpg").content
        wait_for(lambda: client.get("/api/frame.jpg").content != a, 5, "a new frame")
        assert a[:2] == b"\xff\xd8"  # a JPEG
        with client.websocket_connect("/ws") as ws:
            s1, f1 = ws.receive_json(), ws.receive_bytes()
            s2, f2 = ws.receive_json(), ws.receive_bytes()
        assert s2["seq"] > s1["seq"] and f1 != f2  # the camera's noise: no two frames alike


def test_stop_is_honoured_within_one_control_period_and_the_tip_brakes(session) -> None:
    session.request("click", {"u": GOAL[0], "v": GOAL[1]})
    wait_for(lambda: session.latest()[2]["truth"]["speed_mm_s"] > 0.5, 30, "the tip moving")
    session.stop()
    st = wait_for(lambda: (x := session.latest()[2])["phase"] == "stopped" and x, 5, "stopped")
    T = st["period_s"]
    stop = st["stop"]
    assert 0.0 <= stop["applied_t"] - stop["requested_t"] <= T + 1e-9  # the next period
    # in wall time: the next period starts within T of the request when the world keeps time
    # (a loaded machine can make a period late: a second one and 50 ms of slack bound that)
    assert stop["latency_ms"] <= 2e3 * T + 50.0
    # then the robot brakes at its acceleration limit: at rest within ceil(v / (a T)) periods
    a_max = session.app.robot.a_max_mm_s2
    t_end = stop["applied_t"] + (math.ceil(3.0 / (a_max * T)) + 2) * T
    seen: dict[int, float] = {}

    def braked() -> bool:
        x = session.latest()[2]
        seen[x["seq"]] = x["truth"]["speed_mm_s"]
        return x["t"] >= t_end

    wait_for(braked, 30, "the braking's end", every_s=0.01)
    speeds = [seen[k] for k in sorted(seen)]
    assert speeds[-1] < 0.02, speeds[-5:]
    assert all(b <= a + 0.05 for a, b in zip(speeds, speeds[1:], strict=False)), speeds


def test_errors_inside_a_navigation_fail_the_trial_not_the_console(session) -> None:
    """The loop raising (e.g. the tracked goal leaving the view) ends that trial as failed;
    the world goes on holding and the next click is taken."""
    from retnav.errors import GeometryError

    session.request("click", {"u": GOAL[0], "v": GOAL[1]})
    wait_for(lambda: session.latest()[2]["phase"] == "navigating", 30, "navigating")

    def broken():
        raise GeometryError("the tracked goal [700.0, 10.0] left the view")
        yield  # a generator, as control_periods is

    session.run.periods = broken()
    st = _end_phase(session)
    assert st["phase"] == "failed" and "left the view" in st["reason"]
    assert session.alive and st["last_trial"]["status"] == "failed"
    wait_for(lambda: session.latest()[2]["truth"]["speed_mm_s"] < 0.02, 10, "the tip at rest")
    assert session.request("click", {"u": GOAL[0], "v": GOAL[1]})["ok"]


def test_retract_draws_the_tip_back_along_the_shaft_and_drift_moves_the_eye(session) -> None:
    st0 = session.latest()[2]
    assert session.request("retract")["phase"] == "retracting"
    st = _end_phase(session, 15)
    assert st["phase"] == "idle" and "retracted" in st["reason"], st["reason"]
    d = np.array(st["truth"]["tip_p"]) - np.array(st0["truth"]["tip_p"])
    assert 0.98 <= float(np.linalg.norm(d)) <= 1.1 and d[2] > 0.5  # 1 mm back, up and out
    r = session.request("drift", {"dx_mm": 0.2, "dy_mm": -0.1})
    np.testing.assert_allclose(r["target_mm"], [0.2, -0.1], atol=0.05)
    st = wait_for(lambda: (x := session.latest()[2])["t"] > st["t"] + 1.0 and x, 10, "1 s")
    np.testing.assert_allclose(st["truth"]["eye_offset_mm"][:2], [0.2, -0.1], atol=0.05)
    with pytest.raises(ConsoleRefused, match="dx_mm"):
        session.request("drift", {"dx_mm": 0.2})  # both or neither


def test_each_navigation_is_recorded_with_its_trials_row(session) -> None:
    session.request("click", {"u": GOAL[0], "v": GOAL[1]})
    st = _end_phase(session)
    assert st["phase"] == "reached", st["reason"]
    last = st["last_trial"]
    tip, goal = np.array(st["truth"]["tip_p"]), np.array(st["truth"]["last_goal_p"])
    assert last["xy_error_mm"] <= 0.05  # the oracle lands: the paper's figure is 0.022
    assert abs(float(np.hypot(*(tip - goal)[:2])) - last["xy_error_mm"]) < 0.01  # truth agrees
    rows = list(csv.DictReader(open(session.out / "trials.csv")))
    assert [r["status"] for r in rows] == ["reached"] and rows[0]["protocol"] == "console_intact"
    info = verify_recording(str(session.out / "recordings" / "trial_000.mcap"))
    assert info["n_frames"] >= 10
    assert (session.out / "config.yaml").exists() and (session.out / "run.json").exists()


def test_refusals_are_typed() -> None:
    e = ConsoleRefused("nothing to stop", 409)
    assert e.status == 409 and "nothing to stop" in str(e)


def _listening_addresses(port: int) -> list[str]:
    """Local addresses (hex, as /proc/net/tcp{,6} write them) listening on ``port``."""
    out = []
    lines = Path("/proc/net/tcp").read_text().splitlines()[1:]
    if Path("/proc/net/tcp6").exists():
        lines += Path("/proc/net/tcp6").read_text().splitlines()[1:]
    for line in lines:
        local, state = line.split()[1], line.split()[3]
        addr, p = local.split(":")
        if state == "0A" and int(p, 16) == port:
            out.append(addr)
    return out


def test_the_server_binds_loopback_and_ctrl_c_stops_it_cleanly(tmp_path: Path) -> None:
    p = ConsoleProcess(tmp_path / "console")
    try:
        assert _listening_addresses(p.port) == ["0100007F"]  # 127.0.0.1 only
        raw = socket.create_connection(("127.0.0.1", p.port), timeout=5)
        raw.sendall(b"GET /static/../session.py HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        reply = raw.recv(4096).decode(errors="replace")
        raw.close()
        assert " 404 " in reply.splitlines()[0] and "ConsoleSession" not in reply
        import httpx

        # another site's page cannot drive it: a form post, or a rebound host name
        r = httpx.post(p.url + "api/retract", content=b"{}",
                       headers={"Content-Type": "text/plain"})
        assert r.status_code == 415
        r = httpx.post(p.url + "api/retract", json={}, headers={"Host": "evil.example"})
        assert r.status_code == 400
        rc = p.interrupt()
        text = "".join(p.lines)
        assert rc == 0, text
        assert "retnav console: stopped" in text and "Traceback" not in text
        assert _listening_addresses(p.port) == []
    finally:
        p.kill()


def test_the_foxglove_bridge_streams_frames_and_state(session) -> None:
    """foxglove-sdk's WebSocket server (``foxglove=true``) advertises the camera and the
    state topics and streams both: the JPEG inside the CompressedImage, the state as JSON."""
    import asyncio
    import json
    import struct

    import websockets

    from retnav.console.server import foxglove_bridge, free_port

    port = free_port("127.0.0.1")
    server = foxglove_bridge(session, port, "127.0.0.1")

    async def listen() -> dict[str, bytes]:
        url = f"ws://127.0.0.1:{port}"
        async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"]) as ws:
            channels: dict[int, str] = {}
            got: dict[str, bytes] = {}
            while len(channels) < 2:
                msg = json.loads(await asyncio.wait_for(ws.recv(), 10))
                if msg.get("op") == "advertise":
                    channels.update({c["id"]: c["topic"] for c in msg["channels"]})
            subs = [{"id": i, "channelId": c} for i, c in enumerate(channels, 1)]
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            by_sub = {i: channels[c] for i, c in enumerate(channels, 1)}
            while len(got) < 2:
                m = await asyncio.wait_for(ws.recv(), 10)
                if isinstance(m, bytes) and m[0] == 1:  # message data
                    sub = struct.unpack_from("<I", m, 1)[0]
                    got[by_sub[sub]] = m[13:]
            return got

    try:
        got = asyncio.run(listen())
    finally:
        server.stop()
    assert b"\xff\xd8" in got["/camera/image/compressed"]  # the frame's JPEG
    assert json.loads(got["/console/state"])["phase"] == "idle"


def test_a_viewer_that_never_reads_does_not_slow_the_world(tmp_path: Path) -> None:
    """A WebSocket viewer with a tiny receive buffer that never reads: the server's sends to
    it block, but the world still steps in real time and another viewer still gets frames."""
    import base64

    import httpx

    p = ConsoleProcess(tmp_path / "console")
    try:
        stuck = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        stuck.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        stuck.connect(("127.0.0.1", p.port))
        key = base64.b64encode(b"retnav-slow-view").decode()
        stuck.sendall((f"GET /ws HTTP/1.1\r\nHost: 127.0.0.1:{p.port}\r\nUpgrade: websocket\r\n"
                       f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                       "Sec-WebSocket-Version: 13\r\n\r\n").encode())
        assert b" 101 " in stuck.recv(1024)  # upgraded; from now on it reads nothing
        time.sleep(1.0)  # its buffers fill within a few frames
        t0, w0 = httpx.get(p.url + "api/state").json()["t"], time.monotonic()
        seqs = []
        while time.monotonic() - w0 < 3.0:
            seqs.append(httpx.get(p.url + "api/state").json()["seq"])
            time.sleep(0.1)
        t1, w1 = httpx.get(p.url + "api/state").json()["t"], time.monotonic()
        assert (t1 - t0) / (w1 - w0) > 0.7  # simulated seconds per wall second: real time
        assert seqs[-1] - seqs[0] >= 20  # new frames for the viewer that reads
        stuck.close()
    finally:
        p.kill()
