"""Nothing lost, nothing unsafe: a failure of the cell's own code ends in the controlled stop; files are written
whole or not at all; nothing the cell did not make is deleted; a corrupt tray book says so; the control
socket survives what clients throw at it."""

from __future__ import annotations

import errno
import json
import os
import socket
import time
from pathlib import Path

import pytest

from app import config
from app.cell import traybook
from app.cell.traybook import TrayBook, TrayBookError
from app.cli import DEFAULT_WEIGHTS, main
from app.control.loop import Mode
from app.files import OutputError, check_writable, write_atomic
from app.service.ctlsocket import MAX_LINE, ControlServer, CtlError
from app.sim import cell as sim_cell

# ---- files ---------------------------------------------------------------------------------------------


def test_a_failed_write_leaves_the_previous_file_whole_and_no_temporary(tmp_path, monkeypatch):
    p = tmp_path / "report.json"
    write_atomic(p, '{"good": 1}')

    def full(fd, *a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError, match="No space"):
        write_atomic(p, '{"half": ')
    assert p.read_text() == '{"good": 1}'
    assert sorted(x.name for x in tmp_path.iterdir()) == ["report.json"]


@pytest.mark.parametrize(("make", "says"), [
    (lambda d: d / "missing" / "r.json", "does not exist"),
    (lambda d: d, "is a folder"),
])
def test_an_output_that_cannot_be_written_is_refused_before_the_work(tmp_path, make, says):
    with pytest.raises(OutputError, match=says):
        check_writable(make(tmp_path), "--report")


def test_app_run_refuses_a_report_path_before_the_run(tmp_path, capsys):
    code = main(["run", "--cuttings", "1", "--workdir", str(tmp_path / "w"),
                 "--report", str(tmp_path / "nowhere" / "r.json")])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "does not exist" in err[0]
    assert not (tmp_path / "w").exists()  # nothing ran


def test_weights_are_written_whole_or_not_at_all(tmp_path, monkeypatch):
    import torch

    from models import weights
    from models.yolo import DetectionModel
    from models.yolov5s import CLASS_NAMES, yolov5s

    model = DetectionModel(yolov5s(len(CLASS_NAMES))).eval()
    meta = weights.meta_of(model, CLASS_NAMES, (256, 320), "test")
    p = tmp_path / "detector.pt"
    weights.save(p, model, meta)
    good = p.read_bytes()
    real = torch.save

    def half(obj, f, *a, **k):  # the disk fills half-way through
        real(obj, f, *a, **k)
        with open(f, "r+b") as g:
            g.truncate(1000)
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(torch, "save", half)
    with pytest.raises(OSError):
        weights.save(p, model, meta)
    assert p.read_bytes() == good
    assert sorted(x.name for x in tmp_path.iterdir()) == ["detector.pt"]


# ---- the tray book --------------------------------------------------------------------------------------

def _book(tmp_path: Path, **change) -> Path:
    p = tmp_path / "traybook.json"
    d = {"tray_id": 1, "cells": ["empty"] * 4, "records": [{} for _ in range(4)], "saved": 0.0, **change}
    p.write_text(json.dumps(d))
    return p


@pytest.mark.parametrize(("change", "says"), [
    ({"records": [{}]}, "1 records for 4 cells"),
    ({"cells": ["empty", "full", "empty", "empty"]}, "cell 1 is 'full'"),
    ({"cells": ["empty", None, "empty", "empty"]}, "cell 1 is None"),
    ({"records": [{}, {}, {}, "x"]}, "records"),
    ({"tray_id": 0}, "tray_id 0"),
    ({"tray_id": "1"}, "tray_id '1'"),
    ({"cells": ["empty"] * 3}, "3 cells, the layout 4"),
])
def test_a_corrupt_tray_book_is_corrupt_not_full_and_says_what_to_do(tmp_path, change, says):
    p = _book(tmp_path, **change)
    before = p.read_bytes()
    with pytest.raises(TrayBookError, match=says) as e:
        TrayBook.open(p, 4)
    assert "move it aside" in str(e.value) and "\n" not in str(e.value)
    assert p.read_bytes() == before  # never rewritten, never deleted


