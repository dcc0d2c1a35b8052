"""Render the Meta-World grids (grid_from_scratch.py, train_base.py, grid_from_base.py) into
benchmarks/README.md (and the two evidence grids side by side into README.md), with their plots.

Every cell is the overall success (%) over the three tasks, as mean ± the half-width of its 95 %
confidence interval over training seeds: a t interval, mean ± t(0.975, n - 1) · s / sqrt(n) with
s the sample std (ddof = 1); "–" where one seed cannot give one. The paired difference
full − pi05_like at a shift is the same t interval over the per-seed differences of two models
trained with the same seed and evaluated on the same episodes (a paired t over seeds; episodes
are not resampled, so the interval is over training seeds only).

    python -m benchmarks.render_grids    # or: python -m benchmarks.grid_from_scratch --report
"""

import argparse
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from scipy import stats

from benchmarks.grid import FIRST_BASE, base_of, read_rows, write_section
from benchmarks.metaworld import (
    ABLATION_RESULTS,
    BASE_RESULTS,
    CALIBRATION,
    COMPANION,
    EVIDENCE,
    EVIDENCE_RESULTS,
    EVIDENCE_REUSABILITY,
    FROM_BASE_RESULTS,
    LATENT_CALIBRATION,
    REUSABILITY,
)
from lerobot_policy_cr.envs.configuration_metaworld import GRADED

README = Path(__file__).resolve().parent / "README.md"
ROOT_README = README.parents[1] / "README.md"  # its results summary holds the grids side by side
GRIDS_FIGURE = EVIDENCE_RESULTS.with_name("metaworld_grids.png")
REFERENCE, CANDIDATE = EVIDENCE
TARGET_HALF_WIDTH = 6.0  # points: issue 20's precision for the paired difference


def shift_name(perturbation: str, strength: float) -> str:
    """A column name: the family, and the strength of a graded one."""
    return f"widened {strength:g}" if perturbation in GRADED else perturbation


def ci95(values: list[float]) -> tuple[float, float]:
    """(mean, half-width of the 95 % t interval); the half-width is nan for a single value."""
    values = np.asarray(values, dtype=float)
    if len(values) < 2:
        return float(values.mean()), float("nan")
    half = stats.t.ppf(0.975, len(values) - 1) * values.std(ddof=1) / np.sqrt(len(values))
    return float(values.mean()), float(half)


def cell_text(values: list[float], digits: int = 1) -> str:
    if not values:
        return "–"
    mean, half = ci95(values)
    return f"{mean:.{digits}f} ± {'–' if np.isnan(half) else f'{half:.{digits}f}'} (n={len(values)})"


def merge_eval_seeds(rows: list[dict]) -> list[dict]:
    """One row per (variant, seed, shift) of rows that carry an `eval_seed` (the from-base grid
    evaluates every checkpoint on each set of episode seeds): `overall_success` is the mean over
    its sets, `episode_successes` their episodes joined per task. A cell lacking one of the
    sets that some cell has is left out until it has them all, so that every cell averages the
    same episodes."""
    sets = sorted({r["eval_seed"] for r in rows})
    cells = defaultdict(dict)
    for row in rows:
        cells[(row["variant"], row["seed"], row["perturbation"], row["strength"])][row["eval_seed"]] = row
    merged = []
    for by_set in cells.values():
        if sorted(by_set) != sets:
            continue
        parts = [by_set[e] for e in sets]
        successes = {
            t: [x for p in parts for x in p["episode_successes"][t]] for t in parts[0]["episode_successes"]
        }
        overall = float(np.mean([p["overall_success"] for p in parts]))
        merged.append(
            parts[0] | {"overall_success": overall, "episode_successes": successes, "eval_seed": sets}
        )
    return merged


def base_name(base: str) -> str:
    return "first base (lost)" if base == FIRST_BASE else f"base {base}"


def base_table(rows: list[dict]) -> str:
    """Markdown: each base's success on each of its own tasks and their mean, a column per base
    (`base_of`), the first base (if any) first."""
    bases = sorted({base_of(r) for r in rows}, key=lambda b: b != FIRST_BASE)
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    success = {(r["task"], base_of(r)): r["success"] for r in rows}
    steps = {base_of(r): r["train_steps"] for r in rows}
    lines = [
        "| task | " + " | ".join(f"{base_name(b)}, {steps[b]} steps" for b in bases) + " |",
        "|---" * (len(bases) + 1) + "|",
    ]
    for task in tasks:
        cells = [f"{success[(task, b)]:.0f}" if (task, b) in success else "–" for b in bases]
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    means = [np.mean([success[(t, b)] for t in tasks if (t, b) in success]) for b in bases]
    lines.append("| **mean** | " + " | ".join(f"**{m:.1f}**" for m in means) + " |")
    return "\n".join(lines)


