"""CR behind LeRobot's async-inference server, spoken to with its robot client's gRPC messages,
and with what an attacker on the robot's network would send instead."""

import contextlib
import logging
import os
import pickle
import socket
import subprocess
import sys
import threading
import time

import grpc
import numpy as np
import pytest
import torch
from lerobot.async_inference.helpers import (
    RemotePolicyConfig,
    TimedObservation,
    raw_observation_to_observation,
)
from lerobot.transport import services_pb2, services_pb2_grpc
from lerobot.transport.utils import send_bytes_in_chunks
from lerobot.utils.feature_utils import hw_to_dataset_features
import crafted
import loopback_robot
from tiny import save_checkpoint

from lerobot.policies.factory import make_pre_post_processors

from lerobot_policy_cr import safe_pickle
from lerobot_policy_cr.modeling_cr import CRPolicy
from lerobot_policy_cr.policy_server import CRPolicyServerConfig, make_server

pytestmark = pytest.mark.slow
ROBOT_FEATURES = {"shoulder.pos": float, "elbow.pos": float, "front": (48, 64, 3)}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def policy_server(tmp_path, checkpoint, *flags):
    """`python -m lerobot_policy_cr.policy_server` serving `checkpoint` on a free loopback port:
    yields a stub of LeRobot's AsyncInference service, then the server's log in `logs`. The port
    is free when chosen; should another process take it before the server binds (the server
    refuses a shared port), it starts again on another."""
    for _ in range(3):
        port = free_port()
        server = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "lerobot_policy_cr.policy_server",
                f"--policy_path={checkpoint}",
                "--host=127.0.0.1",  # the address the channel dials (localhost may resolve to ::1 too)
                f"--port={port}",
                "--fps=10",
                *flags,
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            cwd=tmp_path,  # LeRobot's server writes logs/ into its working directory
        )
        channel = grpc.insecure_channel(f"127.0.0.1:{port}")
        ready = grpc.channel_ready_future(channel)
        deadline = time.monotonic() + 120
        while not ready.done() and server.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        if ready.done():
            break
        channel.close()
        server.kill()
        output = server.communicate(timeout=30)[0]
        assert "Failed to bind" in output, output[-3000:]
    else:
        pytest.fail(f"no free port for the policy server in 3 tries:\n{output[-3000:]}")
    logs = []
    try:
        yield services_pb2_grpc.AsyncInferenceStub(channel), logs
        channel.close()
    finally:
        server.terminate()
        logs.append(server.communicate(timeout=30)[0])


def instructions(checkpoint, **overrides) -> services_pb2.PolicySetup:
    """What LeRobot's robot client sends first (`RobotClient.start`)."""
    features = hw_to_dataset_features(ROBOT_FEATURES, "observation", use_video=False)
    fields = {
        "policy_type": "cr",
        "pretrained_name_or_path": str(checkpoint),
        "lerobot_features": features,
        "actions_per_chunk": 8,
        "device": "cpu",
    }
    return services_pb2.PolicySetup(data=pickle.dumps(RemotePolicyConfig(**fields | overrides)))


def robot_observation(**changes) -> dict:
    """A raw observation as LeRobot's robot client reads it from the robot."""
    front = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    return {
        "shoulder.pos": 0.1,
        "elbow.pos": -0.3,
        "front": front,
        "task": "move the dot to the left goal",
    } | changes


def observation_chunks(timestep: int = 0, **changes):
    """What LeRobot's robot client streams for one observation (`RobotClient.send_observation`)."""
    observation = robot_observation(**changes)
    timed = TimedObservation(timestamp=time.time(), timestep=timestep, observation=observation, must_go=True)
    return chunks(pickle.dumps(timed))


def chunks(data: bytes):
    return send_bytes_in_chunks(data, services_pb2.Observation, silent=True)


def served_actions(stub) -> list:
    deadline = time.time() + 60
    reply = services_pb2.Empty()
    while not getattr(reply, "data", b"") and time.time() < deadline:
        reply = stub.GetActions(services_pb2.Empty())
    return pickle.loads(reply.data)  # the server's reply, as LeRobot's client reads it


