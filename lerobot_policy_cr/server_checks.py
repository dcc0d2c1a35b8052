"""What a robot client's messages may say, checked against the served checkpoint before LeRobot's
handlers read them (policy_server.py), and the one check on what the server sends back.

Each refusal is a `Refused` with its gRPC status. Its message names the field, its type and its
size, never the client's value: a field is named by its key only when the key is short and
printable (`field`).
"""

import math
from numbers import Real

import grpc
import numpy as np
import torch
from lerobot.async_inference.helpers import RemotePolicyConfig, TimedAction, TimedObservation
from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType

from .safe_pickle import describe

IMAGE_PREFIX = "observation.images."
MAX_TIMESTAMP = 2.0**32  # Unix seconds (the year 2106)
MAX_TIMESTEP = 2**31  # over two years of steps at 30 fps
INVALID, DENIED = grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.PERMISSION_DENIED


class Refused(Exception):
    def __init__(self, code: grpc.StatusCode, message: str):
        self.code, self.message = code, message
        super().__init__(message)


class NonFiniteActions(RuntimeError):
    """The policy computed a chunk with a NaN or infinite action: it is not sent."""


def field(key) -> str:
    """A client's key as a refusal names it: quoted when short and printable, else by its size."""
    if isinstance(key, str) and len(key) <= 64 and key.isprintable():
        return repr(key)
    return f"a key that is {describe(key)}"


def camera_shape(served: PreTrainedConfig, key: str) -> tuple[int, int, int]:
    """(height, width, channels), as a robot's camera reads it, of the served policy's (C, H, W)."""
    channels, height, width = served.image_features[key].shape
    return height, width, channels


def check_instructions(specs: RemotePolicyConfig, config, served: PreTrainedConfig) -> None:
    """Refuse a client's `RemotePolicyConfig` unless it asks for what this server serves
    (`config`: the server's CRPolicyServerConfig) with the checkpoint's own features."""
    if specs.policy_type != "cr":
        raise Refused(
            DENIED, f"policy_type is {describe(specs.policy_type)}, not 'cr': this server serves only 'cr'"
        )
    if specs.pretrained_name_or_path != config.policy_path:
        raise Refused(
            DENIED,
            f"pretrained_name_or_path ({describe(specs.pretrained_name_or_path)}) is not served here: "
            f"start the client with --pretrained_name_or_path={config.policy_path}",
        )
    if specs.device != config.device:
        raise Refused(
            DENIED,
            f"device ({describe(specs.device)}) is not this server's {config.device!r}; "
            f"pass --policy_device={config.device}",
        )
    chunk = specs.actions_per_chunk
    if type(chunk) is not int or not 1 <= chunk <= served.chunk_size:
        raise Refused(
            INVALID, f"actions_per_chunk ({describe(chunk)}) must be an int from 1 to the policy's chunk_size {served.chunk_size}"
        )  # fmt: skip
    renames = specs.rename_map
    if not isinstance(renames, dict) or not all(
        isinstance(k, str) and isinstance(v, str) for k, v in renames.items()
    ):
        raise Refused(INVALID, "rename_map must map str to str")
    features = specs.lerobot_features
    if not isinstance(features, dict) or not all(
        isinstance(key, str) and well_formed_feature(feature) for key, feature in features.items()
    ):
        raise Refused(
            INVALID, "lerobot_features must be hw_to_dataset_features' dict {key: {dtype, shape, names}}"
        )
    sent = {renames.get(key, key): feature for key, feature in features.items()}
    for key, wanted in served.input_features.items():
        if key not in sent:
            raise Refused(INVALID, f"lerobot_features lacks {key!r}, an input of the served policy")
        shape = tuple(sent[key]["shape"])
        if wanted.type is FeatureType.STATE and (
            shape != tuple(wanted.shape) or len(sent[key]["names"] or ()) != shape[0]
        ):
            raise Refused(INVALID, f"{key} declares shape {shape} and {len(sent[key]['names'] or ())} names; the served policy reads {tuple(wanted.shape)}")  # fmt: skip
        if wanted.type is FeatureType.VISUAL and shape != camera_shape(served, key):
            raise Refused(
                INVALID,
                f"{key} is declared {shape} (height, width, channels); the served policy was trained on "
                f"{camera_shape(served, key)}: set the camera to that resolution",
            )
    cameras = sorted(served.image_features)
    for key, feature in features.items():
        if feature["dtype"] in ("image", "video") and renames.get(key, key) not in cameras:
            raise Refused(INVALID, f"lerobot_features has the camera {field(key)}, which the served policy does not read ({cameras})")  # fmt: skip