def by_strength(rows: list[dict]) -> list[dict]:
    """rows in order of their shift's strength (`none` is 0), in file order within one."""
    return sorted(rows, key=lambda r: r["strength"])


def by_cell(rows: list[dict], field: str = "overall_success") -> dict[tuple[str, str], dict[int, float]]:
    """(variant, shift name) -> {seed: the row's `field`} (overall success, %, by default), the
    shifts in order of strength."""
    cells = defaultdict(dict)
    for row in by_strength(rows):
        cells[(row["variant"], shift_name(row["perturbation"], row["strength"]))][row["seed"]] = row[field]
    return cells


def success_table(rows: list[dict], field: str = "overall_success", digits: int = 1) -> str:
    """Markdown: a row per variant, a column per shift, each cell mean ± 95 % CI (n seeds)."""
    cells = by_cell(rows, field)
    variants = list(dict.fromkeys(v for v, _ in cells))
    shifts = list(dict.fromkeys(s for _, s in cells))
    lines = ["| variant | " + " | ".join(shifts) + " |", "|---" * (len(shifts) + 1) + "|"]
    for variant in variants:
        row = [cell_text(list(cells.get((variant, shift), {}).values()), digits) for shift in shifts]
        lines.append(f"| {variant} | " + " | ".join(row) + " |")
    return "\n".join(lines)


def seeds_for(differences: list[float], half_width: float) -> str:
    """The fewest seeds n whose 95 % t half-width t(0.975, n - 1) s / sqrt(n) is within
    `half_width`, if the per-seed differences keep their sample std s; "–" from one seed."""
    if len(differences) < 2:
        return "–"
    spread = float(np.std(differences, ddof=1))
    n = 2
    while stats.t.ppf(0.975, n - 1) * spread / np.sqrt(n) > half_width:
        n += 1
    return str(n)


def pairs(cells: dict, candidate: str, reference: str, shift: str) -> tuple[list[float], list[float]]:
    """(reference's values, candidate − reference) over the seeds both have at `shift`."""
    ours, theirs = cells.get((candidate, shift), {}), cells.get((reference, shift), {})
    seeds = sorted(set(ours) & set(theirs))
    return [theirs[s] for s in seeds], [ours[s] - theirs[s] for s in seeds]


def interval_text(differences: list[float], digits: int = 1) -> str:
    """ "[low, high]" of the 95 % t interval of the mean difference; "–" from one seed."""
    mean, half = ci95(differences)
    return "–" if np.isnan(half) else f"[{mean - half:+.{digits}f}, {mean + half:+.{digits}f}]"


def paired_differences(
    rows: list[dict],
    candidate: str = CANDIDATE,
    reference: str = REFERENCE,
    field: str = "overall_success",
    digits: int = 1,
    target: float | None = TARGET_HALF_WIDTH,
) -> str:
    """Markdown: per shift, candidate − reference over the seeds both have, mean ± 95 % CI, the
    interval's ends, each seed's difference and (with `target`) the seeds an interval of
    ± target would take at the spread seen so far (`seeds_for`)."""
    cells = by_cell(rows, field)
    shifts = list(dict.fromkeys(s for _, s in cells))
    extra = f" seeds for ±{target:g} |" if target is not None else ""
    lines = [
        f"| shift | {reference} | {candidate} − {reference} | 95 % CI | seeds | per seed |" + extra,
        "|---|---|---|---|---|---|" + ("---|" if target is not None else ""),
    ]
    for shift in shifts:
        theirs, differences = pairs(cells, candidate, reference, shift)
        if not differences:
            continue
        d = digits
        lines.append(
            f"| {shift} | {np.mean(theirs):.{d}f} | {np.mean(differences):+.{d}f} | "
            f"{interval_text(differences, d)} | {len(differences)} | "
            + ", ".join(f"{x:+.{d}f}" for x in differences)
            + " |"
            + (f" {seeds_for(differences, target)} |" if target is not None else "")
        )
    return "\n".join(lines)


