"""The reports of the Meta-World evidence: success table, ablation table and plot, z PCA plot."""

import json

import numpy as np
import pytest



def test_success_table_has_a_row_per_task_and_the_mean():
    from benchmarks.metaworld import success_table

    table = success_table({"none": {"a": 40.0, "b": 30.0}, "position": {"a": 20.0, "b": 0.0}})
    assert table.splitlines() == [
        "| task | none | position |",
        "|---|---|---|",
        "| a | 40 | 20 |",
        "| b | 30 | 0 |",
        "| **mean** | **35** | **10** |",
    ]


def test_latent_trajectories_follow_rollouts_and_pca_finds_the_varying_axis(tmp_path):
    from examples.reasoning_plot import load_trajectories, pca_2d, plot_latent_trajectories

    codes = tmp_path / "codes.jsonl"
    lines = [  # 2 envs in a batch, 1 slot of d_z = 3, 3 horizons: z moves along axis 0 only
        {"episode": 1, "call": t, "codes": [[[t, 0.0, 1.0]], [[-t, 0.0, 1.0]]]} for t in range(3)
    ]
    codes.write_text("".join(json.dumps(line) + "\n" for line in lines))
    trajectories = load_trajectories(codes)
    assert len(trajectories) == 2 and trajectories[0].shape == (3, 3)
    np.testing.assert_array_equal(trajectories[1][:, 0], [0, -1, -2])
    mean, axes, explained = pca_2d(np.concatenate(trajectories))
    np.testing.assert_allclose(mean, [0, 0, 1])
    np.testing.assert_allclose(np.abs(axes[0]), [1, 0, 0], atol=1e-12)
    assert explained[0] == pytest.approx(1.0)
    assert plot_latent_trajectories({"a": codes, "b": codes}, tmp_path / "z.png").stat().st_size > 0


def grid_rows(cells):
    return [
        {"variant": v, "seed": s, "perturbation": p, "strength": x, "overall_success": y}
        for v, s, p, x, y in cells
    ]


def test_success_table_is_the_mean_and_95_percent_t_interval_over_seeds():
    from benchmarks.render_grids import ci95, success_table

    rows = grid_rows([("full", 1, "none", 0.0, 40.0), ("full", 2, "none", 0.0, 20.0),
                      ("full", 3, "none", 0.0, 30.0), ("no_thoughts", 1, "none", 0.0, 10.0),
                      ("full", 1, "position_widened", 0.2, 5.0)])  # fmt: skip
    # mean 30, s = 10, t(0.975, 2) = 4.3027: half-width 4.3027 * 10 / sqrt(3) = 24.84
    mean, half = ci95([40.0, 20.0, 30.0])
    assert mean == 30.0 and half == pytest.approx(24.841, abs=1e-3)
    table = success_table(rows).splitlines()
    assert table[0] == "| variant | none | widened 0.2 |"
    assert table[2] == "| full | 30.0 ± 24.8 (n=3) | 5.0 ± – (n=1) |"
    assert table[3] == "| no_thoughts | 10.0 ± – (n=1) | – |"
    assert success_table(rows[::-1]).splitlines()[0] == table[0]  # shifts by strength, not row order


def test_paired_difference_is_a_t_interval_over_the_seeds_both_variants_have():
    from benchmarks.render_grids import paired_differences

    rows = grid_rows([("pi05_like", 1, "none", 0.0, 50.0), ("full", 1, "none", 0.0, 60.0),
                      ("pi05_like", 2, "none", 0.0, 40.0), ("full", 2, "none", 0.0, 40.0),
                      ("pi05_like", 3, "none", 0.0, 30.0), ("full", 3, "none", 0.0, 50.0),
                      ("full", 4, "none", 0.0, 99.0)])  # fmt: skip
    # differences +10, 0, +20 (seed 4 has no pair): mean 10, s = 10, half-width 24.84
    lines = paired_differences(rows).splitlines()
    # ±6 at s = 10 needs t(0.975, n - 1) * 10 / sqrt(n) <= 6: n = 13 gives 6.04, n = 14 gives 5.77
    assert lines[2] == "| none | 40.0 | +10.0 | [-14.8, +34.8] | 3 | +10.0, +0.0, +20.0 | 14 |"


