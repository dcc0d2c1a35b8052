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
    RateLimitedLog,
    Session,
)
from lerobot_policy_cr.server_checks import (
    RefusedCall,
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
     {"session_idle_timeout_s": 0.0}, {"max_task_chars": 0}, {"max_abs_state": -1.0},
     {"action_margin": -0.1}, {"action_margin": float("inf")}, {"max_workers": 1}],
)  # fmt: skip
def test_the_server_config_refuses_what_cannot_serve(fields):
    with pytest.raises(ValueError, match="policy_path|must be positive|action_margin|at least 2"):
        CRPolicyServerConfig(**{"policy_path": "/srv/cr"} | fields)


def instructions(**overrides) -> RemotePolicyConfig:
    fields = {"policy_type": "cr", "pretrained_name_or_path": "/srv/cr", "lerobot_features": FEATURES,
              "actions_per_chunk": 8, "device": "cpu"}  # fmt: skip
    return RemotePolicyConfig(**fields | overrides)


def test_genuine_instructions_pass():
    check_instructions(instructions(), SERVER, SERVED)
    check_instructions(instructions(rename_map={STATE: STATE}), SERVER, SERVED)  # renames nothing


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
    # One view: what is checked must be what LeRobot's handler and the policy read.
    "a camera renamed onto the served one": ({"lerobot_features": FEATURES | {"observation.images.front": FEATURES["observation.images.front"] | {"shape": (8, 8, 3)}, "observation.images.cam2": FEATURES["observation.images.front"]}, "rename_map": {"observation.images.cam2": "observation.images.front"}}, INVALID),
    "a state renamed onto the served one": ({"lerobot_features": FEATURES | {STATE: FEATURES[STATE] | {"shape": (3,), "names": ["a", "b", "c"]}, "observation.other": FEATURES[STATE]}, "rename_map": {"observation.other": STATE}}, INVALID),
    "the state renamed away": ({"rename_map": {STATE: "observation.images.front"}}, INVALID),
    "the task renamed onto the state": ({"rename_map": {"task": STATE}}, INVALID),
    "a float feature beside the state": ({"lerobot_features": FEATURES | {"observation.environment_state": FEATURES[STATE]}}, INVALID),
    "a state declared as an image": ({"lerobot_features": FEATURES | {STATE: FEATURES[STATE] | {"dtype": "image"}}}, INVALID),
    "a camera declared as float32": ({"lerobot_features": FEATURES | {"observation.images.front": FEATURES["observation.images.front"] | {"dtype": "float32"}}}, INVALID),
    "a joint named twice": ({"lerobot_features": FEATURES | {STATE: FEATURES[STATE] | {"names": ["shoulder.pos", "shoulder.pos"]}}}, INVALID),
    "a joint named as the camera": ({"lerobot_features": FEATURES | {STATE: FEATURES[STATE] | {"names": ["front", "elbow.pos"]}}}, INVALID),
    "a joint named task": ({"lerobot_features": FEATURES | {STATE: FEATURES[STATE] | {"names": ["task", "elbow.pos"]}}}, INVALID),
    "a shape of no dims": ({"lerobot_features": FEATURES | {STATE: FEATURES[STATE] | {"shape": ()}}}, INVALID),
}  # fmt: skip


@pytest.mark.parametrize("case", BAD_INSTRUCTIONS, ids=list(BAD_INSTRUCTIONS))
def test_instructions_the_server_does_not_serve_are_refused(case):
    overrides, code = BAD_INSTRUCTIONS[case]
    with pytest.raises(RefusedCall) as refusal:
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
    with pytest.raises(RefusedCall) as refusal:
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
    "image float64": values(front=np.full((48, 64, 3), 0.5, np.float64)),
    # numpy's integers: abs() of a signed minimum is still negative; LeRobot reads the state as float32
    "joint int64 minimum": values(**{"elbow.pos": np.int64(-(2**63))}),
    "joint int32 minimum": values(**{"elbow.pos": np.int32(-(2**31))}),
    "joint int16 minimum": values(**{"elbow.pos": np.int16(-(2**15))}),
    "joint uint64 maximum": values(**{"elbow.pos": np.uint64(2**64 - 1)}),
    "joint int past float32": values(**{"elbow.pos": 2**200}),
    "joint float64 past float32": values(**{"elbow.pos": 1e39}),
    "joint int past every float": values(**{"elbow.pos": 2**1100}),
    "timestamp int64 minimum": {"timestamp": np.int64(-(2**63))},
    "timestamp float16": {"timestamp": np.float16(1000.0)},
    "timestamp int": {"timestamp": 1000},
}


