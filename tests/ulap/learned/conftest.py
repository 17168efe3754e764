"""Session fixtures of the learned-base tests: tiny trained checkpoints (support.py builds them)."""
import pytest

from ulap.learned.train import load_base

from .support import trained_dir


@pytest.fixture(scope="session")
def mlp_checkpoint(tmp_path_factory):
    """A tiny "mlp" base trained on fake demonstrations: (directory, TrainedBase)."""
    return trained_dir(tmp_path_factory.mktemp("base-mlp"), "mlp")


@pytest.fixture(scope="session")
def act_checkpoint(tmp_path_factory):
    return trained_dir(tmp_path_factory.mktemp("base-act"), "act")


@pytest.fixture(scope="session")
def mlp_base(mlp_checkpoint):
    return load_base(mlp_checkpoint[0])
