"""Whether a checkpoint is what CR writes, every value checked, before anything loads it.

    python -m lerobot_policy_cr.check_checkpoint <checkpoint dir or Hub repo id> [--resume] [--tokenizer_name=<trusted>]

LeRobot's processor loader (`DataProcessorPipeline.from_pretrained`, which `lerobot-eval`,
`lerobot-train`, `lerobot-rollout` and LeRobot's policy server call through
`make_pre_post_processors`) builds each step of `policy_preprocessor.json` /
`policy_postprocessor.json` by `registry_name` or by `"class": "<module>.<name>"`, which it imports
and calls with the step's `config`; the step then acts on those values, and its statistics bound
the actions. So CR checks the files before anything loads them: `CRPolicy.from_pretrained` refuses
a checkpoint with any refusal below, and `lerobot-eval`, `lerobot-train` and `lerobot-rollout` make
the policy before they load its processors, so they stop there; the policy server checks its
checkpoint at start.

One rule: a checkpoint passes when it is what CR writes.
- Every file read from it is a regular file inside it (`checkpoints.checkpoint_file`: no link,
  FIFO or device); JSON and statistics files are at most `MAX_FILE_BYTES`.
- config.json is there and decodes as `CRConfig` (as `PI05Config` for a π0.5 base of a warm
  start), so every field is within its limits and one call's lengths within `CALL_LIMITS`
  (`configuration_cr.cost_refusals`), and its run-time fields
  (`configuration_cr.RUN_TIME_FIELDS`, how a run acts) are at their defaults: the command line's.
- Each processor file is, step for step and value for value, what CR's processor factory writes
  for that config.json and the checkpoint's own statistics (π0.5's factory for a π0.5 base, whose
  config.json says "pi05"), but for the rename map, which
  every LeRobot loader replaces with its own `--rename_map`. Its statistics files hold the same
  keys and shapes, finite, low <= high (`processor_cr.statistics_refusals`).
- Its tokenizer is PaliGemma's or the packaged one, unless the command line names it
  (`tokenizer_refusals`): a tokenizer's files are outside the checkpoint and run on every call.
- An adapter (adapter_config.json) is a LoRA on a base other than the checkpoint, names no regular
  expression but CR's default targets, and the rank its weights hold.
- train_config.json's policy is config.json's (a latent-codes file aside) and, when the run is
  resumed (`--config_path` names it: `resumes`), its output_dir is the run that holds the
  checkpoint, its training_state/ holds regular files of bounded size, and it adds no adapter the
  checkpoint does not hold.
- A config handed to the policy with the checkpoint (LeRobot's CLIs read config.json at the Hub's
  main revision and load the checkpoint at `pretrained_revision`; a resumed run hands over its
  train_config.json's policy) sets no run-time field, to the leaf, that the command line does not
  name, by a flag or a config file of the user's own (`handed_config_refusals`).
Safetensors files hold tensors only; a config that would build a network (adapter included) over
twice the size of its weights is refused before it is built (`checkpoints.refuse_oversized`).
"""

import argparse
import dataclasses
import json
import os
import sys
import tempfile
from pathlib import Path

import draccus
import torch
import yaml
from lerobot.configs import parser
from lerobot.policies.pi05.configuration_pi05 import PI05Config
from safetensors import safe_open
from safetensors.torch import load_file

from .adapters import ADAPTER_CONFIG_FILE, ADAPTER_WEIGHTS_FILE, default_targets
from .checkpoints import checkpoint_file
from .configuration_cr import PALIGEMMA_TOKENIZER, RUN_TIME_FIELDS, CRConfig, cost_refusals, run_time_defaults
from .tiny_tokenizer import PACKAGED_TOKENIZER

