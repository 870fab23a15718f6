"""`python -m app record export`: the frames of recordings that teach the detector most, as a data set a person
corrects rather than draws.

A file is read three times, front to back (never whole into memory): its events (detections, tracks,
targets, cuttings, the twin's truth), then (for the selections by event) the chosen frames' thumbnails to
drop the near-identical ones, then the frames kept, written as they were recorded (the PNG or JPEG bytes,
not re-encoded).

The selections:
- all, every:N — every frame, every N-th;
- uncertain — a detection with a confidence in CONF_BAND; a confirmed track in view that the detector
  missed in a frame; a track that died before it was confirmed (its first frame); the last AROUND_S of a
  cutting the cell refused: graded out, or left on the belt untaken;
- missed — AROUND_S before and MISS_AFTER_S after each grasp that closed on nothing, and the frames that
  measured each cutting the cell could not judge in depth (its length too uncertain: operator.depth_qualified).

The output: DIR/images/{train,val}, DIR/labels/{train,val} (every 5th frame to val), DIR/data.yaml with the
detector's class names in its order, DIR/sources.csv (each image's file, time, sequence, why it was chosen,
the tracks and cuttings it shows) and DIR/cvat.zip in CVAT's "YOLO 1.1" format, images included, for
CVAT's import. `import-labels` (app.record.labels) brings the corrected labels back.
"""

from __future__ import annotations

import bisect
import csv
import io
import math
import os
import sys
import tempfile
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

from app.calibration import CameraInfo
from app.errors import CellError
from app.record import topics
from app.record.reader import Recording, RecordingError, counted

CONF_BAND = (0.25, 0.6)  # a detection this confident is a guess worth a look
AROUND_S = 1.0  # s of frames before an event (a verdict, a grasp, a choice) that show what it was based on
MISS_AFTER_S = 0.4  # s of frames after a grasp that closed on nothing: where the cutting lay then
THUMB = (160, 128)  # w, h of the thumbnails that find near-identical frames
CHANGED = 25.0  # grey levels: a thumbnail pixel that differs this much, once aligned, shows something else
SAME_SHARE = 0.001  # a frame with fewer such pixels than this share than the last one kept shows nothing new
MAX_SHIFT = 0.1  # of the thumbnail's width or height: past it, what came into view unseen makes another scene
KEEP = ("track missed", "track never confirmed")  # a frame the tracker disagreed on is never a duplicate
VAL_EVERY = 5  # every 5th frame kept goes to val (8 : 2 as the synthetic set)
LABELS = ("detector", "truth")


class ExportError(CellError, ValueError):
    """Bad input to an export or an import of labels: one line that says what and what to do."""


@dataclass(frozen=True)
class Selection:
    kind: str  # all, every, uncertain, missed
    every: int = 1

    @classmethod
    def parse(cls, text: str) -> Selection:
        if text in ("all", "uncertain", "missed"):
            return cls(text)
        if text.startswith("every:"):
            try:
                n = int(text[6:])
            except ValueError:
                n = 0
            if n >= 1:
                return cls("every", n)
        raise ExportError(f"--select {text!r}: all, uncertain, missed or every:N (N ≥ 1)")


@dataclass
class Chosen:
    """A frame chosen, and why."""

    seq: int
    stamp: float
    reasons: set[str] = field(default_factory=set)
    tracks: set[int] = field(default_factory=set)
    outcome: str = ""  # of the cutting it shows, where it was chosen for one

    def add(self, reason: str, track: int | None = None, outcome: str = "") -> None:
        self.reasons.add(reason)
        if track is not None:
            self.tracks.add(int(track))
        if outcome and not self.outcome:
            self.outcome = outcome


@dataclass
class Events:
    """What pass 1 reads of one file."""

    path: Path
    camera: CameraInfo | None = None
    T_base_camera: np.ndarray | None = None
    frames: list[tuple[float, int]] = field(default_factory=list)  # (stamp, seq) in file order
    detections: dict[int, list[dict]] = field(default_factory=dict)
    truth: dict[int, list[dict]] = field(default_factory=dict)
    tracks: list[tuple[float, list[dict]]] = field(default_factory=list)
    targets: list[dict] = field(default_factory=list)
    cuttings: list[dict] = field(default_factory=list)
    cfg: Any = None  # the recorded cell configuration, where attached
    _stamps: list[float] = field(default_factory=list, repr=False)

    def near(self, t0: float, t1: float) -> list[tuple[float, int]]:
        """Frames with t0 ≤ stamp ≤ t1."""
        if len(self._stamps) != len(self.frames):
            self.frames.sort()
            self._stamps = [f[0] for f in self.frames]
        return self.frames[bisect.bisect_left(self._stamps, t0): bisect.bisect_right(self._stamps, t1)]

    def at(self, stamp: float) -> tuple[float, int] | None:
        """The frame of the tracks or detections at `stamp` (the frame's own stamp)."""
        got = self.near(stamp - 1e-6, stamp + 1e-6)
        return got[0] if got else None


