"""Pickles an attacker on the robot's network would send, written opcode by opcode from the globals a
robot client's messages name and from builtins alone (issue "The policy server survives a hostile
network"). Each is small; what it would do to a plain or allow-listed unpickler is in its docstring."""

import pickle
import struct


def text(value: str) -> bytes:
    data = value.encode()
    return pickle.BINUNICODE + struct.pack("<I", len(data)) + data


def global_(module: str, name: str) -> bytes:
    return text(module) + text(name) + pickle.STACK_GLOBAL


def integer(value: int) -> bytes:
    return pickle.BININT + struct.pack("<i", value)


def data(value: bytes) -> bytes:
    return pickle.BINBYTES + struct.pack("<I", len(value)) + value


def get(index: int) -> bytes:
    return pickle.LONG_BINGET + struct.pack("<I", index)


def message(*parts: bytes, protocol: int = 4) -> bytes:
    return pickle.PROTO + bytes([protocol]) + b"".join(parts) + pickle.STOP


def instance(module: str, name: str, state: bytes) -> bytes:
    """A dataclass as pickle writes one: NEWOBJ of its class on (), then BUILD with `state`."""
    return global_(module, name) + pickle.EMPTY_TUPLE + pickle.NEWOBJ + state + pickle.BUILD


def fields(**values: bytes) -> bytes:
    """A dict {name: value} of already-pickled values."""
    items = b"".join(text(k) + v for k, v in values.items())
    return pickle.EMPTY_DICT + pickle.MARK + items + pickle.SETITEMS


HELPERS = "lerobot.async_inference.helpers"


def observation(values: bytes, timestep: bytes = integer(0)) -> bytes:
    """A TimedObservation whose `observation` dict is `values` (pickled)."""
    state = fields(
        timestamp=pickle.BINFLOAT + struct.pack(">d", 1.0),
        timestep=timestep,
        observation=values,
        must_go=pickle.NEWTRUE,
    )
    return message(instance(HELPERS, "TimedObservation", state))


def numpy_dtype(code: str, flag: int = 0) -> bytes:
    state = (
        pickle.MARK
        + integer(3)
        + text("|")
        + pickle.NONE * 3
        + integer(-1) * 2
        + integer(flag)
        + pickle.TUPLE
    )
    return (
        global_("numpy", "dtype") + text(code) + pickle.NEWFALSE + pickle.NEWTRUE + pickle.TUPLE3
        + pickle.REDUCE + state + pickle.BUILD
    )  # fmt: skip


def object_array() -> bytes:
    """numpy's own pickle of an object array of shape (2,), with an empty list as its data: numpy
    2.2's `__setstate__` segfaults on it (every global on the allow list)."""
    reconstruct = global_("numpy._core.multiarray", "_reconstruct") + global_("numpy", "ndarray")
    args = integer(0) + pickle.TUPLE1 + data(b"b") + pickle.TUPLE3
    state = (
        pickle.MARK + integer(1) + integer(2) + pickle.TUPLE1 + numpy_dtype("O8", 63) + pickle.NEWFALSE
        + pickle.EMPTY_LIST + pickle.TUPLE
    )  # fmt: skip
    return observation(fields(front=reconstruct + args + pickle.REDUCE + state + pickle.BUILD))


def deep_tuple_key(depth: int = 300_000) -> bytes:
    """A dict key that is a tuple nested `depth` deep (builtins only): hashing it recurses in C
    past the stack."""
    key = pickle.NONE + pickle.TUPLE1 * depth
    return observation(pickle.EMPTY_DICT + key + pickle.NONE + pickle.SETITEM)


def shared_tuple_key(levels: int = 40) -> bytes:
    """A dict key t_levels, t_k = (t_{k-1}, t_{k-1}) through memo references (builtins only):
    hashing it hashes 2^levels tuples in C with the GIL held."""
    key = pickle.NONE + pickle.MEMOIZE
    for k in range(levels):
        key += get(k) + get(k) + pickle.TUPLE2 + pickle.MEMOIZE
    return observation(pickle.EMPTY_DICT + key + pickle.NONE + pickle.SETITEM)


