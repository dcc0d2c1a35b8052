"""The policy server's own checks, in process: its config, the client's instructions against the
served checkpoint, an observation against the client's declared features (each refusal with its
gRPC status). The served end to end: test_policy_server.py."""

import grpc
import numpy as np
import pytest
from lerobot.async_inference.helpers import RemotePolicyConfig, TimedObservation
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.utils.feature_utils import hw_to_dataset_features

from lerobot_policy_cr.policy_server import (
    CRPolicyServerConfig,
    Refused,
    check_instructions,
    check_observation,
)
from tiny import tiny_config

ROBOT = {"shoulder.pos": float, "elbow.pos": float, "front": (48, 64, 3)}
FEATURES = hw_to_dataset_features(ROBOT, "observation", use_video=False)
INVALID, DENIED = grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.PERMISSION_DENIED
SERVED = tiny_config(
    input_features={
        "observation.images.front": PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
        "observation.state": PolicyFeature(FeatureType.STATE, (2,)),
    },
    output_features={"action": PolicyFeature(FeatureType.ACTION, (2,))},
)
SERVER = CRPolicyServerConfig(policy_path="/srv/cr", device="cpu")


@pytest.mark.parametrize(
    "fields", [{"policy_path": ""}, {"max_observation_mb": 0.0}, {"observation_timeout_s": -1.0}]
)
def test_the_server_config_refuses_what_cannot_serve(fields):
    with pytest.raises(ValueError, match="policy_path|must be positive"):
        CRPolicyServerConfig(**{"policy_path": "/srv/cr"} | fields)


def instructions(**overrides) -> RemotePolicyConfig:
    fields = {"policy_type": "cr", "pretrained_name_or_path": "/srv/cr", "lerobot_features": FEATURES,
              "actions_per_chunk": 8, "device": "cpu"}  # fmt: skip
    return RemotePolicyConfig(**fields | overrides)


def test_genuine_instructions_pass():
    check_instructions(instructions(), SERVER, SERVED)


STATE = "observation.state"
BAD_INSTRUCTIONS = {
    "policy_type": ({"policy_type": "pi05"}, DENIED),
    "path": ({"pretrained_name_or_path": "/elsewhere"}, DENIED),
    "device": ({"device": "cuda"}, DENIED),
    "chunk 0": ({"actions_per_chunk": 0}, INVALID),
    "chunk over H": ({"actions_per_chunk": SERVED.chunk_size + 1}, INVALID),
    "chunk bool": ({"actions_per_chunk": True}, INVALID),
    "chunk float": ({"actions_per_chunk": 8.0}, INVALID),
    "rename": ({"rename_map": {"front": 3}}, INVALID),
    "features not a dict": ({"lerobot_features": [1]}, INVALID),
    "feature shape": ({"lerobot_features": FEATURES | {STATE: FEATURES[STATE] | {"shape": (-2,)}}}, INVALID),
    "feature names": ({"lerobot_features": FEATURES | {STATE: FEATURES[STATE] | {"names": [1, 2]}}}, INVALID),
    "no state": ({"lerobot_features": {k: v for k, v in FEATURES.items() if k != STATE}}, INVALID),
    "state shape": ({"lerobot_features": FEATURES | {STATE: FEATURES[STATE] | {"shape": (3,)}}}, INVALID),
    "extra camera": ({"lerobot_features": FEATURES | {"observation.images.top": FEATURES["observation.images.front"]}}, INVALID),
}  # fmt: skip


@pytest.mark.parametrize("case", BAD_INSTRUCTIONS, ids=list(BAD_INSTRUCTIONS))
def test_instructions_the_server_does_not_serve_are_refused(case):
    overrides, code = BAD_INSTRUCTIONS[case]
    with pytest.raises(Refused) as refusal:
        check_instructions(instructions(**overrides), SERVER, SERVED)
    assert refusal.value.code == code


def observation(**overrides) -> TimedObservation:
    values = {"shoulder.pos": 0.1, "elbow.pos": -0.3, "front": np.zeros((48, 64, 3), np.uint8), "task": "go"}
    fields = {"timestamp": 1.5, "timestep": 3, "observation": values, "must_go": False}
    fields |= overrides
    return TimedObservation(**fields)


def test_a_genuine_observation_passes_and_none_before_instructions():
    check_observation(observation(), FEATURES)
    with pytest.raises(Refused) as refusal:
        check_observation(observation(), None)
    assert refusal.value.code == grpc.StatusCode.FAILED_PRECONDITION


def values(**changes):
    return {"observation": observation().observation | changes}


BAD_OBSERVATIONS = {
    "timestamp nan": {"timestamp": float("nan")},
    "timestamp str": {"timestamp": "1"},
    "timestep negative": {"timestep": -1},
    "timestep float": {"timestep": 3.0},
    "must_go int": {"must_go": 1},
    "not a dict": {"observation": [1, 2]},
    "key not str": {"observation": {1: 2}},
    "task not str": values(task=3),
    "camera missing": {"observation": {k: v for k, v in observation().observation.items() if k != "front"}},
    "camera shape": values(front=np.zeros((64, 48, 3), np.uint8)),
    "camera a list": values(front=[[0]]),
    "joint a str": values(**{"elbow.pos": "0.3"}),
    "joint a bool": values(**{"elbow.pos": True}),
}


@pytest.mark.parametrize("case", BAD_OBSERVATIONS, ids=list(BAD_OBSERVATIONS))
def test_observations_the_handlers_cannot_read_are_refused(case):
    with pytest.raises(Refused) as refusal:
        check_observation(observation(**BAD_OBSERVATIONS[case]), FEATURES)
    assert refusal.value.code == INVALID
