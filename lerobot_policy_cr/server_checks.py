"""What a robot client's messages may say, checked against the served checkpoint before LeRobot's
handlers read them (policy_server.py); what the server sends back is bounded by the policy itself
(`action_bound.py`).

One view of the features: LeRobot's handler reads an observation through the client's
`lerobot_features` as they are (`build_dataset_frame`: `observation.state` by its joint names, each
camera by its name) and the policy reads what the preprocessor's rename step makes of that with the
client's `rename_map`. So the instructions must declare exactly the checkpoint's input features and
rename nothing; what is checked is then what both read. Every number is checked as the policy will
read it: the state as the float32 array LeRobot builds (`state_of`), not as the value sent (numpy
wraps `abs` of an integer at its type's minimum).

Each refusal is a `RefusedCall` with its gRPC status (the decoder's are `safe_pickle.Refused`). Its
message names the field, its type and its size, never the client's value: a field is named by its
key only when the key is short and printable (`field`).
"""

import math
from numbers import Real

import grpc
import numpy as np
from lerobot.async_inference.helpers import RemotePolicyConfig, TimedObservation
from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType
from lerobot.utils.constants import OBS_STATE
from lerobot.utils.feature_utils import build_dataset_frame

from .safe_pickle import describe

IMAGE_PREFIX = "observation.images."
MAX_TIMESTAMP = 2.0**32  # Unix seconds (the year 2106)
MAX_TIMESTEP = 2**31  # over two years of steps at 30 fps
INVALID, DENIED = grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.PERMISSION_DENIED


class RefusedCall(Exception):
    """A client's message the server does not serve, with the gRPC status it answers."""

    def __init__(self, code: grpc.StatusCode, message: str):
        self.code, self.message = code, message
        super().__init__(message)


class UnsafeChunk(RuntimeError):
    """A chunk the server does not send: of a session that ended, or one the policy's action bound
    refused (`action_bound.ActionOutOfBound`)."""


def field(key) -> str:
    """A client's key as a refusal names it: quoted when short and printable, else by its size."""
    if isinstance(key, str) and len(key) <= 64 and key.isprintable():
        return repr(key)
    return f"a key that is {describe(key)}"


def camera_shape(served: PreTrainedConfig, key: str) -> tuple[int, int, int]:
    """(height, width, channels), as a robot's camera reads it, of the served policy's (C, H, W)."""
    channels, height, width = served.image_features[key].shape
    return height, width, channels


# ------------------------------------------------------------------------------ instructions
def check_instructions(specs: RemotePolicyConfig, config, served: PreTrainedConfig) -> None:
    """Refuse a client's `RemotePolicyConfig` unless it asks for what this server serves
    (`config`: the server's CRPolicyServerConfig) with exactly the checkpoint's own features."""
    if specs.policy_type != "cr":
        raise RefusedCall(
            DENIED, f"policy_type is {describe(specs.policy_type)}, not 'cr': this server serves only 'cr'"
        )
    if specs.pretrained_name_or_path != config.policy_path:
        raise RefusedCall(
            DENIED,
            f"pretrained_name_or_path ({describe(specs.pretrained_name_or_path)}) is not served here: "
            f"start the client with --pretrained_name_or_path={config.policy_path}",
        )
    if specs.device != config.device:
        raise RefusedCall(
            DENIED,
            f"device ({describe(specs.device)}) is not this server's {config.device!r}; "
            f"pass --policy_device={config.device}",
        )
    chunk = specs.actions_per_chunk
    if type(chunk) is not int or not 1 <= chunk <= served.chunk_size:
        raise RefusedCall(
            INVALID, f"actions_per_chunk ({describe(chunk)}) must be an int from 1 to the policy's chunk_size {served.chunk_size}"
        )  # fmt: skip
    check_rename_map(specs.rename_map)
    check_features(specs.lerobot_features, served)


def check_rename_map(renames) -> None:
    """LeRobot's handler reads each feature by its declared name and the preprocessor renames
    after it, so a rename would let the policy read under one name what was checked under another."""
    if not isinstance(renames, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in renames.items()):  # fmt: skip
        raise RefusedCall(INVALID, "rename_map must map str to str")
    if any(key != value for key, value in renames.items()):
        raise RefusedCall(
            INVALID,
            "rename_map must rename nothing: LeRobot's server reads each feature by the name the robot "
            "declares; name the robot's cameras and state as the checkpoint does",
        )


