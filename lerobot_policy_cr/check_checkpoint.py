"""Whether loading a checkpoint runs anything a checkpoint file names, file by file.

    python -m lerobot_policy_cr.check_checkpoint <checkpoint dir or Hub repo id>

LeRobot's processor loader (`DataProcessorPipeline.from_pretrained`, which `lerobot-eval`,
`lerobot-train` and LeRobot's policy server call through `make_pre_post_processors`) builds each
step of `policy_preprocessor.json` / `policy_postprocessor.json` either by `registry_name` or by
`"class": "<module>.<name>"`, which it imports and calls with the step's `config`: a checkpoint
file can name any importable callable, and importing a module runs it. Nothing in LeRobot can be
told not to. So CR checks the files before anything loads them: `CRPolicy.from_pretrained` refuses
a checkpoint with any refusal below, and `lerobot-eval` and `lerobot-train` make the policy before
they load its processors, so they stop there; the policy server checks its checkpoint at start.

A checkpoint passes when
- config.json is a `cr` policy's (or π0.5's, the base of a warm start), names no file the policy
  writes (`latent_codes_file` is set on the command line, never by a checkpoint) and keeps each
  field that scales a call's cost within `COST_LIMITS`;
- each processor step is named only by a registry name among the steps CR writes (π0.5's own
  prompt and tokenizer steps too, for a π0.5 base), with a `config` dict and, where it has one, a
  `state_file` that is a plain `.safetensors` file name of the checkpoint;
- an adapter's adapter_config.json names a base other than the checkpoint itself, and no regular
  expression but CR's default targets (PEFT matches them against every module name).
Safetensors files hold tensors only and are read as such; a config that would build a network over
twice the size of its weights file is refused before it is built (`checkpoints.refuse_oversized`).
"""

import json
import os
import re
import sys
from pathlib import Path

from .adapters import ADAPTER_CONFIG_FILE, default_targets
from .checkpoints import checkpoint_file

CONFIG_FILE = "config.json"
PREPROCESSOR_FILE = "policy_preprocessor.json"
POSTPROCESSOR_FILE = "policy_postprocessor.json"
CR_STEPS = {
    PREPROCESSOR_FILE: {
        "rename_observations_processor", "to_batch_processor", "relative_actions_processor",
        "normalizer_processor", "cr_prepare_state_tokenizer_processor_step", "cr_tokenizer_processor",
        "device_processor",
    },
    POSTPROCESSOR_FILE: {
        "unnormalizer_processor", "cr_constant_action_dims_processor", "absolute_actions_processor",
        "device_processor",
    },
}  # fmt: skip
PI05_STEPS = {PREPROCESSOR_FILE: {"pi05_prepare_state_tokenizer_processor_step", "tokenizer_processor"}}
STEP_FIELDS = {"registry_name", "config", "state_file"}
CR_TARGET_REGEXES = {default_targets(use_thoughts)["target_modules"] for use_thoughts in (True, False)}
PLAIN_NAME = re.compile(r"[A-Za-z0-9_.]{1,200}")
POLICY_TYPES = ("cr", "pi05")
# The config fields whose value scales one call's time or memory without adding a weight (the
# chunk's attention mask grows with chunk_size², the thoughts and denoising steps run one after
# another), each bounded far above π0.5's and CR's values (50 / 16, 10, 200, 2, 224, 32).
COST_LIMITS = {
    "chunk_size": 1000, "n_action_steps": 1000, "num_inference_steps": 100, "tokenizer_max_length": 2048,
    "num_thought_slots": 64, "image_resolution": 1024, "max_state_dim": 1024, "max_action_dim": 1024,
}  # fmt: skip


def read_json(path: str, name: str) -> tuple[object, str | None]:
    """The file's JSON value, or a refusal."""
    try:
        with open(path, encoding="utf-8") as file:
            return json.load(file), None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        return None, f"{name}: not readable JSON ({type(error).__name__})"


def config_refusals(config) -> list[str]:
    if not isinstance(config, dict) or config.get("type") not in POLICY_TYPES:
        return [f"{CONFIG_FILE}: 'type' is not one of {POLICY_TYPES}"]
    refusals = []
    if config.get("latent_codes_file"):
        refusals.append(
            f"{CONFIG_FILE}: 'latent_codes_file' names a file the policy would write; a checkpoint may "
            "not choose one: remove it and pass --policy.latent_codes_file=<file> when you evaluate"
        )
    for name, limit in COST_LIMITS.items():
        values = config.get(name)
        values = values if isinstance(values, list) else [values]
        if any(type(v) is not int or not 1 <= v <= limit for v in values if v is not None):
            refusals.append(f"{CONFIG_FILE}: {name!r} is not an int from 1 to {limit}, the most a CR call may cost")  # fmt: skip
    return refusals


