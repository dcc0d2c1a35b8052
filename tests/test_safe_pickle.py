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
        "after STOP": (pickle.dumps(TimedObservation(0.0, 0, {})) + b"N.", "2 bytes after the pickle's STOP opcode"),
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


def decoded_front(value: bytes):
    """`value` (a pickled value) as the decoder builds it inside an observation."""
    return safe_pickle.loads(crafted.observation(crafted.fields(front=value)), TimedObservation).observation[
        "front"
    ]


T, F, N = pickle.NEWTRUE, pickle.NEWFALSE, pickle.NONE
i, s, b, tup = crafted.integer, crafted.text, crafted.data, crafted.tuple_of


def long(value: int) -> bytes:
    return pickle.LONG1 + bytes([8]) + value.to_bytes(8, "little", signed=True)


def dtype_state(order: str = "|", *rest: bytes) -> bytes:
    return tup(i(3), s(order), *(rest or (N, N, N, i(-1), i(-1), i(0))))


def f4(order: str, code: str = "f4") -> bytes:
    return crafted.dtype(tup(s(code), F, T), dtype_state(order))


GENUINE_FORMS = {
    "array": (crafted.array(), np.arange(6, dtype=np.uint8).reshape(2, 3)),
    "fortran array": (crafted.array(fortran=T), np.arange(6, dtype=np.uint8).reshape((2, 3), order="F")),
    "8-dim array": (crafted.array(shape=tup(*[i(1)] * 8), raw=b(b"\x05")), np.full((1,) * 8, 5, np.uint8)),
    "empty array": (crafted.array(shape=tup(i(0), i(3)), raw=b(b"")), np.zeros((0, 3), np.uint8)),
    "buffer array": (crafted.buffer_array(), np.arange(6, dtype=np.uint8).reshape(2, 3)),
    "fortran buffer": (crafted.buffer_array(order=s("F")), np.arange(6, dtype=np.uint8).reshape((2, 3), order="F")),
    "scalar": (crafted.scalar(), np.uint8(7)),
    "little-endian f4": (crafted.scalar(tup(f4("<"), b(np.float32(1.5).tobytes()))), np.float32(1.5)),
    "big-endian i2": (crafted.scalar(tup(f4(">", "i2"), b(b"\x01\x02"))), np.dtype(">i2").type(258)),
    "native f8": (crafted.scalar(tup(f4("=", "f8"), b(np.float64(-2.0).tobytes()))), np.float64(-2.0)),
    "bool": (crafted.scalar(tup(f4("|", "b1"), b(b"\x01"))), np.bool_(True)),
    "int64 max": (pickle.LONG1 + bytes([8]) + (2**63 - 1).to_bytes(8, "little", signed=True), 2**63 - 1),
    "int64 min": (pickle.LONG1 + bytes([8]) + (-(2**63)).to_bytes(8, "little", signed=True), -(2**63)),
    "shared dtype": (tup(crafted.dtype() + pickle.MEMOIZE, s("x")), None),  # only decodes; checked below
}  # fmt: skip


@pytest.mark.parametrize("name", [n for n in GENUINE_FORMS if GENUINE_FORMS[n][1] is not None])
def test_the_forms_numpy_and_pickle_write_decode_to_their_values(name):
    data, expected = GENUINE_FORMS[name]
    got = decoded_front(data)
    assert type(got) is type(expected)
    if isinstance(expected, np.ndarray):
        assert got.dtype == expected.dtype and got.shape == expected.shape and np.array_equal(got, expected)
        assert got.flags.f_contiguous == expected.flags.f_contiguous and got.flags.writeable
    else:
        assert got == expected and getattr(got, "dtype", None) == getattr(expected, "dtype", None)