def test_grids_side_by_side_pair_each_grid_on_its_own_seeds():
    from benchmarks.render_grids import side_by_side

    scratch = grid_rows([("pi05_like", 1, "none", 0.0, 50.0), ("full", 1, "none", 0.0, 60.0),
                         ("pi05_like", 2, "none", 0.0, 40.0), ("full", 2, "none", 0.0, 40.0),
                         ("pi05_like", 3, "none", 0.0, 30.0), ("full", 3, "none", 0.0, 50.0),
                         ("pi05_like", 1, "position_widened", 0.2, 20.0)])  # fmt: skip
    base = grid_rows([("pi05_like", 1, "none", 0.0, 80.0), ("full", 1, "none", 0.0, 75.0),
                      ("pi05_like", 1, "position_widened", 0.2, 70.0), ("full", 1, "position_widened", 0.2, 72.5),
                      ("full", 2, "position_widened", 0.2, 99.0)])  # fmt: skip
    lines = side_by_side({"from scratch": scratch, "from the base": base}).splitlines()
    assert lines[0] == (
        "| shift | from scratch: pi05_like | full − pi05_like, 95 % CI (seeds) |"
        " from the base: pi05_like | full − pi05_like, 95 % CI (seeds) |"
    )
    # from scratch at none: +10, 0, +20 (the paired-difference test's numbers); one seed: no interval
    assert lines[2] == "| none | 40.0 | +10.0 [-14.8, +34.8] (3) | 80.0 | -5.0 (1) |"
    assert lines[3] == "| widened 0.2 | – | – | 70.0 | +2.5 (1) |"  # full from scratch lacks 0.2


def test_episode_noise_is_the_episode_variance_of_a_seed_mean_over_the_per_seed_variance():
    from benchmarks.render_grids import episode_noise

    def row(variant, seed, strength, a, b):
        return {"variant": variant, "seed": seed, "perturbation": "position_widened", "strength": strength,
                "episode_successes": {"task-a": a, "task-b": b}}  # fmt: skip

    rows = [row("full", 1, 0.2, [1, 1], [0, 0]), row("pi05_like", 1, 0.2, [0, 1], [0, 0]),
            row("full", 2, 0.2, [1, 0], [0, 0]), row("pi05_like", 2, 0.2, [0, 0], [0, 1]),
            row("full", 1, 0.5, [1, 1], [1, 1]), row("pi05_like", 1, 0.5, [0, 0], [0, 0])]  # fmt: skip
    # seed 1: d = 100, 0, 0, 0: mean 25, var 7500 / 3 = 2500, / 4 episodes = 625
    # seed 2: d = 100, 0, 0, -100: mean 0, var 20000 / 3, / 4 = 1666.67
    # (625 + 1666.67) / 2 = 1145.83 over var(25, 0) = 312.5: 3.67; s = 0.5 has one seed, no share
    assert episode_noise(rows).endswith(": widened 0.2 3.67.")


def test_robustness_curve_and_sections_are_written(tmp_path):
    from benchmarks.render_grids import robustness_curve, write_section

    rows = grid_rows([(v, s, p, x, 10.0 * s + x * 10) for v in ("full", "pi05_like") for s in (1, 2)
                      for p, x in (("none", 0.0), ("position_widened", 0.1), ("position_widened", 0.3))])  # fmt: skip
    assert robustness_curve({"a": rows, "b": rows[:3]}, tmp_path / "curve.png").stat().st_size > 0
    readme = tmp_path / "README.md"
    readme.write_text("# head\n<!-- evidence -->\nold\n<!-- /evidence -->\ntail\n")
    write_section(readme, "evidence", "| new |")
    assert readme.read_text() == "# head\n<!-- evidence -->\n| new |\n<!-- /evidence -->\ntail\n"
    with pytest.raises(ValueError, match="no <!-- memory --> ... <!-- /memory --> section"):
        write_section(readme, "memory", "x")


def test_evidence_grid_pairs_seeds_and_names_each_shift():
    from benchmarks.grid_from_scratch import evidence_cells, ungraded_strength
    from benchmarks.metaworld import EVIDENCE, STRENGTHS

    cells = evidence_cells()
    first = cells[: 2 * (1 + len(STRENGTHS))]
    assert {c[1] for c in first} == {1} and {c[0] for c in first} == set(EVIDENCE)
    assert [c[2:] for c in first[: 1 + len(STRENGTHS)]] == [("none", 0.0)] + [
        ("position_widened", s) for s in STRENGTHS
    ]
    assert len(set(cells)) == len(cells)
    assert [ungraded_strength(p) for p in ("none", "position", "object")] == [0.0, 0.5, 1.0]