def processor_refusals(pipeline, name: str, policy_type: str) -> list[str]:
    """Each step of a processor file that LeRobot's loader would build by import or that CR does not write."""
    if not isinstance(pipeline, dict) or not isinstance(pipeline.get("steps"), list):
        return [f"{name}: not a processor file (a dict with a 'steps' list)"]
    allowed = CR_STEPS[name] | (PI05_STEPS.get(name, set()) if policy_type == "pi05" else set())
    refusals = []
    for index, step in enumerate(pipeline["steps"]):
        where = f"{name}: step {index}"
        if not isinstance(step, dict):
            refusals.append(f"{where} is not a dict")
        elif "class" in step:
            refusals.append(
                f"{where} names a class by import path ('class'): LeRobot's loader would import and "
                "call it; CR's steps are named by 'registry_name' only"
            )
        elif unknown := sorted(set(step) - STEP_FIELDS, key=str):
            refusals.append(f"{where} has fields {unknown[:5]!r} beyond {sorted(STEP_FIELDS)}"[:300])
        elif step.get("registry_name") not in allowed:
            refusals.append(f"{where}: 'registry_name' is not one of the steps CR writes ({sorted(allowed)})")
        elif not isinstance(step.get("config", {}), dict):
            refusals.append(f"{where}: 'config' is not a dict")
        elif "state_file" in step and not is_plain_state_file(step["state_file"]):
            refusals.append(f"{where}: 'state_file' is not a plain .safetensors file name of the checkpoint")
    return refusals


def is_plain_state_file(name) -> bool:
    return (
        isinstance(name, str)
        and name.endswith(".safetensors")
        and name == os.path.basename(name)
        and name not in (".", "..")
        and "\\" not in name
    )


def adapter_refusals(adapter, name_or_path: str) -> list[str]:
    """The base must be another checkpoint; PEFT runs each regular expression of the config over
    every module name, and a stranger's may never end (catastrophic backtracking holds the GIL):
    only CR's default targets are a regex, other targets a list of module names."""
    base = adapter.get("base_model_name_or_path") if isinstance(adapter, dict) else None
    if not isinstance(base, str) or not base:
        return [f"{ADAPTER_CONFIG_FILE}: 'base_model_name_or_path' names no base"]
    if same_checkpoint(base, name_or_path):
        return [f"{ADAPTER_CONFIG_FILE}: 'base_model_name_or_path' names the checkpoint itself"]
    return pattern_refusals(adapter)


def pattern_refusals(adapter: dict) -> list[str]:
    """The regular expressions of a PEFT config (`adapter_refusals`), checked on a run's own
    --peft flags too, so that no run writes an adapter it could not load back."""
    refusals = []
    for name in ("target_modules", "exclude_modules"):
        value = adapter.get(name)
        if not (value is None or isinstance(value, str) and value in CR_TARGET_REGEXES or is_list_of_names(value)):
            refusals.append(f"{ADAPTER_CONFIG_FILE}: {name!r} is a regular expression other than CR's default targets: list the module names instead")  # fmt: skip
    for name in ("rank_pattern", "alpha_pattern", "layers_pattern"):
        if adapter.get(name):
            refusals.append(f"{ADAPTER_CONFIG_FILE}: {name!r} holds regular expressions: CR's adapters have none")
    return refusals


def is_list_of_names(value) -> bool:
    return isinstance(value, list | tuple | set) and all(isinstance(v, str) and PLAIN_NAME.fullmatch(v) for v in value)


def same_checkpoint(a: str, b: str) -> bool:
    if os.path.isdir(a) and os.path.isdir(b):
        return Path(a).resolve() == Path(b).resolve()
    return a.rstrip("/") == b.rstrip("/")


def report(name_or_path, hub_kwargs: dict | None = None) -> dict[str, list[str]]:
    """{file: refusals} for each file of the checkpoint that names code, a file or a checkpoint;
    an empty list is a file that passed. Files it does not have are not listed."""
    hub_kwargs = hub_kwargs or {}
    name_or_path = str(name_or_path)
    found = {
        name: checkpoint_file(name_or_path, name, hub_kwargs, required=False)
        for name in (CONFIG_FILE, PREPROCESSOR_FILE, POSTPROCESSOR_FILE, ADAPTER_CONFIG_FILE)
    }
    results, policy_type = {}, None
    for name, path in found.items():
        if path is None:
            continue
        value, unreadable = read_json(path, name)
        if unreadable:
            results[name] = [unreadable]
        elif name == CONFIG_FILE:
            results[name] = config_refusals(value)
            policy_type = value.get("type") if isinstance(value, dict) else None
        elif name == ADAPTER_CONFIG_FILE:
            results[name] = adapter_refusals(value, name_or_path)
        else:
            results[name] = processor_refusals(value, name, policy_type)
    return results


def refuse_unsafe(name_or_path, hub_kwargs: dict | None = None) -> None:
    """Raise ValueError, naming each file and field, unless the checkpoint passes `report`."""
    if refusals := [line for lines in report(name_or_path, hub_kwargs).values() for line in lines]:
        raise ValueError(
            f"Refusing to load {name_or_path}: loading it would run or write what its files name "
            f"(python -m lerobot_policy_cr.check_checkpoint {name_or_path}):\n  " + "\n  ".join(refusals)
        )


def main(argv: list[str] | None = None) -> int:
    """Print each file's verdict; exit status 1 when any file is refused."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    results = report(args[0])
    if not results:
        print(f"{args[0]} holds no {CONFIG_FILE}, processor file or {ADAPTER_CONFIG_FILE}: not a checkpoint")
        return 1
    for name, refusals in results.items():
        print(f"{name}: " + ("passes: loading it runs nothing beyond CR's steps" if not refusals else "REFUSED"))
        for refusal in refusals:
            print(f"  {refusal}")
    return 1 if any(results.values()) else 0


if __name__ == "__main__":
    sys.exit(main())
