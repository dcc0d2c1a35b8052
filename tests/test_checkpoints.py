import json

import httpx
import pytest
import torch
from huggingface_hub import save_torch_state_dict
from huggingface_hub.errors import HfHubHTTPError, LocalEntryNotFoundError, RemoteEntryNotFoundError
from safetensors.torch import load_file, save_file
from lerobot.policies.pi05.configuration_pi05 import PI05Config
from lerobot.policies.pi05.modeling_pi05 import PI05Pytorch

from lerobot_policy_cr import CRConfig, check_checkpoint, checkpoints
from lerobot_policy_cr.checkpoints import CR_ONLY_KEYS, load_student_state
from lerobot_policy_cr.modeling_cr import CRModel, CRPolicy
from tiny import tiny_batch, tiny_config, train_steps


def trained_policy(steps=2, **overrides):
    torch.manual_seed(0)
    policy = CRPolicy(tiny_config(**overrides))
    train_steps(policy, torch.optim.AdamW(policy.get_optim_params(), lr=1e-2), steps)
    return policy


def test_save_load_gives_identical_actions_teacher_and_step(tmp_path):
    policy = trained_policy()
    policy.save_pretrained(tmp_path)
    assert {"config.json", "model.safetensors", "teacher.safetensors"} <= {p.name for p in tmp_path.iterdir()}
    loaded = CRPolicy.from_pretrained(tmp_path)
    assert int(loaded.training_step) == 2
    assert torch.equal(loaded.rng_state, policy.rng_state)
    batch = tiny_batch(policy.config)
    noise = torch.randn(2, 16, 32)
    assert torch.equal(
        policy.predict_action_chunk(batch, noise=noise), loaded.predict_action_chunk(batch, noise=noise)
    )
    assert loaded.teacher is None  # read from teacher.safetensors once it trains
    loaded(batch)
    teachers = policy.teacher.network, loaded.teacher.network
    for a, b in zip(*(teacher.state_dict().values() for teacher in teachers), strict=True):
        assert torch.equal(a, b)


def test_inference_artefact_without_teacher_loads_and_teacher_starts_as_student(tmp_path):
    policy = trained_policy()
    policy.save_pretrained(tmp_path)
    (tmp_path / "teacher.safetensors").unlink()
    loaded = CRPolicy.from_pretrained(tmp_path)
    loaded(tiny_batch(loaded.config))
    teacher = loaded.teacher.network
    for a, b in zip(loaded.model.state_dict().values(), teacher.state_dict().values(), strict=True):
        assert torch.equal(a, b)


def pi05_format_checkpoint(directory, policy):
    """What a π0.5 checkpoint holds: its config.json and the backbone and projections under
    `model.`, nothing of CR."""
    PI05Config(chunk_size=policy.config.chunk_size, n_action_steps=policy.config.n_action_steps)._save_pretrained(directory)  # fmt: skip
    state = {
        k: v
        for k, v in policy.state_dict().items()
        if k.startswith("model.") and not k.startswith("model.thoughts.")
    }
    save_torch_state_dict(state, directory)
    return state


def test_pi05_checkpoint_warm_starts_student_and_teacher_strictly(tmp_path, caplog):
    source = trained_policy()
    state = pi05_format_checkpoint(tmp_path, source)
    assert check_checkpoint.report(tmp_path) == {"config.json": []}  # decoded as PI05Config
    torch.manual_seed(5)
    fresh = CRPolicy(source.config)
    torch.manual_seed(5)
    with caplog.at_level("INFO"):
        loaded = CRPolicy.from_pretrained(tmp_path, config=source.config)
    assert "model.thoughts.slot_queries" in caplog.text
    loaded(tiny_batch(loaded.config))  # the first training forward builds the teacher
    for key, value in state.items():
        assert torch.equal(loaded.state_dict()[key], value)
        assert torch.equal(loaded.teacher.network.state_dict()[key.removeprefix("model.")], value)
    assert torch.equal(loaded.model.thoughts.slot_queries, fresh.model.thoughts.slot_queries)  # fresh init
    assert int(loaded.training_step) == 0


