"""The operator's panel over HTTP and its push, with aiohttp's test client, on the service that ships (the
twin's lockstep cell under app.service.runtime.Service): every command, every refusal, a login beyond this
machine, bad requests, a client too slow to read, the live view."""

from __future__ import annotations

import argparse
import asyncio
import json
import socket
import threading
import time
from dataclasses import replace

import numpy as np
import pytest
from aiohttp.test_utils import TestClient, TestServer

from app import calibration, config
from app.control.supervisor import Fault, FaultKind
from app.panel import settings as panel_settings
from app.panel.auth import check_password, hash_password
from app.panel.camera import attach
from app.panel.server import PanelError, PanelServer, build_app
from app.panel.settings import PanelSettings
from app.record.sink import NullSink
from app.service import commands, operator
from app.service import settings as service_settings
from app.service.runtime import AT_REST, Service
from app.usage import open_detector

PASSWORD = "tray-of-32"


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """The served sim cell (the composition `serve --sim` makes), its service loop on a thread."""
    work = tmp_path_factory.mktemp("panel")
    cfg = config.load()
    s = replace(service_settings.from_config(cfg), mode="sim", data_dir=work / "data",
                recording_dir=work / "rec", socket=work / "ctl.sock")
    camera = calibration.load_camera(s.camera_calibration)
    args = argparse.Namespace(cuttings=3, seed=0, disordered=False, threaded=False)
    cell = commands._compose(cfg, s, None, open_detector(None), NullSink(), camera, args)
    service = Service(cell, s, NullSink())
    view = attach(cell.cell, camera, 5.0, lambda: service._snapshot)
    thread = threading.Thread(target=service.run, daemon=True)
    thread.start()
    yield {"service": service, "cell": cell, "view": view}
    service.request_stop()
    thread.join(60)
    view.close()
    assert not thread.is_alive()


def _status(served) -> dict:
    return served["service"].handle({"cmd": "status"})["status"]


async def _until(client: TestClient, pred, timeout: float = 120.0) -> dict:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        st = await (await client.get("/api/status")).json()
        if pred(st):
            return st
        await asyncio.sleep(0.1)
    raise AssertionError(f"status never matched: {st}")


def _run(served, scenario, settings: PanelSettings | None = None, view=True):
    async def main():
        app = build_app(served["service"].handle, settings or PanelSettings(), served["view"] if view else None)
        async with TestClient(TestServer(app)) as client:
            await scenario(client)

    asyncio.run(main())


