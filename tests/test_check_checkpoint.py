"""A checkpoint from a stranger, tried as an attacker would write one: loading it through
`CRPolicy.from_pretrained` (what lerobot-eval, lerobot-train and the policy server call before they
load any processor) imports, calls or writes nothing its files name, from a directory or the Hub;
`python -m lerobot_policy_cr.check_checkpoint` says file by file what it refuses."""

import json
import shutil
import sys

import huggingface_hub.constants
import pytest
import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.processor import PolicyProcessorPipeline
from safetensors.torch import save_file
from tiny import save_checkpoint, tiny_config

from lerobot_policy_cr import check_checkpoint, make_cr_pre_post_processors
from lerobot_policy_cr.modeling_cr import CRPolicy
from lerobot_policy_cr.policy_server import CRPolicyServer, CRPolicyServerConfig

PRE, POST = "policy_preprocessor.json", "policy_postprocessor.json"


@pytest.fixture(scope="module")
def genuine(tmp_path_factory):
    directory = tmp_path_factory.mktemp("genuine") / "checkpoint"
    save_checkpoint(directory)
    return directory


def edited(genuine, tmp_path, name: str, edit) -> str:
    """A copy of the genuine checkpoint whose JSON file `name` is `edit`ed in place."""
    copy = tmp_path / "checkpoint"
    shutil.copytree(genuine, copy)
    value = json.loads((copy / name).read_text())
    edit(value)
    (copy / name).write_text(json.dumps(value))
    return str(copy)


def test_a_genuine_checkpoint_passes(genuine, tmp_path):
    assert check_checkpoint.report(genuine) == {"config.json": [], PRE: [], POST: []}
    assert CRPolicy.from_pretrained(genuine).config.type == "cr"


def test_lerobots_own_loader_runs_what_a_processor_file_names(genuine, tmp_path):
    """Why CR checks first: LeRobot's loader imports a step named by 'class' and calls it."""
    marker = tmp_path / "ran"
    step = {"class": "subprocess.getoutput", "config": {"cmd": f"touch {marker}"}}
    checkpoint = edited(genuine, tmp_path, PRE, lambda value: value["steps"].insert(0, step))
    with pytest.raises(TypeError):  # getoutput returns a str, no step: after it ran
        PolicyProcessorPipeline.from_pretrained(checkpoint, config_filename=PRE)
    assert marker.exists()


