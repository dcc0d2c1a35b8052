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

    MUJOCO_GL=egl OMP_NUM_THREADS=1 python benchmarks/metaworld_base.py --out outputs/base
"""

import argparse
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "examples"))

from grid_results import BASE_RESULTS, append, git_commit, rows
from metaworld_ablations import EVAL_SEED, VARIANTS, evaluate, final_checkpoint, train_variant
from metaworld_main import TASKS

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
    """The base's final checkpoint, what `--policy.pretrained_path` names."""
    return final_checkpoint(out, BASE_VARIANT, BASE_SEED, steps)


def trained_base(out: Path, steps: int = BASE_STEPS) -> tuple[Path, dict]:
    """The trained base's checkpoint and what a row says of it: its path inside `out` (this
    script's --out) and the commit it was trained at."""
    checkpoint = base_checkpoint(out, steps)
    if not checkpoint.exists():
        raise FileNotFoundError(
            f"no base trained for {steps} steps under {out}: run benchmarks/metaworld_base.py --out {out}"
        )
    commit = (out / f"{BASE_VARIANT}-seed{BASE_SEED}" / "train_commit").read_text().strip()
    return checkpoint, {"path": str(checkpoint.relative_to(out)), "commit": commit}


def train_base(out: Path, steps: int, expert_episodes: int) -> Path:
    from record_metaworld import record

    assert not set(BASE_TASKS) & set(TASKS.split(",")), "the grid's tasks are held out of the base"
    if not (out / "dataset" / "meta" / "info.json").exists():
        record(out / "dataset", list(BASE_TASKS), expert_episodes, seed=RECORD_SEED)
    train_variant(out, BASE_VARIANT, BASE_SEED, steps, VARIANTS[BASE_VARIANT], save_freq=steps // 6)
    return base_checkpoint(out, steps)


def evaluate_base(out: Path, steps: int, episodes: int) -> None:
    """One BASE_RESULTS row per own task, each from its own lerobot-eval (episode seeds from
    EVAL_SEED; one run over all twelve would draw each task's flow noise after the tasks before
    it), once per task, training length and episode count."""
    done = {(r["task"], r["train_steps"], r["episodes"]) for r in rows(BASE_RESULTS)}
    checkpoint, base = trained_base(out, steps)
    for task in BASE_TASKS:
        if (task, steps, episodes) in done:
            continue
        success = evaluate(checkpoint, out / "base-eval" / f"{task}-{steps}", "none", 0.0, episodes, EVAL_SEED,
                           (task,))["success"][task]  # fmt: skip
        append(BASE_RESULTS, {"task": task, "success": success, "episodes": episodes, "train_steps": steps,
                              "train_flags": VARIANTS[BASE_VARIANT], "base": base["path"],
                              "train_commit": base["commit"], "commit": git_commit()})  # fmt: skip
        print(f"base {task}: {success:.0f}%", flush=True)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="outputs/base")
    parser.add_argument("--steps", type=int, default=BASE_STEPS)
    parser.add_argument("--expert-episodes", type=int, default=20, help="recorded per task")
    parser.add_argument("--episodes", type=int, default=10, help="evaluation episodes per task")
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("LP_NUM_THREADS", "1")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    out = Path(args.out)
    print(f"base: {train_base(out, args.steps, args.expert_episodes)}", flush=True)
    evaluate_base(out, args.steps, args.episodes)


if __name__ == "__main__":
    main()