CONFIG_FILE = "config.json"
TRAIN_CONFIG_FILE = "train_config.json"
PREPROCESSOR_FILE = "policy_preprocessor.json"
POSTPROCESSOR_FILE = "policy_postprocessor.json"
PROCESSOR_FILES = (PREPROCESSOR_FILE, POSTPROCESSOR_FILE)
MAX_FILE_BYTES = 1 << 20  # a JSON file or a statistics file: CR's are a few KB
TRAINING_STATE_PER_WEIGHT = 4  # a resumed run's optimizer state: Adam's two float32 moments of bfloat16 weights
POLICY_TYPES = {"cr": CRConfig, "pi05": PI05Config}
RENAME_STEP = "rename_observations_processor"
STATISTICS = ("min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99")
CR_TARGET_REGEXES = {default_targets(use_thoughts)["target_modules"] for use_thoughts in (True, False)}
LORA_DEFAULT_RANK = 8  # peft.LoraConfig's r where adapter_config.json has none
TRAIN_LIMITS = {"batch_size": 65536, "num_workers": 256}


# ------------------------------------------------------------------------------ files
def read_json(path: str, name: str) -> tuple[object, str | None]:
    """The file's JSON value, or a refusal."""
    if os.path.getsize(path) > MAX_FILE_BYTES:
        return None, f"{name}: over {MAX_FILE_BYTES} bytes: CR writes a few KB"
    try:
        with open(path, encoding="utf-8") as file:
            return json.load(file), None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as error:
        return None, f"{name}: not readable JSON ({type(error).__name__})"


def read_statistics(path: str, name: str) -> tuple[dict[str, torch.Tensor] | None, str | None]:
    """A processor's statistics file: its tensors, or a refusal."""
    if os.path.getsize(path) > MAX_FILE_BYTES:
        return None, f"{name}: over {MAX_FILE_BYTES} bytes: CR's statistics are a few KB"
    try:
        return load_file(path), None
    except Exception as error:  # safetensors' header or data errors
        return None, f"{name}: not a safetensors file ({type(error).__name__})"


def first_line(error: BaseException) -> str:
    """The first line of the error that caused `error` (draccus wraps the config's own)."""
    while error.__cause__ is not None or error.__context__ is not None:
        error = error.__cause__ or error.__context__
    return (str(error).strip().splitlines() or [type(error).__name__])[0][:300]


# ------------------------------------------------------------------------------ config.json
def decode_config(value, name: str = CONFIG_FILE):
    """(the config, refusals): config.json's dict decoded as LeRobot decodes it (draccus, with
    every `__post_init__` check), the limits and the run-time fields checked."""
    policy_type = value.get("type") if isinstance(value, dict) else None
    if policy_type not in POLICY_TYPES:
        return None, [f"{name}: 'type' is not one of {tuple(POLICY_TYPES)}"]
    fields = {k: v for k, v in value.items() if k != "type"}
    with tempfile.TemporaryDirectory() as tmp:
        file = Path(tmp) / CONFIG_FILE
        file.write_text(json.dumps(fields))
        try:
            with draccus.config_type("json"):
                config = draccus.parse(POLICY_TYPES[policy_type], str(file), args=[])
        except (Exception, SystemExit) as error:  # draccus exits on what argparse refuses
            return None, [f"{name}: does not decode as {POLICY_TYPES[policy_type].__name__}: {first_line(error)}"]
    refusals = [f"{name}: {refusal}" for refusal in cost_refusals(config)]
    defaults = run_time_defaults(POLICY_TYPES[policy_type])
    for field, default in defaults.items():
        if field in fields and fields[field] != default:
            refusals.append(
                f"{name}: {field!r} is set: how a run acts is the command line's, never a checkpoint's: "
                f"remove it and pass --policy.{field}=... when you run the policy"
            )
    return config, refusals


def command_line_arg(name: str, args: list[str] | None = None) -> str | None:
    """The value the command line `args` (default sys.argv's) gives `--name`: its last, as draccus
    reads it (LeRobot's `parser.parse_arg` returns the first)."""
    args = sys.argv[1:] if args is None else args
    for index in reversed(range(len(args))):
        if (value := parser.parse_arg(name, args[index : index + 2])) is not None:
            return value
    return None


def config_file_arg(args: list[str] | None) -> Path | None:
    """The file `--config_path` names in `args` (default sys.argv's), as LeRobot's CLIs read it
    (`parser.wrap`: the first; a directory stands for the train_config.json in it); None for no
    local file."""
    if not (value := parser.parse_arg("config_path", args)) or not os.path.exists(value):
        return None
    return Path(value) / TRAIN_CONFIG_FILE if os.path.isdir(value) else Path(value)


