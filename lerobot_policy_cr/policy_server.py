"""Serve CR with LeRobot's async-inference policy server, safe on a robot's network.

    python -m lerobot_policy_cr.policy_server --policy_path=<cr checkpoint> --device=cuda --port=8080 --fps=30

LeRobot's robot client then connects unchanged: `--policy_type=cr --pretrained_name_or_path=<the
same checkpoint> --policy_device=<the same device>`. LeRobot's own `lerobot.async_inference.
policy_server` imports no plugin, loads whatever checkpoint a client names, unpickles what clients
send and serves whoever asks. This entry point runs LeRobot's `PolicyServer` and changes what it
reads, whom it serves and what it sends:
- every message is decoded by `safe_pickle.loads` (nothing in it is executed) and checked against
  the served checkpoint (`server_checks.py`): the checkpoint, policy type and device are the
  server's (`--policy_path`, `--device`), each camera has the checkpoint's shape and holds uint8
  or floats in [0, 1], the state is finite and within `--max_abs_state`, the task has at most
  `--max_task_chars`; a refusal is a gRPC error naming the field, never its value, and the server
  serves on;
- one robot at a time (`Session`): the first client whose instructions pass opens a session bound
  to its connection; other clients are refused (PERMISSION_DENIED) until it sends Ready again, its
  pending GetActions is cancelled (its channel closed) or it is silent for
  `--session_idle_timeout_s`. A session that closed or went silent is taken back by a new
  connection from the same host (a robot whose channel reconnected) without new instructions;
- an observation stream is bounded in size (`--max_observation_mb`) and time
  (`--observation_timeout_s`), and another client's streams are refused before they are read, so
  no client holds one of the `--max_workers` threads the session's Ready needs;
- a chunk whose actions are not all finite is logged and not sent.
LeRobot's instructions handler then runs as it is, on bytes this server pickled from the checked
`RemotePolicyConfig`; a checked observation goes straight to LeRobot's queue (`_enqueue_observation`).
It binds loopback (`localhost`) unless `--host` says otherwise. Without changing LeRobot's client
there is no authentication and no encryption: clients are told apart by their connection only, so
anyone who reaches the port first can drive the policy (README, "Serve").
"""

import ipaddress
import pickle  # only to re-serialise a checked RemotePolicyConfig for LeRobot's handler; never to load
import threading
import time
from concurrent import futures
from dataclasses import dataclass, field

import draccus
import grpc
from lerobot.async_inference import constants
from lerobot.async_inference.configs import PolicyServerConfig
from lerobot.async_inference.helpers import RemotePolicyConfig, TimedObservation
from lerobot.async_inference.policy_server import PolicyServer
from lerobot.configs.policies import PreTrainedConfig
from lerobot.transport import services_pb2, services_pb2_grpc
from lerobot.transport.utils import MAX_MESSAGE_SIZE

import lerobot_policy_cr  # noqa: F401  registers the cr config and processor steps
from lerobot_policy_cr import safe_pickle
from lerobot_policy_cr.server_checks import Refused, check_chunk, check_instructions, check_observation

TransferState = services_pb2.TransferState
READY, INSTRUCTIONS, OBSERVATION, ACTIONS = (
    "Ready",
    "SendPolicyInstructions",
    "SendObservations",
    "GetActions",
)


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
    session_idle_timeout_s: float = field(
        default=10.0, metadata={"help": "a session silent this long ends: another client may open one"}
    )
    max_workers: int = field(default=4, metadata={"help": "threads serving requests"})
    max_task_chars: int = field(default=1000, metadata={"help": "longest task string accepted"})
    max_abs_state: float = field(default=1e4, metadata={"help": "largest |value| of a state entry accepted"})

    def __post_init__(self):
        super().__post_init__()
        if not self.policy_path:
            raise ValueError(
                "--policy_path is required: the CR checkpoint this server serves (clients cannot choose one)"
            )
        positive = ("max_observation_mb", "observation_timeout_s", "session_idle_timeout_s", "max_workers",
                    "max_task_chars", "max_abs_state")  # fmt: skip
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"--{name} must be positive")


def register_cr() -> None:
    if "cr" not in constants.SUPPORTED_POLICIES:
        constants.SUPPORTED_POLICIES.append("cr")


def is_loopback(host: str) -> bool:
    try:
        return host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def host_of(peer: str) -> str:
    """gRPC's peer string without its port: 'ipv4:10.0.0.7:51234' -> 'ipv4:10.0.0.7'."""
    return peer.rsplit(":", 1)[0]


