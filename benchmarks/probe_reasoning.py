"""Does the action expert read the latent codes? A fast probe on the main job's Meta-World setting.

Trains the main job's tiny CR in-process (its lerobot-train flags, `benchmarks/metaworld.py`,
parsed into LeRobot's TrainPipelineConfig; LeRobot's dataset, processors, optimizer and
scheduler) and prints, every --every steps:
- the student's and the teacher's flow-matching error on held-out expert episodes acting from
  their own codes z, another sample's z and z = 0 (`reusability_losses`): shuffled / own > 1
  means z is read;
- the norm of each loss term's gradient on the thought modules (q_phi, p_psi, slot queries), the
  VLM's layers and the expert's layers (before clipping);
- the expert's attention share on the committed thought tokens, against the share they would
  get if attention were uniform over the valid context;
- how much of the thoughts' sample-to-sample variation the interface keeps: the spread of tau
  and tau_hat across the batch, and R^2 = 1 - E||tau - tau_hat||^2 / E||tau - mean_batch(tau)||^2
  (R^2 <= 0: tau_hat carries no more about the sample than the batch mean of tau).

    MUJOCO_GL=egl python -m benchmarks.probe_reasoning [--steps 300 --every 100] \\
        [--hypothesis clip_per_term] \\
        [-- --policy.wae_trains_thoughts=true ...]     # flags after -- override the training flags

`--hypothesis` tests one of issue 13's hypotheses that no config field expresses (HYPOTHESES).
"""

import argparse
from itertools import cycle
from pathlib import Path

import draccus
import torch

from benchmarks.grid import set_up_environment
from benchmarks.metaworld import TASKS, held_out_root, record_held_out, train_flags


def gradient_norms(policy, losses: dict, weights: dict) -> dict[str, dict[str, float]]:
    """‖∂(weight · term)/∂θ‖ per loss term and parameter group (before clipping)."""
    model = policy.model
    groups = {
        "thoughts": list(model.thoughts.parameters()),
        "vlm": list(model.vlm.layers.parameters()),
        "expert": list(model.expert.layers.parameters()),
    }
    norms = {}
    for name, loss in losses.items():
        if not loss.requires_grad:
            continue
        norms[name] = {}
        for group, params in groups.items():
            params = [p for p in params if p.requires_grad]
            grads = torch.autograd.grad(
                weights[name] * loss.mean(), params, retain_graph=True, allow_unused=True
            )
            norms[name][group] = float(sum(g.pow(2).sum() for g in grads if g is not None) ** 0.5)
    return norms


def clip_per_term(policy, losses: dict, weights: dict, max_norm: float) -> None:
    """Gradient of sum_k clip(grad(w_k L_k), max_norm) into .grad: each term's gradient clipped on
    its own (in place of clipping the sum), so no term decides the step by its size alone."""
    params = [p for p in policy.parameters() if p.requires_grad]
    for name, loss in losses.items():
        if not loss.requires_grad:
            continue
        grads = torch.autograd.grad(weights[name] * loss.mean(), params, retain_graph=True, allow_unused=True)
        norm = float(sum(g.pow(2).sum() for g in grads if g is not None) ** 0.5)
        scale = min(1.0, max_norm / (norm + 1e-6))
        for param, grad in zip(params, grads, strict=True):
            if grad is not None:
                param.grad = scale * grad if param.grad is None else param.grad + scale * grad


HYPOTHESES = ("clip_per_term",)


@torch.no_grad()
def thought_attention_share(policy, batch) -> tuple[float, float, dict[str, float]]:
    """The expert's mean attention on the thought tokens (all layers, heads, action tokens), the
    share of the valid context they are (what uniform attention would give them) and the
    interface's fidelity (`interface_fidelity`; 0, 0 and {} without thoughts)."""
    model = policy.model
    context, thoughts = model.think(policy.observation(batch), policy.active_thought_slots)
    if thoughts is None:
        return 0.0, 0.0, {}
    length, count = context.pad.shape[1], thoughts.code.shape[1]
    weights = []
    hooks = [
        layer.self_attn.register_forward_hook(lambda module, args, out: weights.append(out[1]))
        for layer in model.expert.layers
    ]
    try:
        actions = policy.prepare_action(batch)
        model.velocity(context, torch.randn_like(actions), torch.full((actions.shape[0],), 0.5))
    finally:
        for hook in hooks:
            hook.remove()
    share = torch.stack([w[..., length - count : length].sum(-1).float().mean() for w in weights]).mean()
    uniform = count / context.pad.sum(dim=1).float().mean()
    return float(share), float(uniform), interface_fidelity(thoughts)


