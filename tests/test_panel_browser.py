"""The operator's panel in a real browser (Debian's headless Chromium through its chromedriver, by Selenium)
against `serve --sim`: load the page, press Start, see the tray map fill and the counters move, press Pause
and see it pause after the cutting in hand. Screenshots go to the test's output folder and are checked for
what they must show."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
DRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"
# CI sets CUTTAGE_BROWSER_TEST=required (it installs Chromium): there a missing browser fails, never skips.
if not (Path(CHROMIUM).exists() and Path(DRIVER).exists()) and os.environ.get("CUTTAGE_BROWSER_TEST") != "required":
    pytest.skip("needs Debian's chromium and chromium-driver (apt-get install chromium chromium-driver)",
                allow_module_level=True)

from selenium import webdriver  # noqa: E402
from selenium.webdriver.chrome.service import Service as DriverService  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402
from selenium.webdriver.support.ui import WebDriverWait  # noqa: E402

GREEN = np.array([104, 208, 95])  # BGR of a stuck cell (.c-planted, #5fd068)
YELLOW = np.array([64, 192, 240])  # BGR of the paused state's text (#f0c040)


# systemd's socket activation (cuttage.socket), as on the cell: the panel's listening socket as fd 3, LISTEN_PID
# the service's own pid (sd_listen_fds(3)).
ACTIVATE = ("import os, sys; fd = int(sys.argv[1]); os.dup2(fd, 3); fd != 3 and os.close(fd); "
            "os.environ.update(LISTEN_PID=str(os.getpid()), LISTEN_FDS='1', LISTEN_FDNAMES='panel'); "
            "os.execv(sys.executable, [sys.executable, '-m', 'app', *sys.argv[2:]])")


@pytest.fixture(scope="module")
def panel(tmp_path_factory):
    """serve --sim with the panel's socket handed over the way systemd hands it."""
    work = tmp_path_factory.mktemp("browser")
    log = work / "serve.log"
    out = open(log, "w")
    listener = socket.create_server(("127.0.0.1", 0))
    url = f"http://127.0.0.1:{listener.getsockname()[1]}/"
    proc = subprocess.Popen(
        [sys.executable, "-c", ACTIVATE, str(listener.fileno()), "serve", "--sim", "--socket", str(work / "ctl.sock"),
         "--data-dir", str(work / "data"), "--recording-dir", str(work / "rec"), "--cuttings", "6"],
        cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, stdout=out, stderr=subprocess.STDOUT,
        pass_fds=(listener.fileno(),))
    listener.close()  # the service's now
    try:
        end = time.monotonic() + 180
        while "ready:" not in log.read_text():
            assert proc.poll() is None and time.monotonic() < end, log.read_text()
            time.sleep(0.2)
        assert f"panel at {url} (commands from this machine; its socket from systemd)" in log.read_text()
        yield url, work
    finally:
        proc.terminate()
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
        out.close()


@pytest.fixture
def browser(tmp_path):
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--no-first-run",
              "--disable-background-networking", "--disable-component-update", "--disable-sync",
              "--disable-quic", "--window-size=1280,800", f"--user-data-dir={tmp_path / 'profile'}"):
        opts.add_argument(a)
    drv = webdriver.Chrome(service=DriverService(executable_path=DRIVER), options=opts)
    # The panel's 10" touchscreen, whatever the headless window's own chrome takes.
    drv.execute_cdp_cmd("Emulation.setDeviceMetricsOverride",
                        {"width": 1280, "height": 800, "deviceScaleFactor": 1, "mobile": False})
    try:
        yield drv
    finally:
        drv.quit()


def _shot(drv, path: Path) -> np.ndarray:
    drv.save_screenshot(str(path))
    img = cv2.imread(str(path))
    assert img is not None and img.shape[:2] == (800, 1280), (path, None if img is None else img.shape)
    return img


