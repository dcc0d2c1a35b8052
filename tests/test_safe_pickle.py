"""The policy server's unpickler: every type LeRobot's robot client sends round-trips; nothing else loads."""

import builtins
import collections
import os
import pickle
import time

import numpy as np
import pytest
import torch
from lerobot.async_inference.helpers import RemotePolicyConfig, TimedObservation
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.utils.feature_utils import hw_to_dataset_features

from lerobot_policy_cr import safe_pickle

ROBOT_FEATURES = {"shoulder.pos": float, "elbow.pos": float, "front": (48, 64, 3)}


class Calls:
    """A pickle that calls `function(*args)` when loaded: what an attacker sends."""

    def __init__(self, function, *args):
        self.function, self.args = function, args

    def __reduce__(self):
        return self.function, self.args


def test_robot_client_messages_round_trip():
    features = hw_to_dataset_features(ROBOT_FEATURES, "observation", use_video=False)
    for specs in (
        RemotePolicyConfig(
            "cr", "/ckpt", features, 8, "cuda", {"observation.images.front": "observation.images.top"}
        ),
        RemotePolicyConfig("cr", "/ckpt", {"observation.state": PolicyFeature(FeatureType.STATE, (2,))}, 4),
    ):
        assert safe_pickle.loads(pickle.dumps(specs), RemotePolicyConfig) == specs

    values = {
        "shoulder.pos": 0.1,
        "elbow.pos": np.float32(-0.3),
        "gripper.pos": np.float64(0.5),
        "step": np.int64(3),
        "front": np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8),
        "depth": np.linspace(0, 1, 12, dtype=np.float32).reshape(3, 4)[:, ::2],  # a strided view
        "tensor": torch.arange(6.0)[2:],  # a view with a storage offset
        "bf16": torch.ones(3, dtype=torch.bfloat16),
        "task": "pick up the cube",
    }
    sent = TimedObservation(timestamp=time.time(), timestep=5, observation=values, must_go=True)
    got = safe_pickle.loads(pickle.dumps(sent), TimedObservation)
    assert (got.timestamp, got.timestep, got.must_go) == (sent.timestamp, 5, True)
    assert got.observation.keys() == values.keys()
    for key, value in values.items():
        received = got.observation[key]
        assert type(received) is type(value)
        if isinstance(value, torch.Tensor):
            assert received.dtype == value.dtype and torch.equal(received, value)
        elif isinstance(value, np.ndarray):
            assert received.dtype == value.dtype and np.array_equal(received, value)
        else:
            assert received == value


@pytest.mark.parametrize(
    "payload, refused",
    [
        (Calls(builtins.eval, "__import__('os').system('touch {marker}')"), "builtins.eval"),
        (Calls(os.system, "touch {marker}"), f"{os.system.__module__}.system"),
        (Calls(collections.Counter, "abc"), "collections.Counter"),  # a class outside the list
    ],
    ids=["builtin", "module-function", "class"],
)
def test_disallowed_globals_are_refused_and_do_not_run(tmp_path, payload, refused):
    marker = tmp_path / "pwned"
    payload.args = tuple(a.format(marker=marker) if isinstance(a, str) else a for a in payload.args)
    observation = TimedObservation(timestamp=0.0, timestep=0, observation={"x": payload})
    for data in (pickle.dumps(payload), pickle.dumps(observation)):  # top level and nested
        with pytest.raises(safe_pickle.RefusedGlobal) as error:
            safe_pickle.loads(data, TimedObservation)
        assert error.value.global_name == refused and refused in str(error.value)
    assert not marker.exists()


def test_a_tensor_storage_loads_with_torch_weights_only(tmp_path):
    """A pickled tensor's storage is a nested torch.load; crafted bytes there are refused too."""
    marker = tmp_path / "pwned"
    storage_loader = torch.storage._load_from_bytes
    nested = Calls(storage_loader, pickle.dumps(Calls(os.system, f"touch {marker}")))
    with pytest.raises(pickle.UnpicklingError, match="weights_only"):
        safe_pickle.loads(pickle.dumps(nested), TimedObservation)
    assert not marker.exists()


def test_numpy_arrays_are_rebuilt_only_the_way_numpy_pickles_them():
    with pytest.raises(pickle.UnpicklingError, match="_reconstruct"):  # a 1 TB allocation otherwise
        safe_pickle.loads(pickle.dumps(Calls(np.ndarray, (2**40,), np.dtype(np.uint8))), TimedObservation)
    reconstruct = np._core.multiarray._reconstruct
    with pytest.raises(pickle.UnpicklingError, match="as numpy's own pickles"):
        safe_pickle.loads(pickle.dumps(Calls(reconstruct, np.ndarray, (2**40,), b"b")), TimedObservation)


def test_an_allowed_type_in_the_wrong_message_is_refused():
    specs = RemotePolicyConfig("cr", "/ckpt", {}, 8)
    with pytest.raises(
        pickle.UnpicklingError, match="expected a pickled TimedObservation, got RemotePolicyConfig"
    ):
        safe_pickle.loads(pickle.dumps(specs), TimedObservation)
