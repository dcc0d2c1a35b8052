"""The committed results files of the Meta-World experiments and how their rows are read and
written: one JSON object per line, appended (never rewritten), each naming the commit that
produced it. The grid scripts (metaworld_ablations.py, metaworld_base.py) write them; the
renderer (render_ablations.py) reads them."""

import json
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS_DIR = ROOT / "benchmarks" / "results"

RESULTS = RESULTS_DIR / "metaworld_ablations.jsonl"
EVIDENCE_RESULTS = RESULTS_DIR / "metaworld_evidence.jsonl"
CALIBRATION = RESULTS_DIR / "shift_calibration.jsonl"
REUSABILITY = RESULTS_DIR / "metaworld_reusability.jsonl"
COMPANION = RESULTS_DIR / "metaworld_fm_companion.jsonl"
EVIDENCE_REUSABILITY = RESULTS_DIR / "metaworld_evidence_reusability.jsonl"
BASE_RESULTS = RESULTS_DIR / "metaworld_base.jsonl"
FROM_BASE_RESULTS = RESULTS_DIR / "metaworld_from_base.jsonl"
LATENT_CALIBRATION = RESULTS_DIR / "latent_calibration.jsonl"

EVIDENCE = ("pi05_like", "full")  # the paired comparison, its reference first
# The first base of the from-base grid, lost with its machine before bases were committed: its
# rows name it by the commit it was trained at, not by the hash of its weights.
FIRST_BASE = "d5bf05f"


def base_of(row: dict) -> str:
    """The base a row's model started from: the hash of its weights (`metaworld_base.trained_base`),
    or FIRST_BASE."""
    base = row["base"]
    return base["sha256"] if isinstance(base, dict) and "sha256" in base else FIRST_BASE


def rows(results: Path) -> list[dict]:
    return (
        [json.loads(line) for line in results.read_text().splitlines() if line.strip()]
        if results.exists()
        else []
    )


def append(results: Path, row: dict) -> None:
    results.parent.mkdir(parents=True, exist_ok=True)
    with results.open("a") as file:
        file.write(json.dumps(row) + "\n")


def git_commit() -> str:
    return subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], check=True, capture_output=True, text=True, cwd=ROOT
    ).stdout.strip()