def side_by_side(grids: dict[str, list[dict]], candidate: str = CANDIDATE, reference: str = REFERENCE) -> str:
    """Markdown: per shift, each grid's (title -> rows) reference success and paired difference
    candidate − reference with its 95 % interval and seed count, a pair of columns per grid."""
    cells = {title: by_cell(rows) for title, rows in grids.items()}
    shifts = list(dict.fromkeys(s for c in cells.values() for _, s in c))
    head = "".join(f" {t}: {reference} | {candidate} − {reference}, 95 % CI (seeds) |" for t in grids)
    lines = ["| shift |" + head, "|---|" + "---|---|" * len(grids)]
    for shift in shifts:
        row = f"| {shift} |"
        for c in cells.values():
            theirs, differences = pairs(c, candidate, reference, shift)
            if not differences:
                row += " – | – |"
                continue
            interval = f" {interval_text(differences)}" if len(differences) > 1 else ""
            row += f" {np.mean(theirs):.1f} | {np.mean(differences):+.1f}{interval} ({len(differences)}) |"
        lines.append(row)
    return "\n".join(lines)


def episode_noise(rows: list[dict], candidate: str = CANDIDATE, reference: str = REFERENCE) -> str:
    """How much of the per-seed differences' spread is the episodes' own noise, per shift. For a
    pair (seed) j with episode differences d_ij = 100 (success of candidate − of reference) on
    the same episode i (task and index), the seed's difference is D_j = mean_i d_ij. The share is
    mean_j [var_i(d_ij) / n_j] / var_j(D_j), both with ddof = 1: near 1, a seed's difference is
    mostly which episodes succeeded, and more episodes per cell narrow the interval as more
    seeds would; near 0, the models themselves differ from seed to seed."""
    by_key = {(r["variant"], r["seed"], shift_name(r["perturbation"], r["strength"])): r for r in rows}
    shares = []
    for shift in dict.fromkeys(shift_name(r["perturbation"], r["strength"]) for r in by_strength(rows)):
        seeds = sorted(
            s for v, s, x in by_key if (v, x) == (candidate, shift) and (reference, s, x) in by_key
        )
        if len(seeds) < 2:
            continue
        within, means = [], []
        for seed in seeds:
            ours = by_key[(candidate, seed, shift)]["episode_successes"]
            theirs = by_key[(reference, seed, shift)]["episode_successes"]
            d = 100.0 * np.concatenate([np.subtract(ours[task], theirs[task], dtype=float) for task in ours])
            within.append(d.var(ddof=1) / len(d))
            means.append(d.mean())
        shares.append(f"{shift} {np.mean(within) / np.var(means, ddof=1):.2f}")
    return (
        f"Episode noise in the paired differences (the episodes' variance of a seed's mean difference, "
        f"averaged over seeds, over the variance of the per-seed differences): "
        f"{'; '.join(shares) or 'none before two pairs'}."
    )


def draw_curves(axis, rows: list[dict], title: str) -> None:
    """Success against the graded shift's strength (`none` is strength 0) on `axis`: one line
    and 95 % CI band per variant."""
    graded = [r for r in rows if r["perturbation"] in ("none", *GRADED)]
    series = defaultdict(lambda: defaultdict(list))
    for row in graded:
        series[row["variant"]][row["strength"]].append(row["overall_success"])
    for variant, points in series.items():
        strengths = sorted(points)
        means, halves = zip(*(ci95(points[s]) for s in strengths), strict=True)
        means, halves = np.array(means), np.nan_to_num(np.array(halves))
        counts = sorted({len(points[s]) for s in strengths})
        (line,) = axis.plot(strengths, means, marker="o", label=f"{variant} (n={'-'.join(map(str, counts))})")
        low, high = np.clip(means - halves, 0, 100), np.clip(means + halves, 0, 100)
        axis.fill_between(strengths, low, high, color=line.get_color(), alpha=0.2)
    axis.set_title(title)
    axis.set_ylim(0, 100)
    axis.legend(fontsize=8)


def robustness_curve(grids: dict[str, list[dict]], figure_path: Path) -> Path:
    """One panel of `draw_curves` per grid (title -> rows), side by side on one y axis."""
    figure, axes = plt.subplots(1, len(grids), figsize=(5.5 * len(grids), 3.5), sharey=True, squeeze=False)
    for axis, (title, rows) in zip(axes[0], grids.items(), strict=True):
        draw_curves(axis, rows, title)
    axes[0][0].set_ylabel("success (%), mean and 95 % CI")
    figure.supxlabel("position shift strength s (start range widened by s × its width per side)", fontsize=10)
    figure.savefig(figure_path, dpi=120, bbox_inches="tight")
    plt.close(figure)
    return figure_path