def resumes(checkpoint, args: list[str] | None = None) -> bool:
    """Whether the command line `args` (default sys.argv's) resumes the run that holds `checkpoint`:
    lerobot-train resumes the checkpoint whose train_config.json `--config_path` names, whether
    `--resume` or the file itself (`"resume": true`) asked for it."""
    file = config_file_arg(args)
    return file is not None and os.path.isdir(checkpoint) and file.resolve().parent == Path(checkpoint).resolve()


def config_file_fields(checkpoint, args: list[str]) -> dict[str, object]:
    """{field: value} of the policy fields, dotted to the leaf (`rtc_config.enabled`), that a
    `--config_path` file of the user's own sets (YAML or JSON, as LeRobot reads one); a file in the
    checkpoint (a resumed run's train_config.json) is the checkpoint's, and sets none."""
    file = config_file_arg(args)
    if file is None or file.suffix not in (".json", ".yaml", ".yml") or not file.is_file():
        return {}
    if os.path.isdir(checkpoint) and file.resolve().is_relative_to(Path(checkpoint).resolve()):
        return {}
    text = file.read_text()
    content = json.loads(text) if file.suffix == ".json" else yaml.safe_load(text)
    policy = content.get("policy") if isinstance(content, dict) else None
    return dotted_leaves(policy, "") if isinstance(policy, dict) else {}


def dotted_leaves(value, path: str) -> dict[str, object]:
    """{dotted path: leaf} of a dataclass or a dict, nested ones included (`path` itself for a leaf)."""
    if dataclasses.is_dataclass(value):
        value = {f.name: getattr(value, f.name) for f in dataclasses.fields(value)}
    if not isinstance(value, dict) or not value:
        return {path: value}
    return {leaf: v for key, item in value.items() for leaf, v in dotted_leaves(item, f"{path}.{key}" if path else key).items()}  # fmt: skip


def handed_config_refusals(config, checkpoint, args: list[str] | None = None) -> list[str]:
    """A config handed to the policy with its `checkpoint` (`CRPolicy.from_pretrained(config=...)`,
    as LeRobot's CLIs do) sets a run-time field, each leaf of a nested one (`rtc_config.enabled`),
    only where the command line `args` (default sys.argv's) names it: a flag, itself or a field
    above it, or a `--config_path` file of the user's own that sets it to that very value
    (`config_file_fields`; LeRobot replaces a file's policy by `--policy.path`'s config.json).
    LeRobot's CLIs read a Hub repo's config.json at its main revision and load (and CR checks) the
    checkpoint at `pretrained_revision`, and a resumed run hands over its train_config.json's
    policy: either may come from a file CR never checked, or from the checkpoint."""
    args = sys.argv[1:] if args is None else args
    flags = {arg.split("=")[0].removeprefix("--policy.") for arg in args if arg.startswith("--policy.")}
    file = config_file_fields(checkpoint, args)  # LeRobot may replace the file's policy: the value must be its

    def is_named(path: str, value) -> bool:
        return any(path == n or path.startswith(f"{n}.") for n in flags) or path in file and file[path] == value

    refusals = []
    for field, default in run_time_defaults(type(config)).items():
        value = getattr(config, field)
        if value == default:
            continue
        made = default is None and dataclasses.is_dataclass(value)  # its leaves against the dataclass's defaults
        leaves, baseline = dotted_leaves(value, field), dotted_leaves(type(value)() if made else default, field)
        differ = [path for path, leaf in leaves.items() if leaf != baseline.get(path) and not is_named(path, leaf)]
        if made and not any(n == field or n.startswith(f"{field}.") for n in (*flags, *file)):
            differ = [field]  # the dataclass itself is chosen: nothing names it or a leaf of it
        refusals += [
            f"policy.{path} is {repr(leaves.get(path, value))[:100]}, but the command line does "
            f"not name it: how a run acts is the command line's (--policy.{path}=...), never a checkpoint's config.json"
            for path in differ
        ]
    return refusals


