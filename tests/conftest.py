import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # the Hub is unreachable here: fail at once, not after retries
os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering for the gym envs

import sys
from pathlib import Path

import pytest
import torch

from lerobot_policy_cr.tiny_tokenizer import build_tiny_tokenizer

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


@pytest.fixture(scope="session")
def tokenizer_dir(tmp_path_factory) -> Path:
    """A local tokenizer built by the test session itself (no Hub, no packaged copy)."""
    return build_tiny_tokenizer(tmp_path_factory.mktemp("tokenizer"))


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """A small local LeRobotDataset (examples/make_tiny_dataset.py): (repo_id, root)."""
    sys.path.insert(0, str(EXAMPLES))
    from make_tiny_dataset import REPO_ID, make_dataset

    root = tmp_path_factory.mktemp("dataset") / "cr_tiny"
    make_dataset(root, episodes=4, steps=24)
    return REPO_ID, root
