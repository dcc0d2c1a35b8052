"""The files of a CR checkpoint: what each holds, how it is written and how it is read back strictly.

A checkpoint directory (or Hub repo) holds
- config.json: the `CRConfig`;
- the student, in one of two forms:
  - model.safetensors: the network (`model.*`) and the policy's buffers (`POLICY_BUFFERS`);
  - with a PEFT adapter (`adapters.py`): PEFT's adapter_config.json (which names the base
    checkpoint) and adapter_model.safetensors, beside policy_buffers.safetensors;
- teacher.safetensors, in training checkpoints only (never on the Hub): the EMA teacher's
  trained weights and the EMA's bfloat16 residuals (keys `ema_residual.*`), as
  `teacher.Teacher.checkpoint_state` gives them and `Teacher.load_checkpoint` reads them.

Loading is strict: a missing or unexpected weight is an error, except the CR-only modules of a
warm start (`CR_ONLY_KEYS`), which are listed in the log. A warm start loads a checkpoint without
the thought interface (π0.5's, or a CR base trained with use_thoughts=false) into a policy with
one: it begins a new run, so the base's step counter and noise stream are not loaded and the
teacher starts as the loaded student.
"""

import copy
import logging
import math
import os
import stat
from pathlib import Path

import torch
from huggingface_hub import _CACHED_NO_EXIST, hf_hub_download, save_torch_state_dict, try_to_load_from_cache
from huggingface_hub.errors import LocalEntryNotFoundError, RemoteEntryNotFoundError
from lerobot.utils.import_utils import require_package
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from torch import Tensor, nn

from .adapters import (
    ADAPTER_CONFIG_FILE,
    ADAPTER_WEIGHTS_FILE,
    adapter_config,
    adapter_state,
    add_adapter,
    load_adapter_state,
)
from .configuration_cr import run_time_defaults

# The safetensors dtypes a network's weights are stored in: what `refuse_oversized` counts.
WEIGHT_DTYPES = ("F16", "BF16", "F32", "F64")
STUDENT_FILE = "model.safetensors"
TEACHER_FILE = "teacher.safetensors"
# With an adapter, the policy's buffers (model.safetensors holds them otherwise).
BUFFERS_FILE = "policy_buffers.safetensors"
# Keys a π0.5 checkpoint cannot have: the thought interface, the curriculum's step counter and
# the training noise stream.
THOUGHT_KEYS = "model.thoughts."
POLICY_BUFFERS = ("training_step", "rng_state")
CR_ONLY_KEYS = (THOUGHT_KEYS, *POLICY_BUFFERS)
HUB_KWARGS = ("revision", "cache_dir", "token", "force_download", "local_files_only")


# ------------------------------------------------------------------------------------ writing
def save_inference_files(policy, directory: Path, state_dict: dict[str, Tensor] | None = None) -> None:
    """config.json, with the run-time fields at their defaults (how a run acts is its command
    line's, `configuration_cr.RUN_TIME_FIELDS`), and the student: model.safetensors, or with an
    adapter PEFT's adapter_config.json and adapter_model.safetensors beside policy_buffers.safetensors."""
    defaults = run_time_defaults(type(policy.config))
    config = copy.copy(policy.config)
    for name, value in defaults.items():
        setattr(config, name, value)
    config._save_pretrained(directory)
    state_dict = state_dict if state_dict is not None else policy.state_dict()
    student = {k: v for k, v in state_dict.items() if not k.startswith("teacher.")}
    peft_config = adapter_config(policy.model)
    if peft_config is None:
        save_torch_state_dict(
            student, directory, filename_pattern="model{suffix}.safetensors", max_shard_size="1000GB"
        )
        return
    network = {k.removeprefix("model."): v for k, v in student.items() if k.startswith("model.")}
    adapter = {k: v.contiguous() for k, v in adapter_state(policy.model, network).items()}
    save_file(adapter, Path(directory) / ADAPTER_WEIGHTS_FILE, metadata={"format": "pt"})
    peft_config.save_pretrained(directory)
    save_file({k: student[k] for k in POLICY_BUFFERS}, Path(directory) / BUFFERS_FILE)