def model_fields(value: dict) -> dict:
    """A config's fields that say what the model is (the run-time fields and the path it was loaded
    from aside)."""
    return {k: v for k, v in value.items() if k not in (*RUN_TIME_FIELDS, "pretrained_path")}


# ------------------------------------------------------------------------------ processors
def processor_factory(config):
    """The factory whose processors a checkpoint of `config` holds: CR's, or π0.5's for a π0.5
    checkpoint (a warm start's base)."""
    if config.type == "pi05":
        from lerobot.policies.pi05.processor_pi05 import make_pi05_pre_post_processors

        return make_pi05_pre_post_processors
    from .processor_cr import make_cr_pre_post_processors

    return make_cr_pre_post_processors


def expected_processors(config, statistics: dict) -> dict[str, tuple[dict, dict]]:
    """{file: (its JSON, {state file: {key: shape}})} as `processor_factory` writes them for
    `config` and `statistics`."""
    expected = {}
    with tempfile.TemporaryDirectory() as tmp:
        for pipeline in processor_factory(config)(config, statistics):
            pipeline.save_pretrained(tmp)
        for name in PROCESSOR_FILES:
            written = json.loads((Path(tmp) / name).read_text())
            shapes = {
                step["state_file"]: {k: tuple(v.shape) for k, v in load_file(Path(tmp) / step["state_file"]).items()}
                for step in written["steps"]
                if "state_file" in step
            }
            expected[name] = (written, shapes)
    return expected


def unflatten(tensors: dict[str, torch.Tensor]) -> dict[str, dict[str, torch.Tensor]]:
    """{"action.q01": t} -> {"action": {"q01": t}}, as the normalizer flattens them."""
    nested: dict[str, dict[str, torch.Tensor]] = {}
    for key, tensor in tensors.items():
        feature, _, statistic = key.rpartition(".")
        nested.setdefault(feature, {})[statistic] = tensor
    return nested


def statistics_shape_refusals(tensors: dict[str, torch.Tensor], config, name: str) -> list[str]:
    """Each statistic is one LeRobot computes, and a feature config.json declares has it in the
    feature's shape: (dim,) for a state or an action, (channels, 1, 1) for a camera."""
    features = {**config.input_features, **config.output_features}
    refusals = []
    for key, tensor in tensors.items():
        feature, _, statistic = key.rpartition(".")
        if statistic not in STATISTICS:
            refusals.append(f"{name}: {key[:80]!r} is not a statistic LeRobot computes ({', '.join(STATISTICS)})")
        elif tensor.dtype != torch.float32:
            refusals.append(f"{name}: {key!r} is {tensor.dtype}; LeRobot writes statistics as float32")
        elif feature in features and statistic != "count":
            shape = tuple(features[feature].shape)
            wanted = (shape[0], 1, 1) if len(shape) == 3 else shape
            if tuple(tensor.shape) != wanted:
                refusals.append(f"{name}: {key!r} has shape {tuple(tensor.shape)}; config.json's {feature} implies {wanted}")  # fmt: skip
    return refusals


def step_refusals(actual, expected: dict, name: str) -> list[str]:
    """Where a processor file differs from what the factory writes: a step, its registry name,
    its config (by key) or its state file."""
    if not isinstance(actual, dict) or not isinstance(actual.get("steps"), list):
        return [f"{name}: not a processor file (a dict with a 'steps' list)"]
    wanted = expected["steps"]
    named = [
        f"{name}: step {index} is not a dict" if not isinstance(step, dict) else
        f"{name}: step {index} names a class by import path ('class'): LeRobot's loader would import and call it; CR's steps are named by 'registry_name' only"  # fmt: skip
        for index, step in enumerate(actual["steps"])
        if not isinstance(step, dict) or "class" in step
    ]
    if named:
        return named
    if set(actual) != set(expected) or actual.get("name") != expected.get("name"):
        return [f"{name}: its fields or name are not what CR writes"]
    if len(actual["steps"]) != len(wanted):
        return [f"{name}: {len(actual['steps'])} steps; CR writes {len(wanted)} for config.json"]
    refusals = []
    for index, (step, want) in enumerate(zip(actual["steps"], wanted, strict=True)):
        where = f"{name}: step {index}"
        if set(step) != set(want) or step.get("registry_name") != want["registry_name"]:
            refusals.append(f"{where} is not CR's {want['registry_name']!r} (its fields or registry name differ)")
        elif step.get("state_file") != want.get("state_file"):
            refusals.append(f"{where}: 'state_file' is not {want.get('state_file')!r}, the file CR writes")
        elif not isinstance(step["config"], dict):
            refusals.append(f"{where}: 'config' is not a dict")
        else:
            config, want_config = dict(step["config"]), dict(want["config"])
            if want["registry_name"] == RENAME_STEP and is_rename_map(config.get("rename_map")):
                config["rename_map"] = want_config.get("rename_map")  # every loader sets its own
            if differ := sorted(k for k in set(config) | set(want_config) if config.get(k, ...) != want_config.get(k, ...)):  # fmt: skip
                refusals.append(f"{where} ({want['registry_name']}): 'config' differs from what CR writes for config.json in {[str(k)[:40] for k in differ[:5]]}")  # fmt: skip
    return refusals


