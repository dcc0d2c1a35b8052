"""CR's processors: π0.5's pipeline with the tokenizer taken from `policy.tokenizer_name`.

raw -> rename -> batch dim -> relative actions -> QUANTILES normalise -> state-in-prompt ->
tokenise -> device; and back: unnormalise -> exact constant dims -> absolute actions -> cpu
(π0.5's order, plus the constant dims).
"""

import logging
from dataclasses import dataclass, field
from typing import Any

import torch
from lerobot.lerobot_types import EnvTransition, TransitionKey
from lerobot.policies.pi05.processor_pi05 import Pi05PrepareStateTokenizerProcessorStep
from lerobot.processor import (
    AbsoluteActionsProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStep,
    ProcessorStepRegistry,
    RelativeActionsProcessorStep,
    TokenizerProcessorStep,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)
from lerobot.utils.constants import ACTION, OBS_STATE

from .configuration_cr import CRConfig
from .tiny_tokenizer import load_tokenizer


@ProcessorStepRegistry.register(name="cr_tokenizer_processor")
@dataclass
class CRTokenizerProcessorStep(TokenizerProcessorStep):
    """LeRobot's tokenizer step that also resolves the packaged tiny tokenizer by name and
    says what to pass when a Hub tokenizer cannot be downloaded."""

    def __post_init__(self):
        if self.tokenizer is not None or self.tokenizer_name is None:
            super().__post_init__()
        else:
            self.input_tokenizer = load_tokenizer(self.tokenizer_name)

    def _tokenize_text(self, text: str | list[str]) -> dict[str, torch.Tensor]:
        """LeRobot's tokenisation; with `truncation=False` (the policy server sets it) a prompt
        longer than `max_length` is an error, not a longer sequence: π0.5's prompt ends with the
        state, which a cut would drop."""
        if not self.truncation:
            lengths = [len(ids) for ids in self.input_tokenizer([text] if isinstance(text, str) else text)["input_ids"]]
            if max(lengths) > self.max_length:
                raise ValueError(
                    f"a prompt (task and state) of {max(lengths)} tokens is over the checkpoint's "
                    f"tokenizer_max_length={self.max_length}: the policy would not read the state; send a shorter task"
                )
        return super()._tokenize_text(text)


@ProcessorStepRegistry.register(name="cr_prepare_state_tokenizer_processor_step")
@dataclass
class CRPrepareStateTokenizerProcessorStep(Pi05PrepareStateTokenizerProcessorStep):
    """π0.5's prompt "Task: ..., State: <256-bin digits>;\\nAction: ", with errors that name the fix.

    `default_task` stands in for an empty task string (envs such as pusht give none).
    """

    default_task: str | None = None

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        if transition.get(TransitionKey.OBSERVATION, {}).get(OBS_STATE) is None:
            raise ValueError(
                f"CR needs '{OBS_STATE}' (it is written into the prompt): the dataset or robot has no state; "
                "map yours to it with --rename_map or record one."
            )
        complementary = transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}
        tasks = complementary.get(self.task_key)
        if self.default_task and isinstance(tasks, (list, tuple)):
            tasks = [task if isinstance(task, str) and task.strip() else self.default_task for task in tasks]
            transition = {
                **transition,
                TransitionKey.COMPLEMENTARY_DATA: {**complementary, self.task_key: tasks},
            }
        if tasks is None or (
            not isinstance(tasks, str) and any(not isinstance(t, str) or not t.strip() for t in tasks)
        ):
            raise ValueError(
                f"CR needs a task string per sample under '{self.task_key}' (the language instruction); "
                f"got {tasks!r}. Pass task=... to the robot/env, set the dataset's tasks, or, for envs "
                "that give none, train with --policy.default_task=<instruction> (saved with the processors)."
            )
        return super().__call__(transition)

    def get_config(self) -> dict[str, Any]:
        return {
            "max_state_dim": self.max_state_dim,
            "task_key": self.task_key,
            "default_task": self.default_task,
        }


@ProcessorStepRegistry.register(name="cr_constant_action_dims_processor")
@dataclass
class ConstantActionDimsProcessorStep(ProcessorStep):
    """Write back the exact value of action dims that are constant in the dataset (min == max,
    e.g. HSR's zero padding dims): QUANTILES unnormalisation of such a dim gives
    q01 + (y + 1) * eps / 2, close to but not the constant."""

    dims: list[int] = field(default_factory=list)
    values: list[float] = field(default_factory=list)

    @classmethod
    def from_stats(cls, action_stats: dict | None) -> "ConstantActionDimsProcessorStep":
        if not action_stats or "min" not in action_stats or "max" not in action_stats:
            return cls()
        low, high = (
            torch.as_tensor(action_stats["min"]).flatten(),
            torch.as_tensor(action_stats["max"]).flatten(),
        )
        dims = torch.nonzero(low == high).flatten().tolist()
        return cls(dims=dims, values=low[dims].tolist())

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        action = transition.get(TransitionKey.ACTION)
        if not self.dims or not isinstance(action, torch.Tensor):
            return transition
        action = action.clone()
        action[..., self.dims] = torch.tensor(self.values, dtype=action.dtype, device=action.device)
        return {**transition, TransitionKey.ACTION: action}

    def get_config(self) -> dict[str, Any]:
        return {"dims": self.dims, "values": self.values}

    def transform_features(self, features):
        return features


