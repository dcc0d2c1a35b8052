"""The WAE-MMD over ranks (paper, "Distributed WAE-MMD implementation"), with two gloo processes."""

from datetime import timedelta

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from lerobot_policy_cr.losses import global_imq_mmd, imq_mmd

SCALES = (0.1, 1.0, 10.0)
SPLIT = (4, 3)  # an uneven last batch: ranks hold different numbers of codes


def codes_and_prior() -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(0)
    n = sum(SPLIT)
    return 0.5 + torch.randn(n, 8, generator=generator), torch.randn(n, 8, generator=generator)


def rank_loss_and_grad(rank: int, world: int, init_file: str, out_dir: str) -> None:
    # a collective one rank misses fails in 20 s instead of gloo's 30 min
    dist.init_process_group(
        "gloo", init_method=f"file://{init_file}", rank=rank, world_size=world, timeout=timedelta(seconds=20)
    )
    try:
        z, prior = codes_and_prior()
        rows = slice(sum(SPLIT[:rank]), sum(SPLIT[: rank + 1]))
        mine = z[rows].clone().requires_grad_(True)
        loss = global_imq_mmd(mine, prior[rows], SCALES)
        loss.backward()
        torch.save({"loss": loss.detach(), "grad": mine.grad}, f"{out_dir}/rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def test_global_mmd_over_two_ranks_equals_the_mmd_of_the_concatenated_batch(tmp_path):
    """Every rank gets the MMD of the global batch; each rank's codes get world_size times their
    share of its gradient, which DDP's averaging of parameter gradients turns into the global
    gradient. Rank 0 runs in this process (so that a coverage or mutation tool sees the gather
    run), rank 1 in a spawned one."""
    world = len(SPLIT)
    args = (world, str(tmp_path / "init"), str(tmp_path))
    other = mp.get_context("spawn").Process(target=rank_loss_and_grad, args=(1, *args))
    other.start()
    try:
        rank_loss_and_grad(0, *args)
    finally:
        other.join(timeout=60)
        if other.is_alive():
            other.kill()
    assert other.exitcode == 0
    z, prior = codes_and_prior()
    z.requires_grad_(True)
    reference = imq_mmd(z, prior, SCALES)
    reference.backward()
    results = [torch.load(tmp_path / f"rank{rank}.pt") for rank in range(world)]
    for rank, result in enumerate(results):
        rows = slice(sum(SPLIT[:rank]), sum(SPLIT[: rank + 1]))
        assert torch.allclose(result["loss"], reference.detach(), atol=1e-6)
        assert torch.allclose(result["grad"], world * z.grad[rows], atol=1e-6)
