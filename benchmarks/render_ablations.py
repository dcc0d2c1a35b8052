"""Render benchmarks/results/metaworld_ablations.jsonl: a markdown table and a bar plot.

Each cell of the table is the overall success (%) over the tasks, mean ± std over training seeds
(std over seeds, ddof = 1; "n=" counts the seeds that have finished so far).

    python benchmarks/render_ablations.py
"""

import json
import sys
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

RESULTS = Path(__file__).resolve().parent / "results" / "metaworld_ablations.jsonl"
REUSABILITY = RESULTS.with_name("metaworld_reusability.jsonl")


def load(results: Path) -> dict[tuple[str, str], list[float]]:
    """(variant, perturbation) -> overall success (%) of each finished seed."""
    cells = defaultdict(list)
    for line in results.read_text().splitlines():
        if line.strip():
            row = json.loads(line)
            cells[(row["variant"], row["perturbation"])].append(row["overall_success"])
    return cells


def mean_std(values: list[float]) -> tuple[float, float]:
    return float(np.mean(values)), float(np.std(values, ddof=1)) if len(values) > 1 else 0.0


def render(results: Path = RESULTS) -> str:
    cells = load(results)
    variants = list(dict.fromkeys(v for v, _ in cells))
    perturbations = list(dict.fromkeys(p for _, p in cells))
    lines = ["| variant | " + " | ".join(perturbations) + " |", "|---" * (len(perturbations) + 1) + "|"]
    for variant in variants:
        row = []
        for perturbation in perturbations:
            values = cells.get((variant, perturbation))
            if values:
                mean, std = mean_std(values)
                row.append(f"{mean:.1f} ± {std:.1f} (n={len(values)})")
            else:
                row.append("–")
        lines.append(f"| {variant} | " + " | ".join(row) + " |")
    table = "\n".join(lines)
    results.with_suffix(".md").write_text(table + "\n")

    figure, axis = plt.subplots(figsize=(1.8 + 1.6 * len(perturbations), 3.5))
    width = 0.8 / len(variants)
    for i, variant in enumerate(variants):
        stats = [mean_std(cells.get((variant, p), [np.nan])) for p in perturbations]
        axis.bar(
            np.arange(len(perturbations)) + (i - (len(variants) - 1) / 2) * width,
            [m for m, _ in stats],
            width,
            yerr=[s for _, s in stats],
            capsize=3,
            label=variant,
        )
    axis.set_xticks(np.arange(len(perturbations)), perturbations)
    axis.set_ylabel("success (%), mean ± std over seeds")
    axis.set_title("Meta-World (3 tasks): CR and its ablations")
    axis.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1))
    figure.savefig(results.with_suffix(".png"), dpi=120, bbox_inches="tight")
    plt.close(figure)
    return table


def render_reusability(results: Path = REUSABILITY) -> str:
    """Markdown table: each consumer's flow-matching error from each code source, mean over
    seeds; variants in order of appearance, the teacher before the student."""
    rows = defaultdict(list)
    for line in results.read_text().splitlines():
        if line.strip():
            row = json.loads(line)
            rows[(row["variant"], row["consumer"])].append(row)
    lines = ["| variant (consumer) | student z | shuffled z | z = 0 | seeds |", "|---|---|---|---|---|"]
    variants = list(dict.fromkeys(variant for variant, _ in rows))
    for variant, consumer in sorted(rows, key=lambda key: (variants.index(key[0]), key[1] != "teacher")):
        runs = rows[(variant, consumer)]
        means = [np.mean([r[source] for r in runs]) for source in ("student", "shuffled", "zero")]
        lines.append(
            f"| {variant} ({consumer}) | " + " | ".join(f"{m:.4f}" for m in means) + f" | {len(runs)} |"
        )
    table = "\n".join(lines)
    results.with_suffix(".md").write_text(table + "\n")
    return table


if __name__ == "__main__":
    print(render(Path(sys.argv[1]) if len(sys.argv) > 1 else RESULTS))
    if len(sys.argv) == 1 and REUSABILITY.exists():
        print(render_reusability())
