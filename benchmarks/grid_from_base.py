"""The grid from the base (issue 28): `pi05_like` and full CR fine-tuned from one pretrained
base (benchmarks/train_base.py) on the from-scratch grid's demos, for the same steps, on
paired seeds; resumable, run by hand.

Every cell is (variant, seed, perturbation, strength, eval_seed): fine-tune the variant with stock
lerobot-train `--policy.pretrained_path=<base>` (the main job's flags, CR's modules new, the rest
the base's), evaluate it with stock lerobot-eval at `none` and the graded `position_widened`
strengths on two sets of episode seeds (`EVAL_SEEDS`: most of a seed's paired difference in the
from-scratch grid was which episodes succeeded; the renderer averages a cell's sets), and append
one row to FROM_BASE_RESULTS naming the base (the committed one, `metaworld.BASE_DIR`: its
path, training commit and weights hash; a cell is done only for the base its row names). The
interface choices (`INTERFACE_CHOICES`, beside full on their seeds) come first, then the pairs,
then the second tier (`SECOND_TIER`), each paired against full. `--calibrate-latent` fine-tunes
full at each latent size of `LATENT_DIMS` (rows to LATENT_CALIBRATION), to fix `LATENT_DIM`.

    MUJOCO_GL=egl OMP_NUM_THREADS=1 python -m benchmarks.grid_from_base --out outputs/from_base --seeds 1,3,5
    python -m benchmarks.grid_from_base --calibrate-latent --seeds 1
    python -m benchmarks.grid_from_base --pending   # the cells still to run for the committed base
"""

import argparse
from pathlib import Path
from typing import NamedTuple

from benchmarks.grid import append, pending, set_up_environment
from benchmarks.metaworld import (
    EVIDENCE,
    FROM_BASE_RESULTS,
    LATENT_CALIBRATION,
    SEEDS,
    TASKS,
    VARIANTS,
    cell_row,
    graded_shifts,
    run_dir,
    train_variant,
    trained_base,
)

# gemma_tiny's D = 64. The paper codes tau in R^2048 with d_z = 128, D/16; here D/16 = 4 ..
# D/4 = 16 are calibrated (`--calibrate-latent`, two seeds, `none` and the first graded strength).
# Calibrated on seeds 1-2 (LATENT_CALIBRATION, 60 episodes per cell, episode seeds from 5000):
# d_z = 4 / 8 / 16 gave 87.5 / 83.3 / 87.5 % at none and 80.0 / 81.7 / 79.2 % at s = 0.2, all
# within 4.2 points of each other against 95 % intervals of ±10-32: no size is better, so the
# paper's ratio D/16 is kept, the one that compresses tau most.
LATENT_DIMS = (4, 8, 16)
LATENT_DIM = 4
SECOND_TIER = ("no_gaussian_latent", "no_self_verification")
PAIRED_SEEDS = SEEDS[:9]  # at least nine pairs of the evidence pair
SECOND_TIER_SEEDS = SEEDS[:6]
# The two interface choices that d_z < D reopens (issue 28 item 2), the paper's side of each
# against full's default, with the seeds each is paired against full on: L_wae shaping tau (the
# paper as written, against full's sg(tau)), and PyTorch's init of q_phi / p_psi (against the
# near-identity init, which at d_z = 4 < D is a rank-4 projection, no longer the identity). At
# `none` and the first graded strength, both episode sets; run before the pairs, since they decide
# what full is. Three seeds each first (at two, a 95 % t interval is ±12.7 s / sqrt(2) and holds 0
# at any spread seen here). wae_into_tau took six: at three, every seed was below full at both
# shifts but the intervals held 0 by 1.2-1.5 points, and the default at pi0.5 size hung on it
# (issue 28: a departure from the paper stays only where the grid shows it helps). At six it is
# 10.0 points below full at none ([-16.1, -3.9]) and 8.7 at 0.2 ([-13.0, -4.5]): sg(tau) stays.
INTERFACE_CHOICES = {"wae_into_tau": SEEDS[:6], "random_wae_init": SEEDS[:3]}
# Episode seeds of every cell, each set 20 episodes per task; away from every recording seed
# (demos 0-2044, held-out 100000+, base 200000+).
EVAL_SEEDS = (5000, 6000)


def variant_flags(variant: str, base: Path, latent_dim: int) -> list[str]:
    return [*VARIANTS[variant], f"--policy.pretrained_path={base}", f"--policy.latent_dim={latent_dim}"]


def run_name(variant: str, latent_dim: int) -> str:
    """The training run's directory name: a variant with thoughts is named by its latent size."""
    return variant if variant == "pi05_like" else f"{variant}-dz{latent_dim}"


class FromBaseCell(NamedTuple):
    """A cell of the from-base grid: a variant fine-tuned with one seed, at one shift, evaluated
    on one set of episode seeds (and, shared by the cells, from one base)."""

    variant: str
    seed: int
    perturbation: str
    strength: float
    eval_seed: int