BAD_ARGS = tup(s("u1"), F, T)
BREACHES = {
    # dtypes
    "dtype object": (crafted.dtype(tup(s("O8"), F, T)), "dtype other than"),
    "dtype code not str": (crafted.dtype(tup(i(1), F, T)), "dtype other than"),
    "dtype align True": (crafted.dtype(tup(s("u1"), T, T)), "dtype other than"),
    "dtype copy False": (crafted.dtype(tup(s("u1"), F, F)), "dtype other than"),
    "dtype int flag": (crafted.dtype(tup(s("u1"), i(0), T)), "dtype other than"),
    "dtype two args": (crafted.dtype(tup(s("u1"), F)), "dtype other than"),
    "dtype no args": (crafted.dtype(tup()), "dtype other than"),
    "dtype version 4": (crafted.dtype(BAD_ARGS, tup(i(4), s("|"), N, N, N, i(-1), i(-1), i(0))), "dtype other than"),
    "dtype order !": (crafted.dtype(BAD_ARGS, dtype_state("!")), "dtype other than"),
    "dtype order int": (crafted.dtype(BAD_ARGS, tup(i(3), i(0), N, N, N, i(-1), i(-1), i(0))), "dtype other than"),
    "dtype names": (crafted.dtype(BAD_ARGS, dtype_state("|", N, s("x"), N, i(-1), i(-1), i(0))), "dtype other than"),
    "dtype fields": (crafted.dtype(BAD_ARGS, dtype_state("|", N, N, s("x"), i(-1), i(-1), i(0))), "dtype other than"),
    "dtype subarray": (crafted.dtype(BAD_ARGS, dtype_state("|", s("x"), N, N, i(-1), i(-1), i(0))), "dtype other than"),
    "dtype elsize": (crafted.dtype(BAD_ARGS, dtype_state("|", N, N, N, i(2), i(-1), i(0))), "dtype other than"),
    "dtype alignment": (crafted.dtype(BAD_ARGS, dtype_state("|", N, N, N, i(-1), i(2), i(0))), "dtype other than"),
    "dtype flags": (crafted.dtype(BAD_ARGS, dtype_state("|", N, N, N, i(-1), i(-1), i(63))), "dtype other than"),
    "dtype 7-state": (crafted.dtype(BAD_ARGS, tup(i(3), s("|"), N, N, N, i(-1), i(-1))), "dtype other than"),
    "dtype list state": (crafted.dtype(BAD_ARGS, pickle.EMPTY_LIST), "dtype other than"),
    "dtype NEWOBJ": (crafted.dtype(op=pickle.NEWOBJ), "dtype other than"),
    "dtype unbuilt": (crafted.scalar(tup(crafted.global_("numpy", "dtype") + BAD_ARGS + pickle.REDUCE, b(b"\x07"))), "dtype other than"),
    "dtype a str": (crafted.scalar(tup(s("u1"), b(b"\x07"))), "a str of 2 where a numpy dtype belongs"),
    "dtype a scalar": (crafted.scalar(tup(crafted.scalar(), b(b"\x07"))), "where a numpy dtype belongs"),
    "dtype alone": (crafted.dtype(), "expected"),  # a bare dtype where an array belongs is fine to build...
    # protocol 4 arrays
    "array of dtype": (crafted.array(args=tup(crafted.global_("numpy", "dtype"), i(0) + pickle.TUPLE1, b(b"b"))), "not as numpy pickles one"),
    "array of a str": (crafted.array(args=tup(s("x"), i(0) + pickle.TUPLE1, b(b"b"))), "not as numpy pickles one"),
    "array shape (1,)": (crafted.array(args=tup(crafted.global_("numpy", "ndarray"), i(1) + pickle.TUPLE1, b(b"b"))), "not as numpy pickles one"),
    "array tag c": (crafted.array(args=tup(crafted.global_("numpy", "ndarray"), i(0) + pickle.TUPLE1, b(b"c"))), "not as numpy pickles one"),
    "array two args": (crafted.array(args=tup(crafted.global_("numpy", "ndarray"), i(0) + pickle.TUPLE1)), "not as numpy pickles one"),
    "array version 2": (crafted.array(version=i(2)), "not as numpy pickles one"),
    "array fortran int": (crafted.array(fortran=i(0)), "not as numpy pickles one"),
    "array NEWOBJ": (crafted.array(op=pickle.NEWOBJ), "not as numpy pickles one"),
    "array unbuilt": (crafted.global_("numpy._core.multiarray", "_reconstruct") + crafted.ARRAY_ARGS + pickle.REDUCE, "not as numpy pickles one"),
    "array 4-state": (crafted.global_("numpy._core.multiarray", "_reconstruct") + crafted.ARRAY_ARGS + pickle.REDUCE + tup(i(1), tup(i(6)), crafted.dtype(), F) + pickle.BUILD, "not as numpy pickles one"),
    "array short": (crafted.array(raw=b(bytes(5))), "claims 6 items of 1 bytes"),
    "array long": (crafted.array(raw=b(bytes(7))), "claims 6 items of 1 bytes"),
    "array str data": (crafted.array(raw=s("abcdef")), "its data is a str"),
    "array list shape": (crafted.array(shape=pickle.EMPTY_LIST + pickle.MARK + i(6) + pickle.APPENDS), "shape that is a list"),
    "array negative": (crafted.array(shape=tup(i(-2), i(-3))), "shape that is a tuple of 2"),
    "array bool dim": (crafted.array(shape=tup(T, i(6))), "shape that is a tuple of 2"),
    "array numpy cannot shape": (crafted.array(shape=tup(long(2**62), long(2**62), i(0)), raw=b(b"")), "a value numpy or the message type refused (ValueError)"),
    "REDUCE args too deep": (crafted.global_("numpy", "dtype") + tup(pickle.EMPTY_LIST * 9 + pickle.APPEND * 8) + pickle.REDUCE, "nested deeper"),
    "array 9 dims": (crafted.array(shape=tup(*[i(1)] * 9), raw=b(b"\x05")), "shape that is a tuple of 9"),
    "array f4 short": (crafted.array(dtype_=f4("<"), raw=b(bytes(6))), "claims 6 items of 4 bytes"),
    # protocol 5 arrays
    "buffer order X": (crafted.buffer_array(order=s("X")), "_frombuffer"),
    "buffer order CF": (crafted.buffer_array(order=s("CF")), "_frombuffer"),
    "buffer order int": (crafted.buffer_array(order=i(0)), "_frombuffer"),
    "buffer 5 args": (crafted.buffer_array(extra=N), "_frombuffer"),
    "buffer 3 args": (crafted.global_("numpy._core.numeric", "_frombuffer") + tup(b(bytes(6)), crafted.dtype(), tup(i(6))) + pickle.REDUCE, "_frombuffer"),
    "buffer built": (crafted.buffer_array(after=N + pickle.BUILD), "_frombuffer"),
    "buffer NEWOBJ": (crafted.global_("numpy._core.numeric", "_frombuffer") + tup(b(bytes(6)), crafted.dtype(), tup(i(6)), s("C")) + pickle.NEWOBJ, "_frombuffer"),
    "buffer short": (crafted.buffer_array(raw=b(bytes(5))), "claims 6 items"),
    # numpy scalars
    "scalar 2 bytes": (crafted.scalar(tup(crafted.dtype(), b(b"\x07\x07"))), "scalar of 1 bytes whose data is a bytes of 2"),
    "scalar str data": (crafted.scalar(tup(crafted.dtype(), s("x"))), "whose data is a str"),
    "scalar 3 args": (crafted.scalar(tup(crafted.dtype(), b(b"\x07"), N)), "scalar(dtype, bytes)"),
    "scalar 1 arg": (crafted.scalar(tup(crafted.dtype())), "scalar(dtype, bytes)"),
    "scalar built": (crafted.scalar(after=N + pickle.BUILD), "scalar(dtype, bytes)"),
    "scalar NEWOBJ": (crafted.scalar(op=pickle.NEWOBJ), "scalar(dtype, bytes)"),
    "ndarray called": (crafted.global_("numpy", "ndarray") + tup(tup(i(2))) + pickle.REDUCE, "numpy.ndarray called"),
    # values
    "bytes value": (b(b"x"), "a bytes of 1 outside an array"),
    "bare global": (crafted.global_("numpy", "dtype"), "bare global"),
    "int over 64 bits": (pickle.LONG1 + bytes([9]) + (2**63).to_bytes(9, "little", signed=True), "over 64 bits"),
    "int under 64 bits": (pickle.LONG1 + bytes([9]) + (-(2**63) - 1).to_bytes(9, "little", signed=True), "over 64 bits"),
    # the stack machine
    "memo never stored": (crafted.get(3), "never stored"),
    "memo of a dict": (pickle.EMPTY_DICT + pickle.MEMOIZE + pickle.POP + crafted.get(0) if False else tup(pickle.EMPTY_DICT + pickle.MEMOIZE, crafted.get(0)), "memo reference to a dict"),
    "memo of a list": (tup(pickle.EMPTY_LIST + pickle.MEMOIZE, crafted.get(0)), "memo reference to a list"),
    "memo of a nested tuple": (tup(tup(tup(i(1))) + pickle.MEMOIZE, crafted.get(0)), "memo reference to a tuple of 1"),
    "memo of a scalar": (tup(crafted.scalar() + pickle.MEMOIZE, crafted.get(0)), "memo reference to a Call"),
    "global of an int": (i(1) + s("x") + pickle.STACK_GLOBAL, "names that are not str"),
    "REDUCE of a str": (s("x") + pickle.EMPTY_TUPLE + pickle.REDUCE, "REDUCE of a str"),
    "REDUCE on a list": (crafted.global_("numpy", "dtype") + pickle.EMPTY_LIST + pickle.REDUCE, "on a list"),
    "BUILD on a dict": (pickle.EMPTY_DICT + N + pickle.BUILD, "BUILD on a dict"),
    "BUILD twice": (crafted.dtype() + N + pickle.BUILD, "BUILD on a Call"),
    "SETITEMS on a list": (pickle.EMPTY_LIST + pickle.MARK + s("k") + N + pickle.SETITEMS, "SETITEM(S) on a list"),
    "SETITEM on a list": (pickle.EMPTY_LIST + s("k") + N + pickle.SETITEM, "SETITEM(S) on a list"),
    "APPEND on a dict": (pickle.EMPTY_DICT + N + pickle.APPEND, "APPEND(S) on a dict"),
    "APPENDS on a dict": (pickle.EMPTY_DICT + pickle.MARK + N + N + pickle.APPENDS, "APPEND(S) on a dict"),
    "SETITEM on a str": (s("x") + s("k") + N + pickle.SETITEM, "SETITEM(S) on a str"),
    "SETITEMS of three": (pickle.EMPTY_DICT + pickle.MARK + s("k") + N + s("j") + pickle.SETITEMS, "SETITEM(S) on a dict"),
    "key repeated": (pickle.EMPTY_DICT + pickle.MARK + s("k") + N + s("k") + N + pickle.SETITEMS, "repeated (1 characters)"),
    "int key": (pickle.EMPTY_DICT + i(1) + N + pickle.SETITEM, "key that is a int: keys"),
    "depth kept over APPENDs": (pickle.EMPTY_LIST + pickle.EMPTY_LIST * 8 + pickle.APPEND * 8 + N + pickle.APPEND, "nested deeper"),
    "GLOBAL opcode": (pickle.GLOBAL + b"numpy\ndtype\n", "the opcode GLOBAL"),
    "DUP opcode": (N + pickle.DUP + pickle.TUPLE2, "the opcode DUP"),
}  # fmt: skip
del BREACHES["dtype alone"]


