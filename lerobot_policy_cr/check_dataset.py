"""Print how CR will read a LeRobotDataset, before a long training run.

    python -m lerobot_policy_cr.check_dataset <repo_id> [--root <dir>] [--action-stride 3] [--repair-quantiles]

Cameras and their resize, state and action dims with their padding to max_*_dim, keys CR does
not use, constant action dims, whether the QUANTILES statistics are there, the horizon in
seconds for the action stride, and the tasks. It reads only the dataset's meta/ files;
--repair-quantiles writes min/max into the q01/q99 of dims whose quantiles are degenerate
(`repair_degenerate_quantiles`) in meta/stats.json, so that every pipeline that reads the
dataset's stats (π0.5's processors of a `lerobot/pi05_base` warm start included) gets them.
"""

import argparse
import math
import os
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from lerobot.datasets import LeRobotDatasetMetadata
from lerobot.datasets.io_utils import write_stats
from lerobot.utils.constants import ACTION, HF_LEROBOT_HOME, OBS_STATE

from .check_checkpoint import first_line
from .checkpoints import irregular
from .configuration_cr import CRConfig
from .processor_cr import repair_degenerate_quantiles, statistics_refusals

MAX_META_JSON_BYTES = 64 << 20  # info.json and stats.json: a few KB, a few MB for many features
# LeRobot's reader decodes meta/'s parquet files into the datasets cache (disk, then memory maps):
# a file may decode to this many times its size, or to the floor, whichever is more.
META_PARQUET_EXPANSION, META_PARQUET_FLOOR = 16, 256 << 20
ARROW_CHUNK_BYTES = 4 << 10  # what LeRobot's reader holds a column chunk (row group x column) in, measured
EPISODE_COLUMNS = ("episode_index", "length", "dataset_from_index", "dataset_to_index")
QUANTILE_FIX = (
    "python -m lerobot.scripts.augment_dataset_quantile_stats --repo-id={repo_id} --root=<dataset root>"
)


def _names(feature: dict) -> list[str]:
    names = feature.get("names") or []
    return [n for group in names.values() for n in group] if isinstance(names, dict) else list(names)


def meta_refusals(meta: LeRobotDatasetMetadata) -> list[str]:
    """One line per malformed field of the dataset's meta/ files that CR reads: the features (each a
    dict with a dtype and a shape of positive ints, names a list or a dict of lists), fps, the
    episode, frame and task counts (those meta/ holds), the
    statistics (finite, low <= high, a state's and an action's of the feature's length); a state
    and an action feature, each camera of shape [height, width, channels]."""
    refusals = []
    features = meta.features
    if not isinstance(features, dict):
        return ["meta/info.json: 'features' is not a dict"]
    for key, feature in features.items():
        shape = feature.get("shape") if isinstance(feature, dict) else None
        names = feature.get("names") if isinstance(feature, dict) else None
        if not isinstance(feature, dict) or not isinstance(feature.get("dtype"), str):
            refusals.append(f"meta/info.json: feature {str(key)[:80]!r} has no 'dtype' string")
        elif not (isinstance(shape, list | tuple) and shape and all(type(n) is int and n > 0 for n in shape)):
            refusals.append(f"meta/info.json: feature {key!r} 'shape' is not a list of positive ints")
        elif not (names is None or is_names(names) or isinstance(names, dict) and all(is_names(g) for g in names.values())):  # fmt: skip
            refusals.append(f"meta/info.json: feature {key!r} 'names' is not a list or a dict of lists of strings")
        elif feature["dtype"] in ("image", "video") and len(shape) != 3:
            refusals.append(f"meta/info.json: camera {key!r} 'shape' is not [height, width, channels]")
    for key in (OBS_STATE, ACTION):
        if key not in features:
            refusals.append(f"meta/info.json: no {key!r} feature: CR needs one")
    if not (isinstance(meta.fps, int | float) and not isinstance(meta.fps, bool) and 0 < meta.fps < math.inf):
        refusals.append("meta/info.json: 'fps' is not a positive finite number")
    refusals += episode_refusals(meta)
    stats = meta.stats or {}
    if not isinstance(stats, dict):
        return refusals + ["meta/stats.json: not a dict of statistics"]
    refusals += statistics_refusals(stats, "meta/stats.json")
    for key in (OBS_STATE, ACTION):
        shape = features[key].get("shape") if isinstance(features.get(key), dict) else None
        shape = shape if isinstance(shape, list | tuple) and shape and type(shape[0]) is int else None
        for name, values in (stats.get(key) if isinstance(stats.get(key), dict) else {}).items():
            if name != "count" and shape and np.shape(values) != (shape[0],):
                refusals.append(f"meta/stats.json: '{key}' {name} has shape {np.shape(values)}; the feature has {shape[0]} dims: one value a dim")  # fmt: skip
    return refusals


