"""Serve CR with LeRobot's async-inference policy server, safe on a robot's network.

    python -m lerobot_policy_cr.policy_server --policy_path=<cr checkpoint> --device=cuda --port=8080 --fps=30

LeRobot's robot client then connects unchanged: `--policy_type=cr --pretrained_name_or_path=<the
same checkpoint> --policy_device=<the same device>`. LeRobot's own `lerobot.async_inference.
policy_server` imports no plugin, loads whatever checkpoint a client names, unpickles what clients
send and serves whoever asks. This entry point runs LeRobot's `PolicyServer` and changes what it
loads, reads, whom it serves and what it sends:
- at start, the checkpoint of `--policy_path` is checked file by file (`check_checkpoint.py`):
  it is what CR writes; the action bound comes from its statistics (`action_bound.py`);
- every message is decoded by `safe_pickle.loads` (nothing in it is executed) and checked against
  the served checkpoint (`server_checks.py`): the checkpoint, policy type and device are the
  server's (`--policy_path`, `--device`), the features are exactly the checkpoint's and renamed
  by nothing, each camera has the checkpoint's shape and holds uint8 or float32 in [0, 1], the
  state as float32 is finite and within `--max_abs_state`, the task has at most
  `--max_task_chars`; a refusal is a gRPC error naming the field, never its value, and the server
  serves on;
- one robot at a time (`Session`): the first client whose instructions pass opens a session bound
  to its connection; other clients are refused (PERMISSION_DENIED) until it sends Ready again, its
  pending GetActions is cancelled (its channel closed) or it has had no call in flight for
  `--session_idle_timeout_s`. A session's end clears everything it set; a robot whose connection
  dropped starts again with new instructions (LeRobot's client does so when restarted);
- no other client occupies the workers: its calls are refused before their messages are decoded
  (gRPC reads at most `LARGEST_MESSAGE`), and on a free server one client's instructions at a time
  are checked (others: RESOURCE_EXHAUSTED);
  an observation stream is bounded in size (`--max_observation_mb`) and time
  (`--observation_timeout_s`);
- a chunk is sent only when every action the policy computed is finite and within the checkpoint's
  action bound (`ActionBound`, `--action_margin`): the policy refuses it otherwise, whatever
  `out_of_bound_actions` the checkpoint's command line would choose; the reason is logged.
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
from queue import Queue

import draccus
import grpc
from lerobot.async_inference import constants
from lerobot.async_inference.configs import PolicyServerConfig
from lerobot.async_inference.helpers import RemotePolicyConfig, TimedObservation
from lerobot.async_inference.policy_server import PolicyServer
from lerobot.configs.policies import PreTrainedConfig
from lerobot.transport import services_pb2, services_pb2_grpc
from lerobot.transport.utils import CHUNK_SIZE

import lerobot_policy_cr  # noqa: F401  registers the cr config and processor steps
from lerobot_policy_cr import safe_pickle
from lerobot_policy_cr.action_bound import ActionBound, ActionOutOfBound
from lerobot_policy_cr.check_checkpoint import refuse_unsafe
from lerobot_policy_cr.processor_cr import CRTokenizerProcessorStep
from lerobot_policy_cr.server_checks import (
    RefusedCall,
    UnsafeChunk,
    check_instructions,
    check_observation,
)

TransferState = services_pb2.TransferState
# The largest message LeRobot's client sends: an observation's chunk (instructions are a few KB).
# gRPC reads a whole message before any handler can refuse it, so this is what another client's
# call costs the server at most.
LARGEST_MESSAGE = CHUNK_SIZE + 4096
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
    action_margin: float = field(
        default=0.1,
        metadata={"help": "how far past the checkpoint's action min/max a sent action may lie, as a fraction of max - min"},
    )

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
        if not 0 <= self.action_margin < float("inf"):
            raise ValueError("--action_margin must be a finite fraction >= 0 of the action range")
        if self.max_workers < 2:
            raise ValueError("--max_workers must be at least 2: a robot's client has two calls in flight")


def register_cr() -> None:
    if "cr" not in constants.SUPPORTED_POLICIES:
        constants.SUPPORTED_POLICIES.append("cr")


def is_loopback(host: str) -> bool:
    try:
        return host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class Session:
    """The one client this server serves, bound to its gRPC peer (its connection).

    While no session is open anyone may send Ready, and instructions, which are checked before they
    `open` one. While one is open every other client is refused (PERMISSION_DENIED). It ends when
    its client sends Ready, when its pending GetActions ends before returning (its channel closed:
    `end`), or, once another client asks, when its client has had no call in flight for
    `idle_timeout_s`.
    Each end runs `on_end` (the server clears what the session set: instructions, queued
    observations, actions), and a new session starts from nothing: no session acts on another's
    instructions. Each call of the session holds a ticket (the session's number) from `enter` or
    `open` to `leave`; a ticket of an ended session changes nothing."""

    def __init__(self, idle_timeout_s: float, on_end=lambda: None, clock=time.monotonic):
        self.idle_timeout_s, self.on_end, self.clock = idle_timeout_s, on_end, clock
        self.lock = threading.Lock()
        self.peer: str | None = None
        self.number = 0  # the open session's ticket; every open and every end moves it on
        self.calls = 0  # the session's calls in flight
        self.quiet_since = 0.0  # when the session's last call returned

    def enter(self, peer: str, request: str) -> int | None:
        """Admit a call of `peer`: a call of the session's client (its ticket), or, while no
        session is open, Ready or instructions (None: instructions then `open` one); refuse the rest."""
        with self.lock:
            self._end_if_idle(peer)
            if self.peer == peer:
                self.calls += 1
                return self.number
            if self.peer is not None:
                raise RefusedCall(
                    grpc.StatusCode.PERMISSION_DENIED,
                    "this server is serving another client's session; it ends when that client sends "
                    f"Ready, closes its channel or is silent for --session_idle_timeout_s={self.idle_timeout_s:g}",
                )
            if request not in (READY, INSTRUCTIONS):
                raise RefusedCall(grpc.StatusCode.FAILED_PRECONDITION, "send policy instructions first: no session is open")  # fmt: skip
            return None

    def open(self, peer: str) -> int:
        """Open the session for `peer`, whose instructions passed, with this call in flight; its ticket."""
        with self.lock:
            self._end_if_idle(peer)
            if self.peer is not None and self.peer != peer:
                raise RefusedCall(grpc.StatusCode.PERMISSION_DENIED, "another client opened a session first")
            if self.peer is None:
                self.peer, self.number, self.calls = peer, self.number + 1, 0
            self.calls += 1
            return self.number

    def leave(self, ticket: int) -> None:
        """A call of `ticket` returned: idleness runs from now when it was the last in flight."""
        with self.lock:
            if self.is_current(ticket):
                self.calls -= 1
                self.quiet_since = self.clock()

    def end(self, ticket: int) -> None:
        """End the session of `ticket`: its client's Ready, or a call of its that ended before returning."""
        with self.lock:
            if self.is_current(ticket):
                self._end()

    def is_current(self, ticket: int | None) -> bool:
        return self.peer is not None and ticket == self.number

    def _end_if_idle(self, asking: str) -> None:
        idle = self.calls == 0 and self.clock() - self.quiet_since > self.idle_timeout_s
        if self.peer not in (None, asking) and idle:
            self._end()

    def _end(self) -> None:
        self.peer, self.number, self.calls = None, self.number + 1, 0
        self.on_end()


class RateLimitedLog:
    """At most `per_second` warnings a second, then one line counting those not written: a flood
    of refused calls costs the server no more than that."""

    def __init__(self, logger, per_second: int = 10, clock=time.monotonic):
        self.logger, self.per_second, self.clock = logger, per_second, clock
        self.lock = threading.Lock()
        self.window, self.written, self.dropped = -1.0, 0, 0

    def __call__(self, line: str) -> None:
        with self.lock:
            now = self.clock()
            if now - self.window >= 1.0:
                if self.dropped:
                    self.logger.warning(f"{self.dropped} more refusals in the last second were not logged")
                self.window, self.written, self.dropped = now, 0, 0
            if self.written == self.per_second:
                self.dropped += 1
                return
            self.written += 1
        self.logger.warning(line)


class CRPolicyServer(PolicyServer):
    """LeRobot's `PolicyServer` behind the decoder, the server's checks and its one session.

    What a session sets (LeRobot's instructions, policy and processors, queued observations, the
    timesteps predicted) changes only under `state_lock` and only for the current session's calls,
    so `clear_session` (run at each session's end, under the same lock) leaves nothing of it."""

    def __init__(self, config: CRPolicyServerConfig):
        super().__init__(config)
        refuse_unsafe(config.policy_path)
        self.served = PreTrainedConfig.from_pretrained(config.policy_path)
        if self.served.type != "cr":
            raise ValueError(
                f"--policy_path={config.policy_path} holds a {self.served.type!r} policy, not 'cr'"
            )
        self.bound = ActionBound.of_checkpoint(config.policy_path, config.action_margin)
        self.state_lock = threading.RLock()
        self.checking = threading.Semaphore(1)  # one worker at most checks a free server's instructions
        self.call = threading.local()  # the ticket of the call this thread serves
        self.session = Session(config.session_idle_timeout_s, on_end=self.clear_session)
        self.refusal_log = RateLimitedLog(self.logger)

    def clear_session(self) -> None:
        with self.state_lock:
            self.lerobot_features = self.actions_per_chunk = self.policy = None
            self.preprocessor = self.postprocessor = self.last_processed_obs = None
            self.observation_queue = Queue(maxsize=1)
            with self._predicted_timesteps_lock:
                self._predicted_timesteps = set()

    def _refuse(self, context, refused: RefusedCall):
        self.refusal_log(f"Refused {context.peer()}: {refused.message}")
        context.abort(refused.code, refused.message)

    def _load(self, data: bytes, expected: type):
        try:
            return safe_pickle.loads(data, expected)
        except safe_pickle.Refused as error:
            raise RefusedCall(grpc.StatusCode.INVALID_ARGUMENT, str(error)) from None

    def Ready(self, request, context):
        try:
            ticket = self.session.enter(context.peer(), READY)
        except RefusedCall as refused:
            self._refuse(context, refused)
        if ticket is not None:
            self.session.end(ticket)  # the session's client starts again: its session ends whole
        with self.state_lock:
            return super().Ready(request, context)

    def SendPolicyInstructions(self, request, context):
        """Checked instructions, then LeRobot's handler (it loads the served checkpoint). On a free
        server the check comes before the session opens, one client's at a time: another client's
        is refused (RESOURCE_EXHAUSTED) meanwhile, so checks hold one worker at most."""
        peer, ticket, checking = context.peer(), None, False
        try:
            ticket = self.session.enter(peer, INSTRUCTIONS)
            if ticket is None and not (checking := self.checking.acquire(blocking=False)):
                raise RefusedCall(grpc.StatusCode.RESOURCE_EXHAUSTED, "the server is checking another client's instructions: try again")  # fmt: skip
            specs = self._load(request.data, RemotePolicyConfig)
            check_instructions(specs, self.config, self.served)
            if ticket is None:
                ticket = self.session.open(peer)
            if checking:
                self.checking.release()
                checking = False
            with self.state_lock:
                if not self.session.is_current(ticket):
                    return services_pb2.Empty()
                super().SendPolicyInstructions(services_pb2.PolicySetup(data=pickle.dumps(specs)), context)
                self.refuse_truncated_prompts()
                self.policy.action_bound = self.bound  # this server's --action_margin; a robot: refuse
                self.policy.config.out_of_bound_actions = "refuse"
            return services_pb2.Empty()
        except RefusedCall as refused:
            self._refuse(context, refused)
        finally:
            if checking:
                self.checking.release()
            self.session.leave(ticket)

    def refuse_truncated_prompts(self) -> None:
        """The served tokenizer step refuses a prompt longer than the checkpoint's
        tokenizer_max_length instead of cutting it: π0.5's prompt holds the state after the task,
        so a cut prompt would leave the policy without the state it was sent."""
        for step in self.preprocessor.steps:
            if isinstance(step, CRTokenizerProcessorStep):
                step.truncation = False

    def SendObservations(self, request_iterator, context):
        """LeRobot's handler, minus its plain `pickle.loads` (and the FPS figures it only logs):
        the checked observation goes to LeRobot's `_enqueue_observation` directly. Another
        client's stream is refused before a byte of it is read."""
        ticket = None
        try:
            ticket = self.session.enter(context.peer(), OBSERVATION)
            observation = self._load(self._receive(request_iterator, context), TimedObservation)
            features = self.lerobot_features
            check_observation(observation, features, self.config)
            with self.state_lock:  # queued only under the instructions it was checked against
                if self.session.is_current(ticket) and self.lerobot_features is features:
                    self._enqueue_observation(observation)
            return services_pb2.Empty()
        except RefusedCall as refused:
            self._refuse(context, refused)
        finally:  # however the call ends (a refusal, a cancelled stream): idleness runs from now
            self.session.leave(ticket)

    def GetActions(self, request, context):
        """LeRobot's handler for the session's client; a call that ends before it returns (the
        client closed its channel) ends the session."""
        try:
            ticket = self.session.enter(context.peer(), ACTIONS)
        except RefusedCall as refused:
            self._refuse(context, refused)
        returned = threading.Event()
        context.add_callback(lambda: returned.is_set() or self.session.end(ticket))
        self.call.ticket = ticket
        try:
            return super().GetActions(request, context)
        finally:
            returned.set()
            self.session.leave(ticket)

    def _predict_action_chunk(self, observation_t: TimedObservation):
        """LeRobot's chunk for the current session's observation. The policy refuses a chunk with an
        action outside the checkpoint's bound or not finite (`ActionOutOfBound`): the call then
        fails with the reason, gRPC logs it and the robot gets no chunk."""
        with self.state_lock:
            timestep = observation_t.get_timestep()
            if not self.session.is_current(self.call.ticket):
                raise UnsafeChunk(f"observation #{timestep} is of a session that ended: not served")
            try:
                return super()._predict_action_chunk(observation_t)
            except ActionOutOfBound as refused:
                raise UnsafeChunk(f"the chunk for observation #{timestep} is not sent: {refused}") from None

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
                    raise RefusedCall(
                        grpc.StatusCode.RESOURCE_EXHAUSTED,
                        f"observation over {self.config.max_observation_mb} MB (the server's --max_observation_mb)",
                    )
                if message.transfer_state == TransferState.TRANSFER_END:
                    return bytes(buffer)
        finally:
            timer.cancel()
        raise RefusedCall(
            grpc.StatusCode.DEADLINE_EXCEEDED
            if not context.is_active()
            else grpc.StatusCode.INVALID_ARGUMENT,
            "observation stream ended before its TRANSFER_END chunk",
        )


def make_server(config: CRPolicyServerConfig) -> tuple[grpc.Server, CRPolicyServer]:
    """LeRobot's server set-up with `CRPolicyServer` and the largest message LeRobot's client sends,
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
        options=[("grpc.max_receive_message_length", LARGEST_MESSAGE), ("grpc.so_reuseport", 0)],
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