@pytest.mark.parametrize("case", BAD_OBSERVATIONS, ids=list(BAD_OBSERVATIONS))
def test_observations_the_handlers_cannot_read_are_refused(case):
    with pytest.raises(RefusedCall) as refusal:
        check_observation(observation(**BAD_OBSERVATIONS[case]), FEATURES, SERVER)
    assert refusal.value.code == INVALID
    assert "nan" not in refusal.value.message and "1e+30" not in refusal.value.message  # never the value
    assert "9223372036854775808" not in refusal.value.message


def test_a_state_within_the_limit_as_float32_passes():
    for value in (np.int64(-10_000), np.int16(3), np.float64(-1e4), np.uint8(255), 7):
        check_observation(observation(**values(**{"elbow.pos": value})), FEATURES, SERVER)


# The exact words of each refusal: what the client is told (the field, its type and size, the
# fix), never its value.
INSTRUCTION_REFUSALS = {
    'policy_type': "policy_type is a str of 4, not 'cr': this server serves only 'cr'",
    'path': 'pretrained_name_or_path (a str of 10) is not served here: start the client with --pretrained_name_or_path=/srv/cr',
    'device': "device (a str of 4) is not this server's 'cpu'; pass --policy_device=cpu",
    'chunk 0': "actions_per_chunk (a int) must be an int from 1 to the policy's chunk_size 16",
    'chunk over H': "actions_per_chunk (a int) must be an int from 1 to the policy's chunk_size 16",
    'chunk bool': "actions_per_chunk (a bool) must be an int from 1 to the policy's chunk_size 16",
    'chunk float': "actions_per_chunk (a float) must be an int from 1 to the policy's chunk_size 16",
    'rename': 'rename_map must map str to str',
    'features not a dict': "lerobot_features must be hw_to_dataset_features' dict {key: {dtype, shape, names}}",
    'feature shape': "lerobot_features must be hw_to_dataset_features' dict {key: {dtype, shape, names}}",
    'feature names': "lerobot_features must be hw_to_dataset_features' dict {key: {dtype, shape, names}}",
    'no state': "lerobot_features lacks 'observation.state', an input of the served policy",
    'state shape': "observation.state declares 'float32' of shape (3,) with 2 names; the served policy reads float32 (2,)",
    'camera resolution': 'observation.images.front is declared (16000, 16000, 3) (height, width, channels); the served policy was trained on (48, 64, 3) images: set the camera to that resolution',
    'state names': "observation.state declares 'float32' of shape (2,) with 3 names; the served policy reads float32 (2,)",
    'extra camera': "lerobot_features has 'observation.images.top', which the served policy does not read (['observation.images.front', 'observation.state'])",
    'a camera renamed onto the served one': "rename_map must rename nothing: LeRobot's server reads each feature by the name the robot declares; name the robot's cameras and state as the checkpoint does",
    'a state renamed onto the served one': "rename_map must rename nothing: LeRobot's server reads each feature by the name the robot declares; name the robot's cameras and state as the checkpoint does",
    'the state renamed away': "rename_map must rename nothing: LeRobot's server reads each feature by the name the robot declares; name the robot's cameras and state as the checkpoint does",
    'the task renamed onto the state': "rename_map must rename nothing: LeRobot's server reads each feature by the name the robot declares; name the robot's cameras and state as the checkpoint does",
    'a float feature beside the state': "lerobot_features has 'observation.environment_state', which the served policy does not read (['observation.images.front', 'observation.state'])",
    'a state declared as an image': "observation.state declares 'image' of shape (2,) with 2 names; the served policy reads float32 (2,)",
    'a camera declared as float32': "observation.images.front is declared 'float32': a camera's dtype is 'image' or 'video'",
    'a joint named twice': "observation.state's names must be distinct and name no camera and not 'task'",
    'a joint named as the camera': "observation.state's names must be distinct and name no camera and not 'task'",
    'a joint named task': "observation.state's names must be distinct and name no camera and not 'task'",
    'a shape of no dims': "lerobot_features must be hw_to_dataset_features' dict {key: {dtype, shape, names}}",
}
OBSERVATION_REFUSALS = {
    'timestamp nan': 'timestamp (a float) must be a float of Unix seconds from 0 to 2^32',
    'timestamp str': 'timestamp (a str of 1) must be a float of Unix seconds from 0 to 2^32',
    'timestep negative': 'timestep (a int) must be an int from 0 to 2^31, must_go a bool',
    'timestep float': 'timestep (a float) must be an int from 0 to 2^31, must_go a bool',
    'must_go int': 'timestep (a int) must be an int from 0 to 2^31, must_go a bool',
    'not a dict': 'observation must be a dict with str keys',
    'key not str': 'observation must be a dict with str keys',
    'task not str': "observation['task'] is a int: a str of at most --max_task_chars=1000",
    'camera missing': 'observation lacks 1 and adds 0 of the keys its instructions declared',
    'camera shape': "observation['front'] must be an array of shape (48, 64, 3)",
    'camera a list': "observation['front'] must be an array of shape (48, 64, 3)",
    'joint a str': "observation['elbow.pos'] is a str of 3, not a number",
    'joint a bool': "observation['elbow.pos'] is a bool, not a number",
    'joint nan': "observation['elbow.pos'] is, as float32, not a finite number within ±10000 (--max_abs_state)",
    'joint inf': "observation['elbow.pos'] is, as float32, not a finite number within ±10000 (--max_abs_state)",
    'joint 1e30': "observation['elbow.pos'] is, as float32, not a finite number within ±10000 (--max_abs_state)",
    'joint missing': 'observation lacks 1 and adds 0 of the keys its instructions declared',
    'key undeclared': 'observation lacks 0 and adds 1 of the keys its instructions declared',
    'timestamp -1e300': 'timestamp (a float) must be a float of Unix seconds from 0 to 2^32',
    'timestep 10^30': 'timestep (a int) must be an int from 0 to 2^31, must_go a bool',
    'task too long': "observation['task'] is a str of 1001: a str of at most --max_task_chars=1000",
    'image nan': "observation['front'] must be uint8, or float32 all finite in [0, 1]",
    'image over 1': "observation['front'] must be uint8, or float32 all finite in [0, 1]",
    'image uint16': "observation['front'] must be uint8, or float32 all finite in [0, 1]",
    'image float64': "observation['front'] must be uint8, or float32 all finite in [0, 1]",
    'joint int64 minimum': "observation['elbow.pos'] is, as float32, not a finite number within ±10000 (--max_abs_state)",
    'joint int32 minimum': "observation['elbow.pos'] is, as float32, not a finite number within ±10000 (--max_abs_state)",
    'joint int16 minimum': "observation['elbow.pos'] is, as float32, not a finite number within ±10000 (--max_abs_state)",
    'joint uint64 maximum': "observation['elbow.pos'] is, as float32, not a finite number within ±10000 (--max_abs_state)",
    'joint int past float32': "observation['elbow.pos'] is, as float32, not a finite number within ±10000 (--max_abs_state)",
    'joint float64 past float32': "observation['elbow.pos'] is, as float32, not a finite number within ±10000 (--max_abs_state)",
    'joint int past every float': 'observation.state holds an integer float32 cannot hold',
    'timestamp int64 minimum': 'timestamp (a int64) must be a float of Unix seconds from 0 to 2^32',
    'timestamp float16': 'timestamp (a float16) must be a float of Unix seconds from 0 to 2^32',
    'timestamp int': 'timestamp (a int) must be a float of Unix seconds from 0 to 2^32',
}


