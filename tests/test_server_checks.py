"""The policy server's own checks, in process: its config, the client's instructions against the
served checkpoint, an observation against the client's declared features and the server's limits
(each refusal with its gRPC status), the session's rules. The served end to end:
test_policy_server.py."""

import grpc
import numpy as np
import pytest
import torch
from lerobot.async_inference.helpers import RemotePolicyConfig, TimedAction, TimedObservation
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.utils.feature_utils import hw_to_dataset_features

from lerobot_policy_cr.policy_server import (
    ACTIONS,
    INSTRUCTIONS,
    OBSERVATION,
    READY,
    CRPolicyServerConfig,
    Session,
)
from lerobot_policy_cr.server_checks import (
    NonFiniteActions,
    Refused,
    check_chunk,
    check_instructions,
    check_observation,
)
from tiny import tiny_config

ROBOT = {"shoulder.pos": float, "elbow.pos": float, "front": (48, 64, 3)}
FEATURES = hw_to_dataset_features(ROBOT, "observation", use_video=False)
INVALID, DENIED = grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.PERMISSION_DENIED
SERVED = tiny_config(
    input_features={
        "observation.images.front": PolicyFeature(FeatureType.VISUAL, (3, 48, 64)),
        "observation.state": PolicyFeature(FeatureType.STATE, (2,)),
    },
    output_features={"action": PolicyFeature(FeatureType.ACTION, (2,))},
)
SERVER = CRPolicyServerConfig(policy_path="/srv/cr", device="cpu")


@pytest.mark.parametrize(
    "fields",
    [{"policy_path": ""}, {"max_observation_mb": 0.0}, {"observation_timeout_s": -1.0}, {"max_workers": 0},
     {"session_idle_timeout_s": 0.0}, {"max_task_chars": 0}, {"max_abs_state": -1.0}],
)  # fmt: skip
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
    "camera resolution": ({"lerobot_features": FEATURES | {"observation.images.front": FEATURES["observation.images.front"] | {"shape": (16000, 16000, 3)}}}, INVALID),
    "state names": ({"lerobot_features": FEATURES | {STATE: FEATURES[STATE] | {"names": ["a", "b", "c"]}}}, INVALID),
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
    check_observation(observation(), FEATURES, SERVER)
    check_observation(observation(**values(front=np.full((48, 64, 3), 0.5, np.float32))), FEATURES, SERVER)
    with pytest.raises(Refused) as refusal:
        check_observation(observation(), None, SERVER)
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
    "joint nan": values(**{"elbow.pos": float("nan")}),
    "joint inf": values(**{"elbow.pos": np.float32("inf")}),
    "joint 1e30": values(**{"elbow.pos": 1e30}),
    "joint missing": {
        "observation": {k: v for k, v in observation().observation.items() if k != "elbow.pos"}
    },
    "key undeclared": values(**{"wrist.pos": 0.0}),
    "timestamp -1e300": {"timestamp": -1e300},
    "timestep 10^30": {"timestep": 10**30},
    "task too long": values(task="x" * (SERVER.max_task_chars + 1)),
    "image nan": values(front=np.full((48, 64, 3), np.nan, np.float32)),
    "image over 1": values(front=np.full((48, 64, 3), 2.0, np.float32)),
    "image uint16": values(front=np.zeros((48, 64, 3), np.uint16)),
}


@pytest.mark.parametrize("case", BAD_OBSERVATIONS, ids=list(BAD_OBSERVATIONS))
def test_observations_the_handlers_cannot_read_are_refused(case):
    with pytest.raises(Refused) as refusal:
        check_observation(observation(**BAD_OBSERVATIONS[case]), FEATURES, SERVER)
    assert refusal.value.code == INVALID
    assert "nan" not in refusal.value.message and "1e+30" not in refusal.value.message  # never the value


def test_a_chunk_with_a_non_finite_action_is_not_sent():
    chunk = [TimedAction(timestamp=0.1 * i, timestep=i, action=torch.zeros(2)) for i in range(4)]
    check_chunk(chunk, 0)
    chunk[2].action = torch.tensor([0.0, float("nan")])
    with pytest.raises(NonFiniteActions, match="1 of 4 actions not finite"):
        check_chunk(chunk, 0)


class Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


ROBOT, OTHER, ROBOT_AGAIN = "ipv4:10.0.0.7:5000", "ipv4:10.0.0.9:6000", "ipv4:10.0.0.7:5001"


def refused(session, peer, request) -> grpc.StatusCode:
    with pytest.raises(Refused) as refusal:
        session.admit(peer, request)
    return refusal.value.code


def test_one_session_at_a_time_until_ready_idle_or_a_closed_channel():
    clock = Clock()
    session = Session(idle_timeout_s=10.0, clock=clock)
    assert session.admit(OTHER, READY) is False  # Ready opens nothing
    assert refused(session, OTHER, OBSERVATION) == grpc.StatusCode.FAILED_PRECONDITION
    assert session.admit(ROBOT, INSTRUCTIONS) is True
    for request in (READY, INSTRUCTIONS, OBSERVATION, ACTIONS):  # a second client: refused, nothing changed
        assert refused(session, OTHER, request) == DENIED
        assert refused(session, ROBOT_AGAIN, request) == DENIED  # another connection of the same host
    clock.now = 9.0
    session.admit(ROBOT, ACTIONS)  # the session's client keeps it alive
    clock.now = 18.0
    assert refused(session, OTHER, INSTRUCTIONS) == DENIED
    session.admit(ROBOT, READY)  # its Ready ends it: anyone's instructions open the next
    assert session.admit(OTHER, INSTRUCTIONS) is True
    clock.now = 28.5  # OTHER silent for 10.5 s: the robot's instructions take over
    assert session.admit(ROBOT, INSTRUCTIONS) is True
    assert refused(session, OTHER, OBSERVATION) == DENIED


def test_a_robot_whose_channel_reconnected_gets_its_session_back():
    clock = Clock()
    session = Session(idle_timeout_s=10.0, clock=clock)
    session.admit(ROBOT, INSTRUCTIONS)
    clock.now = 5.0
    assert refused(session, ROBOT_AGAIN, OBSERVATION) == DENIED  # within the idle timeout: still ROBOT's
    clock.now = 10.5
    session.admit(ROBOT_AGAIN, OBSERVATION)  # silent past it: the same host takes it back, no instructions
    assert refused(session, ROBOT, ACTIONS) == DENIED
    session.end(ROBOT_AGAIN, resumable=True)  # its GetActions cancelled: its channel closed
    assert (
        refused(session, OTHER, ACTIONS) == grpc.StatusCode.FAILED_PRECONDITION
    )  # another host needs instructions
    session.admit(ROBOT, ACTIONS)  # the robot's host resumes at once
    session.end(ROBOT, resumable=True)
    assert session.admit(OTHER, INSTRUCTIONS) is True  # instructions from anyone open a new session
    assert refused(session, ROBOT, ACTIONS) == DENIED