def save_training_checkpoint(policy, directory: Path, state_dict: dict[str, Tensor] | None = None) -> None:
    """The inference files and, once training has begun, teacher.safetensors."""
    save_inference_files(policy, directory, state_dict)
    if policy.teacher is not None:
        save_torch_state_dict(
            policy.teacher.checkpoint_state(),
            directory,
            filename_pattern="teacher{suffix}.safetensors",
            max_shard_size="1000GB",
        )


# ------------------------------------------------------------------------------------ reading
def load_policy(policy_class, name_or_path, config, hub_kwargs: dict, policy_kwargs: dict):
    """A CR checkpoint, or a warm start from a checkpoint without the thought interface (π0.5's,
    `lerobot/pi05_base` or a dir, or a CR base trained with use_thoughts=false).

    Strict: from a CR checkpoint with thoughts nothing may be missing; from a warm start only the
    CR-only modules (`CR_ONLY_KEYS`). Any unexpected key is an error. The teacher file is only located here: the
    policy reads it when it first trains (resume), else the teacher starts as the student.
    """
    if checkpoint_file(name_or_path, ADAPTER_CONFIG_FILE, hub_kwargs, required=False):
        return load_adapter_checkpoint(policy_class, name_or_path, config, hub_kwargs, policy_kwargs)
    student_file = checkpoint_file(name_or_path, STUDENT_FILE, hub_kwargs, required=True)
    refuse_oversized(policy_class, config, policy_kwargs, [student_file])
    policy = policy_class(config, **policy_kwargs)
    load_student_state(policy, load_file(student_file), name_or_path)
    if config.verification_enabled:
        policy.teacher_file = checkpoint_file(name_or_path, TEACHER_FILE, hub_kwargs, required=False)
    return policy


def refuse_oversized(policy_class, config, policy_kwargs: dict, weight_files: list[str], peft_config=None) -> None:
    """Refuse, before anything is allocated, a config that builds a network of more than twice the
    elements of its weights files (counted on the meta device, with the adapter of `peft_config`
    injected, and in the files' headers, of their floating tensors only: a bool or int8 tensor of
    N bytes would buy 8 N bytes of float32 network): a few changed digits of a checkpoint's config.json
    (vocab_size, latent_dim) or adapter_config.json (r) would otherwise have the loader claim all
    memory before the strict load finds the mismatch. Twice leaves room for what a warm start adds
    (the thought interface, the embedding π0.5's file stores once)."""
    on_meta = copy.copy(config)
    on_meta.device = "meta"
    with torch.random.fork_rng(devices=[]), torch.device("meta"):  # the run's random stream untouched
        shell = policy_class(on_meta, **policy_kwargs)
        if peft_config is not None:
            add_adapter(shell.model, copy.deepcopy(peft_config))
    needed = sum(t.numel() for t in (*shell.parameters(), *shell.buffers()))  # buffers: saved or not
    held = 0
    for file in weight_files:
        with safe_open(file, framework="pt") as weights:
            slices = [weights.get_slice(k) for k in weights.keys()]
            held += sum(math.prod(s.get_shape()) for s in slices if s.get_dtype() in WEIGHT_DTYPES)
    if needed > 2 * held + 2**20:
        raise ValueError(
            f"The config describes a network of {needed:,} elements; {', '.join(weight_files)} hold {held:,}: "
            "the config does not belong to these weights (refused before building it)"
        )


