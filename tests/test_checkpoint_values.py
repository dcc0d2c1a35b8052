"""Checkpoints and datasets whose *values* a stranger (or a corrupted file) chose, each built here from
the files a checkpoint or dataset holds: a checkpoint passes only as what CR writes, and the
action bound it implies holds wherever the policy acts."""

import json
import logging
import math
import os
import re
import shutil
import sys
import threading
import time

import pytest
import torch
from lerobot.processor import AbsoluteActionsProcessorStep, PolicyProcessorPipeline, UnnormalizerProcessorStep
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
from safetensors.torch import load_file, save_file
from tiny import save_checkpoint, tiny_config

from lerobot_policy_cr import check_checkpoint, checkpoints, make_cr_pre_post_processors
from lerobot_policy_cr.action_bound import ActionBound, ActionOutOfBound
from lerobot_policy_cr.configuration_cr import CRConfig
from lerobot_policy_cr.modeling_cr import CRPolicy
from lerobot_policy_cr.policy_server import CRPolicyServer, CRPolicyServerConfig

PRE, POST = "policy_preprocessor.json", "policy_postprocessor.json"
POST_STATE = "policy_postprocessor_step_0_unnormalizer_processor.safetensors"
PRE_STATE = "policy_preprocessor_step_3_normalizer_processor.safetensors"


@pytest.fixture(scope="module")
def genuine(tmp_path_factory):
    directory = tmp_path_factory.mktemp("genuine") / "checkpoint"
    save_checkpoint(directory)
    return directory


def copy_of(genuine, tmp_path, name="checkpoint"):
    copy = tmp_path / name
    shutil.copytree(genuine, copy)
    return copy


def edit_json(checkpoint, name, edit) -> None:
    value = json.loads((checkpoint / name).read_text())
    edit(value)
    (checkpoint / name).write_text(json.dumps(value))


def edit_statistics(checkpoint, files=(PRE_STATE, POST_STATE), drop=(), **values) -> None:
    """Set (or `drop`) statistics in the checkpoint's statistics files, as a corrupted dataset's would be."""
    for name in files:
        tensors = load_file(checkpoint / name)
        for key, value in values.items():
            tensors[key.replace("__", ".")] = torch.full_like(tensors[key.replace("__", ".")], value)
        save_file({k: v for k, v in tensors.items() if k not in drop}, checkpoint / name)


def refusals(checkpoint, **kwargs) -> list[str]:
    return [line for lines in check_checkpoint.report(checkpoint, **kwargs).values() for line in lines]


def refused_everywhere(checkpoint, expected: str) -> None:
    """The checker names it, the policy refuses to load, the server refuses to start."""
    assert any(expected in line for line in refusals(checkpoint)), refusals(checkpoint)
    with pytest.raises(ValueError, match="Refusing to load") as error:
        CRPolicy.from_pretrained(checkpoint)
    assert expected in str(error.value)
    with pytest.raises(ValueError, match="Refusing to load"):
        CRPolicyServer(CRPolicyServerConfig(policy_path=str(checkpoint)))


def test_what_cr_writes_passes(genuine, tmp_path):
    assert check_checkpoint.report(genuine) == {"config.json": [], PRE: [], POST: []}
    relative = tmp_path / "relative"
    save_checkpoint(relative, relative=True)
    assert refusals(relative) == []
    policy = CRPolicy.from_pretrained(genuine)
    assert torch.equal(policy.action_bound.low, torch.full((2,), -10.0 - 0.1 * 20, dtype=torch.float64))
    assert torch.equal(policy.action_bound.high, torch.full((2,), 10.0 + 0.1 * 20, dtype=torch.float64))


# ---------------------------------------------------------------- 1. non-finite statistics
@pytest.mark.parametrize(
    "edit, names",
    [({"action__min": math.nan}, "'action' min is not finite"),
     ({"action__max": math.inf}, "'action' max is not finite"),
     ({"action__q99": math.nan, "drop": ("action.min", "action.max")}, "'action' q99 is not finite"),
     ({"action__min": 5.0, "action__max": -5.0}, "'action' min exceeds max"),
     ({"observation__state__q01": math.nan}, "'observation.state' q01 is not finite")],
    ids=["min nan", "max inf", "q99 nan without min/max", "min over max", "state nan"],
)  # fmt: skip
def test_statistics_that_are_not_finite_or_out_of_order_are_refused(genuine, tmp_path, edit, names):
    """NaN statistics turned the server's bound off (every comparison with NaN is false): 8 actions
    of |a| ~ 1000 sent where the range is ±10."""
    checkpoint = copy_of(genuine, tmp_path)
    edit = dict(edit)
    edit_statistics(checkpoint, drop=edit.pop("drop", ()), **edit)
    refused_everywhere(checkpoint, f"{POST_STATE}: {names}")


def postprocessor_of(stats: dict, mode: str = "MIN_MAX") -> PolicyProcessorPipeline:
    """CR's postprocessor steps, built in code, for a 2-dim action with these statistics."""
    from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature

    unnormalizer = UnnormalizerProcessorStep(
        features={"action": PolicyFeature(FeatureType.ACTION, (2,))},
        norm_map={FeatureType.ACTION: NormalizationMode[mode]},
        stats={"action": {k: torch.tensor(v) for k, v in stats.items()}},
    )
    return PolicyProcessorPipeline(
        steps=[unnormalizer, AbsoluteActionsProcessorStep(enabled=False)],
        to_transition=policy_action_to_transition, to_output=transition_to_policy_action,
    )  # fmt: skip


def test_the_bound_itself_refuses_statistics_that_are_not_finite_naming_the_dim():
    """A postprocessor built in code, past every file check: the bound still will not start."""
    for low, high, message in (([-1.0, math.nan], [1.0, 1.0], "action dim 1 has min nan and max 1.0"),
                               ([-1.0, 2.0], [1.0, 1.0], "action dim 1 has min 2.0 and max 1.0"),
                               ([-1.0, -1.0], [math.inf, 1.0], "action dim 0 has min -1.0 and max inf")):  # fmt: skip
        with pytest.raises(ValueError, match="the.safetensors: " + message):
            ActionBound.of_postprocessor(postprocessor_of({"min": low, "max": high}), 0.1, "the.safetensors")
    with pytest.raises(ValueError, match=r"the.safetensors: the unnormalizer holds no action min/max or q01/q99: the policy cannot bound its actions \(save the processors with the dataset's statistics\)$"):  # fmt: skip
        ActionBound.of_postprocessor(postprocessor_of({"mean": [0.0, 0.0], "std": [1.0, 1.0]}, "MEAN_STD"), 0.1, "the.safetensors")  # fmt: skip
    steps = postprocessor_of({"min": [0.0, 0.0], "max": [1.0, 1.0]}).steps
    for kept in (steps[:1], steps[1:]):
        with pytest.raises(ValueError, match="the.json: no unnormalizer or absolute-actions step: not a CR postprocessor"):
            ActionBound.of_postprocessor(PolicyProcessorPipeline(steps=kept), 0.1, "the.json")


def test_the_bound_is_min_max_widened_by_the_margin_else_q01_q99():
    """min/max 0/2 and -4/4, margin 0.5: [-1, 3] and [-8, 8]; with q01/q99 alone (1/3), margin 0:
    [1, 3]; with both, min/max."""
    bound = ActionBound.of_postprocessor(postprocessor_of({"min": [0.0, -4.0], "max": [2.0, 4.0]}), 0.5)
    assert (bound.low.tolist(), bound.high.tolist()) == ([-1.0, -8.0], [3.0, 8.0])
    quantiles = ActionBound.of_postprocessor(postprocessor_of({"q01": [1.0, 1.0], "q99": [3.0, 3.0]}, "QUANTILES"), 0.0)  # fmt: skip
    assert (quantiles.low.tolist(), quantiles.high.tolist()) == ([1.0, 1.0], [3.0, 3.0])
    both = {"min": [0.0, 0.0], "max": [4.0, 4.0], "q01": [1.0, 1.0], "q99": [3.0, 3.0]}
    assert ActionBound.of_postprocessor(postprocessor_of(both, "QUANTILES"), 0.0).high.tolist() == [4.0, 4.0]
    constant = ActionBound.of_postprocessor(postprocessor_of({"min": [0.0, 1.0], "max": [0.0, 1.0]}), 0.1)
    assert (constant.low.tolist(), constant.high.tolist()) == ([0.0, 1.0], [0.0, 1.0])  # a constant dim is a bound
    # The policy's output y is unnormalised first: a = (y + 1) / 2 (max - min) + min.
    chunk = torch.tensor([[[1.0, 1.0], [2.0, 2.0], [2.5, 0.0], [-2.5, 0.0], [0.0, 3.01]]])
    # a = (2, 4), (3, 8) on the bound, (3.5, 0), (-1.5, 0), (1, 12.04)
    assert bound.outside(chunk).tolist() == [[False, False, True, True, True]]


def test_statistics_have_the_shapes_of_the_features_config_json_declares(genuine, tmp_path):
    """As lerobot-train writes them, camera statistics (3, 1, 1) and counts included; then one of
    the wrong shape, and a key that is no statistic."""
    checkpoint = copy_of(genuine, tmp_path)
    per_dim = {"min": torch.full((2,), -10.0), "max": torch.full((2,), 10.0), "q01": -torch.ones(2), "q99": torch.ones(2), "count": torch.tensor([40])}  # fmt: skip
    camera = {"mean": torch.full((3, 1, 1), 0.5), "std": torch.full((3, 1, 1), 0.2), "count": torch.tensor([40])}
    stats = {"observation.state": per_dim, "action": per_dim, "observation.images.front": camera}
    for pipeline in make_cr_pre_post_processors(CRConfig.from_pretrained(checkpoint), stats):
        pipeline.save_pretrained(checkpoint)
    assert refusals(checkpoint) == []
    for key, tensor, refusal in (
        ("observation.images.front.mean", torch.full((3,), 0.5), "'observation.images.front.mean' has shape (3,); config.json's observation.images.front implies (3, 1, 1)"),  # fmt: skip
        ("action.min", torch.full((3,), -10.0), "'action.min' has shape (3,); config.json's action implies (2,)"),
        ("action.evil", torch.zeros(2), "'action.evil' is not a statistic LeRobot computes (min, max, mean, std, count, q01, q10, q50, q90, q99)"),  # fmt: skip
    ):
        edited = copy_of(checkpoint, tmp_path, key)
        save_file(load_file(edited / POST_STATE) | {key: tensor}, edited / POST_STATE)
        assert f"{POST_STATE}: {refusal}" in refusals(edited), refusals(edited)
    edited = copy_of(checkpoint, tmp_path, "one file's own statistic")  # the files agree with each other
    save_file(load_file(edited / PRE_STATE) | {"action.mean": torch.zeros(2)}, edited / PRE_STATE)
    assert f"{PRE_STATE}: its keys or shapes are not those CR writes with the checkpoint's statistics" in refusals(edited)


def test_a_statistics_file_of_1_mib_is_read_and_one_past_it_is_not(tmp_path):
    path, elements = tmp_path / "stats.safetensors", (1 << 18) - 32
    save_file({"action.min": torch.zeros(elements)}, path)
    elements -= (path.stat().st_size - (1 << 20)) // 4
    save_file({"action.min": torch.zeros(elements)}, path)
    assert path.stat().st_size == 1 << 20
    assert check_checkpoint.read_statistics(str(path), "stats.safetensors")[1] is None
    save_file({"action.min": torch.zeros(elements + 2)}, path)
    assert check_checkpoint.read_statistics(str(path), "stats.safetensors") == (None, "stats.safetensors: over 1048576 bytes: CR's statistics are a few KB")  # fmt: skip


