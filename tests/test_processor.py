import json

import pytest
import torch
from lerobot.processor import PolicyProcessorPipeline

from lerobot_policy_cr import make_cr_pre_post_processors
from lerobot_policy_cr.modeling_cr import CRPolicy
from lerobot_policy_cr.processor_cr import CRTokenizerProcessorStep
from tiny import ACTION_DIM, CAMERAS, IMAGE, STATE_DIM, tiny_config


def stats():
    def quantiles(dim):
        return {
            "q01": -torch.ones(dim),
            "q99": torch.ones(dim) * 3,
            "min": -torch.ones(dim) * 2,
            "max": torch.ones(dim) * 4,
            "mean": torch.zeros(dim),
            "std": torch.ones(dim),
        }

    return {"observation.state": quantiles(STATE_DIM), "action": quantiles(ACTION_DIM)}


def raw_batch(batch_size=2):
    return {
        **{camera: torch.rand(batch_size, 3, IMAGE, IMAGE) for camera in CAMERAS},
        "observation.state": torch.rand(batch_size, STATE_DIM),
        "action": torch.rand(batch_size, 16, ACTION_DIM),
        "task": ["pick up the yellow bowl from the desk", "press the button"][:batch_size],
    }


def test_pipeline_tokenises_the_state_prompt_and_feeds_the_policy(tokenizer_dir):
    config = tiny_config(tokenizer_name=str(tokenizer_dir), tokenizer_max_length=48)
    preprocessor, postprocessor = make_cr_pre_post_processors(config, stats())
    batch = preprocessor(raw_batch())
    tokens = batch["observation.language.tokens"]
    assert tokens.shape == (2, 48) and tokens[:, 0].eq(2).all()  # <bos>
    assert batch["observation.language.attention_mask"].dtype == torch.bool
    prompt = preprocessor.steps[-2].input_tokenizer.decode(tokens[0], skip_special_tokens=True)
    assert prompt.startswith("Task: pick up the yellow bowl from the desk, State: ")
    policy = CRPolicy(config)
    loss, _ = policy(batch)
    assert torch.isfinite(loss)
    actions = postprocessor(policy.predict_action_chunk(batch))
    assert actions.shape == (2, 16, ACTION_DIM)


def test_quantile_normalisation_maps_q01_q99_to_minus_one_one(tokenizer_dir):
    config = tiny_config(tokenizer_name=str(tokenizer_dir))
    preprocessor, postprocessor = make_cr_pre_post_processors(config, stats())
    batch = raw_batch()
    batch["action"] = torch.tensor([-1.0, 3.0, 1.0]).expand(2, 16, 3).clone()
    normalised = preprocessor(batch)["action"]
    assert torch.allclose(normalised[0, 0], torch.tensor([-1.0, 1.0, 0.0]))
    assert torch.allclose(postprocessor(normalised)[0, 0], torch.tensor([-1.0, 3.0, 1.0]))


def test_save_load_round_trip_with_a_portable_tokenizer_name(tmp_path):
    config = tiny_config(tokenizer_max_length=32, default_task="push the T")  # the packaged tokenizer
    preprocessor, postprocessor = make_cr_pre_post_processors(config, stats())
    preprocessor.save_pretrained(tmp_path)
    postprocessor.save_pretrained(tmp_path)
    saved = (tmp_path / "policy_preprocessor.json").read_text()
    assert '"tokenizer_name": "lerobot_policy_cr:tiny_tokenizer"' in saved
    assert str(tmp_path) not in saved and "site-packages" not in saved
    assert '"default_task": "push the T"' in saved
    loaded = PolicyProcessorPipeline.from_pretrained(tmp_path, config_filename="policy_preprocessor.json")
    batch = raw_batch()
    a, b = preprocessor(dict(batch)), loaded(dict(batch))
    for key in (
        "observation.language.tokens",
        "observation.language.attention_mask",
        "action",
        "observation.state",
    ):
        assert torch.equal(a[key], b[key])
    steps = json.loads(saved)["steps"]
    assert [s["registry_name"] for s in steps][-3:-1] == [
        "cr_prepare_state_tokenizer_processor_step",
        "cr_tokenizer_processor",
    ]


