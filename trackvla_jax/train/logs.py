"""Metric logs of a training run: a TensorBoard event file written without TensorFlow, plus a JSON-lines copy.

`MetricsLogger` appends scalar summaries to ``<logdir>/events.out.tfevents.<unix time>.<host>``, which
TensorBoard reads, and the same numbers to ``<logdir>/metrics.jsonl`` for plain scripts (`read_jsonl`).
Nothing from TensorFlow, TensorBoard or tensorboardX is imported: the writer frames each record itself.

Event file format (TFRecord): every record is

    uint64 length | uint32 masked_crc32c(length bytes) | payload | uint32 masked_crc32c(payload)

all little-endian, where ``masked(c) = ((c >> 15 | c << 17) + 0xA282EAD8) mod 2**32`` and crc32c is the
Castagnoli CRC. The payload is a serialised ``tensorflow.Event`` protobuf, encoded here by hand with the
fields TensorBoard's scalar dashboard needs: ``wall_time`` (1, double), ``step`` (2, int64),
``file_version`` (3, string; only the first record, ``"brain.Event:2"``) and ``summary`` (5), a
``Summary`` whose repeated ``value`` (1) holds ``tag`` (1, string) and ``simple_value`` (2, float32).
"""

from __future__ import annotations

import json
import math
import operator
import os
import socket
import struct
import time
import warnings
from collections.abc import Mapping
from pathlib import Path

import numpy as np

__all__ = ["MetricsLogger", "crc32c", "masked_crc32c", "read_jsonl"]

JSONL_NAME = "metrics.jsonl"
_FILE_VERSION = "brain.Event:2"
_CASTAGNOLI_REFLECTED = 0x82F63B78
_MASK_DELTA = 0xA282EAD8
_INT64_MIN, _INT64_MAX = -(2**63), 2**63 - 1


# ---------------------------------------------------------------------------------------------------------
# crc32c


def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ _CASTAGNOLI_REFLECTED if crc & 1 else crc >> 1
        table.append(crc)
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc32c(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """CRC-32C (Castagnoli) of `data`; pass a previous result as `crc` to continue over more bytes.

    ``crc32c(b"123456789") == 0xE3069283``.
    """
    if not isinstance(data, bytes | bytearray | memoryview):
        raise TypeError(f"data: expected bytes, bytearray or memoryview, got {type(data).__name__}")
    if isinstance(crc, bool) or not isinstance(crc, int) or not 0 <= crc <= 0xFFFFFFFF:
        raise ValueError(f"crc: expected an int in [0, 2**32), got {crc!r}")
    table = _CRC_TABLE
    value = crc ^ 0xFFFFFFFF
    for byte in bytes(data):
        value = table[(value ^ byte) & 0xFF] ^ (value >> 8)
    return value ^ 0xFFFFFFFF


def masked_crc32c(data: bytes | bytearray | memoryview) -> int:
    """The masked CRC-32C that TFRecord framing stores: rotate right by 15 bits, add 0xA282EAD8."""
    crc = crc32c(data)
    return ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + _MASK_DELTA) & 0xFFFFFFFF


# ---------------------------------------------------------------------------------------------------------
# protobuf and TFRecord encoding


def _varint(value: int) -> bytes:
    out = bytearray()
    while True:
        low, value = value & 0x7F, value >> 7
        if value:
            out.append(low | 0x80)
        else:
            out.append(low)
            return bytes(out)


def _field_key(number: int, wire_type: int) -> bytes:
    return _varint((number << 3) | wire_type)


def _length_delimited(number: int, payload: bytes) -> bytes:
    return _field_key(number, 2) + _varint(len(payload)) + payload


def _float32_bytes(value: float) -> bytes:
    with np.errstate(over="ignore"):  # beyond float32's range: stored as +-inf, the jsonl keeps the value
        return np.array(value, dtype="<f4").tobytes()


