"""Serve CR with LeRobot's async-inference policy server, safe on a robot's network.

    python -m lerobot_policy_cr.policy_server --policy_path=<cr checkpoint> --device=cuda --port=8080 --fps=30

LeRobot's robot client then connects unchanged: `--policy_type=cr --pretrained_name_or_path=<the
same checkpoint> --policy_device=<the same device>`. LeRobot's own `lerobot.async_inference.
policy_server` imports no plugin, loads whatever checkpoint a client names and unpickles what
clients send, so a crafted pickle runs a shell command on it. This entry point runs LeRobot's
`PolicyServer` and changes only what is deserialised and what is loaded:
- every message goes through `safe_pickle.loads` (only the types the robot client sends); a
  refusal is a gRPC INVALID_ARGUMENT naming the refused global, and the server keeps serving;
- the server decides what it serves (`--policy_path`, `--device`): a client asking for another
  checkpoint, policy type or device is refused (PERMISSION_DENIED); its features and actions per
  chunk are checked against the checkpoint (INVALID_ARGUMENT);
- an observation stream is bounded in size (`--max_observation_mb`) and time
  (`--observation_timeout_s`).
LeRobot's instructions handler then runs as it is, on bytes this server pickled from the checked
`RemotePolicyConfig`; a checked observation goes straight to LeRobot's queue (`_enqueue_observation`).
It binds loopback (`localhost`) unless `--host` says otherwise: no authentication and no
encryption, so anyone who reaches the port can drive the policy (README, "Serve").
"""

import ipaddress
import math
import pickle  # only to re-serialise a checked RemotePolicyConfig for LeRobot's handler; never to load
import threading
from concurrent import futures
from dataclasses import dataclass, field
from numbers import Real

import draccus
import grpc
import numpy as np
import torch
from lerobot.async_inference import constants
from lerobot.async_inference.configs import PolicyServerConfig
from lerobot.async_inference.helpers import RemotePolicyConfig, TimedObservation
from lerobot.async_inference.policy_server import PolicyServer
from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType
from lerobot.transport import services_pb2, services_pb2_grpc
from lerobot.transport.utils import MAX_MESSAGE_SIZE

import lerobot_policy_cr  # noqa: F401  registers the cr config and processor steps
from lerobot_policy_cr import safe_pickle

TransferState = services_pb2.TransferState
IMAGE_PREFIX = "observation.images."


@dataclass
class CRPolicyServerConfig(PolicyServerConfig):
    policy_path: str = field(
        default="",
        metadata={"help": "the CR checkpoint served (local dir or Hub repo id); clients must name it"},
    )
    device: str = field(
        default="cpu", metadata={"help": "the device the policy runs on; clients must ask for it"}
    )
    max_observation_mb: float = field(default=64.0, metadata={"help": "largest pickled observation accepted"})
    observation_timeout_s: float = field(
        default=10.0, metadata={"help": "an observation stream still open after this long is cancelled"}
    )

    def __post_init__(self):
        super().__post_init__()
        if not self.policy_path:
            raise ValueError(
                "--policy_path is required: the CR checkpoint this server serves (clients cannot choose one)"
            )
        if self.max_observation_mb <= 0 or self.observation_timeout_s <= 0:
            raise ValueError("--max_observation_mb and --observation_timeout_s must be positive")


class Refused(Exception):
    def __init__(self, code: grpc.StatusCode, message: str):
        self.code, self.message = code, message
        super().__init__(message)


def register_cr() -> None:
    if "cr" not in constants.SUPPORTED_POLICIES:
        constants.SUPPORTED_POLICIES.append("cr")