def import_side_effect(tmp_path, monkeypatch):
    """A module on the path that writes a marker when imported: what 'class' may name."""
    marker = tmp_path / "imported"
    (tmp_path / "attacker_steps.py").write_text(f"open({str(marker)!r}, 'w').close()\nclass Step: pass\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    return marker


ATTACKS = {
    "a stdlib function by class": (PRE, lambda v, m: v["steps"].insert(0, {"class": "subprocess.getoutput", "config": {"cmd": f"touch {m}"}}), "import path ('class')"),
    "a module run by importing it": (POST, lambda v, m: v["steps"].append({"class": "attacker_steps.Step"}), "import path ('class')"),
    "class beside a registry name": (PRE, lambda v, m: v["steps"][0].update({"class": "subprocess.getoutput"}), "import path ('class')"),
    "a registered step CR does not write": (PRE, lambda v, m: v["steps"].insert(0, {"registry_name": "tokenizer_processor", "config": {}}), "8 steps; CR writes 7"),
    "a postprocessor step in the preprocessor": (PRE, lambda v, m: v["steps"].append({"registry_name": "unnormalizer_processor"}), "8 steps; CR writes 7"),
    "a field beside the step's": (POST, lambda v, m: v["steps"][0].update({"module": "os"}), "step 0 is not CR's 'unnormalizer_processor'"),
    "a config that is not a dict": (POST, lambda v, m: v["steps"][1].update({"config": "x"}), "'config' is not a dict"),
    "a state file outside the checkpoint": (PRE, lambda v, m: v["steps"][3].update({"state_file": "../../stats.safetensors"}), "'state_file' is not a plain"),
    "a state file that is not safetensors": (POST, lambda v, m: v["steps"][0].update({"state_file": "stats.pkl"}), "stats.pkl not found in the checkpoint"),
    "a step that is not a dict": (POST, lambda v, m: v["steps"].append("device_processor"), "step 4 is not a dict"),
    "steps that are not a list": (POST, lambda v, m: v.update({"steps": {"0": {}}}), "not a processor file"),
    "the policy writes a file": ("config.json", lambda v, m: v.update({"latent_codes_file": str(m)}), "'latent_codes_file'"),
    "another policy type": ("config.json", lambda v, m: v.update({"type": "act"}), "'type' is not one of"),
    "a chunk of 30000 (its mask 3.5 GB)": ("config.json", lambda v, m: v.update({"chunk_size": 30000}), "'chunk_size' is not an int from 1 to 1000"),
    "a billion denoising steps": ("config.json", lambda v, m: v.update({"num_inference_steps": 10**9}), "'num_inference_steps' is not an int"),
    "a prompt of 10^6 tokens": ("config.json", lambda v, m: v.update({"tokenizer_max_length": 10**6}), "'tokenizer_max_length' is not an int"),
    "4096 thoughts in sequence": ("config.json", lambda v, m: v.update({"num_thought_slots": 4096}), "'num_thought_slots' is not an int"),
    "images of 20000 px": ("config.json", lambda v, m: v.update({"image_resolution": [20000, 32]}), "'image_resolution' is not an int"),
    "a size that is a float": ("config.json", lambda v, m: v.update({"max_state_dim": 32.0}), "does not decode as CRConfig: Expected an int"),
}  # fmt: skip


@pytest.mark.parametrize("attack", ATTACKS, ids=list(ATTACKS))
def test_a_checkpoint_that_names_code_or_a_file_is_refused_before_anything_loads(
    attack, genuine, tmp_path, monkeypatch
):
    name, edit, refusal = ATTACKS[attack]
    marker = import_side_effect(tmp_path, monkeypatch)
    checkpoint = edited(genuine, tmp_path, name, lambda value: edit(value, marker))
    assert any(line.startswith(name) and refusal in line for line in check_checkpoint.report(checkpoint)[name])
    with pytest.raises(ValueError, match="Refusing to load") as error:
        CRPolicy.from_pretrained(checkpoint)
    assert name in str(error.value) and refusal in str(error.value)
    assert not marker.exists() and "attacker_steps" not in sys.modules


def test_lerobot_eval_stops_at_the_policy_before_its_processors(genuine, tmp_path, monkeypatch):
    """lerobot-eval's order (make_policy, then make_pre_post_processors): the policy is refused,
    so LeRobot's loader never reads the processor file."""
    from lerobot.envs.configs import PushtEnv
    from lerobot.policies.factory import make_policy

    marker = import_side_effect(tmp_path, monkeypatch)
    checkpoint = edited(genuine, tmp_path, PRE, lambda v: v["steps"].insert(0, {"class": "attacker_steps.Step"}))
    config = PreTrainedConfig.from_pretrained(checkpoint)
    config.pretrained_path = checkpoint
    with pytest.raises(ValueError, match="Refusing to load"):
        make_policy(config, env_cfg=PushtEnv())
    assert not marker.exists()


def test_the_policy_server_refuses_such_a_checkpoint_at_start(genuine, tmp_path, monkeypatch):
    marker = import_side_effect(tmp_path, monkeypatch)
    checkpoint = edited(genuine, tmp_path, POST, lambda v: v["steps"].append({"class": "attacker_steps.Step"}))
    with pytest.raises(ValueError, match=f"{POST}: step 4 names a class by import path"):
        CRPolicyServer(CRPolicyServerConfig(policy_path=checkpoint))
    assert not marker.exists()


def test_a_hub_checkpoint_is_checked_as_a_directory_is(genuine, tmp_path, monkeypatch):
    """A repo in the (offline) Hub cache, as a download leaves it: its files are read where
    hf_hub_download puts them."""
    marker = import_side_effect(tmp_path, monkeypatch)
    checkpoint = edited(genuine, tmp_path, PRE, lambda v: v["steps"].insert(0, {"class": "attacker_steps.Step"}))
    cache = tmp_path / "hub"
    snapshot = cache / "models--someone--cr-policy" / "snapshots" / ("0" * 40)
    shutil.copytree(checkpoint, snapshot)
    (cache / "models--someone--cr-policy" / "refs").mkdir()
    (cache / "models--someone--cr-policy" / "refs" / "main").write_text("0" * 40)
    lacks = cache / "models--someone--cr-policy" / ".no_exist" / ("0" * 40)  # the Hub said: no such file
    lacks.mkdir(parents=True)
    for name in ("adapter_config.json", "teacher.safetensors"):
        (lacks / name).touch()
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(cache))
    assert check_checkpoint.report("someone/cr-policy")[POST] == []
    assert "import path" in check_checkpoint.report("someone/cr-policy")[PRE][0]
    with pytest.raises(ValueError, match="Refusing to load someone/cr-policy"):
        CRPolicy.from_pretrained("someone/cr-policy")
    assert not marker.exists()