def test_pi05_like_checkpoint_warm_starts_cr_as_a_new_run_with_the_base_as_teacher(tmp_path, caplog):
    """A CR base trained without thoughts (the grid's `pi05_like` base): CR's modules start new,
    everything else loads, the run starts at step 0 with its own noise stream, and the teacher
    starts as the base."""
    base = trained_policy(use_thoughts=False, use_chunk_causal_mask=False)
    base.save_pretrained(tmp_path)
    base_state = {k: v for k, v in base.state_dict().items() if k.startswith("model.")}
    config = tiny_config()
    torch.manual_seed(5)
    fresh = CRPolicy(config)
    torch.manual_seed(5)
    with caplog.at_level("INFO"):
        loaded = CRPolicy.from_pretrained(tmp_path, config=config)
    assert "new CR modules" in caplog.text and "model.thoughts.slot_queries" in caplog.text
    new = set(loaded.state_dict()) - set(base.state_dict())
    assert new and all(k.startswith("model.thoughts.") for k in new)
    for key in new:
        assert torch.equal(loaded.state_dict()[key], fresh.state_dict()[key])  # a fresh init
    for key, value in base_state.items():
        assert torch.equal(loaded.state_dict()[key], value), key
    assert int(base.training_step) == 2 and int(loaded.training_step) == 0
    assert torch.equal(loaded.rng_state, fresh.rng_state) and not torch.equal(
        loaded.rng_state, base.rng_state
    )
    assert loaded.active_thought_slots == 2
    loaded.train()
    loaded(tiny_batch(config))  # the first training forward builds the teacher
    teacher = loaded.teacher.network.state_dict()
    for key, value in base_state.items():
        assert torch.equal(teacher[key.removeprefix("model.")], value), key
    for key in new:
        assert torch.equal(teacher[key.removeprefix("model.")], fresh.state_dict()[key])

    state = load_file(tmp_path / "model.safetensors")
    state.pop("model.paligemma_with_expert.gemma_expert.model.layers.1.mlp.up_proj.weight")
    save_file(state, tmp_path / "model.safetensors")
    with pytest.raises(KeyError, match="up_proj"):
        CRPolicy.from_pretrained(tmp_path, config=config)


def test_pi05_like_checkpoint_resumes_whole(tmp_path):
    """The same architecture is a resume: the step counter and the noise stream load too."""
    base = trained_policy(use_thoughts=False, use_chunk_causal_mask=False)
    base.save_pretrained(tmp_path)
    loaded = CRPolicy.from_pretrained(tmp_path)
    assert int(loaded.training_step) == 2 and torch.equal(loaded.rng_state, base.rng_state)


@pytest.mark.parametrize("corruption", ["drop", "rename", "extra"])
def test_corrupted_checkpoint_key_lists_fail(tmp_path, corruption):
    source = trained_policy(steps=0)
    state = {k: v for k, v in source.state_dict().items() if not k.startswith("teacher.")}
    key = "model.paligemma_with_expert.gemma_expert.model.layers.1.mlp.up_proj.weight"
    if corruption == "drop":
        state.pop(key)
    elif corruption == "rename":
        state[key.replace("up_proj", "upproj")] = state.pop(key)
    else:
        state["model.extra_head.weight"] = torch.zeros(2)
    save_torch_state_dict(state, tmp_path)
    source.config._save_pretrained(tmp_path)
    with pytest.raises(KeyError, match="missing|Unexpected"):
        CRPolicy.from_pretrained(tmp_path, config=source.config)


def test_cr_checkpoint_missing_a_cr_key_fails(tmp_path):
    source = trained_policy(steps=0)
    state = {
        k: v
        for k, v in source.state_dict().items()
        if not k.startswith(("teacher.", "model.thoughts.encoder."))
    }
    save_torch_state_dict(state, tmp_path)
    source.config._save_pretrained(tmp_path)
    with pytest.raises(KeyError, match="thoughts.encoder"):
        CRPolicy.from_pretrained(tmp_path, config=source.config)


def test_missing_weights_offline_name_the_fix():
    with pytest.raises((FileNotFoundError, OSError), match="local directory"):
        CRPolicy.from_pretrained("lerobot/pi05_base", config=tiny_config())


def _shapes(module):
    return {k: tuple(v.shape) for k, v in module.state_dict().items()}


def test_full_size_student_has_exactly_pi05_weights_plus_the_thought_interface():
    """Built on the meta device: no memory, but every key and shape of the π0.5 sizes."""
    with torch.device("meta"):
        pi05 = PI05Pytorch(PI05Config(chunk_size=16, n_action_steps=16))
        cr = CRModel(CRConfig())
    pi05_shapes, cr_shapes = _shapes(pi05), _shapes(cr)
    thought_keys = {k for k in cr_shapes if k.startswith("thoughts.")}
    assert {k: s for k, s in cr_shapes.items() if k not in thought_keys} == pi05_shapes
    assert cr_shapes["thoughts.slot_queries"] == (2, 2048)
    assert cr_shapes["thoughts.encoder.2.weight"] == (128, 2048)