def ablation_plot(rows: list[dict], figure_path: Path) -> Path:
    cells = by_cell(rows)
    variants = list(dict.fromkeys(v for v, _ in cells))
    shifts = list(dict.fromkeys(s for _, s in cells))
    figure, axis = plt.subplots(figsize=(1.8 + 1.6 * len(shifts), 3.5))
    width = 0.8 / len(variants)
    for i, variant in enumerate(variants):
        summary = [
            ci95(list(cells[(variant, s)].values())) if (variant, s) in cells else (np.nan, 0) for s in shifts
        ]
        axis.bar(
            np.arange(len(shifts)) + (i - (len(variants) - 1) / 2) * width,
            [m for m, _ in summary],
            width,
            yerr=np.nan_to_num([h for _, h in summary]),
            capsize=3,
            label=variant,
        )
    axis.set_xticks(np.arange(len(shifts)), shifts)
    axis.set_ylabel("success (%), mean and 95 % CI over seeds")
    axis.set_title("Meta-World (3 tasks): CR and its ablations")
    axis.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1))
    figure.savefig(figure_path, dpi=120, bbox_inches="tight")
    plt.close(figure)
    return figure_path


def render_reusability(results: Path = REUSABILITY) -> str:
    """Markdown table: each consumer's flow-matching error from each code source, mean over
    seeds; variants in order of appearance, the teacher before the student."""
    rows = defaultdict(list)
    for row in read_rows(results):
        rows[(row["variant"], row["consumer"])].append(row)
    lines = ["| variant (consumer) | student z | shuffled z | z = 0 | seeds |", "|---|---|---|---|---|"]
    variants = list(dict.fromkeys(variant for variant, _ in rows))
    for variant, consumer in sorted(rows, key=lambda key: (variants.index(key[0]), key[1] != "teacher")):
        runs = rows[(variant, consumer)]
        means = [np.mean([r[source] for r in runs]) for source in ("student", "shuffled", "zero")]
        lines.append(
            f"| {variant} ({consumer}) | " + " | ".join(f"{m:.4f}" for m in means) + f" | {len(runs)} |"
        )
    return "\n".join(lines)


def render_reusability_under_shift(results: Path = EVIDENCE_REUSABILITY) -> str:
    """Markdown: per consumer and shift, the error from the student's own z, how much another
    sample's z adds to it (shuffled − own, mean ± 95 % t interval over seeds) and the ratio
    shuffled / own (mean over seeds): whether z stays read under the shift."""
    cells = defaultdict(list)
    for row in read_rows(results):
        cells[(row["variant"], row["consumer"], shift_name(row["perturbation"], row["strength"]))].append(row)
    lines = [
        "| variant (consumer) | shift | own z | shuffled − own z | shuffled / own | seeds |",
        "|---|---|---|---|---|---|",
    ]
    variants = list(dict.fromkeys(variant for variant, _, _ in cells))
    for variant, consumer, shift in sorted(cells, key=lambda k: (variants.index(k[0]), k[1] != "teacher")):
        runs = cells[(variant, consumer, shift)]
        added, half = ci95([r["shuffled"] - r["student"] for r in runs])
        ratio = np.mean([r["shuffled"] / r["student"] for r in runs])
        own = np.mean([r["student"] for r in runs])
        interval = "–" if np.isnan(half) else f"{half:.4f}"
        lines.append(
            f"| {variant} ({consumer}) | {shift} | {own:.4f} | {added:.4f} ± {interval} | {ratio:.2f} | {len(runs)} |"
        )
    return "\n".join(lines)