def shared_list_policy_type(levels: int = 40) -> bytes:
    """A RemotePolicyConfig whose policy_type is a list `levels` deep, each level holding the one
    below twice through memo references: a refusal that formats it with `!r` grows without end."""
    value = pickle.EMPTY_LIST + pickle.MEMOIZE
    for k in range(levels):  # list k + 1 = [list k, list k], memo entry k + 1
        value += pickle.EMPTY_LIST + pickle.MEMOIZE + pickle.MARK + get(k) + get(k) + pickle.APPENDS
    state = fields(
        policy_type=value,
        pretrained_name_or_path=text("/ckpt"),
        lerobot_features=pickle.EMPTY_DICT,
        actions_per_chunk=integer(8),
        device=text("cpu"),
        rename_map=pickle.EMPTY_DICT,
    )
    return message(instance(HELPERS, "RemotePolicyConfig", state))


def build_on_a_global(module: str, name: str, attribute: str, value: bytes) -> bytes:
    """BUILD with slot state on an allowed class or function: an unpickler calls
    setattr(global, attribute, value), for every later client, before the message is refused."""
    slot_state = pickle.NONE + fields(**{attribute: value}) + pickle.TUPLE2
    return observation(global_(module, name) + slot_state + pickle.BUILD)


def array_claiming(shape: tuple[int, ...], payload: bytes) -> bytes:
    """A uint8 array in numpy's protocol 4 form whose shape claims more items than its bytes hold."""
    reconstruct = global_("numpy._core.multiarray", "_reconstruct") + global_("numpy", "ndarray")
    args = integer(0) + pickle.TUPLE1 + data(b"b") + pickle.TUPLE3
    dims = pickle.MARK + b"".join(integer(n) for n in shape) + pickle.TUPLE
    state = (
        pickle.MARK + integer(1) + dims + numpy_dtype("u1") + pickle.NEWFALSE + data(payload) + pickle.TUPLE
    )
    return observation(fields(front=reconstruct + args + pickle.REDUCE + state + pickle.BUILD))


def stride_zero_tensor() -> bytes:
    """torch's tensor rebuild, with which a 588-byte message makes a 16000 x 16000 x 3 image over
    one stored float (stride 0): refused by its name, before an argument is read."""
    rebuild = global_("torch._utils", "_rebuild_tensor_v2")
    return observation(fields(front=rebuild + pickle.EMPTY_TUPLE + pickle.REDUCE))


def tuple_of(*items: bytes) -> bytes:
    return pickle.MARK + b"".join(items) + pickle.TUPLE


DTYPE_ARGS = tuple_of(text("u1"), pickle.NEWFALSE, pickle.NEWTRUE)
DTYPE_STATE = tuple_of(
    integer(3), text("|"), pickle.NONE, pickle.NONE, pickle.NONE, integer(-1), integer(-1), integer(0)
)


def dtype(args: bytes = DTYPE_ARGS, state: bytes = DTYPE_STATE, op: bytes = pickle.REDUCE) -> bytes:
    """numpy's pickle of dtype('u1'), or of what `args`, `state` and `op` make of it."""
    return global_("numpy", "dtype") + args + op + state + pickle.BUILD


ARRAY_ARGS = tuple_of(global_("numpy", "ndarray"), integer(0) + pickle.TUPLE1, data(b"b"))


def array(
    args: bytes = ARRAY_ARGS, version: bytes = integer(1), shape: bytes = tuple_of(integer(2), integer(3)),
    dtype_: bytes | None = None, fortran: bytes = pickle.NEWFALSE, raw: bytes = data(bytes(range(6))),
    op: bytes = pickle.REDUCE,
) -> bytes:  # fmt: skip
    """numpy's protocol 4 pickle of np.arange(6, dtype=uint8).reshape(2, 3), or a variant of it."""
    state = tuple_of(version, shape, dtype() if dtype_ is None else dtype_, fortran, raw)
    return global_("numpy._core.multiarray", "_reconstruct") + args + op + state + pickle.BUILD