def test_companion_tracking_pairs_error_with_success_over_all_cells_and_within_a_shift():
    from benchmarks.render_grids import companion_tracking

    success = grid_rows([("full", 1, "none", 0.0, 80.0), ("full", 2, "none", 0.0, 60.0),
                         ("full", 1, "position_widened", 0.5, 40.0), ("full", 2, "position_widened", 0.5, 20.0),
                         ("full", 3, "none", 0.0, 50.0)])  # fmt: skip
    errors = [{"variant": "full", "seed": seed, "strength": strength, "fm_error": error}
              for seed, strength, error in ((1, 0.0, 0.1), (2, 0.0, 0.2), (1, 0.5, 0.3), (2, 0.5, 0.4))]  # fmt: skip
    # error rises as success falls across all 4 cells (rho = -1); within each shift the seed with
    # the lower error succeeds more (centred: e = -0.05, +0.05 against q = +10, -10: r = -1);
    # seed 3 has no error and drops out
    text = companion_tracking(errors, success)
    assert "over 4 cells" in text and "rho(error, success) = -1.00" in text and "r = -1.00" in text
    assert "too few" in companion_tracking(errors[:3], success)


def test_reusability_report_averages_each_code_source_over_seeds(tmp_path):
    from benchmarks.render_grids import render_reusability

    results = tmp_path / "reuse.jsonl"
    rows = [
        {"variant": "full", "seed": 1, "consumer": "teacher", "student": 0.1, "shuffled": 0.3, "zero": 0.5},
        {"variant": "full", "seed": 2, "consumer": "teacher", "student": 0.2, "shuffled": 0.4, "zero": 0.6},
    ]
    rows += [
        {"variant": "raw", "seed": 1, "consumer": "student", "student": 0.7, "shuffled": 0.8, "zero": 0.9},
        {"variant": "full", "seed": 1, "consumer": "student", "student": 0.0, "shuffled": 0.1, "zero": 0.2},
    ]
    results.write_text("".join(json.dumps(row) + "\n" for row in rows))
    assert render_reusability(results).splitlines()[2:] == [
        "| full (teacher) | 0.1500 | 0.3500 | 0.5500 | 2 |",
        "| full (student) | 0.0000 | 0.1000 | 0.2000 | 1 |",
        "| raw (student) | 0.7000 | 0.8000 | 0.9000 | 1 |",
    ]


def test_reusability_under_shift_is_what_another_sample_z_adds_per_consumer_and_shift(tmp_path):
    from benchmarks.render_grids import render_reusability_under_shift

    def row(seed, consumer, perturbation, strength, own, shuffled):
        return {"variant": "full", "seed": seed, "consumer": consumer, "perturbation": perturbation,
                "strength": strength, "student": own, "shuffled": shuffled, "zero": 0.9}  # fmt: skip

    results = tmp_path / "reuse.jsonl"
    rows = [row(1, "student", "position_widened", 0.2, 0.2, 0.25),
            row(1, "teacher", "none", 0.0, 0.1, 0.3), row(2, "teacher", "none", 0.0, 0.2, 0.3)]  # fmt: skip
    results.write_text("".join(json.dumps(r) + "\n" for r in rows))
    # teacher at none: added 0.2 and 0.1, mean 0.15, s = 0.0707, t(0.975, 1) = 12.706: ± 0.6353;
    # ratios 3 and 1.5: 2.25
    assert render_reusability_under_shift(results).splitlines()[2:] == [
        "| full (teacher) | none | 0.1500 | 0.1500 ± 0.6353 | 2.25 | 2 |",
        "| full (student) | widened 0.2 | 0.2000 | 0.0500 ± – | 1.25 | 1 |",
    ]


def test_libero_pro_table_has_the_paper_layout_and_suite_means_of_complete_suites(tmp_path):
    from examples.libero.render_libero_pro import load, render

    rows = [
        ("libero_object", p, v) for p, v in zip(("object", "position", "semantic", "task"), (90, 50, 100, 20))
    ]
    rows += [("libero_goal", "position", 30.0), ("libero_object", "task", 28.0)]  # a rerun replaces the cell
    results = tmp_path / "cr.jsonl"
    results.write_text(
        "".join(
            json.dumps({"label": "CR", "suite": s, "perturbation": p, "pc_success": v}) + "\n"
            for s, p, v in rows
        )
    )
    header, rule, row = render(load([results])).splitlines()
    assert header.split(" | ")[1:6] == [
        "libero_10 Obj.",
        "libero_10 Pos.",
        "libero_10 Sem.",
        "libero_10 Task",
        "libero_10 mean",
    ]
    cells = row.strip("| ").split(" | ")
    assert cells[0] == "CR" and len(cells) == 1 + 4 * 5 + 1
    assert cells[6:11] == ["–", "30.0", "–", "–", "–"]  # libero_goal: incomplete, no mean
    assert cells[11:16] == [
        "90.0",
        "50.0",
        "100.0",
        "28.0",
        "67.0",
    ]  # libero_object: (90 + 50 + 100 + 28) / 4
    assert cells[-1] == "67.0"