@pytest.mark.parametrize(
    "drop, message",
    [("observation.state", "needs 'observation.state'"), ("task", "needs a task string")],
)
def test_missing_state_or_task_is_a_clear_error(drop, message, tokenizer_dir):
    preprocessor, _ = make_cr_pre_post_processors(tiny_config(tokenizer_name=str(tokenizer_dir)), stats())
    batch = raw_batch()
    batch.pop(drop)
    with pytest.raises(ValueError, match=message):
        preprocessor(batch)


def test_empty_task_string_is_an_error(tokenizer_dir):
    preprocessor, _ = make_cr_pre_post_processors(tiny_config(tokenizer_name=str(tokenizer_dir)), stats())
    batch = raw_batch()
    batch["task"] = ["", "press the button"]
    with pytest.raises(ValueError, match="needs a task string"):
        preprocessor(batch)


def test_unreachable_hub_tokenizer_says_what_to_pass():
    with pytest.raises(OSError, match="--policy.tokenizer_name=<dir>"):
        CRTokenizerProcessorStep(tokenizer_name="google/paligemma-3b-pt-224")


def test_packaged_tokenizer_covers_the_state_digits_and_unseen_words():
    step = CRTokenizerProcessorStep(tokenizer_name="lerobot_policy_cr:tiny_tokenizer")
    tokenizer = step.input_tokenizer
    assert len(tokenizer) <= tiny_config().vocab_size
    assert all(len(tokenizer(f" {n}", add_special_tokens=False)["input_ids"]) == 1 for n in range(256))
    ids = tokenizer("Task: grab the zebra-striped thingamajig, State: 7 255;\nAction: ")["input_ids"]
    assert tokenizer.unk_token_id not in ids


def test_default_task_stands_in_for_an_empty_instruction(tokenizer_dir):
    config = tiny_config(
        tokenizer_name=str(tokenizer_dir), tokenizer_max_length=48, default_task="push the T"
    )
    preprocessor, _ = make_cr_pre_post_processors(config, stats())
    batch = raw_batch()
    batch["task"] = ["", "press the button"]
    tokens = preprocessor(batch)["observation.language.tokens"]
    decode = preprocessor.steps[-2].input_tokenizer.decode
    assert decode(tokens[0], skip_special_tokens=True).startswith("Task: push the T, State: ")
    assert decode(tokens[1], skip_special_tokens=True).startswith("Task: press the button, State: ")


def test_dataset_constant_action_dims_come_back_exactly(tokenizer_dir):
    action_stats = stats()["action"] | {
        "min": torch.tensor([-2.0, 0.0, -1.0]),
        "max": torch.tensor([4.0, 0.0, 3.0]),
    }
    action_stats |= {"q01": torch.tensor([-1.0, 0.0, -1.0]), "q99": torch.tensor([3.0, 0.0, 3.0])}
    _, postprocessor = make_cr_pre_post_processors(
        tiny_config(tokenizer_name=str(tokenizer_dir)), stats() | {"action": action_stats}
    )
    predicted = torch.randn(2, 16, ACTION_DIM)
    actions = postprocessor(predicted)
    assert actions[..., 1].eq(0.0).all()  # the zero dim is exactly zero, not 0 + (y + 1) * eps / 2
    assert torch.allclose(actions[..., 0], (predicted[..., 0] + 1) * 2 - 1)