def is_rename_map(value) -> bool:
    return isinstance(value, dict) and all(isinstance(k, str) and isinstance(v, str) for k, v in value.items())


def processor_report(name_or_path, hub_kwargs: dict, config, files: dict) -> dict[str, list[str]]:
    """{processor file: refusals} for the processor files `files` holds (their JSON values)."""
    from .processor_cr import statistics_refusals

    results = {name: [] for name in PROCESSOR_FILES if name in files}
    statistics, tensors_of = None, {}
    for name in results:
        steps = files[name].get("steps") if isinstance(files[name], dict) else None
        for step in steps if isinstance(steps, list) else []:
            state = step.get("state_file") if isinstance(step, dict) else None
            if not isinstance(state, str) or state in tensors_of:
                continue
            if os.path.basename(state) != state or state in ("", ".", ".."):
                results[name].append(f"{name}: 'state_file' is not a plain file name of the checkpoint")
                continue
            try:
                path = checkpoint_file(name_or_path, state, hub_kwargs, required=True)
            except (FileNotFoundError, ValueError) as error:
                results[name].append(f"{name}: {first_line(error)}")
                continue
            tensors, unreadable = read_statistics(path, state)
            if unreadable:
                results[name].append(unreadable)
                continue
            tensors_of[state] = tensors
            results[name] += statistics_shape_refusals(tensors, config, state)
            results[name] += statistics_refusals(unflatten(tensors), state)
            if name == POSTPROCESSOR_FILE and "unnormalizer" in state:
                statistics = unflatten(tensors)
    if any(results.values()) or config is None:
        return results
    if statistics is None:
        statistics = next((unflatten(t) for t in tensors_of.values()), None)
    try:
        expected = expected_processors(config, statistics)
    except Exception as error:  # π0.5's factory downloads PaliGemma's tokenizer
        factory = processor_factory(config).__name__
        return {name: [f"{name}: cannot build what {factory} writes for config.json, to compare ({first_line(error)})"] for name in results}  # fmt: skip
    for name in results:
        written, shapes = expected[name]
        results[name] += step_refusals(files[name], written, name)
        for state, wanted in shapes.items():
            held = {k: tuple(v.shape) for k, v in tensors_of.get(state, {}).items()}
            if state in tensors_of and held != wanted:
                results[name].append(f"{state}: its keys or shapes are not those CR writes with the checkpoint's statistics")  # fmt: skip
    return results


# ------------------------------------------------------------------------------ adapters
def adapter_refusals(adapter, name_or_path: str, hub_kwargs: dict) -> list[str]:
    """The base must be another checkpoint; PEFT runs each regular expression of the config over
    every module name, and a stranger's may never end (catastrophic backtracking holds the GIL):
    only CR's default targets are a regex, other targets a list of module names. A LoRA rank must
    be the one the adapter weights hold (PEFT allocates r before any weight is read)."""
    base = adapter.get("base_model_name_or_path") if isinstance(adapter, dict) else None
    if not isinstance(base, str) or not base:
        return [f"{ADAPTER_CONFIG_FILE}: 'base_model_name_or_path' names no base"]
    if same_checkpoint(base, name_or_path):
        return [f"{ADAPTER_CONFIG_FILE}: 'base_model_name_or_path' names the checkpoint itself"]
    return peft_refusals(adapter) or rank_refusals(adapter, name_or_path, hub_kwargs)