def read_events(path: Path, want_truth: bool = False) -> Events:
    from app.record.replay import _camera, _shaped, camera_pose

    rec = Recording.open(path)
    ev = Events(Path(path))
    names = [topics.CALIBRATION, topics.TF, topics.COLOUR, topics.DETECTIONS, topics.TRACKS, topics.TARGET,
             topics.CUTTING, topics.TRUTH]
    for m in rec.messages(names):
        if m.topic == topics.COLOUR:
            ev.frames.append((m.stamp, m.sequence))
        elif m.topic == topics.CALIBRATION and ev.camera is None:
            ev.camera = _camera(m)
        elif m.topic == topics.TF and ev.T_base_camera is None:
            ev.T_base_camera = camera_pose(m)
        elif m.topic == topics.DETECTIONS:
            d = _shaped(m, {"seq": int, "detections": [{"cls": int, "conf": float, "box": [float, 4]}]})
            ev.detections[d["seq"]] = d["detections"]
        elif m.topic == topics.TRACKS:
            d = _shaped(m, {"stamp": float, "tracks": [{"ident": int, "xy": [float, 2], "misses": int,
                                                         "confirmed": bool}]})
            ev.tracks.append((d["stamp"], d["tracks"]))
        elif m.topic == topics.TARGET:
            ev.targets.append(_shaped(m, {"track": int}))
        elif m.topic == topics.CUTTING:
            ev.cuttings.append({**_shaped(m, {"track": int, "outcome": str}), "_stamp": m.stamp})
        elif m.topic == topics.TRUTH:
            d = _shaped(m, {"seq": int, "cuttings": [{"petiole_box": [float, 4], "stem_end_box": [float, 4]}]})
            ev.truth[d["seq"]] = d["cuttings"]
    if rec.stopped:
        print(f"{path}: {rec.stopped}; exporting what came before", file=sys.stderr)
    if not ev.frames:
        raise RecordingError(f"{path}: no camera frames ({topics.COLOUR}) to export")
    if want_truth and not ev.truth:
        raise ExportError(f"{path}: no twin's truth ({topics.TRUTH}); --labels truth is for recordings of the "
                          "simulated cell, --labels detector for the line's")
    ev.cfg = _recorded_config(rec)
    return ev


def _recorded_config(rec: Recording):
    from app import config

    data = rec.attachments.get("cell.toml")
    if data is None:
        return None
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "cell.toml"
        p.write_bytes(data)
        try:
            return config.load(p, strict=False)
        except config.ConfigError:
            return None  # without it the depth rule is not applied; everything else needs no configuration


def _in_view(ev: Events, xy: Sequence[float], z: float) -> bool:
    if ev.camera is None or ev.T_base_camera is None:
        return True
    p = np.linalg.inv(ev.T_base_camera) @ np.array([xy[0], xy[1], z, 1.0])
    if p[2] <= 0:
        return False
    u, v = (ev.camera.K @ p[:3])[:2] / p[2]
    m = 0.05 * ev.camera.width  # a cutting at the very edge is leaving, not missed
    return m <= u <= ev.camera.width - m and m <= v <= ev.camera.height - m


