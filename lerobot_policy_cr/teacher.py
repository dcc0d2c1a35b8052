"""The EMA teacher (paper, "Reusable reasoning through self-verification"), one object: its
weights (`network`, a frozen copy of the student's network), their update after each optimizer
step (`update`, `ema.EMA`), the pass L_verify runs (`forward`: act from the student's codes) and
what teacher.safetensors holds (`checkpoint_state`, `load_checkpoint`). `CRPolicy` builds it when
it first trains (`CRPolicy.ensure_teacher`), so inference never holds a second copy of the weights.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

import torch
from safetensors.torch import load_file
from torch import Tensor, nn

from .compiling import compiled
from .ema import EMA, teacher_copy

if TYPE_CHECKING:
    from .modeling_cr import Context, CRModel, Observation

EMA_RESIDUAL = "ema_residual."  # teacher.safetensors keys of the EMA's bfloat16 residuals


class Teacher(nn.Module):
    """theta_bar, the EMA of the student's weights theta, as a network that acts from the student's
    codes. It shares the student's frozen parameters (`teacher_copy`: the EMA of a constant is that
    constant) and starts as the student.

    `shares_prefix`: the VLM is frozen (train_expert_only, a frozen language model), so the
    teacher's prefix pass would compute exactly the student's; `forward` then reuses it.
    """

    def __init__(self, student: CRModel, compile_mode: str | None = None):
        super().__init__()
        self.network = teacher_copy(student)
        self.network.rtc_processor = None
        self.ema = EMA(self.network, student)
        self._act_from_codes = self.network.act_from_codes
        if compile_mode is not None:  # as the student's pass: one graph per curriculum stage
            self._act_from_codes = compiled(self.network.act_from_codes, compile_mode)
        student_vlm, teacher_vlm = (m.paligemma_with_expert.paligemma for m in (student, self.network))
        self.shares_prefix = all(
            s is t for s, t in zip(student_vlm.parameters(), teacher_vlm.parameters(), strict=True)
        )

    def forward(
        self,
        observation: Observation,
        codes: Tensor,
        x_t: Tensor,
        time: Tensor,
        student_context: Context | None,
    ) -> Tensor:
        """v_theta_bar(o, x, x_t, t; p_psi_bar(z)) (B, H, max_action_dim) for the student's codes z
        (B, N, d_z): the teacher's own prefix (the student's, `student_context`, when given and
        `shares_prefix`), the codes decoded by the teacher's decoder and committed, then its
        action expert (`CRModel.act_from_codes`)."""
        prefix = student_context if self.shares_prefix else None
        return self._act_from_codes(observation, codes, x_t, time, prefix)

    def update(self, decay: float) -> None:
        """theta_bar <- gamma theta_bar + (1 - gamma) theta over what trains, gamma = `decay`."""
        self.ema.update(decay)

    def checkpoint_state(self) -> dict[str, Tensor]:
        """teacher.safetensors: the teacher's trained weights and the EMA's bfloat16 residuals."""
        residuals = {EMA_RESIDUAL + name: r for name, r in self.ema.state_dict().items()}
        return self.ema.trained_state() | residuals

    def load_checkpoint(self, teacher_file: str) -> None:
        """Start from teacher.safetensors (resume): its weights and residuals must be exactly those
        of the parameters that train now, in either precision (`EMA.load`). A weight of a parameter
        the teacher shares with the student (frozen, e.g. the language-model heads, which files
        written before they were frozen still hold) is accepted only where it equals the student's."""
        state = load_file(teacher_file, device=str(next(self.network.parameters()).device))
        trained = self.ema.trained_state()
        residuals = {k.removeprefix(EMA_RESIDUAL): v for k, v in state.items() if k.startswith(EMA_RESIDUAL)}
        weights = {k: v for k, v in state.items() if not k.startswith(EMA_RESIDUAL)}
        shared = {n: p for n, p in self.network.named_parameters() if n not in trained}
        for name in [k for k in weights if k not in trained and k in shared]:
            if torch.equal(weights[name], shared[name]):
                logging.info(
                    "%s holds %s, which the teacher shares with the student (equal)", teacher_file, name
                )
                del weights[name]
                residuals.pop(name, None)
        if set(weights) != set(trained):
            raise KeyError(
                f"{teacher_file} does not hold the teacher of the parameters that train now "
                f"(missing {sorted(set(trained) - set(weights))[:10]}, unexpected "
                f"{sorted(set(weights) - set(trained))[:10]}): resume with the run's own "
                "freeze_vision_encoder / train_expert_only / PEFT settings"
            )
        if unknown := sorted(set(residuals) - set(trained)):
            raise KeyError(
                f"{teacher_file} holds EMA residuals of parameters that do not train now: {unknown[:10]}"
            )
        self.ema.load(weights, residuals)
