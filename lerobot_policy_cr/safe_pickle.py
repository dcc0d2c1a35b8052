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
- only the opcodes in `HANDLERS` (and STOP), which those messages use;
- at most `MAX_OPCODES` opcodes (the recorded messages: 130 to 370; a full decode at the limit
  takes about 10 ms) and nesting at most `MAX_DEPTH` deep (the recorded messages: 7);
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

A refusal (`Refused`, an `UnpicklingError`) names the opcode, global or field, the one rule it
breaks, and its type or size, never the client's value.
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
ATOMS = (type(None), bool, int, float, str, bytes)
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


def require(holds: bool, what: str, rule: str) -> None:
    """Refuse `what` naming the one `rule` it breaks, unless it holds. The rule's words are formatted
    before the check: they may read only what the checks before it established."""
    if not holds:
        raise Refused(f"{what}: {rule}")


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
    """The opcode stream as a stack machine over plain values (see the module docstring): `step` runs
    each opcode by its handler in `HANDLERS`."""

    def __init__(self):
        self.stack: list = []
        self.marks: list[int] = []
        self.memo: list = []
        self.depths: dict[int, int] = {}  # id -> nesting depth of each container and Call on the stack
        self.atom_tuples: set[int] = set()  # ids of the tuples made of atoms only, judged when made
        # (ids stay valid: no opcode here drops a value, so everything made lives until the end)

    def step(self, name: str, arg) -> None:
        """One opcode but STOP (`decode` ends there); one without a handler is refused by its name."""
        handler = HANDLERS.get(name)
        if handler is None:
            raise Refused(f"the opcode {name}: not one LeRobot's robot client sends")
        handler(self, arg)

    def made(self, value, *children):
        """`value`, one level deeper than its deepest child; at most `MAX_DEPTH` deep."""
        depth = 1 + max((self.depths.get(id(c), 0) for c in children), default=0)
        if depth > MAX_DEPTH:
            raise Refused(f"values nested deeper than {MAX_DEPTH}: real messages nest at most 7 deep")
        self.depths[id(value)] = max(depth, self.depths.get(id(value), 0))
        return value

    def push(self, value) -> None:
        self.stack.append(value)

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

    def top(self):
        if len(self.stack) <= (self.marks[-1] if self.marks else 0):
            raise Refused("an opcode needs a value the stream did not push")
        return self.stack[-1]

    def protocol(self, version: int) -> None:
        """PROTO: the protocols Python 3.12 (4) and 3.14 (5) write."""
        if version not in PROTOCOLS:
            raise Refused(f"pickle protocol {version}: LeRobot's client sends protocol 4 or 5")

    def push_int64(self, value: int) -> None:
        """LONG1: an integer a numpy int64 holds, as every integer in a message is."""
        if not -(2**63) <= value < 2**63:
            raise Refused("an integer over 64 bits")
        self.push(value)

    def store(self, _) -> None:
        """MEMOIZE: the top value, and whether a reference may share it (a tuple is judged when made:
        it cannot change, and storing it again costs nothing)."""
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

    def fetch(self, index: int) -> None:
        """BINGET, LONG_BINGET: a stored value that `store` judged shareable."""
        if not 0 <= index < len(self.memo):
            raise Refused("a memo reference to an entry the stream never stored")
        value, shareable = self.memo[index]
        if not shareable:
            raise Refused(
                f"a memo reference to {describe(value)}: real messages share only atoms, globals, "
                "dtypes and tuples of atoms"
            )
        self.push(value)

    def make_tuple(self, items: list) -> None:
        """TUPLE1/2/3, TUPLE: noted when made of atoms only, for `store`."""
        made = self.made(tuple(items), *items)
        if all(isinstance(v, ATOMS) for v in items):
            self.atom_tuples.add(id(made))
        self.push(made)

    def append(self, items: list) -> None:
        """APPEND(S): onto a list."""
        container = self.top()
        if not isinstance(container, list):
            raise Refused(f"APPEND(S) on {describe(container)}: only onto a list")
        container.extend(items)
        self.made(container, *items)

    def set_items(self, items: list) -> None:
        """SETITEM(S): pairs of a str key, new to the dict, and its value, onto a dict."""
        container = self.top()
        if not isinstance(container, dict):
            raise Refused(f"SETITEM(S) on {describe(container)}: only onto a dict")
        if len(items) % 2:
            raise Refused(f"SETITEM(S) on {describe(container)} of {len(items)} items: not key-value pairs")
        for key, value in zip(items[::2], items[1::2], strict=True):
            if not isinstance(key, str):
                raise Refused(f"a dict key that is {describe(key)}: keys are str in every message")
            if key in container:
                raise Refused(f"a dict key repeated ({len(key)} characters)")
            container[key] = value
        self.made(container, *items[1::2])

    def stack_global(self, _) -> None:
        """STACK_GLOBAL: a `Global` for a name in `GLOBALS`; any other is refused by its name."""
        module, attribute = self.pop(2)
        for part, value in (("module", module), ("name", attribute)):
            if not isinstance(value, str):
                raise Refused(f"STACK_GLOBAL of names that are not str: its {part} is {describe(value)}")
        if (module, attribute) not in GLOBALS:
            raise RefusedGlobal(module, attribute)
        self.push(Global((module, attribute)))

    def make_call(self, new: bool) -> None:
        """REDUCE (`new=False`), NEWOBJ: a `Call` of a `Global` on a tuple; nothing is called."""
        function, args = self.pop(2)
        name = "NEWOBJ" if new else "REDUCE"
        if not isinstance(function, Global):
            raise Refused(f"{name} of {describe(function)}: only of an allowed global")
        if not isinstance(args, tuple):
            raise Refused(f"{name} of a Global on {describe(args)}: its arguments are a tuple")
        self.push(self.made(Call(function, args, new=new), args))

    def set_state(self, _) -> None:
        """BUILD: the state of a `Call`, set once; a global's attributes are never set."""
        target, state = self.pop(2)
        if not isinstance(target, Call):
            raise Refused(f"BUILD on {describe(target)}: only on the object just constructed")
        if target.state is not UNSET:
            raise Refused("BUILD on a Call already built: only once")
        target.state = state
        self.push(self.made(target, state))