def peft_refusals(adapter: dict) -> list[str]:
    """What a PEFT config may be (`adapter_refusals`), checked on a run's own --peft flags too, so
    that no run writes an adapter it could not load back: a LoRA (other methods allocate what no
    weight file holds: RandLoRA's projections are buffers of r rows), regular expressions only
    CR's default targets."""
    if adapter.get("peft_type") != "LORA":
        return [f"{ADAPTER_CONFIG_FILE}: 'peft_type' is {str(adapter.get('peft_type'))[:40]!r}: CR trains and loads LoRA adapters only"]  # fmt: skip
    refusals = []
    for name in ("target_modules", "exclude_modules"):
        value = adapter.get(name)
        if not (value is None or isinstance(value, str) and value in CR_TARGET_REGEXES or is_list_of_names(value)):
            refusals.append(f"{ADAPTER_CONFIG_FILE}: {name!r} is a regular expression other than CR's default targets: list the module names instead")  # fmt: skip
    for name in ("rank_pattern", "alpha_pattern", "layers_pattern"):
        if adapter.get(name):
            refusals.append(f"{ADAPTER_CONFIG_FILE}: {name!r} holds regular expressions: CR's adapters have none")
    return refusals


def rank_refusals(adapter: dict, name_or_path: str, hub_kwargs: dict) -> list[str]:
    """A LoRA config's r against the shapes of adapter_model.safetensors: lora_A (r, in), lora_B (out, r)."""
    rank = adapter.get("r", LORA_DEFAULT_RANK)
    if type(rank) is not int or rank < 1:
        return [f"{ADAPTER_CONFIG_FILE}: 'r' is not a positive int"]
    try:
        path = checkpoint_file(name_or_path, ADAPTER_WEIGHTS_FILE, hub_kwargs, required=False)
        if path is None:
            return []  # the adapter loader names the missing file
        with safe_open(path, framework="pt") as weights:
            ranks = {
                shape[0] if ".lora_A." in key else shape[1]
                for key in weights.keys()
                if ".lora_A." in key or ".lora_B." in key
                for shape in [weights.get_slice(key).get_shape()]
            }
    except Exception as error:
        return [f"{ADAPTER_WEIGHTS_FILE}: {first_line(error)}"]
    if ranks != {rank}:
        return [f"{ADAPTER_CONFIG_FILE}: 'r' is {rank}; {ADAPTER_WEIGHTS_FILE} holds LoRA weights of rank {sorted(ranks)[:5]}"]  # fmt: skip
    return []


def is_list_of_names(value) -> bool:
    return isinstance(value, list | tuple | set) and all(
        isinstance(v, str) and 0 < len(v) <= 200 and all(c.isalnum() or c in "_." for c in v) for v in value
    )


def same_checkpoint(a: str, b: str) -> bool:
    if os.path.isdir(a) and os.path.isdir(b):
        return Path(a).resolve() == Path(b).resolve()
    return a.rstrip("/") == b.rstrip("/")


