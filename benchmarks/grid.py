"""The machinery of the benchmark grids: results rows, the cells still to run, the runners around
the stock lerobot-train and lerobot-eval, and the environment a grid process sets up.

A results file holds one JSON object per line, appended (never rewritten), each naming the commit
that produced it. A cell is a named tuple whose field names are the fields of its rows that name
it (`Cell`, or a grid's own): a row holds a cell when its values of those fields (`key`) are the
cell's, so `pending` gives the cells no row holds yet and a stopped grid continues where it
stopped. The runners reuse what a run finished: `train` a run whose final step is saved (and
resumes one that stopped half-way), `evaluate` an evaluation of the same flags and the same
checkpoint weights (a checkpoint retrained at the same path is evaluated afresh).

The cost scripts' reports (results/memory.json of memory_cr.py, benchmark.json and compile.json of
cost_cr.py, gpu_check.json) are one JSON object each, not rows: memory_cr.py resumes by the `cell`
list each of its rows holds, (size, recipe, batch, model, meta), and rewrites the whole report with
its summary and tables (gpu_check.py reads its rows by that list), so it does not append rows for
`pending`.
"""

import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import NamedTuple

from lerobot_policy_cr.adapters import ADAPTER_WEIGHTS_FILE
from lerobot_policy_cr.checkpoints import STUDENT_FILE

ROOT = Path(__file__).resolve().parents[1]
RESULTS_DIR = ROOT / "benchmarks" / "results"
# The first base of the from-base grid, lost with its machine before bases were committed: its
# rows name it by the commit it was trained at, not by the hash of its weights.
FIRST_BASE = "d5bf05f"


class Cell(NamedTuple):
    """A cell of the Meta-World grids: a variant trained with one seed, at one shift."""

    variant: str
    seed: int
    perturbation: str
    strength: float


def base_of(row: Mapping) -> str:
    """The base a row's model started from: the hash of its weights (`metaworld.trained_base`),
    or FIRST_BASE."""
    base = row["base"]
    return base["sha256"] if isinstance(base, dict) and "sha256" in base else FIRST_BASE


def key(row: Mapping, fields: Iterable[str]) -> tuple:
    """A row's values of `fields`, as the committed rows hold them: `base` by `base_of`; a row
    without a shift (scored before the graded shifts) is at `none`, strength 0."""
    defaults = {"perturbation": "none", "strength": 0.0}
    return tuple(
        base_of(row) if field == "base" else row[field] if field in row else defaults[field]
        for field in fields
    )


def read_rows(results: Path) -> list[dict]:
    return (
        [json.loads(line) for line in results.read_text().splitlines() if line.strip()]
        if results.exists()
        else []
    )


def append(results: Path, row: dict) -> None:
    results.parent.mkdir(parents=True, exist_ok=True)
    with results.open("a") as file:
        file.write(json.dumps(row) + "\n")


def pending(results: Path, cells: Iterable[NamedTuple], **shared) -> list:
    """The cells that no row of `results` holds, in order. `shared`: fields every cell has alike
    beside its own (the base it starts from, the episodes per task), which a row must match too."""
    cells = list(cells)
    if not cells:
        return []
    fields = (*cells[0]._fields, *shared)
    done = {key(row, fields) for row in read_rows(results)}
    return [cell for cell in cells if (*cell, *shared.values()) not in done]


def git_commit() -> str:
    return subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], check=True, capture_output=True, text=True, cwd=ROOT
    ).stdout.strip()


def set_up_environment(render_threads: int | None = 1, offline: bool = True) -> None:
    """What a grid process needs before it renders or loads anything, unless the caller set it:
    MuJoCo's headless renderer (EGL), the Hub off when `offline` (a grid's files are all local)
    and `render_threads`
    threads per context of Mesa's software renderer (`LP_NUM_THREADS`: one is faster beside a
    second grid process, benchmarks/README.md "What a cell costs"; None leaves Mesa's default)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    if offline:
        os.environ.setdefault("HF_HUB_OFFLINE", "1")
    if render_threads is not None:
        os.environ.setdefault("LP_NUM_THREADS", str(render_threads))


def lerobot(name: str, *flags: str) -> None:
    """Run a LeRobot console script of this Python's environment; its progress shows as it runs."""
    subprocess.run([str(Path(sys.executable).with_name(name)), *flags], check=True)