def _summary(values: dict[str, float]) -> bytes:
    out = b""
    for tag, value in values.items():
        entry = _length_delimited(1, tag.encode("utf-8")) + _field_key(2, 5) + _float32_bytes(value)
        out += _length_delimited(1, entry)
    return out


def _event(wall_time: float, step: int = 0, *, file_version=None, summary=None) -> bytes:
    out = _field_key(1, 1) + struct.pack("<d", wall_time)
    if step:  # proto3 leaves a zero step out, as protobuf's own serialiser does
        out += _field_key(2, 0) + _varint(step & 0xFFFFFFFFFFFFFFFF)  # int64: two's complement varint
    if file_version is not None:
        out += _length_delimited(3, file_version.encode("utf-8"))
    if summary is not None:
        out += _length_delimited(5, summary)
    return out


def _tfrecord(payload: bytes) -> bytes:
    length = struct.pack("<Q", len(payload))
    return (
        length
        + struct.pack("<I", masked_crc32c(length))
        + payload
        + struct.pack("<I", masked_crc32c(payload))
    )


# ---------------------------------------------------------------------------------------------------------
# logger


def _as_scalar(tag: str, value) -> float:
    if isinstance(value, str | bytes):
        raise TypeError(f"values[{tag!r}]: expected a real number, got {type(value).__name__} {value!r}")
    if np.ndim(value) != 0:
        raise ValueError(f"values[{tag!r}]: expected a scalar, got an array of shape {np.shape(value)}")
    try:
        return float(value)
    except (TypeError, ValueError) as err:
        raise TypeError(
            f"values[{tag!r}]: expected a real number, got {type(value).__name__} ({err})"
        ) from None