def test_each_refusal_says_what_failed_and_the_fix_in_exact_words():
    for case, (overrides, _) in BAD_INSTRUCTIONS.items():
        with pytest.raises(RefusedCall) as refusal:
            check_instructions(instructions(**overrides), SERVER, SERVED)
        assert refusal.value.message == INSTRUCTION_REFUSALS[case], case
        assert str(refusal.value) == refusal.value.message
    for case, overrides in BAD_OBSERVATIONS.items():
        with pytest.raises(RefusedCall) as refusal:
            check_observation(observation(**overrides), FEATURES, SERVER)
        assert refusal.value.message == OBSERVATION_REFUSALS[case], case
    with pytest.raises(RefusedCall) as refusal:
        check_observation(observation(), None, SERVER)
    assert refusal.value.message == "send policy instructions before observations"


def test_the_edges_of_each_range_pass():
    """The last value inside each limit passes, the first outside is refused."""
    for chunk in (1, SERVED.chunk_size):
        check_instructions(instructions(actions_per_chunk=chunk), SERVER, SERVED)
    check_instructions(instructions(lerobot_features=FEATURES | {"observation.images.front": FEATURES["observation.images.front"] | {"dtype": "video"}}), SERVER, SERVED)  # fmt: skip
    for fields in ({"timestamp": 0.0}, {"timestamp": 2.0**32 - 1}, {"timestep": 0}, {"timestep": 2**31 - 1}):
        check_observation(observation(**fields), FEATURES, SERVER)
    for fields in ({"timestamp": 2.0**32}, {"timestep": 2**31}):
        with pytest.raises(RefusedCall):
            check_observation(observation(**fields), FEATURES, SERVER)
    check_observation(observation(**values(task="x" * SERVER.max_task_chars)), FEATURES, SERVER)
    without_task = {k: v for k, v in observation().observation.items() if k != "task"}
    check_observation(observation(observation=without_task), FEATURES, SERVER)
    edges = np.zeros((48, 64, 3), np.float32)
    edges[0, 0, 0] = 1.0
    check_observation(observation(**values(front=edges)), FEATURES, SERVER)
    for value in (1e4, -1e4):
        check_observation(observation(**values(**{"elbow.pos": value})), FEATURES, SERVER)
    with pytest.raises(RefusedCall):
        check_observation(observation(**values(**{"elbow.pos": 10_001.0})), FEATURES, SERVER)