@pytest.mark.parametrize("name", list(BREACHES))
def test_each_rule_of_the_decoder_refuses_its_breach(name):
    """Every check of the decoder and the builders, breached alone inside an otherwise genuine
    observation; each breach is refused with the message of its own check."""
    value, refusal = BREACHES[name]
    with pytest.raises(safe_pickle.Refused, match=re.escape(refusal)):
        decoded_front(value)


@pytest.mark.parametrize(
    "data, refusal",
    [
        (pickle.dumps(None, protocol=3), "pickle protocol 3"),
        (b"", "malformed"),
        (b"\x80\x04)\x85", "malformed"),
        (b"\x80\x04" + pickle.TUPLE + b".", "needs a MARK"),
        (b"\x80\x04N" + pickle.TUPLE2 + b".", "needs more values"),
        (b"\x80\x04N(N" + pickle.TUPLE2 + b"t.", "needs more values"),
        (b"\x80\x04(N" + pickle.APPEND + b"t.", "did not push"),
        (b"\x80\x04" + pickle.MEMOIZE + b"N.", "memo store of nothing"),
        (b"\x80\x04N" + pickle.BINPUT + b"\x00.", "the opcode BINPUT"),
        (b"\x80\x04N\x94" + pickle.BINGET + b"\x01.", "never stored"),
        (b"\x80\x04](N" + pickle.APPEND + b"t.", "did not push"),
        (b"\x80\x04NN.", "other than one value"),
        (b"\x80\x04(N.", "other than one value"),
        (pickle.dumps([1, 2]), "expected a pickled TimedObservation, got a list of 2"),
        (pickle.dumps("abc"), "got a str of 3"),
    ],
    ids=[
        "protocol 3",
        "empty",
        "no STOP",
        "no MARK",
        "TUPLE2 of one",
        "TUPLE2 over a MARK",
        "APPEND on nothing",
        "memo store of nothing",
        "BINPUT",
        "memo one past its end",
        "APPEND onto the list under a MARK",
        "two values",
        "open MARK",
        "a list",
        "a str",
    ],
)
def test_whole_messages_that_are_not_one_genuine_pickle_are_refused(data, refusal):
    with pytest.raises(safe_pickle.Refused, match=rf"(?<![0-9]){re.escape(refusal)}"):
        safe_pickle.loads(data, TimedObservation)