def load_student_state(policy, state: dict[str, Tensor], source) -> list[str]:
    """A model.safetensors state (CR's, or π0.5's in LeRobot's or openpi's key names) into the
    policy's student, strictly; returns the CR-only keys the state lacked (logged).

    Two kinds of state may lack CR-only keys: π0.5's (none of them), and a warm start's, a state
    without the thought interface loaded into a policy with one. A warm start begins a new run:
    the state's buffers (`POLICY_BUFFERS`, the curriculum's step and the noise stream of the run
    that trained it) are not loaded, so the thought curriculum starts at step 0 and the noise
    follows this run's seed. Any other state loads whole (a resume continues exactly).

    π0.5's own key fixes run first (`_fix_pytorch_state_dict_keys`): among them the VLM's token
    embedding, which `lerobot/pi05_base` does not store (openpi's converter keeps one name per
    tied tensor), is copied from `paligemma.lm_head`.
    """
    state = policy._fix_pytorch_state_dict_keys(state, policy.config)
    state = {k if k.startswith(("model.", *POLICY_BUFFERS)) else f"model.{k}": v for k, v in state.items()}
    from_pi05 = not any(k.startswith(CR_ONLY_KEYS) for k in state)
    warm_start = policy.model.thoughts is not None and not any(k.startswith(THOUGHT_KEYS) for k in state)
    if warm_start:
        state = {k: v for k, v in state.items() if k not in POLICY_BUFFERS}
    missing = load_state_dict_strictly(
        policy, state, allowed_missing=CR_ONLY_KEYS if from_pi05 or warm_start else (), exclude=("teacher.",)
    )
    if missing:
        logging.info("Warm start from %s: new CR modules %s (a new run from step 0)", source, sorted(missing))
    return missing


def load_adapter_checkpoint(policy_class, name_or_path, config, hub_kwargs: dict, policy_kwargs: dict):
    """A PEFT run's checkpoint: the base policy its adapter_config.json names (a π0.5 or CR
    checkpoint, loaded as above), the adapter, the policy's buffers and, to train, the teacher."""
    require_package("peft", extra="peft")
    from peft import PeftConfig

    files = {
        name: checkpoint_file(name_or_path, name, hub_kwargs, required=True)
        for name in (ADAPTER_CONFIG_FILE, ADAPTER_WEIGHTS_FILE, BUFFERS_FILE)
    }
    peft_config = PeftConfig.from_pretrained(os.path.dirname(files[ADAPTER_CONFIG_FILE]))
    base = peft_config.base_model_name_or_path
    if not base:
        raise ValueError(
            f"{files[ADAPTER_CONFIG_FILE]} names no base_model_name_or_path to put the adapter on"
        )
    if checkpoint_file(base, ADAPTER_CONFIG_FILE, {}, required=False):  # before loading it: no recursion
        raise ValueError(
            f"The base {base} that {files[ADAPTER_CONFIG_FILE]} names holds an adapter itself: "
            "an adapter goes on a checkpoint without one"
        )
    base_weights = checkpoint_file(base, STUDENT_FILE, {}, required=True)
    refuse_oversized(policy_class, config, policy_kwargs, [base_weights, files[ADAPTER_WEIGHTS_FILE]], peft_config)
    policy = load_policy(policy_class, base, config, {}, policy_kwargs)
    add_adapter(policy.model, peft_config)
    load_adapter_state(policy.model, load_file(files[ADAPTER_WEIGHTS_FILE]), files[ADAPTER_WEIGHTS_FILE])
    buffers = load_file(files[BUFFERS_FILE])
    if set(buffers) != set(POLICY_BUFFERS):
        raise KeyError(f"{files[BUFFERS_FILE]} holds {sorted(buffers)}, expected {sorted(POLICY_BUFFERS)}")
    with torch.no_grad():
        for name in POLICY_BUFFERS:
            getattr(policy, name).copy_(buffers[name])
    policy.teacher_file = (
        checkpoint_file(name_or_path, TEACHER_FILE, hub_kwargs, required=False)
        if config.verification_enabled
        else None
    )
    return policy


