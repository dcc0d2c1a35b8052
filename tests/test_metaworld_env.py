"""`--env.type=cr_metaworld`: size, episode limit, seeded perturbations, and the expert recorder."""

import json
import os
import sys

import numpy as np
import pytest
from conftest import EXAMPLES
from lerobot.envs.configs import EnvConfig
from lerobot.envs.factory import make_env_config
from lerobot.envs.utils import preprocess_observation

from lerobot_policy_cr.envs.configuration_metaworld import CRMetaworldEnvConfig
from lerobot_policy_cr.envs.metaworld_env import (
    HELD_OUT_VARIANTS,
    PARAPHRASES,
    CRMetaworldEnv,
    draw_outside,
    draw_widened,
)
from lerobot_policy_cr.tiny_tokenizer import PACKAGED_TOKENIZER, load_tokenizer

TASK = "button-press-v3"


def start(perturbation: str, seed: int, task: str = TASK, size: int = 32, strength: float = 0.0):
    env = CRMetaworldEnv(
        task, perturbation=perturbation, observation_height=size, observation_width=size, strength=strength
    )
    observation, _ = env.reset(seed=seed)
    result = observation, env._env._last_rand_vec.copy(), env
    env.close()
    return result


def test_config_is_a_registered_env_type_with_the_requested_size():
    assert EnvConfig.get_choice_class("cr_metaworld") is CRMetaworldEnvConfig
    config = make_env_config("cr_metaworld", observation_height=48, observation_width=40, episode_length=7)
    assert config.features["pixels/top"].shape == (48, 40, 3)
    assert config.features_map == {
        "action": "action",
        "agent_pos": "observation.state",
        "pixels/top": "observation.image",
    }
    with pytest.raises(ValueError, match="env.perturbation='rotation' is not one of"):
        CRMetaworldEnvConfig(perturbation="rotation")
    with pytest.raises(ValueError, match="env.perturbation='task' has no entry for task 'assembly-v3'"):
        CRMetaworldEnv("assembly-v3", perturbation="task")
    with pytest.raises(ValueError, match="env.strength=0.2 applies to the graded perturbations"):
        CRMetaworldEnvConfig(perturbation="position", strength=0.2)
    with pytest.raises(ValueError, match="env.strength must be >= 0"):
        CRMetaworldEnvConfig(perturbation="position_widened", strength=-0.1)
    config = make_env_config("cr_metaworld", perturbation="position_widened", strength=0.25)
    assert config.gym_kwargs["strength"] == 0.25


def test_vector_envs_per_task_with_size_limit_and_lerobot_keys():
    config = make_env_config(
        "cr_metaworld", task=f"{TASK},reach-v3", observation_height=48, observation_width=40, episode_length=7
    )
    envs = config.create_envs(n_envs=2)
    assert list(envs) == [TASK, "reach-v3"] and list(envs[TASK]) == [0]
    vector = envs[TASK][0]
    assert vector.num_envs == 2 and vector.call("_max_episode_steps") == (7, 7)
    observation, _ = vector.reset(seed=[0, 1])
    batch = preprocess_observation(observation)
    assert batch["observation.image"].shape == (2, 3, 48, 40)
    assert batch["observation.state"].shape == (2, 4)
    assert vector.call("task_description") == ("Press a button", "Press a button")
    for group in envs.values():
        group[0].close()


@pytest.mark.parametrize("perturbation", ["none", "position", "object"])
def test_a_seed_fixes_the_scene_and_another_seed_changes_it(perturbation):
    first, vec_a, _ = start(perturbation, seed=3)
    again, vec_b, _ = start(perturbation, seed=3)
    other, vec_c, _ = start(perturbation, seed=4)
    np.testing.assert_array_equal(vec_a, vec_b)
    np.testing.assert_array_equal(first["pixels"], again["pixels"])
    assert not np.allclose(vec_a, vec_c)
    assert not np.array_equal(first["pixels"], other["pixels"])


def test_draw_outside_leaves_every_randomised_coordinate_outside_and_within_the_margin():
    rng = np.random.default_rng(0)
    low, high = np.array([0.0, 1.0, -2.0]), np.array([1.0, 1.0, 2.0])
    points = np.stack([draw_outside(rng, low, high, 0.5) for _ in range(200)])
    for d, (lo, hi) in enumerate([(0.0, 1.0), (-2.0, 2.0)]):
        column = points[:, [0, 2][d]]
        assert np.all((column < lo) | (column > hi))
        assert np.all((column >= lo - 0.5 * (hi - lo)) & (column <= hi + 0.5 * (hi - lo)))
        assert (column < lo).any() and (column > hi).any()  # both sides are drawn
    assert np.all(points[:, 1] == 1.0)  # not randomised in training: unchanged