MESSAGE_BREACHES = {
    "REDUCE": crafted.message(crafted.global_(crafted.HELPERS, "TimedObservation") + pickle.EMPTY_TUPLE + pickle.REDUCE + crafted.fields(timestamp=N, timestep=N, observation=N, must_go=N) + pickle.BUILD),
    "NEWOBJ args": crafted.message(crafted.global_(crafted.HELPERS, "TimedObservation") + tup(N) + pickle.NEWOBJ + crafted.fields(timestamp=N, timestep=N, observation=N, must_go=N) + pickle.BUILD),
    "tuple state": crafted.message(crafted.instance(crafted.HELPERS, "TimedObservation", tup(N, N))),
    "field missing": crafted.message(crafted.instance(crafted.HELPERS, "TimedObservation", crafted.fields(timestamp=N, timestep=N, observation=N))),
    "field added": crafted.message(crafted.instance(crafted.HELPERS, "TimedObservation", crafted.fields(timestamp=N, timestep=N, observation=N, must_go=N, extra=N))),
    "unbuilt": crafted.message(crafted.global_(crafted.HELPERS, "TimedObservation") + pickle.EMPTY_TUPLE + pickle.NEWOBJ),
}  # fmt: skip


@pytest.mark.parametrize("name", list(MESSAGE_BREACHES))
def test_a_message_is_built_only_from_its_own_fields(name):
    with pytest.raises(safe_pickle.Refused, match="a TimedObservation not as pickle writes one"):
        safe_pickle.loads(MESSAGE_BREACHES[name], TimedObservation)


def test_the_opcode_and_depth_limits_are_where_the_decoder_says():
    def nones(count: int) -> bytes:
        return crafted.observation(pickle.EMPTY_LIST + pickle.MARK + N * count + pickle.APPENDS)

    base = len(list(pickletools.genops(nones(0))))
    at_limit = nones(safe_pickle.MAX_OPCODES - base)
    assert len(list(pickletools.genops(at_limit))) == safe_pickle.MAX_OPCODES
    assert len(safe_pickle.loads(at_limit, TimedObservation).observation) == safe_pickle.MAX_OPCODES - base
    with pytest.raises(safe_pickle.Refused, match="opcodes"):
        safe_pickle.loads(nones(safe_pickle.MAX_OPCODES - base + 1), TimedObservation)

    def nested(levels: int) -> bytes:  # observation = [[...[]...]], `levels` lists
        return crafted.observation(pickle.EMPTY_LIST * levels + pickle.APPEND * (levels - 1))

    def decodes(data: bytes) -> bool:
        try:
            safe_pickle.loads(data, TimedObservation)
        except safe_pickle.Refused:
            return False
        return True

    deepest = max(n for n in range(1, 20) if decodes(nested(n)))
    assert deepest == safe_pickle.MAX_DEPTH - 2  # the observation's dict and its TimedObservation
    assert max_depth(nested(deepest)) == safe_pickle.MAX_DEPTH
    assert safe_pickle.loads(nested(deepest), TimedObservation).observation == eval(
        "[" * deepest + "]" * deepest
    )
    with pytest.raises(safe_pickle.Refused, match="nested deeper than 10"):
        safe_pickle.loads(nested(deepest + 1), TimedObservation)


def test_a_memo_reference_may_share_what_real_messages_share():
    shared = tup(tup(i(48), i(64)) + pickle.MEMOIZE, crafted.get(0), s("k") + pickle.MEMOIZE, crafted.get(1),
                 crafted.dtype() + pickle.MEMOIZE, crafted.get(2), crafted.global_("numpy", "dtype") + pickle.MEMOIZE)  # fmt: skip
    with pytest.raises(
        safe_pickle.Refused, match="bare global"
    ):  # the global itself may be shared, not used bare
        decoded_front(shared)
    value = decoded_front(
        shared[: -len(crafted.global_("numpy", "dtype") + pickle.MEMOIZE) - 1] + pickle.TUPLE
    )
    assert value[:4] == ((48, 64), (48, 64), "k", "k") and value[4] == value[5] == np.dtype("u1")


