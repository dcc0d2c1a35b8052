import os

# Forced, not defaulted: a user's HF_HUB_OFFLINE=0 must not send a test (or the CLIs it starts)
# to the real Hub with their token. The Hub is unreachable here anyway: fail at once.
for _offline in ("HF_HUB_OFFLINE", "HF_DATASETS_OFFLINE", "TRANSFORMERS_OFFLINE"):
    os.environ[_offline] = "1"
os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering for the gym envs

from pathlib import Path

import huggingface_hub.constants
import pytest
import torch

from lerobot_policy_cr.tiny_tokenizer import build_tiny_tokenizer

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


huggingface_hub.constants.HF_HUB_OFFLINE = True  # in case a plugin imported it before this file


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


@pytest.fixture(autouse=True)
def _restore_matmul_precision():
    """A compiled policy sets torch's process-wide float32 matmul precision (as π0.5 does): give
    every later test the precision it started with, so exact comparisons stay exact."""
    precision = torch.get_float32_matmul_precision()
    yield
    torch.set_float32_matmul_precision(precision)


@pytest.fixture(scope="session")
def tokenizer_dir(tmp_path_factory) -> Path:
    """A local tokenizer built by the test session itself (no Hub, no packaged copy)."""
    return build_tiny_tokenizer(tmp_path_factory.mktemp("tokenizer"))


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """A small local LeRobotDataset (examples/make_tiny_dataset.py): (repo_id, root)."""
    from examples.make_tiny_dataset import REPO_ID, make_dataset

    root = tmp_path_factory.mktemp("dataset") / "cr_tiny"
    make_dataset(root, episodes=4, steps=24)
    return REPO_ID, root