def test_the_key_set_of_lerobot_pi05_base_warm_starts_strictly_at_full_size():
    """lerobot/pi05_base's model.safetensors (on meta tensors) has π0.5's keys without the VLM's
    token embedding: π0.5's key fix copies it from paligemma.lm_head; nothing else may be missing."""
    embedding = "model.paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight"
    config = tiny_config(
        paligemma_variant="gemma_2b", action_expert_variant="gemma_300m", tokenizer_name=None,
        image_resolution=(224, 224), vocab_size=257152,
    )  # fmt: skip
    config.device = "meta"  # LeRobot's device check knows no meta
    with torch.device("meta"):
        pi05 = PI05Pytorch(PI05Config(chunk_size=16, n_action_steps=16))
        policy = CRPolicy(config)
    state = {f"model.{k}": v for k, v in pi05.state_dict().items()}
    assert embedding in state
    state.pop(embedding)
    missing = load_student_state(policy, dict(state), "lerobot/pi05_base")
    assert missing and all(k.startswith(CR_ONLY_KEYS) for k in missing)
    assert "model.thoughts.slot_queries" in missing and embedding not in missing
    state.pop("model.paligemma_with_expert.gemma_expert.lm_head.weight")
    with pytest.raises(KeyError, match="gemma_expert.lm_head"):
        load_student_state(policy, state, "lerobot/pi05_base")


def test_saved_config_round_trips_with_portable_names(tmp_path):
    policy = trained_policy(steps=0)
    policy.save_pretrained(tmp_path)
    saved = json.loads((tmp_path / "config.json").read_text())
    assert saved["type"] == "cr" and saved["tokenizer_name"] == "lerobot_policy_cr:tiny_tokenizer"
    assert (
        CRConfig.from_pretrained(tmp_path).thought_curriculum_steps == policy.config.thought_curriculum_steps
    )


def hub_failure(error):
    def download(**_):
        raise error

    return download


def http_error(cls, status):
    request = httpx.Request("GET", "https://huggingface.co/org/cr/resolve/main/teacher.safetensors")
    return cls("hub says no", response=httpx.Response(status, request=request))


def test_an_optional_hub_file_is_none_only_when_the_repo_lacks_it(monkeypatch, tmp_path):
    """A 404 for the file (or, offline, the cache's record of one) means absent; an offline
    miss, a server or network error is an error, never a silently fresh teacher."""
    monkeypatch.setattr(
        checkpoints, "hf_hub_download", hub_failure(http_error(RemoteEntryNotFoundError, 404))
    )
    assert checkpoints.checkpoint_file("org/cr", "teacher.safetensors", {}, required=False) is None
    with pytest.raises(RemoteEntryNotFoundError):
        checkpoints.checkpoint_file("org/cr", "model.safetensors", {}, required=True)
    for error in (
        http_error(HfHubHTTPError, 500),
        ConnectionError("reset"),
        LocalEntryNotFoundError("offline"),
    ):
        monkeypatch.setattr(checkpoints, "hf_hub_download", hub_failure(error))
        with pytest.raises(FileNotFoundError, match="local directory"):
            checkpoints.checkpoint_file("org/cr", "teacher.safetensors", {}, required=False)
    # Offline, with the cache's record that an earlier download found no such file.
    snapshot = tmp_path / "models--org--cr"
    (snapshot / "refs").mkdir(parents=True)
    (snapshot / "refs" / "main").write_text("abc123")
    (snapshot / ".no_exist" / "abc123").mkdir(parents=True)
    (snapshot / ".no_exist" / "abc123" / "teacher.safetensors").touch()
    monkeypatch.setattr(checkpoints, "hf_hub_download", hub_failure(LocalEntryNotFoundError("offline")))
    cache = {"cache_dir": str(tmp_path)}
    assert checkpoints.checkpoint_file("org/cr", "teacher.safetensors", cache, required=False) is None
    with pytest.raises(FileNotFoundError, match="local directory"):
        checkpoints.checkpoint_file("org/cr", "adapter_config.json", cache, required=False)
