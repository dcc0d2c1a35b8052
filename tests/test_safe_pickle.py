"""The policy server's decoder: every message LeRobot's robot client sends decodes to what was sent;
nothing else is built, and no crafted pickle crashes, stalls or changes anything."""

import builtins
import collections
import os
import pickle
import pickletools
import re
import time

import numpy as np
import pytest
from lerobot.async_inference.helpers import RemotePolicyConfig, TimedObservation
from lerobot.utils.feature_utils import hw_to_dataset_features

from lerobot_policy_cr import safe_pickle

import crafted


class Calls:
    """A pickle that calls `function(*args)` when loaded: what an attacker sends."""

    def __init__(self, function, *args):
        self.function, self.args = function, args

    def __reduce__(self):
        return self.function, self.args


ROBOT = {"shoulder.pos": float, "elbow.pos": float, "front": (48, 64, 3), "wrist": (48, 64, 3)}


def robot_messages() -> tuple[RemotePolicyConfig, TimedObservation]:
    """What LeRobot's robot client sends: instructions from `hw_to_dataset_features`, then an
    observation as LeRobot's robots read one (floats and numpy scalars from the motor bus, uint8
    cameras, a uint16 depth map, the task), with a strided and a Fortran-ordered array besides."""
    features = hw_to_dataset_features(ROBOT, "observation", use_video=False)
    specs = RemotePolicyConfig(
        "cr", "/ckpt", features, 8, "cuda", {"observation.images.front": "observation.images.top"}
    )
    rng = np.random.default_rng(0)
    values = {
        "shoulder.pos": 0.1,
        "elbow.pos": np.float32(-0.3),
        "gripper.pos": np.float64(0.5),
        "step": np.int64(3),
        "open": np.bool_(True),
        "front": rng.integers(0, 255, (48, 64, 3), dtype=np.uint8),
        "wrist": rng.integers(0, 255, (48, 64, 3), dtype=np.uint8),
        "front_depth": rng.integers(0, 2**16, (48, 64), dtype=np.uint16),
        "strided": np.linspace(0, 1, 12, dtype=np.float32).reshape(3, 4)[:, ::2],
        "fortran": np.asfortranarray(np.arange(6, dtype=">i4").reshape(2, 3)),
        "task": "pick up the cube",
    }
    return specs, TimedObservation(timestamp=time.time(), timestep=5, observation=values, must_go=True)


def max_depth(data: bytes) -> int:
    decoder = safe_pickle.Decoder()
    for opcode, arg, _ in pickletools.genops(data):
        if opcode.name == "STOP":
            break
        decoder.step(opcode.name, arg)
    return max(decoder.depths.values())


@pytest.mark.parametrize("protocol", [4, 5], ids=["python3.12", "python3.14"])
def test_robot_client_messages_decode_to_what_was_sent(protocol):
    specs, sent = robot_messages()
    assert safe_pickle.loads(pickle.dumps(specs, protocol=protocol), RemotePolicyConfig) == specs
    data = pickle.dumps(sent, protocol=protocol)
    got = safe_pickle.loads(data, TimedObservation)
    assert (got.timestamp, got.timestep, got.must_go) == (sent.timestamp, 5, True)
    assert got.observation.keys() == sent.observation.keys()
    for key, value in sent.observation.items():
        received = got.observation[key]
        assert type(received) is type(value), key
        if isinstance(value, np.ndarray):
            assert received.dtype == value.dtype and np.array_equal(received, value), key
            assert received.flags.writeable and received.flags.f_contiguous == value.flags.f_contiguous
        else:
            assert received == value, key
    # the limits the decoder states, against these messages
    counts = [len(list(pickletools.genops(pickle.dumps(m, protocol=protocol)))) for m in (specs, sent)]
    assert max(counts) < 400 < safe_pickle.MAX_OPCODES
    assert (
        max(max_depth(pickle.dumps(m, protocol=protocol)) for m in (specs, sent)) == 7 < safe_pickle.MAX_DEPTH
    )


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


