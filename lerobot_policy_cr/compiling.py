"""`compiled`: how `compile_model=true` compiles a pass of the student (`CRPolicy`) or the teacher
(`teacher.Teacher`)."""

import torch


def compiled(function, mode: str):
    """torch.compile(function, mode=mode), traced so that a checkpoint region may keep a forward
    side effect. With `gradient_checkpointing=true` π0.5 embeds images inside a checkpoint region,
    and transformers' vision tower there records its outputs by setting a context variable;
    dynamo breaks the graph at such a side effect unless it is told not to replay it when
    backward recomputes the region. The recomputation needs none of it (only tensors flow out of
    CR's and π0.5's checkpointed regions), so every pass stays one graph."""
    patch = torch._dynamo.config.patch(skip_fwd_side_effects_in_bwd_under_checkpoint=True)
    return patch(torch.compile(function, mode=mode))