def choose(ev: Events, sel: Selection) -> dict[int, Chosen]:
    """The frames of one file that `sel` asks for, by sequence."""
    out: dict[int, Chosen] = {}

    def pick(frame: tuple[float, int] | None, reason: str, track: int | None = None, outcome: str = "") -> None:
        if frame is not None:
            out.setdefault(frame[1], Chosen(frame[1], frame[0])).add(reason, track, outcome)

    if sel.kind == "all":
        for f in ev.frames:
            pick(f, "all")
    elif sel.kind == "every":
        for f in ev.frames[:: sel.every]:
            pick(f, f"every {sel.every}")
    elif sel.kind == "uncertain":
        lo, hi = CONF_BAND
        by_seq = {s: (t, s) for t, s in ev.frames}
        for seq, dets in ev.detections.items():
            if any(lo <= d["conf"] < hi for d in dets):
                pick(by_seq.get(seq), "unsure detection")
        z = ev.cfg.belt.height if ev.cfg is not None else 0.0
        misses: dict[int, int] = {}
        born: dict[int, float] = {}
        confirmed: set[int] = set()
        last: dict[int, tuple[float, dict]] = {}
        for stamp, tracks in ev.tracks:
            for t in tracks:
                i = t["ident"]
                born.setdefault(i, stamp)
                if t["confirmed"]:
                    confirmed.add(i)
                    if t["misses"] == 1 and misses.get(i, 0) == 0 and _in_view(ev, t["xy"], z):
                        pick(ev.at(stamp), "track missed", i)
                misses[i] = t["misses"]
                last[i] = (stamp, t)
        for i, t0 in born.items():
            if i not in confirmed:
                pick(ev.at(t0), "track never confirmed", i)
        targeted = {t["track"] for t in ev.targets}
        for c in ev.cuttings:
            if c["outcome"] == "rejected":
                for f in ev.near(c["_stamp"] - AROUND_S, c["_stamp"]):
                    pick(f, f"graded out: {c.get('reason', '')}".rstrip(": "), c["track"], "rejected")
        pick_end = ev.cfg.belt.pick_x[1] if ev.cfg is not None else math.inf
        rejected = {c["track"] for c in ev.cuttings if c["outcome"] == "rejected"}
        for i, (stamp, t) in last.items():
            if i in confirmed and i not in targeted and i not in rejected and t["xy"][0] >= pick_end:
                for f in ev.near(stamp - AROUND_S, stamp):
                    pick(f, "left untaken", i, "refused")
    elif sel.kind == "missed":
        from app.service.operator import depth_qualified

        for c in ev.cuttings:
            t_grasp = c.get("t_grasp")
            if c["outcome"] == "missed":
                t = t_grasp if isinstance(t_grasp, (int, float)) else c["_stamp"]
                for f in ev.near(t - AROUND_S, t + MISS_AFTER_S):
                    pick(f, "grasp closed on nothing", c["track"], "missed")
            elif (c["outcome"] == "planted" and ev.cfg is not None
                  and not depth_qualified(c.get("stem_length_sigma"), ev.cfg)):
                t0 = c.get("t_start") if isinstance(c.get("t_start"), (int, float)) else c["_stamp"]
                for f in ev.near(t0 - AROUND_S, t0):
                    pick(f, "length too uncertain for the depth", c["track"], "out of depth")
    return out


def _thumb(data: bytes) -> np.ndarray | None:
    grey = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    if grey is None:
        return None
    return cv2.resize(grey, THUMB, interpolation=cv2.INTER_AREA).astype(np.float32)


def same_scene(a: np.ndarray, b: np.ndarray) -> bool:
    """b shows what a showed, perhaps moved on the belt: aligned to a fraction of a pixel by phase correlation,
    fewer than SAME_SHARE of the overlap's pixels differ by CHANGED or more. (A mean over the image would not do:
    a few cuttings on a plain belt are a small share of it.)"""
    win = cv2.createHanningWindow(THUMB, cv2.CV_32F)
    (dx, dy), _ = cv2.phaseCorrelate(a, b, win)
    w, h = THUMB
    if abs(dx) > MAX_SHIFT * w or abs(dy) > MAX_SHIFT * h:
        return False
    moved = cv2.warpAffine(a, np.float32([[1, 0, dx], [0, 1, dy]]), THUMB, flags=cv2.INTER_LINEAR)
    mx, my = int(abs(dx)) + 2, int(abs(dy)) + 2  # the border the shift left without pixels of a
    diff = np.abs(moved - b)[my: h - my, mx: w - mx]
    return bool(diff.size) and float((diff >= CHANGED).mean()) < SAME_SHARE


def _colour(path: Path, wanted: set[int]):
    """(seq, CompressedImage) of the wanted frames, in file order."""
    for m in Recording.open(path).messages([topics.COLOUR]):
        if m.sequence in wanted:
            yield m.sequence, m.proto(CompressedImage)


def distinct(path: Path, chosen: dict[int, Chosen], progress: Callable[[str], None] | None = None) -> list[int]:
    """The chosen frames, near-identical ones dropped (each compared with the last one kept, which takes on their
    reasons and tracks), in file order. Frames the tracker disagreed on (KEEP) are always kept."""
    kept: list[int] = []
    last: np.ndarray | None = None
    for n, (seq, img) in enumerate(_colour(path, set(chosen)), 1):
        th = _thumb(img.data)
        if th is None:
            raise RecordingError(f"{path}: frame {seq}: the {img.format or 'colour'} image does not decode")
        c = chosen[seq]
        if last is None or any(r in KEEP for r in c.reasons) or not same_scene(last, th):
            kept.append(seq)
            last = th
        else:
            into = chosen[kept[-1]]
            for r in c.reasons:
                into.add(r)
            into.tracks |= c.tracks
            into.outcome = into.outcome or c.outcome
        if progress and n % 20 == 0:
            progress(f"{path.name}: {n}/{len(chosen)} chosen frames compared, {len(kept)} distinct")
    return kept


