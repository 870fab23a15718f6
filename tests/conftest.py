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


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
