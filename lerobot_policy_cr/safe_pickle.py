"""Decoding what LeRobot's robot client sends, without executing it: no byte from a client runs code,
calls a function on arguments nobody checked, or changes anything outside the message.

LeRobot's async-inference messages are pickles (`RemotePolicyConfig`, `TimedObservation`). An
unpickler executes its input, even one whose `find_class` resolves only allow-listed globals:
REDUCE calls what the stream names on whatever the stream built, BUILD sets attributes on whatever
the stack holds (an allowed class or function, for every later client), dict keys are hashed in C
(a tuple nested 300,000 deep overflows the C stack; one shared through memo references 2^40 times
hashes for hours with the GIL held), and numpy's `__setstate__` trusts its state (an object
array of the wrong length segfaults it). Checking the stream first and then unpickling it would
leave each of these to a check of what the unpickler will do. So `loads` never unpickles: the
decoder below reads the opcodes (`pickletools.genops`) as a small stack machine over plain values,
and only then are the message's types built, each from values it checks.

Decoding builds only atoms (None, bool, int, float, str, bytes), tuples, lists, dicts with str keys
and two records: `Global` (a name in `GLOBALS`; any other is refused by name) and `Call` (REDUCE or
NEWOBJ of a `Global`, with the state of a BUILD that follows it). Nothing is called, set or hashed
but str. Building then makes a dataclass from exactly its field names, a numeric dtype from its
short code, an array from raw bytes whose length is its shape times its item size (so no view
claims more than its bytes hold) and a numpy scalar from exactly one item's bytes.

The limits are those of real messages, recorded from LeRobot's robot client (`hw_to_dataset_features`
instructions; observations of floats, numpy scalars, uint8 camera and uint16 depth arrays and a task
string, pickled at protocol 4 as Python 3.12 does and at 5 as 3.14 does; tests/test_safe_pickle.py):
- only the opcodes in `OPCODES`, which those messages use;
- at most `MAX_OPCODES` opcodes (the recorded messages: 130 to 370; a full decode at the limit
  takes about 10 ms) and nesting at most
  `MAX_DEPTH` deep (the recorded messages: 7);
- a memo reference only to an atom, a `Global`, a dtype or a tuple of atoms (a tuple judged once,
  when made): real messages share interned strings, globals, dtypes and shape tuples, never a
  container of containers, so no decoded value is a DAG that would grow when walked;
- building spends at most `len(data) + BUILD_ALLOWANCE` units (`Builder`: a unit is one slot of a
  container made or one byte of an array made; real messages spend fewer than their length). A
  shared value is built once per reference, so this, not the stream, bounds what building makes.
  With at most `MAX_OPCODES` values decoded, loading takes time linear in the message and memory
  of at most about 200 bytes a unit beside the message itself, refused before the allocation
  that would pass the budget (tests/test_safe_pickle.py: a 14 KB message of 5,000 references to
  one 4,000-slot tuple is refused in 0.1 s at a 0.7 MB peak; 1,000 arrays over one shared 1 MB
  bytes object in 0.1 s at 2.3 MB);
- BUILD only on the `Call` just made, once; a global's attributes are never set.
Torch tensors are refused: LeRobot's robots return numpy arrays and numbers.

A refusal (`Refused`, an `UnpicklingError`) names the opcode, global or field and its type or size,
never the client's value.
"""

import math
import pickle
import pickletools
import re
from dataclasses import dataclass, fields

import numpy as np
from lerobot.async_inference.helpers import RemotePolicyConfig, TimedObservation

