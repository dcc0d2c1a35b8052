"""`compile_model=true` (torch.compile, inductor, as π0.5): the same actions, losses and gradients as
eager, one graph per pass, and no recompilation once the curriculum has reached its last stage.

Compiling takes minutes on 2 cores, so the configs are as small as the passes allow: one camera,
two denoising steps, and a curriculum of two stages (0 slots, then 1)."""

import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from tiny import IMAGE, tiny_batch, tiny_config
from torch._dynamo.utils import counters

from lerobot_policy_cr.modeling_cr import CRPolicy

pytestmark = pytest.mark.slow
ONE_CAMERA = {
    "observation.images.top": PolicyFeature(FeatureType.VISUAL, (3, IMAGE, IMAGE)),
    "observation.state": PolicyFeature(FeatureType.STATE, (4,)),
}


def eager_and_compiled(mode: str = "default", **overrides) -> tuple[CRPolicy, CRPolicy]:
    settings = {"input_features": ONE_CAMERA, "num_inference_steps": 2, "num_thought_slots": 1} | overrides
    eager = CRPolicy(tiny_config(**settings))
    compiled = CRPolicy(tiny_config(**settings, compile_model=True, compile_mode=mode))
    compiled.load_state_dict(eager.state_dict())
    return eager, compiled


def graphs() -> int:
    return counters["stats"]["unique_graphs"]


@pytest.mark.parametrize("mode", ["default", "max-autotune-no-cudagraphs"])
def test_compiled_sampling_equals_eager_and_compiles_once(mode):
    """Under LeRobot's default mode less its CUDA graphs too (what max-autotune is on a CPU)."""
    torch._dynamo.reset()
    eager, compiled = eager_and_compiled(mode, n_action_steps=4)
    eager.training_step.fill_(10**6)  # a trained checkpoint: the curriculum's last stage
    compiled.training_step.fill_(10**6)
    before = graphs()
    for seed in range(3):
        batch = tiny_batch(eager.config, batch_size=1, seed=seed)
        noise = torch.randn(1, eager.config.chunk_size, eager.config.max_action_dim)
        expected = eager.predict_action_chunk(batch, noise=noise)
        actual = compiled.predict_action_chunk(batch, noise=noise)
        torch.testing.assert_close(actual, expected, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(
            compiled.latest_latent_codes, eager.latest_latent_codes, rtol=1e-5, atol=1e-5
        )
        assert graphs() - before == 1  # one graph (no break), compiled by the first call only


@pytest.mark.parametrize("checkpointing", [False, True])
def test_compiled_training_step_equals_eager_and_stops_recompiling_at_the_last_stage(checkpointing):
    """Checkpointed too: π0.5's checkpointed image embedding holds a side effect that would break
    the graph into a frame per function and recompile them up to dynamo's limit (`compiled`)."""
    torch._dynamo.reset()
    eager, compiled = eager_and_compiled(
        thought_curriculum_steps=(1, 2), gradient_checkpointing=checkpointing
    )
    new_graphs = []
    for step in range(3):  # slots 0, 1, 1: the curriculum's two stages, then its last again
        batch = tiny_batch(eager.config, batch_size=2, seed=step)
        results = []
        for policy in (eager, compiled):
            policy.train()
            policy.zero_grad(set_to_none=True)
            before = graphs()
            loss, info = policy.forward(batch)
            loss.backward()
            grads = {n: p.grad for n, p in policy.model.named_parameters() if p.grad is not None}
            results.append((loss, info, grads, graphs() - before))
            policy.update()
        (loss, info, grads, _), (compiled_loss, compiled_info, compiled_grads, compiled_new) = results
        torch.testing.assert_close(compiled_loss, loss, rtol=1e-5, atol=1e-6)
        assert compiled_info["active_slots"] == info["active_slots"] == min(step, 1)
        assert compiled_grads.keys() == grads.keys()
        for name, grad in grads.items():
            torch.testing.assert_close(compiled_grads[name], grad, rtol=1e-4, atol=1e-6, msg=name)
        new_graphs.append(compiled_new)
    # one graph per stage and pass (no break): the student's at slots 0; at slots 1 the student's
    # and the teacher's (act_from_codes, its own code object: no recompile of the student's); the
    # last stage reuses both
    assert new_graphs == [1, 2, 0]


def test_a_training_step_under_max_autotune_without_cuda_graphs_equals_eager():
    """The student's and the teacher's compiled passes under LeRobot's default mode less its CUDA
    graphs, at the curriculum's last stage: two graphs (no break), the eager loss and gradients."""
    torch._dynamo.reset()
    eager, compiled = eager_and_compiled("max-autotune-no-cudagraphs", thought_curriculum_steps=(0, 0))
    batch = tiny_batch(eager.config, batch_size=2, seed=0)
    results = []
    for policy in (eager, compiled):
        policy.train()
        before = graphs()
        loss, info = policy.forward(batch)
        loss.backward()
        grads = {n: p.grad for n, p in policy.model.named_parameters() if p.grad is not None}
        results.append((loss, info, grads, graphs() - before))
    (loss, info, grads, _), (compiled_loss, compiled_info, compiled_grads, new_graphs) = results
    assert compiled_info["active_slots"] == info["active_slots"] == 1 and info["verify"] > 0
    torch.testing.assert_close(compiled_loss, loss, rtol=1e-5, atol=1e-6)
    assert compiled_grads.keys() == grads.keys()
    for name, grad in grads.items():
        torch.testing.assert_close(compiled_grads[name], grad, rtol=1e-4, atol=1e-6, msg=name)
    assert new_graphs == 2  # the student's pass and the teacher's
