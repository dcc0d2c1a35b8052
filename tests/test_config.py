import pytest

from lerobot_policy_cr import CRConfig
from lerobot_policy_cr.configuration_cr import PALIGEMMA_TOKENIZER, PALIGEMMA_VOCAB_SIZE
from lerobot_policy_cr.tiny_tokenizer import PACKAGED_TOKENIZER
from tiny import tiny_config


def test_paper_defaults_and_pi05_sizes():
    config = CRConfig()
    assert (config.chunk_size, config.action_chunk_len, config.num_action_chunks) == (16, 4, 4)
    assert (config.num_thought_slots, config.latent_dim) == (2, 128)
    assert (config.verify_weight, config.ema_decay, tuple(config.thought_curriculum_steps)) == (
        0.1,
        0.994,
        (0, 2000),
    )
    assert (config.paligemma_variant, config.action_expert_variant) == ("gemma_2b", "gemma_300m")
    assert (config.tokenizer_name, config.vocab_size) == (PALIGEMMA_TOKENIZER, PALIGEMMA_VOCAB_SIZE)
    assert config.normalization_mapping["STATE"].value == "QUANTILES"
    assert config.normalization_mapping["ACTION"].value == "QUANTILES"
    assert all(
        [
            config.use_gaussian_latent,
            config.use_chunk_causal_mask,
            config.use_thoughts,
            config.use_self_verification,
        ]
    )


def test_tiny_size_defaults_to_packaged_tokenizer():
    config = tiny_config()
    assert config.tokenizer_name == PACKAGED_TOKENIZER
    assert config.vocab_size == 1024


@pytest.mark.parametrize(
    "overrides, message",
    [
        (dict(chunk_size=10, n_action_steps=10, action_chunk_len=4), "not divisible"),
        (dict(n_action_steps=20), "n_action_steps=20 exceeds"),
        (dict(paligemma_variant="gemma_7b"), "paligemma_variant='gemma_7b' is unknown"),
        (dict(action_expert_variant="tiny"), "action_expert_variant='tiny' is unknown"),
        (dict(thought_curriculum_steps=(5, 1)), "0 <= start <= end"),
        (dict(num_thought_slots=0), "use_thoughts=false"),
        (dict(dtype="float16"), "policy.dtype"),
        (
            dict(expert_reads_prefix=False, use_thoughts=False),
            "expert_reads_prefix=false.*use_thoughts=true",
        ),
        (dict(expert_reads_prefix=False, thought_curriculum_steps=(10, 20)), r"starts at step 0 .*\[0,20\]"),
    ],
)
def test_bad_config_is_a_clear_error(overrides, message):
    with pytest.raises(ValueError, match=message):
        tiny_config(**overrides)


def test_action_and_state_dims_beyond_max_are_errors():
    from lerobot.configs.types import FeatureType, PolicyFeature

    config = tiny_config(max_action_dim=2)
    with pytest.raises(ValueError, match="pass --policy.max_action_dim=3"):
        config.validate_features()
    config = tiny_config(max_state_dim=3)
    with pytest.raises(ValueError, match="pass --policy.max_state_dim=4"):
        config.validate_features()
    config = tiny_config(output_features={"action": PolicyFeature(FeatureType.ACTION, (32,))})
    config.validate_features()


def test_curriculum_schedule():
    config = tiny_config(thought_curriculum_steps=(0, 2000), num_thought_slots=2)
    assert [config.active_thought_slots(s) for s in (0, 999, 1000, 1999, 2000, 10**6)] == [1, 1, 2, 2, 2, 2]
    config = tiny_config(thought_curriculum_steps=(100, 400), num_thought_slots=3)
    assert [config.active_thought_slots(s) for s in (0, 99, 100, 199, 200, 300, 399, 400)] == [
        0,
        0,
        1,
        1,
        2,
        3,
        3,
        3,
    ]
    assert tiny_config(thought_curriculum_steps=(0, 0)).active_thought_slots(0) == 2
    assert tiny_config(use_thoughts=False).active_thought_slots(10**6) == 0


def test_action_stride_spaces_the_horizon_in_dataset_frames():
    assert tiny_config().action_delta_indices == list(range(16))
    assert tiny_config(action_stride=3).action_delta_indices == [3 * i for i in range(16)]
    with pytest.raises(ValueError, match="action_stride=0"):
        tiny_config(action_stride=0)


def test_dict_style_action_names_give_joint_names():
    config = tiny_config()
    names = {"axes": ["left_joint_0", "left_gripper", "right_joint_0"]}
    config.set_dataset_feature_metadata({"action": {"dtype": "float32", "shape": (3,), "names": names}})
    assert config.action_feature_names == names["axes"]
    from lerobot.processor import RelativeActionsProcessorStep

    step = RelativeActionsProcessorStep(
        enabled=True, exclude_joints=config.relative_exclude_joints, action_names=config.action_feature_names
    )
    assert step._build_mask(3) == [True, False, True]  # the gripper stays absolute