def well_formed_feature(feature) -> bool:
    if not isinstance(feature, dict) or not isinstance(feature.get("dtype"), str):
        return False
    shape, names = feature.get("shape"), feature.get("names")
    return (
        isinstance(shape, tuple | list)
        and all(type(n) is int and n > 0 for n in shape)
        and (names is None or isinstance(names, list) and all(isinstance(n, str) for n in names))
    )


def is_number(value) -> bool:
    return isinstance(value, Real | np.integer | np.floating) and not isinstance(value, bool | np.bool_)


def check_observation(observation: TimedObservation, features: dict[str, dict] | None, config) -> None:
    """Refuse a `TimedObservation` unless it holds exactly what the client's instructions declared
    (`features`, checked against the checkpoint), every value in range (`config`: the server's
    limits): finite numbers, cameras of the declared shape as uint8 or floats in [0, 1]."""
    if features is None:
        raise Refused(grpc.StatusCode.FAILED_PRECONDITION, "send policy instructions before observations")
    stamp, step = observation.timestamp, observation.timestep
    if not (is_number(stamp) and math.isfinite(stamp) and 0 <= stamp < MAX_TIMESTAMP):
        raise Refused(INVALID, f"timestamp ({describe(stamp)}) must be Unix seconds from 0 to 2^32")
    if type(step) is not int or not 0 <= step < MAX_TIMESTEP or type(observation.must_go) is not bool:
        raise Refused(INVALID, f"timestep ({describe(step)}) must be an int from 0 to 2^31, must_go a bool")
    values = observation.observation
    if not isinstance(values, dict) or not all(isinstance(key, str) for key in values):
        raise Refused(INVALID, "observation must be a dict with str keys")
    task = values.get("task", "")
    if not isinstance(task, str) or len(task) > config.max_task_chars:
        raise Refused(INVALID, f"observation['task'] is {describe(task)}: a str of at most --max_task_chars={config.max_task_chars}")  # fmt: skip
    cameras = {
        key.removeprefix(IMAGE_PREFIX): f for key, f in features.items() if f["dtype"] in ("image", "video")
    }
    joints = [name for f in features.values() if f["dtype"] == "float32" and len(f["shape"]) == 1 for name in f["names"] or ()]  # fmt: skip
    declared = set(cameras) | set(joints)
    if declared - values.keys() or values.keys() - declared - {"task"}:
        missing, extra = len(declared - values.keys()), len(values.keys() - declared - {"task"})
        raise Refused(
            INVALID, f"observation lacks {missing} and adds {extra} of the keys its instructions declared"
        )
    for camera, feature in cameras.items():
        image = values[camera]
        if not isinstance(image, np.ndarray) or image.shape != tuple(feature["shape"]):
            raise Refused(
                INVALID, f"observation[{field(camera)}] must be an array of shape {tuple(feature['shape'])}"
            )
        if image.dtype != np.uint8 and not (
            image.dtype.kind == "f" and bool(np.isfinite(image).all()) and image.min() >= 0 and image.max() <= 1
        ):  # fmt: skip
            raise Refused(
                INVALID, f"observation[{field(camera)}] must be uint8, or floats all finite in [0, 1]"
            )
    for name in joints:
        value = values[name]
        if not (is_number(value) and math.isfinite(value) and abs(value) <= config.max_abs_state):
            raise Refused(INVALID, f"observation[{field(name)}] ({describe(value)}) must be a finite number within ±{config.max_abs_state:g} (--max_abs_state)")  # fmt: skip


def check_chunk(chunk: list[TimedAction], timestep: int) -> None:
    """A chunk is sent only if every action in it is finite."""
    bad = sum(not bool(torch.isfinite(action.get_action()).all()) for action in chunk)
    if bad:
        raise NonFiniteActions(
            f"the chunk for observation #{timestep} has {bad} of {len(chunk)} actions not finite: not sent"
        )