@pytest.mark.parametrize("raw", [b"\xff\xfe not utf-8", b"[" * 100_000, b"{}", b"null"])
def test_an_unreadable_tray_book_is_one_line(tmp_path, raw):
    p = tmp_path / "traybook.json"
    p.write_bytes(raw)
    with pytest.raises(TrayBookError, match="unreadable tray book") as e:
        TrayBook.open(p, 4)
    assert "\n" not in str(e.value)


def test_app_run_never_deletes_a_tray_book_it_did_not_make(tmp_path):
    line = tmp_path / "data"  # the service's data folder, say
    line.mkdir()
    p = _book(line, cells=["planted"] * 4)
    with pytest.raises(sim_cell.WorkdirTaken, match="did not make"):
        sim_cell.fresh_book(line)
    assert json.loads(p.read_text())["cells"] == ["planted"] * 4
    own = tmp_path / "own"
    sim_cell.fresh_book(own)  # a folder the twin makes is its own from then on
    _book(own)
    sim_cell.fresh_book(own)
    assert not (own / "traybook.json").exists()


# ---- the controlled stop after a failure of the cell's own code ---------------------------------------

@pytest.fixture(scope="module")
def detector():
    from app.perception.detector import Detector

    return Detector.open(DEFAULT_WEIGHTS)


def test_a_full_disk_mid_tray_ends_in_the_controlled_stop_with_valves_safe(tmp_path, monkeypatch, detector):
    cfg = config.load()
    seen = {}
    close = sim_cell.TwinRun.close

    def watched(self):  # what the twin's I/O node and drives were left with, before the plant goes
        io = self.plant.drives.io
        bits = self.cell.control.valves.io
        seen["cylinder"], seen["belt"] = bool(io.outputs >> bits.cylinder & 1), bool(io.outputs >> bits.belt & 1)
        seen["mode"] = self.cell.loop.status.mode
        close(self)

    monkeypatch.setattr(sim_cell.TwinRun, "close", watched)
    real, calls = traybook.write_atomic, []

    def fill_up(path, data):
        calls.append(path)
        if len(calls) > 2:  # the book of a fresh tray is written; then the disk is full
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        real(path, data)

    monkeypatch.setattr(traybook, "write_atomic", fill_up)
    rep = sim_cell.run(cfg, detector, sim_cell.SimConfig(cuttings=2, seed=3, unfit=0.0), tmp_path / "w",
                       progress=False)
    assert seen == {"cylinder": False, "belt": False, "mode": Mode.FAULTED}
    # The cutting went in; the cell stopped with the cause, and the record says both.
    rec = json.loads((tmp_path / "w" / "traybook.json").read_text())
    assert rec["cells"].count("planted") == 0  # the disk was full: the book on it is the one before
    assert rep["planted"] == 1 and "No space left on device" in rep["fault"]


# ---- the control socket ---------------------------------------------------------------------------------

@pytest.fixture
def server(tmp_path):
    handled = []

    def handle(req):
        handled.append(req["cmd"])
        if req["cmd"] == "bad":
            return {"ok": True, "value": object()}  # a reply that is not JSON: a bug of ours
        return {"ok": True, "cmd": req["cmd"]}

    s = ControlServer(tmp_path / "ctl.sock", "", handle)
    s.start()
    yield s, handled
    s.close()


def _talk(path: Path, payload: bytes, replies: int) -> list[dict]:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as c:
        c.settimeout(5.0)
        c.connect(str(path))
        c.sendall(payload)
        f = c.makefile("rb")
        return [json.loads(f.readline()) for _ in range(replies)]


def test_a_line_over_the_limit_is_refused_whole(server):
    s, handled = server
    long = b'{"cmd": "status", "pad": "' + b"x" * (3 * MAX_LINE) + b'"}\n'
    out = _talk(s.path, long + b'{"cmd": "next"}\n', 2)
    assert out[0]["ok"] is False and "longer" in out[0]["error"]
    assert out[1] == {"ok": True, "cmd": "next"} and handled == ["next"]  # its tail ran as nothing


