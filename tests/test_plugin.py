import importlib.metadata
import subprocess
import sys

import torch
from lerobot.configs import PreTrainedConfig
from lerobot.datasets import LeRobotDatasetMetadata
from lerobot.policies.factory import get_policy_class, make_policy, make_pre_post_processors

import lerobot_policy_cr
from lerobot_policy_cr.modeling_cr import CRPolicy


def test_distribution_name_is_the_import_name():
    """register_third_party_plugins imports dist.metadata["Name"]: a hyphenated name is never found."""
    names = {d.metadata["Name"] for d in importlib.metadata.distributions()}
    assert "lerobot_policy_cr" in names
    assert lerobot_policy_cr.__name__ == "lerobot_policy_cr"


def test_lerobot_plugin_discovery_imports_the_package_without_error():
    """In a fresh process, as lerobot-train does: a failing import would only be logged."""
    code = (
        "import logging, sys\n"
        "logging.basicConfig(level=logging.INFO, stream=sys.stdout)\n"
        "from lerobot.utils.import_utils import register_third_party_plugins\n"
        "register_third_party_plugins()\n"
        "from lerobot.configs import PreTrainedConfig\n"
        "print('known', 'cr' in PreTrainedConfig.get_known_choices())\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert "Could not import third-party plugin" not in result.stdout + result.stderr
    assert "Imported third-party plugin: lerobot_policy_cr" in result.stdout
    assert "known True" in result.stdout


def test_factory_builds_cr_from_dataset_metadata(tiny_dataset):
    repo_id, root = tiny_dataset
    assert get_policy_class("cr") is CRPolicy
    config = PreTrainedConfig.get_choice_class("cr")(
        paligemma_variant="gemma_tiny",
        action_expert_variant="gemma_tiny",
        image_resolution=(32, 32),
        device="cpu",
    )
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    policy = make_policy(config, ds_meta=meta)
    assert isinstance(policy, CRPolicy)
    assert policy.config.output_features["action"].shape == (2,)
    assert list(policy.config.image_features) == ["observation.images.top"]
    preprocessor, _ = make_pre_post_processors(policy.config, dataset_stats=meta.stats)
    assert type(preprocessor.steps[-2]).__name__ == "CRTokenizerProcessorStep"


def test_action_stride_reads_every_stride_th_frame_of_the_dataset(tiny_dataset):
    from lerobot.datasets import LeRobotDataset
    from lerobot.datasets.factory import resolve_delta_timestamps
    from tiny import tiny_config

    repo_id, root = tiny_dataset
    deltas = resolve_delta_timestamps(
        tiny_config(action_stride=2), LeRobotDatasetMetadata(repo_id, root=root)
    )
    assert deltas["action"][:3] == [0.0, 0.2, 0.4]  # 10 fps, every 2nd frame: H = 16 spans 3.2 s
    strided, frames = (
        LeRobotDataset(repo_id, root=root, delta_timestamps=deltas),
        LeRobotDataset(repo_id, root=root),
    )
    item = strided[0]
    for i in range(12):  # episodes have 24 frames: actions 0, 2, ..., 22, then padding
        assert torch.equal(item["action"][i], frames[2 * i]["action"])
    assert item["action_is_pad"].tolist() == [False] * 12 + [True] * 4