MAX_OPCODES = 10_000
MAX_DEPTH = 10
BUILD_ALLOWANCE = 1 << 16  # build units past the message's length (`Builder`)
PROTOCOLS = (4, 5)
NUMERIC_DTYPES = {"b1", "u1", "u2", "u4", "u8", "i1", "i2", "i4", "i8", "f2", "f4", "f8"}
OPCODES = {
    *("PROTO", "FRAME", "STOP", "MARK", "MEMOIZE", "BINGET", "LONG_BINGET"),
    *("NONE", "NEWTRUE", "NEWFALSE", "BININT", "BININT1", "BININT2", "LONG1", "BINFLOAT"),
    *("SHORT_BINUNICODE", "BINUNICODE", "BINUNICODE8", "SHORT_BINBYTES", "BINBYTES", "BINBYTES8"),
    *("BYTEARRAY8", "EMPTY_TUPLE", "TUPLE1", "TUPLE2", "TUPLE3", "TUPLE", "EMPTY_LIST", "APPEND"),
    *("APPENDS", "EMPTY_DICT", "SETITEM", "SETITEMS", "STACK_GLOBAL", "REDUCE", "NEWOBJ", "BUILD"),
}
ATOMS = (type(None), bool, int, float, str, bytes)
CONSTANTS = {"NONE": None, "NEWTRUE": True, "NEWFALSE": False, "EMPTY_TUPLE": ()}
PUSHES = {"BININT", "BININT1", "BININT2", "LONG1", "BINFLOAT", "SHORT_BINUNICODE", "BINUNICODE", "BINUNICODE8",
          "SHORT_BINBYTES", "BINBYTES", "BINBYTES8", "BYTEARRAY8"}  # fmt: skip
PLAIN_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_.]{0,99}")


class Refused(pickle.UnpicklingError):
    """A message LeRobot's robot client would not send."""


class RefusedGlobal(Refused):
    """A pickle named a global outside `GLOBALS`."""

    def __init__(self, module: str, name: str):
        full = f"{module}.{name}"
        self.global_name = full if PLAIN_NAME.fullmatch(full) else None
        named = full if self.global_name else f"a global named in {len(full)} characters"
        super().__init__(f"refused the global {named}: not a type LeRobot's robot client sends")


def describe(value) -> str:
    """A value's type and size, for a refusal: never the value itself."""
    size = f" of {len(value)}" if isinstance(value, str | bytes | tuple | list | dict) else ""
    return f"a {type(value).__name__}{size}"


@dataclass(eq=False)
class Global:
    key: tuple[str, str]


UNSET = object()


@dataclass(eq=False)
class Call:
    """REDUCE (`new=False`) or NEWOBJ of `function` on `args`, with the state of its BUILD."""

    function: Global
    args: tuple
    new: bool
    state: object = UNSET