def is_loopback(host: str) -> bool:
    try:
        return host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_instructions(specs: RemotePolicyConfig, config: CRPolicyServerConfig, served: PreTrainedConfig):
    """Refuse a client's `RemotePolicyConfig` unless it asks for what this server serves."""
    denied = grpc.StatusCode.PERMISSION_DENIED
    if specs.policy_type != "cr":
        raise Refused(denied, f"policy_type {specs.policy_type!r}: this server serves only 'cr'")
    if specs.pretrained_name_or_path != config.policy_path:
        raise Refused(
            denied,
            f"pretrained_name_or_path {specs.pretrained_name_or_path!r} is not served here: "
            f"start the client with --pretrained_name_or_path={config.policy_path}",
        )
    if specs.device != config.device:
        raise Refused(
            denied,
            f"device {specs.device!r}: this server runs on {config.device!r}; pass --policy_device={config.device}",
        )
    invalid = grpc.StatusCode.INVALID_ARGUMENT
    chunk = specs.actions_per_chunk
    if type(chunk) is not int or not 1 <= chunk <= served.chunk_size:
        raise Refused(
            invalid,
            f"actions_per_chunk {chunk!r}: an int from 1 to the policy's chunk_size {served.chunk_size}",
        )
    renames = specs.rename_map
    if not isinstance(renames, dict) or not all(
        isinstance(k, str) and isinstance(v, str) for k, v in renames.items()
    ):
        raise Refused(invalid, "rename_map must map str to str")
    features = specs.lerobot_features
    if not isinstance(features, dict) or not all(
        isinstance(key, str) and well_formed_feature(feature) for key, feature in features.items()
    ):
        raise Refused(
            invalid, "lerobot_features must be hw_to_dataset_features' dict {key: {dtype, shape, names}}"
        )
    sent = {renames.get(key, key): feature for key, feature in features.items()}
    for key, wanted in served.input_features.items():
        if key not in sent:
            raise Refused(invalid, f"lerobot_features lacks {key!r}, an input of the served policy")
        if wanted.type is FeatureType.STATE and tuple(sent[key]["shape"]) != tuple(wanted.shape):
            raise Refused(
                invalid, f"{key} has shape {sent[key]['shape']}; the served policy reads {wanted.shape}"
            )
    cameras = sorted(served.image_features)
    for key, feature in features.items():  # LeRobot resizes each sent camera to the policy's own
        if feature["dtype"] in ("image", "video") and key not in cameras:
            raise Refused(
                invalid, f"lerobot_features has {key!r}, which the served policy does not read ({cameras})"
            )


def well_formed_feature(feature) -> bool:
    if not isinstance(feature, dict) or not isinstance(feature.get("dtype"), str):
        return False
    shape, names = feature.get("shape"), feature.get("names")
    return (
        isinstance(shape, tuple | list)
        and all(type(n) is int and n > 0 for n in shape)
        and (names is None or isinstance(names, list) and all(isinstance(n, str) for n in names))
    )


def check_observation(observation: TimedObservation, features: dict[str, dict] | None) -> None:
    """Refuse a `TimedObservation` that LeRobot's handlers could not read against the client's
    declared features (`lerobot_features`): numbers where the state's names are, arrays of the
    declared shape where the cameras are."""
    if features is None:
        raise Refused(grpc.StatusCode.FAILED_PRECONDITION, "send policy instructions before observations")
    invalid = grpc.StatusCode.INVALID_ARGUMENT
    if not (isinstance(observation.timestamp, Real) and math.isfinite(observation.timestamp)):
        raise Refused(invalid, "timestamp must be a finite number")
    if (
        type(observation.timestep) is not int
        or observation.timestep < 0
        or type(observation.must_go) is not bool
    ):
        raise Refused(invalid, "timestep must be an int >= 0 and must_go a bool")
    values = observation.observation
    if not isinstance(values, dict) or not all(isinstance(key, str) for key in values):
        raise Refused(invalid, "observation must be a dict with str keys")
    if "task" in values and not isinstance(values["task"], str):
        raise Refused(invalid, "observation['task'] must be a str")
    for key, feature in features.items():
        if feature["dtype"] in ("image", "video"):
            camera = key.removeprefix(IMAGE_PREFIX)
            image = values.get(camera)
            if not isinstance(image, np.ndarray | torch.Tensor) or tuple(image.shape) != tuple(
                feature["shape"]
            ):
                raise Refused(
                    invalid, f"observation[{camera!r}] must be an array of shape {tuple(feature['shape'])}"
                )
        elif feature["dtype"] == "float32" and len(feature["shape"]) == 1:
            for name in feature["names"] or ():
                if not isinstance(values.get(name), Real | np.number) or isinstance(values.get(name), bool):
                    raise Refused(invalid, f"observation[{name!r}] must be a number ({key})")