def test_every_command_follows_the_rules_of_ctl_and_says_why_it_refuses(served):
    async def scenario(client: TestClient):
        page = await client.get("/")
        assert page.status == 200 and 'id="tray"' in await page.text()
        assert (await client.get("/static/panel.js")).status == 200
        st = await (await client.get("/api/status")).json()
        assert st["state"] == "idle" and st["tray"]["map"] == ["empty"] * 32 and st["tray"]["cols"] == 8
        assert st["allowed"] == ["start", "tray-replaced"]  # what the buttons may offer, by the service's rules

        async def cmd(name: str, csrf: str | None) -> tuple[int, dict]:
            r = await client.post(f"/api/command/{name}", headers={"X-CSRF-Token": csrf} if csrf else {})
            return r.status, await r.json()

        assert (await cmd("start", None))[0] == 401  # no session yet: nothing is commanded
        sess = await (await client.get("/api/session")).json()
        assert sess["logged_in"] and not sess["login_required"]
        csrf = sess["csrf"]
        assert (await cmd("start", None))[0] == 403  # a session without its token: a cross-site post
        assert (await cmd("start", "forged"))[0] == 403
        code, body = await cmd("fly", csrf)
        assert code == 404 and "one of start" in body["error"]
        for name, why in (("reset", "reset applies after a fault"), ("resume", "resume applies when paused"),
                          ("pause", "pause applies when running"), ("stop", "nothing to stop")):
            code, body = await cmd(name, csrf)
            assert code == 409 and not body["ok"] and why in body["error"], (name, body)
        assert await cmd("start", csrf) == (200, {"ok": True, "state": "homing"})
        code, body = await cmd("start", csrf)
        assert code == 409 and "start applies when idle" in body["error"]
        await _until(client, lambda s: s["phase"] not in AT_REST + ("homing",))  # the arm goes for a cutting
        code, body = await cmd("tray-replaced", csrf)
        assert code == 409 and "pause it first" in body["error"]
        assert (await cmd("pause", csrf))[0] == 200
        st = await _until(client, lambda s: s["state"] == "paused" and s["phase"] in AT_REST)
        assert st["hand"] is None and st["cuttings"]["handled"] >= 1  # it finished the cutting it was on
        tray = st["tray"]["id"]
        assert (await cmd("tray-replaced", csrf))[0] == 200
        st = await _until(client, lambda s: s["tray"]["id"] == tray + 1)
        assert st["tray"]["map"] == ["empty"] * 32
        assert (await cmd("resume", csrf))[0] == 200
        assert (await cmd("stop", csrf))[0] == 200
        await _until(client, lambda s: s["state"] == "idle")
        # A fault the operator must clear: its cause in words, reset allowed, start refused until then.
        served["cell"].loop.request_stop("test: a guard opened")
        st = await _until(client, lambda s: s["control"]["fault"] is not None)
        assert "a guard opened" in st["fault_advice"] and "Reset" in st["fault_advice"]
        code, body = await cmd("start", csrf)
        assert code == 409 and "reset first" in body["error"]
        assert (await cmd("reset", csrf))[0] == 200
        st = await _until(client, lambda s: s["control"]["fault"] is None and s["state"] == "idle")
        texts = [e["text"] for e in st["events"]]
        assert "pause" in texts and any(t.startswith("stop refused") for t in texts) and "fault cleared" in texts
        # One source of truth: the panel's status is ctl's.
        assert st["tray"] == _status(served)["tray"]

    _run(served, scenario)


def test_beyond_this_machine_viewing_is_open_and_commands_need_the_password(served):
    ps = PanelSettings(listen="192.168.10.5", password_hash=hash_password(PASSWORD))

    async def scenario(client: TestClient):
        assert (await client.get("/api/status")).status == 200
        sess = await (await client.get("/api/session")).json()
        assert sess == {"login_required": True, "logged_in": False, "csrf": None}
        assert (await client.post("/api/command/start")).status == 401
        r = await client.post("/api/login", data=b"{not json", headers={"Content-Type": "application/json"})
        assert r.status == 400 and "JSON" in (await r.json())["error"]
        assert (await client.post("/api/login", json=["a", "list"])).status == 400
        assert (await client.post("/api/login", json={"password": "guess"})).status == 401
        r = await client.post("/api/login", json={"password": PASSWORD})
        assert r.status == 200
        csrf = (await r.json())["csrf"]
        r = await client.post("/api/command/resume", headers={"X-CSRF-Token": csrf})
        assert r.status == 409 and "resume applies when paused" in (await r.json())["error"]
        assert (await client.post("/api/logout")).status == 200
        assert (await client.post("/api/command/resume", headers={"X-CSRF-Token": csrf})).status == 401

    _run(served, scenario, ps)


def test_the_status_is_pushed_and_a_client_that_never_reads_holds_up_no_one(served):
    async def scenario(client: TestClient):
        # A client that asks for the push and then never reads a byte, with a receive buffer as small as it gets.
        stalled = socket.socket()
        stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1024)
        stalled.connect((client.host, client.port))
        stalled.sendall(b"GET /api/events HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\n"
                        b"Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
                        b"Sec-WebSocket-Version: 13\r\n\r\n")
        live = await client.ws_connect("/api/events")
        got = []
        end = time.monotonic() + 30
        while len(got) < 4 and time.monotonic() < end:
            msg = await live.receive(timeout=10)
            got.append(json.loads(msg.data))
        assert len(got) >= 4 and all("state" in s and "tray" in s for s in got)
        assert len({s["t"] for s in got}) == len(got)  # each a newer state, none repeated
        r = await client.get("/api/status")  # and the rest of the panel still answers
        assert r.status == 200
        stalled.close()
        await live.close()

    _run(served, scenario)


