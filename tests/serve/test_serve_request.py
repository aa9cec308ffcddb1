"""The request decoder and the wire codec: every malformed frame is a RequestError naming the field."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from trackvla_jax.serve import wire
from trackvla_jax.serve.request import Request, RequestError, RequestSpec, decode_request

SPEC = RequestSpec(num_views=2, image_size=8, max_frame_bytes=4096, max_instruction_chars=64)
IMAGES = np.arange(2 * 8 * 8 * 3, dtype=np.uint8).reshape(2, 8, 8, 3)


def frame(**msg) -> bytes:
    return wire.packb(msg)


def good(**changes) -> dict:
    return {"images": IMAGES, "instruction": "follow the man in red", **changes}


def raw_array(arr: np.ndarray, changes: dict | None = None) -> dict:
    m = {b"__ndarray__": True, b"data": arr.tobytes(), b"dtype": arr.dtype.str, b"shape": list(arr.shape)}
    return {**m, **(changes or {})}


def test_a_valid_request_decodes():
    req = decode_request(frame(**good()), SPEC)
    assert isinstance(req, Request) and req.instruction == "follow the man in red" and not req.episode_start
    np.testing.assert_array_equal(req.images, IMAGES)
    assert decode_request(frame(**good(episode_start=True)), SPEC).episode_start
    # a numpy bool, as openpi's client packs it
    assert decode_request(frame(**good(episode_start=np.bool_(True))), SPEC).episode_start
    assert decode_request(bytearray(frame(**good())), SPEC).images.shape == (2, 8, 8, 3)


def test_wire_round_trip():
    value = {
        "a": np.linspace(0, 1, 6, dtype=np.float32).reshape(2, 3), "b": np.int64(7), "c": [1, "x", None],
        "d": np.zeros((0, 3), np.uint8), "e": np.array(True), "f": np.arange(4, dtype=">i2")[::2],
    }  # fmt: skip
    back = wire.unpackb(wire.packb(value))
    for k in ("a", "d", "e", "f"):
        np.testing.assert_array_equal(back[k], value[k])
        assert back[k].dtype == value[k].dtype and back[k].shape == value[k].shape
    assert back["b"] == 7 and back["b"].dtype == np.int64 and back["c"] == [1, "x", None]
    w = np.ones((2, 3), np.float32)  # the tagged map, as any msgpack reader sees it
    packed = msgpack.unpackb(wire.packb({"w": w}))["w"]
    assert packed == {b"__ndarray__": True, b"data": w.tobytes(), b"dtype": "<f4", b"shape": [2, 3]}


@pytest.mark.parametrize("bad", [np.array(["a"], object), np.zeros(2, complex), np.array(["ab"])])
def test_wire_refuses_what_could_hold_objects(bad):
    with pytest.raises(TypeError, match="dtype"):
        wire.packb({"x": bad})


BAD = [  # (frame bytes or str, words the message must contain)
    ("a text frame", ["frame", "binary"]),
    (b"\xc1", ["frame", "msgpack"]),  # a reserved byte: not msgpack
    (b"", ["frame", "msgpack"]),
    (wire.packb(good()) + b"\x00", ["frame", "msgpack"]),  # trailing data
    (wire.packb([1, 2]), ["request", "map"]),
    (wire.packb("images"), ["request", "map"]),
    (b"\x00" * 5000, ["frame", "4096"]),  # over the size limit
    (frame(instruction="follow"), ["images", "missing"]),
    (frame(images=IMAGES), ["instruction", "missing"]),
    (frame(**good(), speed=1.0), ["unknown", "speed"]),
    (wire.packb({b"images": IMAGES, "instruction": "x"}), ["unknown", "images"]),  # bytes key
    (frame(**good(images=IMAGES.astype(np.float32))), ["images", "uint8", "float32"]),
    (frame(**good(images=IMAGES[0])), ["images", "rank 4", "(8, 8, 3)"]),
    (frame(**good(images=IMAGES[None])), ["images", "rank 4"]),
    (frame(**good(images=IMAGES[:1])), ["images", "2 view(s)", "(1, 8, 8, 3)"]),
    (frame(**good(images=np.zeros((2, 8, 9, 3), np.uint8))), ["images", "H, W = 8, 8", "(2, 8, 9, 3)"]),
    (frame(**good(images=np.zeros((2, 4, 4, 3), np.uint8))), ["images", "H, W"]),
    (frame(**good(images=np.zeros((2, 8, 8, 4), np.uint8))), ["images", "3 channels", "(2, 8, 8, 4)"]),
    (frame(**good(images=IMAGES.tolist())), ["images", "numpy array", "list"]),
    (frame(**good(images=IMAGES.tobytes())), ["images", "numpy array", "bytes"]),
    (frame(**good(images=raw_array(IMAGES, {b"dtype": "|O"}))), ["images.dtype", "'|O'"]),
    (frame(**good(images=raw_array(IMAGES, {b"dtype": "not a dtype"}))), ["images.dtype", "numeric"]),
    (frame(**good(images=raw_array(IMAGES, {b"dtype": 3}))), ["images.dtype", "3"]),
    (frame(**good(images=raw_array(IMAGES, {b"shape": [2, 8, 8, 4]}))), ["images.data", "bytes", "384"]),
    (frame(**good(images=raw_array(IMAGES, {b"shape": [2, -8, 8, 3]}))), ["images.shape", "non-negative"]),
    (frame(**good(images=raw_array(IMAGES, {b"shape": "2,8,8,3"}))), ["images.shape", "list"]),
    (frame(**good(images=raw_array(IMAGES, {b"shape": [1] * 9}))), ["images.shape", "at most 8"]),
    (frame(**good(images=raw_array(IMAGES, {b"data": "text"}))), ["images.data", "bytes", "str"]),
    (frame(**good(images=raw_array(IMAGES, {"extra": 1}))), ["images", "array map keys"]),
    (frame(**good(images={b"__ndarray__": True})), ["images", "array map keys"]),
    (frame(**good(instruction=3)), ["instruction", "str", "int 3"]),
    (frame(**good(instruction=b"follow")), ["instruction", "str", "bytes"]),
    (frame(**good(instruction=None)), ["instruction", "str", "NoneType"]),
    (frame(**good(instruction="   ")), ["instruction", "non-empty"]),
    (frame(**good(instruction="a" * 65)), ["instruction", "at most 64", "65"]),
    (frame(**good(episode_start=1)), ["episode_start", "bool", "int 1"]),
    (frame(**good(episode_start="true")), ["episode_start", "bool", "str"]),
    (frame(**good(episode_start=np.float32(1.0))), ["episode_start", "bool"]),
    (frame(**good(episode_start=math.nan)), ["episode_start", "bool", "nan"]),
]


@pytest.mark.parametrize(("data", "words"), BAD, ids=[f"bad{i}" for i in range(len(BAD))])
def test_malformed_requests_name_the_field_and_the_expectation(data, words):
    with pytest.raises(RequestError) as info:
        decode_request(data, SPEC)
    msg = str(info.value)
    for w in words:
        assert w in msg, f"{w!r} not in {msg!r}"


leaf = (
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=20)
    | st.binary(max_size=64)
)  # fmt: skip
keys = st.sampled_from(["images", "instruction", "episode_start", b"__ndarray__", b"data", b"dtype"])
values = st.recursive(
    leaf, lambda c: st.lists(c, max_size=4) | st.dictionaries(keys | st.text(max_size=5), c, max_size=5),
    max_leaves=20,
)  # fmt: skip


def _decodes_or_refuses(data):
    try:
        req = decode_request(data, SPEC)
    except RequestError as e:
        assert str(e)
        return None
    assert req.images.shape == (2, 8, 8, 3) and req.images.dtype == np.uint8
    assert isinstance(req.instruction, str) and isinstance(req.episode_start, bool)
    return req


@given(st.binary(max_size=256))
def test_fuzz_bytes(data):
    _decodes_or_refuses(data)


@given(values)
def test_fuzz_msgpack_values(value):
    _decodes_or_refuses(msgpack.packb(value, use_bin_type=True))


@given(
    st.sampled_from(["images", "instruction", "episode_start"]),
    values,
    st.integers(0, 400),
    st.integers(0, 255),
)
def test_fuzz_mutated_valid_frames(key, value, pos, byte):
    """A valid request with one field replaced, and the same frame with one byte changed."""
    _decodes_or_refuses(msgpack.packb(good(**{key: value}), default=wire._encode, use_bin_type=True))
    data = bytearray(frame(**good()))
    data[pos % len(data)] = byte
    _decodes_or_refuses(bytes(data))


@given(st.dictionaries(st.sampled_from([b"__ndarray__", b"data", b"dtype", b"shape"]), values, max_size=4))
def test_fuzz_array_maps(m):
    _decodes_or_refuses(wire.packb(good(images=m)))
