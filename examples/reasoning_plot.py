"""PCA of CR's latent-code trajectories recorded by `lerobot-eval --policy.latent_codes_file=...`.

Each file holds one JSON line per action horizon, {"episode", "call", "codes": (B, N, d_z)}.
A trajectory is one rollout's sequence of codes (all N slots concatenated per horizon). One PCA is
fitted on every point of every file, so the panels share axes; points are coloured by time.

    python -m examples.reasoning_plot out.png none=outputs/metaworld/reasoning/none.jsonl \\
        semantic=outputs/metaworld/reasoning/semantic.jsonl
"""

import json
import sys
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np


def load_trajectories(codes_file: str | Path) -> list[np.ndarray]:
    """One (T, N·d_z) array per rollout (batch entry b of episode e), in the file's order."""
    rollouts = defaultdict(list)
    for line in Path(codes_file).read_text().splitlines():
        record = json.loads(line)
        for b, codes in enumerate(record["codes"]):
            rollouts[(record["episode"], b)].append(np.asarray(codes, dtype=np.float64).ravel())
    return [np.stack(points) for points in rollouts.values()]


def pca_2d(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean (D,), the top-2 principal axes (2, D) and their explained-variance fractions (2,)."""
    mean = points.mean(0)
    _, singular, axes = np.linalg.svd(points - mean, full_matrices=False)
    variance = singular**2
    return mean, axes[:2], variance[:2] / variance.sum()


def plot_latent_trajectories(codes_files: dict[str, str | Path], output: str | Path, title: str = "") -> Path:
    trajectories = {name: load_trajectories(path) for name, path in codes_files.items()}
    everything = np.concatenate([t for runs in trajectories.values() for t in runs])
    mean, axes, explained = pca_2d(everything)
    longest = max(len(t) for runs in trajectories.values() for t in runs)
    figure, panels = plt.subplots(  # one PCA space: the panels share their axes, labelled once
        1, len(trajectories), figsize=(4.5 * len(trajectories), 4), squeeze=False, sharex=True, sharey=True
    )
    for panel, (name, runs) in zip(panels[0], trajectories.items(), strict=True):
        for run in runs:
            xy = (run - mean) @ axes.T
            panel.plot(xy[:, 0], xy[:, 1], color="0.7", linewidth=0.8, zorder=1)
            points = panel.scatter(
                xy[:, 0],
                xy[:, 1],
                c=np.arange(len(xy)),
                cmap="viridis",
                vmin=0,
                vmax=longest - 1,
                s=14,
                zorder=2,
            )
            panel.scatter(xy[:1, 0], xy[:1, 1], marker="x", color="black", s=30, zorder=3)
        panel.set_title(f"{name} ({len(runs)} rollouts)")
        panel.set_xlabel(f"PC1 ({explained[0]:.0%})")
    panels[0, 0].set_ylabel(f"PC2 ({explained[1]:.0%})")
    figure.suptitle(f"latent codes z of CR, PCA over all points: {title}")
    figure.colorbar(points, ax=panels[0].tolist(), label="action horizon (time)")
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(output, dpi=120, bbox_inches="tight")
    plt.close(figure)
    return output


if __name__ == "__main__":
    files = dict(argument.split("=", 1) for argument in sys.argv[2:])
    print(plot_latent_trajectories(files, sys.argv[1]))