class Decoder:
    """The opcode stream as a stack machine over plain values (see the module docstring)."""

    def __init__(self):
        self.stack: list = []
        self.marks: list[int] = []
        self.memo: list = []
        self.depths: dict[int, int] = {}  # id -> nesting depth of each container and Call on the stack
        self.atom_tuples: set[int] = set()  # ids of the tuples made of atoms only, judged when made
        # (ids stay valid: no opcode here drops a value, so everything made lives until the end)

    def depth(self, value) -> int:
        return self.depths.get(id(value), 0)

    def made(self, value, *children):
        depth = 1 + max((self.depth(c) for c in children), default=0)
        if depth > MAX_DEPTH:
            raise Refused(f"values nested deeper than {MAX_DEPTH}: real messages nest at most 7 deep")
        self.depths[id(value)] = max(depth, self.depth(value))
        return value

    def pop_mark(self) -> list:
        if not self.marks:
            raise Refused("an opcode needs a MARK the stream did not set")
        start = self.marks.pop()
        items, self.stack[start:] = self.stack[start:], []
        return items

    def pop(self, count: int) -> list:
        if len(self.stack) - (self.marks[-1] if self.marks else 0) < count:
            raise Refused("an opcode needs more values than the stream pushed")
        items, self.stack[-count:] = self.stack[-count:], []
        return items

    def fetch(self, index: int):
        if not 0 <= index < len(self.memo):
            raise Refused("a memo reference to an entry the stream never stored")
        value, shareable = self.memo[index]
        if not shareable:
            raise Refused(
                f"a memo reference to {describe(value)}: real messages share only atoms, globals, "
                "dtypes and tuples of atoms"
            )
        return value

    def store(self) -> None:
        """MEMOIZE: the value and whether a reference may share it (a tuple is judged when made: it
        cannot change, and storing it again costs nothing)."""
        if not self.stack:
            raise Refused("a memo store of nothing")
        value = self.stack[-1]
        shareable = (
            isinstance(value, ATOMS + (Global,))
            or id(value) in self.atom_tuples
            or isinstance(value, tuple) and not value  # EMPTY_TUPLE
            or isinstance(value, Call)
            and value.function.key == ("numpy", "dtype")
        )
        self.memo.append((value, shareable))

    def add_items(self, container, items: list, keyed: bool) -> None:
        """APPEND(S) (`keyed=False`) onto a list, SETITEM(S) onto a dict."""
        if not keyed and isinstance(container, list):
            container.extend(items)
            self.made(container, *items)
            return
        if not keyed or not isinstance(container, dict) or len(items) % 2:
            raise Refused(f"{'SETITEM(S)' if keyed else 'APPEND(S)'} on {describe(container)}")
        for key, value in zip(items[::2], items[1::2], strict=True):
            if not isinstance(key, str):
                raise Refused(f"a dict key that is {describe(key)}: keys are str in every message")
            if key in container:
                raise Refused(f"a dict key repeated ({len(key)} characters)")
            container[key] = value
        self.made(container, *items[1::2])

    def top(self):
        if len(self.stack) <= (self.marks[-1] if self.marks else 0):
            raise Refused("an opcode needs a value the stream did not push")
        return self.stack[-1]

    def step(self, name: str, arg) -> None:  # one branch per opcode
        stack = self.stack
        if name == "PROTO" and arg not in PROTOCOLS:
            raise Refused(f"pickle protocol {arg}: LeRobot's client sends protocol 4 or 5")
        elif name in ("PROTO", "FRAME"):
            pass
        elif name == "MARK":
            self.marks.append(len(stack))
        elif name == "MEMOIZE":
            self.store()
        elif name in ("BINGET", "LONG_BINGET"):
            stack.append(self.fetch(arg))
        elif name in CONSTANTS:
            stack.append(CONSTANTS[name])
        elif name == "LONG1" and not -(2**63) <= arg < 2**63:
            raise Refused("an integer over 64 bits")
        elif name in PUSHES:
            stack.append(bytes(arg) if name == "BYTEARRAY8" else arg)
        elif name in ("TUPLE1", "TUPLE2", "TUPLE3", "TUPLE"):
            items = self.pop_mark() if name == "TUPLE" else self.pop(int(name[-1]))
            made = self.made(tuple(items), *items)
            if all(isinstance(v, ATOMS) for v in items):
                self.atom_tuples.add(id(made))
            stack.append(made)
        elif name in ("EMPTY_LIST", "EMPTY_DICT"):
            stack.append(self.made([] if name == "EMPTY_LIST" else {}))
        elif name in ("APPEND", "SETITEM"):
            items = self.pop(1 if name == "APPEND" else 2)
            self.add_items(self.top(), items, keyed=name == "SETITEM")
        elif name in ("APPENDS", "SETITEMS"):
            items = self.pop_mark()
            self.add_items(self.top(), items, keyed=name == "SETITEMS")
        elif name == "STACK_GLOBAL":
            module, attribute = self.pop(2)
            if not (isinstance(module, str) and isinstance(attribute, str)):
                raise Refused("STACK_GLOBAL of names that are not str")
            if (module, attribute) not in GLOBALS:
                raise RefusedGlobal(module, attribute)
            stack.append(Global((module, attribute)))
        elif name in ("REDUCE", "NEWOBJ"):
            function, args = self.pop(2)
            if not isinstance(function, Global) or not isinstance(args, tuple):
                raise Refused(f"{name} of {describe(function)} on {describe(args)}")
            stack.append(self.made(Call(function, args, new=name == "NEWOBJ"), args))
        elif name == "BUILD":
            target, state = self.pop(2)
            if not isinstance(target, Call) or target.state is not UNSET:
                raise Refused(f"BUILD on {describe(target)}: only on the object just constructed, once")
            target.state = state
            stack.append(self.made(target, state))
        else:  # STOP ends `decode`; every other opcode is refused there
            raise AssertionError(name)


