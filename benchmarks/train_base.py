"""The pretrained base of the from-base grid (issue 28): `pi05_like` trained on many Meta-World
tasks with their scripted experts, the three grid tasks (`TASKS`) held out; resumable, run by hand.

Users fine-tune CR from `lerobot/pi05_base`, whose VLM already sees and whose expert already acts.
Offline we cannot load it, so we make its like at our size: one π0.5-equivalent network
(`pi05_like`: no thoughts, one attention block over H) trained with stock lerobot-train on
`BASE_TASKS`, then evaluated with stock lerobot-eval on each of its own tasks (rows appended to
BASE_RESULTS). The grid's fine-tunes start from it with `--policy.pretrained_path=<base>`, as
users start from the Hub: CR's own modules (thought queries, q_phi, p_psi) start new, the rest
loads strictly, and the teacher starts as the base.

Size: `gemma_tiny` at 64 px, the size of the from-scratch grid, so that the two grids differ by
the base alone. It is a base only if it can see: its own-task table says whether it succeeds
on the tasks it was trained on (if it did not, a wider size would be the next step).

Tasks: twelve with reliable experts at 150 steps, none of them a grid task or a grid task's
`task` variant (`HELD_OUT_VARIANTS`: window-close, drawer-close, button-press-wall). Some share
a skill with a grid task (button-press-topdown, door-open), as a broad base shares skills with
its users' tasks. The experts record from seed RECORD_SEED upwards, away from every evaluation
seed (1000 + episode) and the grid's own recordings.

The base is committed (`BASE_DIR`, 1.8 MB): a fine-tune is only paired with another from the same
base, and a base retrained on another machine is another base (float rounding differs across
CPUs: retrained from the same code and seeds, the first base, lost with its machine, gave a
fine-tune whose episodes differed). The script publishes its trained base there once and refuses
to replace a different one; rows name the base by the hash of its weights.

    MUJOCO_GL=egl OMP_NUM_THREADS=1 python -m benchmarks.train_base --out outputs/base
"""

import argparse
import json
import shutil
from pathlib import Path
from typing import NamedTuple

from benchmarks.grid import append, git_commit, pending, set_up_environment
from benchmarks.metaworld import (
    BASE_DIR,
    BASE_RESULTS,
    EVAL_SEED,
    TASKS,
    VARIANTS,
    evaluate_cell,
    run_dir,
    train_commit,
    train_variant,
    trained_base,
    variant_checkpoint,
    weights_hash,
)

BASE_TASKS = (
    "reach-v3", "push-v3", "door-open-v3", "door-close-v3", "button-press-topdown-v3", "handle-press-v3",
    "handle-pull-v3", "lever-pull-v3", "plate-slide-v3", "faucet-open-v3", "faucet-close-v3",
    "coffee-button-v3",
)  # fmt: skip
BASE_VARIANT = "pi05_like"
BASE_SEED = 1
BASE_STEPS = 6000
RECORD_SEED = 200_000


def base_checkpoint(out: Path, steps: int = BASE_STEPS) -> Path:
    """The training run's final checkpoint under `out`."""
    return variant_checkpoint(out, BASE_VARIANT, BASE_SEED, steps)


def publish_base(out: Path, steps: int) -> None:
    """Copy the trained checkpoint's policy files (not its train_config.json, which names this
    machine's paths) to BASE_DIR with `provenance.json`; refuse to replace a different base."""
    checkpoint = base_checkpoint(out, steps)
    if BASE_DIR.exists():
        if weights_hash(BASE_DIR) != weights_hash(checkpoint):
            raise FileExistsError(
                f"{BASE_DIR} holds another base (weights {weights_hash(BASE_DIR)}), the one the committed rows "
                f"name: remove it by hand to replace it with {checkpoint} ({weights_hash(checkpoint)})"
            )
        return
    BASE_DIR.mkdir(parents=True)
    for file in checkpoint.iterdir():
        if file.name != "train_config.json":
            shutil.copy2(file, BASE_DIR / file.name)
    commit = train_commit(run_dir(out, BASE_VARIANT, BASE_SEED))
    provenance = {"train_commit": commit, "train_steps": steps, "tasks": list(BASE_TASKS),
                  "record_seed": RECORD_SEED, "train_flags": VARIANTS[BASE_VARIANT]}  # fmt: skip
    (BASE_DIR / "provenance.json").write_text(json.dumps(provenance, indent=2) + "\n")


def train_base(out: Path, steps: int, expert_episodes: int) -> None:
    from benchmarks.record_metaworld import record_once

    assert not set(BASE_TASKS) & set(TASKS.split(",")), "the grid's tasks are held out of the base"
    record_once(out / "dataset", list(BASE_TASKS), expert_episodes, seed=RECORD_SEED)
    train_variant(out, BASE_VARIANT, BASE_SEED, steps, VARIANTS[BASE_VARIANT], save_freq=steps // 6)
    publish_base(out, steps)


class BaseTask(NamedTuple):
    """A row of BASE_RESULTS names its task (and the base and episodes it was evaluated with)."""

    task: str


def evaluate_base(out: Path, episodes: int) -> None:
    """One BASE_RESULTS row per own task, each from its own lerobot-eval of the committed base
    (episode seeds from EVAL_SEED; one run over all twelve would draw each task's flow noise after
    the tasks before it), once per task, base and episode count."""
    checkpoint, base = trained_base()
    steps = json.loads((checkpoint / "provenance.json").read_text())["train_steps"]
    cells = (BaseTask(task) for task in BASE_TASKS)
    for (task,) in pending(BASE_RESULTS, cells, base=base["sha256"], episodes=episodes):
        success = evaluate_cell(checkpoint, out / "base-eval" / f"{task}-{base['sha256']}", "none", 0.0, episodes,
                           EVAL_SEED, (task,))["success"][task]  # fmt: skip
        append(BASE_RESULTS, {"task": task, "success": success, "episodes": episodes,
                              "train_steps": steps, "train_flags": VARIANTS[BASE_VARIANT],
                              "base": base, "train_commit": base["commit"], "commit": git_commit()})  # fmt: skip
        print(f"base {task}: {success:.0f}%", flush=True)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="outputs/base")
    parser.add_argument("--steps", type=int, default=BASE_STEPS)
    parser.add_argument("--expert-episodes", type=int, default=20, help="recorded per task")
    parser.add_argument("--episodes", type=int, default=10, help="evaluation episodes per task")
    args = parser.parse_args()
    set_up_environment()
    out = Path(args.out)
    train_base(out, args.steps, args.expert_episodes)
    print(f"base: {BASE_DIR}", flush=True)
    evaluate_base(out, args.episodes)


if __name__ == "__main__":
    main()
