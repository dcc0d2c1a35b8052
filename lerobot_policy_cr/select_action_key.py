"""Write a copy of a LeRobotDataset whose `action` is another action key (`action.relative`, ...).

lerobot-train gives the policy its action horizon (H frames of `delta_timestamps`) only for the
feature named `action`, so a dataset that carries `action.absolute` and `action.relative` is
trained on the chosen one by renaming it. This copies the dataset with LeRobot's own
`dataset_tools` (parquet rewritten, videos copied, not re-encoded): every other `action*` key is
dropped, the chosen key becomes `action` with its names and statistics, the rest is unchanged.

    python -m lerobot_policy_cr.select_action_key <repo_id> --root <dataset> --key action.relative \\
        --output <new dataset dir>
    lerobot-train --policy.type=cr --dataset.repo_id=<repo_id> --dataset.root=<new dataset dir> ...
"""

import argparse
import shutil
from copy import deepcopy
from pathlib import Path

import numpy as np
from lerobot.datasets import LeRobotDataset
from lerobot.datasets.dataset_tools import modify_features, remove_feature
from lerobot.datasets.io_utils import write_stats
from lerobot.utils.constants import ACTION


def select_action_key(dataset: LeRobotDataset, key: str, output_dir: str | Path) -> LeRobotDataset:
    """A copy of `dataset` at `output_dir` whose `action` holds `key`'s values, names and stats."""
    features = dataset.meta.features
    action_keys = [k for k in features if k == ACTION or k.startswith(f"{ACTION}.")]
    if key not in features:
        raise ValueError(
            f"--key {key!r} is not a feature of {dataset.repo_id}; its action keys: {action_keys}"
        )
    if key == ACTION:
        raise ValueError(
            f"--key {ACTION!r} is already what lerobot-train reads: train on the dataset as it is"
        )
    if features[key]["dtype"] not in ("float32", "float64"):
        raise ValueError(
            f"--key {key!r} has dtype {features[key]['dtype']}: an action must be a float vector"
        )
    values = np.stack(dataset.hf_dataset.with_format("numpy")[key]).astype(np.float32)
    info = {k: deepcopy(v) for k, v in features[key].items() if k in ("dtype", "shape", "names")}
    output_dir = Path(output_dir)
    source = dataset
    if ACTION in features:  # `action` must be gone before a new one can be added
        source = remove_feature(dataset, ACTION, output_dir=output_dir.with_name(output_dir.name + ".tmp"))
    others = [k for k in action_keys if k != ACTION]
    selected = modify_features(
        source, add_features={ACTION: (values, info)}, remove_features=others, output_dir=output_dir
    )
    stats = deepcopy(selected.meta.stats or {})
    stats[ACTION] = deepcopy(dataset.meta.stats[key])
    write_stats(stats, output_dir)
    if source is not dataset:
        shutil.rmtree(source.root)
    return LeRobotDataset(dataset.repo_id, root=output_dir)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("repo_id")
    parser.add_argument("--root", default=None, help="local dataset directory (default: the HF cache)")
    parser.add_argument("--key", required=True, help="the action key to train on, e.g. action.relative")
    parser.add_argument("--output", required=True, help="directory of the new dataset")
    args = parser.parse_args(argv)
    selected = select_action_key(LeRobotDataset(args.repo_id, root=args.root), args.key, args.output)
    print(f"{selected.root}: `action` = {args.key} {tuple(selected.meta.features[ACTION]['shape'])}")


if __name__ == "__main__":
    main()