def decode(data: bytes):
    """The plain value (atoms, containers, `Global`s and `Call`s) that `data` pickles."""
    decoder = Decoder()
    try:
        for count, (opcode, arg, position) in enumerate(
            pickletools.genops(data)
        ):  # it ends at STOP or raises
            if count == MAX_OPCODES:
                raise Refused(f"over {MAX_OPCODES} opcodes: real messages have a few hundred")
            if opcode.name not in OPCODES:
                raise Refused(f"the opcode {opcode.name}: not one LeRobot's robot client sends")
            if opcode.name == "STOP" and position + 1 != len(data):
                raise Refused(f"{len(data) - position - 1} bytes after the pickle's STOP opcode")
            if opcode.name != "STOP":
                decoder.step(opcode.name, arg)
    except Refused:
        raise
    except Exception as error:  # noqa: BLE001  genops on bytes from a client: truncated, malformed
        raise Refused(f"a malformed pickle ({type(error).__name__})") from None
    if len(decoder.stack) != 1 or decoder.marks:
        raise Refused("a pickle that leaves other than one value")
    return decoder.stack[0]


def exactly(value, expected) -> bool:
    """value == expected with the same types all the way down (True is not 1, 1.0 is not 1)."""
    if isinstance(expected, tuple):
        return isinstance(value, tuple) and len(value) == len(expected) and all(map(exactly, value, expected))
    return type(value) is type(expected) and value == expected


class Builder:
    """The message's Python value from a decoded one, within a budget of `limit` units: a unit is
    one slot of a container or dataclass made, or one byte of an array or numpy scalar made. A
    value shared through memo references is built once per reference, so the budget, not the
    stream's length, bounds what building makes: a message past it is refused before the
    container or array that would pass it is allocated."""

    def __init__(self, limit: int):
        self.limit, self.spent = limit, 0

    def spend(self, units: int) -> None:
        self.spent += units
        if self.spent > self.limit:
            raise Refused(
                f"a message that builds over {self.limit} slots and array bytes: "
                "memo references share one value many times"
            )

    def build(self, value):
        """Containers item by item, each `Call` by the builder `GLOBALS` names for its global."""
        if isinstance(value, bytes):
            raise Refused(f"{describe(value)} outside an array: no message field is bytes")
        if isinstance(value, ATOMS):
            return value
        if isinstance(value, tuple | list | dict):
            self.spend(1 + len(value))
            if isinstance(value, dict):
                return {key: self.build(v) for key, v in value.items()}
            return type(value)(self.build(v) for v in value)
        if isinstance(value, Call):
            return GLOBALS[value.function.key](value, self)
        raise Refused("a bare global where a value belongs")


MESSAGES = {
    ("lerobot.async_inference.helpers", "RemotePolicyConfig"): RemotePolicyConfig,
    ("lerobot.async_inference.helpers", "TimedObservation"): TimedObservation,
}


def message_instance(call: Call, builder: Builder):
    """A message dataclass as pickle writes one: NEWOBJ with no arguments, BUILD with exactly its fields."""
    cls, state = MESSAGES[call.function.key], call.state
    names = {f.name for f in fields(cls)}
    if not (call.new and call.args == () and isinstance(state, dict) and set(state) == names):
        raise Refused(f"a {cls.__name__} not as pickle writes one: NEWOBJ, then BUILD with its fields")
    builder.spend(len(names))
    return cls(**{key: builder.build(value) for key, value in state.items()})


def dtype_of(call, builder: Builder | None = None) -> np.dtype:  # a dtype spends no units
    """numpy's pickle of a numeric dtype: dtype(code, False, True), BUILD (3, order, None, None,
    None, -1, -1, 0). Object, structured and other dtypes are refused."""
    if not (isinstance(call, Call) and call.function.key == ("numpy", "dtype")):
        raise Refused(f"{describe(call)} where a numpy dtype belongs")
    code, state = call.args[0] if call.args else None, call.state
    if not (
        not call.new
        and isinstance(code, str)
        and code in NUMERIC_DTYPES
        and exactly(call.args[1:], (False, True))
        and isinstance(state, tuple)
        and len(state) == 8
        and isinstance(state[1], str)
        and state[1] in ("<", ">", "|", "=")
        and exactly(state[:1] + state[2:], (3, None, None, None, -1, -1, 0))
    ):
        raise Refused(f"a numpy dtype other than bool, int, uint or float ({sorted(NUMERIC_DTYPES)})")
    return np.dtype(code).newbyteorder(state[1])  # '|' (one byte) and '=' leave it as it is