class MetricsLogger:
    """Append scalar metrics to a TensorBoard event file and to ``metrics.jsonl`` in `logdir`.

    Each `scalars` call becomes one event record (all its tags at one step) and one JSON line
    ``{"step": int, "wall_time": float, "values": {tag: float}}``; both files are flushed after every call,
    so a crashed run keeps everything logged before the crash. A new event file is started per logger,
    while ``metrics.jsonl`` is appended to, so a resumed run continues the same jsonl. NaN and infinities
    are written as they are (TensorBoard shows them; the jsonl uses Python's ``NaN``/``Infinity`` tokens),
    counted in `nonfinite_count`, and warned about once per logger. TensorBoard stores values as float32;
    the jsonl keeps full float64 precision.
    """

    def __init__(self, logdir):
        if not isinstance(logdir, str | os.PathLike):
            raise TypeError(f"logdir: expected a str or os.PathLike path, got {type(logdir).__name__}")
        if not os.fspath(logdir):
            raise ValueError("logdir: expected a non-empty path")
        self._logdir = Path(os.fspath(logdir)).expanduser()
        if self._logdir.exists() and not self._logdir.is_dir():
            raise NotADirectoryError(f"logdir: expected a directory, but {self._logdir} is a file")
        self._logdir.mkdir(parents=True, exist_ok=True)
        now = time.time()
        base = f"events.out.tfevents.{int(now):010d}.{socket.gethostname()}"
        self._event_path = self._logdir / base
        suffix = 0
        while True:
            try:
                self._events = open(self._event_path, "xb")
                break
            except FileExistsError:  # two loggers in one second: keep the name TensorBoard globs for
                suffix += 1
                self._event_path = self._logdir / f"{base}.{os.getpid()}.{suffix}"
        self._jsonl_path = self._logdir / JSONL_NAME
        self._jsonl = open(self._jsonl_path, "a", encoding="utf-8")
        self._events.write(_tfrecord(_event(now, file_version=_FILE_VERSION)))
        self._events.flush()
        self._nonfinite = 0
        self._closed = False

    @property
    def logdir(self) -> Path:
        """The directory holding the event file and ``metrics.jsonl``."""
        return self._logdir

    @property
    def event_path(self) -> Path:
        """Path of this logger's TensorBoard event file."""
        return self._event_path

    @property
    def jsonl_path(self) -> Path:
        """Path of ``metrics.jsonl``."""
        return self._jsonl_path

    @property
    def nonfinite_count(self) -> int:
        """How many NaN or infinite values have been logged so far."""
        return self._nonfinite

    def scalars(self, step: int, values: Mapping[str, float]) -> None:
        """Log `values` (tag -> real number; Python, numpy or 0-d jax scalars) at `step`.

        An empty mapping writes nothing. Raises on a closed logger, a non-int step or a value that is not
        a real scalar, before anything of this call is written.
        """
        if self._closed:
            raise RuntimeError(f"MetricsLogger for {self._logdir} is closed")
        if isinstance(step, bool):
            raise TypeError(f"step: expected an int, got {step!r}")
        try:
            step = operator.index(step)
        except TypeError:
            raise TypeError(f"step: expected an int, got {type(step).__name__} {step!r}") from None
        if not _INT64_MIN <= step <= _INT64_MAX:
            raise ValueError(f"step: expected an int64 value, got {step}")
        if not isinstance(values, Mapping):
            raise TypeError(f"values: expected a dict of tag -> number, got {type(values).__name__}")
        clean: dict[str, float] = {}
        for tag, value in values.items():
            if not isinstance(tag, str) or not tag:
                raise TypeError(f"values: expected non-empty str tags, got {tag!r}")
            clean[tag] = _as_scalar(tag, value)
        if not clean:
            return
        bad = [tag for tag, value in clean.items() if not math.isfinite(value)]
        if bad:
            if self._nonfinite == 0:
                warnings.warn(
                    f"MetricsLogger: non-finite value for {bad[0]!r} at step {step} ({clean[bad[0]]}); "
                    "written as is, later ones are only counted in nonfinite_count",
                    RuntimeWarning,
                    stacklevel=2,
                )
            self._nonfinite += len(bad)
        wall_time = time.time()
        self._events.write(_tfrecord(_event(wall_time, step, summary=_summary(clean))))
        self._jsonl.write(json.dumps({"step": step, "wall_time": wall_time, "values": clean}) + "\n")
        self.flush()

    def flush(self) -> None:
        """Push buffered records to the operating system (no-op once closed)."""
        if self._closed:
            return
        self._events.flush()
        self._jsonl.flush()

    def close(self) -> None:
        """Flush and close both files; safe to call twice."""
        if self._closed:
            return
        self.flush()
        self._events.close()
        self._jsonl.close()
        self._closed = True

    def __enter__(self) -> MetricsLogger:
        if self._closed:
            raise RuntimeError(f"MetricsLogger for {self._logdir} is closed")
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"MetricsLogger({str(self._logdir)!r})"


def read_jsonl(path) -> list[dict]:
    """Every record of a ``metrics.jsonl`` (or of ``<path>/metrics.jsonl`` when `path` is a directory).

    Blank lines are skipped. A last line cut short (the run died mid-write) is dropped with a warning;
    an unparseable line elsewhere raises ``ValueError`` naming its line number.
    """
    if not isinstance(path, str | os.PathLike):
        raise TypeError(f"path: expected a str or os.PathLike path, got {type(path).__name__}")
    path = Path(os.fspath(path)).expanduser()
    if path.is_dir():
        path = path / JSONL_NAME
    if not path.is_file():
        raise FileNotFoundError(f"path: no metrics file at {path}")
    lines = path.read_text(encoding="utf-8").split("\n")
    records = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as err:
            if i == len(lines) - 1:  # every complete record ends with a newline
                warnings.warn(
                    f"read_jsonl: dropping the truncated last line of {path}", RuntimeWarning, stacklevel=2
                )
                break
            raise ValueError(f"path: line {i + 1} of {path} is not valid JSON ({err})") from None
        if not isinstance(record, dict):
            raise ValueError(f"path: line {i + 1} of {path} is not a JSON object")
        records.append(record)
    return records