class LatentCell(NamedTuple):
    """A cell of the latent-size calibration: full CR at one d_z, one seed, one shift."""

    latent_dim: int
    seed: int
    perturbation: str
    strength: float


def grid_cells() -> list[FromBaseCell]:
    """The cells, each once: the interface choices with full on their seeds, the evidence pair
    seed by seed, then the second tier on its seeds."""
    shifts = [(*shift, e) for shift in graded_shifts() for e in EVAL_SEEDS]
    paired = {"full": set().union(*INTERFACE_CHOICES.values())} | INTERFACE_CHOICES
    choices = [
        FromBaseCell(v, s, *shift)
        for s in SEEDS
        for v, seeds in paired.items()
        if s in seeds
        for shift in shifts[:4]
    ]
    pair = [FromBaseCell(v, s, *shift) for s in PAIRED_SEEDS for v in EVIDENCE for shift in shifts]
    second = [FromBaseCell(v, s, *shift) for s in SECOND_TIER_SEEDS for v in SECOND_TIER for shift in shifts]
    return list(dict.fromkeys(choices + pair + second))


def run_cell(out, base, variant, seed, perturbation, strength, eval_seed, latent_dim, steps, episodes):
    """Fine-tune `variant` from `base` (trained_base: its checkpoint and its row fields) and
    evaluate it at one cell."""
    checkpoint, base_fields = base
    name = run_name(variant, latent_dim)
    trained = train_variant(out, name, seed, steps, variant_flags(variant, checkpoint, latent_dim))
    eval_dir = run_dir(out, name, seed) / f"eval-{perturbation}-{strength:g}-{eval_seed}"
    row = cell_row(trained, eval_dir, variant, seed, perturbation, strength, episodes, eval_seed)
    return row | {
        "latent_dim": latent_dim if variant != "pi05_like" else None,
        "train_steps": steps,
        "train_flags": VARIANTS[variant],
        "base": base_fields,
    }


def pending_cells(base_fields: dict, variants, seeds) -> list[FromBaseCell]:
    """The cells of `variants` and `seeds` that no row of FROM_BASE_RESULTS for this base holds
    yet (`base_fields`: what its rows say of the base, `trained_base`)."""
    cells = pending(FROM_BASE_RESULTS, grid_cells(), base=base_fields["sha256"])
    return [cell for cell in cells if cell.variant in variants and cell.seed in seeds]


def fill(out, base, variants, seeds, steps, episodes):
    for cell in pending_cells(base[1], variants, seeds):
        row = run_cell(out, base, *cell, LATENT_DIM, steps, episodes)
        append(FROM_BASE_RESULTS, row)
        print(f"{tuple(cell)}: {row['overall_success']:.1f}% -> {FROM_BASE_RESULTS}", flush=True)


def calibrate_latent(out, base, seeds, steps, episodes):
    """Full CR at each of LATENT_DIMS, at `none` and the first graded strength, the first eval set."""
    cells = (LatentCell(d, s, *shift) for s in seeds for d in LATENT_DIMS for shift in graded_shifts()[:2])
    for latent_dim, seed, perturbation, strength in pending(
        LATENT_CALIBRATION, cells, base=base[1]["sha256"]
    ):
        row = run_cell(
            out, base, "full", seed, perturbation, strength, EVAL_SEEDS[0], latent_dim, steps, episodes
        )
        append(LATENT_CALIBRATION, row)
        print(
            f"d_z={latent_dim} seed {seed} {perturbation} {strength}: {row['overall_success']:.1f}%",
            flush=True,
        )


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="outputs/from_base")
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--episodes", type=int, default=20, help="evaluation episodes per task and eval seed")
    parser.add_argument("--expert-episodes", type=int, default=15, help="recorded per task")
    parser.add_argument("--variants", default=",".join((*INTERFACE_CHOICES, *EVIDENCE, *SECOND_TIER)))
    parser.add_argument("--seeds", default=",".join(map(str, PAIRED_SEEDS)))
    parser.add_argument("--calibrate-latent", action="store_true", help=f"full CR at d_z in {LATENT_DIMS}")
    parser.add_argument("--pending", action="store_true", help="list the cells still to run, run none")
    args = parser.parse_args()
    base = trained_base()
    seeds = [int(s) for s in args.seeds.split(",")]
    if args.pending:
        for cell in pending_cells(base[1], args.variants.split(","), seeds):
            print(tuple(cell))
        return
    set_up_environment()
    from benchmarks.record_metaworld import record_once

    out = Path(args.out) / base[1]["sha256"]  # a fine-tune is reused only from its own base
    record_once(out / "dataset", TASKS.split(","), args.expert_episodes)  # the from-scratch grid's demos
    if args.calibrate_latent:
        calibrate_latent(out, base, seeds, args.steps, args.episodes)
    else:
        fill(out, base, args.variants.split(","), seeds, args.steps, args.episodes)


if __name__ == "__main__":
    main()