def assert_serves_a_chunk(stub, checkpoint):
    stub.Ready(services_pb2.Empty())
    stub.SendPolicyInstructions(instructions(checkpoint))
    stub.SendObservations(observation_chunks())
    actions = served_actions(stub)
    assert len(actions) == 8
    assert [a.get_timestep() for a in actions] == list(range(8))
    assert all(a.get_action().shape == (2,) and torch.isfinite(a.get_action()).all() for a in actions)


@pytest.mark.parametrize("adapter", [False, True], ids=["full", "lora"])
def test_policy_server_serves_cr_action_chunks_over_grpc(tmp_path, adapter):
    checkpoint = tmp_path / "checkpoint"
    save_checkpoint(checkpoint, adapter)
    with policy_server(tmp_path, checkpoint) as (stub, logs):
        assert_serves_a_chunk(stub, checkpoint)
    assert "not supported" not in logs[0]


@contextlib.contextmanager
def in_process_server(checkpoint, **fields):
    """The policy server in this process (its servicer inspectable, one seed fixing the noise of
    both sides) on a free loopback port, tried again on another should the port be taken."""
    for _ in range(3):
        config = CRPolicyServerConfig(
            policy_path=str(checkpoint), host="127.0.0.1", port=free_port(), fps=10, **fields
        )
        try:
            server, servicer = make_server(config)
            break
        except RuntimeError as error:  # grpc: "Failed to bind"
            last = error
    else:
        raise last
    server.start()
    try:
        yield servicer, config.port
    finally:
        server.stop(grace=None)


@contextlib.contextmanager
def logs_of(servicer):
    """The messages the server logs meanwhile."""
    lines = []
    servicer.logger.addHandler(handler := logging.Handler())
    handler.emit = lambda record: lines.append(record.getMessage())
    try:
        yield lines
    finally:
        servicer.logger.removeHandler(handler)


class Client:
    """A channel of its own (its own connection: a gRPC peer of its own), speaking as LeRobot's
    robot client does."""

    def __init__(self, port: int):
        self.channel = grpc.insecure_channel(
            f"127.0.0.1:{port}", options=[("grpc.use_local_subchannel_pool", 1)]
        )
        grpc.channel_ready_future(self.channel).result(timeout=60)
        self.stub = services_pb2_grpc.AsyncInferenceStub(self.channel)

    def start(self, checkpoint, **overrides):
        self.stub.Ready(services_pb2.Empty())
        self.stub.SendPolicyInstructions(instructions(checkpoint, **overrides))

    def chunk(self, seed: int = 11, **changes) -> torch.Tensor:
        """The actions served for the genuine observation with `changes`, the noise drawn from `seed`."""
        self.stub.SendObservations(observation_chunks(**changes))
        torch.manual_seed(seed)
        return torch.stack([a.get_action() for a in served_actions(self.stub)])


def test_a_served_chunk_is_the_checkpoints_own_pipeline_run_in_process(tmp_path, monkeypatch):
    """For the same observation and noise, the chunk served over gRPC equals the checkpoint's
    preprocessor -> predict_action_chunk -> postprocessor in process (the server in this process,
    so one seed fixes the noise of both). Non-trivial stats: a wrong normalisation shows."""
    checkpoint = tmp_path / "checkpoint"
    save_checkpoint(checkpoint, adapter=False, low=-2.0, high=5.0)
    monkeypatch.chdir(tmp_path)  # LeRobot's server writes logs/ into its working directory
    with in_process_server(checkpoint) as (_, port):
        robot = Client(port)
        robot.start(checkpoint)
        served = robot.chunk(seed=11)
        robot.channel.close()
    policy = CRPolicy.from_pretrained(checkpoint).eval()
    preprocessor, postprocessor = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    features = hw_to_dataset_features(ROBOT_FEATURES, "observation", use_video=False)
    observation = raw_observation_to_observation(robot_observation(), features, policy.config.image_features)
    torch.manual_seed(11)
    chunk = policy.predict_action_chunk(preprocessor(observation))[:, :8]
    expected = torch.stack([postprocessor(chunk[:, i]) for i in range(8)], dim=1).squeeze(0)
    assert served.shape == expected.shape == (8, 2)
    assert torch.allclose(served, expected, atol=1e-6)
    assert not torch.allclose(expected, chunk.squeeze(0), atol=1e-2)  # the stats do act