def decoding_cost(data: bytes) -> tuple[float, int, Exception | None]:
    """Seconds, peak traced bytes and the refusal (or None) of decoding `data`."""
    import tracemalloc

    tracemalloc.start()
    start, refusal = time.perf_counter(), None
    try:
        safe_pickle.loads(data, TimedObservation)
    except safe_pickle.Refused as error:
        refusal = error
    seconds = time.perf_counter() - start
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return seconds, peak, refusal


@pytest.mark.parametrize(
    "attack", [crafted.shared_tuple_list, crafted.shared_bytes_arrays, crafted.shared_array, crafted.memoized_again],
    ids=["shared tuples", "shared bytes", "shared arrays", "one tuple memoized again and again"],
)  # fmt: skip
def test_decoding_is_linear_in_the_message(attack):
    """Memo references share a value; building it once per reference would grow a message by the
    number of references (GBs from 1 MB). The decoder's time and memory stay within the bound
    safe_pickle states: a refusal before the allocation that would pass it."""
    data = attack()
    opcodes = len(list(pickletools.genops(data)))
    plain = crafted.observation(pickle.EMPTY_LIST + pickle.MARK + N * (opcodes - 25) + pickle.APPENDS)
    seconds, peak, refusal = decoding_cost(data)
    plain_seconds = decoding_cost(plain)[0]  # as many opcodes, no reference: the linear cost
    assert refusal is not None
    assert seconds < 10 * plain_seconds + 0.05, (seconds, plain_seconds)
    assert peak < 4 * len(data) + safe_pickle.BUILD_ALLOWANCE * 200, (peak, len(data))


def test_genuine_messages_build_within_their_size():
    """What the robot client sends spends fewer build units than it has bytes."""
    for message in robot_messages():
        for protocol in (4, 5):
            data = pickle.dumps(message, protocol=protocol)
            builder = safe_pickle.Builder(limit=len(data))
            builder.build(safe_pickle.decode(data))
            assert 0 < builder.spent <= len(data)


def test_building_spends_one_unit_a_slot_and_a_byte_and_stops_at_the_limit():
    """[1, 2, (3, 4)]: a list of 3 slots and a tuple of 2, each container one more: 7 units; an
    array of 6 uint8 bytes inside the observation's dict: its bytes."""
    decoded = safe_pickle.decode(pickle.dumps([1, 2, (3, 4)], protocol=4))
    builder = safe_pickle.Builder(limit=7)
    assert builder.build(decoded) == [1, 2, (3, 4)] and builder.spent == 7
    with pytest.raises(safe_pickle.Refused) as refusal:
        safe_pickle.Builder(limit=6).build(decoded)
    assert str(refusal.value) == (
        "a message that builds over 6 slots and array bytes: memo references share one value many times"
    )
    array = safe_pickle.Builder(limit=100)
    assert array.build(safe_pickle.decode(pickle.dumps(np.arange(6, dtype=np.uint8), protocol=5))).tolist() == list(range(6))  # fmt: skip
    assert array.spent == 6


def test_what_follows_or_breaks_a_pickle_is_refused_in_exact_words():
    data = pickle.dumps(None, protocol=4)
    with pytest.raises(safe_pickle.Refused) as refusal:
        safe_pickle.decode(data + b"ab")
    assert str(refusal.value) == "2 bytes after the pickle's STOP opcode"
    with pytest.raises(safe_pickle.Refused) as refusal:
        safe_pickle.decode(data[:-1])  # no STOP: genops runs out of bytes
    assert str(refusal.value) == "a malformed pickle (ValueError)"