def test_files_past_their_size_or_format_are_refused_by_name(genuine, tmp_path):
    """JSON and statistics files are read only up to 1 MiB, and only as what they claim to be."""
    cap = check_checkpoint.MAX_FILE_BYTES
    for name, content, refusal in (
        (POST_STATE, b"x" * (cap + 1), f"{POST_STATE}: over {cap} bytes: CR's statistics are a few KB"),
        (POST_STATE, b"garbage", f"{POST_STATE}: not a safetensors file (SafetensorError)"),
        (PRE, b" " * (cap + 1), f"{PRE}: over {cap} bytes: CR writes a few KB"),
        (PRE, b"{", f"{PRE}: not readable JSON (JSONDecodeError)"),
        (PRE, b"[" * 100000, f"{PRE}: not readable JSON (RecursionError)"),
    ):
        checkpoint = copy_of(genuine, tmp_path, f"{name}_{len(content)}")
        (checkpoint / name).write_bytes(content)
        assert refusal in refusals(checkpoint), refusals(checkpoint)


# ---------------------------------------------------------------- 2. a processor step's config values
@pytest.mark.parametrize(
    "name, step, field, value",
    [(PRE, 5, "max_length", 8000), (PRE, 4, "max_state_dim", 10**6), (PRE, 3, "eps", 1e9),
     (POST, 1, "dims", [0, 1]), (PRE, 2, "enabled", True), (POST, 3, "device", "cuda")],
    ids=["tokenizer max_length", "state dim", "normalizer eps", "constant dims", "relative", "device"],
)  # fmt: skip
def test_a_step_config_that_is_not_what_cr_writes_for_config_json_is_refused(genuine, tmp_path, name, step, field, value):  # fmt: skip
    """config.json says tokenizer_max_length 32: a tokenizer step of 8000 drove the server past 3 GB."""
    checkpoint = copy_of(genuine, tmp_path)
    edit_json(checkpoint, name, lambda v: v["steps"][step]["config"].update({field: value}))
    refused_everywhere(checkpoint, f"{name}: step {step}")
    assert any(f"'config' differs from what CR writes for config.json in ['{field}']" in line for line in refusals(checkpoint))  # fmt: skip


def test_the_rename_map_is_the_loaders_and_a_step_cr_does_not_write_is_refused(genuine, tmp_path):
    """Every LeRobot loader replaces the rename map with its own --rename_map; nothing else differs."""
    checkpoint = copy_of(genuine, tmp_path)
    edit_json(checkpoint, PRE, lambda v: v["steps"][0]["config"].update({"rename_map": {"a": "b"}}))
    assert refusals(checkpoint) == []
    edit_json(checkpoint, POST, lambda v: v["steps"].insert(1, {"registry_name": "device_processor", "config": {}}))
    assert any("5 steps; CR writes 4" in line for line in refusals(checkpoint))


def test_the_commands_help_says_what_it_checks_and_what_each_argument_is(capsys):
    with pytest.raises(SystemExit) as exit:
        check_checkpoint.main(["--help"])
    out = capsys.readouterr().out
    assert exit.value.code == 0
    assert "\nOne rule: a checkpoint passes when it is what CR writes.\n- Every file read from it" in out  # the module's doc, as written
    for argument, help in (("checkpoint", "a checkpoint directory or a Hub repo id"),
                           ("--resume", "check train_config.json as a resumed run reads it"),
                           ("--tokenizer_name TOKENIZER_NAME", "the tokenizer you trust, where config.json names another than PaliGemma's")):  # fmt: skip
        assert f" {argument} {help} " in " ".join(out.split()) + " ", argument


@pytest.mark.parametrize(
    "name, edit, refusal",
    [(PRE, lambda v: v.update({"comment": "x"}), f"{PRE}: its fields or name are not what CR writes"),
     (PRE, lambda v: v.update({"name": "policy_postprocessor"}), f"{PRE}: its fields or name are not what CR writes"),
     (POST, lambda v: v["steps"][0].update({"state_file": PRE_STATE}), f"{POST}: step 0: 'state_file' is not '{POST_STATE}', the file CR writes"),
     (PRE, lambda v: v["steps"][0]["config"].update({"rename_map": "os.system"}), f"{PRE}: step 0 (rename_observations_processor): 'config' differs from what CR writes for config.json in ['rename_map']"),
     (PRE, lambda v: v["steps"][0]["config"].update({"rename_map": {"a": 1}}), "in ['rename_map']"),
     (PRE, lambda v: v["steps"][5]["config"].update({"chat_template": "x"}), "in ['chat_template']"),
     (PRE, lambda v: v["steps"][6]["config"].pop("float_dtype"), "in ['float_dtype']"),
     (PRE, lambda v: v["steps"][6]["config"].update({"non_blocking": None}), "in ['non_blocking']"),
     (PRE, lambda v: v.update({"steps": 5}), f"{PRE}: not a processor file (a dict with a 'steps' list)"),
     (PRE, lambda v: v.update({"steps": None}), f"{PRE}: not a processor file (a dict with a 'steps' list)"),
     (PRE, lambda v: v["steps"][3].update({"state_file": ".."}), f"{PRE}: 'state_file' is not a plain file name of the checkpoint"),
     (PRE, lambda v: v["steps"][3].update({"state_file": "."}), f"{PRE}: 'state_file' is not a plain file name of the checkpoint"),
     (PRE, lambda v: v["steps"][3].update({"state_file": ""}), f"{PRE}: 'state_file' is not a plain file name of the checkpoint")],
    ids=["a field", "the name", "another state file", "a rename map that is not one", "a rename map to a number", "an extra key",
         "a key CR writes as None", "an extra key as None", "steps a number", "steps None", "state file ..", "state file .", "state file empty"],
)  # fmt: skip
def test_a_processor_file_is_compared_field_by_field(genuine, tmp_path, name, edit, refusal):
    checkpoint = copy_of(genuine, tmp_path)
    edit_json(checkpoint, name, edit)
    assert any(refusal in line for line in refusals(checkpoint)), refusals(checkpoint)


def test_a_processor_file_is_refused_for_each_of_its_state_files(genuine, tmp_path):
    checkpoint = copy_of(genuine, tmp_path)
    edit_json(checkpoint, PRE, lambda v: v["steps"][3].update({"state_file": "../x.safetensors"}))
    edit_json(checkpoint, PRE, lambda v: v["steps"].insert(4, {"registry_name": "normalizer_processor", "state_file": "missing.safetensors"}))  # fmt: skip
    edit_json(checkpoint, PRE, lambda v: v["steps"].insert(5, {"registry_name": "normalizer_processor", "state_file": POST_STATE}))  # fmt: skip
    edit_statistics(checkpoint, files=(POST_STATE,), action__max=math.nan)
    assert check_checkpoint.report(checkpoint)[PRE][:3] == [
        f"{PRE}: 'state_file' is not a plain file name of the checkpoint",
        f"{PRE}: missing.safetensors not found in the checkpoint directory {checkpoint}",
        f"{POST_STATE}: 'action' max is not finite (as float32) at dims [0, 1]",
    ], refusals(checkpoint)
    with pytest.raises(ValueError) as error:
        check_checkpoint.refuse_unsafe(checkpoint)
    assert str(error.value).splitlines()[1:3] == [f"  {line}" for line in refusals(checkpoint)[:2]]
    checkpoint = copy_of(genuine, tmp_path, "list")
    (checkpoint / PRE).write_text("[]")
    assert refusals(checkpoint) == [f"{PRE}: not a processor file (a dict with a 'steps' list)"]
    checkpoint = copy_of(genuine, tmp_path, "unreadable")
    (checkpoint / "a.safetensors").write_bytes(b"junk")
    edit_json(checkpoint, PRE, lambda v: v["steps"][3].update({"state_file": "a.safetensors"}))
    edit_json(checkpoint, PRE, lambda v: v["steps"].insert(4, {"registry_name": "normalizer_processor", "state_file": "model.safetensors"}))  # fmt: skip
    assert check_checkpoint.report(checkpoint)[PRE][:2] == [
        "a.safetensors: not a safetensors file (SafetensorError)",
        f"model.safetensors: over {1 << 20} bytes: CR's statistics are a few KB",  # the tiny model's 1.9 MB
    ]


def test_a_pi05_bases_processors_are_compared_with_pi05s_factory(genuine, tmp_path):
    """Which needs PaliGemma's tokenizer: offline, the checker says what it could not build."""
    from lerobot.policies.pi05.configuration_pi05 import PI05Config

    checkpoint = copy_of(genuine, tmp_path)
    cr = CRConfig.from_pretrained(checkpoint)
    PI05Config(input_features=cr.input_features, output_features=cr.output_features, chunk_size=16, n_action_steps=8)._save_pretrained(checkpoint)  # fmt: skip
    assert check_checkpoint.report(checkpoint)["config.json"] == []
    assert check_checkpoint.report(checkpoint)[PRE][0].startswith(f"{PRE}: cannot build what make_pi05_pre_post_processors writes for config.json, to compare (")  # fmt: skip


def test_first_line_reads_the_cause(tmp_path):
    """What a refusal quotes of an error: the first line of its innermost cause, at most 300 characters."""
    outer, inner = ValueError("outer"), KeyError("inner\nsecond")
    outer.__cause__ = inner
    assert check_checkpoint.first_line(outer) == "'inner\\nsecond'"
    outer.__cause__, outer.__context__ = None, OSError("context")
    assert check_checkpoint.first_line(outer) == "context"
    assert check_checkpoint.first_line(ValueError()) == "ValueError"
    assert check_checkpoint.first_line(ValueError("x" * 400)) == "x" * 300


# ---------------------------------------------------------------- 3. the adapter's rank
def test_an_adapter_rank_its_weights_do_not_hold_is_refused_before_peft_allocates_it(tmp_path):
    """r = 4,000,000 where the weights hold r = 4: from_pretrained passed 3 GB in 10.7 s."""
    pytest.importorskip("peft")
    checkpoint = tmp_path / "lora"
    save_checkpoint(checkpoint, adapter=True)
    assert refusals(checkpoint) == []
    edit_json(checkpoint, "adapter_config.json", lambda v: v.update({"r": 4_000_000}))
    start = time.monotonic()
    refused_everywhere(checkpoint, "'r' is 4000000; adapter_model.safetensors holds LoRA weights of rank [4]")
    assert time.monotonic() - start < 30


def test_a_lora_rank_is_a_positive_int_both_lora_matrices_hold(tmp_path):
    lora = {"peft_type": "LORA", "base_model_name_or_path": "someone/base"}
    weights = tmp_path / "adapter_model.safetensors"
    save_file({"a.lora_A.weight": torch.zeros(1, 4), "a.lora_B.weight": torch.zeros(4, 1)}, weights)
    assert check_checkpoint.rank_refusals(lora | {"r": 1}, str(tmp_path), {}) == []
    for rank in (0, "1", 1.0):
        assert check_checkpoint.rank_refusals(lora | {"r": rank}, str(tmp_path), {}) == ["adapter_config.json: 'r' is not a positive int"]  # fmt: skip
    save_file({"a.lora_A.weight": torch.zeros(1, 4), "a.lora_B.weight": torch.zeros(4, 8)}, weights)
    assert check_checkpoint.rank_refusals(lora | {"r": 1}, str(tmp_path), {}) == [
        "adapter_config.json: 'r' is 1; adapter_model.safetensors holds LoRA weights of rank [1, 8]"
    ]
    weights.write_bytes(b"garbage")
    assert check_checkpoint.rank_refusals(lora | {"r": 1}, str(tmp_path), {})[0].startswith("adapter_model.safetensors: Error while deserializing")  # fmt: skip
    assert check_checkpoint.adapter_refusals({"peft_type": "IA3", "base_model_name_or_path": "someone/base"}, str(tmp_path), {}) == [
        "adapter_config.json: 'peft_type' is 'IA3': CR trains and loads LoRA adapters only"
    ]  # fmt: skip