def interface_fidelity(thoughts) -> dict[str, float]:
    """Across-batch spread (RMS of x - mean_batch(x)) of tau and tau_hat (B, N, D), and
    R^2 = 1 - E||tau - tau_hat||^2 / E||tau - mean_batch(tau)||^2."""
    tau, tau_hat = thoughts.tau.float(), thoughts.tau_hat.float()
    spread = tau - tau.mean(0, keepdim=True)
    return {
        "tau_spread": float(spread.pow(2).mean().sqrt()),
        "tau_hat_spread": float((tau_hat - tau_hat.mean(0, keepdim=True)).pow(2).mean().sqrt()),
        "r2": float(1 - (tau - tau_hat).pow(2).mean() / spread.pow(2).mean()),
    }


def main():
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", default="outputs/probe")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--every", type=int, default=100)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--expert-episodes", type=int, default=15, help="recorded per task, if absent")
    parser.add_argument("--hypothesis", choices=HYPOTHESES, help="one of issue 13's, see its function")
    args, overrides = parser.parse_known_args()
    overrides = [flag for flag in overrides if flag != "--"]
    set_up_environment(render_threads=None)
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.datasets import LeRobotDataset
    from lerobot.datasets.factory import make_dataset, resolve_delta_timestamps
    from lerobot.optim.factory import make_optimizer_and_scheduler
    from lerobot.policies import make_policy, make_pre_post_processors
    from lerobot.utils.random_utils import set_seed

    import lerobot_policy_cr  # noqa: F401  registers --policy.type=cr
    from benchmarks.record_metaworld import record_once
    from lerobot_policy_cr.reusability import consumers_of, reusability_losses

    out = Path(args.out)
    record_once(out / "dataset", TASKS.split(","), args.expert_episodes)
    record_held_out(out, strengths=(0.0,))  # in distribution: out / "held_out"
    flags = train_flags(out / "dataset", out / "unused", args.steps, args.seed, save_freq=args.steps)
    cfg = draccus.parse(TrainPipelineConfig, args=[*flags, *overrides])
    cfg.validate()
    set_seed(cfg.seed)
    dataset = make_dataset(cfg)
    policy = make_policy(cfg.policy, ds_meta=dataset.meta)
    preprocessor, _ = make_pre_post_processors(cfg.policy, dataset_stats=dataset.meta.stats)
    optimizer, scheduler = make_optimizer_and_scheduler(cfg, policy)
    loader = torch.utils.data.DataLoader(dataset, batch_size=cfg.batch_size, shuffle=True, drop_last=True)
    held_out = LeRobotDataset(
        "local/held_out",
        root=held_out_root(out, 0.0),
        delta_timestamps=resolve_delta_timestamps(cfg.policy, dataset.meta),
    )
    held_out_batch = preprocessor(
        next(iter(torch.utils.data.DataLoader(held_out, batch_size=32, shuffle=True)))
    )
    print(
        f"probe: {' '.join(overrides) or 'defaults'}"
        f"{f', hypothesis {args.hypothesis}' if args.hypothesis else ''}; {args.steps} steps, "
        f"batch {cfg.batch_size}",
        flush=True,
    )
    for step, batch in zip(range(1, args.steps + 1), cycle(loader), strict=False):
        policy.train()
        losses, _ = policy.compute_losses(preprocessor(batch))
        weights = policy.loss_weights()
        measure = step == 1 or step % args.every == 0
        norms = gradient_norms(policy, losses, weights) if measure and cfg.policy.use_thoughts else {}
        if args.hypothesis == "clip_per_term":
            clip_per_term(policy, losses, weights, cfg.optimizer.grad_clip_norm)
        else:
            loss = sum(weights[name] * term for name, term in losses.items()).mean()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.optimizer.grad_clip_norm)
        optimizer.step()
        if scheduler is not None:
            scheduler.step()
        optimizer.zero_grad()
        policy.update()
        if not measure or not cfg.policy.use_thoughts:
            continue
        policy.eval()
        terms = "  ".join(f"{name} {term.mean().item():.4f}" for name, term in losses.items())
        print(f"\nstep {step}: {terms}", flush=True)
        for consumer in consumers_of(cfg.policy):
            errors = reusability_losses(policy, held_out_batch, seed=0, consumer=consumer)
            ratio = errors["shuffled"] / errors["student"]
            print(
                f"  {consumer:<7} own {errors['student']:.4f}  shuffled {errors['shuffled']:.4f}  "
                f"zero {errors['zero']:.4f}  shuffled/own {ratio:.3f}"
            )
        for name, by_group in norms.items():
            print(f"  grad {name:<8}" + "  ".join(f"{g} {n:.4f}" for g, n in by_group.items()))
        share, uniform, fidelity = thought_attention_share(policy, held_out_batch)
        print(f"  expert attention on thoughts {100 * share:.2f} % (uniform {100 * uniform:.2f} %)")
        print(
            f"  across-batch spread tau {fidelity['tau_spread']:.4f}  tau_hat {fidelity['tau_hat_spread']:.4f}"
            f"  R^2(tau_hat, tau) {fidelity['r2']:.3f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
