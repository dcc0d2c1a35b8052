"""`lerobot-train` with each rank's CR state recorded after every step (for tests/test_multi_process.py).

    accelerate launch --multi_gpu --num_processes=2 tests/record_ranks.py <out_dir> <lerobot-train flags>

Runs LeRobot's own `main()`; the only addition is a wrapper around its `update_policy` that, after
the optimizer step and `update()`, saves the unwrapped policy's step counter, noise RNG state,
trained student weights and teacher weights to <out_dir>/rank<R>_step<S>.pt.

After training it exits with os._exit, the DDP-wrapped policy still alive: freeing it can
deadlock in PyTorch 2.11's gloo backend (see `exit_without_freeing_the_process_group`).
"""

import logging
import os
import sys

import torch
from lerobot.scripts import lerobot_train

KEEP_ALIVE = []  # the DDP-wrapped policy, so that train() returning does not free it


def recording(update_policy, out_dir):
    def update_and_record(train_metrics, policy, *args, accelerator, **kwargs):
        KEEP_ALIVE[:] = [policy]
        result = update_policy(train_metrics, policy, *args, accelerator=accelerator, **kwargs)
        unwrapped = accelerator.unwrap_model(policy)
        step = int(unwrapped.training_step)
        record = {
            "training_step": step,
            "rng_state": unwrapped.rng_state.clone(),
            "student": {
                n: p.detach().clone() for n, p in unwrapped.model.named_parameters() if p.requires_grad
            },
            "teacher": {n: t.detach().clone() for n, (t, _) in unwrapped.teacher.ema.pairs.items()},
        }
        torch.save(record, os.path.join(out_dir, f"rank{accelerator.process_index}_step{step}.pt"))
        return result

    return update_and_record


def exit_without_freeing_the_process_group() -> None:
    """End the process now that training has ended (checkpoints and records written and closed).

    Freeing the DDP wrapper frees its reducer, the last owner of the gloo process group, whose
    destructor joins the gloo worker threads while holding the GIL; a worker that is still
    releasing its last finished work (a barrier holding an all-reduce of a Python-owned tensor)
    waits for the GIL: a deadlock. Seen in ~1 of 20 2-rank runs on the busy 2-core machine, the
    rank's py-spy dump: MainThread in ~Reducer -> ~ProcessGroupGloo -> std::thread::join, the
    worker in ~AsyncBarrierWork -> ~AsyncAllreduceWork -> TensorImpl::decref_pyobject ->
    gil_scoped_acquire (pytorch/pytorch#56297 is the general problem).
    """
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


if __name__ == "__main__":
    out_dir = sys.argv.pop(1)
    lerobot_train.update_policy = recording(lerobot_train.update_policy, out_dir)
    lerobot_train.main()
    exit_without_freeing_the_process_group()