def test_the_live_view_is_encoded_only_while_watched(served):
    view = served["view"]

    async def scenario(client: TestClient):
        assert view.viewers == 0
        before = view.encoded
        await asyncio.sleep(1.0)
        assert view.encoded == before  # nobody watches: nothing is drawn or encoded
        r = await client.get("/api/camera.mjpg")
        assert r.headers["Content-Type"].startswith("multipart/x-mixed-replace")
        buf = b""
        while buf.count(b"\xff\xd9") < 2:  # two whole JPEGs
            chunk = await asyncio.wait_for(r.content.read(65536), 30)
            assert chunk, "the stream ended"
            buf += chunk
        assert buf.startswith(b"--frame\r\nContent-Type: image/jpeg") and b"\xff\xd8" in buf
        r.close()
        end = time.monotonic() + 10
        while view.viewers and time.monotonic() < end:
            await asyncio.sleep(0.1)
        assert view.viewers == 0

    _run(served, scenario)


def test_a_page_of_another_site_or_name_cannot_command_the_cell(served):
    async def scenario(client: TestClient):
        csrf = (await (await client.get("/api/session")).json())["csrf"]
        # DNS rebinding: a page of evil.example whose name now points to 127.0.0.1.
        r = await client.get("/api/session", headers={"Host": "evil.example:8080"})
        assert r.status == 403 and "answers to 127.0.0.1" in (await r.json())["error"]
        r = await client.post("/api/command/resume", headers={"X-CSRF-Token": csrf,
                                                               "Origin": "http://evil.example"})
        assert r.status == 403 and "another site" in (await r.json())["error"]
        host = f"{client.host}:{client.port}"
        r = await client.post("/api/command/resume", headers={"X-CSRF-Token": csrf, "Origin": f"http://{host}"})
        assert r.status == 409  # its own page: heard, and refused by the cell's rules (not paused)

    _run(served, scenario)


def test_systemd_socket_elsewhere_than_the_configuration_says_is_refused():
    sock = socket.create_server(("127.0.0.1", 0))
    try:
        with pytest.raises(PanelError, match="listens on 127.0.0.1, panel.listen says 10.0.0.5.*install.sh"):
            PanelServer(lambda req: {}, PanelSettings(listen="10.0.0.5", password_hash=hash_password(PASSWORD)),
                        sock=sock)
    finally:
        sock.close()


def test_panel_settings_refuse_what_would_not_run(tmp_path):
    base = (config.DEFAULT_PATH).read_text()

    def load(panel: str):
        p = tmp_path / "cell.toml"
        p.write_text(base.split("[panel]")[0] + "[panel]\n" + panel)
        return panel_settings.from_config(config.load(p))

    assert load('listen = "127.0.0.1"\n') == PanelSettings()
    with pytest.raises(config.ConfigError, match="panel.password_hash.*hash-password"):
        load('listen = "0.0.0.0"\n')
    with pytest.raises(config.ConfigError, match="panel.listen.*an IP address"):
        load('listen = "panel.local"\n')
    with pytest.raises(config.ConfigError, match="panel.password_hash"):
        load('listen = "10.0.0.5"\npassword_hash = "plaintext"\n')
    with pytest.raises(config.ConfigError, match="did you mean 'panel.port'"):
        load('prot = 80\n')
    lan = load(f'listen = "10.0.0.5"\npassword_hash = "{hash_password(PASSWORD)}"\n')
    assert lan.login_required and check_password(PASSWORD, lan.password_hash)
    assert not check_password("tray-of-33", lan.password_hash)
    # systemd listens for the service, and only where the panel says; nothing without a panel.
    assert panel_settings.socket_unit(replace(lan, enabled=False)) == ""
    local = panel_settings.socket_unit(PanelSettings())
    assert "ListenStream=127.0.0.1:8080\n" in local and "IPAddressAllow=localhost\n" in local
    assert "IPAddressDeny=any" in local and "192.168.0.0/16" in panel_settings.socket_unit(lan)
    with pytest.raises(config.ConfigError, match="panel.port"):
        load('port = 0\n')