def episode_refusals(meta: LeRobotDatasetMetadata) -> list[str]:
    """meta/episodes is what LeRobot writes: episode i (`episode_index` i) holds the frames
    [`dataset_from_index`, `dataset_to_index`) of the data, `length` of them, one episode after the
    other from frame 0; info.json's totals are what meta/ holds (LeRobot's sampler and reader size
    their indices by them)."""
    episodes = meta.episodes
    rows = len(episodes) if episodes is not None else 0
    columns = {}
    for name in EPISODE_COLUMNS:
        values = list(episodes[name]) if episodes is not None and name in episodes.column_names else None
        if rows and not (values is not None and all(type(v) is int for v in values)):
            return [f"meta/episodes: '{name}' is not a column of ints: LeRobot writes one"]
        columns[name] = values or []
    starts, ends, lengths = columns["dataset_from_index"], columns["dataset_to_index"], columns["length"]
    if columns["episode_index"] != list(range(rows)):
        return ["meta/episodes: 'episode_index' is not 0, 1, 2, ... (one row an episode)"]
    for i in range(rows):
        if starts[i] != (ends[i - 1] if i else 0) or ends[i] - starts[i] != lengths[i] or lengths[i] < 1:
            return [f"meta/episodes: episode {i} is not frames [{ends[i - 1] if i else 0}, +length) of the data: its 'dataset_from_index', 'dataset_to_index' and 'length' disagree"]  # fmt: skip
    refusals = []
    held = {"total_episodes": rows, "total_frames": ends[-1] if rows else 0, "total_tasks": len(meta.tasks) if meta.tasks is not None else 0}  # fmt: skip
    for field, count in held.items():
        if getattr(meta, field) != count:
            refusals.append(f"meta/info.json: '{field}' is {str(getattr(meta, field))[:40]}, but meta/ holds {count}: LeRobot's reader sizes its indices by it")  # fmt: skip
    return refusals


def is_names(value) -> bool:
    return isinstance(value, list) and all(isinstance(name, str) for name in value)


def meta_file_refusals(root: Path) -> list[str]:
    """meta/'s files must be regular files, checked without following a link (a FIFO blocks the
    reader, a device never ends, a link reads from outside the dataset), its JSON files at most
    `MAX_META_JSON_BYTES`."""
    meta = root / "meta"
    if not os.path.lexists(meta):
        return []  # LeRobot's reader names what is missing
    if meta.is_symlink() or not meta.is_dir():
        return [f"meta is {irregular(meta) or 'not a directory'}: a dataset's meta/ is a directory inside it"]
    refusals = []
    for path in sorted(meta.rglob("*")):
        name = path.relative_to(root).as_posix()[:120]
        if path.is_dir() and not path.is_symlink():
            continue
        if kind := irregular(path):
            refusals.append(f"{name} is {kind}: a dataset's meta/ files are regular files inside it")
        elif path.suffix in (".json", ".jsonl") and path.stat().st_size > MAX_META_JSON_BYTES:
            refusals.append(f"{name}: over {MAX_META_JSON_BYTES} bytes: LeRobot's meta/ JSON files are a few KB")
        elif path.suffix == ".parquet":
            limit = max(META_PARQUET_FLOOR, META_PARQUET_EXPANSION * path.stat().st_size)
            try:
                decoded = parquet_decoded_bytes(path, limit)
            except (OSError, pa.ArrowException) as error:
                refusals.append(f"{name}: not a parquet file ({type(error).__name__}: {first_line(error)})")
                continue
            if decoded > limit:
                refusals.append(
                    f"{name}: decodes to over {limit} bytes ({META_PARQUET_EXPANSION}x its size, at least "
                    f"{META_PARQUET_FLOOR}): LeRobot's reader would hold it so, and write it into the datasets cache"
                )
    return refusals