def attacks():
    """(name, message, what its refusal says): the crafted pickles of tests/crafted.py."""
    return {
        "object dtype array": (crafted.object_array(), "dtype other than"),
        "tuple key 300000 deep": (crafted.deep_tuple_key(), "nested deeper"),
        "tuple key shared 2^40": (crafted.shared_tuple_key(), "memo reference to a tuple of 2"),
        "list shared 2^40": (crafted.shared_list_policy_type(), "memo reference to a list"),
        "BUILD on a class": (
            crafted.build_on_a_global(crafted.HELPERS, "TimedObservation", "get_timestep", crafted.integer(0)),
            "BUILD on a Global",
        ),
        "BUILD on dtype": (crafted.build_on_a_global("numpy", "dtype", "__doc__", crafted.text("x")), "BUILD on a Global"),
        "stride-0 tensor": (crafted.stride_zero_tensor(), "torch._utils._rebuild_tensor_v2"),
        "array over its bytes": (crafted.array_claiming((16000, 16000, 3), b"\x00"), "claims 768000000 items"),
        "nesting": (crafted.observation(pickle.EMPTY_LIST * 12 + pickle.APPEND * 11), "nested deeper"),
        "protocol 2": (pickle.dumps(TimedObservation(0.0, 0, {}), protocol=2), "protocol 2"),
        "truncated": (pickle.dumps(TimedObservation(0.0, 0, {}))[:-7], "malformed"),
        "after STOP": (pickle.dumps(TimedObservation(0.0, 0, {})) + b"N.", "does not end at its STOP"),
        "too many opcodes": (
            crafted.observation(pickle.EMPTY_LIST + pickle.MARK + pickle.NONE * safe_pickle.MAX_OPCODES + pickle.APPENDS),
            "opcodes",
        ),
    }  # fmt: skip


@pytest.mark.parametrize("name", list(attacks()))
def test_crafted_messages_are_refused_before_anything_is_built(name):
    """Each crafted pickle is refused by the decoder, fast, with a message that names the opcode,
    type or size and never echoes the value; the allowed classes are as they were."""
    data, refusal = attacks()[name]
    before = dict(vars(TimedObservation)), dict(vars(RemotePolicyConfig)), np.dtype.__doc__
    start = time.perf_counter()
    with pytest.raises(safe_pickle.Refused, match=re.escape(refusal)) as error:
        safe_pickle.loads(data, TimedObservation)
    assert time.perf_counter() - start < 1.0
    assert len(str(error.value)) < 200
    assert (dict(vars(TimedObservation)), dict(vars(RemotePolicyConfig)), np.dtype.__doc__) == before
    _, genuine = robot_messages()  # and a genuine observation still decodes as it was sent
    got = safe_pickle.loads(pickle.dumps(genuine), TimedObservation)
    assert got.get_timestep() == 5 and np.array_equal(got.observation["front"], genuine.observation["front"])


def test_numpy_arrays_are_rebuilt_only_the_way_numpy_pickles_them():
    with pytest.raises(safe_pickle.Refused, match="numpy.ndarray called"):  # a 1 TB allocation otherwise
        safe_pickle.loads(pickle.dumps(Calls(np.ndarray, (2**40,), np.dtype(np.uint8))), TimedObservation)
    reconstruct = np._core.multiarray._reconstruct
    with pytest.raises(safe_pickle.Refused, match="as numpy pickles one"):
        safe_pickle.loads(pickle.dumps(Calls(reconstruct, np.ndarray, (2**40,), b"b")), TimedObservation)
    with pytest.raises(safe_pickle.Refused, match="dtype other than"):  # an object array of real objects
        safe_pickle.loads(pickle.dumps(np.array([None, 1], dtype=object)), TimedObservation)


def test_a_refusal_names_sizes_never_the_clients_value():
    secret = "A" * 5000
    specs = RemotePolicyConfig([secret], "/ckpt", {}, 8)  # a list where a str belongs is built, then checked
    with pytest.raises(safe_pickle.Refused) as error:
        safe_pickle.loads(pickle.dumps({(secret,): 1}), TimedObservation)
    assert secret[:10] not in str(error.value) and "tuple of 1" in str(error.value)
    with pytest.raises(safe_pickle.RefusedGlobal) as error:
        safe_pickle.loads(crafted.message(crafted.global_(secret, "x")), TimedObservation)
    assert error.value.global_name is None and "5002 characters" in str(error.value)
    assert safe_pickle.loads(pickle.dumps(specs), RemotePolicyConfig).policy_type == [secret]


def test_an_allowed_type_in_the_wrong_message_is_refused():
    specs = RemotePolicyConfig("cr", "/ckpt", {}, 8)
    with pytest.raises(
        safe_pickle.Refused, match="expected a pickled TimedObservation, got a RemotePolicyConfig"
    ):
        safe_pickle.loads(pickle.dumps(specs), TimedObservation)