def array_from(raw, dtype, shape, order: str, builder: Builder) -> np.ndarray:
    """A new array of `shape` from exactly its bytes."""
    dtype = dtype_of(dtype)
    if not (isinstance(shape, tuple) and len(shape) <= 8 and all(type(n) is int and n >= 0 for n in shape)):
        raise Refused(f"an array shape that is {describe(shape)}: a tuple of at most 8 sizes")
    if not isinstance(raw, bytes) or math.prod(shape) * dtype.itemsize != len(raw):
        raise Refused(
            f"an array whose shape claims {math.prod(shape)} items of {dtype.itemsize} bytes; "
            f"its data is {describe(raw)}"
        )
    builder.spend(len(raw))
    return np.frombuffer(raw, dtype).reshape(shape, order=order).copy(order="K")


def reconstructed_array(call: Call, builder: Builder) -> np.ndarray:
    """Protocol 4: _reconstruct(ndarray, (0,), b'b'), BUILD (1, shape, dtype, fortran, bytes)."""
    args, state = call.args, call.state
    if not (
        not call.new
        and len(args) == 3
        and isinstance(args[0], Global)
        and args[0].key == ("numpy", "ndarray")
        and exactly(args[1:], ((0,), b"b"))
        and isinstance(state, tuple)
        and len(state) == 5
        and exactly(state[0], 1)
        and type(state[3]) is bool
    ):
        raise Refused("a numpy array not as numpy pickles one (_reconstruct, then its state)")
    return array_from(state[4], state[2], state[1], "F" if state[3] else "C", builder)


def buffer_array(call: Call, builder: Builder) -> np.ndarray:
    """Protocol 5: _frombuffer(bytes, dtype, shape, order)."""
    args = call.args
    if (
        call.new
        or call.state is not UNSET
        or len(args) != 4
        or not (isinstance(args[3], str) and args[3] in ("C", "F"))
    ):
        raise Refused("a numpy array not as numpy pickles one (_frombuffer(data, dtype, shape, order))")
    return array_from(args[0], args[1], args[2], args[3], builder)


def numpy_scalar(call: Call, builder: Builder) -> np.generic:
    """scalar(dtype, bytes of one item)."""
    args = call.args
    if call.new or call.state is not UNSET or len(args) != 2:
        raise Refused("a numpy scalar not as numpy pickles one (scalar(dtype, bytes))")
    dtype = dtype_of(args[0])
    if not isinstance(args[1], bytes) or len(args[1]) != dtype.itemsize:
        raise Refused(f"a numpy scalar of {dtype.itemsize} bytes whose data is {describe(args[1])}")
    builder.spend(dtype.itemsize)
    return np.frombuffer(args[1], dtype)[0]


def bare_array_type(call: Call, builder: Builder):
    raise Refused("numpy.ndarray called: arrays are rebuilt only as numpy pickles them")


GLOBALS = {
    **dict.fromkeys(MESSAGES, message_instance),
    ("numpy", "dtype"): dtype_of,
    ("numpy", "ndarray"): bare_array_type,
    ("numpy._core.multiarray", "_reconstruct"): reconstructed_array,
    ("numpy._core.numeric", "_frombuffer"): buffer_array,
    ("numpy._core.multiarray", "scalar"): numpy_scalar,
}


def loads(data: bytes, expected: type):
    """Decode `data` (see the module docstring); the message must be an `expected`."""
    decoded = decode(data)
    try:
        value = Builder(limit=len(data) + BUILD_ALLOWANCE).build(decoded)
    except Refused:
        raise
    except Exception as error:  # noqa: BLE001  a check above missed a case: still a refusal, never a crash
        raise Refused(f"a value numpy or the message type refused ({type(error).__name__})") from None
    if not isinstance(value, expected):
        raise Refused(f"expected a pickled {expected.__name__}, got {describe(value)}")
    return value