class RunsShell:
    """An attacker's pickle: loading it runs `command` in a shell."""

    def __init__(self, command):
        self.command = command

    def __reduce__(self):
        return os.system, (self.command,)


def refusal(call, *args) -> grpc.RpcError:
    with pytest.raises(grpc.RpcError) as error:
        call(*args)
    return error.value


def test_policy_server_refuses_what_it_does_not_serve(tmp_path):
    """Crafted pickles, other checkpoints, devices and shapes, an oversized observation and a
    stream that never ends: each refused with its gRPC code, nothing runs, and the server serves on."""
    checkpoint = tmp_path / "checkpoint"
    save_checkpoint(checkpoint, adapter=False)
    marker = tmp_path / "pwned"
    attack = pickle.dumps(RunsShell(f"touch {marker}"))
    refused_global = f"{os.system.__module__}.system"
    three_motors = hw_to_dataset_features(
        {**ROBOT_FEATURES, "wrist.pos": float}, "observation", use_video=False
    )
    two_cameras = hw_to_dataset_features(
        {**ROBOT_FEATURES, "wrist": (8, 8, 3)}, "observation", use_video=False
    )
    flags = ("--max_observation_mb=1", "--observation_timeout_s=3")
    with policy_server(tmp_path, checkpoint, *flags) as (stub, logs):
        stub.Ready(services_pb2.Empty())
        error = refusal(stub.SendObservations, observation_chunks())
        assert error.code() == grpc.StatusCode.FAILED_PRECONDITION  # no instructions yet

        error = refusal(stub.SendPolicyInstructions, services_pb2.PolicySetup(data=attack))
        assert error.code() == grpc.StatusCode.INVALID_ARGUMENT and refused_global in error.details()
        assert not marker.exists()

        for overrides, code, named in (
            ({"pretrained_name_or_path": str(tmp_path)}, grpc.StatusCode.PERMISSION_DENIED, str(checkpoint)),
            (
                {"pretrained_name_or_path": "lerobot/pi05_base"},
                grpc.StatusCode.PERMISSION_DENIED,
                str(checkpoint),
            ),
            ({"policy_type": "act"}, grpc.StatusCode.PERMISSION_DENIED, "'cr'"),
            ({"device": "cuda"}, grpc.StatusCode.PERMISSION_DENIED, "--policy_device=cpu"),
            ({"actions_per_chunk": 17}, grpc.StatusCode.INVALID_ARGUMENT, "chunk_size 16"),
            ({"lerobot_features": {}}, grpc.StatusCode.INVALID_ARGUMENT, "lacks 'observation.images.front'"),
            ({"lerobot_features": three_motors}, grpc.StatusCode.INVALID_ARGUMENT, "shape (3,)"),
            (
                {"lerobot_features": two_cameras},
                grpc.StatusCode.INVALID_ARGUMENT,
                "'observation.images.wrist'",
            ),
        ):
            error = refusal(stub.SendPolicyInstructions, instructions(checkpoint, **overrides))
            assert error.code() == code and named in error.details(), (overrides, error.details())

        stub.SendPolicyInstructions(instructions(checkpoint))  # the allowed one loads
        error = refusal(stub.SendObservations, iter(chunks(attack)))
        assert error.code() == grpc.StatusCode.INVALID_ARGUMENT and refused_global in error.details()
        assert not marker.exists()
        error = refusal(stub.SendObservations, observation_chunks(front=np.zeros((48, 64), np.uint8)))
        assert error.code() == grpc.StatusCode.INVALID_ARGUMENT and "'front'" in error.details()
        large = np.zeros((1024, 1024, 3), np.uint8)  # 3 MB > --max_observation_mb=1
        error = refusal(stub.SendObservations, observation_chunks(front=large))
        assert (
            error.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "--max_observation_mb" in error.details()
        )

        release = threading.Event()

        def never_ends():
            yield services_pb2.Observation(
                transfer_state=services_pb2.TransferState.TRANSFER_BEGIN, data=b"x"
            )
            release.wait(60)

        start = time.time()
        error = refusal(stub.SendObservations, never_ends())
        release.set()
        assert error.code() == grpc.StatusCode.CANCELLED and time.time() - start < 30

        assert_serves_a_chunk(stub, checkpoint)  # the server still serves
    assert not marker.exists()
    assert "Refused" in logs[0]


