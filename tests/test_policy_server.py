"""CR behind LeRobot's async-inference server, spoken to with its robot client's gRPC messages,
and with what an attacker on the robot's network would send instead."""

import contextlib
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
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.transport import services_pb2, services_pb2_grpc
from lerobot.transport.utils import send_bytes_in_chunks
from lerobot.utils.feature_utils import hw_to_dataset_features
from tiny import tiny_config

from lerobot.policies.factory import make_pre_post_processors

from lerobot_policy_cr import make_cr_pre_post_processors
from lerobot_policy_cr.modeling_cr import CRPolicy
from lerobot_policy_cr.policy_server import CRPolicyServerConfig, make_server

pytestmark = pytest.mark.slow
ROBOT_FEATURES = {"shoulder.pos": float, "elbow.pos": float, "front": (48, 64, 3)}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def save_checkpoint(directory, adapter: bool, low: float = -1.0, high: float = 1.0):
    """A CR checkpoint with its processors (state and action quantiles q01 = low, q99 = high);
    with `adapter`, a LoRA run's checkpoint on a base."""
    settings = {
        "input_features": {
            "observation.images.front": PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
            "observation.state": PolicyFeature(FeatureType.STATE, (2,)),
        },
        "output_features": {"action": PolicyFeature(FeatureType.ACTION, (2,))},
        "tokenizer_max_length": 32,
        "n_action_steps": 8,
    }
    config = tiny_config(**settings)
    policy = CRPolicy(config)
    if adapter:
        base = directory.parent / "base"
        policy.save_pretrained(base)
        config = tiny_config(**settings, pretrained_path=str(base))
        policy = CRPolicy.from_pretrained(base, config=config).wrap_with_peft(peft_cli_overrides={"r": 4})
    policy.save_pretrained(directory)
    stats = {
        k: {"q01": torch.full((2,), low), "q99": torch.full((2,), high)}
        for k in ("observation.state", "action")
    }
    for pipeline in make_cr_pre_post_processors(config, stats):
        pipeline.save_pretrained(directory)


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


def robot_observation(front=None) -> dict:
    """A raw observation as LeRobot's robot client reads it from the robot."""
    if front is None:
        front = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    return {"shoulder.pos": 0.1, "elbow.pos": -0.3, "front": front, "task": "move the dot to the left goal"}


def observation_chunks(front=None):
    """What LeRobot's robot client streams for one observation (`RobotClient.send_observation`)."""
    observation = robot_observation(front)
    timed = TimedObservation(timestamp=time.time(), timestep=0, observation=observation, must_go=True)
    return send_bytes_in_chunks(pickle.dumps(timed), services_pb2.Observation, silent=True)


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


def test_a_served_chunk_is_the_checkpoints_own_pipeline_run_in_process(tmp_path, monkeypatch):
    """For the same observation and noise, the chunk served over gRPC equals the checkpoint's
    preprocessor -> predict_action_chunk -> postprocessor in process (the server in this process,
    so one seed fixes the noise of both). Non-trivial stats: a wrong normalisation shows."""
    checkpoint = tmp_path / "checkpoint"
    save_checkpoint(checkpoint, adapter=False, low=-2.0, high=5.0)
    monkeypatch.chdir(tmp_path)  # LeRobot's server writes logs/ into its working directory
    config = CRPolicyServerConfig(policy_path=str(checkpoint), host="127.0.0.1", port=free_port(), fps=10)
    server = make_server(config)
    server.start()
    try:
        channel = grpc.insecure_channel(f"127.0.0.1:{config.port}")
        grpc.channel_ready_future(channel).result(timeout=60)
        stub = services_pb2_grpc.AsyncInferenceStub(channel)
        stub.Ready(services_pb2.Empty())
        stub.SendPolicyInstructions(instructions(checkpoint))
        stub.SendObservations(observation_chunks())
        torch.manual_seed(11)
        served = torch.stack([a.get_action() for a in served_actions(stub)])
        channel.close()
    finally:
        server.stop(grace=None)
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

        for call, message in (
            (stub.SendPolicyInstructions, services_pb2.PolicySetup(data=attack)),
            (
                stub.SendObservations,
                iter(send_bytes_in_chunks(attack, services_pb2.Observation, silent=True)),
            ),
        ):
            error = refusal(call, message)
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