def companion_tracking(companion: list[dict], evidence: list[dict]) -> str:
    """Whether the held-out flow-matching error tracks closed-loop success, over the cells
    (variant, seed, strength) that have both: Spearman's rho of error against success over all
    of them (the shift moves both), and Pearson's r after subtracting each shift's means (at one
    shift, does a checkpoint with a lower error succeed more?)."""
    success = {(r["variant"], r["seed"], r["strength"]): r["overall_success"] for r in evidence}
    pairs = [(r["strength"], r["fm_error"], success[k]) for r in companion
             if (k := (r["variant"], r["seed"], r["strength"])) in success]  # fmt: skip
    if len(pairs) < 4:
        return f"Tracking: {len(pairs)} cells have both an error and a success; too few to say."
    strengths, errors, successes = (np.array(x) for x in zip(*pairs, strict=True))
    rho, p_all = stats.spearmanr(errors, successes)
    centred = [(errors[strengths == s] - errors[strengths == s].mean(),
                successes[strengths == s] - successes[strengths == s].mean()) for s in np.unique(strengths)]  # fmt: skip
    e, q = (np.concatenate(x) for x in zip(*centred, strict=True))
    r, p_within = stats.pearsonr(e, q) if e.std() > 0 and q.std() > 0 else (float("nan"), float("nan"))
    return (
        f"Tracking, over {len(pairs)} cells with both: Spearman's rho(error, success) = {rho:.2f} "
        f"(p = {p_all:.2g}); within a shift (each shift's means removed), Pearson's r = {r:.2f} (p = {p_within:.2g})."
    )


def render_companion(results: Path = COMPANION, evidence: Path = EVIDENCE_RESULTS) -> str:
    """The held-out flow-matching error per variant and shift (mean ± 95 % CI over seeds), the
    paired difference full − pi05_like, and whether it tracks closed-loop success."""
    rows = read_rows(results)
    return "\n\n".join(
        [
            success_table(rows, "fm_error", 4),
            paired_differences(rows, field="fm_error", digits=4, target=None),
            companion_tracking(rows, read_rows(evidence)),
        ]
    )


def render_all(readme: Path = README, root_readme: Path = ROOT_README) -> str:
    """Every table and plot of the grids that have results, written into readme's sections (and
    the two evidence grids side by side into root_readme's too); their text, in that order."""
    written, grids = [], {}

    def put(section: str, text: str, *readmes: Path) -> None:
        for target in readmes or (readme,):
            write_section(target, section, text)
        written.append(text)

    if EVIDENCE_RESULTS.exists():
        rows = grids["from scratch"] = read_rows(EVIDENCE_RESULTS)
        robustness_curve(
            {"Meta-World (3 tasks), trained from scratch": rows}, EVIDENCE_RESULTS.with_suffix(".png")
        )
        put("evidence", "\n\n".join([success_table(rows), paired_differences(rows), episode_noise(rows)]))
    if COMPANION.exists():
        put("companion", render_companion())
    if EVIDENCE_REUSABILITY.exists():
        put("reusability_under_shift", render_reusability_under_shift())
    if BASE_RESULTS.exists():
        put("base", base_table(read_rows(BASE_RESULTS)))
    if FROM_BASE_RESULTS.exists():  # the committed base's grid, and the first base's rows apart
        all_rows = read_rows(FROM_BASE_RESULTS)
        for section, first in (("from_base", False), ("from_first_base", True)):
            rows = merge_eval_seeds([r for r in all_rows if (base_of(r) == FIRST_BASE) == first])
            others = [v for v in dict.fromkeys(r["variant"] for r in rows) if v not in EVIDENCE]
            against_full = [paired_differences(rows, v, CANDIDATE, target=None) for v in others]
            if not first:
                grids["from the base"] = rows
            put(
                section,
                "\n\n".join(
                    [success_table(rows), paired_differences(rows), episode_noise(rows), *against_full]
                ),
            )
    if len(grids) == 2:
        robustness_curve(  # the pair only: the from-base grid's other variants have their tables
            {
                f"Meta-World (3 tasks), {t}": [r for r in rows if r["variant"] in EVIDENCE]
                for t, rows in grids.items()
            },
            GRIDS_FIGURE,
        )
        put("grids", side_by_side(grids), readme, root_readme)
    if LATENT_CALIBRATION.exists():
        rows = [r | {"variant": f"full d_z={r['latent_dim']}"} for r in read_rows(LATENT_CALIBRATION)]
        put("latent_calibration", success_table(rows))
    if CALIBRATION.exists():
        put("calibration", success_table(read_rows(CALIBRATION)))
    if ABLATION_RESULTS.exists():
        rows = read_rows(ABLATION_RESULTS)
        ablation_plot(rows, ABLATION_RESULTS.with_suffix(".png"))
        put("ablations", success_table(rows))
    if REUSABILITY.exists():
        put("reusability", render_reusability())
    return "\n\n".join(written)


def main():
    argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    ).parse_args()
    print(render_all())


if __name__ == "__main__":
    main()