HANDLERS = {  # opcode -> handler(decoder, its argument): the opcodes real messages use, and no other
    "PROTO": Decoder.protocol,
    "FRAME": lambda decoder, _: None,  # a frame's length only groups the opcodes for reading
    "MARK": lambda decoder, _: decoder.marks.append(len(decoder.stack)),
    "MEMOIZE": Decoder.store,
    "BINGET": Decoder.fetch,
    "LONG_BINGET": Decoder.fetch,
    "NONE": lambda decoder, _: decoder.push(None),
    "NEWTRUE": lambda decoder, _: decoder.push(True),
    "NEWFALSE": lambda decoder, _: decoder.push(False),
    "EMPTY_TUPLE": lambda decoder, _: decoder.push(()),
    **dict.fromkeys(("BININT", "BININT1", "BININT2", "BINFLOAT", "SHORT_BINBYTES", "BINBYTES"), Decoder.push),
    **dict.fromkeys(("SHORT_BINUNICODE", "BINUNICODE", "BINUNICODE8", "BINBYTES8"), Decoder.push),
    "BYTEARRAY8": lambda decoder, value: decoder.push(bytes(value)),
    "LONG1": Decoder.push_int64,
    "TUPLE1": lambda decoder, _: decoder.make_tuple(decoder.pop(1)),
    "TUPLE2": lambda decoder, _: decoder.make_tuple(decoder.pop(2)),
    "TUPLE3": lambda decoder, _: decoder.make_tuple(decoder.pop(3)),
    "TUPLE": lambda decoder, _: decoder.make_tuple(decoder.pop_mark()),
    "EMPTY_LIST": lambda decoder, _: decoder.push(decoder.made([])),
    "APPEND": lambda decoder, _: decoder.append(decoder.pop(1)),
    "APPENDS": lambda decoder, _: decoder.append(decoder.pop_mark()),
    "EMPTY_DICT": lambda decoder, _: decoder.push(decoder.made({})),
    "SETITEM": lambda decoder, _: decoder.set_items(decoder.pop(2)),
    "SETITEMS": lambda decoder, _: decoder.set_items(decoder.pop_mark()),
    "STACK_GLOBAL": Decoder.stack_global,
    "REDUCE": lambda decoder, _: decoder.make_call(new=False),
    "NEWOBJ": lambda decoder, _: decoder.make_call(new=True),
    "BUILD": Decoder.set_state,
}


