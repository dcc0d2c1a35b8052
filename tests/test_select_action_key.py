"""Training on `action.relative` / `action.absolute`: a dataset copy whose `action` is the chosen key."""


import numpy as np
import pytest
import torch
from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.datasets.factory import resolve_delta_timestamps

from lerobot_policy_cr import CRConfig
from lerobot_policy_cr.check_dataset import main as check_dataset
from lerobot_policy_cr.select_action_key import select_action_key



@pytest.fixture(scope="module")
def hsr(tmp_path_factory):
    from examples.robot_datasets import make_hsr

    return make_hsr(
        tmp_path_factory.mktemp("hsr") / "src",
        episodes=2,
        steps=12,
        image_size=(32, 32),
        with_extra_keys=True,
    )


@pytest.mark.parametrize("key", ["action.relative", "action.absolute"])
def test_the_chosen_key_becomes_the_trained_action(hsr, key, tmp_path):
    selected = select_action_key(hsr, key, tmp_path / "selected")
    features = selected.meta.features
    assert [k for k in features if k.startswith("action")] == ["action"]
    assert features["action"]["names"] == hsr.meta.features[key]["names"]
    assert {k for k in features if not k.startswith("action")} == {
        k for k in hsr.meta.features if not k.startswith("action")
    }
    for stat in ("min", "max", "mean", "std", "q01", "q99"):
        np.testing.assert_array_equal(selected.meta.stats["action"][stat], hsr.meta.stats[key][stat])
    # what lerobot-train loads: the CR horizon of `action` is the source key's next H frames
    config = CRConfig(chunk_size=4, n_action_steps=4, action_chunk_len=2)
    horizon = LeRobotDataset(
        hsr.repo_id, root=selected.root,
        delta_timestamps=resolve_delta_timestamps(config, LeRobotDatasetMetadata(hsr.repo_id, root=selected.root)),
    )[3]  # fmt: skip
    source = torch.stack([hsr[i][key] for i in range(3, 7)])
    torch.testing.assert_close(horizon["action"], source)
    assert not (tmp_path / "selected.tmp").exists()


def test_check_dataset_reads_the_copy_and_bad_keys_say_what_exists(hsr, tmp_path, capsys):
    check_dataset([hsr.repo_id, "--root", str(hsr.root)])
    assert (
        "python -m lerobot_policy_cr.select_action_key local/hsr_synthetic --key action.absolute"
        in capsys.readouterr().out
    )
    selected = select_action_key(hsr, "action.relative", tmp_path / "selected")
    check_dataset([hsr.repo_id, "--root", str(selected.root)])
    assert "action.relative" not in capsys.readouterr().out
    with pytest.raises(
        ValueError,
        match=r"'action.delta' is not a feature .* \['action', 'action.absolute', 'action.relative'\]",
    ):
        select_action_key(hsr, "action.delta", tmp_path / "x")
    with pytest.raises(ValueError, match="already what lerobot-train reads"):
        select_action_key(hsr, "action", tmp_path / "y")
