"""Offline replay: a recording's frames, with its calibration and cell configuration, through the
detector, localiser and tracker again, and the recorded target choices asked again of the cycle's own
choice (with the recorded joints and times); what changed against the recording.

ReplaySource is the FrameSource of a recording. `replay` gives a report that depends only on the file and
the weights (the wall times are kept apart, in `timing`).
"""

from __future__ import annotations

import math
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

from app import calibration, config
from app.calibration import CameraInfo
from app.cell.report import grading_pooled
from app.perception import pipeline
from app.perception.frame import Frame
from app.perception.tracker import Tracker
from app.record import topics
from app.record.reader import Recorded, Recording, RecordingError, counted

IOU_SAME = 0.5  # a replayed and a recorded box of one class overlapping this much are the same object


def _camera(m: Recorded) -> CameraInfo:
    msg = m.proto(CameraCalibration)
    if len(msg.K) != 9 or msg.width <= 0 or msg.height <= 0 or not np.all(np.isfinite(msg.K)) \
            or not np.all(np.isfinite(msg.D)):
        raise m.malformed(ValueError(f"a calibration of {msg.width}x{msg.height} px with {len(msg.K)} K values"))
    return CameraInfo(int(msg.width), int(msg.height), np.array(msg.K, dtype=float).reshape(3, 3),
                      np.array(msg.D, dtype=float), "recorded")


def camera_pose(m: Recorded) -> np.ndarray | None:
    """T_base_camera from a /tf message, or None where it is another frame's transform."""
    tf = m.proto(FrameTransform)
    if (tf.parent_frame_id, tf.child_frame_id) != (topics.BASE_FRAME, topics.CAMERA_FRAME):
        return None
    T = np.eye(4)
    r = tf.rotation
    T[:3, :3] = calibration.quat_to_matrix(np.array([r.x, r.y, r.z, r.w]))
    T[:3, 3] = [tf.translation.x, tf.translation.y, tf.translation.z]
    return T