def decode(data: bytes):
    """The plain value (atoms, containers, `Global`s and `Call`s) that `data` pickles."""
    decoder = Decoder()
    try:
        for count, (opcode, arg, position) in enumerate(pickletools.genops(data)):  # ends at STOP or raises
            if count == MAX_OPCODES:
                raise Refused(f"over {MAX_OPCODES} opcodes: real messages have a few hundred")
            if opcode.name != "STOP":
                decoder.step(opcode.name, arg)
            elif position + 1 != len(data):
                raise Refused(f"{len(data) - position - 1} bytes after the pickle's STOP opcode")
    except Refused:
        raise
    except Exception as error:  # noqa: BLE001  genops on bytes from a client: truncated, malformed
        raise Refused(f"a malformed pickle ({type(error).__name__})") from None
    if decoder.marks:
        raise Refused("a pickle that leaves other than one value: a MARK it never closed")
    if len(decoder.stack) != 1:
        raise Refused(f"a pickle that leaves other than one value: {len(decoder.stack)} values")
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
    what = f"a {cls.__name__} not as pickle writes one (NEWOBJ, then BUILD with its fields)"
    require(call.new, what, "made by REDUCE")
    require(not call.args, what, f"NEWOBJ on {len(call.args)} arguments, not none")
    require(state is not UNSET, what, "no BUILD gave it its fields")
    require(isinstance(state, dict), what, f"its state is {describe(state)}, not a dict")
    missing = sorted(names - set(state))
    require(not missing, what, f"its state lacks {', '.join(missing)}")
    require(len(state) == len(names), what, f"its state has {len(state) - len(names)} keys besides them")
    builder.spend(len(names))
    return cls(**{key: builder.build(value) for key, value in state.items()})


DTYPE = "a numpy dtype other than bool, int, uint or float as numpy writes one"
DTYPE_STATE = {0: ("version", 3), 2: ("subarray", None), 3: ("names", None), 4: ("fields", None),
               5: ("item size", -1), 6: ("alignment", -1), 7: ("flags", 0)}  # fmt: skip


def dtype_of(call, builder: Builder | None = None) -> np.dtype:  # a dtype spends no units
    """numpy's pickle of a numeric dtype: dtype(code, False, True), BUILD (3, order, None, None,
    None, -1, -1, 0). Object, structured and other dtypes are refused."""
    if not (isinstance(call, Call) and call.function.key == ("numpy", "dtype")):
        raise Refused(f"{describe(call)} where a numpy dtype belongs")
    args, state = call.args, call.state
    require(not call.new, DTYPE, "made by NEWOBJ")
    require(len(args) == 3, DTYPE, f"dtype of {len(args)} arguments, not (code, False, True)")
    require(isinstance(args[0], str), DTYPE, f"its code is {describe(args[0])}")
    require(args[0] in NUMERIC_DTYPES, DTYPE, f"its code is none of {' '.join(sorted(NUMERIC_DTYPES))}")
    require(exactly(args[1], False), DTYPE, "its second argument (align) is not False")
    require(exactly(args[2], True), DTYPE, "its third argument (copy) is not True")
    require(state is not UNSET, DTYPE, "no BUILD gave it its state")
    require(isinstance(state, tuple) and len(state) == 8, DTYPE, f"its state is {describe(state)}, not of 8")
    order = state[1]
    require(isinstance(order, str) and order in ("<", ">", "|", "="), DTYPE, "its byte order is none of <>|=")
    for index, (field, expected) in DTYPE_STATE.items():
        require(exactly(state[index], expected), DTYPE, f"its state's {field} is not {expected}")
    return np.dtype(args[0]).newbyteorder(order)  # '|' (one byte) and '=' leave it as it is