@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_a_value_past_float32_is_refused_quietly():
    """Past float32's range the conversion gives inf (no overflow warning in the server's log);
    past every float it raises, and that is refused too."""
    for value in (1e39, 2**200, 2**1100):
        with pytest.raises(RefusedCall) as refusal:
            check_observation(observation(**values(**{"elbow.pos": value})), FEATURES, SERVER)
        assert refusal.value.code == INVALID
    assert refusal.value.message == "observation.state holds an integer float32 cannot hold"


def test_a_key_is_named_only_when_short_and_printable():
    from lerobot_policy_cr.server_checks import field

    assert field("k" * 64) == repr("k" * 64)
    assert field("k" * 65) == "a key that is a str of 65"
    assert field("a\x00b") == "a key that is a str of 3"
    assert field(7) == "a key that is a int"


def test_a_feature_is_well_formed_as_hw_to_dataset_features_writes_one():
    from lerobot_policy_cr.server_checks import well_formed_feature

    good = {"dtype": "float32", "shape": (1,), "names": ["a"]}
    assert well_formed_feature(good) and well_formed_feature(good | {"names": None, "shape": [2, 3]})
    for bad in ({"shape": (1,)}, good | {"dtype": 3}, good | {"shape": ()}, good | {"shape": (0,)},
                good | {"shape": ("2",)}, good | {"shape": (True,)}, good | {"shape": 2}, good | {"names": ("a",)},
                good | {"names": [1]}, [good]):  # fmt: skip
        assert not well_formed_feature(bad), bad


