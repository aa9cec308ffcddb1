"""The wire format: msgpack, with numpy arrays and scalars as tagged maps; never pickle.

An array travels as ``{b"__ndarray__": True, b"data": raw bytes, b"dtype": "<f4"-style str, b"shape":
[d0, d1, ...]}`` and a numpy scalar as ``{b"__npgeneric__": True, b"data": value, b"dtype": str}`` (the
layout openpi's clients use). Only numeric and boolean dtypes are carried. Imports numpy and msgpack only.
"""

from __future__ import annotations

import re

import msgpack
import numpy as np

__all__ = [
    "PROTOCOL_VERSION",
    "WireError",
    "decode_ndarray",
    "decode_npgeneric",
    "describe",
    "packb",
    "unpackb",
]

PROTOCOL_VERSION = 1
ND, NPG = b"__ndarray__", b"__npgeneric__"
_ND_KEYS = {ND, b"data", b"dtype", b"shape"}
_NPG_KEYS = {NPG, b"data", b"dtype"}
_DTYPE = re.compile(r"[<>|=]?(b1|[iu][1248]|f[248])")  # bool, ints, floats: nothing that can hold objects
MAX_RANK = 8


class WireError(ValueError):
    """A frame or value that is not in the wire format; the message names what was expected."""


def _encode(obj):
    if isinstance(obj, np.ndarray | np.generic) and not _DTYPE.fullmatch(obj.dtype.str):
        raise TypeError(f"value: dtype {obj.dtype} cannot be sent (expected bool, int or float)")
    if isinstance(obj, np.ndarray):
        arr = obj if obj.flags.c_contiguous else obj.copy(order="C")  # (ascontiguousarray makes 0-d 1-d)
        return {ND: True, b"data": arr.tobytes(), b"dtype": arr.dtype.str, b"shape": list(arr.shape)}
    if isinstance(obj, np.generic):
        return {NPG: True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"value: cannot send a {type(obj).__name__} (expected msgpack types or numpy arrays)")


def packb(obj) -> bytes:
    """``obj`` (dicts, lists, str, numbers, bytes, numpy arrays and scalars) as one msgpack frame."""
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def _dtype(where: str, text) -> np.dtype:
    if not isinstance(text, str) or not _DTYPE.fullmatch(text):
        raise WireError(f"{where}: expected a numeric dtype string such as '|u1' or '<f4', got {text!r}")
    return np.dtype(text)


def decode_ndarray(where: str, m) -> np.ndarray:
    """The array a tagged map describes (read-only view of its bytes); WireError naming ``where`` else."""
    if not isinstance(m, dict) or m.get(ND) is not True:
        raise WireError(f"{where}: expected an array map with key b'__ndarray__', got {describe(m)}")
    if set(m) != _ND_KEYS:
        raise WireError(f"{where}: expected array map keys {sorted(_ND_KEYS)}, got {sorted(map(repr, m))}")
    dtype = _dtype(f"{where}.dtype", m[b"dtype"])
    shape, data = m[b"shape"], m[b"data"]
    if not isinstance(shape, list | tuple) or len(shape) > MAX_RANK:
        raise WireError(f"{where}.shape: expected a list of at most {MAX_RANK} ints, got {describe(shape)}")
    if not all(isinstance(d, int) and not isinstance(d, bool) and 0 <= d < 2**40 for d in shape):
        raise WireError(f"{where}.shape: expected non-negative ints, got {list(shape)!r}")
    if not isinstance(data, bytes):
        raise WireError(f"{where}.data: expected bytes, got {describe(data)}")
    want = int(np.prod(shape, dtype=object)) * dtype.itemsize
    if len(data) != want:
        raise WireError(f"{where}.data: shape {tuple(shape)} of {dtype} needs {want} bytes, got {len(data)}")
    return np.frombuffer(data, dtype).reshape(tuple(shape))


def decode_npgeneric(where: str, m) -> np.generic:
    """The numpy scalar a tagged ``__npgeneric__`` map describes; WireError naming ``where`` else."""
    if not isinstance(m, dict) or set(m) != _NPG_KEYS or m.get(NPG) is not True:
        raise WireError(f"{where}: expected a scalar map with keys {sorted(_NPG_KEYS)}, got {describe(m)}")
    dtype, value = _dtype(f"{where}.dtype", m[b"dtype"]), m[b"data"]
    if not isinstance(value, bool | int | float):
        raise WireError(f"{where}.data: expected a number, got {describe(value)}")
    try:
        return dtype.type(value)
    except (OverflowError, ValueError, TypeError):
        raise WireError(f"{where}.data: {value!r} does not fit {dtype}") from None


def _hook(m: dict):
    if ND in m:
        return decode_ndarray("array", m)
    if NPG in m:
        return decode_npgeneric("scalar", m)
    return m


def unpackb(data: bytes, arrays: bool = True):
    """A frame as Python values, tagged maps turned back into numpy values (left as maps when not
    ``arrays``, for a caller that checks them field by field); WireError if it is not one msgpack value."""
    try:
        return msgpack.unpackb(data, object_hook=_hook if arrays else None, strict_map_key=False)
    except WireError:
        raise
    except Exception as e:  # msgpack raises several types (ExtraData, FormatError, ValueError, ...)
        raise WireError(f"frame: expected one msgpack value ({type(e).__name__}: {e})") from None


def describe(x) -> str:
    """A short description of a value for error messages (its type, and its value when small)."""
    if isinstance(x, dict):
        return f"a map with keys {sorted(map(repr, x))[:6]}"
    if isinstance(x, bool | int | float | type(None)) or (isinstance(x, str | bytes) and len(x) <= 40):
        return f"{type(x).__name__} {x!r}"
    return f"a {type(x).__name__}"