def test_a_fault_is_said_in_words_an_operator_can_act_on():
    nodes = (1, 2, 3, 4, 5, 6)
    hb = Fault(FaultKind.HEARTBEAT, "node 3: no heartbeat for 120 ms", 10, 0)
    assert operator.fault_advice(hb, nodes).startswith("Joint 3 lost its heartbeat: check the drive's")
    io = Fault(FaultKind.FEEDBACK_LOST, "I/O node 10: no inputs for 5 cycles", 10, 0)
    assert operator.fault_advice(io, nodes).startswith("The I/O node stopped sending its inputs")
    assert operator.fault_advice(Fault(FaultKind.ESTOP, "e-stop pressed", 1, 0)).startswith("The emergency stop")
    assert operator.fault_advice(None) == ""


def test_the_figures_count_a_retried_cutting_once_and_judge_only_what_the_cell_measured():
    from app.cell.values import CuttingRecord

    cfg = config.load()
    incl = np.radians(75)
    recs = [CuttingRecord(1, 0, 0.0, outcome="missed"),
            CuttingRecord(1, 0, 5.0, t_end=9.0, outcome="planted", stem_length_sigma=0.0004, inclination=incl),
            CuttingRecord(2, 1, 1790.0, t_end=1800.0, outcome="planted", stem_length_sigma=0.002, inclination=incl),
            CuttingRecord(3, None, 1800.0, outcome="missed")]
    f = operator.figures(recs, rejected=["too short", "crossed", "too short"], cfg=cfg)  # two stuck in the half hour
    assert f["planted"] == 2 and f["missed_pct"] == pytest.approx(33.3) and f["rejected"] == 3
    assert f["rejected_by_reason"] == {"too short": 2, "crossed": 1}
    assert f["depth_ok_pct"] == 50.0  # the second's length was too uncertain to be sure of its depth
    assert f["upright_pct"] == 100.0 and f["per_hour"] == 4


def test_the_operator_reads_why_a_cutting_was_graded_out(tmp_path, lay_short_first):
    # The first cutting to come is too short: the events say so in words, and the tray's graded-out count names it.
    cfg = config.load()
    s = replace(service_settings.from_config(cfg), mode="sim", data_dir=tmp_path / "data",
                recording_dir=tmp_path / "rec", socket=tmp_path / "ctl.sock")
    args = argparse.Namespace(cuttings=2, seed=3, disordered=False, threaded=False)
    cell = commands._compose(cfg, s, None, open_detector(None), NullSink(),
                             calibration.load_camera(s.camera_calibration), args)
    lay_short_first(cell.plant.world)  # the lockstep twin's world
    service = Service(cell, s, NullSink())
    thread = threading.Thread(target=service.run, daemon=True)
    thread.start()
    try:
        assert service.handle({"cmd": "start"})["ok"]
        end, st = time.monotonic() + 240.0, {}
        while time.monotonic() < end:
            st = service.handle({"cmd": "status"})["status"]
            if any(e["kind"] == "graded" for e in st["events"]):
                break
            time.sleep(0.2)
        graded = [e["text"] for e in st["events"] if e["kind"] == "graded"]
        assert len(graded) == 1 and graded[0].endswith("graded out: too short, into the reject bin"), st["events"]
        assert st["figures"]["tray"]["rejected_by_reason"] == {"too short": 1}
    finally:
        service.request_stop()
        thread.join(60)
    assert not thread.is_alive()