def test_draw_widened_fills_the_widened_range_and_leaves_fixed_coordinates():
    rng = np.random.default_rng(0)
    low, high = np.array([0.0, 1.0, -2.0]), np.array([1.0, 1.0, 2.0])
    points = np.stack([draw_widened(rng, low, high, 0.25) for _ in range(2000)])
    for d, (lo, hi) in ((0, (0.0, 1.0)), (2, (-2.0, 2.0))):
        column, pad = points[:, d], 0.25 * (hi - lo)
        assert column.min() >= lo - pad and column.max() <= hi + pad
        assert column.min() < lo - 0.9 * pad and column.max() > hi + 0.9 * pad  # reaches both edges
        # uniform over a range 1.5 times as wide: a third of the draws fall outside [lo, hi]
        assert abs(np.mean((column < lo) | (column > hi)) - 1 / 3) < 0.04
    assert np.all(points[:, 1] == 1.0)


def test_position_widened_at_strength_zero_is_none_and_grows_outward():
    plain, vec_none, _ = start("none", seed=5)
    same, vec_zero, _ = start("position_widened", seed=5, strength=0.0)
    np.testing.assert_array_equal(vec_none, vec_zero)
    np.testing.assert_array_equal(plain["pixels"], same["pixels"])
    _, vec_wide, env = start("position_widened", seed=5, strength=0.5)
    space = env._env._random_reset_space
    centre, half = (space.high + space.low) / 2, (space.high - space.low) / 2
    varied = half > 0
    # the same uniform draw, stretched about the centre of the range by (1 + 2 s)
    np.testing.assert_allclose((vec_wide - centre)[varied], 2.0 * (vec_zero - centre)[varied], atol=1e-9)


def test_position_starts_outside_the_training_range():
    env = CRMetaworldEnv("reach-v3", perturbation="position", observation_height=16, observation_width=16)
    env.reset(seed=0)
    space = env._env._random_reset_space
    varied = space.high > space.low
    for seed in range(5):
        env.reset(seed=seed)
        start_vector = env._env._last_rand_vec
        assert np.all((start_vector < space.low) | (start_vector > space.high) | ~varied)
        # and the scene Meta-World built really starts there (the goal is the last 3 coordinates)
        np.testing.assert_allclose(env._env._target_pos, start_vector[3:], atol=1e-9)
    env.close()


def test_object_recolours_objects_only():
    plain, _, env = start("none", seed=0)
    recoloured, _, perturbed = start("object", seed=0)
    model, perturbed_model = env._env.model, perturbed._env.model
    objects = perturbed.object_geoms
    assert len(objects) > 0 and set(perturbed.object_roots) <= {"box", "buttonbox", "button", "wall"}
    assert not np.allclose(model.geom_rgba[objects], perturbed_model.geom_rgba[objects])
    others = np.setdiff1d(np.arange(model.ngeom), objects)
    np.testing.assert_array_equal(model.geom_rgba[others], perturbed_model.geom_rgba[others])
    assert np.abs(plain["pixels"].astype(int) - recoloured["pixels"].astype(int)).max() > 50


def test_semantic_sends_a_paraphrase_the_tokenizer_reads():
    env = CRMetaworldEnv(TASK, perturbation="semantic")
    assert env.task_description == PARAPHRASES[TASK] != "Press a button"
    tokenizer = load_tokenizer(PACKAGED_TOKENIZER)
    tokens = tokenizer(env.task_description)["input_ids"]
    assert tokenizer.decode(tokens, skip_special_tokens=True) == env.task_description


def test_task_plays_the_held_out_variant_with_its_own_instruction():
    env = CRMetaworldEnv("drawer-open-v3", perturbation="task")
    assert HELD_OUT_VARIANTS["drawer-open-v3"] == "drawer-close-v3"
    assert env.task == "drawer-close-v3" and env.trained_task == "drawer-open-v3"
    assert env.task_description == "Push and close a drawer"
    assert type(env.expert_policy).__name__ == "SawyerDrawerCloseV3Policy"