def test_from_base_grid_runs_each_cell_once_the_interface_choices_first_beside_full():
    from benchmarks.grid_from_base import EVAL_SEEDS, INTERFACE_CHOICES, PAIRED_SEEDS, grid_cells

    cells = grid_cells()
    assert len(set(cells)) == len(cells)
    first_pair = next(i for i, c in enumerate(cells) if c[0] == "pi05_like")
    choices = cells[:first_pair]
    assert {c[0] for c in choices} == {"full", *INTERFACE_CHOICES}
    for variant, seeds in INTERFACE_CHOICES.items():
        for seed in seeds:  # none and the first graded strength, both episode sets, and full's too
            mine = [c[2:] for c in choices if c[:2] == (variant, seed)]
            assert len(mine) == 2 * len(EVAL_SEEDS) and {e for *_, e in mine} == set(EVAL_SEEDS)
            assert set(mine) <= {c[2:] for c in choices if c[:2] == ("full", seed)}
    pairs = {c for c in cells if c[0] in ("pi05_like", "full")}
    assert {c[1] for c in pairs} == set(PAIRED_SEEDS)


def test_eval_seed_sets_are_averaged_per_cell_and_partial_cells_wait():
    from benchmarks.render_grids import merge_eval_seeds

    def row(variant, eval_seed, successes):
        return {"variant": variant, "seed": 1, "perturbation": "none", "strength": 0.0, "eval_seed": eval_seed,
                "overall_success": 100.0 * np.mean(successes), "episode_successes": {"a": successes}}  # fmt: skip

    rows = [
        row("full", 5000, [True, False]),
        row("full", 6000, [True, True]),
        row("pi05_like", 5000, [False, False]),
    ]
    (merged,) = merge_eval_seeds(rows)  # pi05_like lacks its 6000 set: left out
    assert merged["variant"] == "full" and merged["overall_success"] == 75.0
    assert merged["episode_successes"] == {"a": [True, False, True, True]} and merged["eval_seed"] == [
        5000,
        6000,
    ]


def test_base_table_lists_each_own_task_and_the_mean_a_column_per_base():
    from benchmarks.render_grids import base_table

    first = "pi05_like-seed1/train/checkpoints/006000/pretrained_model"  # how the first base's rows name it
    committed = {"path": "benchmarks/base", "commit": "abc1234", "sha256": "0123456789abcdef"}
    rows = [{"task": "reach-v3", "success": 90.0, "train_steps": 6000, "base": committed},
            {"task": "push-v3", "success": 40.0, "train_steps": 6000, "base": committed},
            {"task": "reach-v3", "success": 20.0, "train_steps": 6000, "base": first}]  # fmt: skip
    assert base_table(rows).splitlines() == [
        "| task | first base (lost), 6000 steps | base 0123456789abcdef, 6000 steps |",
        "|---|---|---|",
        "| reach-v3 | 20 | 90 |",
        "| push-v3 | – | 40 |",
        "| **mean** | **20.0** | **65.0** |",
    ]


def test_a_results_folder_without_rows_renders_nothing_and_writes_nothing(tmp_path, monkeypatch):
    """`render_all` renders the grids that have rows: with none (a fresh results folder) it
    renders and writes nothing, the ablation grid included."""
    from benchmarks import render_grids

    for name in ("EVIDENCE_RESULTS", "COMPANION", "EVIDENCE_REUSABILITY", "BASE_RESULTS", "FROM_BASE_RESULTS",
                 "LATENT_CALIBRATION", "CALIBRATION", "ABLATION_RESULTS", "REUSABILITY"):  # fmt: skip
        monkeypatch.setattr(render_grids, name, tmp_path / "results" / f"{name.lower()}.jsonl")
    readme = tmp_path / "README.md"
    readme.write_text("<!-- ablations -->\n<!-- /ablations -->\n")
    assert render_grids.render_all(readme, readme) == ""
    assert readme.read_text() == "<!-- ablations -->\n<!-- /ablations -->\n"
    assert not (tmp_path / "results").exists()
