"""Recording to MCAP and replay: what the grower's engineer relies on when opening a recording."""

import hashlib
import io
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import Writer as McapWriter
from mcap_protobuf.decoder import DecoderFactory

from app import calibration, cli, config
from app.cell.grading import REASONS
from app.perception.detector import Detection
from app.perception.frame import Frame
from app.record import reader, replay, topics
from app.record.recorder import Recorder, RecordingSettings, for_cell, sha256
from app.sim import cell as sim_cell
from app.sim import render
from app.sim.world import World, WorldConfig


class PixelKeyedDetector:
    """Answers with the twin's truth for frames it has seen, keyed by the exact pixels: a replay gets the
    same detections only if it hands over the very pixels the cell saw (and nothing for other pixels)."""

    def __init__(self) -> None:
        self.known: dict[bytes, list[Detection]] = {}
        self.frames = 0

    def watch(self, camera) -> None:
        read = camera.read

        def reading(timeout: float = 1.0):
            frame = read(timeout)
            dets = []
            for t in camera.truths:
                if t.petiole_visible > 0.3:
                    for cls, name, box in ((0, "petiole", t.petiole_box), (1, "stem_end", t.stem_end_box)):
                        x1, y1, x2, y2 = box
                        dets.append(Detection(cls, name, 0.5 + t.petiole_visible / 4, box,
                                              ((x1 + x2) / 2, (y1 + y2) / 2)))
            self.known[self._key(frame.rgb)] = dets
            self.frames += 1
            return frame

        camera.read = reading

    @staticmethod
    def _key(rgb: np.ndarray) -> bytes:
        return hashlib.blake2b(np.ascontiguousarray(rgb).tobytes(), digest_size=16).digest()

    def detect(self, rgb: np.ndarray) -> list[Detection]:
        return list(self.known.get(self._key(rgb), []))


@pytest.fixture(scope="module")
def cfg():
    return config.load()


@pytest.fixture(scope="module")
def sim_recording(cfg, tmp_path_factory, recorded_twin):
    """One cutting of the sim cell (real cycle, localiser, tracker, planner, control stack), recorded."""
    tmp = tmp_path_factory.mktemp("rec")
    path = tmp / "run.mcap"
    det = PixelKeyedDetector()
    with recorded_twin(cfg, path, det, sim_cell.SimConfig(cuttings=1, seed=4, unfit=0.0), tmp / "work") as cell:
        det.watch(cell.camera)
        cell.start()
        while not cell.done():
            cell.step()
    return path, det


def _file_messages(path):
    return [(m.topic, m.log_time, m.sequence, m.data) for m in reader.Recording.open(path).messages()]


def test_a_sim_recording_opens_with_foxglove_schemas_and_valid_crcs(sim_recording):
    path, det = sim_recording
    with open(path, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()], validate_crcs=True)
        summary = r.get_summary()
        schemas = {s.name: s.encoding for s in summary.schemas.values()}
        decoded = {}
        for schema, channel, _, proto in r.iter_decoded_messages(
                topics=[t for t in {c.topic for c in summary.channels.values()} if t not in topics.JSON_SCHEMAS]):
            decoded[channel.topic] = (schema.name, proto)
    for name, enc in schemas.items():
        assert (enc, name.split(".")[0]) in (("protobuf", "foxglove"), ("jsonschema", "cuttage")), name
    assert decoded[topics.COLOUR][0] == "foxglove.CompressedImage" and decoded[topics.COLOUR][1].format == "png"
    assert decoded[topics.DEPTH][0] == "foxglove.RawImage" and decoded[topics.DEPTH][1].encoding == "16UC1"
    for t, s in ((topics.ANNOTATIONS, "foxglove.ImageAnnotations"), (topics.CALIBRATION, "foxglove.CameraCalibration"),
                 (topics.TF, "foxglove.FrameTransform"), (topics.LOG, "foxglove.Log"),
                 (topics.JOINTS_ACTUAL, "foxglove.JointStates"), (topics.JOINTS_COMMAND, "foxglove.JointStates")):
        assert decoded[t][0] == s
    # The stream reader checks every chunk's CRC and the data section's.
    with open(path, "rb") as f:
        assert sum(1 for _ in StreamReader(f, validate_crcs=True).records) > 0
    d = reader.info(path)
    assert d["closed_cleanly"]
    assert d["topics"][topics.TARGET]["count"] >= 1
    # The cutting stuck, and any other that grading turned away as the belt brought it (two laid over each other
    # upstream, say), each with its reason.
    cuttings = [json.loads(m[3]) for m in _file_messages(path) if m[0] == topics.CUTTING]
    assert [c["outcome"] for c in cuttings].count("planted") == 1
    assert all(c["reason"] in REASONS for c in cuttings if c["outcome"] == "rejected")
    assert {c["outcome"] for c in cuttings} <= {"planted", "rejected"}
    assert {"cell.toml", "camera.yaml", "handeye.yaml"} <= set(d["attachments"])
    assert d["metadata"]["detector"]["sha256"] == sha256(cli.DEFAULT_WEIGHTS)
    # Every frame the cell saw is in the file: on the twin's simulated clock the cell waits for the disk.
    assert d["recorder"]["frames_written"] == d["topics"][topics.COLOUR]["count"] == det.frames
    assert d["recorder"]["frames_dropped"] == 0


