"""The request decoder: one websocket frame -> a validated `Request`, or a `RequestError` naming the field.

A request is a msgpack map ``{"images": uint8 [N, H, W, 3], "instruction": str, "episode_start": bool}``
(``episode_start`` optional). `decode_request` is pure and raises nothing but `RequestError`, whatever the
bytes. Imports numpy and msgpack only (through `wire`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from trackvla_jax.serve import wire

__all__ = ["KEYS", "Request", "RequestError", "RequestSpec", "decode_request"]

KEYS = ("images", "instruction", "episode_start")


class RequestError(ValueError):
    """A request the server cannot act on; the message names the field and what was expected."""


@dataclasses.dataclass(frozen=True)
class RequestSpec:
    """What a request must look like: the model's views and image side, and the frame limits."""

    num_views: int
    image_size: int
    max_frame_bytes: int = 8 << 20
    max_instruction_chars: int = 1000


@dataclasses.dataclass(frozen=True)
class Request:
    """A validated request: images uint8 [N, H, W, 3] (read-only), instruction str, episode_start bool."""

    images: np.ndarray
    instruction: str
    episode_start: bool = False


def decode_request(frame, spec: RequestSpec) -> Request:
    """``frame`` (bytes from a binary websocket frame) as a `Request` for a model of ``spec``."""
    try:
        return _decode(frame, spec)
    except RequestError:
        raise
    except wire.WireError as e:
        raise RequestError(str(e)) from None
    except Exception as e:  # a gap in the checks below must still answer the client, not crash the server
        raise RequestError(f"request: could not be read ({type(e).__name__}: {e})") from None


def _decode(frame, spec: RequestSpec) -> Request:
    if isinstance(frame, str):
        raise RequestError("frame: expected a binary msgpack frame, got a text frame")
    if not isinstance(frame, bytes | bytearray | memoryview):
        raise RequestError(f"frame: expected bytes, got {type(frame).__name__}")
    if len(frame) > spec.max_frame_bytes:
        raise RequestError(f"frame: {len(frame)} bytes exceed the limit of {spec.max_frame_bytes}")
    msg = wire.unpackb(bytes(frame), arrays=False)
    if not isinstance(msg, dict):
        raise RequestError(f"request: expected a map with keys {list(KEYS)}, got {wire.describe(msg)}")
    unknown = [k for k in msg if k not in KEYS]
    if unknown:
        raise RequestError(f"request: unknown key(s) {sorted(map(repr, unknown))} (expected {list(KEYS)})")
    for key in ("images", "instruction"):
        if key not in msg:
            raise RequestError(f"{key}: missing (a request needs {list(KEYS[:2])})")
    return Request(
        images=_images(msg["images"], spec),
        instruction=_instruction(msg["instruction"], spec),
        episode_start=_flag("episode_start", msg.get("episode_start", False)),
    )


def _images(m, spec: RequestSpec) -> np.ndarray:
    n, s = spec.num_views, spec.image_size
    want = f"uint8 [{n}, {s}, {s}, 3] ({n} RGB view(s) of {s}x{s})"
    if not isinstance(m, dict) or m.get(wire.ND) is not True:
        raise RequestError(f"images: expected a numpy array {want}, got {wire.describe(m)}")
    arr = wire.decode_ndarray("images", m)
    if arr.dtype != np.uint8:
        raise RequestError(f"images: expected dtype uint8, got {arr.dtype}")
    if arr.ndim != 4:
        raise RequestError(f"images: expected rank 4, {want}, got shape {arr.shape}")
    if arr.shape[0] != n:
        raise RequestError(f"images: expected {n} view(s) on axis 0 of {want}, got shape {arr.shape}")
    if arr.shape[1:3] != (s, s):
        raise RequestError(f"images: expected H, W = {s}, {s} in {want}, got shape {arr.shape}")
    if arr.shape[3] != 3:
        raise RequestError(f"images: expected 3 channels (RGB) in {want}, got shape {arr.shape}")
    return arr


def _instruction(text, spec: RequestSpec) -> str:
    if not isinstance(text, str):
        raise RequestError(f"instruction: expected a str, got {wire.describe(text)}")
    if not text.strip():
        raise RequestError("instruction: expected a non-empty str naming whom to follow, got an empty one")
    if len(text) > spec.max_instruction_chars:
        raise RequestError(
            f"instruction: expected at most {spec.max_instruction_chars} characters, got {len(text)}"
        )
    return text


def _flag(key: str, value) -> bool:
    if isinstance(value, dict) and value.get(wire.NPG) is True:  # a numpy bool, as openpi's client packs it
        value = wire.decode_npgeneric(key, value)
        if value.dtype == np.bool_:
            return bool(value)
    if isinstance(value, bool):
        return value
    raise RequestError(f"{key}: expected a bool, got {wire.describe(value)}")
