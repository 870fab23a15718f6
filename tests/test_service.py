"""python -m app serve under a stand-in for systemd: the test's notify socket, SIGTERM, a restart; and ctl."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import pytest

from app import config
from app.cell.traybook import PLANTED, RESERVED, TrayBook
from app.cli import main
from app.service import ctlsocket
from app.service.notify import Notifier

ROOT = Path(__file__).resolve().parents[1]
WATCHDOG_S = 6.0  # WatchdogSec of the stand-in: pings must come at least every 3 s
MID_CUTTING = ("approach", "closing", "transfer", "pushing", "opening")


class NotifyListener:
    """The systemd side of sd_notify: an abstract-namespace datagram socket, every message with its time."""

    def __init__(self) -> None:
        self.name = f"cuttage-test-{uuid.uuid4().hex}"
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind("\0" + self.name)
        self.sock.settimeout(0.2)
        self.messages: list[tuple[float, dict[str, str]]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            fields = dict(line.split("=", 1) for line in data.decode().splitlines() if "=" in line)
            self.messages.append((time.monotonic(), fields))

    def times(self, key: str) -> list[float]:
        return [t for t, m in self.messages if key in m]

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.sock.close()


class Serve:
    def __init__(self, workdir: Path, notify: NotifyListener, *extra: str) -> None:
        self.socket = workdir / "ctl.sock"
        self.data = workdir / "data"
        self.log = workdir / f"serve-{uuid.uuid4().hex[:6]}.log"
        env = {**os.environ, "PYTHONPATH": str(ROOT), "NOTIFY_SOCKET": "@" + notify.name,
               "WATCHDOG_USEC": str(int(WATCHDOG_S * 1e6))}
        env.pop("WATCHDOG_PID", None)
        self._out = open(self.log, "w")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "app", "serve", "--sim", "--socket", str(self.socket), "--data-dir",
             str(self.data), "--recording-dir", str(workdir / "rec"), "--cuttings", "3", "--panel-port", "0", *extra],
            cwd=ROOT, env=env, stdout=self._out, stderr=subprocess.STDOUT)
        self.notify = notify

    def wait_ready(self, timeout: float = 150.0) -> float:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            ready = self.notify.times("READY")
            if ready:
                return ready[0]
            assert self.proc.poll() is None, self.output()
            time.sleep(0.1)
        raise AssertionError("no READY=1\n" + self.output())

    def status(self) -> dict:
        return ctlsocket.request(self.socket, "status")["status"]

    def wait_status(self, predicate, timeout: float) -> dict:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            st = self.status()
            if predicate(st):
                return st
            time.sleep(0.05)
        raise AssertionError(f"status never matched; last {st}\n" + self.output())

    def output(self) -> str:
        self._out.flush()
        return self.log.read_text()

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self._out.close()


def _raw(path: Path, line: bytes) -> dict:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(5)
        s.connect(str(path))
        s.sendall(line)
        return json.loads(s.makefile("rb").readline())


def _max_gap(times: list[float]) -> float:
    return max(b - a for a, b in zip(times, times[1:], strict=False))


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    """A served sim cell: READY, start, SIGTERM in the middle of a cutting, exit."""
    work = tmp_path_factory.mktemp("serve")
    notify = NotifyListener()
    serve = Serve(work, notify)
    try:
        ready = serve.wait_ready()
        assert ctlsocket.request(serve.socket, "start")["ok"]
        mid = serve.wait_status(lambda s: s["phase"] in MID_CUTTING and s["cuttings"]["planted"] >= 1, 240.0)
        t_term = time.monotonic()
        serve.proc.send_signal(signal.SIGTERM)
        code = serve.proc.wait(90)
        yield {"work": work, "notify": notify, "ready": ready, "mid": mid, "t_term": t_term, "code": code,
               "out": serve.output(), "data": serve.data}
    finally:
        serve.close()
        notify.close()


def test_ready_then_a_watchdog_ping_at_least_every_half_the_timeout(first_run):
    pings = [t for t in first_run["notify"].times("WATCHDOG") if t >= first_run["ready"]]
    assert len(pings) >= 5
    assert _max_gap([first_run["ready"], *pings]) <= WATCHDOG_S / 2


def test_sigterm_mid_cutting_exits_0_with_valves_safe_and_the_tray_book_intact(first_run):
    out = first_run["out"]
    assert first_run["code"] == 0, out
    assert any("STOPPING" in m for t, m in first_run["notify"].messages if t >= first_run["t_term"])
    final = json.loads(out.split("INFO service: stopped ", 1)[1].splitlines()[0])
    assert final["valves_safe"] and not final["valves"]["cylinder_extended"] and not final["valves"]["belt_running"]
    assert "recording closed" in out
    book = json.loads((first_run["data"] / "traybook.json").read_text())
    planted_logged = out.count(": planted, cell ")
    assert book["cells"].count(PLANTED) == planted_logged >= 1
    assert RESERVED not in book["cells"]  # the current cutting was finished, not left half-way


def test_a_restart_resumes_the_tray_and_a_hung_loop_stops_the_pings(first_run):
    work = first_run["work"]
    before = TrayBook.open(first_run["data"] / "traybook.json", 32)
    notify = NotifyListener()
    serve = Serve(work, notify)
    try:
        ready = serve.wait_ready()
        st = serve.status()
        assert st["tray"]["id"] == before.tray_id
        assert st["tray"]["planted"] == before.count(PLANTED)
        assert st["tray"]["next_cell"] == before.next_empty() > 0
        # Against a live service: a command it does not know, and one it refuses, both say why.
        assert "unknown command 'jump'" in _raw(serve.socket, b'{"cmd": "jump"}\n')["error"]
        assert "not a JSON line" in _raw(serve.socket, b"start\n")["error"]
        time.sleep(WATCHDOG_S / 2)
        assert notify.times("WATCHDOG")[-1] > ready
        assert _raw(serve.socket, b'{"cmd": "sim-hang-loop"}\n')["ok"]
        t_hang = time.monotonic()
        time.sleep(WATCHDOG_S * 1.25)
        assert serve.proc.poll() is None
        late = [t for t in notify.times("WATCHDOG") if t > t_hang + WATCHDOG_S / 2 + WATCHDOG_S / 4]
        assert late == []
        assert serve.status()["age_s"] > WATCHDOG_S / 2  # ctl still answers, and says the loop is stale
        assert ctlsocket.request(serve.socket, "pause", timeout=10)["ok"] is False
    finally:
        serve.close()
        notify.close()


def test_ctl_refusals_and_unreachable_services_say_why(first_run, tmp_path, capsys):
    # The first run is over: its socket is gone.
    assert main(["ctl", "status", "--socket", str(first_run["work"] / "ctl.sock")]) == 3
    assert "not running" in capsys.readouterr().err
    stale = tmp_path / "stale.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(str(stale))
    s.close()
    assert main(["ctl", "start", "--socket", str(stale)]) == 3
    assert "left from an earlier run" in capsys.readouterr().err
    assert main(["ctl", "jump"]) == 2
    assert "invalid choice: 'jump'" in capsys.readouterr().err


def test_ctl_on_a_socket_without_permission(tmp_path):
    folder = Path(tempfile.mkdtemp(dir="/tmp"))
    folder.chmod(0o755)
    path = folder / "ctl.sock"
    server = ctlsocket.ControlServer(path, "", lambda req: {"ok": True, "status": {}})
    server.start()
    try:
        assert path.stat().st_mode & 0o777 == 0o660
        r, w = os.pipe()
        pid = os.fork()
        if pid == 0:  # the child: someone outside the socket's group
            os.close(r)
            code = 99
            try:
                if os.getuid() == 0:
                    os.setgroups([])
                    os.setgid(65534)
                    os.setuid(65534)
                else:
                    path.chmod(0o600)
                    os.setgid(os.getgid())
                try:
                    ctlsocket.request(path, "status")
                    code = 0
                except ctlsocket.CtlError as e:
                    os.write(w, str(e).encode())
                    code = 3
            finally:
                os._exit(code)
        os.close(w)
        message = os.read(r, 4096).decode()
        _, status = os.waitpid(pid, 0)
        assert os.waitstatus_to_exitcode(status) == 3
        assert message.startswith(f"no permission to use {path}") and "group" in message
    finally:
        server.close()
        path.parent.rmdir()


def test_config_check_passes_the_shipped_file_and_names_a_bad_key(tmp_path, capsys):
    shipped = ROOT / "app" / "cell.toml"
    assert main(["config", "check", str(shipped)]) == 0
    assert "ok: mode sim" in capsys.readouterr().out
    bad = tmp_path / "cell.toml"
    bad.write_text(shipped.read_text().replace('mode = "sim"', 'mode = "maybe"'))
    assert main(["config", "check", str(bad)]) == 2
    assert capsys.readouterr().err.strip() == f"{bad}: key 'service.mode': expected one of sim, hardware, got 'maybe'"
    bad.write_text(shipped.read_text().replace("bitrate = 1000000", "bitrate = -1"))
    assert main(["config", "check", str(bad)]) == 2
    assert "bus.bitrate" in capsys.readouterr().err
    bad.write_text(shipped.read_text().replace('# calibration = "camera.yaml"', 'calibration = "nowhere.yaml"'))
    assert main(["config", "check", str(bad)]) == 2
    assert "nowhere.yaml" in capsys.readouterr().err
    bad.write_text(shipped.read_text().replace('planner = "topp"', 'planner = "fastest"'))
    assert main(["config", "check", str(bad)]) == 2
    assert "motion.planner" in capsys.readouterr().err
    assert main(["config", "check", str(shipped)]) == 0
    assert "a typo" not in capsys.readouterr().err  # every shipped section is read by some part


def test_hardware_mode_without_the_camera_fails_in_one_line(tmp_path):
    cfg = tmp_path / "cell.toml"
    text = (ROOT / "app" / "cell.toml").read_text().replace('mode = "sim"', 'mode = "hardware"')
    cfg.write_text(text.replace('colour_device = "/dev/video0"', 'colour_device = "/dev/nonexistent-video"'))
    r = subprocess.run([sys.executable, "-m", "app", "--config", str(cfg), "serve", "--socket",
                        str(tmp_path / "s.sock"), "--data-dir", str(tmp_path / "d"), "--recording-dir",
                        str(tmp_path / "r")], cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)},
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1
    assert "Traceback" not in r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("app serve: camera") and "/dev/nonexistent-video" in last


def test_notifier_reaches_abstract_and_path_sockets(tmp_path):
    listener = NotifyListener()
    try:
        assert Notifier("@" + listener.name).ready("idle")
        path = tmp_path / "notify"
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
            s.bind(str(path))
            assert Notifier(str(path)).watchdog()
            assert s.recv(100) == b"WATCHDOG=1"
        end = time.monotonic() + 5
        while not listener.messages and time.monotonic() < end:
            time.sleep(0.01)
        assert listener.messages[0][1]["READY"] == "1" and listener.messages[0][1]["STATUS"] == "idle"
        assert not Notifier("").send(READY="1")  # not under systemd: nothing to tell
    finally:
        listener.close()


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="needs systemd-analyze")
def test_the_units_verify(tmp_path):
    # verify wants ExecStart to exist: the venv's python is /opt/cuttage's on the Jetson, this one here.
    unit = (ROOT / "systemd" / "cuttage.service").read_text()
    assert "/opt/cuttage/.venv/bin/python " in unit
    (tmp_path / "cuttage.service").write_text(unit.replace("/opt/cuttage/.venv/bin/python", sys.executable))
    shutil.copy(ROOT / "systemd" / "cuttage-can0.service", tmp_path)
    # The panel's socket as install.sh writes it from the shipped configuration: systemd listens for the service.
    from app.panel import settings as panel_settings

    socket_unit = panel_settings.socket_unit(panel_settings.from_config(config.load()))
    (tmp_path / "cuttage.socket").write_text(socket_unit)
    r = subprocess.run(["systemd-analyze", "verify", str(tmp_path / "cuttage.service"),
                        str(tmp_path / "cuttage-can0.service"), str(tmp_path / "cuttage.socket")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stderr == "", r.stderr
    # The service itself never creates an IP socket, panel or not: its unit keeps the families closed.
    assert "RestrictAddressFamilies=AF_UNIX AF_CAN\nIPAddressDeny=any\n" in unit
