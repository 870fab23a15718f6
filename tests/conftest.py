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
