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
    ActionBound,
    Refused,
    UnsafeChunk,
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
    "image float64": values(front=np.full((48, 64, 3), 0.5, np.float64)),
    # numpy's integers: abs() of a signed minimum is still negative; LeRobot reads the state as float32
    "joint int64 minimum": values(**{"elbow.pos": np.int64(-(2**63))}),
    "joint int32 minimum": values(**{"elbow.pos": np.int32(-(2**31))}),
    "joint int16 minimum": values(**{"elbow.pos": np.int16(-(2**15))}),
    "joint uint64 maximum": values(**{"elbow.pos": np.uint64(2**64 - 1)}),
    "joint int past float32": values(**{"elbow.pos": 2**200}),
    "joint float64 past float32": values(**{"elbow.pos": 1e39}),
    "timestamp int64 minimum": {"timestamp": np.int64(-(2**63))},
}


@pytest.mark.parametrize("case", BAD_OBSERVATIONS, ids=list(BAD_OBSERVATIONS))
def test_observations_the_handlers_cannot_read_are_refused(case):
    with pytest.raises(Refused) as refusal:
        check_observation(observation(**BAD_OBSERVATIONS[case]), FEATURES, SERVER)
    assert refusal.value.code == INVALID
    assert "nan" not in refusal.value.message and "1e+30" not in refusal.value.message  # never the value
    assert "9223372036854775808" not in refusal.value.message


def test_a_state_within_the_limit_as_float32_passes():
    for value in (np.int64(-10_000), np.int16(3), np.float64(-1e4), np.uint8(255), 7):
        check_observation(observation(**values(**{"elbow.pos": value})), FEATURES, SERVER)


def chunk_of(*actions) -> list[TimedAction]:
    return [TimedAction(timestamp=0.1 * i, timestep=i, action=torch.tensor(a)) for i, a in enumerate(actions)]


ABSOLUTE = ActionBound(low=torch.tensor([-1.0, 0.0]).double(), high=torch.tensor([1.0, 4.0]).double(),
                       relative=torch.tensor([False, False]))  # fmt: skip


def test_a_chunk_is_sent_only_finite_and_within_the_bound():
    state = np.array([100.0, -50.0], np.float32)
    check_chunk(chunk_of([-1.0, 0.0], [1.0, 4.0], [0.0, 2.0]), ABSOLUTE, state, 0)  # the edges pass
    check_chunk(chunk_of([1.0 + 1e-7, 4.0]), ABSOLUTE, state, 0)  # float32 rounding of an edge
    for actions, message in (
        ([[0.0, float("nan")], [0.0, 1.0]], "1 of 2 actions not finite"),
        ([[0.0, float("inf")]], "1 of 1 actions not finite"),
        ([[1.01, 1.0], [0.0, 1.0], [0.0, -0.01]], "2 of 3 actions outside"),
        ([[0.0, 9.2e18]], "1 of 1 actions outside"),
    ):
        with pytest.raises(UnsafeChunk, match=message):
            check_chunk(chunk_of(*actions), ABSOLUTE, state, 0)


def test_relative_dims_are_bounded_from_the_state():
    """A relative dim's statistics describe action - state; an absolute dim's the action."""
    bound = ActionBound(low=torch.tensor([-1.0, -1.0]).double(), high=torch.tensor([1.0, 1.0]).double(),
                        relative=torch.tensor([True, False]))  # fmt: skip
    state = np.array([100.0, 100.0, 7.0], np.float32)  # longer than the action: its first dims
    check_chunk(chunk_of([100.5, 0.5], [99.0, -1.0]), bound, state, 0)
    with pytest.raises(UnsafeChunk, match="1 of 1 actions outside"):
        check_chunk(chunk_of([0.5, 0.5]), bound, state, 0)  # absolute 0.5 is 99.5 from the state
    with pytest.raises(UnsafeChunk, match="1 of 1 actions outside"):
        check_chunk(chunk_of([100.5, 100.5]), bound, state, 0)  # the absolute dim is not shifted


class Processors:
    def __init__(self, *steps):
        self.steps = list(steps)


def test_the_bound_comes_from_the_checkpoints_action_statistics():
    """min/max widened by the margin on each side; q01/q99 where there is no min/max; the
    relative mask of the checkpoint's relative step (exclude_joints by name)."""
    from lerobot.configs.types import NormalizationMode
    from lerobot.processor import RelativeActionsProcessorStep, UnnormalizerProcessorStep

    action = {"action": PolicyFeature(FeatureType.ACTION, (3,))}
    norm = {FeatureType.ACTION: NormalizationMode.QUANTILES}
    stats = {"min": [-2.0, 0.0, 1.0], "max": [2.0, 10.0, 1.0], "q01": [-1.0, 1.0, 1.0], "q99": [1.0, 9.0, 1.0]}
    relative = RelativeActionsProcessorStep(enabled=True, exclude_joints=["gripper"], action_names=["x", "y", "gripper"])  # fmt: skip
    unnormalizer = UnnormalizerProcessorStep(features=action, norm_map=norm, stats={"action": stats})
    bound = ActionBound.of(Processors(relative), Processors(unnormalizer), margin=0.25)
    assert torch.equal(bound.low, torch.tensor([-3.0, -2.5, 1.0], dtype=torch.float64))
    assert torch.equal(bound.high, torch.tensor([3.0, 12.5, 1.0], dtype=torch.float64))
    assert bound.relative.tolist() == [True, True, False]
    quantiles = {k: v for k, v in stats.items() if k.startswith("q")}
    unnormalizer = UnnormalizerProcessorStep(features=action, norm_map=norm, stats={"action": quantiles})
    bound = ActionBound.of(Processors(RelativeActionsProcessorStep()), Processors(unnormalizer), margin=0.0)
    assert bound.low.tolist() == [-1.0, 1.0, 1.0] and bound.high.tolist() == [1.0, 9.0, 1.0]
    assert bound.relative.tolist() == [False, False, False]  # relative actions disabled
    bare = UnnormalizerProcessorStep(features=action, norm_map=norm, stats={"action": {"mean": [0.0] * 3}})
    with pytest.raises(ValueError, match="no action min/max or q01/q99"):
        ActionBound.of(Processors(RelativeActionsProcessorStep()), Processors(bare), margin=0.1)
    with pytest.raises(ValueError, match="not CR's"):
        ActionBound.of(Processors(), Processors(bare), margin=0.1)


class Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


ROBOT, OTHER, ROBOT_AGAIN = "ipv4:10.0.0.7:5000", "ipv4:10.0.0.9:6000", "ipv4:10.0.0.7:5001"


def refused(session, peer, request) -> grpc.StatusCode:
    with pytest.raises(Refused) as refusal:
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
    with pytest.raises(Refused) as refusal:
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