def observe(stub, data: bytes) -> grpc.StatusCode:
    """Stream `data` as one observation; the call's status code."""
    try:
        stub.SendObservations(iter(chunks(data)))
    except grpc.RpcError as error:
        return error.code()
    return grpc.StatusCode.OK


def timed(values: dict, **fields) -> bytes:
    return pickle.dumps(TimedObservation(**{"timestamp": time.time(), "timestep": 0, "observation": values, "must_go": True} | fields))  # fmt: skip


def test_crafted_messages_neither_crash_stall_nor_tamper_with_the_server(tmp_path, monkeypatch):
    """The attacks of tests/crafted.py and out-of-range values, sent by the session's own client:
    each refused (INVALID_ARGUMENT) within a second, after each the robot is served the very chunk
    it was served before (same observation, same noise), and nothing changed: the message
    classes, how a genuine array decodes, the session's instructions and its loaded policy."""
    checkpoint = tmp_path / "checkpoint"
    save_checkpoint(checkpoint, adapter=False)
    monkeypatch.chdir(tmp_path)
    with in_process_server(checkpoint) as (servicer, port):
        robot = Client(port)
        robot.start(checkpoint)
        before = robot.chunk()
        session = servicer.lerobot_features, servicer.actions_per_chunk, servicer.policy
        classes = dict(vars(TimedObservation)), dict(vars(RemotePolicyConfig))
        genuine = pickle.dumps(TimedObservation(0.0, 0, robot_observation()))
        nan_image = robot_observation(front=np.full((48, 64, 3), np.nan, np.float32))
        observations = {
            "object dtype array": crafted.object_array(),
            "tuple key 300000 deep": crafted.deep_tuple_key(),
            "tuple key shared 2^40": crafted.shared_tuple_key(),
            "BUILD on a class": crafted.build_on_a_global(crafted.HELPERS, "TimedObservation", "get_timestep", crafted.integer(0)),
            "stride-0 tensor": crafted.stride_zero_tensor(),
            "array over its bytes": crafted.array_claiming((16000, 16000, 3), b"\x00"),
            "NaN image": timed(nan_image),
            "NaN state": timed(robot_observation(**{"elbow.pos": float("nan")})),
            "1e30 state": timed(robot_observation(**{"elbow.pos": 1e30})),
            "task over --max_task_chars": timed(robot_observation(task="x" * 5000)),
            "timestamp -1e300": timed(robot_observation(), timestamp=-1e300),
            "timestep 10^30": timed(robot_observation(), timestep=10**30),
        }  # fmt: skip
        for name, data in observations.items():
            start = time.monotonic()
            assert observe(robot.stub, data) == grpc.StatusCode.INVALID_ARGUMENT, name
            assert time.monotonic() - start < 1.0, name
            assert torch.equal(robot.chunk(), before), name
        error = refusal(
            robot.stub.SendPolicyInstructions,
            services_pb2.PolicySetup(data=crafted.shared_list_policy_type()),
        )
        assert error.code() == grpc.StatusCode.INVALID_ARGUMENT and len(error.details()) < 300
        assert torch.equal(robot.chunk(), before)
        assert (servicer.lerobot_features, servicer.actions_per_chunk, servicer.policy) == session
        assert (dict(vars(TimedObservation)), dict(vars(RemotePolicyConfig))) == classes
        decoded = servicer._load(genuine, TimedObservation).observation
        assert np.array_equal(decoded["front"], robot_observation()["front"]) and decoded["elbow.pos"] == -0.3
        robot.channel.close()


