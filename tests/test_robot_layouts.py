"""Stock lerobot-train on the HSR and TX-G2 layouts (examples/robot_datasets.py), then inference."""

import re

import pytest
from lerobot.datasets import LeRobotDataset
from lerobot.policies.factory import make_pre_post_processors

from lerobot_policy_cr.check_dataset import describe
from lerobot_policy_cr.modeling_cr import CRPolicy
from tiny import run_cli, tiny_train_flags

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("layout, stride, action_dim", [("hsr", 1, 32), ("tx_g2", 3, 20)])
def test_lerobot_train_and_inference_on_the_robot_layouts(layout, stride, action_dim, tmp_path):
    from examples import robot_datasets

    if layout == "hsr":
        dataset = robot_datasets.make_hsr(tmp_path / "data", image_size=(48, 64), with_extra_keys=True)
    else:
        dataset = robot_datasets.make_tx_g2(tmp_path / "data", image_size=(48, 64))
    log = run_cli(
        "lerobot-train",
        *tiny_train_flags(dataset.repo_id, dataset.root, tmp_path / "train", steps=2),
        "--policy.tokenizer_max_length=96",
        f"--policy.action_stride={stride}",
        "--log_freq=1",
        cwd=tmp_path,
    )
    losses = [float(v) for v in re.findall(r" loss:([0-9.e+-]+)", log)]
    assert len(losses) == 2 and all(0 < v < 100 for v in losses), losses  # finite, no eps-divided dims

    checkpoint = tmp_path / "train" / "checkpoints" / "last" / "pretrained_model"
    policy = CRPolicy.from_pretrained(checkpoint)
    policy.config.out_of_bound_actions = "count"  # trained 2 steps: far outside its data's actions
    preprocessor, postprocessor = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    frame = LeRobotDataset(dataset.repo_id, root=dataset.root)[0]
    batch = {k: v for k, v in frame.items() if k.startswith("observation.")} | {"task": [frame["task"]]}
    actions = postprocessor(policy.predict_action_chunk(preprocessor(batch)))
    assert actions.shape == (1, 16, action_dim) and actions.isfinite().all()
    assert policy.bound_counter.checked == 16  # the checkpoint's bound is on

    report = "\n".join(describe(dataset.meta, policy.config))
    horizon = 16 * stride / dataset.meta.fps
    assert f"{horizon:.2f} s of data" in report
    if layout == "hsr":
        assert actions[..., 11:].eq(0.0).all()  # the zero_k action dims stay exactly zero
        assert list(policy.config.image_features) == ["observation.image.head", "observation.image.hand"]
        assert "action.relative" in report and "observation.wrist_wrench" in report  # listed as unused
    else:
        assert policy.config.action_feature_names == robot_datasets.TX_G2_AXES  # from {"axes": [...]}
        assert "dims [16, 17, 18, 19] have q01 == q99 but vary" in report
        assert len(policy.config.image_features) == 3