def _region(drv, img: np.ndarray, css: str) -> np.ndarray:
    r = drv.find_element(By.CSS_SELECTOR, css).rect
    scale = img.shape[1] / drv.execute_script("return window.innerWidth")
    x0, y0 = int(r["x"] * scale), int(r["y"] * scale)
    return img[y0:y0 + int(r["height"] * scale), x0:x0 + int(r["width"] * scale)]


def _share(region: np.ndarray, bgr: np.ndarray, tol: int = 30) -> float:
    return float(np.mean(np.all(np.abs(region.astype(int) - bgr) <= tol, axis=2)))


def test_start_fills_the_tray_and_pause_waits_for_the_cutting_in_hand(panel, browser, tmp_path):
    url, _ = panel
    shots = tmp_path / "screenshots"
    shots.mkdir()
    drv = browser
    drv.get(url)
    wait = WebDriverWait(drv, 240, poll_frequency=0.2)
    wait.until(lambda d: d.find_element(By.ID, "state").text.lower().startswith("idle"))
    wait.until(lambda d: len(d.find_elements(By.CSS_SELECTOR, "#tray div")) == 32)
    # The live view shows frames: the image has decoded a picture of the belt.
    wait.until(lambda d: d.execute_script("const i = document.getElementById('camera');"
                                          "return i.complete && i.naturalWidth > 0"))
    img = _shot(drv, shots / "1-idle.png")
    assert _share(_region(drv, img, "#tray"), GREEN) < 0.01  # an empty tray: no stuck cell
    cam = _region(drv, img, "#camera")
    assert cam.std() > 10  # a picture, not a blank box
    assert not drv.find_element(By.ID, "btn-start").get_property("disabled")
    assert drv.find_element(By.ID, "btn-pause").get_property("disabled")

    drv.find_element(By.ID, "btn-start").click()
    wait.until(lambda d: len(d.find_elements(By.CSS_SELECTOR, "#tray div[data-state=planted]")) >= 2)
    wait.until(lambda d: d.find_element(By.ID, "f-shift-planted").text not in ("–", "0", "1"))
    assert drv.find_element(By.CSS_SELECTOR, "#cell-0").get_attribute("data-state") == "planted"
    img = _shot(drv, shots / "2-running.png")
    stuck = len(drv.find_elements(By.CSS_SELECTOR, "#tray div[data-state=planted]"))
    tray = _region(drv, img, "#tray")
    assert _share(tray, GREEN) > 0.4 * stuck / 32  # the stuck cells are drawn green
    assert drv.find_element(By.ID, "f-shift-per_hour").text not in ("–", "")

    # Pause while the arm works on a cutting: it finishes that one (stuck or missed), then rests.
    wait.until(lambda d: any(p in d.find_element(By.ID, "state").text.lower()
                             for p in ("approach", "closing", "transfer", "pushing", "opening")))
    handled_before = drv.execute_script("return last.cuttings.handled")
    drv.find_element(By.ID, "btn-pause").click()
    wait.until(lambda d: d.find_element(By.ID, "state").text.lower().startswith("paused ·")
               and d.execute_script("return ['none', 'wait', 'released'].includes(last.phase)"))
    assert drv.execute_script("return last.cuttings.handled") >= handled_before + 1
    assert drv.execute_script("return last.hand") is None
    events = drv.find_element(By.ID, "events").text
    assert "pause" in events and "cutting" in events
    img = _shot(drv, shots / "3-paused.png")
    assert _share(_region(drv, img, "#state"), YELLOW) > 0.02  # the state in the paused colour
    assert not drv.find_element(By.ID, "btn-resume").get_property("disabled")
    assert not drv.find_element(By.ID, "btn-tray").get_property("disabled")

    # A new tray costs the one in the cell: the panel asks first, and No changes nothing.
    drv.find_element(By.ID, "btn-tray").click()
    assert drv.find_element(By.ID, "confirm").is_displayed()
    _shot(drv, shots / "4-confirm.png")
    drv.find_element(By.ID, "confirm-no").click()
    time.sleep(1.0)
    assert len(drv.find_elements(By.CSS_SELECTOR, "#tray div[data-state=planted]")) >= stuck
    print(f"screenshots in {shots}")