class Session:
    """The one client this server serves: bound to a gRPC peer (its connection) by the first
    instructions that pass, ended by its Ready, by `end` (its GetActions cancelled) or by
    `idle_timeout_s` of silence once another client asks. An ended session is `resumable` by a new
    connection from its host that goes on without new instructions (a channel that reconnected);
    instructions from anyone open a new one."""

    def __init__(self, idle_timeout_s: float, clock=time.monotonic):
        self.idle_timeout_s, self.clock = idle_timeout_s, clock
        self.lock = threading.Lock()
        self.peer: str | None = None
        self.resumable: str | None = None  # the host of the session that ended without Ready
        self.last_seen = 0.0

    def admit(self, peer: str, request: str) -> bool:
        """Serve `request` from `peer`, or raise Refused; True when these instructions opened the session."""
        with self.lock:
            now = self.clock()
            if self.peer not in (None, peer) and now - self.last_seen > self.idle_timeout_s:
                self.peer, self.resumable = None, host_of(self.peer)
            opened = False
            if self.peer is None:
                if request == INSTRUCTIONS:
                    self.peer, self.resumable, opened = peer, None, True
                elif request != READY:
                    if host_of(peer) != self.resumable:
                        raise Refused(grpc.StatusCode.FAILED_PRECONDITION, "send policy instructions first: no session is open")  # fmt: skip
                    self.peer = peer
            elif self.peer != peer:
                raise Refused(
                    grpc.StatusCode.PERMISSION_DENIED,
                    "this server is serving another client's session; it ends when that client sends "
                    f"Ready, closes its channel or is silent for --session_idle_timeout_s={self.idle_timeout_s:g}",
                )
            elif request == READY:
                self.peer = None
            self.last_seen = now
            return opened

    def end(self, peer: str, resumable: bool) -> None:
        with self.lock:
            if self.peer == peer:
                self.peer, self.resumable = None, host_of(peer) if resumable else None


class CRPolicyServer(PolicyServer):
    """LeRobot's `PolicyServer` behind the decoder, the server's checks and its one session."""

    def __init__(self, config: CRPolicyServerConfig):
        super().__init__(config)
        self.served = PreTrainedConfig.from_pretrained(config.policy_path)
        if self.served.type != "cr":
            raise ValueError(
                f"--policy_path={config.policy_path} holds a {self.served.type!r} policy, not 'cr'"
            )
        self.session = Session(config.session_idle_timeout_s)

    def _refuse(self, context, refused: Refused):
        self.logger.warning(f"Refused {context.peer()}: {refused.message}")
        context.abort(refused.code, refused.message)

    def _load(self, data: bytes, expected: type):
        try:
            return safe_pickle.loads(data, expected)
        except safe_pickle.Refused as error:
            raise Refused(grpc.StatusCode.INVALID_ARGUMENT, str(error)) from None

    def Ready(self, request, context):
        try:
            self.session.admit(context.peer(), READY)
        except Refused as refused:
            self._refuse(context, refused)
        return super().Ready(request, context)

    def SendPolicyInstructions(self, request, context):
        peer, opened = context.peer(), False
        try:
            opened = self.session.admit(peer, INSTRUCTIONS)
            specs = self._load(request.data, RemotePolicyConfig)
            check_instructions(specs, self.config, self.served)
        except Refused as refused:
            if opened:
                self.session.end(peer, resumable=False)
            self._refuse(context, refused)
        return super().SendPolicyInstructions(services_pb2.PolicySetup(data=pickle.dumps(specs)), context)

    def SendObservations(self, request_iterator, context):
        """LeRobot's handler, minus its plain `pickle.loads` (and the FPS figures it only logs):
        the checked observation goes to LeRobot's `_enqueue_observation` directly. Another
        client's stream is refused before a byte of it is read."""
        try:
            self.session.admit(context.peer(), OBSERVATION)
            observation = self._load(self._receive(request_iterator, context), TimedObservation)
            check_observation(observation, self.lerobot_features, self.config)
        except Refused as refused:
            self._refuse(context, refused)
        self._enqueue_observation(observation)
        return services_pb2.Empty()

    def GetActions(self, request, context):
        """LeRobot's handler for the session's client; a call that ends before it returns (the
        client closed its channel) ends the session."""
        peer = context.peer()
        try:
            self.session.admit(peer, ACTIONS)
        except Refused as refused:
            self._refuse(context, refused)
        returned = threading.Event()
        context.add_callback(lambda: returned.is_set() or self.session.end(peer, resumable=True))
        try:
            return super().GetActions(request, context)
        finally:
            returned.set()

    def _predict_action_chunk(self, observation_t: TimedObservation):
        """LeRobot's chunk, refused unless every action is finite: LeRobot's GetActions logs the
        error and the robot gets no chunk."""
        chunk = super()._predict_action_chunk(observation_t)
        check_chunk(chunk, observation_t.get_timestep())
        return chunk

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


def make_server(config: CRPolicyServerConfig) -> tuple[grpc.Server, CRPolicyServer]:
    """LeRobot's server set-up with `CRPolicyServer` and the message size LeRobot's client sends,
    bound to config.host:config.port (not yet started), and its servicer."""
    register_cr()
    servicer = CRPolicyServer(config)
    if not is_loopback(config.host):
        servicer.logger.warning(
            f"Binding {config.host}:{config.port}: no authentication, no encryption. Anyone who reaches "
            "the port first can drive the policy (no code runs from their bytes)."
        )
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=config.max_workers),
        # so_reuseport off: a port another process holds is an error, not a port two servers share.
        options=[("grpc.max_receive_message_length", MAX_MESSAGE_SIZE), ("grpc.so_reuseport", 0)],
    )
    services_pb2_grpc.add_AsyncInferenceServicer_to_server(servicer, server)
    server.add_insecure_port(f"{config.host}:{config.port}")
    servicer.logger.info(
        f"CR PolicyServer serving {config.policy_path} on {config.device} at {config.host}:{config.port}"
    )
    return server, servicer


@draccus.wrap()
def serve(config: CRPolicyServerConfig) -> None:
    """`python -m lerobot_policy_cr.policy_server`: serve until stopped."""
    server, _ = make_server(config)
    server.start()
    server.wait_for_termination()


if __name__ == "__main__":
    serve()