def array_from(raw, dtype, shape, order: str, builder: Builder) -> np.ndarray:
    """A new array of `shape` (a tuple of at most 8 sizes) from exactly its bytes."""
    dtype = dtype_of(dtype)
    what = f"an array shape that is {describe(shape)}"
    require(isinstance(shape, tuple), what, "not a tuple")
    require(len(shape) <= 8, what, "over 8 dimensions")
    require(all(type(n) is int for n in shape), what, "a size that is not an int")
    require(all(n >= 0 for n in shape), what, "a negative size")
    require(isinstance(raw, bytes), "an array not from bytes", f"its data is {describe(raw)}")
    items = math.prod(shape)
    claim = f"an array whose shape claims {items} items of {dtype.itemsize} bytes"
    require(items * dtype.itemsize == len(raw), claim, f"its data is {describe(raw)}")
    builder.spend(len(raw))
    return np.frombuffer(raw, dtype).reshape(shape, order=order).copy(order="K")


def reconstructed_array(call: Call, builder: Builder) -> np.ndarray:
    """Protocol 4: _reconstruct(ndarray, (0,), b'b'), BUILD (1, shape, dtype, fortran, bytes)."""
    args, state = call.args, call.state
    what = "a numpy array not as numpy pickles one (_reconstruct, then its state)"
    require(not call.new, what, "made by NEWOBJ")
    require(len(args) == 3, what, f"_reconstruct of {len(args)} arguments, not 3")
    require(isinstance(args[0], Global) and args[0].key == ("numpy", "ndarray"), what,
            "its first argument is not numpy.ndarray")  # fmt: skip
    require(exactly(args[1], (0,)), what, "its second argument (shape) is not (0,)")
    require(exactly(args[2], b"b"), what, "its third argument (dtype) is not b'b'")
    require(state is not UNSET, what, "no BUILD gave it its state")
    require(isinstance(state, tuple) and len(state) == 5, what, f"its state is {describe(state)}, not of 5")
    require(exactly(state[0], 1), what, "its state's version is not 1")
    require(type(state[3]) is bool, what, f"its state's fortran flag is {describe(state[3])}, not a bool")
    return array_from(state[4], state[2], state[1], "F" if state[3] else "C", builder)


def reduced_args(call: Call, what: str, count: int) -> tuple:
    """The `count` arguments of a REDUCE that no BUILD follows, as numpy writes `_frombuffer` and `scalar`."""
    require(not call.new, what, "made by NEWOBJ")
    require(call.state is UNSET, what, "given a state by BUILD")
    require(len(call.args) == count, what, f"{len(call.args)} arguments, not {count}")
    return call.args


def buffer_array(call: Call, builder: Builder) -> np.ndarray:
    """Protocol 5: _frombuffer(bytes, dtype, shape, order)."""
    what = "a numpy array not as numpy pickles one (_frombuffer(data, dtype, shape, order))"
    args = reduced_args(call, what, 4)
    order = args[3]
    require(isinstance(order, str) and order in ("C", "F"), what, "its order is neither 'C' nor 'F'")
    return array_from(args[0], args[1], args[2], order, builder)


def numpy_scalar(call: Call, builder: Builder) -> np.generic:
    """scalar(dtype, bytes of one item)."""
    args = reduced_args(call, "a numpy scalar not as numpy pickles one (scalar(dtype, bytes))", 2)
    dtype = dtype_of(args[0])
    require(isinstance(args[1], bytes), f"a numpy scalar whose data is {describe(args[1])}", "not bytes")
    claim = f"a numpy scalar of {dtype.itemsize} bytes whose data is {describe(args[1])}"
    require(len(args[1]) == dtype.itemsize, claim, "not one item's bytes")
    builder.spend(dtype.itemsize)
    return np.frombuffer(args[1], dtype)[0]


def bare_array_type(call: Call, builder: Builder):
    raise Refused("numpy.ndarray called: arrays are rebuilt only as numpy pickles them")


# The globals real messages name, each with the builder that makes its value; none is imported or
# called. numpy's couple the decoder to private module paths, those the robot client's numpy writes:
# numpy 2.x `numpy._core.*` (LeRobot 0.6.1 needs numpy >= 2.0, < 2.3; with 2.2.6, pickle.dumps of
# np.zeros(3) names numpy._core.multiarray._reconstruct at protocol 4, numpy._core.numeric._frombuffer
# at 5, of a numpy scalar numpy._core.multiarray.scalar). numpy 1.x writes `numpy.core.*`, which is
# not here: such a client, or one whose numpy renames `_core` again, is refused naming the path
# ("refused the global numpy.core.multiarray._reconstruct: ..."); accepting it is one more key for
# the same builder, once its arguments and state are checked to be those the builder reads.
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