@pytest.mark.parametrize("line", [b"[" * 50_000 + b"\n", b"\xff\xfe\n", b'{"cmd": 3}\n', b"[]\n"])
def test_hostile_lines_get_an_error_and_the_connection_goes_on(server, line):
    s, handled = server
    out = _talk(s.path, line + b'{"cmd": "after"}\n', 2)
    assert out[0]["ok"] is False
    assert out[1] == {"ok": True, "cmd": "after"}


def test_a_reply_that_is_not_json_is_an_error_not_a_dead_thread(server):
    s, _ = server
    out = _talk(s.path, b'{"cmd": "bad"}\n{"cmd": "after"}\n', 2)
    assert out[0]["ok"] is False and "internal error" in out[0]["error"]
    assert out[1]["ok"] is True and s.alive()


def test_out_of_descriptors_the_socket_recovers(server, monkeypatch):
    s, _ = server
    sock, fails = s._sock, [0]
    real = sock.accept

    class Flaky:  # accept() of a process at its file limit, for a while
        def accept(self):
            if fails[0] < 5:
                fails[0] += 1
                time.sleep(0.01)
                raise OSError(errno.EMFILE, "Too many open files")
            return real()

        def __getattr__(self, name):
            return getattr(sock, name)

    s._sock = Flaky()
    time.sleep(0.8)  # the accept thread picks up the flaky socket at its next timeout
    out = _talk(s.path, b'{"cmd": "status"}\n', 1)
    assert out == [{"ok": True, "cmd": "status"}] and s.alive()


@pytest.mark.parametrize("what", ["folder", "file", "link"])
def test_the_control_socket_never_removes_what_is_not_a_socket(tmp_path, what):
    p = tmp_path / "ctl.sock"
    if what == "folder":
        p.mkdir()
        (p / "keep").write_text("x")
    elif what == "file":
        p.write_text("the line's notes")
    else:
        (tmp_path / "target").write_text("x")
        p.symlink_to(tmp_path / "target")
    with pytest.raises(CtlError, match="not ours to remove"):
        ControlServer(p, "", lambda r: r).start()
    assert p.exists() or p.is_symlink()
    if what == "folder":
        assert (p / "keep").read_text() == "x"


def test_closing_leaves_a_file_put_where_the_socket_was(tmp_path):
    p = tmp_path / "ctl.sock"
    s = ControlServer(p, "", lambda r: r)
    s.start()
    p.unlink()
    p.write_text("someone else's")
    s.close()
    assert p.read_text() == "someone else's"


# ---- one line, never a traceback ----------------------------------------------------------------------

def _files(tmp_path: Path) -> dict[str, Path]:
    bad = tmp_path / "not-utf8.toml"
    bad.write_bytes(b"\xff\xfe[arm]\n")
    deep = tmp_path / "deep.toml"
    deep.write_text("a = " + "[" * 3000 + "]" * 3000 + "\n")
    yaml_bad = tmp_path / "camera.yaml"
    yaml_bad.write_bytes(b"\xff\xfe: 1\n")
    yaml_deep = tmp_path / "deep.yaml"
    yaml_deep.write_text("a: " + "[" * 3000 + "]" * 3000 + "\n")
    return {"bad": bad, "deep": deep, "yaml_bad": yaml_bad, "yaml_deep": yaml_deep}


HOME = ["1.2827", "-1.2632", "0.4714", "0", "0.7917", "2.8535"]


@pytest.mark.parametrize(("argv", "code"), [
    (["config", "check", "{bad}"], 2),
    (["config", "check", "{deep}"], 2),
    (["--config", "{bad}", "run", "--cuttings", "1"], 2),
    (["kin", "urdf", "-o", "{tmp}/missing/sj603a.urdf"], 2),
    (["plan", "--from", ",".join(HOME), "--via", ",".join(HOME), "--via", ",".join(HOME), "--to", ",".join(HOME),
      "--rate", "1e9"], 2),
    (["plan", "--from", ",".join(HOME), "--via", ",".join(HOME), "--via", ",".join(HOME), "--to", ",".join(HOME),
      "--out", "{tmp}/missing/p.csv"], 2),
    (["ctl", "--socket", "{tmp}/none.sock", "--timeout", "-1", "status"], 2),
])
def test_bad_input_gets_one_line_and_no_traceback(tmp_path, capsys, argv, code):
    f = _files(tmp_path)
    argv = [a.format(tmp=tmp_path, **f) for a in argv]
    assert main(argv) == code
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in err[0], err