def buffer_array(
    raw: bytes = data(bytes(range(6))), shape: bytes = tuple_of(integer(2), integer(3)), order: bytes = text("C"),
    extra: bytes = b"", after: bytes = b"",
) -> bytes:  # fmt: skip
    """numpy's protocol 5 pickle of the same array (_frombuffer), or a variant of it."""
    args = tuple_of(raw, dtype(), shape, order, extra)
    return global_("numpy._core.numeric", "_frombuffer") + args + pickle.REDUCE + after


def scalar(args: bytes = b"", op: bytes = pickle.REDUCE, after: bytes = b"") -> bytes:
    """numpy's pickle of np.uint8(7), or a variant of it."""
    args = args or tuple_of(dtype(), data(b"\x07"))
    return global_("numpy._core.multiarray", "scalar") + args + op + after


def shared_tuple_list(width: int = 4000, references: int = 5000) -> bytes:
    """An observation holding a list of `references` memo references to one tuple of `width` Nones
    (about 14 KB): a decoder that builds the shared tuple once per reference makes width x
    references slots (20 million here, seconds and hundreds of MB)."""
    shared = pickle.MARK + pickle.NONE * width + pickle.TUPLE + pickle.MEMOIZE
    refs = pickle.BINGET + b"\x00"
    items = pickle.EMPTY_LIST + pickle.MARK + shared + refs * (references - 1) + pickle.APPENDS
    return observation(fields(front=items))


def shared_bytes_arrays(size: int = 1 << 20, arrays: int = 1000) -> bytes:
    """An observation holding `arrays` protocol 5 arrays whose data is one memoized bytes object of
    `size` bytes (a 1 MB message): a decoder that copies the bytes into each array makes arrays x
    size bytes (1 GB here)."""
    frombuffer = global_("numpy._core.numeric", "_frombuffer") + pickle.MEMOIZE  # memo 0
    first = frombuffer + pickle.MARK + data(bytes(size)) + pickle.MEMOIZE + numpy_dtype("u1") + pickle.MEMOIZE
    first += pickle.MARK + integer(size) + pickle.TUPLE + pickle.MEMOIZE + text("C") + pickle.MEMOIZE + pickle.TUPLE
    first += pickle.REDUCE  # memo 1 the bytes, 2 the dtype, 3 the shape, 4 the order
    again = get(0) + pickle.MARK + get(1) + get(2) + get(3) + get(4) + pickle.TUPLE + pickle.REDUCE
    items = pickle.EMPTY_LIST + pickle.MARK + first + again * (arrays - 1) + pickle.APPENDS
    return observation(fields(front=items))


def shared_array(references: int = 1000) -> bytes:
    """An observation holding `references` memo references to one 1 MB array: a decoder that
    rebuilds the shared array per reference makes a copy each time (1 GB here)."""
    size = 1 << 20
    array_ = (
        global_("numpy._core.numeric", "_frombuffer") + pickle.MARK + data(bytes(size)) + numpy_dtype("u1")
        + pickle.MARK + integer(size) + pickle.TUPLE + text("C") + pickle.TUPLE + pickle.REDUCE + pickle.MEMOIZE
    )  # fmt: skip
    items = pickle.EMPTY_LIST + pickle.MARK + array_ + get(0) * (references - 1) + pickle.APPENDS  # memo 0: the array
    return observation(fields(front=items))


def memoized_again(width: int = 4990) -> bytes:
    """One tuple of `width` Nones stored in the memo `width` times (10 KB): a decoder that judges
    the tuple at each MEMOIZE scans width^2 items (25 million here, over a second)."""
    return pickle.PROTO + b"\x04" + pickle.MARK + pickle.NONE * width + pickle.TUPLE + pickle.MEMOIZE * width + pickle.STOP
