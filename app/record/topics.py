"""What a recording holds, topic by topic, and the conversion of the cell's values into those messages.

Where Foxglove has a schema the message is that protobuf schema under its own name (foxglove.*), so
Foxglove's panels show it as it is: images, calibration, annotations, transforms, joint states, logs.
The cell's own records (exact detections, observations, tracks, valves, targets, cutting records, the
recorder's counts) are JSON with a JSON Schema, which Foxglove reads too (raw messages, plots, tables).
Detections go twice: as annotations to look at, and exactly (every float as written) for replay.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CircleAnnotation_pb2 import CircleAnnotation
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.JointState_pb2 import JointState
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.Point2_pb2 import Point2
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.TextAnnotation_pb2 import TextAnnotation
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp

from app.calibration import CameraInfo, matrix_to_quat

COLOUR = "/camera/color/compressed"
DEPTH = "/camera/depth/raw"
CALIBRATION = "/camera/calibration"
TF = "/tf"
ANNOTATIONS = "/perception/annotations"
DETECTIONS = "/perception/detections"
OBSERVATIONS = "/perception/observations"
TRACKS = "/perception/tracks"
JOINTS_COMMAND = "/arm/joints/command"
JOINTS_ACTUAL = "/arm/joints/actual"
VALVES = "/io/valves"
TARGET = "/cell/target"
CUTTING = "/cell/cutting"
LOG = "/cell/log"
STATS = "/recorder/stats"
TRUTH = "/sim/truth"  # the twin's only: where each cutting truly lies in a frame (a labeller's answer)

CAMERA_FRAME, BASE_FRAME, TOOL_FRAME = "camera", "base", "tool"
JOINT_NAMES = tuple(f"J{i}" for i in range(1, 7))

# JSON topics: schema name and JSON Schema. Non-finite numbers are written as null (JSON has no NaN).
_num = {"type": ["number", "null"]}
_vec = {"type": "array", "items": _num}
JSON_SCHEMAS: dict[str, tuple[str, dict[str, Any]]] = {
    DETECTIONS: ("cuttage.Detections", {"type": "object", "properties": {
        "stamp": _num, "seq": {"type": "integer"},
        "detections": {"type": "array", "items": {"type": "object", "properties": {
            "cls": {"type": "integer"}, "name": {"type": "string"}, "conf": _num, "box": _vec, "grasp": _vec}}}}}),
    OBSERVATIONS: ("cuttage.Observations", {"type": "object", "properties": {
        "stamp": _num, "observations": {"type": "array", "items": {"type": "object"}}}}),
    TRACKS: ("cuttage.Tracks", {"type": "object", "properties": {
        "stamp": _num, "tracks": {"type": "array", "items": {"type": "object"}}}}),
    VALVES: ("cuttage.Valves", {"type": "object", "properties": {
        "gripper_closed": {"type": "boolean"}, "cylinder_extended": {"type": "boolean"},
        "belt_running": {"type": "boolean"}}}),
    TARGET: ("cuttage.Target", {"type": "object", "properties": {
        "stamp": _num, "track": {"type": "integer"}, "cell": {"type": ["integer", "null"]}, "xyz": _vec,
        "yaw": _num, "arrive_s": _num, "stem_length": _num, "leave_s": _num, "q_from": _vec,
        "tracks_stamp": _num, "chosen_s": _num, "bend": {"type": "boolean"}}}),
    CUTTING: ("cuttage.CuttingRecord", {"type": "object", "properties": {
        "track": {"type": "integer"}, "cell": {"type": ["integer", "null"]}, "outcome": {"type": "string"},
        "target_xyz": _vec, "t_start": _num, "t_end": _num}}),
    TRUTH: ("cuttage.TwinTruth", {"type": "object", "properties": {
        "stamp": _num, "seq": {"type": "integer"},
        "cuttings": {"type": "array", "items": {"type": "object", "properties": {
            "ident": {"type": "integer"}, "petiole_px": _vec, "stem_end_px": _vec, "petiole_box": _vec,
            "stem_end_box": _vec, "petiole_visible": _num, "petiole_xyz": _vec, "kind": {"type": "string"}}}}}}),
    STATS: ("cuttage.RecorderStats", {"type": "object", "properties": {
        "frames_written": {"type": "integer"}, "frames_dropped": {"type": "integer"},
        "joints_dropped": {"type": "integer"}}}),
}


def nanoseconds(stamp: float) -> int:
    """The cell's clock (s) as an MCAP log time (ns, never negative)."""
    return max(0, int(round(stamp * 1e9)))


def timestamp(stamp: float) -> Timestamp:
    ns = nanoseconds(stamp)
    return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


def seconds(ts: Timestamp) -> float:
    return (ts.seconds * 1_000_000_000 + ts.nanos) / 1e9