def check_features(features, served: PreTrainedConfig) -> None:
    """`lerobot_features` (hw_to_dataset_features' dict) must be exactly the served inputs: the
    state as float32 of the checkpoint's length with one distinct name per entry, each camera as
    an image of the checkpoint's (height, width, channels), nothing else."""
    if not isinstance(features, dict) or not all(
        isinstance(key, str) and well_formed_feature(feature) for key, feature in features.items()
    ):
        raise RefusedCall(
            INVALID, "lerobot_features must be hw_to_dataset_features' dict {key: {dtype, shape, names}}"
        )
    for key in served.input_features:
        if key not in features:
            raise RefusedCall(INVALID, f"lerobot_features lacks {key!r}, an input of the served policy")
    for key in features:
        if key not in served.input_features:
            raise RefusedCall(
                INVALID,
                f"lerobot_features has {field(key)}, which the served policy does not read "
                f"({sorted(served.input_features)})",
            )
    for key, wanted in served.input_features.items():
        feature, shape = features[key], tuple(features[key]["shape"])
        if wanted.type is FeatureType.STATE:
            names = feature["names"] or []
            if feature["dtype"] != "float32" or shape != tuple(wanted.shape) or len(names) != shape[0]:
                raise RefusedCall(INVALID, f"{key} declares {feature['dtype'][:16]!r} of shape {shape} with {len(names)} names; the served policy reads float32 {tuple(wanted.shape)}")  # fmt: skip
        elif feature["dtype"] not in ("image", "video"):
            raise RefusedCall(INVALID, f"{key} is declared {feature['dtype'][:16]!r}: a camera's dtype is 'image' or 'video'")  # fmt: skip
        elif shape != camera_shape(served, key):
            raise RefusedCall(
                INVALID,
                f"{key} is declared {shape} (height, width, channels); the served policy was trained on "
                f"{camera_shape(served, key)} images: set the camera to that resolution",
            )
    joints = features[OBS_STATE]["names"]  # CR reads a state: checked above
    cameras = {key.removeprefix(IMAGE_PREFIX) for key in served.image_features}
    if len(set(joints)) != len(joints) or set(joints) & (cameras | {"task"}):
        raise RefusedCall(INVALID, f"{OBS_STATE}'s names must be distinct and name no camera and not 'task'")


def well_formed_feature(feature) -> bool:
    if not isinstance(feature, dict) or not isinstance(feature.get("dtype"), str):
        return False
    shape, names = feature.get("shape"), feature.get("names")
    return (
        isinstance(shape, tuple | list)
        and len(shape) > 0
        and all(type(n) is int and n > 0 for n in shape)
        and (names is None or isinstance(names, list) and all(isinstance(n, str) for n in names))
    )


# ------------------------------------------------------------------------------ observations
def is_number(value) -> bool:
    return isinstance(value, Real | np.integer | np.floating) and not isinstance(value, bool | np.bool_)


def state_of(values: dict, features: dict[str, dict]) -> np.ndarray:
    """The state as LeRobot's handler builds it from a raw observation: float32 in the order of
    the declared names (`build_dataset_frame`, which the server's handler calls too); a value past
    float32's range becomes inf there."""
    with np.errstate(over="ignore"):
        return build_dataset_frame({OBS_STATE: features[OBS_STATE]}, values, "observation")[OBS_STATE]


def check_observation(observation: TimedObservation, features: dict[str, dict] | None, config) -> None:
    """Refuse a `TimedObservation` unless it holds exactly what the client's instructions declared
    (`features`, checked against the checkpoint), every value in range (`config`: the server's
    limits) as the policy reads it: the float32 state finite and within ±max_abs_state, cameras of
    the declared shape as uint8 or float32 in [0, 1]."""
    if features is None:
        raise RefusedCall(grpc.StatusCode.FAILED_PRECONDITION, "send policy instructions before observations")
    stamp, step = observation.timestamp, observation.timestep
    if not (type(stamp) is float and 0 <= stamp < MAX_TIMESTAMP):  # time.time(), as the client sends it
        raise RefusedCall(INVALID, f"timestamp ({describe(stamp)}) must be a float of Unix seconds from 0 to 2^32")
    if type(step) is not int or not 0 <= step < MAX_TIMESTEP or type(observation.must_go) is not bool:
        raise RefusedCall(INVALID, f"timestep ({describe(step)}) must be an int from 0 to 2^31, must_go a bool")
    values = observation.observation
    if not isinstance(values, dict) or not all(isinstance(key, str) for key in values):
        raise RefusedCall(INVALID, "observation must be a dict with str keys")
    task = values.get("task", "")
    if not isinstance(task, str) or len(task) > config.max_task_chars:
        raise RefusedCall(INVALID, f"observation['task'] is {describe(task)}: a str of at most --max_task_chars={config.max_task_chars}")  # fmt: skip
    cameras = {key.removeprefix(IMAGE_PREFIX): f for key, f in features.items() if key != OBS_STATE}
    joints = features[OBS_STATE]["names"]
    declared = set(cameras) | set(joints)
    if declared - values.keys() or values.keys() - declared - {"task"}:
        missing, extra = len(declared - values.keys()), len(values.keys() - declared - {"task"})
        raise RefusedCall(
            INVALID, f"observation lacks {missing} and adds {extra} of the keys its instructions declared"
        )
    for camera, feature in cameras.items():
        check_camera(camera, values[camera], tuple(feature["shape"]))
    for name in joints:
        if not is_number(values[name]):
            raise RefusedCall(INVALID, f"observation[{field(name)}] is {describe(values[name])}, not a number")
    try:
        state = state_of(values, features)
    except (OverflowError, ValueError):  # an int past every float: no robot reads one
        raise RefusedCall(INVALID, f"{OBS_STATE} holds an integer float32 cannot hold") from None
    for name, value in zip(joints, state.tolist(), strict=True):
        if not (math.isfinite(value) and abs(value) <= config.max_abs_state):
            raise RefusedCall(INVALID, f"observation[{field(name)}] is, as float32, not a finite number within ±{config.max_abs_state:g} (--max_abs_state)")  # fmt: skip


def check_camera(camera: str, image, shape: tuple) -> None:
    if not isinstance(image, np.ndarray) or image.shape != shape:
        raise RefusedCall(INVALID, f"observation[{field(camera)}] must be an array of shape {shape}")
    if image.dtype != np.uint8 and not (
        image.dtype == np.float32 and bool(np.isfinite(image).all()) and image.min() >= 0 and image.max() <= 1
    ):
        raise RefusedCall(INVALID, f"observation[{field(camera)}] must be uint8, or float32 all finite in [0, 1]")