DTYPE = "a numpy dtype other than bool, int, uint or float as numpy writes one: "
RECONSTRUCT = "a numpy array not as numpy pickles one (_reconstruct, then its state): "
FROMBUFFER = "a numpy array not as numpy pickles one (_frombuffer(data, dtype, shape, order)): "
SCALAR = "a numpy scalar not as numpy pickles one (scalar(dtype, bytes)): "
SHARE = ": real messages share only atoms, globals, dtypes and tuples of atoms"
FRONT = crafted.global_("numpy._core.numeric", "_frombuffer")
RULES = {
    # dtype_of: numpy's dtype(code, False, True), BUILD (3, order, None, None, None, -1, -1, 0)
    "dtype NEWOBJ": (crafted.dtype(op=pickle.NEWOBJ), DTYPE + "made by NEWOBJ"),
    "dtype two args": (crafted.dtype(tup(s("u1"), F)), DTYPE + "dtype of 2 arguments, not (code, False, True)"),
    "dtype code not str": (crafted.dtype(tup(i(1), F, T)), DTYPE + "its code is a int"),
    "dtype object": (crafted.dtype(tup(s("O8"), F, T)), DTYPE + "its code is none of b1 f2 f4 f8 i1 i2 i4 i8 u1 u2 u4 u8"),
    "dtype align True": (crafted.dtype(tup(s("u1"), T, T)), DTYPE + "its second argument (align) is not False"),
    "dtype align 0": (crafted.dtype(tup(s("u1"), i(0), T)), DTYPE + "its second argument (align) is not False"),
    "dtype copy False": (crafted.dtype(tup(s("u1"), F, F)), DTYPE + "its third argument (copy) is not True"),
    "dtype copy 1": (crafted.dtype(tup(s("u1"), F, i(1))), DTYPE + "its third argument (copy) is not True"),
    "dtype unbuilt": (crafted.scalar(tup(crafted.global_("numpy", "dtype") + BAD_ARGS + pickle.REDUCE, b(b"\x07"))), DTYPE + "no BUILD gave it its state"),
    "dtype list state": (crafted.dtype(BAD_ARGS, pickle.EMPTY_LIST), DTYPE + "its state is a list of 0, not of 8"),
    "dtype 7-state": (crafted.dtype(BAD_ARGS, tup(i(3), s("|"), N, N, N, i(-1), i(-1))), DTYPE + "its state is a tuple of 7, not of 8"),
    "dtype order !": (crafted.dtype(BAD_ARGS, dtype_state("!")), DTYPE + "its byte order is none of <>|="),
    "dtype order <>": (crafted.dtype(BAD_ARGS, dtype_state("<>")), DTYPE + "its byte order is none of <>|="),
    "dtype order int": (crafted.dtype(BAD_ARGS, tup(i(3), i(0), N, N, N, i(-1), i(-1), i(0))), DTYPE + "its byte order is none of <>|="),
    "dtype version 4": (crafted.dtype(BAD_ARGS, tup(i(4), s("|"), N, N, N, i(-1), i(-1), i(0))), DTYPE + "its state's version is not 3"),
    "dtype version True": (crafted.dtype(BAD_ARGS, tup(T, s("|"), N, N, N, i(-1), i(-1), i(0))), DTYPE + "its state's version is not 3"),
    "dtype subarray": (crafted.dtype(BAD_ARGS, dtype_state("|", s("x"), N, N, i(-1), i(-1), i(0))), DTYPE + "its state's subarray is not None"),
    "dtype names": (crafted.dtype(BAD_ARGS, dtype_state("|", N, s("x"), N, i(-1), i(-1), i(0))), DTYPE + "its state's names is not None"),
    "dtype fields": (crafted.dtype(BAD_ARGS, dtype_state("|", N, N, s("x"), i(-1), i(-1), i(0))), DTYPE + "its state's fields is not None"),
    "dtype item size": (crafted.dtype(BAD_ARGS, dtype_state("|", N, N, N, i(2), i(-1), i(0))), DTYPE + "its state's item size is not -1"),
    "dtype alignment": (crafted.dtype(BAD_ARGS, dtype_state("|", N, N, N, i(-1), i(2), i(0))), DTYPE + "its state's alignment is not -1"),
    "dtype flags": (crafted.dtype(BAD_ARGS, dtype_state("|", N, N, N, i(-1), i(-1), i(63))), DTYPE + "its state's flags is not 0"),
    "dtype a str": (crafted.scalar(tup(s("u1"), b(b"\x07"))), "a str of 2 where a numpy dtype belongs"),
    "dtype a scalar": (crafted.scalar(tup(crafted.scalar(), b(b"\x07"))), "a Call where a numpy dtype belongs"),
    # array_from: a shape of at most 8 sizes, and exactly its bytes
    "shape a list": (crafted.array(shape=pickle.EMPTY_LIST + pickle.MARK + i(6) + pickle.APPENDS), "an array shape that is a list of 1: not a tuple"),
    "shape 9 dims": (crafted.array(shape=tup(*[i(1)] * 9), raw=b(b"\x05")), "an array shape that is a tuple of 9: over 8 dimensions"),
    "shape bool size": (crafted.array(shape=tup(T, i(6))), "an array shape that is a tuple of 2: a size that is not an int"),
    "shape float size": (crafted.array(shape=tup(pickle.BINFLOAT + bytes(8), i(6))), "an array shape that is a tuple of 2: a size that is not an int"),
    "shape negative size": (crafted.array(shape=tup(i(6), i(-1))), "an array shape that is a tuple of 2: a negative size"),
    "data a str": (crafted.array(raw=s("abcdef")), "an array not from bytes: its data is a str of 6"),
    "data short": (crafted.array(raw=b(bytes(5))), "an array whose shape claims 6 items of 1 bytes: its data is a bytes of 5"),
    "data long f4": (crafted.array(dtype_=f4("<"), raw=b(bytes(25))), "an array whose shape claims 6 items of 4 bytes: its data is a bytes of 25"),
    # reconstructed_array: _reconstruct(ndarray, (0,), b'b'), BUILD (1, shape, dtype, fortran, bytes)
    "reconstruct NEWOBJ": (crafted.array(op=pickle.NEWOBJ), RECONSTRUCT + "made by NEWOBJ"),
    "reconstruct two args": (crafted.array(args=tup(crafted.global_("numpy", "ndarray"), i(0) + pickle.TUPLE1)), RECONSTRUCT + "_reconstruct of 2 arguments, not 3"),
    "reconstruct of dtype": (crafted.array(args=tup(crafted.global_("numpy", "dtype"), i(0) + pickle.TUPLE1, b(b"b"))), RECONSTRUCT + "its first argument is not numpy.ndarray"),
    "reconstruct of a str": (crafted.array(args=tup(s("x"), i(0) + pickle.TUPLE1, b(b"b"))), RECONSTRUCT + "its first argument is not numpy.ndarray"),
    "reconstruct shape (1,)": (crafted.array(args=tup(crafted.global_("numpy", "ndarray"), i(1) + pickle.TUPLE1, b(b"b"))), RECONSTRUCT + "its second argument (shape) is not (0,)"),
    "reconstruct tag c": (crafted.array(args=tup(crafted.global_("numpy", "ndarray"), i(0) + pickle.TUPLE1, b(b"c"))), RECONSTRUCT + "its third argument (dtype) is not b'b'"),
    "reconstruct unbuilt": (crafted.global_("numpy._core.multiarray", "_reconstruct") + crafted.ARRAY_ARGS + pickle.REDUCE, RECONSTRUCT + "no BUILD gave it its state"),
    "reconstruct 4-state": (crafted.global_("numpy._core.multiarray", "_reconstruct") + crafted.ARRAY_ARGS + pickle.REDUCE + tup(i(1), tup(i(6)), crafted.dtype(), F) + pickle.BUILD, RECONSTRUCT + "its state is a tuple of 4, not of 5"),
    "reconstruct dict state": (crafted.global_("numpy._core.multiarray", "_reconstruct") + crafted.ARRAY_ARGS + pickle.REDUCE + pickle.EMPTY_DICT + pickle.BUILD, RECONSTRUCT + "its state is a dict of 0, not of 5"),
    "reconstruct version 2": (crafted.array(version=i(2)), RECONSTRUCT + "its state's version is not 1"),
    "reconstruct fortran int": (crafted.array(fortran=i(0)), RECONSTRUCT + "its state's fortran flag is a int, not a bool"),
    # buffer_array: _frombuffer(bytes, dtype, shape, order)
    "frombuffer NEWOBJ": (FRONT + tup(b(bytes(6)), crafted.dtype(), tup(i(6)), s("C")) + pickle.NEWOBJ, FROMBUFFER + "made by NEWOBJ"),
    "frombuffer built": (crafted.buffer_array(after=N + pickle.BUILD), FROMBUFFER + "given a state by BUILD"),
    "frombuffer 5 args": (crafted.buffer_array(extra=N), FROMBUFFER + "5 arguments, not 4"),
    "frombuffer 3 args": (FRONT + tup(b(bytes(6)), crafted.dtype(), tup(i(6))) + pickle.REDUCE, FROMBUFFER + "3 arguments, not 4"),
    "frombuffer order X": (crafted.buffer_array(order=s("X")), FROMBUFFER + "its order is neither 'C' nor 'F'"),
    "frombuffer order int": (crafted.buffer_array(order=i(0)), FROMBUFFER + "its order is neither 'C' nor 'F'"),
    "frombuffer short": (crafted.buffer_array(raw=b(bytes(5))), "an array whose shape claims 6 items of 1 bytes: its data is a bytes of 5"),
    # numpy_scalar: scalar(dtype, bytes of one item)
    "scalar NEWOBJ": (crafted.scalar(op=pickle.NEWOBJ), SCALAR + "made by NEWOBJ"),
    "scalar built": (crafted.scalar(after=N + pickle.BUILD), SCALAR + "given a state by BUILD"),
    "scalar 3 args": (crafted.scalar(tup(crafted.dtype(), b(b"\x07"), N)), SCALAR + "3 arguments, not 2"),
    "scalar 1 arg": (crafted.scalar(tup(crafted.dtype())), SCALAR + "1 arguments, not 2"),
    "scalar str data": (crafted.scalar(tup(crafted.dtype(), s("x"))), "a numpy scalar whose data is a str of 1: not bytes"),
    "scalar 2 bytes": (crafted.scalar(tup(crafted.dtype(), b(b"\x07\x07"))), "a numpy scalar of 1 bytes whose data is a bytes of 2: not one item's bytes"),
    "scalar f4 of 1 byte": (crafted.scalar(tup(f4("<"), b(b"\x07"))), "a numpy scalar of 4 bytes whose data is a bytes of 1: not one item's bytes"),
    "ndarray called": (crafted.global_("numpy", "ndarray") + tup(tup(i(2))) + pickle.REDUCE, "numpy.ndarray called: arrays are rebuilt only as numpy pickles them"),
    # building
    "bytes value": (b(b"xy"), "a bytes of 2 outside an array: no message field is bytes"),
    "bare global": (crafted.global_("numpy", "dtype"), "a bare global where a value belongs"),
    "numpy cannot shape": (crafted.array(shape=tup(long(2**62), long(2**62), i(0)), raw=b(b"")), "a value numpy or the message type refused (ValueError)"),
    # the stack machine
    "APPEND on a dict": (pickle.EMPTY_DICT + N + pickle.APPEND, "APPEND(S) on a dict of 0: only onto a list"),
    "SETITEM on a list": (pickle.EMPTY_LIST + s("k") + N + pickle.SETITEM, "SETITEM(S) on a list of 0: only onto a dict"),
    "SETITEMS of three": (pickle.EMPTY_DICT + pickle.MARK + s("k") + N + s("j") + pickle.SETITEMS, "SETITEM(S) on a dict of 0 of 3 items: not key-value pairs"),
    "int key": (pickle.EMPTY_DICT + i(1) + N + pickle.SETITEM, "a dict key that is a int: keys are str in every message"),
    "key repeated": (pickle.EMPTY_DICT + pickle.MARK + s("kk") + N + s("kk") + N + pickle.SETITEMS, "a dict key repeated (2 characters)"),
    "global of an int module": (i(1) + s("x") + pickle.STACK_GLOBAL, "STACK_GLOBAL of names that are not str: its module is a int"),
    "global of an int name": (s("numpy") + i(1) + pickle.STACK_GLOBAL, "STACK_GLOBAL of names that are not str: its name is a int"),
    "REDUCE of a str": (s("x") + pickle.EMPTY_TUPLE + pickle.REDUCE, "REDUCE of a str of 1: only of an allowed global"),
    "NEWOBJ of a list": (pickle.EMPTY_LIST + pickle.EMPTY_TUPLE + pickle.NEWOBJ, "NEWOBJ of a list of 0: only of an allowed global"),
    "REDUCE on a list": (crafted.global_("numpy", "dtype") + pickle.EMPTY_LIST + pickle.REDUCE, "REDUCE of a Global on a list of 0: its arguments are a tuple"),
    "BUILD on a dict": (pickle.EMPTY_DICT + N + pickle.BUILD, "BUILD on a dict of 0: only on the object just constructed"),
    "BUILD twice": (crafted.dtype() + N + pickle.BUILD, "BUILD on a Call already built: only once"),
    "memo of a dict": (tup(pickle.EMPTY_DICT + pickle.MEMOIZE, crafted.get(0)), "a memo reference to a dict of 0" + SHARE),
    "memo of a scalar": (tup(crafted.scalar() + pickle.MEMOIZE, crafted.get(0)), "a memo reference to a Call" + SHARE),
    "memo never stored": (crafted.get(3), "a memo reference to an entry the stream never stored"),
    "nested too deep": (pickle.EMPTY_LIST * 9 + pickle.APPEND * 8, "values nested deeper than 10: real messages nest at most 7 deep"),
    "int over 64 bits": (pickle.LONG1 + bytes([9]) + (2**63).to_bytes(9, "little", signed=True), "an integer over 64 bits"),
    "DUP opcode": (N + pickle.DUP + pickle.TUPLE2, "the opcode DUP: not one LeRobot's robot client sends"),
}  # fmt: skip