def parquet_decoded_bytes(path: Path, limit: int) -> int:
    """The bytes a parquet file decodes to (as the datasets cache stores it, and its reader holds
    it), counted up to past `limit`: from the file's metadata, each column chunk's
    `ARROW_CHUNK_BYTES`, each value's width, 8 bytes of offsets a string and a list level a value,
    a string column's pages decompressed; then the strings' and binaries' own bytes, read a column
    chunk at a time as dictionaries (one shared value may stand for every row)."""
    metadata = pq.read_metadata(path)
    schema = [metadata.schema.column(i) for i in range(metadata.num_columns)]
    total = 0
    for group in range(metadata.num_row_groups):
        for index, descriptor in enumerate(schema):
            values = metadata.row_group(group).column(index).num_values
            width = {"BOOLEAN": 1, "INT32": 4, "FLOAT": 4, "INT64": 8, "DOUBLE": 8, "INT96": 12, "BYTE_ARRAY": 8}
            width = descriptor.length if descriptor.physical_type == "FIXED_LEN_BYTE_ARRAY" else width[descriptor.physical_type]  # fmt: skip
            total += ARROW_CHUNK_BYTES + values * (width + 8 * descriptor.max_repetition_level)
            if descriptor.physical_type == "BYTE_ARRAY":  # what reading it holds: its pages, decompressed
                total += metadata.row_group(group).column(index).total_uncompressed_size
        if total > limit:
            return total
    if variable := sorted({c.path for c in schema if c.physical_type == "BYTE_ARRAY"}):
        reader = pq.ParquetFile(path, read_dictionary=variable)
        for group in range(metadata.num_row_groups):  # its values and offsets are counted: within the limit
            for name in sorted({p.split(".")[0] for p in variable}):
                total += sum(byte_length(chunk) for chunk in reader.read_row_group(group, columns=[name]).column(0).chunks)  # fmt: skip
                if total > limit:
                    return total
    return total


def byte_length(array: pa.Array) -> int:
    """The bytes of an array's string and binary values, a dictionary's expanded (lists and
    structs read through)."""
    if pa.types.is_dictionary(array.type):  # each row's value's length, never the values themselves
        return int(pc.sum(pc.binary_length(array.dictionary).take(array.indices)).as_py() or 0)
    if pa.types.is_list(array.type) or pa.types.is_large_list(array.type) or pa.types.is_fixed_size_list(array.type):
        return byte_length(array.flatten())
    if pa.types.is_struct(array.type):
        return sum(byte_length(array.field(i)) for i in range(array.type.num_fields))
    if pa.types.is_string(array.type) or pa.types.is_binary(array.type) or pa.types.is_large_string(array.type) or pa.types.is_large_binary(array.type):  # fmt: skip
        return int(pc.sum(pc.binary_length(array)).as_py() or 0)
    return 0