def final_checkpoint(train_dir: Path, steps: int) -> Path:
    """Where a training run of `steps` steps saves its last step (complete once it exists)."""
    return train_dir / "checkpoints" / f"{steps:06d}" / "pretrained_model"


def train(train_dir: Path, flags: list[str], steps: int, commit_file: Path | None = None) -> Path:
    """The last checkpoint of stock lerobot-train with `flags` (whose output_dir is train_dir and
    whose steps are `steps`): reused once the final step is saved, resumed from the last
    checkpoint when a run stopped half-way, else trained afresh in an emptied train_dir (the
    commit it starts at written to `commit_file`, for the rows to name)."""
    checkpoint = train_dir / "checkpoints" / "last" / "pretrained_model"
    if final_checkpoint(train_dir, steps).exists():
        return checkpoint
    if checkpoint.exists():
        lerobot("lerobot-train", "--resume=true", f"--config_path={checkpoint / 'train_config.json'}")
        return checkpoint
    shutil.rmtree(train_dir, ignore_errors=True)
    train_dir.parent.mkdir(parents=True, exist_ok=True)
    if commit_file is not None:
        commit_file.write_text(git_commit() + "\n")
    lerobot("lerobot-train", *flags)
    return checkpoint


# A simulated evaluation counts the actions outside the checkpoint's bound instead of stopping at
# the first (README, "Run it on your robot"); not part of the recorded flags: runs from before the
# bound acted the same, unbounded.
SIMULATED = "--policy.out_of_bound_actions=count"
EVAL_RUN = "lerobot_eval_run.json"  # beside eval_info.json: the flags, the checkpoint, the seconds
WEIGHTS = (STUDENT_FILE, ADAPTER_WEIGHTS_FILE)  # a policy's weights, or a LoRA's


def checkpoint_identity(flags: Iterable[str]) -> dict | None:
    """What tells the checkpoint of `--policy.path` from one saved before it at the same path: the
    size and mtime of its weights file (WEIGHTS: whichever it holds), cheap at any size. None for
    a path holding none (a Hub id: its revision is the Hub's)."""
    path = next((flag.split("=", 1)[1] for flag in flags if flag.startswith("--policy.path=")), None)
    for name in WEIGHTS if path is not None else ():
        if (weights := Path(path) / name).exists():
            stat = weights.stat()
            return {"weights": name, "size": stat.st_size, "mtime_ns": stat.st_mtime_ns}
    return None


def evaluate(eval_dir: Path, flags: list[str], writes: Iterable[Path] = ()) -> tuple[dict, float]:
    """eval_info.json of stock lerobot-eval with `flags` (whose output_dir is eval_dir) and the
    seconds the run took: read back when eval_dir holds a finished run of the same flags and the
    same checkpoint (`checkpoint_identity`: a run recorded without it is not reused), else run
    afresh in an emptied eval_dir, the files outside it that the run appends to (`writes`)
    removed first."""
    info, run = eval_dir / "eval_info.json", eval_dir / EVAL_RUN
    checkpoint = checkpoint_identity(flags)
    if info.exists() and run.exists():
        done = json.loads(run.read_text())
        if done["flags"] == list(flags) and "checkpoint" in done and done["checkpoint"] == checkpoint:
            return json.loads(info.read_text()), done["seconds"]
    shutil.rmtree(eval_dir, ignore_errors=True)
    for path in writes:
        path.unlink(missing_ok=True)
    start = time.time()
    lerobot("lerobot-eval", *flags, SIMULATED)
    seconds = time.time() - start
    run.write_text(json.dumps({"flags": list(flags), "checkpoint": checkpoint, "seconds": seconds}) + "\n")
    return json.loads(info.read_text()), seconds


def write_section(readme: Path, name: str, text: str) -> None:
    """Replace what stands between `<!-- name -->` and `<!-- /name -->` in readme with text."""
    begin, end = f"<!-- {name} -->", f"<!-- /{name} -->"
    content = readme.read_text()
    if begin not in content or end not in content:
        raise ValueError(f"{readme} has no {begin} ... {end} section to write the {name} table into")
    head, rest = content.split(begin, 1)
    readme.write_text(f"{head}{begin}\n{text}\n{end}{rest.split(end, 1)[1]}")