def test_a_cut_copy_gives_every_message_before_its_last_chunk(sim_recording, tmp_path):
    path, _ = sim_recording
    data = path.read_bytes()
    full = _file_messages(path)
    # Where each chunk ends, and how many messages are in it, from the intact file.
    ends = []
    with open(path, "rb") as f:
        for rec in StreamReader(f, emit_chunks=True).records:
            if isinstance(rec, Chunk):
                ends.append((f.tell(), len([m for m in breakup_chunk(rec) if type(m).__name__ == "Message"])))
    rng = np.random.default_rng(0)
    for cut in [*rng.integers(9, len(data), 6), ends[len(ends) // 2][0] - 1, ends[len(ends) // 2][0]]:
        part = tmp_path / "cut.mcap"
        part.write_bytes(data[:cut])
        got = _file_messages(part)
        expected = sum(n for end, n in ends if end <= cut)
        assert got == full[:len(got)] and len(got) >= expected
        d = reader.info(part)
        assert not d["closed_cleanly"] and d["stopped"]


def test_info_says_whether_a_file_was_closed_cleanly(sim_recording, tmp_path, capsys):
    path, _ = sim_recording
    assert cli.main(["record", "info", str(path)]) == 0
    assert "closed cleanly" in capsys.readouterr().out
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    assert cli.main(["record", "info", str(cut), "--json"]) == 1
    d = json.loads(capsys.readouterr().out)
    assert d["closed_cleanly"] is False and d["topics"][topics.COLOUR]["count"] > 0


def test_bytes_after_the_closing_magic_make_a_file_unclean(sim_recording, tmp_path, capsys):
    path, _ = sim_recording
    tail = tmp_path / "tail.mcap"
    tail.write_bytes(path.read_bytes() + b"appended by someone")
    assert cli.main(["record", "info", str(tail)]) == 1
    d = reader.info(tail)
    assert not d["closed_cleanly"] and "19 bytes after the closing magic" in d["stopped"]


def test_a_cut_file_names_where_its_readable_part_ends(sim_recording, tmp_path):
    path, _ = sim_recording
    ends = []
    with open(path, "rb") as f:
        for rec in StreamReader(f, emit_chunks=True).records:
            if isinstance(rec, Chunk):
                ends.append(f.tell())
    cut_at = ends[len(ends) // 2] + 100  # inside the chunk after a whole one
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:cut_at])
    d = reader.info(cut)
    assert "readable up to byte " in d["stopped"], d["stopped"]
    readable = int(d["stopped"].split("readable up to byte ")[1].split()[0])
    assert ends[len(ends) // 2] <= readable < cut_at, d["stopped"]


def test_replay_reproduces_the_recorded_detections_and_targets(sim_recording):
    path, det = sim_recording
    rep = replay.replay(path, det, sha256(cli.DEFAULT_WEIGHTS))
    f = rep["frames"]
    assert f["compared"] > 10 and f["identical"] == f["compared"]
    assert rep["detections"]["gained"] == rep["detections"]["lost"] == 0
    t = rep["targets"]
    assert t["compared"] == t["recorded"] >= 1 and t["same_track"] == t["compared"]
    assert t["max_error_m"] <= 1e-6
    again = replay.replay(path, det, sha256(cli.DEFAULT_WEIGHTS))
    rep.pop("timing"), again.pop("timing")
    assert json.dumps(again) == json.dumps(rep)  # deterministic


def test_a_replay_goes_for_a_missed_cutting_again_as_the_cell_did(cfg, tmp_path):
    # The jaws push the cutting aside at the first grasp, and the cell goes for it again and sticks it (the
    # cuttings laid a length apart: the next is not in the pick zone yet).
    path = tmp_path / "retry.mcap"
    det = PixelKeyedDetector()
    rec = for_cell(path, cfg, cli.DEFAULT_WEIGHTS, calibration.DEFAULT_CAMERA, calibration.DEFAULT_HANDEYE)
    cell = sim_cell.TwinRun(cfg, det, sim_cell.SimConfig(cuttings=2, seed=4, nudge_probability=1.0,
                                                            unfit=0.0), tmp_path / "w", sink=rec)
    det.watch(cell.camera)
    cell.start()
    try:
        while not cell.cycle.records and cell.t < 30.0:
            cell.step()
        cell.world.wc = replace(cell.world.wc, nudge_probability=0.0)
        while len(cell.cycle.records) < 2 and cell.t < 60.0:
            cell.step()
    finally:
        cell.close()
        rec.close()
    recs = cell.cycle.records
    assert [r.outcome for r in recs] == ["missed", "planted"] and recs[0].track == recs[1].track
    t = replay.replay(path, det, sha256(cli.DEFAULT_WEIGHTS))["targets"]
    assert t["recorded"] == t["compared"] >= 2 and t["same_track"] == t["compared"] and t["max_error_m"] <= 1e-6


def test_replay_with_other_detections_says_what_changed(sim_recording):
    path, det = sim_recording

    class Fewer:  # another model: it misses every stem end
        def detect(self, rgb):
            return [d for d in det.detect(rgb) if d.cls == 0]

    rep = replay.replay(path, Fewer(), "other")
    assert rep["detections"]["lost"] > 0 and rep["detections"]["gained"] == 0
    assert rep["frames"]["identical"] < rep["frames"]["compared"]
    # Without stem ends the yaw is unknown: no track is a target any more.
    assert all(r["replayed_track"] is None for r in rep["targets"]["list"])


def _frames(cfg, n, seed=2):
    cam = calibration.load_camera()
    T = calibration.load_handeye().T_base_camera
    world = World(cfg, WorldConfig(belt_speed=cfg.belt.speed, feed_x=-0.40), np.random.default_rng(seed))
    world.prefill(0.40)
    world.feed(20)
    rend = render.Renderer(cam, T, cfg.belt.height, seed=seed)
    rng = np.random.default_rng(seed + 1)
    return cam, T, [rend.render(world.truth(), rng, stamp=0.2 * k, seq=k)[0] for k in range(n)]


def test_the_shipped_detector_replays_exactly_from_the_command_line(cfg, tmp_path, capsys):
    _, _, frames = _frames(cfg, 2)
    det = cli.open_detector(None)
    path = tmp_path / "real.mcap"
    rec = for_cell(path, cfg, cli.DEFAULT_WEIGHTS, calibration.DEFAULT_CAMERA, calibration.DEFAULT_HANDEYE)
    for f in frames:
        rec.frame(f)
        rec.detections(f.stamp, f.seq, det.detect(f.rgb))
    rec.close()
    out = tmp_path / "report.json"
    assert cli.main(["replay", str(path), "--fast", "--report", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["frames"]["identical"] == rep["frames"]["compared"] == 2
    assert rep["detections"]["recorded"] > 0
    assert "2/2 frames identical" in capsys.readouterr().out


class SlowDisk(io.FileIO):
    def write(self, b):
        time.sleep(0.02)
        return super().write(b)


def test_a_slow_disk_drops_frames_first_counts_them_and_keeps_every_event(cfg, tmp_path):
    cam, T, frames = _frames(cfg, 2)
    path = tmp_path / "slow.mcap"
    settings = RecordingSettings(frame_queue=1, colour="jpeg")
    rec = Recorder(path, camera=cam, T_base_camera=T, settings=settings, opener=lambda p: SlowDisk(p, "wb"))
    n = 12
    for k in range(n):
        f = Frame(frames[k % 2].rgb, frames[k % 2].depth, 0.2 * k, k)
        rec.frame(f)
        rec.detections(f.stamp, k, [])
        rec.valves(f.stamp, {"gripper_closed": k % 2 == 1, "cylinder_extended": False, "belt_running": True})
        rec.state(f.stamp, "running" if k % 2 else "paused")
    rec.close()
    assert rec.frames_dropped > 0 and rec.frames_written + rec.frames_dropped == n
    d = reader.info(path)
    assert d["topics"][topics.COLOUR]["count"] == rec.frames_written
    for t in (topics.DETECTIONS, topics.VALVES, topics.LOG):
        assert d["topics"][t]["count"] == n
    assert d["recorder"]["frames_dropped"] == rec.frames_dropped
    assert d["metadata"]["recorder"]["frames_dropped"] == str(rec.frames_dropped)


class SlowerDisk(io.FileIO):
    def write(self, b):
        time.sleep(0.25)  # slower than the twin makes a frame
        return super().write(b)


def test_a_twin_in_lockstep_waits_for_a_slow_disk_and_its_recording_keeps_every_frame(cfg, tmp_path):
    # No deadline is real on a simulated clock, and a replay that compares tracks needs every frame the cell saw.
    path = tmp_path / "slow-twin.mcap"
    cam, T, _ = _frames(cfg, 1)
    settings = RecordingSettings(frame_queue=1, colour="jpeg", chunk_bytes=1024)  # a chunk, a slow write, a frame
    rec = Recorder(path, camera=cam, T_base_camera=T, settings=settings, opener=lambda p: SlowerDisk(p, "wb"))
    det = PixelKeyedDetector()
    run = sim_cell.TwinRun(cfg, det, sim_cell.SimConfig(cuttings=1, seed=0), tmp_path / "w", sink=rec)
    det.watch(run.camera)
    try:
        run.start()
        while run.t < 3.0:
            run.step()
    finally:
        run.close()
        rec.close()
    assert det.frames > 10
    assert rec.frames_dropped == 0 and rec.frames_written == det.frames
    assert reader.info(path)["topics"][topics.COLOUR]["count"] == det.frames


def test_files_roll_over_by_size_each_readable_on_its_own(cfg, tmp_path):
    cam, T, frames = _frames(cfg, 1)
    rec = Recorder(tmp_path / "r.mcap", camera=cam, T_base_camera=T,
                   settings=RecordingSettings(max_bytes=1, colour="jpeg"))
    for k in range(3):
        rec.frame(Frame(frames[0].rgb, frames[0].depth, 0.2 * k, k))
    rec.close()
    assert [p.name for p in rec.files] == ["r.mcap", "r-001.mcap", "r-002.mcap", "r-003.mcap"]
    for p in rec.files[:3]:
        d = reader.info(p)
        assert d["closed_cleanly"] and d["topics"][topics.CALIBRATION]["count"] == 1
        assert d["topics"][topics.COLOUR]["count"] == 1


def _foreign(path):
    with open(path, "wb") as f:
        w = McapWriter(f)
        w.start()
        sid = w.register_schema("other.Thing", "jsonschema", b"{}")
        ch = w.register_channel("/something/else", "json", sid)
        w.add_message(ch, 1, b"{}", 1)
        w.finish()


@pytest.mark.parametrize("kind", ["text", "empty", "magic-only", "missing", "foreign", "events-only"])
def test_bad_files_give_one_clear_line(kind, cfg, tmp_path, capsys):
    p = tmp_path / "x.mcap"
    if kind == "text":
        p.write_text("not a recording\n")
    elif kind == "empty":
        p.write_bytes(b"")
    elif kind == "magic-only":
        p.write_bytes(reader.MAGIC[:5])
    elif kind == "foreign":
        _foreign(p)
    elif kind == "events-only":
        cam, T, _ = _frames(cfg, 0)
        rec = Recorder(p, camera=cam, T_base_camera=T)
        rec.state(0.0, "running")
        rec.close()
    code = cli.main(["replay", str(p), "--fast"])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert str(p) in err
    if kind in ("foreign", "events-only"):
        assert "no camera frames" in err
        assert cli.main(["record", "info", str(p)]) == 0  # a readable file: info lists what is there
    else:
        assert cli.main(["record", "info", str(p)]) == 2
        assert "Traceback" not in capsys.readouterr().err


def test_jpeg_colour_is_honest_about_lossy_pixels(cfg, tmp_path):
    cam, T, frames = _frames(cfg, 1)
    det = PixelKeyedDetector()
    det.known[det._key(frames[0].rgb)] = [Detection(0, "petiole", 0.9, (1.0, 2.0, 30.0, 40.0), (15.5, 21.0))]
    p = tmp_path / "j.mcap"
    rec = Recorder(p, camera=cam, T_base_camera=T, settings=RecordingSettings(colour="jpeg"),
                   attachments={"cell.toml": (config.DEFAULT_PATH).read_bytes()})
    rec.frame(frames[0])
    rec.detections(frames[0].stamp, 0, det.detect(frames[0].rgb))
    rec.close()
    rep = replay.replay(p, det, "x")
    assert rep["colour_format"] == "jpeg" and rep["detections"]["lost"] == 1
    assert "JPEG (lossy)" in replay.format_report(rep)


def test_recording_settings_come_from_the_cell_configuration(cfg, tmp_path):
    assert RecordingSettings.from_config(cfg).colour == "png"
    bad = tmp_path / "cell.toml"
    bad.write_text(config.DEFAULT_PATH.read_text(encoding="utf-8").replace('colour = "png"', 'colour = "gif"'))
    with pytest.raises(config.ConfigError, match="recording.colour"):
        RecordingSettings.from_config(config.load(bad))


@pytest.mark.parametrize("target", ["x.txt", "/proc/no/x.mcap"])
def test_run_refuses_a_recording_it_cannot_write_before_it_starts(target, tmp_path, capsys):
    p = target if target.startswith("/") else str(tmp_path / target)
    assert cli.main(["run", "--cuttings", "1", "--workdir", str(tmp_path / "w"), "--record", p]) == 2
    err = capsys.readouterr().err
    assert p in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


class FullDisk(io.FileIO):
    def write(self, b):
        if self.tell() + len(b) > 20_000:
            raise OSError(28, "No space left on device")
        return super().write(b)


def test_a_full_disk_stops_the_recording_not_the_cell(cfg, tmp_path):
    cam, T, frames = _frames(cfg, 1)
    path = tmp_path / "full.mcap"
    rec = Recorder(path, camera=cam, T_base_camera=T, settings=RecordingSettings(colour="jpeg"),
                   opener=lambda p: FullDisk(p, "wb"))
    for k in range(3):
        rec.frame(Frame(frames[0].rgb, frames[0].depth, 0.2 * k, k))
        rec.state(0.2 * k, "running")
    rec.close()
    assert "No space left" in rec.error
    assert not reader.info(path)["closed_cleanly"]  # what reached the disk still reads


def test_the_open_chunk_is_flushed_on_time_while_a_frame_is_encoded(cfg, tmp_path, monkeypatch):
    """A crash loses at most flush_s of events, even while the recorder spends longer than that on one frame."""
    cam, T, frames = _frames(cfg, 1)
    rec = Recorder(tmp_path / "r.mcap", camera=cam, T_base_camera=T, settings=RecordingSettings(flush_s=0.2))
    flushed: list[float] = []
    real_flush, real_encode = rec._flush, rec._encode
    monkeypatch.setattr(rec, "_flush", lambda: (flushed.append(time.monotonic()), real_flush()))
    monkeypatch.setattr(rec, "_encode", lambda f: (time.sleep(1.5), real_encode(f))[1])  # a slow encoder
    rec.state(0.0, "running")
    time.sleep(0.3)
    t0 = time.monotonic()
    rec.frame(frames[0])
    rec.valves(0.1, {"gripper": True})
    time.sleep(1.6)
    rec.close()
    during = [t for t in flushed if t0 < t < t0 + 1.5]
    assert len(during) >= 4, flushed  # every 0.2 s while the frame took 1.5 s (on a loaded machine, most)


@pytest.fixture(scope="module")
def small_recording(cfg, tmp_path_factory):
    """Two frames with their detections and a target, as the cell records them: the file to damage."""
    _, _, frames = _frames(cfg, 2)
    path = tmp_path_factory.mktemp("small") / "small.mcap"
    rec = for_cell(path, cfg, cli.DEFAULT_WEIGHTS, calibration.DEFAULT_CAMERA, calibration.DEFAULT_HANDEYE)
    for f in frames:
        rec.frame(f)
        rec.detections(f.stamp, f.seq, [])
    rec.target(0.2, {"track": 1, "cell": 0, "xyz": [0.2, 0.3, 0.2], "yaw": 0.0, "leave_s": 0.3,
                     "q_from": [0.0] * 6, "tracks_stamp": 0.2})
    rec.close()
    return path


def _tampered(src, dst, topic=None, data=b"", attachment=None):
    """src copied record for record, the first message of topic (or the named attachment) replaced by data."""
    with open(src, "rb") as f, open(dst, "wb") as out:
        w = McapWriter(out)
        w.start()
        for r in StreamReader(f).records:
            if isinstance(r, Chunk):
                continue
            name = type(r).__name__
            if name == "Schema":
                w.register_schema(r.name, r.encoding, r.data)  # ids given in order: the same as src's
            elif name == "Channel":
                w.register_channel(r.topic, r.message_encoding, r.schema_id, r.metadata)
                channels = locals().setdefault("_topics", {})
                channels[r.id] = r.topic
            elif name == "Message":
                hit = topic is not None and locals()["_topics"][r.channel_id] == topic
                w.add_message(r.channel_id, r.log_time, data if hit else r.data, r.publish_time, r.sequence)
                topic = None if hit else topic
            elif name == "Attachment":
                w.add_attachment(r.log_time, r.create_time, r.name, r.media_type,
                                 data if r.name == attachment else r.data)
            elif name == "Metadata":
                w.add_metadata(r.name, r.metadata)
        w.finish()


GARBAGE = b"\x0a\xff\xff\xff\xff\x0f\x12"  # a length-delimited field longer than the message: no protobuf parses it


@pytest.mark.parametrize(("topic", "attachment", "data", "says"), [
    (topics.CALIBRATION, None, GARBAGE, "foxglove.CameraCalibration"),
    (topics.TF, None, GARBAGE, "foxglove.FrameTransform"),
    (topics.COLOUR, None, GARBAGE, "foxglove.CompressedImage"),
    (topics.DEPTH, None, GARBAGE, "foxglove.RawImage"),
    (topics.DETECTIONS, None, b'{"seq": "one", "detections": 3}', "not in the form"),
    (topics.TARGET, None, b'{"q_from": "home", "leave_s": 1}', "not in the form"),
    (topics.DETECTIONS, None, b"[" * 100_000, "not the JSON"),
    (None, "cell.toml", b"\xff\xfe[arm]\n", "cell.toml"),
    (None, "cell.toml", b"a = " + b"[" * 3000 + b"]" * 3000 + b"\n", "cell.toml"),
    (None, "camera.yaml", b"\xff\xfe: 1\n", "camera.yaml"),
    (None, "handeye.yaml", b"a: " + b"[" * 3000 + b"]" * 3000 + b"\n", "handeye.yaml"),
])
def test_a_hostile_record_or_attachment_is_one_line_naming_it(small_recording, tmp_path, capsys, topic, attachment,
                                                               data, says):
    assert cli.main(["replay", str(small_recording), "--fast"]) == 0  # the undamaged file replays
    capsys.readouterr()
    bad = tmp_path / "hostile.mcap"
    _tampered(small_recording, bad, topic, data, attachment)
    assert cli.main(["replay", str(bad), "--fast"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in err[0] and str(bad) in err[0] and says in err[0], err


def test_a_replay_judges_the_recorded_frames_by_another_grading_rule(cfg, tmp_path, capsys, lay_short_first):
    """A grower changes the length range after a shift: the replay of its recording says which cuttings the new
    rule would have stuck or rejected, and how that scores against the twin's truth; with the recorded rule it gives
    the recorded verdicts."""

    from app.cell.grading import GradingConfig
    from app.perception.detector import Detector

    det = Detector.open(cli.DEFAULT_WEIGHTS)
    path = tmp_path / "graded.mcap"
    rec = for_cell(path, cfg, cli.DEFAULT_WEIGHTS, calibration.DEFAULT_CAMERA, calibration.DEFAULT_HANDEYE)
    r = sim_cell.TwinRun(cfg, det, sim_cell.SimConfig(cuttings=1, seed=3, unfit=0.0), tmp_path / "work", sink=rec)
    try:
        first = lay_short_first(r.world)
        r.start()
        assert r.until(lambda: r.done() and first.ident in r.fates, 300.0)
    finally:
        r.close()
        rec.close()
    assert r.fates[first.ident] == ("rejected", "too short")
    same = replay.replay(path, det, sha256(cli.DEFAULT_WEIGHTS))["grading"]
    assert same["recorded"] >= 1 and same["same"] == same["recorded"] == same["replayed"]
    # Against the twin's truth, recorded with each frame: the short cutting found, nothing fit rejected.
    assert same["truth"]["recorded"]["by_kind"]["short"] == {"cases": 1, "recall": 1.0}
    assert same["truth"]["recorded"]["precision"] == 1.0 == same["truth"]["replayed"]["precision"]
    # A new range whose bounds lie between the measured lengths: the verdicts that change are exactly those of
    # the cuttings whose length crosses a bound (where no other reason holds it back), and no other.
    lengths = {int(k): v for k, v in same["lengths_m"].items()}
    verdicts = {int(k): v for k, v in same["verdicts"].items()}
    (short,) = [v for v in lengths.values() if v < 0.032]
    fit = sorted(v for v in lengths.values() if 0.032 <= v <= 0.048)
    gaps = [(b - a, (a + b) / 2) for a, b in zip(fit, fit[1:], strict=False) if b - a > 0.001]
    old, new_range = (0.032, 0.048), (short - 0.001, max(gaps)[1] if gaps else 0.05)

    def crosses(v: float) -> bool:
        return any((v < a) != (v < b) for a, b in zip(old, new_range, strict=True))

    new = replay.replay(path, det, sha256(cli.DEFAULT_WEIGHTS), grading=GradingConfig(length_range=new_range))
    changed = {d["track"] for d in new["grading"]["differing"] if d["recorded"] != d["replayed"]}
    by_length = {k for k in lengths if verdicts.get(k) in (None, "too short", "too long")}
    assert changed == {k for k in by_length if crosses(lengths[k])}
    assert any(d["recorded"] == "too short" and d["replayed"] is None for d in new["grading"]["differing"])
    if gaps:  # a fit one measured above the new upper bound
        assert any(d["replayed"] == "too long" for d in new["grading"]["differing"])
    # As a grower runs it: the new rule in a copy of the configuration; the changes and the truth's figures printed.
    copy = tmp_path / "variety.toml"
    copy.write_text(Path(cfg.path).read_text(encoding="utf-8").replace(
        "length_range = [0.032, 0.048]", f"length_range = [{new_range[0]:.4f}, {new_range[1]:.4f}]"))
    assert cli.main(["replay", str(path), "--fast", "--config", str(copy)]) == 0
    out = capsys.readouterr().out
    assert f"track {next(iter(sorted(changed)))} (measured " in out and "against the twin's truth: recorded " in out
