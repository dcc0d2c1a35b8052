"""Where the time of one grid cell's lerobot-eval goes, part by part, on this machine; run by hand.

A cell evaluates 3 tasks × `--episodes` episodes with `--eval.batch_size` envs per task. LeRobot
steps every env of a batch until all are done or the episode limit (150) is reached, so a cell
costs about 3 × 150 × batch env steps (physics and the 64 px render of each observation) and
3 × ceil(150 / n_action_steps) policy calls at that batch, plus process start (imports, plugin
registration), env construction and the first reset. This script times each part in this
process, one core, and prints the sum beside a real lerobot-eval of the same cell, so that what
is neither env physics nor the policy shows as the difference. Unlike the grids, it leaves the Hub
as the caller set it (`set_up_environment(offline=False)`): what the checkpoint loads beside its
own directory (a tokenizer, a pretrained path) may come from there.

    MUJOCO_GL=egl OMP_NUM_THREADS=1 python -m benchmarks.eval_cost <checkpoint> [--episodes 20] [--real]
"""

import argparse
import json
import math
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from benchmarks.grid import evaluate, set_up_environment
from benchmarks.metaworld import TASKS, eval_flags


def import_seconds() -> float:
    """A fresh interpreter importing what lerobot-eval imports, the plugin included."""
    code = "import time; t = time.time(); import lerobot.scripts.lerobot_eval, lerobot_policy_cr; print(time.time() - t)"
    return float(
        subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    )


def env_seconds(task: str, steps: int = 150) -> dict[str, float]:
    """Construction and first reset; per step, the physics and the render of the observation."""
    from lerobot_policy_cr.envs.metaworld_env import CRMetaworldEnv

    start = time.perf_counter()
    env = CRMetaworldEnv(task)
    env.reset(seed=0)
    built = time.perf_counter() - start
    rng = np.random.default_rng(0)
    physics = render = 0.0
    for _ in range(steps):
        action = rng.uniform(-1, 1, 4).astype(np.float32)
        start = time.perf_counter()
        env._env.step(action)
        physics += time.perf_counter() - start
        start = time.perf_counter()
        env._env.render()
        render += time.perf_counter() - start
    env.close()
    return {
        "construct_and_reset_s": built,
        "physics_ms": 1e3 * physics / steps,
        "render_ms": 1e3 * render / steps,
    }


def policy_call_seconds(checkpoint: Path, batch: int, calls: int = 5) -> float:
    """One `predict_action_chunk` (what select_action runs every n_action_steps) at this batch."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_policy_cr.modeling_cr import CRPolicy

    config = PreTrainedConfig.from_pretrained(checkpoint)
    policy = CRPolicy.from_pretrained(checkpoint, config=config).eval()
    preprocess, _ = make_pre_post_processors(config, pretrained_path=str(checkpoint))
    size = config.image_resolution
    frame = {
        "observation.image": torch.rand(batch, 3, *size),
        "observation.state": torch.zeros(batch, 4),
        "task": ["Open the window"] * batch,
    }
    inputs = preprocess(frame)
    policy.predict_action_chunk(inputs)  # warm-up
    start = time.perf_counter()
    for _ in range(calls):
        policy.predict_action_chunk(inputs)
    return (time.perf_counter() - start) / calls


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("--episodes", type=int, default=20, help="per task; also the env batch")
    parser.add_argument("--real", action="store_true", help="also run the cell's lerobot-eval and time it")
    args = parser.parse_args()
    # the cell's cost under the caller's LP_NUM_THREADS; the Hub as the caller set it (docstring)
    set_up_environment(render_threads=None, offline=False)
    tasks = TASKS.split(",")
    batch, limit = args.episodes, 150
    config = json.loads((args.checkpoint / "config.json").read_text())
    calls_per_task = math.ceil(limit / config["n_action_steps"])
    parts = {"imports_s": import_seconds()}
    envs = {task: env_seconds(task) for task in tasks}
    step_ms = np.mean([e["physics_ms"] + e["render_ms"] for e in envs.values()])
    parts["env_construction_s"] = sum(e["construct_and_reset_s"] for e in envs.values()) * batch
    parts["env_physics_s"] = sum(e["physics_ms"] for e in envs.values()) * batch * limit / 1e3
    parts["env_render_s"] = sum(e["render_ms"] for e in envs.values()) * batch * limit / 1e3
    parts["policy_s"] = policy_call_seconds(args.checkpoint, batch) * calls_per_task * len(tasks)
    parts["sum_one_core_s"] = sum(parts.values())
    report = {"checkpoint": str(args.checkpoint), "episodes_per_task": batch, "env_step_ms": step_ms, **parts}
    if args.real:
        out = Path("outputs/eval_cost")
        shutil.rmtree(out, ignore_errors=True)  # timed afresh, never read back
        info, report["lerobot_eval_s"] = evaluate(
            out, eval_flags(args.checkpoint, out, TASKS, "none", batch, batch)
        )
        report["lerobot_eval_rollout_s"] = info["overall"]["eval_s"]
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