def test_recorder_keeps_successful_expert_episodes(tmp_path):
    from benchmarks.record_metaworld import record

    dataset, success = record(tmp_path / "ds", [TASK], episodes=1, image_size=32, max_steps=150)
    assert success == {TASK: 1.0} and dataset.num_episodes == 1
    frame = dataset[0]
    assert frame["observation.image"].shape == (3, 32, 32)
    assert frame["observation.state"].shape == (4,) and frame["action"].shape == (4,)
    assert frame["task"] == "Press a button"
    actions = np.stack([dataset[i]["action"].numpy() for i in range(dataset.num_frames)])
    assert np.abs(actions).max() <= 1.0
    # the first frame is what the env shows from the recorder's first seed (0)
    observation, _, _ = start("none", seed=0, size=32)
    np.testing.assert_allclose(
        frame["observation.image"].permute(1, 2, 0).numpy() * 255, observation["pixels"], atol=1
    )
    with pytest.raises(RuntimeError, match="succeeded only 0/3 times"):
        record(tmp_path / "fail", [TASK], episodes=1, image_size=16, max_steps=3)


def test_record_once_records_one_finished_dataset_for_processes_that_share_it(tmp_path, monkeypatch):
    import threading

    from lerobot.datasets import LeRobotDataset

    from benchmarks import record_metaworld

    calls = []
    real_record = record_metaworld.record

    def counted(root, *args, **kwargs):
        calls.append(root)
        return real_record(root, *args, **kwargs)

    monkeypatch.setattr(record_metaworld, "record", counted)
    root = tmp_path / "dataset"
    root.mkdir()
    (root / "unfinished").write_text("left by a recording that was killed")
    runs = [
        threading.Thread(
            target=record_metaworld.record_once, args=(root, [TASK], 1), kwargs={"image_size": 16}
        )
        for _ in range(2)
    ]
    for run in runs:
        run.start()
    for run in runs:
        run.join()
    assert calls == [tmp_path / "dataset.partial"]  # one recorded, the other waited and found it done
    assert not (root / "unfinished").exists() and (root / "meta" / "info.json").exists()
    assert not (tmp_path / "dataset.partial").exists()
    assert LeRobotDataset("local/metaworld_experts", root=root).num_episodes == 1
    with pytest.raises(RuntimeError, match="succeeded only 0/3 times"):
        record_metaworld.record_once(tmp_path / "failed", [TASK], 1, image_size=16, max_steps=3)
    assert not (tmp_path / "failed").exists()  # nothing that reads as a finished recording


def test_recorder_records_the_experts_under_a_graded_shift(tmp_path):
    from benchmarks.record_metaworld import record

    shift = {"perturbation": "position_widened", "strength": 1.0}
    dataset, _ = record(tmp_path / "ds", [TASK], episodes=1, image_size=32, seed=5, **shift)
    observation, _, _ = start("position_widened", seed=5, size=32, strength=1.0)  # as lerobot-eval draws it
    np.testing.assert_allclose(
        dataset[0]["observation.image"].permute(1, 2, 0).numpy() * 255, observation["pixels"], atol=1
    )
    unshifted, _, _ = start("none", seed=5, size=32)
    assert np.abs(observation["pixels"].astype(float) - unshifted["pixels"]).max() > 0


@pytest.mark.slow
def test_the_main_job_runs_end_to_end_on_a_small_setting(tmp_path):
    """examples/metaworld_main.py: record -> lerobot-train -> lerobot-eval (none, position) -> table
    -> reasoning rollouts (none, semantic) -> PCA plot, with 1 task, 1 episode and 2 steps."""
    import subprocess

    out = tmp_path / "main"
    command = [sys.executable, "-m", "examples.metaworld_main", f"--out={out}", f"--tasks={TASK}",
               "--episodes=1", "--steps=2", "--eval-episodes=2"]  # fmt: skip
    path = os.pathsep.join([str(EXAMPLES.parent), *filter(None, [os.environ.get("PYTHONPATH")])])
    result = subprocess.run(command, capture_output=True, text=True, cwd=tmp_path, timeout=900, check=False,
                            env={**os.environ, "PYTHONPATH": path})  # fmt: skip
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert f"| {TASK} |" in result.stdout and "| **mean** |" in result.stdout
    assert (out / "reasoning" / "z_pca.png").stat().st_size > 0
    for perturbation in ("none", "semantic"):
        lines = (out / "reasoning" / f"{perturbation}.jsonl").read_text().splitlines()
        assert len(lines) == 10  # 80 steps, 8 served per horizon, one batch of 5 rollouts
        assert np.array(json.loads(lines[0])["codes"]).shape == (5, 2, 128)
    info = json.loads((out / "eval" / "position" / "eval_info.json").read_text())
    assert info["per_group"][TASK]["n_episodes"] == 2