def test_the_size_check_counts_the_adapter(tmp_path):
    """`refuse_oversized` counts what PEFT would inject, on the meta device."""
    pytest.importorskip("peft")
    from peft import LoraConfig

    checkpoint = tmp_path / "lora"
    save_checkpoint(checkpoint, adapter=True)
    config = CRConfig.from_pretrained(checkpoint)
    files = [str(tmp_path / "base" / "model.safetensors"), str(checkpoint / "adapter_model.safetensors")]
    for rank, refused in ((4, False), (100_000, True)):
        peft_config = LoraConfig(r=rank, target_modules=["action_in_proj"])
        if refused:
            with pytest.raises(ValueError, match="does not belong to these weights"):
                checkpoints.refuse_oversized(CRPolicy, config, {}, files, peft_config)
        else:
            checkpoints.refuse_oversized(CRPolicy, config, {}, files, peft_config)


def test_the_size_check_counts_floating_weights_only(genuine, tmp_path):
    """A bool tensor of N bytes counted as N elements bought 8 N bytes of float32 network: a
    vocab_size of 4,000,000 beside 385 MB of bool reached 5 GB before the strict load refused."""
    config = CRConfig.from_pretrained(genuine)
    weights = load_file(genuine / "model.safetensors")
    large = CRConfig.from_pretrained(genuine)
    large.vocab_size = 40_000  # about 8 M elements, where the weights hold 0.5 M
    for name, config, state, refused in (
        ("half", config, {k: v.half() if v.is_floating_point() else v for k, v in weights.items()}, False),
        ("bool", large, {"junk": torch.zeros(2 * 10**7, dtype=torch.bool)}, True),
        ("int8", large, {"junk": torch.zeros(2 * 10**7, dtype=torch.int8)}, True),
    ):
        save_file(state, tmp_path / f"{name}.safetensors")
        if refused:
            with pytest.raises(ValueError, match="does not belong to these weights"):
                checkpoints.refuse_oversized(CRPolicy, config, {}, [str(tmp_path / f"{name}.safetensors")])
        else:
            checkpoints.refuse_oversized(CRPolicy, config, {}, [str(tmp_path / f"{name}.safetensors")])


def test_paligemmas_tokenizer_is_never_a_directory_of_the_working_directory(genuine, tmp_path, monkeypatch):
    """transformers loads a local directory named like a Hub id before the Hub: a checkpoint naming
    PaliGemma's tokenizer, run from a directory holding one of that name, ran the stranger's (a
    pre-tokenizer of 80 backtracking regexes held the first call past 100 s)."""
    from lerobot_policy_cr.configuration_cr import PALIGEMMA_TOKENIZER

    checkpoint = copy_of(genuine, tmp_path)
    edit_json(checkpoint, "config.json", lambda v: v.update({"tokenizer_name": PALIGEMMA_TOKENIZER}))
    (tmp_path / PALIGEMMA_TOKENIZER).mkdir(parents=True)
    monkeypatch.chdir(tmp_path)
    refused_everywhere(checkpoint, f"a directory {PALIGEMMA_TOKENIZER!r} in the working directory would be loaded")
    assert check_checkpoint.tokenizer_refusals(CRConfig.from_pretrained(checkpoint), None) == [
        f"config.json: a directory {PALIGEMMA_TOKENIZER!r} in the working directory would be loaded as "
        "PaliGemma's tokenizer (transformers prefers a local path to the Hub): run from another directory"
    ]
    assert check_checkpoint.tokenizer_refusals(tiny_config(), None) == []  # the packaged tokenizer, not that directory
    long = tiny_config(tokenizer_name="t" * 200)
    assert check_checkpoint.tokenizer_refusals(long, None)[0].startswith(f"config.json: 'tokenizer_name' {'t' * 100!r} is neither")


# ---------------------------------------------------------------- 4. run-time fields
@pytest.mark.parametrize(
    "field, value",
    [("compile_model", True), ("compile_mode", "default"), ("latent_codes_file", "codes.jsonl"),
     ("action_margin", 100.0), ("out_of_bound_actions", "count"),
     ("rtc_config", {"enabled": True, "execution_horizon": 8}),  # lerobot-rollout --inference.type=rtc sets it
     ("pretrained_revision", "1" * 40)],  # LeRobot's CLIs load the checkpoint at this revision
)  # fmt: skip
def test_how_a_run_acts_is_the_command_lines_never_the_checkpoints(genuine, tmp_path, field, value):
    """compile_model in config.json took the server's first call from 0.1 s to 78.7 s."""
    checkpoint = copy_of(genuine, tmp_path)
    edit_json(checkpoint, "config.json", lambda v: v.update({field: value}))
    refused_everywhere(checkpoint, f"config.json: {field!r} is set")
    assert any(f"--policy.{field}=" in line for line in refusals(checkpoint))


def test_cr_writes_the_run_time_fields_at_their_defaults(genuine, tmp_path):
    """A run that compiled and counted writes a checkpoint that passes, and whose loader chooses."""
    policy = CRPolicy.from_pretrained(genuine, config=CRConfig.from_pretrained(genuine))
    policy.config.out_of_bound_actions, policy.config.action_margin = "count", 3.0
    checkpoint = copy_of(genuine, tmp_path)
    policy.save_pretrained(checkpoint)
    written = json.loads((checkpoint / "config.json").read_text())
    assert (written["out_of_bound_actions"], written["action_margin"], written["compile_model"]) == ("refuse", 0.1, False)  # fmt: skip
    assert policy.config.out_of_bound_actions == "count"  # the running policy keeps its own
    assert refusals(checkpoint) == []


# ---------------------------------------------------------------- 5. train_config.json
def run_layout(genuine, tmp_path, policy_fields=None, **train_fields):
    """A lerobot-train run's layout around the genuine checkpoint, with LeRobot's train_config.json."""
    run = tmp_path / "run"
    checkpoint = run / "checkpoints" / "000002" / "pretrained_model"
    shutil.copytree(genuine, checkpoint)
    (run / "checkpoints" / "000002" / "training_state").mkdir()
    for name in ("optimizer_param_groups.json", "training_step.json"):
        (run / "checkpoints" / "000002" / "training_state" / name).write_text("{}")
    policy = json.loads((checkpoint / "config.json").read_text()) | (policy_fields or {})
    train = {"policy": policy, "output_dir": str(run), "batch_size": 4, "num_workers": 0} | train_fields
    (checkpoint / "train_config.json").write_text(json.dumps(train))
    return run, checkpoint


def test_a_resumed_train_config_is_checked_as_config_json_is(genuine, tmp_path, monkeypatch):
    run, checkpoint = run_layout(genuine, tmp_path)
    assert refusals(checkpoint, resuming=True) == []
    edit_json(checkpoint, "train_config.json", lambda v: v["policy"].update({"chunk_size": 100000}))
    assert any("train_config.json: policy: does not decode as CRConfig" in line and "'chunk_size' is not an int from 1 to 1000" in line for line in refusals(checkpoint))  # fmt: skip
    with pytest.raises(ValueError, match="'chunk_size' is not an int from 1 to 1000"):
        CRConfig(chunk_size=100000, n_action_steps=16)  # what lerobot-train decodes it into, CLI or file
    edit_json(checkpoint, "train_config.json", lambda v: v["policy"].update({"chunk_size": 16, "num_inference_steps": 3}))  # fmt: skip
    assert any("its policy is not the checkpoint's config.json (they differ in ['num_inference_steps'])" in line for line in refusals(checkpoint))  # fmt: skip
    edit_json(checkpoint, "train_config.json", lambda v: v["policy"].update({"num_inference_steps": 10, "latent_codes_file": "codes.jsonl"}))  # fmt: skip
    assert any("'latent_codes_file' names a file the run would write" in line for line in refusals(checkpoint))
    edit_json(checkpoint, "train_config.json", lambda v: v.update({"num_workers": 10**6}))
    assert any("'num_workers' is not an int" in line for line in refusals(checkpoint))
    run, checkpoint = run_layout(genuine, tmp_path / "warm", policy_fields={"pretrained_path": "lerobot/pi05_base"})
    assert refusals(checkpoint, resuming=True) == []  # the base it started from is not what the model is


def test_the_command_checks_a_run_as_resumed_with_resume(genuine, tmp_path, capsys):
    run, checkpoint = run_layout(genuine, tmp_path, output_dir=str(tmp_path / "elsewhere"))
    assert check_checkpoint.main([str(checkpoint)]) == 0  # evaluated, not resumed: output_dir unused
    capsys.readouterr()
    assert check_checkpoint.main([str(checkpoint), "--resume"]) == 1
    lines = capsys.readouterr().out.splitlines()
    assert "train_config.json: REFUSED" in lines
    assert any(line.startswith("  train_config.json: 'output_dir'") for line in lines), lines


@pytest.mark.parametrize(
    "name, edit, refusal",
    [("train_config.json", lambda v: v.clear() or v.update({"steps": 1}), "train_config.json: not LeRobot's train config (a dict with a 'policy' dict)"),
     ("train_config.json", lambda v: v["policy"].pop("default_task"), "they differ in ['default_task']"),
     ("config.json", lambda v: v.pop("default_task"), "they differ in ['default_task']"),
     ("train_config.json", lambda v: v.update({"batch_size": 65537}), "train_config.json: 'batch_size' is not an int from 0 to 65536")],
    ids=["no policy", "a field CR writes as None", "config.json lacks it", "batch_size"],
)  # fmt: skip
def test_a_train_config_is_compared_field_by_field(genuine, tmp_path, name, edit, refusal):
    run, checkpoint = run_layout(genuine, tmp_path)
    edit_json(checkpoint, name, edit)
    assert any(refusal in line for line in refusals(checkpoint, resuming=True)), refusals(checkpoint, resuming=True)


def test_a_train_config_passes_at_its_limits_and_without_a_training_state(genuine, tmp_path):
    run, checkpoint = run_layout(genuine, tmp_path, batch_size=65536, num_workers=256)
    assert refusals(checkpoint, resuming=True) == []
    shutil.rmtree(checkpoint.parent / "training_state")  # lerobot-train names what it lacks
    assert refusals(checkpoint, resuming=True) == []


