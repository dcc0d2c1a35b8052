import numpy as np
import pytest
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata
from tiny import tiny_config

from lerobot_policy_cr import CRConfig
from lerobot_policy_cr.check_dataset import describe, main


@pytest.fixture(scope="module")
def odd_dataset(tmp_path_factory):
    """HSR-like quirks: `observation.image.*` keys, a constant-zero dim, dict names, extra keys."""
    features = {
        "observation.image.head": {
            "dtype": "image",
            "shape": (16, 16, 3),
            "names": ["height", "width", "channel"],
        },
        "observation.state": {
            "dtype": "float32",
            "shape": (3,),
            "names": {"axes": ["arm_lift", "zero_1", "head_pan"]},
        },
        "observation.wrench": {"dtype": "float32", "shape": (6,), "names": None},
        "action": {"dtype": "float32", "shape": (3,), "names": {"axes": ["arm_lift", "zero_1", "base_x"]}},
    }
    root = tmp_path_factory.mktemp("odd") / "ds"
    dataset = LeRobotDataset.create("local/odd", fps=30, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for _ in range(2):
        for _ in range(8):
            state = np.array([rng.normal(), 0.0, rng.normal()], dtype=np.float32)
            dataset.add_frame({
                "observation.image.head": rng.integers(0, 255, (16, 16, 3), dtype=np.uint8),
                "observation.state": state, "observation.wrench": rng.normal(size=6).astype(np.float32),
                "action": state.copy(), "task": "pick up the mug",
            })  # fmt: skip
        dataset.save_episode()
    dataset.finalize()
    return dataset


def test_report_names_every_quirk(odd_dataset):
    config = CRConfig(action_stride=3, device="cpu")
    report = "\n".join(describe(odd_dataset.meta, config))
    assert "dataset local/odd: 30 fps, 2 episodes, 16 frames" in report
    assert "observation.image.head: 16x16 image" in report
    assert (
        "observation.state: 3 dims, padded to 32 (max_state_dim); names: arm_lift, zero_1, head_pan" in report
    )
    assert "! not used by CR" in report and "observation.wrench" in report
    assert "action dims constant in the data (returned exactly): [1]" in report
    assert "H=16 actions, stride 3 frame(s): 1.60 s of data; policy rate 10 Hz" in report
    assert "tasks (1): pick up the mug" in report


def test_report_says_how_to_compute_missing_quantiles_and_too_many_dims(odd_dataset):
    meta = odd_dataset.meta
    saved = meta.stats["action"]
    meta.stats["action"] = {k: v for k, v in saved.items() if k not in ("q01", "q99")}
    try:
        report = "\n".join(describe(meta, CRConfig(max_action_dim=2, device="cpu")))
    finally:
        meta.stats["action"] = saved
    assert "! exceeds max_action_dim=2: pass --policy.max_action_dim=3" in report
    assert (
        "! 'action' lacks q01/q99" in report
        and "augment_dataset_quantile_stats --repo-id=local/odd" in report
    )


def test_command_line(odd_dataset, capsys):
    main(["local/odd", "--root", str(odd_dataset.root), "--action-stride", "3"])
    assert "policy rate 10 Hz" in capsys.readouterr().out


def test_a_dataset_without_action_is_a_clear_error():
    config = tiny_config(output_features={"action.relative": PolicyFeature(FeatureType.ACTION, (3,))})
    with pytest.raises(ValueError, match="lacks"):
        config.validate_features()


def test_repair_quantiles_rewrites_the_datasets_stats(tmp_path):
    from examples import robot_datasets

    dataset = robot_datasets.make_tx_g2(tmp_path / "g2", steps=6, image_size=(8, 8))
    before = "\n".join(describe(dataset.meta, CRConfig(device="cpu")))
    assert "dims [16, 17, 18, 19] have q01 == q99 but vary" in before
    main([dataset.repo_id, "--root", str(dataset.root), "--repair-quantiles"])
    after = "\n".join(
        describe(LeRobotDatasetMetadata(dataset.repo_id, root=dataset.root), CRConfig(device="cpu"))
    )
    assert "q01 == q99" not in after