# ------------------------------------------------------------------------------ train_config.json
def train_config_refusals(value, config_value, checkpoint_dir: str, resuming: bool) -> list[str]:
    """A run's train_config.json (LeRobot writes it beside config.json): its policy is config.json's
    but for the run-time fields of the run itself, it writes no latent-codes file, its batch and
    workers are within `TRAIN_LIMITS`, and resumed, its output_dir is the run holding the checkpoint
    (<output_dir>/checkpoints/<step>/pretrained_model)."""
    name = TRAIN_CONFIG_FILE
    if not isinstance(value, dict) or not isinstance(value.get("policy"), dict):
        return [f"{name}: not LeRobot's train config (a dict with a 'policy' dict)"]
    policy = value["policy"]
    _, refusals = decode_config({k: v for k, v in policy.items() if k not in RUN_TIME_FIELDS}, f"{name}: policy")
    if policy.get("latent_codes_file") is not None:
        refusals.append(f"{name}: policy 'latent_codes_file' names a file the run would write: remove it")
    if not refusals and isinstance(config_value, dict) and model_fields(policy) != model_fields(config_value):
        differ = sorted(k for k in model_fields(policy) | model_fields(config_value) if policy.get(k, ...) != config_value.get(k, ...))  # fmt: skip
        refusals.append(f"{name}: its policy is not the checkpoint's config.json (they differ in {[str(k)[:40] for k in differ[:5]]})")  # fmt: skip
    for field, limit in TRAIN_LIMITS.items():
        if field in value and not (type(value[field]) is int and 0 <= value[field] <= limit):
            refusals.append(f"{name}: {field!r} is not an int from 0 to {limit}")
    if resuming:
        if value.get("peft") is not None and not os.path.lexists(Path(checkpoint_dir) / ADAPTER_CONFIG_FILE):
            refusals.append(f"{name}: 'peft' adds an adapter the checkpoint does not hold: a resumed run trains what it saved")  # fmt: skip
        checkpoint = Path(checkpoint_dir).absolute()  # as LeRobot reads the run: beside the path named
        state = checkpoint.parent / "training_state"
        if state.is_symlink() or os.path.lexists(state) and not state.is_dir():
            refusals.append("training_state: not a directory (a link or a file): the resumed run would read it")
        weights = sum(f.stat().st_size for f in checkpoint.glob("*.safetensors"))
        for entry in sorted(state.iterdir()) if state.is_dir() and not state.is_symlink() else []:
            limit = MAX_FILE_BYTES if entry.suffix == ".json" else MAX_FILE_BYTES + TRAINING_STATE_PER_WEIGHT * weights
            if entry.is_symlink() or not entry.is_file():
                refusals.append(f"training_state/{entry.name[:80]}: not a regular file (a link, FIFO or device): the resumed run would read it")  # fmt: skip
            elif entry.stat().st_size > limit:
                refusals.append(f"training_state/{entry.name[:80]}: over {limit} bytes: a run's JSON state is a few KB, its optimizer state within {TRAINING_STATE_PER_WEIGHT}x its weights")  # fmt: skip
        run = Path(os.path.abspath(checkpoint)).parents[2].resolve()
        output_dir = value.get("output_dir")
        if not isinstance(output_dir, str) or Path(output_dir).resolve() != run:
            refusals.append(
                f"{name}: 'output_dir' is not {run}, the run that holds this checkpoint: a resumed run "
                f"writes its checkpoints there; set it to {run} in {name}"
            )
    return refusals


# ------------------------------------------------------------------------------ the checkpoint
def report(
    name_or_path, hub_kwargs: dict | None = None, resuming: bool = False, tokenizer: str | None = None
) -> dict[str, list[str]]:
    """{file: refusals} for each file of the checkpoint that says what it is or how it loads; an
    empty list is a file that passed. Optional files it does not have are not listed. `tokenizer`:
    the tokenizer the command line names (`tokenizer_refusals`)."""
    hub_kwargs = hub_kwargs or {}
    name_or_path = str(name_or_path)
    names = [CONFIG_FILE, *PROCESSOR_FILES, ADAPTER_CONFIG_FILE]
    if os.path.isdir(name_or_path):
        names.append(TRAIN_CONFIG_FILE)  # a local run's; a Hub repo is resumed through a local copy
    results, values = {}, {}
    for name in names:
        try:
            path = checkpoint_file(name_or_path, name, hub_kwargs, required=False)
        except ValueError as error:  # not a regular file of the checkpoint
            results[name] = [f"{name}: {first_line(error)}"]
            continue
        if path is None:
            if name == CONFIG_FILE:
                results[name] = [f"{name}: missing: every checkpoint CR (or π0.5) writes holds its {name}"]
            continue
        values[name], unreadable = read_json(path, name)
        results[name] = [unreadable] if unreadable else []
    config = None
    if CONFIG_FILE in values and not results[CONFIG_FILE]:
        config, results[CONFIG_FILE] = decode_config(values[CONFIG_FILE])
        results[CONFIG_FILE] += tokenizer_refusals(config, tokenizer) if config is not None else []
    processors = {name: values[name] for name in PROCESSOR_FILES if name in values and not results[name]}
    if config is not None and not results[CONFIG_FILE]:
        results |= processor_report(name_or_path, hub_kwargs, config, processors)
    else:
        results |= {name: [f"{name}: not compared: {CONFIG_FILE}, which says what it must be, is refused"] for name in processors}  # fmt: skip
    if ADAPTER_CONFIG_FILE in values and not results[ADAPTER_CONFIG_FILE]:
        results[ADAPTER_CONFIG_FILE] = adapter_refusals(values[ADAPTER_CONFIG_FILE], name_or_path, hub_kwargs)
    if TRAIN_CONFIG_FILE in values and not results[TRAIN_CONFIG_FILE]:
        results[TRAIN_CONFIG_FILE] = train_config_refusals(values[TRAIN_CONFIG_FILE], values.get(CONFIG_FILE), name_or_path, resuming)  # fmt: skip
    return results


