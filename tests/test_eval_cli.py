"""A CR checkpoint from stock lerobot-train, evaluated by stock lerobot-eval on the real gym envs."""

import json

import pytest

from tiny import eval_one_episode, run_cli, tiny_train_flags

pytestmark = pytest.mark.slow


@pytest.mark.parametrize(
    "env, env_flags, dataset_args, extra_train",
    [
        ("pusht", ["--env.observation_height=96", "--env.observation_width=96", "--env.episode_length=20"],
         dict(episodes=2, steps=10), ["--policy.default_task=push the T-shaped block onto the target", "--policy.n_action_steps=8"]),
        ("aloha", ["--env.episode_length=3"], dict(episodes=1, steps=4), []),
    ],
)  # fmt: skip
def test_lerobot_eval_runs_a_cr_checkpoint(env, env_flags, dataset_args, extra_train, tmp_path):
    from examples.make_env_dataset import make_dataset

    dataset = make_dataset(env, tmp_path / "dataset", **dataset_args)
    run_cli(
        "lerobot-train",
        *tiny_train_flags(dataset.repo_id, dataset.root, tmp_path / "train", steps=2),
        *extra_train,
        cwd=tmp_path,
    )
    checkpoint = tmp_path / "train" / "checkpoints" / "last" / "pretrained_model"
    codes = tmp_path / "eval" / "latent_codes.jsonl"
    info = eval_one_episode(
        checkpoint,
        [f"--env.type={env}", *env_flags],
        tmp_path / "eval",
        tmp_path,
        f"--policy.latent_codes_file={codes}",
    )
    assert info["overall"]["n_episodes"] == 1
    assert list((tmp_path / "eval" / "videos").rglob("*.mp4"))
    records = [json.loads(line) for line in codes.read_text().splitlines()]
    if env == "pusht":  # 20 steps served 8 at a time: thoughts once per horizon
        assert [r["call"] for r in records] == [0, 1, 2]
    # (B, active slots, d_z): after 2 of the curriculum's (0, 2000) steps one slot is active
    assert (
        len(records[0]["codes"]) == 1
        and len(records[0]["codes"][0]) == 1
        and len(records[0]["codes"][0][0]) == 128
    )