def thin(frames: list[tuple[Path, int]], chosen: dict[tuple[Path, int], Chosen], most: int) -> list[tuple[Path, int]]:
    """At most `most` frames, evenly over the run: the frames of refusals and misses first, then the others."""
    if len(frames) <= most:
        return frames
    first = [f for f in frames if chosen[f].outcome]
    rest = [f for f in frames if not chosen[f].outcome]

    def even(xs: list, k: int) -> list:
        if k <= 0 or not xs:
            return []
        if k >= len(xs):
            return xs
        return [xs[int(i)] for i in np.linspace(0, len(xs) - 1, k).round()]

    keep = set(even(first, most))
    keep.update(even(rest, most - len(keep)))
    return [f for f in frames if f in keep]


def yolo_lines(boxes: list[tuple[int, Sequence[float]]], width: int, height: int) -> list[str]:
    """'class cx cy w h' normalised, each box clipped to the image; a box left under 2 px or under 40 % of
    itself by the clipping is no label (a cutting leaving the view)."""
    lines = []
    for cls, (x1, y1, x2, y2) in boxes:
        area = max(x2 - x1, 0.0) * max(y2 - y1, 0.0)
        cx1, cy1, cx2, cy2 = max(x1, 0.0), max(y1, 0.0), min(x2, float(width)), min(y2, float(height))
        if cx2 - cx1 < 2 or cy2 - cy1 < 2 or (cx2 - cx1) * (cy2 - cy1) < 0.4 * area:
            continue
        lines.append(f"{cls} {(cx1 + cx2) / 2 / width:.6f} {(cy1 + cy2) / 2 / height:.6f} "
                     f"{(cx2 - cx1) / width:.6f} {(cy2 - cy1) / height:.6f}")
    return lines


def _suffix(fmt: str) -> str:
    return ".jpg" if fmt.lower() in ("jpeg", "jpg") else ".png"