class CRPolicyServer(PolicyServer):
    """LeRobot's `PolicyServer` behind an allow-listed unpickler and the server's own checkpoint."""

    def __init__(self, config: CRPolicyServerConfig):
        super().__init__(config)
        self.served = PreTrainedConfig.from_pretrained(config.policy_path)
        if self.served.type != "cr":
            raise ValueError(
                f"--policy_path={config.policy_path} holds a {self.served.type!r} policy, not 'cr'"
            )

    def _refuse(self, context, refused: Refused):
        self.logger.warning(f"Refused {context.peer()}: {refused.message}")
        context.abort(refused.code, refused.message)

    def _load(self, data: bytes, expected: type):
        try:
            return safe_pickle.loads(data, expected)
        except Exception as error:  # noqa: BLE001  a client's bytes: whatever they make the unpickler raise
            raise Refused(grpc.StatusCode.INVALID_ARGUMENT, str(error)) from None

    def SendPolicyInstructions(self, request, context):
        try:
            specs = self._load(request.data, RemotePolicyConfig)
            check_instructions(specs, self.config, self.served)
        except Refused as refused:
            self._refuse(context, refused)
        return super().SendPolicyInstructions(services_pb2.PolicySetup(data=pickle.dumps(specs)), context)

    def SendObservations(self, request_iterator, context):
        """LeRobot's handler, minus its plain `pickle.loads` (and the FPS figures it only logs):
        the checked observation goes to LeRobot's `_enqueue_observation` directly."""
        try:
            observation = self._load(self._receive(request_iterator, context), TimedObservation)
            check_observation(observation, self.lerobot_features)
        except Refused as refused:
            self._refuse(context, refused)
        self._enqueue_observation(observation)
        return services_pb2.Empty()

    def _receive(self, request_iterator, context) -> bytes:
        """The bytes of one chunked observation; refused past `max_observation_mb`, and the stream
        cancelled if it is still open after `observation_timeout_s`."""
        limit = int(self.config.max_observation_mb * 2**20)
        timer = threading.Timer(self.config.observation_timeout_s, context.cancel)
        timer.start()
        buffer = bytearray()
        try:
            for message in request_iterator:
                if message.transfer_state == TransferState.TRANSFER_BEGIN:
                    buffer.clear()
                buffer += message.data
                if len(buffer) > limit:
                    raise Refused(
                        grpc.StatusCode.RESOURCE_EXHAUSTED,
                        f"observation over {self.config.max_observation_mb} MB (the server's --max_observation_mb)",
                    )
                if message.transfer_state == TransferState.TRANSFER_END:
                    return bytes(buffer)
        finally:
            timer.cancel()
        raise Refused(
            grpc.StatusCode.DEADLINE_EXCEEDED
            if not context.is_active()
            else grpc.StatusCode.INVALID_ARGUMENT,
            "observation stream ended before its TRANSFER_END chunk",
        )


def make_server(config: CRPolicyServerConfig) -> grpc.Server:
    """LeRobot's server set-up with `CRPolicyServer` and the message size LeRobot's client sends,
    bound to config.host:config.port (not yet started)."""
    register_cr()
    servicer = CRPolicyServer(config)
    if not is_loopback(config.host):
        servicer.logger.warning(
            f"Binding {config.host}:{config.port}: no authentication, no encryption. Anyone who reaches "
            "the port can stream observations and read actions (no code runs from their bytes)."
        )
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=4),
        # so_reuseport off: a port another process holds is an error, not a port two servers share.
        options=[("grpc.max_receive_message_length", MAX_MESSAGE_SIZE), ("grpc.so_reuseport", 0)],
    )
    services_pb2_grpc.add_AsyncInferenceServicer_to_server(servicer, server)
    server.add_insecure_port(f"{config.host}:{config.port}")
    servicer.logger.info(
        f"CR PolicyServer serving {config.policy_path} on {config.device} at {config.host}:{config.port}"
    )
    return server


@draccus.wrap()
def serve(config: CRPolicyServerConfig) -> None:
    """`python -m lerobot_policy_cr.policy_server`: serve until stopped."""
    server = make_server(config)
    server.start()
    server.wait_for_termination()


if __name__ == "__main__":
    serve()