def test_a_rename_map_that_is_not_str_to_str_is_refused():
    from lerobot_policy_cr.server_checks import check_rename_map

    check_rename_map({})
    long_dtype = "x" * 40
    for key, shape in ((STATE, (2,)), ("observation.images.front", (48, 64, 3))):
        with pytest.raises(RefusedCall) as refusal:
            features = FEATURES | {key: FEATURES[key] | {"dtype": long_dtype}}
            check_instructions(instructions(lerobot_features=features), SERVER, SERVED)
        assert repr("x" * 16) in refusal.value.message and repr("x" * 17) not in refusal.value.message
    for bad in ({1: "a"}, {"a": 1}, [("a", "a")], None):
        with pytest.raises(RefusedCall) as refusal:
            check_rename_map(bad)
        assert refusal.value.message == "rename_map must map str to str"


class Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


ROBOT, OTHER, ROBOT_AGAIN = "ipv4:10.0.0.7:5000", "ipv4:10.0.0.9:6000", "ipv4:10.0.0.7:5001"


def refused(session, peer, request) -> grpc.StatusCode:
    with pytest.raises(RefusedCall) as refusal:
        session.enter(peer, request)
    return refusal.value.code


class Ends:
    def __init__(self):
        self.count = 0

    def __call__(self):
        self.count += 1


def test_one_session_at_a_time_until_ready_idle_or_a_closed_channel():
    clock, ends = Clock(), Ends()
    session = Session(idle_timeout_s=10.0, on_end=ends, clock=clock)
    assert session.enter(OTHER, READY) is None  # a free server: Ready opens nothing
    assert session.enter(OTHER, INSTRUCTIONS) is None  # checked, then opened
    assert refused(session, OTHER, OBSERVATION) == grpc.StatusCode.FAILED_PRECONDITION
    assert refused(session, OTHER, ACTIONS) == grpc.StatusCode.FAILED_PRECONDITION
    ticket = session.open(ROBOT)
    session.leave(ticket)
    for request in (READY, INSTRUCTIONS, OBSERVATION, ACTIONS):  # a second client: refused, nothing changed
        assert refused(session, OTHER, request) == DENIED
        assert refused(session, ROBOT_AGAIN, request) == DENIED  # another connection of the same host
    with pytest.raises(RefusedCall) as refusal:
        session.open(OTHER)
    assert refusal.value.code == DENIED and session.peer == ROBOT
    clock.now = 9.0
    session.leave(session.enter(ROBOT, ACTIONS))  # the session's client keeps it alive
    clock.now = 18.0
    assert refused(session, OTHER, INSTRUCTIONS) == DENIED
    assert ends.count == 0
    assert session.enter(ROBOT, READY) == ticket
    session.end(ticket)  # its Ready ends it: anyone's instructions open the next
    assert ends.count == 1 and session.peer is None
    other = session.open(OTHER)
    assert other != ticket and session.is_current(other) and not session.is_current(ticket)
    session.leave(other)
    clock.now = 28.5  # OTHER silent for 10.5 s: the robot's instructions end its session
    assert session.enter(ROBOT, INSTRUCTIONS) is None and ends.count == 2
    robot = session.open(ROBOT)
    assert refused(session, OTHER, OBSERVATION) == DENIED
    session.end(other)  # an ended session's ticket changes nothing
    session.leave(other)
    assert session.is_current(robot) and session.calls == 1 and ends.count == 2


def test_idleness_runs_from_the_end_of_the_last_call_in_flight():
    """A load of 30 s (the holder's instructions) is not silence; the clock starts when it returns."""
    clock = Clock()
    session = Session(idle_timeout_s=10.0, clock=clock)
    ticket = session.open(ROBOT)  # the instructions call, still loading the policy
    pending = session.enter(ROBOT, ACTIONS)  # and a GetActions waiting
    clock.now = 30.0
    assert refused(session, OTHER, INSTRUCTIONS) == DENIED  # two calls in flight
    session.leave(pending)
    clock.now = 45.0
    assert refused(session, OTHER, INSTRUCTIONS) == DENIED  # one still in flight
    session.leave(ticket)  # returned at 45 s
    clock.now = 55.0
    assert refused(session, OTHER, INSTRUCTIONS) == DENIED  # 10 s of quiet, not more
    clock.now = 55.5
    assert session.enter(OTHER, INSTRUCTIONS) is None and session.peer is None