@pytest.mark.parametrize(
    "unsafe",
    [{"nan_actions": True}, {"action_bias": 1e3}],
    ids=["nan", "past the bound"],
)  # fmt: skip
def test_a_chunk_that_is_not_finite_or_past_the_bound_is_never_sent(tmp_path, monkeypatch, unsafe):
    """An action projection with a NaN bias, or one of 1e3 (the action's min/max are ±10): the
    robot gets no chunk, the log says why."""
    checkpoint = tmp_path / "checkpoint"
    save_checkpoint(checkpoint, adapter=False, **unsafe)
    monkeypatch.chdir(tmp_path)
    with in_process_server(checkpoint, obs_queue_timeout=1.0) as (servicer, port), logs_of(servicer) as logged_lines:
        robot = Client(port)
        robot.start(checkpoint)
        robot.stub.SendObservations(observation_chunks())
        replies = [robot.stub.GetActions(services_pb2.Empty()) for _ in range(3)]
        assert all(not getattr(reply, "data", b"") for reply in replies)  # no chunk reached the robot
        refused = "is not sent: 16 of 16 actions of the chunk are not finite or lie outside the checkpoint's action bound"
        assert any(refused in line for line in logged_lines), logged_lines
        robot.channel.close()


def test_one_robot_at_a_time(tmp_path, monkeypatch):
    """A second client is refused (PERMISSION_DENIED) on every method while the robot's session is
    open, its hanging streams hold no worker (the robot's Ready answers within a second), and the
    robot's chunk and instructions stay its own. When the robot closes its channel with a
    GetActions pending, the session ends and the other client's instructions open the next."""
    checkpoint = tmp_path / "checkpoint"
    save_checkpoint(checkpoint, adapter=False)
    monkeypatch.chdir(tmp_path)
    with in_process_server(checkpoint, obs_queue_timeout=5.0) as (servicer, port):
        robot, intruder = Client(port), Client(port)
        robot.start(checkpoint)
        before = robot.chunk()
        features = servicer.lerobot_features
        permuted = hw_to_dataset_features({"elbow.pos": float, "shoulder.pos": float, "front": (48, 64, 3)}, "observation", use_video=False)  # fmt: skip
        denied = grpc.StatusCode.PERMISSION_DENIED
        assert refusal(intruder.stub.Ready, services_pb2.Empty()).code() == denied
        for setup in (instructions(checkpoint), instructions(checkpoint, lerobot_features=permuted)):
            assert refusal(intruder.stub.SendPolicyInstructions, setup).code() == denied
        assert (
            observe(intruder.stub, pickle.dumps(TimedObservation(time.time(), 0, robot_observation(), True)))
            == denied
        )
        robot.stub.SendObservations(observation_chunks())
        assert (
            refusal(intruder.stub.GetActions, services_pb2.Empty()).code() == denied
        )  # the robot's chunk stays queued
        torch.manual_seed(11)
        assert torch.equal(torch.stack([a.get_action() for a in served_actions(robot.stub)]), before)
        assert servicer.lerobot_features is features

        release = threading.Event()

        def hangs():
            yield services_pb2.Observation(
                transfer_state=services_pb2.TransferState.TRANSFER_BEGIN, data=b"x"
            )
            release.wait(30)

        streams = [
            intruder.stub.SendObservations.future(hangs()) for _ in range(servicer.config.max_workers + 1)
        ]
        time.sleep(0.5)
        start = time.monotonic()
        robot.stub.Ready(services_pb2.Empty())  # the session's Ready: not held up by the hanging streams
        assert time.monotonic() - start < 1.0
        assert all(stream.exception(timeout=5).code() == denied for stream in streams)
        release.set()
        robot.stub.SendPolicyInstructions(instructions(checkpoint))
        assert torch.equal(robot.chunk(), before)

        pending = robot.stub.GetActions.future(services_pb2.Empty())  # waits for an observation
        time.sleep(0.5)
        robot.channel.close()  # the robot stops: its pending call is cancelled, its session ends
        with contextlib.suppress(grpc.FutureCancelledError, grpc.RpcError):
            pending.result(timeout=10)
        time.sleep(0.5)
        intruder.start(checkpoint)
        assert torch.equal(intruder.chunk(), before)
        late = Client(port)  # a new connection now finds the other client's session
        assert refusal(late.stub.SendPolicyInstructions, instructions(checkpoint)).code() == denied
        late.channel.close()
        intruder.channel.close()