def finite(x: Any) -> Any:
    """JSON-safe: NaN and ±inf become None, numpy scalars and arrays plain Python, recursively."""
    if isinstance(x, dict):
        return {str(k): finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [finite(v) for v in x]
    if isinstance(x, np.ndarray):
        return finite(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    return x


def json_bytes(value: dict[str, Any]) -> bytes:
    # repr-exact floats: json writes the shortest string that reads back as the same double.
    return json.dumps(finite(value), separators=(",", ":"), allow_nan=False).encode()


def colour_image(stamp: float, data: bytes, fmt: str) -> CompressedImage:
    return CompressedImage(timestamp=timestamp(stamp), frame_id=CAMERA_FRAME, data=data, format=fmt)


def depth_image(stamp: float, depth_mm: np.ndarray) -> RawImage:
    h, w = depth_mm.shape
    # 16UC1 little-endian millimetres, the encoding Foxglove and ROS use for registered depth.
    return RawImage(timestamp=timestamp(stamp), frame_id=CAMERA_FRAME, width=w, height=h, encoding="16UC1",
                    step=2 * w, data=np.ascontiguousarray(depth_mm, dtype="<u2").tobytes())


def camera_calibration(stamp: float, cam: CameraInfo) -> CameraCalibration:
    P = np.zeros((3, 4))
    P[:, :3] = cam.K
    return CameraCalibration(timestamp=timestamp(stamp), frame_id=CAMERA_FRAME, width=cam.width,
                             height=cam.height, distortion_model="plumb_bob", D=[float(x) for x in cam.D],
                             K=[float(x) for x in cam.K.ravel()], R=[float(x) for x in np.eye(3).ravel()],
                             P=[float(x) for x in P.ravel()])


def transform(stamp: float, parent: str, child: str, T_parent_child: np.ndarray) -> FrameTransform:
    """T_parent_child: the child frame's pose in the parent (Foxglove's convention for FrameTransform)."""
    t = T_parent_child[:3, 3]
    q = matrix_to_quat(T_parent_child[:3, :3])
    return FrameTransform(timestamp=timestamp(stamp), parent_frame_id=parent, child_frame_id=child,
                          translation=Vector3(x=float(t[0]), y=float(t[1]), z=float(t[2])),
                          rotation=Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))


def joint_states(stamp: float, q: np.ndarray) -> JointStates:
    return JointStates(timestamp=timestamp(stamp),
                       joints=[JointState(name=n, position=float(v)) for n, v in zip(JOINT_NAMES, q, strict=True)])


_CLASS_COLOURS = {0: Color(r=0.1, g=0.9, b=0.2, a=1.0), 1: Color(r=1.0, g=0.5, b=0.1, a=1.0)}


def annotations(stamp: float, detections: list) -> ImageAnnotations:
    ts = timestamp(stamp)
    out = ImageAnnotations()
    for d in detections:
        colour = _CLASS_COLOURS.get(d.cls, Color(r=1.0, g=1.0, b=1.0, a=1.0))
        x1, y1, x2, y2 = (float(v) for v in d.box)
        out.points.append(PointsAnnotation(
            timestamp=ts, type=PointsAnnotation.LINE_LOOP, outline_color=colour, thickness=2.0,
            points=[Point2(x=x1, y=y1), Point2(x=x2, y=y1), Point2(x=x2, y=y2), Point2(x=x1, y=y2)]))
        out.circles.append(CircleAnnotation(timestamp=ts, position=Point2(x=float(d.grasp[0]), y=float(d.grasp[1])),
                                            diameter=8.0, thickness=2.0, outline_color=colour))
        out.texts.append(TextAnnotation(timestamp=ts, position=Point2(x=x1, y=max(y1 - 4.0, 0.0)),
                                        text=f"{d.name} {d.conf:.2f}", font_size=14.0, text_color=colour,
                                        background_color=Color(r=0, g=0, b=0, a=0.6)))
    out.timestamp.CopyFrom(ts)
    return out


def detection_dict(d) -> dict[str, Any]:
    return {"cls": int(d.cls), "name": d.name, "conf": float(d.conf), "box": [float(v) for v in d.box],
            "grasp": [float(v) for v in d.grasp]}


def truth_dict(t) -> dict[str, Any]:
    """A twin's app.sim.render.Truth as /sim/truth writes it."""
    return {"ident": int(t.ident), "petiole_px": list(t.petiole_px), "stem_end_px": list(t.stem_end_px),
            "petiole_box": list(t.petiole_box), "stem_end_box": list(t.stem_end_box),
            "petiole_visible": float(t.petiole_visible), "petiole_xyz": list(t.petiole_xyz), "kind": t.kind}


def _point(p) -> dict[str, Any]:
    return {"xyz": p.xyz, "cov": p.cov.ravel(), "cls": p.cls, "conf": p.conf, "pixel": p.pixel,
            "source": p.source, "depth_valid": p.depth_valid}


def observation_dict(o) -> dict[str, Any]:
    return {"petiole": _point(o.petiole), "yaw": o.yaw, "yaw_sigma": o.yaw_sigma,
            "stem_end": None if o.stem_end is None else _point(o.stem_end), "stamp": o.stamp}


def track_dict(t) -> dict[str, Any]:
    return {"ident": t.ident, "stamp": t.stamp, "xy": t.xy, "velocity": t.velocity, "yaw": t.yaw,
            "yaw_sigma": t.yaw_sigma, "cov": t.cov.ravel(), "hits": t.hits, "misses": t.misses,
            "confirmed": t.confirmed, "z": t.z, "stem_length": t.stem_length}


def log(stamp: float, state: str, detail: str) -> Log:
    fault = state == "fault"
    return Log(timestamp=timestamp(stamp), level=Log.ERROR if fault else Log.INFO, name="cell",
               message=f"{state}: {detail}" if detail else state)