def tokenizer_refusals(config, trusted: str | None) -> list[str]:
    """config.json's tokenizer is PaliGemma's, the packaged one, or the one the command line names:
    a tokenizer's files lie outside the checkpoint and run on every call (its pre-tokenizer's
    regular expressions, its vocabulary), so a checkpoint may not choose them."""
    name = getattr(config, "tokenizer_name", None)  # π0.5's config has none: PaliGemma's
    if name == trusted:
        return []
    if name in (None, PALIGEMMA_TOKENIZER) and os.path.exists(PALIGEMMA_TOKENIZER):
        return [
            f"{CONFIG_FILE}: a directory {PALIGEMMA_TOKENIZER!r} in the working directory would be loaded as "
            "PaliGemma's tokenizer (transformers prefers a local path to the Hub): run from another directory"
        ]
    if name in (None, PALIGEMMA_TOKENIZER, PACKAGED_TOKENIZER):
        return []
    return [
        f"{CONFIG_FILE}: 'tokenizer_name' {str(name)[:100]!r} is neither PaliGemma's nor the packaged tokenizer: "
        f"its files would run on every call unchecked; to trust it, pass --policy.tokenizer_name=<the same> "
        "(python -m lerobot_policy_cr.check_checkpoint: --tokenizer_name=<the same>)"
    ]


def checkpoint_type(name_or_path, hub_kwargs: dict | None = None) -> str:
    """config.json's policy type, of a checkpoint `report` passed."""
    return read_json(checkpoint_file(str(name_or_path), CONFIG_FILE, hub_kwargs or {}, required=True), CONFIG_FILE)[0]["type"]  # fmt: skip


def refuse_unsafe(
    name_or_path, hub_kwargs: dict | None = None, resuming: bool = False, tokenizer: str | None = None
) -> None:
    """Raise ValueError, naming each file and field, unless the checkpoint passes `report`."""
    if refusals := [line for lines in report(name_or_path, hub_kwargs, resuming, tokenizer).values() for line in lines]:  # fmt: skip
        raise ValueError(
            f"Refusing to load {name_or_path}: it is not what CR writes "
            f"(python -m lerobot_policy_cr.check_checkpoint {name_or_path}):\n  " + "\n  ".join(refusals)
        )


def main(argv: list[str] | None = None) -> int:
    """Print each file's verdict; exit status 1 when any file is refused."""
    arguments = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    arguments.add_argument("checkpoint", help="a checkpoint directory or a Hub repo id")
    arguments.add_argument("--resume", action="store_true", help="check train_config.json as a resumed run reads it")
    arguments.add_argument("--tokenizer_name", help="the tokenizer you trust, where config.json names another than PaliGemma's")  # fmt: skip
    args = arguments.parse_args(argv)
    sys.stdout.reconfigure(errors="backslashreplace")  # a file's name may hold any code point
    results = report(args.checkpoint, resuming=args.resume, tokenizer=args.tokenizer_name)
    for name, refusals in results.items():
        print(f"{name}: " + ("passes: it is what CR writes" if not refusals else "REFUSED"))
        for refusal in refusals:
            print(f"  {refusal}")
    return 1 if any(results.values()) else 0


if __name__ == "__main__":
    sys.exit(main())