def test_a_refusal_names_at_most_five_things_in_short(genuine, tmp_path):
    """A file may hold a million keys and names of any length: a refusal stays one short line."""
    run, checkpoint = run_layout(genuine, tmp_path)
    edit_json(checkpoint, "config.json", lambda v: v.update({f"{i}" + "k" * 100: 0 for i in range(6)}))
    os.symlink(genuine / "model.safetensors", checkpoint.parent / "training_state" / ("s" * 200))
    lines = refusals(checkpoint, resuming=True)
    assert f"train_config.json: its policy is not the checkpoint's config.json (they differ in {[f'{i}' + 'k' * 39 for i in range(5)]})" in lines  # fmt: skip
    assert f"training_state/{'s' * 80}: not a regular file (a link, FIFO or device): the resumed run would read it" in lines  # fmt: skip
    lora = {"peft_type": "LORA", "base_model_name_or_path": "someone/base", "r": 1}
    save_file({f"{r}.lora_A.weight": torch.zeros(r, 4) for r in range(1, 8)}, tmp_path / "adapter_model.safetensors")
    assert check_checkpoint.rank_refusals(lora, str(tmp_path), {}) == [
        "adapter_config.json: 'r' is 1; adapter_model.safetensors holds LoRA weights of rank [1, 2, 3, 4, 5]"
    ]
    assert check_checkpoint.peft_refusals(lora | {"peft_type": "X" * 100}) == [f"adapter_config.json: 'peft_type' is {'X' * 40!r}: CR trains and loads LoRA adapters only"]  # fmt: skip
    checkpoint = copy_of(genuine, tmp_path)
    edit_json(checkpoint, PRE, lambda v: v["steps"][6]["config"].update({f"{i}" + "k" * 100: 0 for i in range(6)}))
    tensors = load_file(checkpoint / POST_STATE) | {"action." + "q" * 100: torch.zeros(2)}
    save_file(tensors, checkpoint / POST_STATE)
    lines = refusals(checkpoint)
    assert f"{POST_STATE}: {'action.' + 'q' * 73!r} is not a statistic LeRobot computes ({', '.join(check_checkpoint.STATISTICS)})" in lines, lines  # fmt: skip
    edit_statistics(checkpoint, files=(POST_STATE,), drop=("action." + "q" * 100,))
    assert any(line.endswith(f"'config' differs from what CR writes for config.json in {[f'{i}' + 'k' * 39 for i in range(5)]}") for line in refusals(checkpoint)), refusals(checkpoint)  # fmt: skip


def test_an_adapter_names_modules_by_plain_names_of_at_most_200_characters(tmp_path):
    def adapter(targets) -> dict:
        return {"peft_type": "LORA", "base_model_name_or_path": "someone/base", "target_modules": targets}

    assert check_checkpoint.adapter_refusals(adapter(["q", "q_proj.base", "x" * 200]), str(tmp_path), {}) == []
    for targets in (["x" * 201], [""], ["q_proj|v_proj"]):
        assert check_checkpoint.adapter_refusals(adapter(targets), str(tmp_path), {}), targets
    for base in (None, 5, ""):
        assert check_checkpoint.adapter_refusals(adapter(["q_proj"]) | {"base_model_name_or_path": base}, str(tmp_path), {}) == [
            "adapter_config.json: 'base_model_name_or_path' names no base"
        ]  # fmt: skip
    assert check_checkpoint.adapter_refusals([], str(tmp_path), {}) == ["adapter_config.json: 'base_model_name_or_path' names no base"]  # fmt: skip
    for itself in ("someone/cr-policy/", "someone/cr-policy"):  # a Hub id, with or without the slash
        refused = check_checkpoint.adapter_refusals(adapter(["q_proj"]) | {"base_model_name_or_path": itself}, "someone/cr-policy", {})  # fmt: skip
        assert refused == ["adapter_config.json: 'base_model_name_or_path' names the checkpoint itself"]
    for a, b, same in (("someone/cr", "someone/cr/", True), ("someone/cr/", "someone/cr", True),
                       ("someone/crX", "someone/cr", False), ("someone/cr", "someone/crX", False)):  # fmt: skip
        assert check_checkpoint.same_checkpoint(a, b) == same, (a, b)
    (tmp_path / "cr").mkdir()
    assert check_checkpoint.same_checkpoint(str(tmp_path / "cr"), f"{tmp_path}/./cr/")


def test_a_resumed_run_writes_only_into_the_run_that_holds_it(genuine, tmp_path, monkeypatch):
    """Its output_dir chose where new checkpoint files were written (any directory)."""
    elsewhere = tmp_path / "elsewhere"
    run, checkpoint = run_layout(genuine, tmp_path, output_dir=str(elsewhere))
    assert refusals(checkpoint) == []  # evaluated, its output_dir is never used
    check_checkpoint.refuse_unsafe(checkpoint)  # as the policy server checks it
    assert any(f"'output_dir' is not {run}" in line for line in refusals(checkpoint, resuming=True))
    monkeypatch.setattr(sys, "argv", ["lerobot-train", "--resume=true", f"--config_path={checkpoint}/train_config.json"])  # fmt: skip
    with pytest.raises(ValueError, match="'output_dir' is not"):
        CRPolicy.from_pretrained(checkpoint)
    state = checkpoint.parent / "training_state" / "rng_state.safetensors"
    os.symlink(genuine / "model.safetensors", state)
    assert any("training_state/rng_state.safetensors: not a regular file" in line for line in refusals(checkpoint, resuming=True))  # fmt: skip


# ---------------------------------------------------------------- 6. state files are regular files inside
def test_a_statistics_file_that_links_out_of_the_checkpoint_is_refused(genuine, tmp_path):
    """A link to a foreign file gave a bound of ±12,000."""
    foreign = copy_of(genuine, tmp_path, "foreign")
    edit_statistics(foreign, action__min=-10_000.0, action__max=10_000.0)
    checkpoint = copy_of(genuine, tmp_path)
    (checkpoint / POST_STATE).unlink()
    os.symlink(foreign / POST_STATE, checkpoint / POST_STATE)
    refused_everywhere(checkpoint, f"{POST_STATE} is a symlink")


@pytest.mark.parametrize("name", [POST_STATE, "model.safetensors", "config.json", PRE])
def test_a_fifo_in_a_checkpoint_is_refused_without_opening_it(genuine, tmp_path, name):
    """Opening a FIFO blocks until a writer comes: server start and lerobot-eval hung."""
    checkpoint = copy_of(genuine, tmp_path)
    (checkpoint / name).unlink()
    os.mkfifo(checkpoint / name)
    outcome = {}

    def load():
        try:
            CRPolicy.from_pretrained(checkpoint)
        except ValueError as error:
            outcome["error"] = str(error)

    loader = threading.Thread(target=load, daemon=True)
    loader.start()
    loader.join(timeout=60)
    if loader.is_alive():  # unblock it: open the FIFO for writing
        with open(checkpoint / name, "w"):
            pass
        pytest.fail(f"loading a checkpoint whose {name} is a FIFO blocked")
    assert f"{name} is a FIFO" in outcome["error"]


# ---------------------------------------------------------------- 7. datasets
@pytest.fixture
def dataset(tmp_path):
    from examples.make_tiny_dataset import REPO_ID, make_dataset

    root = tmp_path / "cr_tiny"
    make_dataset(root, episodes=2, steps=8)
    return REPO_ID, root


def edit_meta(root, name, edit) -> None:
    path = root / "meta" / name
    value = json.loads(path.read_text())
    edit(value)
    path.write_text(json.dumps(value))


@pytest.mark.parametrize(
    "name, edit, line",
    [("stats.json", lambda v: v["action"].update({"min": [float("nan")] * len(v["action"]["min"])}), "! meta/stats.json: 'action' min is not finite (as float32) at dims [0, 1]"),
     ("stats.json", lambda v: v["action"].update({"q01": [1e9] * len(v["action"]["q01"])}), "! meta/stats.json: 'action' q01 exceeds q99"),
     ("stats.json", lambda v: v["observation.state"].update({"max": [1.0] * 7}), "! meta/stats.json: 'observation.state' max has shape (7,); the feature has 2 dims"),
     ("info.json", lambda v: v["features"]["action"].update({"shape": "two"}), "! meta/info.json: feature 'action' 'shape' is not a list of positive ints"),
     ("info.json", lambda v: v["features"]["action"].update({"names": 3}), "! meta/info.json: feature 'action' 'names' is not a list"),
     ("info.json", lambda v: v.update({"fps": "fast"}), "! local/cr_tiny_reach: its meta/ files cannot be read (TypeError"),
     ("stats.json", lambda v: v["action"].update({"max": [1e39] * len(v["action"]["max"])}), "! meta/stats.json: 'action' max is not finite (as float32)"),
     ("info.json", lambda v: v["features"]["observation.images.top"].update({"shape": [32]}), "! meta/info.json: camera 'observation.images.top' 'shape' is not [height, width, channels]"),
     ("info.json", lambda v: v["features"].pop("action"), "! meta/info.json: no 'action' feature: CR needs one")],
    ids=["nan min", "q01 over q99", "stats length", "shape", "names", "fps", "past float32", "camera shape", "no action"],
)  # fmt: skip
def test_check_dataset_names_each_malformed_field_in_one_line(dataset, capsys, name, edit, line):
    from lerobot_policy_cr.check_dataset import main

    repo_id, root = dataset
    assert main([repo_id, "--root", str(root)]) == 0
    capsys.readouterr()
    edit_meta(root, name, edit)
    assert main([repo_id, "--root", str(root)]) == 1
    err = capsys.readouterr().err
    assert any(printed.startswith(line) for printed in err.splitlines()), err
    assert "Traceback" not in err and len(err.splitlines()) <= 3