def statistics_refusals(stats: dict | None, source: str) -> list[str]:
    """One line per statistic of `stats` ({key: {statistic: values}}) that is not finite, and per
    pair whose low exceeds its high (min/max, q01/q99) or std below 0: a NaN bound refuses nothing
    (every comparison with NaN is false), and NaN statistics normalise every value to NaN. Values
    are read as the float32 LeRobot normalises with (1e39 is inf there)."""
    refusals = []
    for key, values in (stats or {}).items():
        if not isinstance(values, dict):
            refusals.append(f"{source}: '{key}' is not a dict of statistics")
            continue
        tensors = {}
        for name, value in values.items():
            try:
                tensors[name] = torch.as_tensor(value, dtype=torch.float32)
            except (TypeError, ValueError, RuntimeError):
                refusals.append(f"{source}: '{key}' {name} is not an array of numbers")
                continue
            if not bool(torch.isfinite(tensors[name]).all()):
                dims = torch.nonzero(~torch.isfinite(tensors[name].flatten())).flatten().tolist()
                refusals.append(f"{source}: '{key}' {name} is not finite (as float32) at dims {dims[:8]}")
        for low, high in (("min", "max"), ("q01", "q99")):
            if low in tensors and high in tensors and tensors[low].shape == tensors[high].shape:
                if bool((tensors[low] > tensors[high]).any()):
                    refusals.append(f"{source}: '{key}' {low} exceeds {high}")
        if "std" in tensors and bool((tensors["std"] < 0).any()):
            refusals.append(f"{source}: '{key}' std is negative")
    return refusals


def repair_degenerate_quantiles(stats: dict | None) -> dict | None:
    """Stats whose q01 == q99 on a dim that does vary (max > min) get that dim's min/max instead.

    LeRobot aggregates per-episode quantiles, so a dim that is constant within each episode but
    differs between episodes (TX-G2's head and waist) ends with q01 == q99 < max - min, and
    QUANTILES normalisation then divides by eps (losses of 1e14). Truly constant dims
    (min == max) are kept: they normalise to -1 and `ConstantActionDimsProcessorStep` returns
    their value exactly.
    """
    if not stats:
        return stats
    repaired = dict(stats)
    for key in (OBS_STATE, ACTION):
        values = stats.get(key, {})
        if not all(q in values for q in ("q01", "q99", "min", "max")):
            continue
        q01, q99, low, high = (
            torch.as_tensor(values[q], dtype=torch.float32) for q in ("q01", "q99", "min", "max")
        )
        degenerate = (q99 - q01 <= 1e-6) & (high - low > 1e-6)
        if degenerate.any():
            logging.warning(
                "CR: '%s' dims %s have q01 == q99 but vary between episodes: normalising them with min/max",
                key, torch.nonzero(degenerate).flatten().tolist(),
            )  # fmt: skip
            repaired[key] = {
                **values,
                "q01": torch.where(degenerate, low, q01),
                "q99": torch.where(degenerate, high, q99),
            }
    return repaired


def make_cr_pre_post_processors(
    config: CRConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """CR's processors for `config` and a dataset's statistics, which must be finite with low <= high
    (`statistics_refusals`): the unnormalizer's are the action bound (`action_bound.py`)."""
    if refusals := statistics_refusals(dataset_stats, "the dataset's statistics (meta/stats.json)"):
        raise ValueError(
            refusals[0] + f" ({len(refusals)} such in all): recompute them "
            "(python -m lerobot_policy_cr.check_dataset <repo_id> --root <dir> shows them all)"
        )
    relative_step = RelativeActionsProcessorStep(
        enabled=config.use_relative_actions,
        exclude_joints=config.relative_exclude_joints,
        action_names=config.action_feature_names,
    )
    dataset_stats = repair_degenerate_quantiles(dataset_stats)
    steps = make_default_policy_processor_steps(config, dataset_stats)
    input_steps: list[ProcessorStep] = [
        steps.rename_observations,
        steps.add_batch_dim,
        relative_step,
        steps.normalize,  # before the prompt: the state is discretised from [-1, 1]
        CRPrepareStateTokenizerProcessorStep(
            max_state_dim=config.max_state_dim, default_task=config.default_task
        ),
        CRTokenizerProcessorStep(
            tokenizer_name=config.tokenizer_name,
            max_length=config.tokenizer_max_length,
            padding_side="right",
            padding="max_length",
        ),
        steps.to_device,
    ]
    output_steps: list[ProcessorStep] = [
        steps.unnormalize,
        ConstantActionDimsProcessorStep.from_stats((dataset_stats or {}).get(ACTION)),
        AbsoluteActionsProcessorStep(enabled=config.use_relative_actions, relative_step=relative_step),
        steps.to_cpu,
    ]
    return make_policy_processor_pipelines(input_steps=input_steps, output_steps=output_steps)