def checkpoint_file(name_or_path, filename: str, hub_kwargs: dict, required: bool) -> str | None:
    """Path of `filename` in a local checkpoint directory or a Hub repo. None only where the
    file is optional and known to be absent: the directory lacks it, the Hub answers that the
    repo has no such file, or (offline) the Hub cache recorded that answer. Any other failure
    (offline and not cached, a network or permission error) is an error: an optional file that
    cannot be read must not silently start a fresh teacher.

    The file must be a regular file of the checkpoint (`refuse_irregular`): a ValueError otherwise."""
    if os.path.isdir(name_or_path):
        path = os.path.join(name_or_path, filename)
        if os.path.lexists(path):
            refuse_irregular(path, filename, inside=None)
            return path
        if required:
            raise FileNotFoundError(f"{filename} not found in the checkpoint directory {name_or_path}")
        return None
    try:
        path = hf_hub_download(repo_id=str(name_or_path), filename=filename, **hub_kwargs)
    except Exception as error:
        if not required and repo_lacks_file(error, str(name_or_path), filename, hub_kwargs):
            return None
        if isinstance(error, RemoteEntryNotFoundError):
            raise
        raise FileNotFoundError(  # offline, unknown or gated repo, network error
            f"Could not get {filename} of {name_or_path!r} from the Hugging Face Hub ({type(error).__name__}). "
            "Offline, pass a local directory that holds it: --policy.pretrained_path=<dir> "
            "(or --policy.path=<dir> for lerobot-eval)."
        ) from error
    refuse_irregular(path, filename, inside=Path(path).parents[2])  # <repo cache>/snapshots/<revision>/<file>
    return path


def refuse_irregular(path: str, filename: str, inside: Path | None) -> None:
    """Raise ValueError unless `path` is a regular file, checked without following a link: a link
    reads a file from outside the checkpoint, and opening a FIFO or a device blocks or never ends.
    A Hub download is the cache's link to its blob: followed, it must stay `inside` the repo's cache."""
    if inside is not None and os.path.islink(path):
        target = Path(os.path.realpath(path))
        if not target.is_relative_to(Path(os.path.realpath(inside))):
            raise ValueError(f"{filename} is a link out of the Hub cache's repo folder: not a file of the checkpoint")
        path = str(target)
    if kind := irregular(path):
        raise ValueError(f"{filename} is {kind}: a checkpoint's files are regular files inside it (copy the file in)")


def irregular(path) -> str | None:
    """What `path` is when it is not a regular file, checked without following a link; else None."""
    mode = os.lstat(path).st_mode
    if stat.S_ISREG(mode):
        return None
    return "a symlink" if stat.S_ISLNK(mode) else "a FIFO" if stat.S_ISFIFO(mode) else "not a regular file"


def repo_lacks_file(error: Exception, repo_id: str, filename: str, hub_kwargs: dict) -> bool:
    """Whether a failed Hub download means "the repo has no such file": the Hub said so, or
    offline, its cache holds that answer from an earlier download (`.no_exist`)."""
    if isinstance(error, RemoteEntryNotFoundError):
        return True
    cached = try_to_load_from_cache(
        repo_id, filename, cache_dir=hub_kwargs.get("cache_dir"), revision=hub_kwargs.get("revision")
    )
    return isinstance(error, LocalEntryNotFoundError) and cached is _CACHED_NO_EXIST


def load_state_dict_strictly(
    module: nn.Module,
    state: dict[str, Tensor],
    allowed_missing: tuple[str, ...] = (),
    exclude: tuple[str, ...] = (),
) -> list[str]:
    """`load_state_dict` that fails on any unexpected key and on missing keys outside
    `allowed_missing` (prefixes). Keys under `exclude` are not expected; a key whose tensor is
    tied to a loaded key (safetensors stores shared tensors once) counts as loaded.
    Returns the allowed missing keys."""
    expected = {k: v for k, v in module.state_dict(keep_vars=True).items() if not k.startswith(exclude)}
    unexpected = sorted(set(state) - set(expected))
    if unexpected:
        raise KeyError(
            f"Unexpected keys in the checkpoint (architecture or config mismatch): {unexpected[:20]}"
        )
    loaded_tensors = {id(expected[k]) for k in state}
    missing = sorted(k for k in expected if k not in state and id(expected[k]) not in loaded_tensors)
    not_allowed = [k for k in missing if not k.startswith(allowed_missing)]
    if not_allowed:
        raise KeyError(f"Keys missing from the checkpoint: {not_allowed[:20]} ({len(not_allowed)} in all)")
    module.load_state_dict(state, strict=False)
    return missing