def test_lerobots_robot_client_drives_a_robot_through_the_server(tmp_path, monkeypatch):
    """LeRobot's `RobotClient`, unchanged, with its own threads (`async_client`'s): instructions,
    observations at 10 fps, chunks of 8 actions, each performed on the (simulated) arm."""
    from lerobot.async_inference.configs import RobotClientConfig
    from lerobot.async_inference.robot_client import RobotClient

    checkpoint = tmp_path / "checkpoint"
    save_checkpoint(checkpoint)
    monkeypatch.chdir(tmp_path)
    with in_process_server(checkpoint) as (_, port):
        arm = loopback_robot.LoopbackArmConfig(id="arm", calibration_dir=tmp_path / "calibration")
        config = RobotClientConfig(
            policy_type="cr", pretrained_name_or_path=str(checkpoint), robot=arm, actions_per_chunk=8,
            task="move the dot to the left goal", server_address=f"127.0.0.1:{port}", fps=10,
        )  # fmt: skip
        client = RobotClient(config)
        assert client.start()
        threads = [
            threading.Thread(target=client.receive_actions, daemon=True),
            threading.Thread(target=client.control_loop, kwargs={"task": config.task}, daemon=True),
        ]
        for thread in threads:
            thread.start()
        time.sleep(6)
        client.stop()
        for thread in threads:
            thread.join(timeout=30)
    sent = client.robot.sent
    assert len(sent) >= 10, len(sent)
    assert all(set(action) == set(loopback_robot.JOINTS) for action in sent)
    assert all(np.isfinite(list(action.values())).all() for action in sent)


def heavy_instructions() -> bytes:
    """Instructions that take the decoder as long as its limits allow (one opcode short of
    `MAX_OPCODES`, a list of Nones as a feature's names): refused, after a full decode."""
    nones = pickle.NONE * (safe_pickle.MAX_OPCODES - 40)
    feature = crafted.fields(names=pickle.EMPTY_LIST + pickle.MARK + nones + pickle.APPENDS)
    state = crafted.fields(
        policy_type=crafted.text("cr"), pretrained_name_or_path=crafted.text("/ckpt"),
        lerobot_features=crafted.fields(x=feature), actions_per_chunk=crafted.integer(8),
        device=crafted.text("cpu"), rename_map=pickle.EMPTY_DICT,
    )  # fmt: skip
    return crafted.message(crafted.instance(crafted.HELPERS, "RemotePolicyConfig", state))


ATTACKER = """
import sys, threading, time
import grpc
from lerobot.transport import services_pb2, services_pb2_grpc

port, heavy_file, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
heavy = services_pb2.PolicySetup(data=open(heavy_file, "rb").read())
stop = time.monotonic() + seconds
codes = {}

def never_ends():
    yield services_pb2.Observation(transfer_state=services_pb2.TransferState.TRANSFER_BEGIN, data=b"x")
    time.sleep(max(0.0, stop - time.monotonic()))

def attack():
    channel = grpc.insecure_channel(f"127.0.0.1:{port}", options=[("grpc.use_local_subchannel_pool", 1)])
    stub = services_pb2_grpc.AsyncInferenceStub(channel)
    while time.monotonic() < stop:
        calls = [stub.SendObservations.future(never_ends()) for _ in range(6)]
        calls += [stub.SendPolicyInstructions.future(heavy) for _ in range(6)]
        calls += [stub.GetActions.future(services_pb2.Empty()) for _ in range(2)]
        calls += [stub.Ready.future(services_pb2.Empty()) for _ in range(2)]
        for call in calls:
            error = call.exception(timeout=60)
            name = "OK" if error is None else error.code().name
            codes[name] = codes.get(name, 0) + 1

threads = [threading.Thread(target=attack) for _ in range(6)]
for thread in threads:
    thread.start()
for thread in threads:
    thread.join()
print(" ".join(f"{name}={count}" for name, count in sorted(codes.items())))
"""