def test_constant_dims_step_round_trips(tmp_path, tokenizer_dir):
    action_stats = stats()["action"] | {
        "min": torch.tensor([0.0, 5.0, -1.0]),
        "max": torch.tensor([0.0, 5.0, 3.0]),
    }
    _, postprocessor = make_cr_pre_post_processors(
        tiny_config(tokenizer_name=str(tokenizer_dir)), stats() | {"action": action_stats}
    )
    postprocessor.save_pretrained(tmp_path)
    loaded = PolicyProcessorPipeline.from_pretrained(tmp_path, config_filename="policy_postprocessor.json")
    step = next(s for s in loaded.steps if type(s).__name__ == "ConstantActionDimsProcessorStep")
    assert (step.dims, step.values) == ([0, 1], [0.0, 5.0])


def test_quantiles_of_dims_constant_within_episodes_are_repaired(tokenizer_dir):
    from lerobot_policy_cr.processor_cr import repair_degenerate_quantiles

    action = {
        "q01": torch.tensor([-1.0, 0.1, 0.0]),
        "q99": torch.tensor([1.0, 0.1, 0.0]),
        "min": torch.tensor([-2.0, -0.5, 0.0]),
        "max": torch.tensor([2.0, 0.5, 0.0]),
    }
    repaired = repair_degenerate_quantiles(stats() | {"action": action})["action"]
    assert repaired["q01"].tolist() == [-1.0, -0.5, 0.0] and repaired["q99"].tolist() == [1.0, 0.5, 0.0]
    preprocessor, _ = make_cr_pre_post_processors(
        tiny_config(tokenizer_name=str(tokenizer_dir)), stats() | {"action": action}
    )
    batch = raw_batch()
    batch["action"] = torch.tensor([0.0, 0.5, 0.0]).expand(2, 16, 3).clone()
    assert torch.allclose(preprocessor(batch)["action"][0, 0], torch.tensor([0.0, 1.0, -1.0]))


def test_relative_actions_train_on_offsets_from_the_state_and_act_in_absolute(tokenizer_dir):
    """`use_relative_actions=true` end to end: the policy trains on a - s (normalised), and what
    it predicts comes back as absolute actions, s + the prediction; the gripper-like excluded
    joint stays absolute both ways."""
    config = tiny_config(
        tokenizer_name=str(tokenizer_dir), use_relative_actions=True, relative_exclude_joints=["gripper"]
    )
    config.action_feature_names = ["x", "y", "gripper"]
    preprocessor, postprocessor = make_cr_pre_post_processors(config, stats())
    batch = raw_batch()
    state, action = batch["observation.state"].clone(), batch["action"].clone()
    processed = preprocessor(batch)
    offsets = action.clone()
    offsets[..., :2] -= state[:, None, :2]
    normalise = lambda x: (x + 1) / 4 * 2 - 1  # q01 = -1, q99 = 3  # noqa: E731
    assert torch.allclose(processed["action"], normalise(offsets), atol=1e-6)
    policy = CRPolicy(config)
    loss, _ = policy(processed)
    assert torch.isfinite(loss)
    predicted = policy.predict_action_chunk(processed)
    absolute = postprocessor(predicted)
    expected = (predicted + 1) / 2 * 4 - 1
    expected[..., :2] += state[:, None, :2]
    assert torch.allclose(absolute, expected, atol=1e-5)


def test_the_tokenizer_refuses_a_cut_prompt_when_truncation_is_off():
    """truncation=False (what the policy server sets): a prompt over max_length is an error naming
    its length, not a longer sequence; within it, the tokens are LeRobot's."""
    from lerobot_policy_cr.processor_cr import CRTokenizerProcessorStep

    step = CRTokenizerProcessorStep(tokenizer_name="lerobot_policy_cr:tiny_tokenizer", max_length=16, truncation=False)
    with pytest.raises(ValueError, match=r"a prompt \(task and state\) of \d+ tokens is over the checkpoint's tokenizer_max_length=16"):
        step._tokenize_text(["short", "x " * 40])
    cutting = CRTokenizerProcessorStep(tokenizer_name="lerobot_policy_cr:tiny_tokenizer", max_length=16)
    assert torch.equal(step._tokenize_text("pick it up")["input_ids"], cutting._tokenize_text("pick it up")["input_ids"])
