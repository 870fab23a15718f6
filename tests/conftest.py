import contextlib
import os

import numpy as np
import pytest

from app import config
from app.kinematics.model import ArmModel


@pytest.fixture(scope="session")
def cfg() -> config.CellConfig:
    return config.load()


@pytest.fixture(scope="session")
def arm(cfg) -> ArmModel:
    return ArmModel.from_config(cfg)


def need_core() -> None:
    """The real-time core must be built and current: a failure under CI=true, elsewhere a skip (as the kernels)."""
    from app.control import rtcore

    why = rtcore.why_not()
    if why is None:
        return
    if os.environ.get("CI") == "true":
        pytest.fail(f"CI=true: the real-time core must run: {why}")
    pytest.skip(f"no real-time core: {why}")


@pytest.fixture
def core_built() -> None:
    need_core()


@pytest.fixture
def remote(cfg):
    """The real-time core streaming to the simulated drives in their own process, as on the line: (settings,
    drives, loop, clock). A shared, loaded machine may stall a whole virtual CPU for some ms: deadlines are not
    counted, the drives' SYNC watchdog is long; everything else (heartbeat, following error, the guard, EMCY) is
    the line's."""
    import dataclasses

    from app.control.clock import MonotonicClock
    from app.control.loop import Mode
    from app.control.settings import ControlSettings
    from app.control.stream import open_stream
    from app.sim.drives import DrivesProcess

    need_core()
    settings = ControlSettings.from_config(cfg)
    s = dataclasses.replace(settings, rt_core="c", max_missed_deadlines=10**6, feedback_timeout=50,
                            bus=dataclasses.replace(settings.bus, heartbeat_timeout=0.2))
    drives = DrivesProcess(s, cfg.arm.home, realtime_priority=40, sync_watchdog=250)
    clock = MonotonicClock()
    try:
        master, loop = open_stream(s, drives.bus, clock)
        loop.start()
        loop.enable()
        loop.wait_for(lambda st: st.mode is Mode.HOLDING, 3.0)
    except BaseException:
        drives.close()
        raise
    yield s, drives, loop, clock
    loop.close()
    drives.close()


@pytest.fixture(scope="session")
def recorded_twin():
    """A context for a twin run recorded as the cell records (the shipped weights' and calibration's names in it):
    `with recorded_twin(cfg, path, detector, sim_config, work) as run:` the caller starts and steps it; the run
    and the recording are closed whatever happens."""
    from app import calibration, cli
    from app.record.recorder import for_cell
    from app.sim import cell as sim_cell

    @contextlib.contextmanager
    def make(cfg, path, detector, sc, work):
        rec = for_cell(path, cfg, cli.DEFAULT_WEIGHTS, calibration.DEFAULT_CAMERA, calibration.DEFAULT_HANDEYE)
        run = sim_cell.TwinRun(cfg, detector, sc, work, sink=rec)
        try:
            yield run
        finally:
            run.close()
            rec.close()

    return make


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture(autouse=True)
def _root_logging_restored():
    """A command run in-process (serve, run) sets up logging on the stdout pytest captured for that test; the
    handlers it leaves would write to a closed file from the threads of later tests."""
    import logging

    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    root.handlers[:] = handlers
    root.setLevel(level)


@pytest.fixture
def lay_short_first():
    """Make the first cutting to reach the pick zone of a twin's world short (laid by its petiole where it lay, the
    twin's truth saying so); returns it as it was."""
    import math
    from dataclasses import replace

    from app.sim import cuttings

    def lay(world):
        first = max(world.on_belt, key=lambda p: p.petiole(0.0)[0])
        short = cuttings.sample(np.random.default_rng(1), "short")
        pet = first.petiole(0.0)
        world.on_belt[world.on_belt.index(first)] = replace(
            first, cutting=short, x=float(pet[0] - short.petiole_u * math.cos(first.heading)),
            y=float(pet[1] - short.petiole_u * math.sin(first.heading)))
        world.unfit[first.ident] = "short"
        return first

    return lay