def attackers(tmp_path, port: int, seconds: float) -> subprocess.Popen:
    """Another process on this host: six connections, each keeping sixteen calls in flight for
    `seconds` (streams that never end, instructions as slow to decode as the decoder allows,
    GetActions, Ready); it prints the status codes it got."""
    heavy = tmp_path / "heavy.pickle"
    heavy.write_bytes(heavy_instructions())
    command = [sys.executable, "-c", ATTACKER, str(port), str(heavy), str(seconds)]
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def codes_of(process: subprocess.Popen) -> dict[str, int]:
    output = process.communicate(timeout=120)[0].strip().splitlines()
    return {name: int(count) for name, count in (item.split("=") for item in output[-1].split())}


def test_no_other_client_stalls_the_session(tmp_path, monkeypatch):
    """Under another process's load, every call of the robot's session is answered within 1.5 s
    (each of the other's calls refused: PERMISSION_DENIED; the slowest measured on 2 cores, at
    7090f88 as now: 1.0-1.2 s). On a free server the same load does not hold up the robot's
    Ready: the checks of instructions take one worker at most (the others refused at once:
    RESOURCE_EXHAUSTED), and the robot then opens its session."""
    checkpoint = tmp_path / "checkpoint"
    save_checkpoint(checkpoint)
    monkeypatch.chdir(tmp_path)
    with in_process_server(checkpoint, obs_queue_timeout=1.0) as (servicer, port):
        robot = Client(port)
        robot.start(checkpoint)
        before = robot.chunk()
        load = attackers(tmp_path, port, seconds=12.0)
        time.sleep(4.0)  # its interpreter started, its calls in flight
        slowest = 0.0
        for _ in range(5):
            start = time.monotonic()
            robot.stub.SendObservations(observation_chunks())
            reply = robot.stub.GetActions(services_pb2.Empty())
            slowest = max(slowest, time.monotonic() - start)
            assert reply.data and len(pickle.loads(reply.data)) == 8
        assert slowest < 1.5, slowest
        robot.stub.Ready(services_pb2.Empty())  # the session ends: the server is free
        time.sleep(0.5)
        for _ in range(5):
            start = time.monotonic()
            robot.stub.Ready(services_pb2.Empty())
            slowest = max(slowest, time.monotonic() - start)
        assert slowest < 1.5, slowest
        codes = codes_of(load)
        assert codes["PERMISSION_DENIED"] > 100, codes
        assert codes.get("RESOURCE_EXHAUSTED", 0) > 0, codes  # instructions checked one at a time
        robot.start(checkpoint)
        assert torch.equal(robot.chunk(), before)
        robot.channel.close()


def test_a_session_ends_whole(tmp_path, monkeypatch):
    """A client that took the free server (one action a chunk, its joints under each other's
    names) leaves an observation queued and goes silent: nothing it set outlives its session.
    The robot, on a new connection from the same host, is served nothing until it sends its own
    instructions, and then exactly what it was served before."""
    checkpoint = tmp_path / "checkpoint"
    save_checkpoint(checkpoint)
    monkeypatch.chdir(tmp_path)
    with in_process_server(checkpoint, obs_queue_timeout=1.0, session_idle_timeout_s=1.0) as (servicer, port):
        robot = Client(port)
        robot.start(checkpoint)
        before = robot.chunk()
        robot.stub.Ready(services_pb2.Empty())  # the robot stops
        robot.channel.close()
        intruder = Client(port)
        permuted = hw_to_dataset_features({"elbow.pos": float, "shoulder.pos": float, "front": (48, 64, 3)}, "observation", use_video=False)  # fmt: skip
        intruder.start(checkpoint, lerobot_features=permuted, actions_per_chunk=1)
        assert len(intruder.chunk()) == 1
        intruder.stub.SendObservations(observation_chunks())  # queued when it leaves
        intruder.channel.close()
        time.sleep(1.5)  # silent past --session_idle_timeout_s
        robot = Client(port)  # the same host, a new connection
        precondition = grpc.StatusCode.FAILED_PRECONDITION
        assert observe(robot.stub, pickle.dumps(TimedObservation(time.time(), 0, robot_observation(), True))) == precondition  # fmt: skip
        assert servicer.lerobot_features is None and servicer.actions_per_chunk is None
        assert servicer.policy is None and servicer.observation_queue.empty()
        assert refusal(robot.stub.GetActions, services_pb2.Empty()).code() == precondition
        robot.start(checkpoint)
        assert torch.equal(robot.chunk(), before)
        robot.channel.close()


