"""Metric logs of a training run: a TensorBoard event file (written by tensorboardX) and a JSON-lines copy.

`MetricsLogger` appends scalar summaries to ``<logdir>/events.out.tfevents.<unix time>.<host>.<suffix>``,
which TensorBoard reads, and the same numbers to ``<logdir>/metrics.jsonl`` for plain scripts
(`read_jsonl`). Each `MetricsLogger.scalars` call is one event: one ``Summary`` holding every tag at that
step. A run resumed from a checkpoint opens its logger with ``purge_step`` (the checkpoint's step + 1): the
records of steps it will log again are dropped from the jsonl and, by a TensorBoard session-start event,
hidden from TensorBoard, so each step appears once.
"""

from __future__ import annotations

import itertools
import json
import math
import operator
import os
import time
import warnings
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from tensorboardX.event_file_writer import EventsWriter
from tensorboardX.proto.event_pb2 import Event, SessionLog
from tensorboardX.proto.summary_pb2 import Summary

from trackvla_jax.train.atomic import atomic_write

__all__ = ["MetricsLogger", "read_jsonl"]

JSONL_NAME = "metrics.jsonl"
_INT64_MIN, _INT64_MAX = -(2**63), 2**63 - 1
_SERIAL = itertools.count()  # several loggers of one process and one second still get their own files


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
    while ``metrics.jsonl`` is appended to, so a resumed run continues the same jsonl (``purge_step``: see
    the module docstring). NaN and infinities are written as they are (TensorBoard shows them; the jsonl
    uses Python's ``NaN``/``Infinity`` tokens), counted in `nonfinite_count`, and warned about once per
    logger. TensorBoard stores values as float32; the jsonl keeps full float64 precision.
    """

    def __init__(self, logdir, *, purge_step: int | None = None):
        if not isinstance(logdir, str | os.PathLike):
            raise TypeError(f"logdir: expected a str or os.PathLike path, got {type(logdir).__name__}")
        if not os.fspath(logdir):
            raise ValueError("logdir: expected a non-empty path")
        self._logdir = Path(os.fspath(logdir)).expanduser()
        if self._logdir.exists() and not self._logdir.is_dir():
            raise NotADirectoryError(f"logdir: expected a directory, but {self._logdir} is a file")
        self._logdir.mkdir(parents=True, exist_ok=True)
        suffix = f".{os.getpid()}.{next(_SERIAL)}"
        # the synchronous writer: what `scalars` returns from is on its way to disk (no queue, no thread)
        self._writer = EventsWriter(str(self._logdir / "events"), filename_suffix=suffix)
        self._writer.flush()
        (self._event_path,) = self._logdir.glob(f"events.out.tfevents.*{suffix}")
        self._jsonl_path = self._logdir / JSONL_NAME
        if purge_step is not None:
            self._purge(operator.index(purge_step))
        self._jsonl = open(self._jsonl_path, "a", encoding="utf-8")
        self._nonfinite = 0
        self._closed = False

    def _purge(self, step: int) -> None:
        """Forget the records at ``step`` and later (they are about to be logged again)."""
        start = SessionLog(status=SessionLog.START)
        self._writer.write_event(Event(wall_time=time.time(), step=step, session_log=start))
        self._writer.flush()
        if not self._jsonl_path.is_file():
            return
        keep = [r for r in read_jsonl(self._jsonl_path) if r.get("step", -1) < step]
        text = "".join(json.dumps(r) + "\n" for r in keep)
        atomic_write(self._jsonl_path, lambda f: f.write(text.encode()))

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
        summary = Summary(value=[Summary.Value(tag=tag, simple_value=v) for tag, v in clean.items()])
        self._writer.write_event(Event(wall_time=wall_time, step=step, summary=summary))
        self._jsonl.write(json.dumps({"step": step, "wall_time": wall_time, "values": clean}) + "\n")
        self.flush()

    def flush(self) -> None:
        """Push buffered records to the operating system (no-op once closed)."""
        if self._closed:
            return
        self._writer.flush()
        self._jsonl.flush()

    def close(self) -> None:
        """Flush and close both files; safe to call twice."""
        if self._closed:
            return
        self.flush()
        self._writer.close()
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
