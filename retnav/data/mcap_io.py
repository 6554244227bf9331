"""MCAP recordings with Foxglove schemas: writing (atomic), reading and verifying.

One recording holds one shard (one eye) of trajectories. Channels:

==================  ==============================  ===========================================
topic               schema                          content
==================  ==============================  ===========================================
/camera/image       foxglove.CompressedImage        the microscope frame (JPEG or PNG), RGB
/camera/calibration foxglove.CameraCalibration      intrinsics (K, distortion), once per shard
/tip/pose           foxglove.PoseInFrame            true tool-tip pose, frame "robot"
/tip/encoder        foxglove.PoseInFrame            the encoders' (noisy) tip pose
/eye/pose           foxglove.PoseInFrame            eye (stage) offset, frame "robot"
/tf                 foxglove.FrameTransform         robot -> eye, robot -> tool
/state              JSON (jsonschema)               per frame: ids, tip, force, clearance, contact
/trajectory         JSON (jsonschema)               trajectory start / end events with the goal
==================  ==============================  ===========================================

Times are simulated: nanoseconds from the shard's start. The file is written as
``<name>.tmp`` and renamed when complete, so a killed run never leaves a file that looks
valid; MCAP's chunk CRCs and summary section make every file verifiable.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from retnav.errors import DataError

STATE_TOPIC = "/state"
TRAJ_TOPIC = "/trajectory"
IMAGE_TOPIC = "/camera/image"
REQUIRED_TOPICS = (IMAGE_TOPIC, STATE_TOPIC, TRAJ_TOPIC)
RECORDING_SCHEMA_VERSION = 1

_STATE_SCHEMA = {
    "type": "object",
    "title": "retnav.State",
    "properties": {
        "traj": {"type": "integer"},
        "frame": {"type": "integer"},
        "t": {"type": "number", "description": "s since the trajectory's start"},
        "tip_p": {"type": "array", "items": {"type": "number"}, "description": "mm robot"},
        "tip_R": {"type": "array", "items": {"type": "number"}, "description": "row-major"},
        "encoder_p": {"type": "array", "items": {"type": "number"}},
        "offset": {"type": "array", "items": {"type": "number"}, "description": "eye, mm"},
        "tip_px": {"type": "array", "items": {"type": "number"}},
        "force_xy_mN": {"type": "array", "items": {"type": "number"}},
        "force_mN": {"type": "number"},
        "clearance_mm": {"type": "number"},
        "contact": {"type": "boolean"},
    },
}
_TRAJ_SCHEMA = {
    "type": "object",
    "title": "retnav.TrajectoryEvent",
    "properties": {
        "traj": {"type": "integer"},
        "event": {"type": "string", "enum": ["start", "end"]},
        "n_frames": {"type": "integer"},
        "goal_p": {"type": "array", "items": {"type": "number"}},
        "goal_px": {"type": "array", "items": {"type": "number"}},
        "speed_mm_s": {"type": "number"},
        "hover_mm": {"type": "number"},
    },
}


def frame_state(
    *,
    traj: int,
    frame: int,
    t: float,
    tip_p: np.ndarray,
    tip_R: np.ndarray,
    encoder_p: np.ndarray,
    offset: np.ndarray,
    tip_px: np.ndarray,
    force_xy_mN: np.ndarray,
    force_mN: float,
    clearance_mm: float,
    contact: bool,
    **extra: Any,
) -> dict[str, Any]:
    """The /state message of one frame (the ``_STATE_SCHEMA`` fields, in its order).

    Collection and the navigation rollouts write the same fields through this one function,
    so that a recording reads the same whichever wrote it.  Values are kept as given (numpy
    arrays become lists when the message is serialised).

    Args:
        traj: trajectory (collection) or trial (navigation) index.
        frame: frame index within it.
        t: s, since the trajectory's start (collection) or the world's clock (navigation).
        tip_p: (3,) mm, true tool-tip position, robot frame.
        tip_R: (3, 3) true tool orientation, robot frame (serialised row-major).
        encoder_p: (3,) mm, the encoders' (noisy) tip position, robot frame.
        offset: (3,) mm, eye (stage) offset, robot frame.
        tip_px: (2,) px, the true tip's image projection (u, v).
        force_xy_mN: (2,) mN, the (noisy) scleral force reading along tool x and y.
        force_mN: mN, the largest true scleral force over the control period.
        clearance_mm: mm, the tip's clearance above the retina.
        contact: whether the tip touched the retina during the period.
        **extra: further fields appended after these (the rollouts' goal and plan).
    Returns:
        The state dict, ready for :meth:`RecordingWriter.write_frame`.
    """
    return {
        "traj": traj,
        "frame": frame,
        "t": t,
        "tip_p": tip_p,
        "tip_R": tip_R,
        "encoder_p": encoder_p,
        "offset": offset,
        "tip_px": tip_px,
        "force_xy_mN": force_xy_mN,
        "force_mN": force_mN,
        "clearance_mm": clearance_mm,
        "contact": contact,
        **extra,
    }


def _quat(R: np.ndarray) -> tuple[float, float, float, float]:
    """Rotation matrix (3, 3) -> unit quaternion (x, y, z, w)."""
    m = np.asarray(R, float)
    w = np.sqrt(max(0.0, 1.0 + m[0, 0] + m[1, 1] + m[2, 2])) / 2.0
    x = np.sqrt(max(0.0, 1.0 + m[0, 0] - m[1, 1] - m[2, 2])) / 2.0
    y = np.sqrt(max(0.0, 1.0 - m[0, 0] + m[1, 1] - m[2, 2])) / 2.0
    z = np.sqrt(max(0.0, 1.0 - m[0, 0] - m[1, 1] + m[2, 2])) / 2.0
    x = np.copysign(x, m[2, 1] - m[1, 2])
    y = np.copysign(y, m[0, 2] - m[2, 0])
    z = np.copysign(z, m[1, 0] - m[0, 1])
    return float(x), float(y), float(z), float(w)


class RecordingWriter:
    """Writes one shard's MCAP at ``path`` (via ``path + '.tmp'``; renamed by :meth:`close`).

    Args:
        path: final file name (``.mcap``).
        metadata: name -> {str: str} records written as MCAP metadata (eye parameters, seed,
            camera intrinsics, package version, config hash, ...).
    """

    def __init__(self, path: str, metadata: dict[str, dict[str, str]]) -> None:
        from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
        from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
        from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
        from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
        from mcap.writer import CompressionType, Writer
        from mcap_protobuf.schema import register_schema

        self.path = path
        self.tmp = path + ".tmp"
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        self._fh = open(self.tmp, "wb")
        self._w = Writer(
            self._fh, compression=CompressionType.ZSTD, enable_crcs=True, chunk_size=4 * 1024 * 1024
        )
        self._w.start(profile="", library="retnav")
        self._cls = {
            "image": CompressedImage,
            "calib": CameraCalibration,
            "pose": PoseInFrame,
            "tf": FrameTransform,
        }
        ids = {k: register_schema(self._w, c) for k, c in self._cls.items()}
        ch = self._w.register_channel
        self._ch = {
            IMAGE_TOPIC: ch(IMAGE_TOPIC, "protobuf", ids["image"]),
            "/camera/calibration": ch("/camera/calibration", "protobuf", ids["calib"]),
            "/tip/pose": ch("/tip/pose", "protobuf", ids["pose"]),
            "/tip/encoder": ch("/tip/encoder", "protobuf", ids["pose"]),
            "/eye/pose": ch("/eye/pose", "protobuf", ids["pose"]),
            "/tf": ch("/tf", "protobuf", ids["tf"]),
        }
        for topic, schema in ((STATE_TOPIC, _STATE_SCHEMA), (TRAJ_TOPIC, _TRAJ_SCHEMA)):
            sid = self._w.register_schema(
                schema["title"], "jsonschema", json.dumps(schema).encode()
            )
            self._ch[topic] = ch(topic, "json", sid)
        for name, data in metadata.items():
            self._w.add_metadata(name, {k: str(v) for k, v in data.items()})
        self._seq: dict[str, int] = {}
        self.n_frames = 0

    def _add(self, topic: str, t_ns: int, data: bytes) -> None:
        seq = self._seq.get(topic, 0)
        self._seq[topic] = seq + 1
        self._w.add_message(
            self._ch[topic], log_time=t_ns, data=data, publish_time=t_ns, sequence=seq
        )

    def _pose(self, t_ns: int, frame_id: str, p: np.ndarray, R: np.ndarray) -> Any:
        msg = self._cls["pose"]()
        msg.timestamp.FromNanoseconds(t_ns)
        msg.frame_id = frame_id
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in p)
        q = _quat(R)
        o = msg.pose.orientation
        o.x, o.y, o.z, o.w = q
        return msg

    def write_calibration(
        self, t_ns: int, K: np.ndarray, dist: np.ndarray, width: int, height: int
    ) -> None:
        """Camera intrinsics (K (3, 3) px, OpenCV dist (5,)) as foxglove.CameraCalibration."""
        msg = self._cls["calib"]()
        msg.timestamp.FromNanoseconds(t_ns)
        msg.frame_id = "camera"
        msg.width, msg.height = width, height
        msg.distortion_model = "plumb_bob"
        msg.D.extend(float(v) for v in dist)
        msg.K.extend(float(v) for v in np.asarray(K).ravel())
        msg.R.extend([1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0])
        P = np.hstack([np.asarray(K), np.zeros((3, 1))])
        msg.P.extend(float(v) for v in P.ravel())
        self._add("/camera/calibration", t_ns, msg.SerializeToString())

    def write_frame(
        self,
        t_ns: int,
        image: bytes,
        fmt: str,
        state: dict[str, Any],
        tip_R: np.ndarray,
        encoder_R: np.ndarray,
    ) -> None:
        """One frame: compressed image bytes (``fmt`` 'jpeg'|'png'), poses, transforms, state.

        ``state``: the frame's /state message, built by :func:`frame_state`; ``tip_R`` and
        ``encoder_R`` (3, 3): the true and the encoders' tool orientation, robot frame.
        """
        img = self._cls["image"]()
        img.timestamp.FromNanoseconds(t_ns)
        img.frame_id = "camera"
        img.format = fmt
        img.data = image
        self._add(IMAGE_TOPIC, t_ns, img.SerializeToString())
        self._add(
            "/tip/pose", t_ns, self._pose(t_ns, "robot", state["tip_p"], tip_R).SerializeToString()
        )
        self._add(
            "/tip/encoder",
            t_ns,
            self._pose(t_ns, "robot", state["encoder_p"], encoder_R).SerializeToString(),
        )
        self._add(
            "/eye/pose",
            t_ns,
            self._pose(t_ns, "robot", state["offset"], np.eye(3)).SerializeToString(),
        )
        for child, p, R in (("eye", state["offset"], np.eye(3)), ("tool", state["tip_p"], tip_R)):
            tf = self._cls["tf"]()
            tf.timestamp.FromNanoseconds(t_ns)
            tf.parent_frame_id, tf.child_frame_id = "robot", child
            tf.translation.x, tf.translation.y, tf.translation.z = (float(v) for v in p)
            r = tf.rotation
            r.x, r.y, r.z, r.w = _quat(R)
            self._add("/tf", t_ns, tf.SerializeToString())
        self._add(STATE_TOPIC, t_ns, json.dumps(state, default=_jsonable).encode())
        self.n_frames += 1

    def write_event(self, t_ns: int, event: dict[str, Any]) -> None:
        """A /trajectory event (start or end, with the goal)."""
        self._add(TRAJ_TOPIC, t_ns, json.dumps(event, default=_jsonable).encode())

    def close(self, summary: dict[str, str]) -> None:
        """Write the closing metadata ('summary': counts) and the index, then rename."""
        self._w.add_metadata("summary", {k: str(v) for k, v in summary.items()})
        self._w.finish()
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self._fh.close()
        os.replace(self.tmp, self.path)

    def abort(self) -> None:
        """Drop the temporary file (on an error)."""
        try:
            self._fh.close()
        finally:
            if os.path.exists(self.tmp):
                os.remove(self.tmp)


def _jsonable(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return [float(v) for v in o.ravel()]
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o)}")


# --- reading ----------------------------------------------------------------------------


@dataclass
class Recording:
    """What a shard holds, decoded: frames in time order.

    images: list of compressed image bytes; fmt: their format; states: per-frame dicts;
    events: /trajectory events; metadata: name -> dict.
    """

    path: str
    images: list[bytes]
    fmt: list[str]
    states: list[dict[str, Any]]
    events: list[dict[str, Any]]
    metadata: dict[str, dict[str, str]]


def read_metadata(path: str) -> dict[str, dict[str, str]]:
    """The MCAP metadata records of ``path`` (reads only the summary and metadata)."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as fh:
            reader = make_reader(fh)
            return {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    except FileNotFoundError as exc:
        raise DataError(f"{path}: no such recording") from exc
    except Exception as exc:  # mcap raises several types for a damaged file
        raise DataError(
            f"{path}: not a complete MCAP recording ({type(exc).__name__}: {exc})"
        ) from exc


def read_recording(path: str, with_images: bool = True) -> Recording:
    """Decode a shard (CRCs checked). Raises :class:`DataError` naming the file and problem."""
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from mcap.reader import make_reader

    if not os.path.exists(path):
        raise DataError(f"{path}: no such recording")
    images: list[bytes] = []
    fmts: list[str] = []
    states: list[dict[str, Any]] = []
    events: list[dict[str, Any]] = []
    try:
        with open(path, "rb") as fh:
            reader = make_reader(fh, validate_crcs=True)
            summary = reader.get_summary()
            if summary is None:
                raise DataError(f"{path}: the MCAP has no summary section (incomplete write?)")
            topics = {c.topic for c in summary.channels.values()}
            missing = [t for t in REQUIRED_TOPICS if t not in topics]
            if missing:
                raise DataError(
                    f"{path}: missing channel(s) {', '.join(missing)}; a retnav "
                    f"recording needs {', '.join(REQUIRED_TOPICS)}"
                )
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            want = list(REQUIRED_TOPICS) if with_images else [STATE_TOPIC, TRAJ_TOPIC]
            for _schema, channel, message in reader.iter_messages(topics=want, log_time_order=True):
                if channel.topic == IMAGE_TOPIC:
                    img = CompressedImage.FromString(message.data)
                    images.append(img.data)
                    fmts.append(img.format)
                elif channel.topic == STATE_TOPIC:
                    states.append(json.loads(message.data))
                else:
                    events.append(json.loads(message.data))
    except DataError:
        raise
    except Exception as exc:
        raise DataError(
            f"{path}: unreadable or corrupt MCAP ({type(exc).__name__}: {exc})"
        ) from exc
    if with_images and len(images) != len(states):
        raise DataError(
            f"{path}: {len(images)} images but {len(states)} states; the shard is inconsistent"
        )
    return Recording(path, images, fmts, states, events, metadata)


def iter_recordings(folder: str) -> Iterator[str]:
    """Paths of the complete (``.mcap``, not ``.tmp``) recordings under ``folder``, sorted."""
    if not os.path.isdir(folder):
        raise DataError(f"{folder}: no such folder of recordings")
    for root, _dirs, files in sorted(os.walk(folder)):
        for name in sorted(files):
            if name.endswith(".mcap"):
                yield os.path.join(root, name)


def verify_recording(path: str) -> dict[str, Any]:
    """Check a shard end to end (summary, CRCs, channels, frame counts); returns its counts."""
    rec = read_recording(path, with_images=True)
    summ = rec.metadata.get("summary")
    if summ is None:
        raise DataError(f"{path}: no 'summary' metadata; the recording was not closed")
    n_frames = int(summ.get("n_frames", -1))
    if n_frames != len(rec.states):
        raise DataError(f"{path}: summary says {n_frames} frames, found {len(rec.states)}")
    return {"path": path, "n_frames": n_frames, "n_trajectories": int(summ["n_trajectories"])}
