"""Unpickling what LeRobot's robot client sends, and nothing else: no byte from a client runs code.

LeRobot's async-inference messages are pickles (`RemotePolicyConfig`, `TimedObservation`), and a
pickle names the callables it wants called. `loads` resolves only the globals in `ALLOWED` (the
set a real robot client's messages use, found by unpickling them: tests/test_safe_pickle.py) and
refuses any other with `RefusedGlobal`, the pattern of Python's pickle docs ("Restricting
Globals"). Two allowed names are narrowed further:
- `torch.storage._load_from_bytes` (how a pickled tensor carries its storage) calls
  `torch.load(weights_only=False)` on nested bytes, a second unrestricted unpickler; here it is
  `torch.load(weights_only=True)`, torch's own allow-listed loader.
- `numpy.ndarray` is only an argument of `numpy._core.multiarray._reconstruct` (an empty array
  that the data then fills); called on its own it would allocate any shape a client names, so
  it resolves to a marker that only that constructor accepts.
"""

import io
import pickle
from collections import OrderedDict

import numpy as np
import torch
from lerobot.async_inference.helpers import RemotePolicyConfig, TimedObservation
from lerobot.configs.types import FeatureType, PolicyFeature


class RefusedGlobal(pickle.UnpicklingError):
    """A pickle asked for a global outside `ALLOWED`."""

    def __init__(self, module: str, name: str):
        self.global_name = f"{module}.{name}"
        super().__init__(
            f"refused to unpickle the global {self.global_name}: not a type LeRobot's robot client sends"
        )


class _NdarrayArgument:
    """What `numpy.ndarray` resolves to: an argument of `_reconstruct`, never called itself."""

    def __call__(self, *args, **kwargs):
        raise pickle.UnpicklingError("numpy.ndarray is rebuilt only through numpy's _reconstruct")


NDARRAY = _NdarrayArgument()


def _reconstruct(subtype, shape, dtype):
    if subtype is not NDARRAY or tuple(shape) != (0,):
        raise pickle.UnpicklingError("numpy arrays are rebuilt only as numpy's own pickles build them")
    return np._core.multiarray._reconstruct(np.ndarray, shape, dtype)


def _load_tensor_storage(data: bytes):
    return torch.load(io.BytesIO(data), weights_only=True)


ALLOWED = {
    ("lerobot.async_inference.helpers", "RemotePolicyConfig"): RemotePolicyConfig,
    ("lerobot.async_inference.helpers", "TimedObservation"): TimedObservation,
    ("lerobot.configs.types", "PolicyFeature"): PolicyFeature,
    ("lerobot.configs.types", "FeatureType"): FeatureType,
    ("collections", "OrderedDict"): OrderedDict,
    ("numpy", "dtype"): np.dtype,
    ("numpy", "ndarray"): NDARRAY,
    ("numpy._core.multiarray", "_reconstruct"): _reconstruct,
    ("numpy._core.multiarray", "scalar"): np._core.multiarray.scalar,
    ("torch._utils", "_rebuild_tensor_v2"): torch._utils._rebuild_tensor_v2,
    ("torch.storage", "_load_from_bytes"): _load_tensor_storage,
}


class AllowListUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        if (module, name) not in ALLOWED:
            raise RefusedGlobal(module, name)
        return ALLOWED[(module, name)]


def loads(data: bytes, expected: type):
    """Unpickle `data` with only `ALLOWED` globals; the result must be an `expected`."""
    value = AllowListUnpickler(io.BytesIO(data)).load()
    if not isinstance(value, expected):
        raise pickle.UnpicklingError(f"expected a pickled {expected.__name__}, got {type(value).__name__}")
    return value
