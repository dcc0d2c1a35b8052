"""The action bound: where an action CR computes may lie, checked wherever the policy acts.

A policy loaded from a checkpoint (`CRPolicy.from_pretrained`) holds the bound of that checkpoint's
action statistics and checks every chunk `predict_action_chunk` computes, so the check runs on
every path that acts: `select_action` (lerobot-eval, lerobot-rollout's sync inference), RTC
(lerobot-rollout's background thread calls `predict_action_chunk`) and the policy server.

Per action dim, with the checkpoint postprocessor's statistics (min/max, or q01/q99 where it has no
min/max) and m = `policy.action_margin`:

    low - m (high - low)  <=  action  <=  high + m (high - low)

The action is compared as the statistics describe it: the policy's output run through the
postprocessor's steps before it adds the state back (`AbsoluteActionsProcessorStep`), i.e.
unnormalised, with the dims constant in the data written back; a relative action is bounded as the
offset from the state it was trained on.
"""

import logging
from dataclasses import dataclass

import torch
from lerobot.processor import (
    AbsoluteActionsProcessorStep,
    DataProcessorPipeline,
    PolicyProcessorPipeline,
    UnnormalizerProcessorStep,
)
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
from lerobot.utils.constants import ACTION

POSTPROCESSOR_FILE = "policy_postprocessor.json"


class ActionOutOfBound(RuntimeError):
    """A chunk with an action outside the checkpoint's bound, or not finite: never returned."""


@dataclass
class ActionBound:
    """`low` and `high` (action_dim,) float64, the margin included; `to_statistics_space` the
    postprocessor's steps that bring the policy's output to the space the statistics describe."""

    low: torch.Tensor
    high: torch.Tensor
    to_statistics_space: DataProcessorPipeline

    @classmethod
    def of_postprocessor(cls, postprocessor, margin: float, source: str = POSTPROCESSOR_FILE) -> "ActionBound":
        """The bound of a loaded CR (or π0.5) postprocessor. Refuses, naming `source` and the dim,
        statistics that are not finite or whose low exceeds their high."""
        steps = list(postprocessor.steps)
        unnormalizer = next((s for s in steps if isinstance(s, UnnormalizerProcessorStep)), None)
        absolute = next((i for i, s in enumerate(steps) if isinstance(s, AbsoluteActionsProcessorStep)), None)
        if unnormalizer is None or absolute is None:
            raise ValueError(f"{source}: no unnormalizer or absolute-actions step: not a CR postprocessor")
        stats = {k.removeprefix(f"{ACTION}."): v for k, v in unnormalizer.state_dict().items() if k.startswith(f"{ACTION}.")}  # fmt: skip
        low_key, high_key = ("min", "max") if {"min", "max"} <= stats.keys() else ("q01", "q99")
        if not {low_key, high_key} <= stats.keys():
            raise ValueError(
                f"{source}: the unnormalizer holds no action min/max or q01/q99: the policy cannot bound its "
                "actions (save the processors with the dataset's statistics)"
            )
        low, high = stats[low_key].double().flatten(), stats[high_key].double().flatten()
        for dim in range(len(low)):
            if not (torch.isfinite(low[dim]) and torch.isfinite(high[dim]) and low[dim] <= high[dim]):
                raise ValueError(
                    f"{source}: action dim {dim} has {low_key} {float(low[dim])} and {high_key} "
                    f"{float(high[dim])}: an action bound needs finite statistics with {low_key} <= {high_key}"
                )
        spread = margin * (high - low)
        to_statistics_space = DataProcessorPipeline(
            steps=steps[:absolute], to_transition=policy_action_to_transition, to_output=transition_to_policy_action
        )  # fmt: skip
        return cls(low - spread, high + spread, to_statistics_space)

    @classmethod
    def of_checkpoint(cls, name_or_path, margin: float, hub_kwargs: dict | None = None) -> "ActionBound":
        """The bound of a checkpoint whose files passed `check_checkpoint` (its postprocessor
        loaded as LeRobot loads it; `hub_kwargs` as `checkpoints.HUB_KWARGS`)."""
        postprocessor = PolicyProcessorPipeline.from_pretrained(
            str(name_or_path), config_filename=POSTPROCESSOR_FILE, **(hub_kwargs or {})
        )
        return cls.of_postprocessor(postprocessor, margin, f"{name_or_path}/{POSTPROCESSOR_FILE}")

    def outside(self, actions: torch.Tensor) -> torch.Tensor:
        """(B, H) bool: the actions of a (B, H, action_dim) chunk of the policy's output that are not
        finite or lie outside the bound. The comparison allows float32 rounding (1e-6 of the size)."""
        measured = self.to_statistics_space(actions.detach().float().cpu()).double()
        slack = 1e-6 * (1 + measured.abs())
        beyond = (measured < self.low - slack) | (measured > self.high + slack) | ~torch.isfinite(measured)
        return beyond.any(dim=-1)


class BoundCounter:
    """What the bound found over a run: actions checked and outside (`CRPolicy.predict_action_chunk`)."""

    def __init__(self):
        self.checked = self.outside = 0

    def check(self, bound: ActionBound, actions: torch.Tensor, mode: str) -> None:
        """Count the chunk's actions outside `bound`; with `mode` "refuse" raise `ActionOutOfBound`
        when there is one, with "count" log how many."""
        outside = bound.outside(actions)
        count, total = int(outside.sum()), outside.numel()
        self.checked += total
        self.outside += count
        if not count:
            return
        what = f"{count} of {total} actions of the chunk are not finite or lie outside the checkpoint's action bound (policy.action_margin)"  # fmt: skip
        if mode == "refuse":
            raise ActionOutOfBound(
                f"{what}: not returned, so no robot receives them. To evaluate such a policy in simulation, "
                "pass --policy.out_of_bound_actions=count (the chunk acts and the outside actions are counted)"
            )
        logging.warning("CR: %s (%d of %d actions so far)", what, self.outside, self.checked)