@pytest.mark.parametrize("which", ["yaml_bad", "yaml_deep"])
def test_a_calibration_file_that_is_not_text_or_nests_too_deep_is_one_line(tmp_path, which):
    from app import calibration
    from app.calibration import CalibrationError

    with pytest.raises(CalibrationError) as e:
        calibration.load_camera(_files(tmp_path)[which])
    assert "\n" not in str(e.value)


def test_an_impossible_calibration_record_is_refused(tmp_path):
    import shutil

    import yaml

    from app import calibration
    from calib.check import verify

    cam, he = tmp_path / "camera.yaml", tmp_path / "handeye.yaml"
    shutil.copy(calibration.DEFAULT_CAMERA, cam)
    d = yaml.safe_load(calibration.DEFAULT_HANDEYE.read_text())
    d["calibration"]["predicted_grasp_error_m"] = -0.001
    he.write_text(yaml.safe_dump(d))
    v = verify(cam, he)
    assert not v.ok and any("not a length" in r for r in v.reasons)


# ---- config check says ok only when the cell will run --------------------------------------------------

@pytest.mark.parametrize(("old", "new", "key"), [
    ("height = 0.200", "height = 1e300", "<cell>"),  # a belt no cutting lies on within reach
    ("xyz = [0.0, 0.0, 0.100]", "xyz = [0.0, 0.0, -0.300]", "<cell>"),  # a tool offset far behind the flange
    ("origin = [0.36, -0.21, 0.200]", "origin = [5.0, -0.21, 0.200]", "<cell>"),  # a tray 5 m away
    ("push_stroke = 0.030", "push_stroke = 5.0", "<cell>"),
    ("rows = 4", "rows = 2000", "tray.rows"),
    ("  [0.0, 0.272, 0.0, 0.0],", "  [0.0, 0.0, 0.0, 0.0],", "<cell>"),  # an MD-H table with a2 = 0
    ("pick_x = [0.08, 0.28]", "pick_x = [1.5, 1.8]", "belt.pick_x"),  # would run for ever doing nothing
    ("speed = 0.10", "speed = 0.9", "belt.speed"),  # a belt faster than the arm: likewise
    ("margin = 0.003", "margin = 0.001", "gripper.margin"),  # jaws narrower than a target is known
    ("yaw_tolerance_deg = 20.0", "yaw_tolerance_deg = 5.0", "gripper.yaw_tolerance_deg"),
])
def test_config_check_refuses_what_would_not_run(tmp_path, capsys, old, new, key):
    text = config.DEFAULT_PATH.read_text()
    assert old in text
    p = tmp_path / "cell.toml"
    p.write_text(text.replace(old, new, 1))
    assert main(["config", "check", str(p)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"key '{key}'" in err[0] and "Traceback" not in err[0], err


def test_config_check_passes_the_shipped_file_and_says_what_it_built(capsys):
    assert main(["config", "check", str(config.DEFAULT_PATH)]) == 0
    out = capsys.readouterr().out
    assert "tray of 32 cells reachable" in out and "pick zone in reach" in out and "stream " in out


def test_training_inputs_that_are_not_text_or_out_of_range_are_one_line(tmp_path, capsys):
    from models import data
    from models.__main__ import main as models_main

    bad = tmp_path / "data.yaml"
    bad.write_bytes(b"\xff\xfe: 1\n")
    assert models_main(["train", "--data", str(bad), "--epochs", "1"]) == 2
    assert "not UTF-8" in capsys.readouterr().err
    labels = tmp_path / "a.txt"
    labels.write_bytes(b"\xff 0.5 0.5 0.1 0.1\n")
    with pytest.raises(data.DatasetError, match="not UTF-8"):
        data.read_labels(labels, 1)
    with pytest.raises(SystemExit) as e:
        models_main(["train", "--data", str(bad), "--img", "0"])
    assert e.value.code == 2 and "--img must be" in capsys.readouterr().err


def test_sim_dataset_refuses_a_file_for_its_folder(tmp_path, capsys):
    f = tmp_path / "afile"
    f.write_text("mine")
    assert main(["sim", "dataset", "--out", str(f), "--n", "2"]) == 2
    assert "is a file" in capsys.readouterr().err and f.read_text() == "mine"


def test_a_recording_with_a_record_that_is_not_its_json_is_one_line(tmp_path, capsys):
    from mcap.writer import Writer

    p = tmp_path / "hostile.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start()
        channel = w.register_channel("/recorder/stats", "json", w.register_schema("stats", "jsonschema", b"{}"))
        w.add_message(channel, 1, b"{not json" + b"[" * 10_000, 1)
        w.finish()
    assert main(["record", "info", str(p)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not the JSON" in err[0]


@pytest.mark.parametrize(("key", "value"), [("width_multiple", 1000.0), ("depth_multiple", 50.0), ("nc", 10**6)])
def test_a_weights_file_asking_for_a_huge_network_is_refused_before_it_is_built(tmp_path, key, value):
    import torch

    from models import weights
    from models.yolo import DetectionModel
    from models.yolov5s import CLASS_NAMES, yolov5s

    model = DetectionModel(yolov5s(len(CLASS_NAMES))).eval()
    meta = weights.meta_of(model, CLASS_NAMES, (256, 320), "test")
    p = tmp_path / "huge.pt"
    weights.save(p, model, meta)
    blob = torch.load(p, weights_only=True)
    cfg = json.loads(blob["meta"])
    cfg["cfg"][key] = value
    blob["meta"] = json.dumps(cfg)
    torch.save(blob, p)
    with pytest.raises(weights.WeightsError, match=key):
        weights.load(p)


@pytest.mark.parametrize(("points", "out", "says"), [
    (b"\xff\xfe touched: []\n", "tray.yaml", "not UTF-8"),
    (b"touched: " + b"[" * 3000 + b"]" * 3000 + b"\n", "tray.yaml", "nested deeper"),
    (b"touched: [{cell: [0, 0], q: [0, 0, 0, 0, 0, 0]}]\n", "missing/tray.yaml", "does not exist"),
])
def test_calib_tray_inputs_and_outputs_are_one_line(tmp_path, capsys, points, out, says):
    from calib.__main__ import main as calib_main

    p = tmp_path / "points.yaml"
    p.write_bytes(points)
    assert calib_main(["tray", "--points", str(p), "-o", str(tmp_path / out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in err[0] and says in err[0], err
    assert not (tmp_path / out).exists()


def test_a_failed_boot_on_the_line_closes_the_bus_and_the_camera(tmp_path, monkeypatch, capsys):
    """The line's parts (a bus with no drives on it, a camera) are closed when the drives do not boot."""
    import can

    from app.control import master
    from app.service import hardware

    text = (Path(config.__file__).parent / "cell.toml").read_text()
    text = text.replace('mode = "sim"', 'mode = "hardware"').replace('interface = "socketcan"', 'interface = "virtual"')
    text = text.replace('channel = "can0"', f'channel = "boot-{os.getpid()}"').replace("boot_timeout = 3.0",
                                                                                    "boot_timeout = 0.3")
    cfg = tmp_path / "cell.toml"
    cfg.write_text(text)
    opened: dict[str, object] = {}

    class Camera:
        closed = False

        def read(self, timeout: float = 1.0):
            return None

        def close(self) -> None:
            Camera.closed = True

    def bus(settings):
        opened["bus"] = can.Bus(interface=settings.interface, channel=settings.channel)
        return opened["bus"]

    monkeypatch.setattr(hardware, "open_camera", lambda s, cam: Camera())
    monkeypatch.setattr(master, "open_bus", bus)
    code = main(["--config", str(cfg), "serve", "--socket", str(tmp_path / "s.sock"), "--data-dir",
                 str(tmp_path / "d"), "--recording-dir", str(tmp_path / "r")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and err[-1].startswith("app serve: CAN:"), err
    assert opened["bus"]._is_shutdown and Camera.closed
    assert not (tmp_path / "s.sock").exists() and not (tmp_path / "d" / "traybook.json").exists()
