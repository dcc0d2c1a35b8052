"""The paper's LIBERO-PRO protocol as one resumable command (appendix "LIBERO-PRO Evaluation Details").

Four suites x four perturbations (object, position, semantic, task), 20 trials per task, 10
tasks per suite: 200 episodes per cell. Each cell is one stock `lerobot-eval
--env.type=cr_libero` run on the LIBERO-PRO suite `<suite>_<object|swap|lan|task>`; its result
is appended as one JSON line to --results, and cells already there are skipped, so a stopped
grid continues where it stopped. `render_libero_pro.py` turns results files into the paper's table.

    MUJOCO_GL=egl python -m examples.libero.libero_pro_grid --policy-path <ckpt>/pretrained_model \\
        --label "CR (ours)" --results outputs/libero_pro/cr.jsonl [-- <more lerobot-eval flags>]
"""

import argparse
import json
import subprocess
import sys
from pathlib import Path

SUITES = ("libero_10", "libero_goal", "libero_object", "libero_spatial")  # the paper's column order
PERTURBATIONS = {
    "object": "object",
    "position": "swap",
    "semantic": "lan",
    "task": "task",
}  # LIBERO-PRO suffix


def env_task(suite: str, perturbation: str) -> str:
    return f"{suite}_{PERTURBATIONS[perturbation]}"


def done(results: Path) -> set[tuple[str, str]]:
    """(suite, perturbation) of the cells already in `results`."""
    if not results.exists():
        return set()
    rows = [json.loads(line) for line in results.read_text().splitlines() if line.strip()]
    return {(row["suite"], row["perturbation"]) for row in rows}


def eval_command(args, suite: str, perturbation: str, output_dir: Path) -> list[str]:
    lerobot_eval = str(Path(sys.executable).with_name("lerobot-eval"))
    task_ids = [] if args.task_ids is None else [f"--env.task_ids=[{','.join(map(str, args.task_ids))}]"]
    return [
        lerobot_eval,
        f"--policy.path={args.policy_path}",
        "--env.type=cr_libero",
        f"--env.task={env_task(suite, perturbation)}",
        *task_ids,
        f"--eval.n_episodes={args.episodes_per_task}",
        f"--eval.batch_size={args.batch_size}",
        f"--seed={args.seed}",
        f"--output_dir={output_dir}",
        "--policy.out_of_bound_actions=count",  # simulated: count actions outside the bound, don't stop
        *args.eval_flags,
    ]


def run_cell(args, suite: str, perturbation: str) -> dict:
    """One cell: stock lerobot-eval, then its eval_info.json reduced to one results row."""
    output_dir = Path(args.output_dir) / env_task(suite, perturbation)
    command = eval_command(args, suite, perturbation, output_dir)
    subprocess.run(command, check=True)
    info = json.loads((output_dir / "eval_info.json").read_text())
    return {
        "label": args.label,
        "suite": suite,
        "perturbation": perturbation,
        "env_task": env_task(suite, perturbation),
        "pc_success": info["overall"]["pc_success"],
        "n_episodes": info["overall"]["n_episodes"],
        "eval_ep_s": info["overall"]["eval_ep_s"],
        "per_task": {
            str(t["task_id"]): 100 * sum(t["metrics"]["successes"]) / len(t["metrics"]["successes"])
            for t in info["per_task"]
        },
        "command": " ".join(["lerobot-eval", *command[1:]]),
    }


def main():
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--policy-path", required=True)
    parser.add_argument("--label", required=True, help="the method's row name in the table")
    parser.add_argument("--results", required=True, help="JSON-lines file the cells are appended to")
    parser.add_argument(
        "--output-dir", default="outputs/libero_pro", help="lerobot-eval outputs, one dir per cell"
    )
    parser.add_argument("--suites", nargs="+", default=list(SUITES), choices=SUITES)
    parser.add_argument(
        "--perturbations", nargs="+", default=list(PERTURBATIONS), choices=list(PERTURBATIONS)
    )
    parser.add_argument("--episodes-per-task", type=int, default=20)
    parser.add_argument("--task-ids", type=int, nargs="+", help="default: all 10 tasks of each suite")
    parser.add_argument(
        "--batch-size", type=int, default=10, help="parallel envs (lerobot-eval --eval.batch_size)"
    )
    parser.add_argument("--seed", type=int, default=1000)
    args, rest = parser.parse_known_args()
    args.eval_flags = [flag for flag in rest if flag != "--"]
    results = Path(args.results)
    results.parent.mkdir(parents=True, exist_ok=True)
    finished = done(results)
    for suite in args.suites:
        for perturbation in args.perturbations:
            if (suite, perturbation) in finished:
                print(f"{env_task(suite, perturbation)}: in {results}, skipped", flush=True)
                continue
            row = run_cell(args, suite, perturbation)
            with results.open("a") as file:
                file.write(json.dumps(row) + "\n")
            print(f"{row['env_task']}: {row['pc_success']:.1f} % of {row['n_episodes']} episodes", flush=True)


if __name__ == "__main__":
    main()