def _decode_frame(path: Path, colour: Recorded, depth: Recorded) -> Frame:
    c, d = colour.proto(CompressedImage), depth.proto(RawImage)
    bgr = cv2.imdecode(np.frombuffer(c.data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise RecordingError(f"{path}: frame {colour.sequence}: the {c.format or 'colour'} image does not decode")
    if d.encoding != "16UC1" or d.step < 2 * d.width or len(d.data) < d.step * d.height:
        raise RecordingError(f"{path}: frame {depth.sequence}: depth is not a 16UC1 image of its stated size")
    depth_mm = np.frombuffer(d.data, dtype="<u2", count=d.step // 2 * d.height).reshape(d.height, d.step // 2)
    return Frame(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), np.ascontiguousarray(depth_mm[:, : d.width]),
                 colour.stamp, colour.sequence)


class ReplaySource:
    """The frames of a recording in the order they were recorded (colour and depth paired by sequence);
    None at the end of the file or where it was cut. `camera` is the recorded calibration."""

    def __init__(self, path: Path | str) -> None:
        self.recording = Recording.open(path)
        self.camera: CameraInfo | None = None
        head = self.recording.messages([topics.CALIBRATION])
        for m in head:
            self.camera = _camera(m)
            break
        head.close()
        if self.camera is None:
            raise RecordingError(f"{self.recording.path}: no camera calibration ({topics.CALIBRATION})")
        self._it = self.recording.messages([topics.COLOUR, topics.DEPTH])
        self._pending: dict[tuple[str, int], Recorded] = {}

    def read(self, timeout: float = 1.0) -> Frame | None:
        for m in self._it:
            other = topics.DEPTH if m.topic == topics.COLOUR else topics.COLOUR
            mate = self._pending.pop((other, m.sequence), None)
            if mate is None:
                self._pending[(m.topic, m.sequence)] = m
                continue
            colour, depth = (m, mate) if m.topic == topics.COLOUR else (mate, m)
            return _decode_frame(self.recording.path, colour, depth)
        return None

    def close(self) -> None:
        self._it.close()


@dataclass
class _Context:
    cfg: config.CellConfig
    camera: CameraInfo
    T_base_camera: np.ndarray
    detections: dict[int, list[dict]] = field(default_factory=dict)
    targets: list[dict] = field(default_factory=list)
    cuttings: list[dict] = field(default_factory=list)
    frames: int = 0
    stats: dict[str, Any] = field(default_factory=dict)
    belt: list[tuple[float, bool]] = field(default_factory=list)  # the belt's valve as the loop drove it
    # The twin's truth per frame seq, where it recorded it with its kinds: (ident, petiole x, y, kind)
    truths: dict[int, list[tuple[int, float, float, str]]] = field(default_factory=dict)


def _is(value: Any, kind: Any) -> bool:
    """value is of kind: a type (bool is no number), a list [kind, n] of n such values, or a list [kind] of any
    number; a dict kind is a mapping with those keys (a key ending in ? may be absent)."""
    if isinstance(kind, dict):
        return isinstance(value, dict) and all((k.rstrip("?") in value and _is(value[k.rstrip("?")], v))
                                               or (k.endswith("?") and k[:-1] not in value) for k, v in kind.items())
    if isinstance(kind, list):
        return isinstance(value, list) and (len(kind) == 1 or len(value) == kind[1]) \
            and all(_is(v, kind[0]) for v in value)
    if kind is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    return isinstance(value, kind) and not (kind is int and isinstance(value, bool))


_DETECTION = {"cls": int, "box": [float, 4], "grasp": [float, 2]}
_DETECTIONS = {"seq": int, "detections": [_DETECTION]}
_TARGET_CHOSEN = {"q_from": [float, 6], "leave_s": float, "tracks_stamp": float, "stamp": float, "track": int,
                  "xyz": [float, 3]}
_CUTTING = {"track": int, "outcome": str}
_TRUTH = {"seq": int, "cuttings": [{"ident": int, "petiole_xyz?": [float, 3], "kind?": str}]}


def _shaped(m: Recorded, kind: dict, value: Any = None) -> Any:
    """The message's JSON (or value, already read from it) where it has the form the replay reads, else the
    one-line RecordingError."""
    value = m.json() if value is None else value
    if not _is(value, kind):
        raise m.malformed(ValueError(f"expected {', '.join(kind) or 'an object'}"))
    return value


def _context(rec: Recording) -> _Context:
    """Everything but the images: configuration, calibration, what the cell detected and chose."""
    cam, T = None, None
    dets: dict[int, list[dict]] = {}
    targets, cuttings, stats, frames = [], [], {}, 0
    truths: dict[int, list[tuple[int, float, float, str]]] = {}
    belt: list[tuple[float, bool]] = []
    for m in rec.messages():
        if m.topic == topics.COLOUR:
            frames += 1
        elif m.topic == topics.CALIBRATION and cam is None:
            cam = _camera(m)
        elif m.topic == topics.TF and T is None:
            T = camera_pose(m)
        elif m.topic == topics.DETECTIONS:
            d = _shaped(m, _DETECTIONS)
            dets[d["seq"]] = d["detections"]
        elif m.topic == topics.TARGET:
            targets.append(_shaped(m, _TARGET_CHOSEN if "q_from" in (t := _shaped(m, {})) else {}, t))
        elif m.topic == topics.CUTTING:
            cuttings.append(_shaped(m, _CUTTING))
        elif m.topic == topics.TRUTH:
            t = _shaped(m, _TRUTH)
            if all("petiole_xyz" in c and "kind" in c for c in t["cuttings"]):  # recorded with its kinds
                truths[t["seq"]] = [(c["ident"], *c["petiole_xyz"][:2], c["kind"]) for c in t["cuttings"]]
        elif m.topic == topics.STATS:
            stats = _shaped(m, {"frames_dropped?": int})
        elif m.topic == topics.VALVES:
            running = bool(_shaped(m, {"belt_running": bool})["belt_running"])
            if not belt or belt[-1][1] != running:
                belt.append((m.stamp, running))
    if frames == 0:
        seen = ", ".join(sorted({c.topic for c in rec.channels.values()})) or "none"
        raise RecordingError(f"{rec.path}: no camera frames ({topics.COLOUR}) to replay; its topics: {seen}")
    if "cell.toml" not in rec.attachments:
        raise RecordingError(f"{rec.path}: no cell configuration attached (cell.toml)")
    with tempfile.TemporaryDirectory() as tmp:
        files = {}
        for name in ("cell.toml", "camera.yaml", "handeye.yaml"):
            if name in rec.attachments:
                files[name] = Path(tmp) / name
                files[name].write_bytes(rec.attachments[name])
        try:
            cfg = config.load(files["cell.toml"], strict=False)  # made by whatever version recorded it
            # The files the cell read, where attached: bit for bit what it computed with.
            if "camera.yaml" in files:
                cam = calibration.load_camera(files["camera.yaml"])
            if "handeye.yaml" in files:
                T = calibration.load_handeye(files["handeye.yaml"]).T_base_camera
        except (config.ConfigError, calibration.CalibrationError) as e:
            raise RecordingError(f"{rec.path}: recorded {str(e).replace(tmp + '/', '')}") from None
    if cam is None or T is None:
        raise RecordingError(f"{rec.path}: no camera calibration or camera pose recorded")
    return _Context(cfg, cam, T, dets, targets, cuttings, frames, stats, belt, truths)


class _Untaken:
    """The tracker as the cycle saw it when it chose: tracks already targeted are no candidates."""

    def __init__(self, tracker: Tracker, taken: set[int]) -> None:
        self.tracker, self.taken = tracker, taken
        self.belt = tracker.belt

    def tracks(self) -> list:
        return [t for t in self.tracker.tracks() if t.ident not in self.taken]

    def predict(self, ident: int, stamp: float, belt=None):
        return self.tracker.predict(ident, stamp, belt)

    def retire(self, ident: int) -> list[int]:
        return self.tracker.retire(ident)

    def disturb(self, ident: int, at: float) -> None:
        self.tracker.disturb(ident, at)

    def cut_end(self, ident: int, stamp: float) -> np.ndarray | None:
        return self.tracker.cut_end(ident, stamp)


def _iou(a: list[float], b: list[float]) -> float:
    w = min(a[2], b[2]) - max(a[0], b[0])
    h = min(a[3], b[3]) - max(a[1], b[1])
    inter = max(w, 0.0) * max(h, 0.0)
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def compare_detections(recorded: list[dict], replayed: list[dict]) -> tuple[list[dict], list[dict], list[float]]:
    """(gained, lost, grasp shifts in px of the pairs): boxes paired greedily by IoU within a class."""
    pairs = sorted(((_iou(a["box"], b["box"]), i, j) for i, a in enumerate(recorded) for j, b in enumerate(replayed)
                    if a["cls"] == b["cls"]), reverse=True)
    used_r, used_n, shifts = set(), set(), []
    for iou, i, j in pairs:
        if iou < IOU_SAME or i in used_r or j in used_n:
            continue
        used_r.add(i)
        used_n.add(j)
        a, b = recorded[i]["grasp"], replayed[j]["grasp"]
        shifts.append(math.hypot(a[0] - b[0], a[1] - b[1]))
    gained = [d for j, d in enumerate(replayed) if j not in used_n]
    lost = [d for i, d in enumerate(recorded) if i not in used_r]
    return gained, lost, shifts


def replay(path: Path | str, detector, weights_sha: str, fast: bool = True, progress: bool = False,
           grading=None) -> dict:
    """Replay a recording through `detector` (weights with SHA-256 `weights_sha`); its tracks are graded by
    `grading` (an app.cell.grading.GradingConfig; default the recorded configuration's). The report's keys
    other than `timing` depend only on the file, the weights and the grading."""
    from app.cell.assembly import make_cycle
    from app.cell.grading import Grader
    from app.kinematics.model import ArmModel

    rec = Recording.open(path)
    ctx = _context(rec)
    cfg = ctx.cfg
    # The perception chain as the cell builds it, from the recorded configuration and calibration.
    pipe = pipeline.Pipeline(detector, pipeline.localizer(cfg, ctx.camera, ctx.T_base_camera, detector))
    tracker = pipeline.tracker(cfg)
    taken: set[int] = set()
    # The choice needs neither an arm nor a tray book: tracks, joints and times only; the cell's geometry
    # (the camera's mount where the recorded calibration puts it) refuses what the live cell refused.
    cycle = make_cycle(cfg, ArmModel.from_config(cfg), None, _Untaken(tracker, taken), None, ctx.T_base_camera)
    if grading is not None:
        cycle.grader = cycle.targets.grader = Grader(grading, cycle.gripper, cycle.cc.max_length_sigma)
    pending = [t for t in ctx.targets if "q_from" in t and "leave_s" in t and "tracks_stamp" in t]
    target_rows: list[dict] = []
    belt_events = list(ctx.belt)

    def belt_until(stamp: float) -> None:
        """The belt's valve switches up to stamp, into the tracker's timeline, as the cell told it."""
        while belt_events and belt_events[0][0] <= stamp + 1e-9:
            tracker.belt.command(*belt_events.pop(0))

    def choose_due(stamp: float, inclusive: bool) -> None:
        while pending and (pending[0]["tracks_stamp"] < stamp - 1e-9
                           or (inclusive and pending[0]["tracks_stamp"] <= stamp + 1e-9)):
            t = pending.pop(0)
            chosen = t.get("chosen_s", t["leave_s"])  # recordings before the belt was run: when it left
            chosen = chosen if isinstance(chosen, (int, float)) and math.isfinite(chosen) else t["leave_s"]
            belt_until(chosen)
            # The cell made its belt's timeline final while the tool rode the belt (app.cell.targets, ride).
            tracker.belt.fixed = max((r["ride_until_s"] for r in ctx.targets if r.get("stamp", math.inf) <= chosen
                                      and isinstance(r.get("ride_until_s"), (int, float))), default=-math.inf)
            got = cycle.choose(chosen, np.array(t["q_from"], dtype=float), t["leave_s"], t.get("bend") is True)
            row = {"stamp": t["stamp"], "cell": t.get("cell"), "recorded_track": t["track"],
                   "recorded_xyz": t["xyz"], "replayed_track": None, "replayed_xyz": None, "error_m": None}
            if got is not None:
                xyz = [float(v) for v in got.xyz]
                taken.add(got.track.ident)
                row.update(replayed_track=got.track.ident, replayed_xyz=xyz,
                           error_m=float(np.linalg.norm(np.array(xyz) - np.array(t["xyz"]))))
            target_rows.append(row)

    # The cell retired each track whose cutting it gripped, and made one whose grasp missed a target again
    # (while it had retries left); the replay does the same before the first frame the cell had not yet seen
    # when the jaws closed (older recordings: the first taken after the grasp).
    grasps = []
    for c in sorted((c for c in ctx.cuttings if isinstance(c.get("t_grasp"), (int, float))
                     and math.isfinite(c["t_grasp"])), key=lambda c: c["t_grasp"]):
        seen = c.get("tracks_stamp")
        before = seen + 1e-9 if isinstance(seen, (int, float)) and math.isfinite(seen) else c["t_grasp"] - 1e-9
        if c.get("outcome") != "missed":
            grasps.append((before, c["track"], "retire"))
        elif c.get("retry"):  # as the cell decided (recordings before retries have no such key)
            meet = c.get("t_meet")  # recordings before it: the jaws met the stem sense_s before the cell knew
            meet = meet if isinstance(meet, (int, float)) and math.isfinite(meet) else c["t_grasp"] - cycle.cc.sense_s
            grasps.append((before, c["track"], ("disturb", meet)))
    src = ReplaySource(path)
    lengths: dict[int, float] = {}
    truth = _TruthMap()
    frames = compared = identical = n_rec = n_new = 0
    gained_all = lost_all = 0
    shifts_all: list[float] = []
    differing: list[dict] = []
    det_ms, chain_ms = [], []
    t_wall0, stamp0 = time.monotonic(), None
    try:
        while (frame := src.read()) is not None:
            frames += 1
            if not fast:  # at the recorded pace
                stamp0 = frame.stamp if stamp0 is None else stamp0
                time.sleep(max(0.0, (frame.stamp - stamp0) - (time.monotonic() - t_wall0)))
            choose_due(frame.stamp, inclusive=False)
            got = pipe.process(frame)
            dets = got.detections
            t1 = time.perf_counter()
            while grasps and grasps[0][0] < frame.stamp:
                _, ident, what = grasps.pop(0)
                if what == "retire":
                    tracker.retire(ident)
                else:
                    tracker.disturb(ident, what[1])
                    taken.discard(ident)
            belt_until(frame.stamp)
            tracks = tracker.update(got.observations, frame.stamp)
            for t in tracks:  # as the cell judges every track it might choose
                if t.ident not in taken:
                    cycle.grader.judge(t, tracks)
                    if t.stem_length_sigma <= cycle.grader.max_length_sigma:
                        lengths.setdefault(t.ident, float(t.stem_length))  # the length first judged
            truth.see(ctx.truths.get(frame.seq), tracks)
            t2 = time.perf_counter()
            det_ms.append(got.detect_s * 1e3)
            chain_ms.append((got.chain_s - got.detect_s + t2 - t1) * 1e3)
            choose_due(frame.stamp, inclusive=True)
            new = [topics.detection_dict(d) for d in dets]
            old = ctx.detections.get(frame.seq)
            if old is not None:
                compared += 1
                n_rec, n_new = n_rec + len(old), n_new + len(new)
                if old == new:
                    identical += 1
                else:
                    gained, lost, shifts = compare_detections(old, new)
                    gained_all, lost_all = gained_all + len(gained), lost_all + len(lost)
                    shifts_all += shifts
                    differing.append({"seq": frame.seq, "stamp": frame.stamp, "recorded": len(old),
                                      "replayed": len(new), "gained": gained, "lost": lost})
            if progress:
                sys.stderr.write(f"\rreplay: frame {frames}/{ctx.frames}")
        choose_due(math.inf, inclusive=True)
    finally:
        src.close()
        if progress:
            sys.stderr.write("\n")
    errors = [r["error_m"] for r in target_rows if r["error_m"] is not None]
    # Each attempt's own target: a cutting gone for again has one per attempt.
    by_start = {(r["recorded_track"], r["stamp"]): r for r in target_rows}
    missed = [{"track": c["track"], "cell": c.get("cell"), "outcome": c["outcome"],
               "replayed_target_error_m": by_start.get((c["track"], c.get("t_start")), {}).get("error_m")}
              for c in ctx.cuttings if c.get("outcome") not in ("planted", "rejected")]
    recorded_verdicts = {int(c["track"]): str(c.get("reason", "")) for c in ctx.cuttings
                         if c.get("outcome") == "rejected"}
    replayed_verdicts = dict(cycle.grader.verdict)  # (the ones for good: waiting ones are settled as tracks leave)

    def q(v: list[float], p: float) -> float | None:
        return float(np.percentile(v, p)) if v else None

    return {
        "file": str(rec.path),
        "weights": {"recorded": rec.metadata.get("detector", {}).get("sha256", ""), "replayed": weights_sha},
        "colour_format": rec.metadata.get("recording", {}).get("colour_format", ""),
        "frames": {"recorded": ctx.frames, "replayed": frames, "compared": compared, "identical": identical,
                   "without_recorded_detections": frames - compared,
                   "dropped_by_recorder": int(ctx.stats.get("frames_dropped", 0))},
        "detections": {"recorded": n_rec, "replayed": n_new, "gained": gained_all, "lost": lost_all,
                       "max_grasp_shift_px": max(shifts_all, default=0.0)},
        "differing_frames": differing,
        "targets": {"recorded": len(ctx.targets), "compared": len(target_rows),
                    "same_track": sum(r["recorded_track"] == r["replayed_track"] for r in target_rows),
                    "max_error_m": max(errors, default=None), "list": target_rows},
        # The recorded verdicts against the replay's (by track: the same frames make the same tracks).
        "grading": {"recorded": len(recorded_verdicts), "replayed": len(replayed_verdicts),
                    "same": sum(replayed_verdicts.get(k) == v for k, v in recorded_verdicts.items()),
                    "differing": [{"track": k, "recorded": recorded_verdicts.get(k),
                                   "replayed": replayed_verdicts.get(k), "length_m": lengths.get(k)}
                                  for k in sorted(set(recorded_verdicts) | set(replayed_verdicts))
                                  if recorded_verdicts.get(k) != replayed_verdicts.get(k)],
                    "verdicts": {str(k): v for k, v in sorted(replayed_verdicts.items())},
                    # per track, the petiole → cut end length it was first judged by (m)
                    "lengths_m": {str(k): v for k, v in sorted(lengths.items())},
                    # against the twin's truth, where it recorded it: the recorded verdicts' figures and the replay's
                    "truth": None if not truth.kind else {
                        "recorded": grading_pooled(truth.confusion(recorded_verdicts)),
                        "replayed": grading_pooled(truth.confusion(replayed_verdicts))}},
        "cuttings": {"recorded": sum(c.get("outcome") != "rejected" for c in ctx.cuttings),
                     "planted": sum(c.get("outcome") == "planted" for c in ctx.cuttings), "not_planted": missed},
        "timing": {"detector_ms_median": q(det_ms, 50), "detector_ms_p95": q(det_ms, 95),
                   "localize_track_ms_median": q(chain_ms, 50)},
    }


class _TruthMap:
    """The replay's tracks to the twin's cuttings: each track is the cutting whose true petiole lay nearest it
    (within MATCH) in most of its frames; a cutting's verdict is that of its track seen most."""

    MATCH = 0.015  # m

    def __init__(self) -> None:
        self.kind: dict[int, str] = {}  # true ident → fit or its unfit kind
        self.votes: dict[int, Counter] = {}  # track → true ident → frames

    def see(self, truths: list[tuple[int, float, float, str]] | None, tracks: list) -> None:
        if not truths:
            return
        xy = np.array([(x, y) for _, x, y, _ in truths])
        for ident, _, _, kind in truths:
            self.kind[ident] = kind
        for t in tracks:
            d = np.linalg.norm(xy - t.xy, axis=1)
            k = int(np.argmin(d))
            if d[k] <= self.MATCH:
                self.votes.setdefault(t.ident, Counter())[truths[k][0]] += 1

    def confusion(self, verdicts: dict[int, str]) -> dict[str, dict[str, int]]:
        """Per true kind, the cuttings tracked: rejected for a reason, or not rejected ("accepted")."""
        best: dict[int, tuple[int, int]] = {}  # true ident → (frames, track)
        for track, votes in self.votes.items():
            ident, n = votes.most_common(1)[0]
            if n > best.get(ident, (0, 0))[0]:
                best[ident] = (n, track)
        out: dict[str, dict[str, int]] = {}
        for ident, (_, track) in sorted(best.items()):
            row = out.setdefault(self.kind.get(ident, "fit"), {})
            fate = verdicts.get(track) or "accepted"
            row[fate] = row.get(fate, 0) + 1
        return out


def format_report(r: dict) -> str:
    f, d, t, tm = r["frames"], r["detections"], r["targets"], r["timing"]
    same = r["weights"]["recorded"] == r["weights"]["replayed"]
    lines = [f"replayed {counted(f['replayed'], 'frame')} of {r['file']} with "
             + ("the recorded weights" if same else "other weights than recorded")
             + f" (colour recorded as {r['colour_format'] or 'unknown'})"]
    if r["colour_format"] == "jpeg":
        lines.append("  colour was recorded as JPEG (lossy): the detector now sees other pixels than it did")
    lines.append(f"detections: {f['identical']}/{counted(f['compared'], 'frame')} identical; {d['gained']} gained, "
                 f"{d['lost']} lost ({d['recorded']} recorded, {d['replayed']} now); largest grasp shift "
                 f"{d['max_grasp_shift_px']:.2f} px")
    if f["without_recorded_detections"]:
        lines.append(f"  {counted(f['without_recorded_detections'], 'frame')} had no recorded detections "
                     "(not yet processed when the recording ended)")
    if f["dropped_by_recorder"]:
        lines.append(f"  {counted(f['dropped_by_recorder'], 'frame')} dropped by the recorder: the tracker saw more "
                     "than this replay")
    if t["compared"]:
        err = "n/a" if t["max_error_m"] is None else f"{1000 * t['max_error_m']:.6f} mm"
        lines.append(f"targets: {t['same_track']}/{t['compared']} the same track, largest position difference {err}")
    else:
        lines.append(f"targets: {t['recorded']} recorded, none with what a replay needs to choose again")
    c = r["cuttings"]
    lines.append(f"cuttings: {c['planted']}/{c['recorded']} planted")
    for m in c["not_planted"]:
        e = m["replayed_target_error_m"]
        lines.append(f"  track {m['track']} ({m['outcome']}): the replayed target is "
                     + ("not chosen" if e is None else f"{1000 * e:.3f} mm from the recorded one"))
    g = r["grading"]
    if g["recorded"] or g["replayed"]:
        lines.append(f"graded out: {g['recorded']} recorded, {g['replayed']} now, {g['same']} the same track for the "
                     "same reason")
        for m in g["differing"]:
            length = "" if m.get("length_m") is None else f" (measured {1000 * m['length_m']:.1f} mm)"
            lines.append(f"  track {m['track']}{length}: recorded {m['recorded'] or 'stuck or refused'}, now "
                         f"{m['replayed'] or 'in spec'}")
    if g.get("truth"):
        def pr(x: dict) -> str:
            return ", ".join(f"{k} {'n/a' if x[k] is None else format(x[k], '.2f')}" for k in ("precision", "recall"))

        was, now = g["truth"]["recorded"], g["truth"]["replayed"]
        lines.append(f"against the twin's truth: recorded {pr(was)}; now {pr(now)}")
    if tm["detector_ms_median"] is not None:
        lines.append(f"per frame: detector {tm['detector_ms_median']:.1f} ms median ({tm['detector_ms_p95']:.1f} "
                     f"p95), localiser + tracker {tm['localize_track_ms_median']:.2f} ms")
    return "\n".join(lines)
