"""The EMA update of the teacher's weights (paper, "Reusable reasoning through
self-verification"):

    theta_bar <- gamma theta_bar + (1 - gamma) theta     after every optimizer step.

`teacher_copy` builds the teacher; `EMA` updates it and holds what the update keeps besides the
teacher's weights.
"""

import copy

import torch
from torch import Tensor, nn

# bfloat16 tensors are updated in flat chunks of this many elements, so the float32 temporaries
# stay small (PaliGemma's token embedding alone has 527 M).
CHUNK = 2**24


def teacher_copy(student: nn.Module) -> nn.Module:
    """A frozen deep copy of `student` whose parameters that do not train (requires_grad=False: the
    language-model heads, `freeze_vision_encoder`, `train_expert_only`, a LoRA base) are the
    student's own tensors: the EMA of a constant is that constant, so the teacher costs one copy
    of what trains."""
    shared = {id(p): p for p in student.parameters() if not p.requires_grad}
    teacher = copy.deepcopy(student, memo=shared).requires_grad_(False)
    for parameter in teacher.parameters():
        parameter.grad = None
    return teacher


def compensated_groups(
    triples: list[tuple[Tensor, Tensor, Tensor]],
) -> list[tuple[list, list, list, list[int]]]:
    """(w, r, theta) of each bfloat16 parameter as flat pieces of at most CHUNK elements, packed
    in order into groups of at most CHUNK elements: (ws, rs, thetas, sizes) per group."""
    groups, current, filled = [], ([], [], [], []), 0
    for triple in triples:
        for w, r, theta in zip(*(t.view(-1).split(CHUNK) for t in triple), strict=True):
            if filled + w.numel() > CHUNK:
                groups.append(current)
                current, filled = ([], [], [], []), 0
            filled += w.numel()
            for part, piece in zip(current, (w, r, theta, w.numel()), strict=True):
                part.append(piece)
    return groups + ([current] if current[3] else [])


class EMA:
    """theta_bar <- gamma theta_bar + (1 - gamma) theta over the parameters that train, by name.

    float32 parameters take one fused lerp. In bfloat16 that lerp does nothing: an increment of
    (1 - gamma) = 0.006 of the gap is below half an ulp (~0.2 % of |w|) unless the gap exceeds a
    third of |w|, so the teacher would stay where it started. Each trained bfloat16 parameter
    therefore keeps a bfloat16 residual r beside the teacher's weight w (compensated, Kahan
    summation): e = w + r is the EMA, updated in float32 chunk by chunk,

        e' = e + (1 - gamma)(theta - e),    w' = bf16(e'),    r' = bf16(e' - w').

    w is e rounded to bfloat16 (within one ulp of a float32 EMA; tested), computed with the
    student's precision. The residual costs 2 bytes per trained bfloat16 weight; a float32 master
    copy would cost 4, and stochastic rounding, free, leaves each weight a random walk of a few
    ulps (std ~ 0.5 ulp / sqrt(2 (1 - gamma)) ~ 4.6 ulp). `state_dict` holds the residuals, saved
    with the teacher, so a resumed run continues exactly.
    """

    def __init__(self, teacher: nn.Module, student: nn.Module):
        trained = dict(teacher.named_parameters())
        self.pairs = {
            name: (trained[name], parameter)
            for name, parameter in student.named_parameters()
            if parameter.requires_grad
        }
        self.residuals = {
            name: torch.zeros_like(target)
            for name, (target, _) in self.pairs.items()
            if target.dtype == torch.bfloat16
        }
        plain = [pair for name, pair in self.pairs.items() if name not in self.residuals]
        self._lerp_targets = [target for target, _ in plain]
        self._lerp_sources = [source for _, source in plain]
        self._groups = compensated_groups(
            [
                (self.pairs[name][0], residual, self.pairs[name][1])
                for name, residual in self.residuals.items()
            ]
        )
        self._scratch: list | None = None  # two float32 buffers of CHUNK elements, viewed per group

    def update(self, decay: float) -> None:
        """One fused lerp over the float32 parameters; over the bfloat16 ones, the compensated
        update group by group, each group a handful of foreach ops over at most CHUNK elements
        (float32 scratch e and tmp):

            e = f32(w) + f32(r),  e = lerp(e, f32(theta), 1 - gamma),  w = bf16(e),  r = bf16(e - f32(w)).
        """
        weight = 1.0 - decay
        with torch.no_grad():
            if self._lerp_targets:
                torch._foreach_lerp_(self._lerp_targets, self._lerp_sources, weight)
            if self._groups and self._scratch is None:
                buffers = [self._groups[0][0][0].new_empty(CHUNK, dtype=torch.float32) for _ in range(2)]
                self._scratch = [  # per group, its float32 views (e, tmp) of the two buffers
                    tuple(list(b[: sum(sizes)].split(sizes)) for b in buffers) for *_, sizes in self._groups
                ]
            for (ws, rs, thetas, _), (e, tmp) in zip(self._groups, self._scratch or (), strict=True):
                torch._foreach_copy_(e, ws)
                torch._foreach_copy_(tmp, rs)
                torch._foreach_add_(e, tmp)
                torch._foreach_copy_(tmp, thetas)
                torch._foreach_lerp_(e, tmp, weight)
                torch._foreach_copy_(ws, e)
                torch._foreach_copy_(tmp, ws)
                torch._foreach_sub_(e, tmp)
                torch._foreach_copy_(rs, e)

    def trained_state(self) -> dict[str, Tensor]:
        """The teacher's trained weights by name (what the teacher does not share with the student)."""
        return {name: target for name, (target, _) in self.pairs.items()}

    def state_dict(self) -> dict[str, Tensor]:
        """The bfloat16 residuals by name (saved beside `trained_state`)."""
        return dict(self.residuals)

    def load(self, weights: dict[str, Tensor], residuals: dict[str, Tensor]) -> None:
        """Set the teacher's trained weights and residuals from a saved `trained_state` and
        `state_dict`, saved in either precision: the EMA e = w + r carries over. In the precision
        it was saved in, w and r load as saved (a resume continues exactly); a bfloat16 save in
        float32 loads w = e; a float32 save in bfloat16 loads w = bf16(e), r = bf16(e - w)."""
        with torch.no_grad():
            for name, (target, _) in self.pairs.items():
                residual = residuals.get(name)
                if residual is None and weights[name].dtype == torch.bfloat16:
                    raise KeyError(f"{name}: a bfloat16 teacher weight saved without its EMA residual")
                if name in self.residuals and residual is not None:
                    target.copy_(weights[name])
                    self.residuals[name].copy_(residual)
                    continue
                exact = (
                    weights[name].float() if residual is None else weights[name].float() + residual.float()
                )
                target.copy_(exact)
                if name in self.residuals:
                    self.residuals[name].copy_(exact.sub_(target.float()))