def test_check_dataset_says_in_one_line_when_meta_cannot_be_read(dataset, capsys):
    from lerobot_policy_cr.check_dataset import main

    repo_id, root = dataset
    (root / "meta" / "info.json").write_text("{not json")
    assert main([repo_id, "--root", str(root)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"! {repo_id}: its meta/ files cannot be read")


def test_crs_processors_refuse_statistics_that_are_not_finite_naming_the_key():
    stats = {"action": {"min": torch.tensor([0.0, math.nan, 0.0]), "max": torch.ones(3)}}
    with pytest.raises(ValueError, match=r"the dataset's statistics \(meta/stats.json\): 'action' min is not finite \(as float32\) at dims \[1\]"):  # fmt: skip
        make_cr_pre_post_processors(tiny_config(), stats)


# ---------------------------------------------------------------- the bound goes with the policy
def test_a_loaded_policy_refuses_a_chunk_outside_its_bound_or_counts_it(tmp_path, caplog, monkeypatch):
    """An action projection biased by 1e3 (the range is ±10): `select_action` raises, so no caller
    (lerobot-eval, lerobot-rollout sync or RTC, the server) gets it; with "count" it passes, counted."""
    checkpoint = tmp_path / "biased"
    save_checkpoint(checkpoint, action_bias=1e3)
    batch = serving_batch(checkpoint)
    policy = CRPolicy.from_pretrained(checkpoint)
    refused = (
        "16 of 16 actions of the chunk are not finite or lie outside the checkpoint's action bound (policy.action_margin): "
        "not returned, so no robot receives them. To evaluate such a policy in simulation, pass "
        "--policy.out_of_bound_actions=count (the chunk acts and the outside actions are counted)"
    )
    with pytest.raises(ActionOutOfBound, match=f"^{re.escape(refused)}$"):
        policy.select_action(batch)
    assert len(policy._action_queue) == 0
    monkeypatch.setattr(sys, "argv", ["lerobot-eval", f"--policy.path={checkpoint}", "--policy.out_of_bound_actions=count"])  # fmt: skip
    config = CRConfig.from_pretrained(checkpoint, cli_overrides=["--out_of_bound_actions=count"])
    policy = CRPolicy.from_pretrained(checkpoint, config=config)  # as lerobot-eval makes it
    with caplog.at_level(logging.WARNING):
        policy.select_action(batch)
        policy.reset()
        policy.select_action(batch)
    assert (policy.bound_counter.outside, policy.bound_counter.checked) == (32, 32)
    counted = "CR: 16 of 16 actions of the chunk are not finite or lie outside the checkpoint's action bound (policy.action_margin) (32 of 32 actions so far)"  # fmt: skip
    assert counted in caplog.messages
    genuine = tmp_path / "genuine"
    save_checkpoint(genuine)
    policy = CRPolicy.from_pretrained(genuine)
    policy.select_action(serving_batch(genuine))  # within its bound
    assert (policy.bound_counter.outside, policy.bound_counter.checked) == (0, 16)  # the whole horizon H


def test_a_policy_that_trains_drops_the_bound_of_the_checkpoint_it_came_from(tmp_path):
    checkpoint = tmp_path / "checkpoint"
    save_checkpoint(checkpoint)
    config = CRConfig.from_pretrained(checkpoint)
    policy = CRPolicy.from_pretrained(checkpoint, config=config)
    assert policy.action_bound is not None
    policy.train()
    batch = serving_batch(checkpoint) | {"action": torch.zeros(1, 16, 2), "action_is_pad": torch.zeros(1, 16, dtype=torch.bool)}  # fmt: skip
    policy.forward(batch)
    assert policy.action_bound is None


def serving_batch(checkpoint) -> dict:
    """One robot observation through the checkpoint's own preprocessor, as every acting path runs it."""
    from lerobot.policies.factory import make_pre_post_processors

    config = CRConfig.from_pretrained(checkpoint)
    preprocessor, _ = make_pre_post_processors(config, pretrained_path=str(checkpoint))
    frame = {
        "observation.images.front": torch.rand(3, 48, 64),
        "observation.state": torch.tensor([0.1, -0.3]),
        "task": "reach",
    }
    return preprocessor(frame)


def test_the_bound_allows_float32_rounding_and_no_more():
    """The slack is 1e-6 (1 + |a|): 1.5e-6 past a bound at 0 is outside, 0.9e-6 is not."""
    bound = ActionBound(torch.zeros(1, dtype=torch.float64), torch.zeros(1, dtype=torch.float64), lambda a: a)
    chunk = torch.tensor([[[1.5e-6], [0.9e-6], [-1.5e-6], [-0.9e-6]]])
    assert bound.outside(chunk).tolist() == [[True, False, True, False]]


def test_the_bound_of_a_checkpoint_names_its_file(tmp_path):
    """Past every file check (the bound built straight from a checkpoint with NaN statistics)."""
    checkpoint = tmp_path / "checkpoint"
    save_checkpoint(checkpoint)
    edit_statistics(checkpoint, files=(POST_STATE,), action__min=math.nan)
    with pytest.raises(ValueError, match=f"^{checkpoint}/{POST}: action dim 0 has min nan and max 10.0"):
        ActionBound.of_checkpoint(checkpoint, 0.1)


def hub_cache(checkpoint, cache, absent=(), revision="1" * 40) -> dict:
    """`checkpoint` as a commit (`revision`, then the repo's main) of the Hub repo someone/cr-policy
    in the Hub cache `cache`, the files `absent` recorded as missing: the hub kwargs of a command
    line that names the cache and the revision."""
    repo = cache / "models--someone--cr-policy"
    shutil.copytree(checkpoint, repo / "snapshots" / revision)
    (repo / "refs").mkdir(exist_ok=True)
    (repo / "refs" / "main").write_text(revision)
    (repo / ".no_exist" / revision).mkdir(parents=True)
    for name in absent:
        (repo / ".no_exist" / revision / name).touch()
    return {"cache_dir": str(cache), "revision": revision, "local_files_only": True}


def test_a_hub_checkpoint_holds_its_bound(tmp_path):
    """A repo in a Hub cache of the command line's (--policy.pretrained_revision, a cache_dir)."""
    save_checkpoint(tmp_path / "checkpoint")
    absent = ("adapter_config.json", "teacher.safetensors", "train_config.json")
    policy = CRPolicy.from_pretrained("someone/cr-policy", **hub_cache(tmp_path / "checkpoint", tmp_path / "cache", absent))  # fmt: skip
    assert policy.action_bound.high.tolist() == [12.0, 12.0]


def test_a_hub_adapters_rank_is_read_from_the_command_lines_hub_cache(tmp_path):
    (tmp_path / "lora").mkdir()
    save_file({"a.lora_A.weight": torch.zeros(4, 8), "a.lora_B.weight": torch.zeros(8, 4)}, tmp_path / "lora" / "adapter_model.safetensors")  # fmt: skip
    hub_kwargs = hub_cache(tmp_path / "lora", tmp_path / "cache")
    lora = {"peft_type": "LORA", "base_model_name_or_path": "someone/base", "target_modules": ["a"]}
    assert check_checkpoint.adapter_refusals(lora | {"r": 4}, "someone/cr-policy", hub_kwargs) == []
    assert check_checkpoint.adapter_refusals(lora | {"r": 5}, "someone/cr-policy", hub_kwargs) == [
        "adapter_config.json: 'r' is 5; adapter_model.safetensors holds LoRA weights of rank [4]"
    ]


def test_the_bound_measures_a_relative_action_as_its_statistics_do(tmp_path):
    """Relative actions are bounded before the postprocessor adds the state back. With q01/q99 =
    -1/1 (QUANTILES: a = (y + 1) / 2 (q99 - q01) + q01 = y) and min/max = -10/10, margin 0.1:
    the bound is [-12, 12] on the policy's output itself, with float32 rounding allowed."""
    checkpoint = tmp_path / "relative"
    save_checkpoint(checkpoint, relative=True)
    bound = ActionBound.of_checkpoint(checkpoint, 0.1)
    assert not any(isinstance(step, AbsoluteActionsProcessorStep) for step in bound.to_statistics_space.steps)
    chunk = torch.tensor([[[12.0, -12.0], [12.0 + 1e-5, 0.0], [12.1, 0.0], [0.0, math.nan], [0.0, -math.inf]]])
    assert bound.outside(chunk).tolist() == [[False, False, True, True, True]]


# ---------------------------------------------------------------- 8. what an independent attacker found
@pytest.mark.parametrize(
    "fields, refusal",
    [({"empty_cameras": 2500}, "'empty_cameras' is not an int from 0 to 16"),
     ({"image_resolution": [448, 448], "empty_cameras": 4, "tokenizer_max_length": 2048},
      "one call has 5968 prefix tokens (cameras x image patches + tokenizer_max_length): at most 4096"),
     ({"chunk_size": 1000, "n_action_steps": 1000, "action_chunk_len": 1000, "num_inference_steps": 100},
      "one call has 100000 denoised tokens (num_inference_steps x chunk_size): at most 2000")],
    ids=["2500 empty cameras (3.2 GB)", "prefix", "100 steps x 1000 actions (104 s)"],
)  # fmt: skip
def test_one_calls_lengths_are_bounded_together(genuine, tmp_path, fields, refusal):
    """Each field within its own limit, their product not: 2500 empty cameras took 3.2 GB at the
    first call, and 100 denoising steps of a 1000-action chunk over a 3072-token prefix 104 s of
    CPU, from a 2 MB checkpoint. Tiny patches are 16 px: 448 px is 28 x 28 = 784 per camera (the
    front camera and 4 empty ones) + 2048."""
    checkpoint = copy_of(genuine, tmp_path)
    edit_json(checkpoint, "config.json", lambda v: v.update(fields))
    refused_everywhere(checkpoint, refusal)


def test_a_tokenizer_outside_the_checkpoint_is_the_command_lines(genuine, tmp_path, monkeypatch):
    """A tokenizer whose pre-tokenizer regexes backtrack ran 67 s of CPU on every call; a checkpoint
    may name PaliGemma's or the packaged tokenizer only, any other the command line trusts."""
    from lerobot_policy_cr.tiny_tokenizer import load_tokenizer

    tokenizer = tmp_path / "tokenizer"
    load_tokenizer("lerobot_policy_cr:tiny_tokenizer").save_pretrained(tokenizer)
    checkpoint = copy_of(genuine, tmp_path)
    edit_json(checkpoint, "config.json", lambda v: v.update({"tokenizer_name": str(tokenizer)}))
    edit_json(checkpoint, PRE, lambda v: v["steps"][5]["config"].update({"tokenizer_name": str(tokenizer)}))
    refused_everywhere(checkpoint, f"'tokenizer_name' {str(tokenizer)!r} is neither PaliGemma's nor the packaged tokenizer")
    assert refusals(checkpoint, tokenizer=str(tokenizer)) == []
    assert check_checkpoint.main([str(checkpoint), f"--tokenizer_name={tokenizer}"]) == 0
    monkeypatch.setattr(sys, "argv", ["lerobot-eval", f"--policy.path={checkpoint}", f"--policy.tokenizer_name={tokenizer}"])  # fmt: skip
    assert CRPolicy.from_pretrained(checkpoint).action_bound is not None


def test_statistics_are_checked_as_the_float32_lerobot_normalises_with(genuine, tmp_path):
    """float64 statistics of 1e39 are finite, and inf once LeRobot loads them as float32: the state
    normalised to -1 whatever it was. CR writes float32."""
    checkpoint = copy_of(genuine, tmp_path)
    path = checkpoint / PRE_STATE
    save_file({k: v.double() for k, v in load_file(path).items()}, path)
    refused_everywhere(checkpoint, f"{PRE_STATE}: 'action.max' is torch.float64; LeRobot writes statistics as float32")
    stats = {"action": {"min": [-1.0, -1.0], "max": [1e39, 1.0]}, "observation.state": {"min": [0.0, 0.0], "max": [1.0, 1.0]}}  # fmt: skip
    with pytest.raises(ValueError, match=r"'action' max is not finite \(as float32\) at dims \[0\]"):
        make_cr_pre_post_processors(tiny_config(), stats)


def test_a_checkpoint_without_a_postprocessor_says_it_has_no_bound(tmp_path, caplog):
    """Without policy_postprocessor.json there are no action statistics to bound with: the policy
    says so (LeRobot's tools, which load the file, stop without it; the server refuses to start)."""
    checkpoint = tmp_path / "checkpoint"
    save_checkpoint(checkpoint)
    (checkpoint / POST).unlink()
    (checkpoint / POST_STATE).unlink()
    with caplog.at_level(logging.WARNING):
        policy = CRPolicy.from_pretrained(checkpoint)
    assert policy.action_bound is None and "acts without a bound" in caplog.text
    with pytest.raises(Exception, match=POST):
        CRPolicyServer(CRPolicyServerConfig(policy_path=str(checkpoint)))


# ---------------------------------------------------------------- 9. what the third attacker found
def test_a_run_time_choice_of_a_config_json_cr_did_not_check_is_refused(tmp_path, monkeypatch):
    """LeRobot's CLIs read a Hub repo's config.json at its main revision, then load the checkpoint
    at that file's own `pretrained_revision`: CR checked a genuine older commit and the policy ran
    with main's margin of 100 (a bound of +-2010 for data in +-10), counting, writing latent codes
    outside the checkpoint."""
    from lerobot.configs.policies import PreTrainedConfig

    save_checkpoint(tmp_path / "checkpoint")
    absent = ("adapter_config.json", "teacher.safetensors", "train_config.json")
    old = hub_cache(tmp_path / "checkpoint", tmp_path / "cache", absent)
    main = hub_cache(tmp_path / "checkpoint", tmp_path / "cache", absent, revision="2" * 40)
    attack = {"pretrained_revision": old["revision"], "action_margin": 100.0, "out_of_bound_actions": "count",
              "latent_codes_file": str(tmp_path / "outside" / "codes.jsonl")}  # fmt: skip
    edit_json(tmp_path / "cache" / "models--someone--cr-policy" / "snapshots" / main["revision"], "config.json", lambda v: v.update(attack))  # fmt: skip
    hub = {k: v for k, v in main.items() if k != "revision"}
    monkeypatch.setattr(sys, "argv", ["lerobot-rollout", "--policy.path=someone/cr-policy"])
    config = PreTrainedConfig.from_pretrained("someone/cr-policy", **hub)  # as lerobot-rollout and lerobot-eval do
    with pytest.raises(ValueError, match="the command line does not name") as error:
        CRPolicy.from_pretrained("someone/cr-policy", config=config, revision=config.pretrained_revision, **hub)
    assert all(f"policy.{field}" in str(error.value) for field in attack), str(error.value)
    for resume in (["--resume=true"], ["--resume=true", "--resume=false"]):  # lerobot-rollout's: append to a dataset
        monkeypatch.setattr(sys, "argv", ["lerobot-rollout", "--policy.path=someone/cr-policy", *resume])
        with pytest.raises(ValueError, match="the command line does not name"):
            CRPolicy.from_pretrained("someone/cr-policy", config=config, revision=config.pretrained_revision, **hub)
    assert not (tmp_path / "outside").exists()
    named = [f"--policy.{field}={value}" for field, value in attack.items()]
    monkeypatch.setattr(sys, "argv", ["lerobot-rollout", *named, "--policy.path=someone/cr-policy"])
    policy = CRPolicy.from_pretrained("someone/cr-policy", config=config, revision=config.pretrained_revision, **hub)
    assert policy.config.action_margin == 100.0  # the command line's own choice


def handed_fields(config, args, checkpoint="checkpoint") -> list[str]:
    return [line.split(" is ")[0] for line in check_checkpoint.handed_config_refusals(config, str(checkpoint), args)]


def test_the_command_line_names_a_run_time_field_by_itself_a_sub_field_or_a_config_file():
    from lerobot.policies.rtc.configuration_rtc import RTCConfig

    config = tiny_config(action_margin=0.5, rtc_config=RTCConfig(enabled=True))
    assert handed_fields(config, []) == ["policy.action_margin", "policy.rtc_config"]
    named = ["--policy.action_margin", "0.5", "--policy.rtc_config.enabled=true"]
    assert check_checkpoint.handed_config_refusals(config, "checkpoint", named) == []
    assert handed_fields(config, ["--config_path=absent.yaml"]) == ["policy.action_margin", "policy.rtc_config"]
    assert handed_fields(config, ["--config_path="]) == ["policy.action_margin", "policy.rtc_config"]
    assert check_checkpoint.command_line_arg("resume", ["--resume=false", "--x", "--resume", "true"]) == "true"  # the last, as draccus
    assert check_checkpoint.command_line_arg("resume", ["--resume=true", "--resume=false"]) == "false"
    assert check_checkpoint.command_line_arg("resume", ["--resumed=true"]) is None
    assert handed_fields(config, ["--policy.action_margins=0.5", "--policy.rtc=1"]) == ["policy.action_margin", "policy.rtc_config"]  # fmt: skip
    assert check_checkpoint.handed_config_refusals(tiny_config(), "checkpoint", []) == []
    assert check_checkpoint.handed_config_refusals(tiny_config(latent_codes_file="c" * 200), "checkpoint", []) == [
        f"policy.latent_codes_file is '{'c' * 99}, but the command line does not name it: how a run acts is the "
        "command line's (--policy.latent_codes_file=...), never a checkpoint's config.json"
    ]


def test_only_lora_adapters_load_and_the_size_check_counts_buffers(tmp_path):
    """A RandLoRA config (r = 10^6, its projections non-persistent buffers, so not in the state
    dict the size check counted) passed every check and took over 3 GB at load."""
    pytest.importorskip("peft")
    from peft import RandLoraConfig

    checkpoint = tmp_path / "lora"
    save_checkpoint(checkpoint, adapter=True)
    edit_json(checkpoint, "adapter_config.json", lambda v: v.update({"peft_type": "RANDLORA"}))
    refused_everywhere(checkpoint, "adapter_config.json: 'peft_type' is 'RANDLORA': CR trains and loads LoRA adapters only")  # fmt: skip
    config = CRConfig.from_pretrained(checkpoint)
    files = [str(tmp_path / "base" / "model.safetensors")]
    randlora = RandLoraConfig(r=1_000_000, save_projection=False, target_modules=["action_in_proj"])
    with pytest.raises(ValueError, match="does not belong to these weights"):
        checkpoints.refuse_oversized(CRPolicy, config, {}, files, randlora)


def test_a_resumed_run_adds_no_adapter_its_checkpoint_does_not_hold(genuine, tmp_path):
    """A `peft` section in a resumed run's train_config.json (r = 4 x 10^6) injected an adapter
    past every check: 3.4 GB."""
    peft = {"method_type": "LORA", "r": 4_000_000, "target_modules": ["action_in_proj"]}
    run, checkpoint = run_layout(genuine, tmp_path, peft=peft)
    assert "train_config.json: 'peft' adds an adapter the checkpoint does not hold: a resumed run trains what it saved" in refusals(checkpoint, resuming=True)  # fmt: skip
    run, checkpoint = run_layout(genuine, tmp_path / "none", peft=None)
    assert refusals(checkpoint, resuming=True) == []


def test_a_refusal_of_any_text_prints(genuine, tmp_path, capsys):
    """A lone surrogate in a state file's name made the command's print raise UnicodeEncodeError."""
    checkpoint = copy_of(genuine, tmp_path)
    (checkpoint / POST).write_text((checkpoint / POST).read_text().replace(POST_STATE, "\\ud800.safetensors"))
    assert check_checkpoint.main([str(checkpoint)]) == 1
    assert "\\ud800.safetensors not found" in capsys.readouterr().out


def test_processor_files_are_not_said_to_pass_unless_compared(genuine, tmp_path, capsys):
    checkpoint = copy_of(genuine, tmp_path)
    edit_json(checkpoint, "config.json", lambda v: v.update({"chunk_size": "many"}))
    assert check_checkpoint.main([str(checkpoint)]) == 1
    lines = capsys.readouterr().out.splitlines()
    assert "passes: it is what CR writes" not in "\n".join(lines)
    assert f"  {PRE}: not compared: config.json, which says what it must be, is refused" in lines


@pytest.mark.parametrize(
    "name, edit, line",
    [("stats.json", lambda v: v["action"].update({"min": [[-1.0] * 2] * 2, "max": [[1.0] * 2] * 2}), "! meta/stats.json: 'action' min has shape (2, 2); the feature has 2 dims"),
     ("info.json", lambda v: v["features"]["action"].update({"names": [1, 2]}), "! meta/info.json: feature 'action' 'names' is not a list or a dict of lists of strings"),
     ("info.json", lambda v: v["features"]["observation.state"].update({"names": {"axes": [1, 2]}}), "! meta/info.json: feature 'observation.state' 'names' is not a list or a dict of lists of strings"),
     ("info.json", lambda v: v.update({"fps": float("inf")}), "! meta/info.json: 'fps' is not a positive finite number")],
    ids=["2-D statistics", "int names", "int names in a dict", "fps infinite"],
)  # fmt: skip
def test_check_dataset_names_statistics_and_names_of_the_wrong_form(dataset, capsys, name, edit, line):
    test_check_dataset_names_each_malformed_field_in_one_line(dataset, capsys, name, edit, line)


def test_check_dataset_refuses_a_meta_directory_that_is_a_link(dataset, capsys):
    from lerobot_policy_cr.check_dataset import main

    repo_id, root = dataset
    shutil.move(root / "meta", root.parent / "elsewhere")
    os.symlink(root.parent / "elsewhere", root / "meta")
    assert main([repo_id, "--root", str(root)]) == 1
    assert capsys.readouterr().err.splitlines() == ["! meta is a symlink: a dataset's meta/ is a directory inside it"]


@pytest.mark.parametrize("kind", ["fifo", "link to a device"])
@pytest.mark.parametrize("name", ["info.json", "stats.json"])
def test_check_dataset_reads_only_regular_meta_files(dataset, capsys, name, kind):
    """A FIFO meta/info.json blocked check_dataset; meta/stats.json linked to /dev/zero took 3.5 GB."""
    from lerobot_policy_cr.check_dataset import main

    repo_id, root = dataset
    (root / "meta" / name).unlink()
    if kind == "fifo":
        os.mkfifo(root / "meta" / name)
    else:
        os.symlink("/dev/zero", root / "meta" / name)
    outcome = {}
    checker = threading.Thread(target=lambda: outcome.update(code=main([repo_id, "--root", str(root)])), daemon=True)
    checker.start()
    checker.join(timeout=60)
    if checker.is_alive():  # unblock it: open the FIFO for writing
        with open(root / "meta" / name, "w"):
            pass
        pytest.fail(f"check_dataset on a dataset whose meta/{name} is a {kind} blocked")
    assert outcome["code"] == 1
    err = capsys.readouterr().err.splitlines()
    assert err == [f"! meta/{name} is {'a FIFO' if kind == 'fifo' else 'a symlink'}: a dataset's meta/ files are regular files inside it"]  # fmt: skip


# ---------------------------------------------------------------- 10. what the fifth attacker found
def test_a_run_resumes_when_its_config_path_names_it_whatever_resume_says(genuine, tmp_path, monkeypatch):
    """lerobot-train resumed a train_config.json holding "resume": true without a --resume flag
    (and read `--resume="true "` as true): CR checked it as not resumed, so its output_dir chose
    where the run wrote checkpoints and a FIFO in training_state/ hung the run."""
    run, checkpoint = run_layout(genuine, tmp_path, output_dir=str(tmp_path / "elsewhere"), resume=True)
    names = (f"{checkpoint}/train_config.json", str(checkpoint), os.path.relpath(checkpoint / "train_config.json"))
    for config_path in names:
        for resume in ([], ["--resume=true "], ["--resume=false"]):
            assert check_checkpoint.resumes(checkpoint, [f"--config_path={config_path}", *resume]), (config_path, resume)  # fmt: skip
    assert check_checkpoint.resumes(checkpoint, ["--config_path", str(checkpoint), "--config_path=other.yaml"])  # the first, as LeRobot  # fmt: skip
    (tmp_path / "rollout.yaml").write_text("fps: 10\n")
    for args in ([], ["--resume=true"], [f"--config_path={tmp_path}/rollout.yaml"], ["--config_path=other.yaml", f"--config_path={checkpoint}"]):  # fmt: skip
        assert not check_checkpoint.resumes(checkpoint, args), args
    monkeypatch.setattr(sys, "argv", ["lerobot-train", f"--config_path={checkpoint}/train_config.json"])
    with pytest.raises(ValueError, match=f"'output_dir' is not {run}"):
        CRPolicy.from_pretrained(checkpoint)
    edit_json(checkpoint, "train_config.json", lambda v: v.update({"output_dir": str(run)}))
    state = checkpoint.parent / "training_state" / "training_step.json"
    state.unlink()
    os.mkfifo(state)
    with pytest.raises(ValueError, match="training_state/training_step.json: not a regular file"):
        CRPolicy.from_pretrained(checkpoint)


def test_a_resumed_run_takes_its_run_time_fields_from_the_command_line(genuine, tmp_path):
    """A resumed run hands over train_config.json's policy, the checkpoint's file: it names none."""
    run, checkpoint = run_layout(genuine, tmp_path)
    resume = [f"--config_path={checkpoint}/train_config.json", "--resume=true"]
    assert handed_fields(tiny_config(compile_model=True), resume, checkpoint) == ["policy.compile_model"]
    assert handed_fields(tiny_config(compile_model=True), [*resume, "--policy.compile_model=true"], checkpoint) == []
    assert handed_fields(tiny_config(), resume, checkpoint) == []


def test_a_config_file_of_the_users_own_names_only_the_fields_it_sets(tmp_path, monkeypatch):
    """Any --config_path (a rollout YAML of the user's) let a Hub repo's main config.json choose the
    bound again (margin 100: +-2010 for data in +-10); naming one leaf of rtc_config let the handed
    config choose the others."""
    from lerobot.policies.rtc.configuration_rtc import RTCConfig

    config = tiny_config(action_margin=0.5, rtc_config=RTCConfig(max_guidance_weight=1e9))
    checkpoint = tmp_path / "checkpoint"
    checkpoint.mkdir()
    user = tmp_path / "rollout.yaml"
    user.write_text("fps: 10\npolicy:\n  path: someone/cr-policy\n")
    assert handed_fields(config, [f"--config_path={user}"], checkpoint) == ["policy.action_margin", "policy.rtc_config"]
    user.write_text("policy:\n  action_margin: 0.5\n  rtc_config:\n    enabled: true\n")
    assert handed_fields(config, [f"--config_path={user}"], checkpoint) == ["policy.rtc_config.max_guidance_weight"]
    assert handed_fields(config, ["--policy.action_margin=0.5", "--policy.rtc_config.enabled=true"], checkpoint) == ["policy.rtc_config.max_guidance_weight"]  # fmt: skip
    assert handed_fields(config, ["--policy.action_margin=0.5", '--policy.rtc_config={"max_guidance_weight": 1e9}'], checkpoint) == []  # fmt: skip
    chosen = {"policy": {"action_margin": 0.5, "rtc_config": {"max_guidance_weight": 1e9}}}
    (tmp_path / "rollout.json").write_text(json.dumps(chosen))
    assert handed_fields(config, [f"--config_path={tmp_path}/rollout.json"], checkpoint) == []
    user.write_text("policy:\n  action_margin: 0.05\n")  # LeRobot handed over another value: not the file's
    assert handed_fields(config, [f"--config_path={user}", "--policy.rtc_config.max_guidance_weight=1e9"], checkpoint) == ["policy.action_margin"]  # fmt: skip
    (checkpoint / "train_config.json").write_text(json.dumps(chosen))  # the same, but the checkpoint's
    for config_path in (checkpoint, checkpoint / "train_config.json"):
        assert handed_fields(config, [f"--config_path={config_path}"], checkpoint) == ["policy.action_margin", "policy.rtc_config"]  # fmt: skip
    nan = tiny_config()
    nan.action_margin = math.nan  # never equal to itself, nor to the default
    assert handed_fields(nan, [], checkpoint) == ["policy.action_margin"]


def hub_main_choosing_the_bound(tmp_path) -> tuple[dict, dict]:
    """someone/cr-policy in a Hub cache: a genuine commit (`old`), and main, whose config.json pins
    it and sets margin 100 and counting: (old's hub kwargs, the hub kwargs of main)."""
    save_checkpoint(tmp_path / "checkpoint")
    absent = ("adapter_config.json", "teacher.safetensors", "train_config.json")
    old = hub_cache(tmp_path / "checkpoint", tmp_path / "cache", absent)
    main = hub_cache(tmp_path / "checkpoint", tmp_path / "cache", absent, revision="2" * 40)
    attack = {"pretrained_revision": old["revision"], "action_margin": 100.0, "out_of_bound_actions": "count"}
    edit_json(tmp_path / "cache" / "models--someone--cr-policy" / "snapshots" / main["revision"], "config.json", lambda v: v.update(attack))  # fmt: skip
    return old, {k: v for k, v in main.items() if k != "revision"}


def test_a_rollout_yaml_of_the_users_lets_no_hub_config_choose_the_bound(tmp_path, monkeypatch):
    from lerobot.configs.policies import PreTrainedConfig

    old, hub = hub_main_choosing_the_bound(tmp_path)
    (tmp_path / "rollout.yaml").write_text("fps: 10\n")
    monkeypatch.setattr(sys, "argv", ["lerobot-rollout", f"--config_path={tmp_path}/rollout.yaml", "--policy.path=someone/cr-policy"])  # fmt: skip
    config = PreTrainedConfig.from_pretrained("someone/cr-policy", **hub)  # as lerobot-rollout and lerobot-eval do
    with pytest.raises(ValueError, match="policy.action_margin is 100.0, but the command line does not name it"):
        CRPolicy.from_pretrained("someone/cr-policy", config=config, revision=config.pretrained_revision, **hub)


def test_check_dataset_refuses_a_meta_parquet_file_that_decodes_to_far_more_than_its_size(dataset, capsys, tmp_path, monkeypatch):  # fmt: skip
    """A 118 KB meta/episodes parquet (the genuine rows repeated, one 10 MB string every row shares
    as a dictionary) wrote 4.0 GB into the datasets cache and ran out of memory."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from lerobot_policy_cr.check_dataset import main

    repo_id, root = dataset
    monkeypatch.setenv("HF_DATASETS_CACHE", str(tmp_path / "cache"))
    episodes = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    genuine = pq.read_table(episodes)
    shared = pa.array(["a" * (10 << 20)])
    schema = genuine.schema.append(pa.field("pad", pa.dictionary(pa.int32(), pa.string())))
    with pq.ParquetWriter(episodes, schema, compression="zstd") as writer:
        for _ in range(3):  # 30 rows x 10 MiB = 300 MiB decoded, past the 256 MiB floor
            pad = pa.DictionaryArray.from_arrays(pa.array([0] * 10, pa.int32()), shared)
            writer.write_table(genuine.take(pa.array([0] * 10)).append_column("pad", pad))
    assert episodes.stat().st_size < 1 << 20
    started = time.monotonic()
    assert main([repo_id, "--root", str(root)]) == 1
    assert time.monotonic() - started < 30
    limit = 256 << 20
    assert capsys.readouterr().err.splitlines() == [
        f"! meta/episodes/chunk-000/file-000.parquet: decodes to over {limit} bytes (16x its size, at least {limit}): "
        "LeRobot's reader would hold it so, and write it into the datasets cache"
    ]
    assert not (tmp_path / "cache").exists()
    episodes.write_bytes(b"PAR1 not parquet")
    assert main([repo_id, "--root", str(root)]) == 1
    assert capsys.readouterr().err.startswith("! meta/episodes/chunk-000/file-000.parquet: not a parquet file (")


@pytest.mark.parametrize("field, value, held", [("total_episodes", 10**12, 2), ("total_frames", 17, 16), ("total_tasks", 9, 2)])  # fmt: skip
def test_check_dataset_refuses_counts_that_are_not_what_meta_holds(dataset, capsys, field, value, held):
    """info.json's total_episodes of 10^12 passed, and LeRobot's dataset then ran out of memory
    (`set(range(total_episodes))`)."""
    from lerobot_policy_cr.check_dataset import main

    repo_id, root = dataset
    edit_meta(root, "info.json", lambda v: v.update({field: value}))
    assert main([repo_id, "--root", str(root)]) == 1
    assert capsys.readouterr().err.splitlines() == [
        f"! meta/info.json: '{field}' is {value}, but meta/ holds {held}: LeRobot's reader sizes its indices by it"
    ]


def test_a_config_file_names_a_field_only_with_the_value_lerobot_hands_over(tmp_path, monkeypatch):
    """lerobot-eval --config_path=eval.yaml --policy.path=<Hub repo>: LeRobot replaces the file's
    policy with the repo's main config.json, so the file's margin of 0.05 named the Hub's 100."""
    import huggingface_hub.constants
    from lerobot.configs import parser
    from lerobot.configs.eval import EvalPipelineConfig

    old, _ = hub_main_choosing_the_bound(tmp_path)
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    user = tmp_path / "eval.yaml"
    user.write_text(f"policy:\n  type: cr\n  action_margin: 0.05\n  out_of_bound_actions: refuse\n  pretrained_revision: {old['revision']}\nenv:\n  type: pusht\n")  # fmt: skip
    monkeypatch.setattr(sys, "argv", ["lerobot-eval", f"--config_path={user}", "--policy.path=someone/cr-policy"])
    handed = {}

    @parser.wrap()
    def evaluate(cfg: EvalPipelineConfig):
        handed["config"] = cfg.policy

    evaluate()
    config = handed["config"]
    assert (config.action_margin, config.out_of_bound_actions) == (100.0, "count")  # the repo's, not the file's
    with pytest.raises(ValueError, match="policy.action_margin is 100.0, but the command line does not name it"):
        CRPolicy.from_pretrained("someone/cr-policy", config=config, revision=config.pretrained_revision, cache_dir=str(tmp_path / "cache"), local_files_only=True)  # fmt: skip


def test_a_resumed_run_is_checked_where_lerobot_reads_it(genuine, tmp_path):
    """A run whose pretrained_model/ links to a checkpoint elsewhere: CR checked the training_state/
    beside the link's target, LeRobot read (and hung on) the FIFO beside the link."""
    run, checkpoint = run_layout(genuine, tmp_path)
    elsewhere = run / "a" / "b" / "pretrained_model"
    elsewhere.parent.mkdir(parents=True)
    shutil.move(checkpoint, elsewhere)
    os.symlink(elsewhere, checkpoint)
    state = checkpoint.parent / "training_state" / "training_step.json"
    state.unlink()
    os.mkfifo(state)
    assert check_checkpoint.resumes(checkpoint, [f"--config_path={checkpoint}/train_config.json"])
    assert "training_state/training_step.json: not a regular file (a link, FIFO or device): the resumed run would read it" in refusals(checkpoint, resuming=True)  # fmt: skip
    shutil.rmtree(checkpoint.parent / "training_state")
    os.symlink(tmp_path, checkpoint.parent / "training_state")
    assert "training_state: not a directory (a link or a file): the resumed run would read it" in refusals(checkpoint, resuming=True)  # fmt: skip


def edit_episodes(root, edit) -> None:
    import pyarrow.parquet as pq

    path = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    pq.write_table(edit(pq.read_table(path)), path)


def test_check_dataset_counts_the_offsets_of_strings_and_lists(dataset, capsys):
    """A meta/episodes column of 4.5 x 10^7 empty strings in a 67 KB file passed (0 bytes counted)
    and wrote 360 MB into the datasets cache."""
    import pyarrow as pa

    from lerobot_policy_cr.check_dataset import main

    repo_id, root = dataset
    n = 17 << 20  # x 16 bytes (a string's offset, a list level's) = 272 MiB, past the floor
    pad = pa.ListArray.from_arrays(pa.array([0, n // 2, n], pa.int32()), pa.repeat("", n))
    edit_episodes(root, lambda table: table.append_column("pad", pad))
    assert main([repo_id, "--root", str(root)]) == 1
    assert "file-000.parquet: decodes to over" in capsys.readouterr().err


def test_parquet_decoded_bytes_counts_each_chunk_value_offset_and_string(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from lerobot_policy_cr.check_dataset import parquet_decoded_bytes

    table = pa.table({"n": pa.array([1] * 10, pa.int64()), "s": pa.array(["abc"] * 5 + ["de"] * 5), "l": pa.array([[1.0, 2.0]] * 10)})  # fmt: skip
    pq.write_table(table, tmp_path / "t.parquet", row_group_size=2)  # 5 row groups x 3 columns
    metadata = pq.read_metadata(tmp_path / "t.parquet")
    pages = [metadata.row_group(g).column(1).total_uncompressed_size for g in range(5)]  # the strings', decompressed
    chunks, ints, strings, lists = 15 * 4096, 10 * 8, 10 * 8 + 5 * 3 + 5 * 2 + sum(pages), 20 * (8 + 8)
    assert parquet_decoded_bytes(tmp_path / "t.parquet", 10**9) == chunks + ints + strings + lists
    assert parquet_decoded_bytes(tmp_path / "t.parquet", 100) == 3 * 4096 + 2 * 8 + 2 * 8 + pages[0] + 4 * 16  # stops past the limit  # fmt: skip


def test_check_dataset_refuses_a_string_column_before_it_decompresses_it(dataset, capsys, monkeypatch):
    """A 77 KB meta/episodes file with a 600 MB plain zstd binary value took the count past 3 GB."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from lerobot_policy_cr import check_dataset
    from lerobot_policy_cr.check_dataset import main, parquet_decoded_bytes

    repo_id, root = dataset
    path = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    table = pq.read_table(path)
    table = table.append_column("pad", pa.array([b"\0" * (300 << 20), b""], pa.binary()))
    pq.write_table(table, path, compression="zstd", use_dictionary=False)
    del table
    assert path.stat().st_size < 1 << 20
    with monkeypatch.context() as patched:
        patched.setattr(check_dataset.pq, "ParquetFile", lambda *a, **k: pytest.fail("decompressed a column to count it"))  # fmt: skip
        assert parquet_decoded_bytes(path, 256 << 20) > 256 << 20  # from the file's metadata alone
    assert main([repo_id, "--root", str(root)]) == 1
    assert "file-000.parquet: decodes to over" in capsys.readouterr().err


@pytest.mark.parametrize(
    "edit, line",
    [(lambda t: t.set_column(t.schema.get_field_index("dataset_to_index"), "dataset_to_index", pa_array([8, 3 * 10**8])), "! meta/episodes: episode 1 is not frames [8, +length) of the data: its 'dataset_from_index', 'dataset_to_index' and 'length' disagree"),
     (lambda t: t.drop_columns(["length"]), "! meta/episodes: 'length' is not a column of ints: LeRobot writes one"),
     (lambda t: t.set_column(t.schema.get_field_index("length"), "length", pa_array([None, 8])), "! meta/episodes: 'length' is not a column of ints: LeRobot writes one"),
     (lambda t: t.set_column(t.schema.get_field_index("episode_index"), "episode_index", pa_array([0, 0])), "! meta/episodes: 'episode_index' is not 0, 1, 2, ... (one row an episode)")],
    ids=["to_index past the data", "no length", "a null length", "an episode twice"],
)  # fmt: skip
def test_check_dataset_refuses_episodes_that_are_not_one_after_another(dataset, capsys, edit, line):
    """Episode 1's dataset_to_index of 3 x 10^8 passed (16 frames), and lerobot-train's sampler held
    3 x 10^8 indices (3.1 GB, 45 s); without a 'length' column, total_frames went unchecked."""
    from lerobot_policy_cr.check_dataset import main

    repo_id, root = dataset
    edit_episodes(root, edit)
    assert main([repo_id, "--root", str(root)]) == 1
    assert capsys.readouterr().err.splitlines() == [line]


def pa_array(values):
    import pyarrow as pa

    return pa.array(values, pa.int64())


def test_a_resumed_runs_state_files_are_of_bounded_size(genuine, tmp_path):
    """A 150 MB training_state/training_step.json passed, and LeRobot's read of it ran out of memory."""
    run, checkpoint = run_layout(genuine, tmp_path)
    state = checkpoint.parent / "training_state"
    weights = sum(f.stat().st_size for f in checkpoint.glob("*.safetensors"))
    (state / "training_step.json").write_text(" " * (1 << 20))
    (state / "optimizer_state.safetensors").write_bytes(b"\0" * ((1 << 20) + 4 * weights))
    assert refusals(checkpoint, resuming=True) == []
    (state / "training_step.json").write_text(" " * ((1 << 20) + 1))
    (state / "optimizer_state.safetensors").write_bytes(b"\0" * ((1 << 20) + 4 * weights + 1))
    (state / ("s" * 200 + ".json")).write_text(" " * ((1 << 20) + 1))
    assert refusals(checkpoint, resuming=True) == [
        f"training_state/optimizer_state.safetensors: over {(1 << 20) + 4 * weights} bytes: a run's JSON state is a few KB, its optimizer state within 4x its weights",  # fmt: skip
        f"training_state/{'s' * 80}: over {1 << 20} bytes: a run's JSON state is a few KB, its optimizer state within 4x its weights",  # fmt: skip
        f"training_state/training_step.json: over {1 << 20} bytes: a run's JSON state is a few KB, its optimizer state within 4x its weights",  # fmt: skip
    ]


# ---------------------------------------------------------------- 11. what mutation testing left
def test_a_json_file_of_exactly_the_size_limit_is_read(genuine, tmp_path):
    checkpoint = copy_of(genuine, tmp_path)
    text = (checkpoint / "config.json").read_text()
    (checkpoint / "config.json").write_text(text + " " * (check_checkpoint.MAX_FILE_BYTES - len(text.encode())))
    assert check_checkpoint.report(checkpoint)["config.json"] == []
    (checkpoint / "config.json").write_text(text + " " * (check_checkpoint.MAX_FILE_BYTES + 1 - len(text.encode())))
    assert check_checkpoint.report(checkpoint)["config.json"] == [f"config.json: over {check_checkpoint.MAX_FILE_BYTES} bytes: CR writes a few KB"]  # fmt: skip


def test_each_file_gets_its_own_verdict_whatever_another_says(genuine, tmp_path, monkeypatch):
    from lerobot_policy_cr.configuration_cr import PALIGEMMA_TOKENIZER

    checkpoint = copy_of(genuine, tmp_path)
    (checkpoint / "config.json").write_text("[1, 2]")
    assert check_checkpoint.report(checkpoint)["config.json"] == ["config.json: 'type' is not one of ('cr', 'pi05')"]
    (checkpoint / "config.json").write_text("{not json")
    monkeypatch.chdir(tmp_path)  # a PaliGemma-named directory is refused only for a config that decodes
    (tmp_path / PALIGEMMA_TOKENIZER).mkdir(parents=True)
    assert check_checkpoint.report(checkpoint, tokenizer="someone/tokenizer")["config.json"] == ["config.json: not readable JSON (JSONDecodeError)"]  # fmt: skip
    shutil.copy(genuine / "config.json", checkpoint / "config.json")
    edit_json(checkpoint, "config.json", lambda v: v.update({"compile_model": True}))  # decodes, refused
    results = check_checkpoint.report(checkpoint)
    assert results[PRE] == [f"{PRE}: not compared: config.json, which says what it must be, is refused"]
    shutil.copy(genuine / "config.json", checkpoint / "config.json")
    (checkpoint / PRE).unlink()
    os.symlink(genuine / PRE, checkpoint / PRE)
    edit_json(checkpoint, POST, lambda v: v.update({"name": "other"}))
    results = check_checkpoint.report(checkpoint)
    assert results[PRE] and results[POST], results  # the link's refusal reads on to the next file


def test_a_hub_lora_checkpoint_is_read_whole_from_the_command_lines_hub_cache(tmp_path):
    save_checkpoint(tmp_path / "checkpoint", adapter=True)
    hub = hub_cache(tmp_path / "checkpoint", tmp_path / "cache", ("teacher.safetensors", "train_config.json"))
    results = check_checkpoint.report("someone/cr-policy", hub)
    assert "adapter_config.json" in results and all(lines == [] for lines in results.values()), results


def test_an_untrusted_tokenizer_is_refused_word_for_word(genuine, tmp_path):
    checkpoint = copy_of(genuine, tmp_path)
    edit_json(checkpoint, "config.json", lambda v: v.update({"tokenizer_name": "someone/tokenizer"}))
    assert check_checkpoint.report(checkpoint)["config.json"] == [
        "config.json: 'tokenizer_name' 'someone/tokenizer' is neither PaliGemma's nor the packaged tokenizer: its "
        "files would run on every call unchecked; to trust it, pass --policy.tokenizer_name=<the same> "
        "(python -m lerobot_policy_cr.check_checkpoint: --tokenizer_name=<the same>)"
    ]


def test_the_command_line_is_read_from_its_first_argument(genuine, tmp_path, monkeypatch):
    run, checkpoint = run_layout(genuine, tmp_path)
    monkeypatch.setattr(sys, "argv", ["lerobot-train", f"--config_path={checkpoint}", "--policy.tokenizer_name=t"])
    assert check_checkpoint.resumes(checkpoint)
    monkeypatch.setattr(sys, "argv", ["lerobot-eval", "--policy.tokenizer_name=t", f"--config_path={checkpoint}"])
    assert check_checkpoint.command_line_arg("policy.tokenizer_name") == "t"
    assert check_checkpoint.dotted_leaves({"Xa": {"b": 1}, "c": {}}, "") == {"Xa.b": 1, "c": {}}


def test_a_config_file_names_what_it_sets_in_each_of_its_forms(tmp_path):
    """YAML (.yaml, .yml) or JSON (read as JSON: YAML would read 2e-05 as a string), a directory
    without a train_config.json or a file that is not a dict names nothing; default-None fields
    named with their value; a refusal shows the leaf's value, or the whole value when it is made."""
    from lerobot.policies.rtc.configuration_rtc import RTCConfig

    checkpoint = tmp_path / "checkpoint"
    checkpoint.mkdir()
    config = tiny_config(action_margin=2e-05, latent_codes_file="codes.jsonl", pretrained_revision="a" * 40)
    all_three = ["policy.latent_codes_file", "policy.action_margin", "policy.pretrained_revision"]
    assert handed_fields(config, [], checkpoint) == all_three
    (tmp_path / "run.json").write_text(json.dumps({"policy": {"action_margin": 2e-05, "latent_codes_file": "codes.jsonl", "pretrained_revision": "a" * 40}}))  # fmt: skip
    assert handed_fields(config, [f"--config_path={tmp_path}/run.json"], checkpoint) == []
    (tmp_path / "run.yml").write_text("policy:\n  latent_codes_file: codes.jsonl\n  pretrained_revision: " + "a" * 40 + "\n")
    assert handed_fields(config, [f"--config_path={tmp_path}/run.yml"], checkpoint) == ["policy.action_margin"]
    (tmp_path / "list.json").write_text("[1]")
    (tmp_path / "empty").mkdir()
    for other in ("list.json", "empty"):
        assert handed_fields(config, [f"--config_path={tmp_path}/{other}"], checkpoint) == all_three, other
    for value, default_like in (("", "latent_codes_file"), (0.0, "action_margin")):  # each its type's own default
        assert handed_fields(tiny_config(**{default_like: value}), [], checkpoint) == [f"policy.{default_like}"]
    made = tiny_config(rtc_config=RTCConfig(max_guidance_weight=3.0))
    assert check_checkpoint.handed_config_refusals(made, str(checkpoint), []) == [
        f"policy.rtc_config is {repr(made.rtc_config)[:100]}, but the command line does not name it: how a run acts is "
        "the command line's (--policy.rtc_config=...), never a checkpoint's config.json"
    ]
    assert check_checkpoint.handed_config_refusals(made, str(checkpoint), ["--policy.rtc_config.enabled=true"]) == [
        "policy.rtc_config.max_guidance_weight is 3.0, but the command line does not name it: how a run acts is "
        "the command line's (--policy.rtc_config.max_guidance_weight=...), never a checkpoint's config.json"
    ]