def _csv_text(rows: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=["image", "split", "recording", "time_s", "seq", "reasons", "tracks",
                                        "outcome"], lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


def cvat_zip(root: Path, names: list[str], out: Path) -> None:
    """root's YOLO layout as CVAT's "YOLO 1.1" archive, images beside their labels."""
    subsets = {"train": "train", "val": "valid"}
    with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as z:
        z.writestr("obj.names", "".join(f"{n}\n" for n in names))
        data = f"classes = {len(names)}\nnames = obj.names\n"
        for split, sub in subsets.items():
            images = sorted((root / "images" / split).iterdir()) if (root / "images" / split).is_dir() else []
            if not images:
                continue
            data += f"{sub} = {sub}.txt\n"
            z.writestr(f"{sub}.txt", "".join(f"obj_{sub}_data/{p.name}\n" for p in images))
            for p in images:
                z.write(p, f"obj_{sub}_data/{p.name}")
                z.write(root / "labels" / split / f"{p.stem}.txt", f"obj_{sub}_data/{p.stem}.txt")
        z.writestr("obj.data", data)


def check_out(out: Path, what: str) -> None:
    from app.files import OutputError, check_new_folder

    try:
        check_new_folder(out, what)
    except OutputError as e:
        raise ExportError(str(e)) from None


def finish(tmp: Path, out: Path) -> None:
    """The finished folder in place at once: an interrupted export leaves no half data set under out's name."""
    if out.exists():
        out.rmdir()  # empty: checked before anything was written
    os.replace(tmp, out)


def export(files: Sequence[str], out: Path, sel: Selection, labels: str = "detector", detector: Any = None,
           names: Sequence[str] = ("petiole", "stem_end"), most: int | None = None,
           progress: Callable[[str], None] | None = None) -> dict:
    """Write the data set; returns its summary (also what the command prints). detector: an
    app.perception.detector.Detector whose boxes are the starting labels, else the recorded ones."""
    if labels not in LABELS:
        raise ExportError(f"--labels {labels!r}: detector or truth")
    if most is not None and most < 1:
        raise ExportError(f"--max {most}: at least 1")
    check_out(out, "--out")
    say = progress or (lambda _: None)
    paths = [Path(f) for f in files]
    stems = [p.stem for p in paths]
    if len(set(stems)) != len(stems):
        raise ExportError("two recordings of the same name: their frames would take the same image names; "
                          "rename one")
    events: dict[Path, Events] = {}
    chosen: dict[tuple[Path, int], Chosen] = {}
    frames: list[tuple[Path, int]] = []
    for p in paths:
        ev = events[p] = read_events(p, want_truth=labels == "truth")
        got = choose(ev, sel)
        # A frame the detector never saw, or the twin's truth does not cover (the last before a stop), has no labels
        # to start from: an empty label file would teach "no cutting here".
        known = ev.truth if labels == "truth" else ev.detections if detector is None else None
        if known is not None:
            unseen = [s for s in got if s not in known]
            for s in unseen:
                del got[s]
            if unseen:
                say(f"{p.name}: {counted(len(unseen), 'frame')} without recorded "
                    f"{'truth' if labels == 'truth' else 'detections'} left out (the last before a stop)")
        say(f"{p.name}: {counted(len(ev.frames), 'frame')}, {len(got)} chosen ({sel.kind})")
        if sel.kind in ("all", "every"):  # the frames asked for, as they are
            kept = sorted(got, key=lambda s: got[s].stamp)
        else:  # an event's frames are much alike: the same cuttings a frame later
            kept = distinct(p, got, say) if got else []
            say(f"{p.name}: {len(kept)} distinct")
        for s in kept:
            chosen[(p, s)] = got[s]
            frames.append((p, s))
    if most is not None:
        frames = thin(frames, chosen, most)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        for split in ("train", "val"):
            (tmp / "images" / split).mkdir(parents=True)
            (tmp / "labels" / split).mkdir(parents=True)
        rows, counts = [], {"train": 0, "val": 0}
        total = len(frames)
        val = set(range(VAL_EVERY - 1, total, VAL_EVERY)) or ({total - 1} if total >= 2 else set())
        n = 0
        for p in paths:
            wanted = {s for q, s in frames if q == p}
            ev = events[p]
            for seq, img in _colour(p, wanted):
                split = "val" if n in val else "train"
                n += 1
                name = f"{p.stem}-{seq:06d}"
                bgr = cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_COLOR)
                if bgr is None:  # written as recorded, so it must decode as it is
                    raise RecordingError(f"{p}: frame {seq}: the {img.format or 'colour'} image does not decode")
                h, w = bgr.shape[:2]
                (tmp / "images" / split / f"{name}{_suffix(img.format)}").write_bytes(img.data)
                if labels == "truth":
                    boxes = [(k, c[key]) for c in ev.truth.get(seq, [])
                             for k, key in ((0, "petiole_box"), (1, "stem_end_box"))]
                elif detector is not None:
                    boxes = [(d.cls, d.box) for d in detector.detect(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))]
                else:
                    boxes = [(d["cls"], d["box"]) for d in ev.detections.get(seq, [])]
                lines = yolo_lines(boxes, w, h)
                (tmp / "labels" / split / f"{name}.txt").write_text("".join(f"{x}\n" for x in lines))
                c = chosen[(p, seq)]
                rows.append({"image": f"images/{split}/{name}{_suffix(img.format)}", "split": split,
                             "recording": str(p.resolve()), "time_s": f"{c.stamp:.3f}", "seq": seq,
                             "reasons": "; ".join(sorted(c.reasons)),
                             "tracks": " ".join(str(t) for t in sorted(c.tracks)), "outcome": c.outcome})
                counts[split] += 1
                if n % 20 == 0:
                    say(f"written {n}/{len(frames)}")
        if not n:
            what = {"uncertain": "uncertain", "missed": "of a miss"}.get(sel.kind, "with labels to start from")
            raise ExportError(f"no frame of {', '.join(p.name for p in paths)} is {what}: nothing to export"
                              + ("; try --select uncertain or every:N" if sel.kind == "missed" else ""))
        import yaml

        (tmp / "data.yaml").write_text(yaml.safe_dump({"path": ".", "train": "images/train", "val": "images/val",
                                                        "nc": len(names), "names": list(names)}, sort_keys=False))
        (tmp / "sources.csv").write_text(_csv_text(rows))
        cvat_zip(tmp, list(names), tmp / "cvat.zip")
        finish(tmp, out)
    except BaseException:
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)  # the export's own temporary folder, nothing else
        raise
    return {"out": str(out), "images": n, **counts, "recordings": len(paths), "labels": labels,
            "select": sel.kind if sel.kind != "every" else f"every:{sel.every}"}