@pytest.mark.parametrize("name", list(RULES))
def test_each_refusal_names_the_one_rule_it_breaks(name):
    """A breach of one rule of a builder or of the decoder, alone inside an otherwise genuine
    observation, is refused in words that name that rule (and the type or size, never the value)."""
    value, refusal = RULES[name]
    with pytest.raises(safe_pickle.Refused) as error:
        decoded_front(value)
    assert str(error.value) == refusal


MESSAGE = "a TimedObservation not as pickle writes one (NEWOBJ, then BUILD with its fields): "
WHOLE_RULES = {
    "REDUCE": (MESSAGE_BREACHES["REDUCE"], MESSAGE + "made by REDUCE"),
    "NEWOBJ args": (MESSAGE_BREACHES["NEWOBJ args"], MESSAGE + "NEWOBJ on 1 arguments, not none"),
    "unbuilt": (MESSAGE_BREACHES["unbuilt"], MESSAGE + "no BUILD gave it its fields"),
    "tuple state": (MESSAGE_BREACHES["tuple state"], MESSAGE + "its state is a tuple of 2, not a dict"),
    "field missing": (MESSAGE_BREACHES["field missing"], MESSAGE + "its state lacks must_go"),
    "fields missing": (crafted.message(crafted.instance(crafted.HELPERS, "TimedObservation", crafted.fields(timestamp=N, timestep=N))), MESSAGE + "its state lacks must_go, observation"),
    "field added": (MESSAGE_BREACHES["field added"], MESSAGE + "its state has 1 keys besides them"),
    "protocol 3": (pickle.dumps(None, protocol=3), "pickle protocol 3: LeRobot's client sends protocol 4 or 5"),
    "no MARK": (b"\x80\x04" + pickle.TUPLE + b".", "an opcode needs a MARK the stream did not set"),
    "TUPLE2 of one": (b"\x80\x04N" + pickle.TUPLE2 + b".", "an opcode needs more values than the stream pushed"),
    "APPEND on nothing": (b"\x80\x04(N" + pickle.APPEND + b"t.", "an opcode needs a value the stream did not push"),
    "memo store of nothing": (b"\x80\x04" + pickle.MEMOIZE + b"N.", "a memo store of nothing"),
    "two values": (b"\x80\x04NN.", "a pickle that leaves other than one value: 2 values"),
    "open MARK": (b"\x80\x04(N.", "a pickle that leaves other than one value: a MARK it never closed"),
    "too many opcodes": (b"\x80\x04" + pickle.MARK + N * safe_pickle.MAX_OPCODES + pickle.TUPLE + b".", "over 10000 opcodes: real messages have a few hundred"),
    "a list": (pickle.dumps([1, 2]), "expected a pickled TimedObservation, got a list of 2"),
    "a global outside the list": (crafted.message(crafted.global_("os", "system")), "refused the global os.system: not a type LeRobot's robot client sends"),
    "a global of odd characters": (crafted.message(crafted.global_("os", "sys tem")), "refused the global a global named in 10 characters: not a type LeRobot's robot client sends"),
}  # fmt: skip


@pytest.mark.parametrize("name", list(WHOLE_RULES))
def test_each_refusal_of_a_whole_message_names_the_one_rule_it_breaks(name):
    data, refusal = WHOLE_RULES[name]
    with pytest.raises(safe_pickle.Refused) as error:
        safe_pickle.loads(data, TimedObservation)
    assert str(error.value) == refusal