def describe(meta: LeRobotDatasetMetadata, config: CRConfig) -> list[str]:
    """The report, one line per fact; lines starting with "!" need the user's attention."""
    features, stats = meta.features, meta.stats or {}
    lines = [
        f"dataset {meta.repo_id}: {meta.fps} fps, {meta.total_episodes} episodes, {meta.total_frames} frames"
    ]
    cameras = [k for k, f in features.items() if f["dtype"] in ("image", "video")]
    side = config.image_resolution[0]
    lines.append(
        f"cameras ({len(cameras)}, + {config.empty_cameras} empty): each resized with padding to {side}x{side}"
    )
    lines += [
        f"  {k}: {features[k]['shape'][0]}x{features[k]['shape'][1]} {features[k]['dtype']}" for k in cameras
    ]
    for key, limit, name in (
        (OBS_STATE, config.max_state_dim, "max_state_dim"),
        (ACTION, config.max_action_dim, "max_action_dim"),
    ):
        if key not in features:
            lines.append(f"! no '{key}' feature: CR needs one")
            continue
        dim = features[key]["shape"][0]
        fits = (
            f"padded to {limit} ({name})"
            if dim <= limit
            else f"! exceeds {name}={limit}: pass --policy.{name}={dim}"
        )
        lines.append(f"{key}: {dim} dims, {fits}; names: {', '.join(_names(features[key])) or 'none'}")
    unused = [
        k for k, f in features.items()
        if k.startswith(("observation.", "action")) and k not in (OBS_STATE, ACTION) and f["dtype"] not in ("image", "video")
    ]  # fmt: skip
    if unused:
        lines.append(
            f"! not used by CR (only '{OBS_STATE}' enters the prompt, only '{ACTION}' is predicted): {', '.join(unused)}"
        )
    other_actions = [k for k in unused if k.startswith(f"{ACTION}.")]
    if other_actions:
        lines.append(
            f"  to train on {other_actions[0]} instead: python -m lerobot_policy_cr.select_action_key "
            f"{meta.repo_id} --key {other_actions[0]} --output <new dir>, then --dataset.root=<new dir>"
        )
    action_stats = stats.get(ACTION, {})
    if "min" in action_stats and "max" in action_stats:
        constant = [
            i
            for i, (lo, hi) in enumerate(zip(action_stats["min"], action_stats["max"], strict=True))
            if lo == hi
        ]
        if constant:
            lines.append(f"action dims constant in the data (returned exactly): {constant}")
    for key in (OBS_STATE, ACTION):
        missing = [q for q in ("q01", "q99") if q not in stats.get(key, {})]
        if missing:
            lines.append(
                f"! '{key}' lacks {'/'.join(missing)} for QUANTILES normalisation: {QUANTILE_FIX.format(repo_id=meta.repo_id)}"
            )
        else:
            lines.append(f"'{key}' has q01/q99 for QUANTILES normalisation")
            values = stats[key]
            degenerate = [
                i for i, (q01, q99, lo, hi) in enumerate(zip(values["q01"], values["q99"], values["min"], values["max"], strict=True))
                if q99 - q01 <= 1e-6 < hi - lo
            ] if {"min", "max"} <= values.keys() else []  # fmt: skip
            if degenerate:
                lines.append(f"  dims {degenerate} have q01 == q99 but vary: CR normalises them with min/max")
    span = config.chunk_size * config.action_stride / meta.fps
    lines.append(
        f"horizon: H={config.chunk_size} actions, stride {config.action_stride} frame(s): {span:.2f} s of data; "
        f"policy rate {meta.fps / config.action_stride:g} Hz"
    )
    lines.append(f"tasks ({len(meta.tasks)}): " + "; ".join(str(t) for t in list(meta.tasks.index)[:8]))
    return lines


def main(argv: list[str] | None = None) -> int:
    """Print the report; exit status 1, with one line per malformed field, when meta/ is not
    what LeRobot writes or its statistics are not finite."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("repo_id")
    parser.add_argument("--root", default=None, help="local dataset directory (else the Hub cache)")
    parser.add_argument("--action-stride", type=int, default=1)
    parser.add_argument("--chunk-size", type=int, default=16)
    parser.add_argument("--max-state-dim", type=int, default=32)
    parser.add_argument("--max-action-dim", type=int, default=32)
    parser.add_argument("--empty-cameras", type=int, default=0)
    parser.add_argument(
        "--repair-quantiles", action="store_true", help="fix degenerate q01/q99 in meta/stats.json"
    )
    args = parser.parse_args(argv)
    config = CRConfig(
        action_stride=args.action_stride,
        chunk_size=args.chunk_size,
        n_action_steps=args.chunk_size,
        max_state_dim=args.max_state_dim,
        max_action_dim=args.max_action_dim,
        empty_cameras=args.empty_cameras,
        device="cpu",
    )
    sys.stdout.reconfigure(errors="backslashreplace")  # a dataset's names may hold any code point
    sys.stderr.reconfigure(errors="backslashreplace")
    root = Path(args.root) if args.root else HF_LEROBOT_HOME / args.repo_id
    if root.is_dir() and (refusals := meta_file_refusals(root)):
        print("\n".join(f"! {line}" for line in refusals), file=sys.stderr)
        return 1
    try:
        meta = LeRobotDatasetMetadata(args.repo_id, root=args.root)
    except Exception as error:  # LeRobot's reader: a missing or malformed meta/ file
        message = (str(error).strip().splitlines() or [""])[0][:200]
        print(f"! {args.repo_id}: its meta/ files cannot be read ({type(error).__name__}: {message})", file=sys.stderr)  # fmt: skip
        return 1
    if refusals := meta_refusals(meta):
        print("\n".join(f"! {line}" for line in refusals), file=sys.stderr)
        return 1
    if args.repair_quantiles:
        write_stats(repair_degenerate_quantiles(meta.stats), meta.root)
        meta = LeRobotDatasetMetadata(args.repo_id, root=args.root)
        print(f"repaired degenerate q01/q99 in {meta.root / 'meta' / 'stats.json'}")
    print("\n".join(describe(meta, config)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