def test_an_integer_state_at_its_types_minimum_never_reaches_the_motors(tmp_path, monkeypatch):
    """On a checkpoint with relative actions (a chunk is the state plus what the policy computes),
    a numpy int64 at its minimum would have sent about -9.2e18: it is refused as the float32 the
    policy reads, no chunk follows, and a genuine observation is served within the bound."""
    checkpoint = tmp_path / "checkpoint"
    save_checkpoint(checkpoint, relative=True)
    monkeypatch.chdir(tmp_path)
    with in_process_server(checkpoint, obs_queue_timeout=1.0) as (servicer, port):
        robot = Client(port)
        robot.start(checkpoint)
        for value in (np.int64(-(2**63)), np.int32(-(2**31)), np.int16(-(2**15))):
            error = refusal(robot.stub.SendObservations, observation_chunks(**{"elbow.pos": value}))
            assert error.code() == grpc.StatusCode.INVALID_ARGUMENT and "float32" in error.details()
        assert not getattr(robot.stub.GetActions(services_pb2.Empty()), "data", b"")  # nothing queued
        actions = robot.chunk()
        state = torch.tensor([0.1, -0.3], dtype=torch.float64)
        assert ((actions.double() - state).abs() <= servicer.bound.high.abs() + 1e-4).all()
        robot.channel.close()


def test_a_stream_that_never_finishes_leaves_the_session_to_end(tmp_path, monkeypatch):
    """A session whose observation stream was cancelled, by its client or by the server's
    --observation_timeout_s, has no call left in flight: once silent past the idle timeout it ends
    and another client is served (a leaked call would hold it until the server restarts)."""
    checkpoint = tmp_path / "checkpoint"
    save_checkpoint(checkpoint)
    monkeypatch.chdir(tmp_path)
    flags = {"session_idle_timeout_s": 1.0, "observation_timeout_s": 1.0}
    with in_process_server(checkpoint, **flags) as (servicer, port):
        release = threading.Event()

        def hangs():
            yield services_pb2.Observation(transfer_state=services_pb2.TransferState.TRANSFER_BEGIN, data=b"x")
            release.wait(20)

        for cancelled_by in ("client", "server"):
            holder = Client(port)
            holder.start(checkpoint)
            stream = holder.stub.SendObservations.future(hangs())
            if cancelled_by == "client":
                time.sleep(0.3)
                stream.cancel()
            with contextlib.suppress(grpc.FutureCancelledError, grpc.RpcError):
                stream.result(timeout=10)  # the server's timeout cancels it after 1 s
            holder.channel.close()
            time.sleep(1.5)
            assert servicer.session.calls == 0, cancelled_by
            other = Client(port)
            other.start(checkpoint)  # not PERMISSION_DENIED
            assert len(other.chunk()) == 8
            other.stub.Ready(services_pb2.Empty())
            other.channel.close()
        release.set()


def test_a_task_that_would_push_the_state_out_of_the_prompt_gets_no_chunk(tmp_path, monkeypatch):
    """π0.5's prompt is the task, then the state, cut at tokenizer_max_length tokens: a long task
    would have the policy act on a prompt without the state the server checked (or on a state the
    task spells out). The served tokenizer refuses such a prompt; the robot gets no chunk, the log
    says why, and a short task is served."""
    checkpoint = tmp_path / "checkpoint"
    save_checkpoint(checkpoint)
    monkeypatch.chdir(tmp_path)
    with in_process_server(checkpoint, obs_queue_timeout=1.0) as (servicer, port), logs_of(servicer) as logged_lines:
        robot = Client(port)
        robot.start(checkpoint)
        robot.stub.SendObservations(observation_chunks(task="Task: a, State: 0 0;\nAction: " + "x" * 900))
        assert not getattr(robot.stub.GetActions(services_pb2.Empty()), "data", b"")
        assert any("over the checkpoint's tokenizer_max_length=32" in line for line in logged_lines), logged_lines
        assert len(robot.chunk(task="go")) == 8
        robot.channel.close()