def test_a_session_ends_whole_and_the_next_starts_from_nothing():
    """A channel that closed ends its session; no later session, from its host or any other,
    resumes it: each needs instructions of its own."""
    clock, ends = Clock(), Ends()
    session = Session(idle_timeout_s=10.0, on_end=ends, clock=clock)
    ticket = session.open(ROBOT)
    session.leave(ticket)
    pending = session.enter(ROBOT, ACTIONS)
    session.end(pending)  # its GetActions cancelled: its channel closed
    session.leave(pending)
    assert ends.count == 1 and session.calls == 0
    for peer in (ROBOT, ROBOT_AGAIN, OTHER):
        assert refused(session, peer, OBSERVATION) == grpc.StatusCode.FAILED_PRECONDITION
        assert refused(session, peer, ACTIONS) == grpc.StatusCode.FAILED_PRECONDITION
    intruder = session.open(OTHER)
    session.leave(intruder)
    clock.now = 11.0  # the intruder went quiet: its session ends when the robot asks
    assert refused(session, ROBOT_AGAIN, OBSERVATION) == grpc.StatusCode.FAILED_PRECONDITION
    assert ends.count == 2 and session.peer is None


def test_a_silent_session_ends_only_when_another_client_asks():
    """Its own client, back after any silence, finds its session; opening it again (its own
    instructions) is one more call of the same session."""
    clock = Clock()
    session = Session(idle_timeout_s=10.0, clock=clock)
    ticket = session.open(ROBOT)
    session.leave(ticket)
    clock.now = 100.0
    assert session.enter(ROBOT, OBSERVATION) == ticket  # silent 100 s, no one else asked
    session.leave(ticket)
    clock.now = 150.0
    assert session.open(ROBOT) == ticket and session.calls == 1  # silent again: its own instructions
    session.leave(ticket)
    assert session.enter(ROBOT, OBSERVATION) == ticket  # one call in flight
    assert session.open(ROBOT) == ticket and session.calls == 2
    session.leave(ticket)
    clock.now = 200.0
    assert refused(session, OTHER, ACTIONS) == DENIED  # a call still in flight
    session.leave(ticket)
    clock.now = 205.0
    with pytest.raises(RefusedCall) as refusal:
        session.open(OTHER)  # quiet for 5 s only
    assert refusal.value.message == "another client opened a session first"
    clock.now = 210.5
    assert session.open(OTHER) != ticket


def test_the_session_refusals_name_what_ends_a_session():
    session = Session(idle_timeout_s=2.5)
    with pytest.raises(RefusedCall) as refusal:
        session.enter(OTHER, ACTIONS)
    assert refusal.value.message == "send policy instructions first: no session is open"
    session.open(ROBOT)
    with pytest.raises(RefusedCall) as refusal:
        session.enter(OTHER, READY)
    assert refusal.value.message == (
        "this server is serving another client's session; it ends when that client sends Ready, "
        "closes its channel or is silent for --session_idle_timeout_s=2.5"
    )


def test_a_flood_of_refusals_writes_a_few_lines_a_second():
    class Lines:
        def __init__(self):
            self.lines = []

        def warning(self, line):
            self.lines.append(line)

    clock, logger = Clock(), Lines()
    log = RateLimitedLog(logger, per_second=3, clock=clock)
    for index in range(10):
        log(f"refused {index}")
    assert logger.lines == ["refused 0", "refused 1", "refused 2"]
    clock.now = 0.999
    log("refused 10")
    assert len(logger.lines) == 3
    clock.now = 1.0
    log("refused 11")
    assert logger.lines[3:] == ["8 more refusals in the last second were not logged", "refused 11"]
    clock.now = 2.5
    log("refused 12")  # nothing was dropped in the last window: no count line
    assert logger.lines[5:] == ["refused 12"]