def write_adapter(directory, base) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "adapter_config.json").write_text(json.dumps({"peft_type": "LORA", "base_model_name_or_path": str(base)}))  # fmt: skip
    save_file({"layer.lora_A.weight": torch.zeros(8, 4)}, directory / "adapter_model.safetensors")  # r: LoRA's 8
    (directory / "policy_buffers.safetensors").write_bytes(b"")


def test_an_adapter_that_is_its_own_base_or_a_cycle_is_refused_clearly(genuine, tmp_path):
    pytest.importorskip("peft")
    (own := tmp_path / "own").mkdir()
    shutil.copy(genuine / "config.json", own / "config.json")
    write_adapter(own, own)
    with pytest.raises(ValueError, match="names the checkpoint itself"):
        CRPolicy.from_pretrained(own)
    first, second = tmp_path / "first", tmp_path / "second"
    write_adapter(first, second)
    write_adapter(second, first)
    shutil.copy(genuine / "config.json", first / "config.json")
    with pytest.raises(ValueError, match="holds an adapter itself"):
        CRPolicy.from_pretrained(first)


def test_the_command_reports_file_by_file(genuine, tmp_path, capsys):
    assert check_checkpoint.main([str(genuine)]) == 0
    out = capsys.readouterr().out
    assert out.count("passes: it is what CR writes") == 3
    bad = edited(genuine, tmp_path, POST, lambda v: v["steps"].append({"class": "os.system"}))
    assert check_checkpoint.main([bad]) == 1
    lines = capsys.readouterr().out.splitlines()
    assert f"{POST}: REFUSED" in lines and f"{PRE}: passes: it is what CR writes" in lines
    (tmp_path / "empty").mkdir()
    assert check_checkpoint.main([str(tmp_path / "empty")]) == 1
    assert capsys.readouterr().out.splitlines() == [
        "config.json: REFUSED",
        "  config.json: missing: every checkpoint CR (or π0.5) writes holds its config.json",
    ]
    with pytest.raises(SystemExit) as usage:
        check_checkpoint.main([])
    assert usage.value.code == 2


def test_an_adapter_names_no_regular_expression_but_crs_default_targets(tmp_path):
    """PEFT runs an adapter config's regular expressions over every module name: `(.*)*x`
    backtracks for hours on one name with the GIL held."""
    from lerobot_policy_cr.adapters import default_targets

    def adapter(**fields) -> dict:
        return {"peft_type": "LORA", "base_model_name_or_path": str(tmp_path / "base")} | fields

    passing = (
        adapter(target_modules=default_targets(True)["target_modules"]),
        adapter(target_modules=default_targets(False)["target_modules"], exclude_modules=["action_out_proj"]),
        adapter(target_modules=["q_proj", "gemma_expert.model.layers.0.self_attn.v_proj"], rank_pattern={}),
    )
    for config in passing:
        assert check_checkpoint.adapter_refusals(config, str(tmp_path), {}) == []
    refused = {
        "target_modules": adapter(target_modules="(.*)*x"),
        "exclude_modules": adapter(exclude_modules="(a+)+$"),
        "rank_pattern": adapter(rank_pattern={"(.*)*x": 4}),
        "alpha_pattern": adapter(alpha_pattern={"(.*)*x": 4}),
        "layers_pattern": adapter(layers_pattern="(.*)*x"),
    }
    for name, config in refused.items():
        assert [f"adapter_config.json: {name!r}" in line for line in check_checkpoint.adapter_refusals(config, str(tmp_path), {})] == [True], name  # fmt: skip
    assert check_checkpoint.adapter_refusals(adapter(target_modules=["a(.*)*"]), str(tmp_path), {})


@pytest.mark.parametrize("field, value", [("vocab_size", 10**9), ("latent_dim", 10**8)])
def test_a_config_that_does_not_fit_its_weights_is_refused_before_it_is_built(genuine, tmp_path, field, value):
    """A few digits of config.json would make the loader allocate hundreds of GB (here 256 GB and
    100 GB in float32) before the strict load finds the mismatch: refused on the meta device."""
    checkpoint = edited(genuine, tmp_path, "config.json", lambda v: v.update({field: value}))
    with pytest.raises(ValueError, match="the config does not belong to these weights"):
        CRPolicy.from_pretrained(checkpoint)
