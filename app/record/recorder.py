"""The recorder: a Sink that writes MCAP (zstd chunks, Foxglove schemas) on its own thread.

The cell's threads only append to queues and return. Frames wait in a short queue of their own: when the
disk falls behind, a frame that finds it full is dropped and counted. Events (detections, tracks, valves,
targets, cutting records, states) always go in; joint samples, which come at the control rate, are the
only other thing dropped, and only when the backlog is past `max_backlog` (counted too). On a simulated
clock (the twin in lockstep) the caller waits for room instead: no deadline is real there, and a replay
needs every frame. The counts are written as they change (/recorder/stats) and again at close.

Encoding (PNG or JPEG), conversion to messages and compression all happen on the recorder's thread.
Colour is PNG by default: lossless, so a replay gives the detector the very pixels it saw.

Crash safety: every `flush_s` the open chunk is closed, written and fsync'ed, so a crash or a power loss
costs at most the chunk being filled (under a second, or one frame). Files roll over past `max_bytes` and,
with `per_tray`, when the tray's last cell has been planted; every file starts with the metadata,
attachments, calibration and camera transform it needs on its own.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import cv2
import numpy as np
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.schema import register_schema

from app.calibration import CameraInfo
from app.config import CellConfig, ConfigError, Reader
from app.perception.frame import Frame
from app.record import topics
from app.record.reader import RecordingError, counted

log = logging.getLogger("recorder")

LIBRARY = "cuttage-cell recorder"
COLOUR_FORMATS = ("png", "jpeg")


@dataclass(frozen=True)
class RecordingSettings:
    max_bytes: int = 4 * 2**30  # a file rolls over past this size
    per_tray: bool = True  # and after the tray's last cell has been planted
    colour: str = "png"  # png: lossless, exact replay; jpeg: a tenth of the size, replay approximate
    png_level: int = 1  # zlib level: 1 is the fastest that still compresses
    jpeg_quality: int = 90
    frame_queue: int = 4  # frames waiting for the disk before the next is dropped
    max_backlog: int = 50_000  # events waiting before joint samples are dropped
    flush_s: float = 1.0  # the most a crash can lose
    tool_rate: float = 50.0  # Hz of the base → tool transform (joints are recorded at every sample)
    chunk_bytes: int = 1024 * 1024

    @classmethod
    def from_config(cls, cfg: CellConfig) -> RecordingSettings:
        """The [recording] table of the cell configuration; the defaults where it has none."""
        root = Reader(cfg.path, cfg.tables)
        if not root.has("recording"):
            return cls()
        r = root.section("recording")
        d = cls()
        colour = r.string("colour") if r.has("colour") else d.colour
        if colour not in COLOUR_FORMATS:
            raise ConfigError(cfg.path, "recording.colour", "'png' or 'jpeg'", colour)
        return cls(
            max_bytes=int(r.number("max_mb", positive=True) * 2**20) if r.has("max_mb") else d.max_bytes,
            per_tray=r.boolean("per_tray") if r.has("per_tray") else d.per_tray,
            colour=colour,
            frame_queue=r.integer("frame_queue") if r.has("frame_queue") else d.frame_queue,
            flush_s=r.number("flush_s", positive=True) if r.has("flush_s") else d.flush_s,
        )


def _open(path: Path) -> IO[bytes]:
    return open(path, "wb")


def sha256(path: Path | str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class Recorder:
    """Sink → MCAP files (path, then path-001, path-002 … on roll-over). `files` lists those written."""

    def __init__(self, path: Path | str, *, camera: CameraInfo, T_base_camera: np.ndarray, model=None,
                 attachments: dict[str, bytes] | None = None, metadata: dict[str, dict[str, str]] | None = None,
                 settings: RecordingSettings | None = None, cells_per_tray: int | None = None,
                 opener: Callable[[Path], IO[bytes]] = _open) -> None:
        self.settings = settings or RecordingSettings()
        if self.settings.colour not in COLOUR_FORMATS:
            raise ValueError(f"colour format must be one of {COLOUR_FORMATS}, got {self.settings.colour!r}")
        self.path = Path(path)
        self.camera, self.T_base_camera, self.model = camera, np.asarray(T_base_camera, dtype=float), model
        self.attachments = dict(attachments or {})
        self.metadata = {k: dict(v) for k, v in (metadata or {}).items()}
        self.metadata.setdefault("recording", {}).update({
            "colour_format": self.settings.colour, "depth": "16UC1, mm, registered to colour",
            "clock": "the cell's clock, s (log time = stamp in ns)"})
        self.cells_per_tray = cells_per_tray
        self._opener = opener
        self.files: list[Path] = []
        self.frames_written = self.frames_dropped = self.joints_dropped = 0
        self.error: str | None = None
        self._cond = threading.Condition()
        self._events: deque = deque()
        self._frames: deque = deque()
        self._closing = self._closed = False
        self._hold = False  # simulated_clock(): wait for room, never drop
        self._stream: IO[bytes] | None = None
        self._writer: McapWriter | None = None
        self._open_file()  # a directory that cannot be written fails here, not on the thread
        # The writer's: the recorder's thread writes under it, the flusher closes the open chunk under it every
        # flush_s of wall time, also while a frame is being encoded (which takes no lock).
        self._wlock = threading.Lock()
        self._stop_flush = threading.Event()
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()
        self._flusher = threading.Thread(target=self._flush_loop, name="recorder-flush", daemon=True)
        self._flusher.start()

    # The Sink: append and return.
    def _put(self, item: tuple) -> None:
        with self._cond:
            self._events.append(item)
            self._cond.notify_all()

    def simulated_clock(self) -> None:
        self._hold = True

    def _room(self, full: Callable[[], bool]) -> bool:
        """Under the condition: whether there is room, after waiting for it on a simulated clock (while the
        recorder's thread lives: a thread that has gone cannot make room)."""
        while self._hold and full() and not self._closing and self._thread.is_alive():
            self._cond.wait(0.5)
        return not full()

    def frame(self, frame: Frame) -> None:
        with self._cond:
            if not self._room(lambda: len(self._frames) >= self.settings.frame_queue) or self._closing:
                self.frames_dropped += 1
                return
            self._frames.append(frame)  # a Frame is immutable: no copy
            self._cond.notify_all()

    def detections(self, stamp: float, seq: int, detections: list) -> None:
        self._put(("detections", stamp, seq, list(detections)))

    def observations(self, stamp: float, observations: list) -> None:
        self._put(("observations", stamp, list(observations)))

    def tracks(self, stamp: float, tracks: list) -> None:
        self._put(("tracks", stamp, list(tracks)))

    def joints(self, stamp: float, q_command: np.ndarray, q_actual: np.ndarray) -> None:
        with self._cond:
            if not self._room(lambda: len(self._events) >= self.settings.max_backlog):
                self.joints_dropped += 1
                return
            self._events.append(("joints", stamp, np.array(q_command, dtype=float), np.array(q_actual, dtype=float)))
            self._cond.notify_all()

    def valves(self, stamp: float, outputs: dict[str, bool]) -> None:
        self._put(("valves", stamp, dict(outputs)))

    def target(self, stamp: float, target: dict[str, Any]) -> None:
        self._put(("target", stamp, dict(target)))

    def cutting(self, stamp: float, record: dict[str, Any]) -> None:
        self._put(("cutting", stamp, dict(record)))

    def state(self, stamp: float, state: str, detail: str = "") -> None:
        self._put(("state", stamp, state, detail))

    def truth(self, stamp: float, seq: int, truths: list) -> None:
        self._put(("truth", stamp, seq, list(truths)))

    def close(self) -> None:
        """Write what is queued, the counts and the index; idempotent."""
        with self._cond:
            if self._closed:
                return
            self._closing = True
            self._cond.notify_all()
        self._thread.join()
        self._stop_flush.set()
        self._flusher.join()
        self._closed = True
        if self.frames_dropped or self.joints_dropped:
            log.warning("recording: %s and %s dropped (the disk was too slow)",
                        counted(self.frames_dropped, "frame"), counted(self.joints_dropped, "joint sample"))

    # The recorder's thread.
    def _run(self) -> None:
        while True:
            with self._cond:
                if not (self._events or self._frames or self._closing):
                    self._cond.wait(self.settings.flush_s)
                events = list(self._events)
                self._events.clear()
                frame = self._frames.popleft() if self._frames else None
                done = self._closing and not events and frame is None
                self._cond.notify_all()  # room for a caller held by simulated_clock()
            if self.error is None:
                try:
                    encoded = self._encode(frame) if frame is not None else None  # the slow part: no lock
                    with self._wlock:
                        for e in events:
                            self._event(e)
                        if frame is not None:
                            self._frame(frame, encoded)
                        if done:
                            self._finish_file()
                except (OSError, ValueError, RecordingError) as e:  # disk full, file gone: the cell goes on
                    self._failed(e)
            if done:
                return

    def _flush_loop(self) -> None:
        while not self._stop_flush.wait(self.settings.flush_s):
            with self._wlock:
                if self.error is not None or self._closing:
                    continue
                try:
                    self._stats()
                    self._flush()
                except (OSError, ValueError, RecordingError) as e:
                    self._failed(e)

    def _failed(self, e: Exception) -> None:
        if self.error is None:
            self.error = f"recording stopped: {e}"
            log.error("%s", self.error)

    def _next_path(self) -> Path:
        n = len(self.files)
        return self.path if n == 0 else self.path.with_name(f"{self.path.stem}-{n:03d}{self.path.suffix}")

    def _open_file(self) -> None:
        path = self._next_path()
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            stream = self._opener(path)
        except OSError as e:
            raise RecordingError(f"cannot write {path}: {e.strerror or e}") from None
        # Buffered here, not inside the writer: this is the stream flushed, synced and closed.
        self._stream = io.BufferedWriter(stream) if isinstance(stream, io.RawIOBase) else stream
        self.files.append(path)
        w = McapWriter(self._stream, chunk_size=self.settings.chunk_bytes, compression=CompressionType.ZSTD,
                       enable_crcs=True, enable_data_crcs=True)
        w.start(profile="", library=LIBRARY)
        for name, data in self.metadata.items():
            w.add_metadata(name, data)
        for name, data in self.attachments.items():
            media = "application/toml" if name.endswith(".toml") else "application/yaml" \
                if name.endswith((".yaml", ".yml")) else "application/octet-stream"
            w.add_attachment(0, 0, name, media, data)
        self._writer = w
        self._channels: dict[str, int] = {}
        self._started = False
        self._last_tool = -float("inf")
        self._last_stamp = 0.0
        self._stats_written = (-1, -1, -1)

    def _finish_file(self) -> None:
        self._stats()
        self._writer.add_metadata("recorder", {"frames_written": str(self.frames_written),
                                               "frames_dropped": str(self.frames_dropped),
                                               "joints_dropped": str(self.joints_dropped)})
        self._writer.finish()
        self._stream.flush()
        self._fsync()
        self._stream.close()

    def _roll(self) -> None:
        self._finish_file()
        self._open_file()
        log.info("recording: rolled over to %s", self.files[-1])

    def _flush(self) -> None:
        self._writer.flush()  # closes the open chunk and writes it
        self._fsync()

    def _fsync(self) -> None:
        try:
            os.fsync(self._stream.fileno())
        except (AttributeError, OSError, ValueError):
            pass  # a stream that is no file (a pipe, a test's buffer) has nothing to sync

    def _channel(self, topic: str, message: Any) -> int:
        ch = self._channels.get(topic)
        if ch is None:
            if topic in topics.JSON_SCHEMAS:
                name, schema = topics.JSON_SCHEMAS[topic]
                sid = self._writer.register_schema(name, "jsonschema", json.dumps(schema).encode())
                ch = self._writer.register_channel(topic, "json", sid)
            else:
                ch = self._writer.register_channel(topic, "protobuf", register_schema(self._writer, type(message)))
            self._channels[topic] = ch
        return ch

    def _write(self, topic: str, stamp: float, message: Any, sequence: int = 0) -> None:
        if not self._started:  # what every file needs on its own: the camera's intrinsics and pose
            self._started = True
            self._write(topics.CALIBRATION, stamp, topics.camera_calibration(stamp, self.camera))
            self._write(topics.TF, stamp, topics.transform(stamp, topics.BASE_FRAME, topics.CAMERA_FRAME,
                                                           self.T_base_camera))
        data = topics.json_bytes(message) if isinstance(message, dict) else message.SerializeToString()
        ns = topics.nanoseconds(stamp)
        self._last_stamp = max(self._last_stamp, stamp)
        self._writer.add_message(self._channel(topic, message), ns, data, ns, sequence)

    def _encode(self, f: Frame) -> bytes:
        s = self.settings
        bgr = cv2.cvtColor(f.rgb, cv2.COLOR_RGB2BGR)
        if s.colour == "png":
            ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, s.png_level])
        else:
            ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, s.jpeg_quality])
        if not ok:
            raise ValueError(f"frame {f.seq}: the {s.colour} encoder failed")
        return buf.tobytes()

    def _frame(self, f: Frame, colour: bytes) -> None:
        s = self.settings
        self._write(topics.COLOUR, f.stamp, topics.colour_image(f.stamp, colour, s.colour), f.seq)
        self._write(topics.DEPTH, f.stamp, topics.depth_image(f.stamp, f.depth), f.seq)
        self.frames_written += 1
        if self._stream.tell() >= s.max_bytes:
            self._roll()

    def _event(self, e: tuple) -> None:
        kind, stamp = e[0], e[1]
        if kind == "detections":
            _, _, seq, dets = e
            self._write(topics.ANNOTATIONS, stamp, topics.annotations(stamp, dets), seq)
            self._write(topics.DETECTIONS, stamp, {"stamp": stamp, "seq": seq,
                                                   "detections": [topics.detection_dict(d) for d in dets]}, seq)
        elif kind == "observations":
            self._write(topics.OBSERVATIONS, stamp, {"stamp": stamp,
                                                     "observations": [topics.observation_dict(o) for o in e[2]]})
        elif kind == "tracks":
            self._write(topics.TRACKS, stamp, {"stamp": stamp, "tracks": [topics.track_dict(t) for t in e[2]]})
        elif kind == "joints":
            _, _, qc, qa = e
            self._write(topics.JOINTS_COMMAND, stamp, topics.joint_states(stamp, qc))
            self._write(topics.JOINTS_ACTUAL, stamp, topics.joint_states(stamp, qa))
            if self.model is not None and stamp - self._last_tool >= 1.0 / self.settings.tool_rate:
                from app.kinematics.fk import fk

                self._last_tool = stamp
                self._write(topics.TF, stamp, topics.transform(stamp, topics.BASE_FRAME, topics.TOOL_FRAME,
                                                               fk(self.model, qa)))
        elif kind == "valves":
            self._write(topics.VALVES, stamp, {"stamp": stamp, **e[2]})
        elif kind == "target":
            self._write(topics.TARGET, stamp, {"stamp": stamp, **e[2]})
        elif kind == "cutting":
            rec = e[2]
            self._write(topics.CUTTING, stamp, {"stamp": stamp, **rec})
            if (self.settings.per_tray and self.cells_per_tray and rec.get("outcome") == "planted"
                    and rec.get("cell") == self.cells_per_tray - 1):
                self._roll()
        elif kind == "state":
            _, _, st, detail = e
            self._write(topics.LOG, stamp, topics.log(stamp, st, detail))
        elif kind == "truth":
            _, _, seq, truths = e
            self._write(topics.TRUTH, stamp, {"stamp": stamp, "seq": seq,
                                              "cuttings": [topics.truth_dict(t) for t in truths]}, seq)

    def _stats(self) -> None:
        counts = (self.frames_written, self.frames_dropped, self.joints_dropped)
        if counts != self._stats_written and self._started:
            self._stats_written = counts
            self._write(topics.STATS, self._last_stamp, {"frames_written": counts[0], "frames_dropped": counts[1],
                                                         "joints_dropped": counts[2]})


def for_cell(path: Path | str, cfg: CellConfig, weights: Path | str, camera_path: Path | str,
             handeye_path: Path | str, settings: RecordingSettings | None = None) -> Recorder:
    """The recorder as the cell opens it: its configuration, calibration files and the detector's weights
    (name and SHA-256) go into every file, so a recording replays on its own."""
    from app import calibration
    from app.kinematics.model import ArmModel

    cam = calibration.load_camera(camera_path)
    he = calibration.load_handeye(handeye_path)
    files = {"cell.toml": Path(cfg.path), "camera.yaml": Path(camera_path), "handeye.yaml": Path(handeye_path)}
    try:
        attachments = {name: p.read_bytes() for name, p in files.items()}
        weights_sha = sha256(weights)
    except OSError as e:
        raise RecordingError(f"cannot read {e.filename}: {e.strerror}") from None
    metadata = {"cell": {"config": str(cfg.path)},
                "detector": {"weights": str(weights), "sha256": weights_sha}}
    return Recorder(path, camera=cam, T_base_camera=he.T_base_camera, model=ArmModel.from_config(cfg),
                    attachments=attachments, metadata=metadata, settings=settings,
                    cells_per_tray=cfg.tray.rows * cfg.tray.cols)
