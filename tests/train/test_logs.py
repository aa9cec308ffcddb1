"""MetricsLogger: events parse with tensorboardX's protobuf, the CRCs check out, the jsonl mirrors them."""

import json
import math
import struct
import warnings

import jax.numpy as jnp
import numpy as np
import pytest
from tensorboardX.crc32c import crc32c as reference_crc32c
from tensorboardX.proto.event_pb2 import Event

from trackvla_jax.train.logs import MetricsLogger, read_jsonl


def reference_mask(crc: int) -> int:
    return ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + 0xA282EAD8) & 0xFFFFFFFF


def read_records(path) -> list[bytes]:
    """TFRecord payloads of `path`, each frame's CRCs checked with tensorboardX's crc32c."""
    data = path.read_bytes()
    payloads, offset = [], 0
    while offset < len(data):
        header = data[offset : offset + 8]
        (length,) = struct.unpack("<Q", header)
        (length_crc,) = struct.unpack("<I", data[offset + 8 : offset + 12])
        assert length_crc == reference_mask(reference_crc32c(header))
        payload = data[offset + 12 : offset + 12 + length]
        assert len(payload) == length
        (data_crc,) = struct.unpack("<I", data[offset + 12 + length : offset + 16 + length])
        assert data_crc == reference_mask(reference_crc32c(payload))
        payloads.append(payload)
        offset += 16 + length
    assert offset == len(data)
    return payloads


def read_events(path) -> list[Event]:
    return [Event.FromString(payload) for payload in read_records(path)]


def test_scalars_round_trip_through_tensorboard_protobuf(tmp_path):
    logged = [
        (0, {"loss": 2.5, "lr": 1e-3}),
        (1, {"loss": np.float32(1.25), "grad_norm": jnp.asarray(0.1, jnp.float32)}),
        (10, {"loss": 3, "acc": np.float64(0.125)}),
        (2**40, {"loss": -0.5}),
        (-3, {"loss": 0.0}),
    ]
    with MetricsLogger(tmp_path) as logger:
        for step, values in logged:
            logger.scalars(step, values)
        assert logger.nonfinite_count == 0
    assert logger.event_path.parent == tmp_path
    assert logger.event_path.name.startswith("events.out.tfevents.")

    payloads = read_records(logger.event_path)
    events = [Event.FromString(payload) for payload in payloads]
    # every frame's CRCs were checked (read_records); each record is one protobuf Event
    assert [event.SerializeToString() for event in events] == payloads
    assert events[0].file_version == "brain.Event:2" and not events[0].HasField("summary")
    assert len(events) == 1 + len(logged)
    for event, (step, values) in zip(events[1:], logged, strict=True):
        assert event.step == step
        assert [v.tag for v in event.summary.value] == list(values)
        for v in event.summary.value:
            assert v.WhichOneof("value") == "simple_value"
            assert v.simple_value == np.float32(float(values[v.tag]))
    wall_times = [e.wall_time for e in events]
    assert wall_times == sorted(wall_times) and wall_times[0] > 1e9

    records = read_jsonl(tmp_path / "metrics.jsonl")
    assert records == read_jsonl(tmp_path)  # a directory means its metrics.jsonl
    assert len(records) == len(logged)
    for record, event, (step, values) in zip(records, events[1:], logged, strict=True):
        assert set(record) == {"step", "wall_time", "values"}
        assert record["step"] == step and record["wall_time"] == event.wall_time
        assert record["values"] == {tag: float(value) for tag, value in values.items()}


def test_nonfinite_values_are_written_counted_and_warned_once(tmp_path):
    with MetricsLogger(tmp_path) as logger:
        with pytest.warns(RuntimeWarning, match="non-finite value for 'loss' at step 1"):
            logger.scalars(1, {"loss": float("nan"), "ok": 1.0})
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            logger.scalars(2, {"loss": float("inf"), "other": -np.inf})
        assert logger.nonfinite_count == 3
    events = read_events(logger.event_path)[1:]
    assert math.isnan(events[0].summary.value[0].simple_value)
    assert [v.simple_value for v in events[1].summary.value] == [math.inf, -math.inf]
    records = read_jsonl(tmp_path)
    assert math.isnan(records[0]["values"]["loss"]) and records[0]["values"]["ok"] == 1.0
    assert records[1]["values"] == {"loss": math.inf, "other": -math.inf}


def test_each_logger_gets_its_own_event_file_and_the_jsonl_is_appended(tmp_path):
    with MetricsLogger(tmp_path) as first:
        first.scalars(1, {"a": 1.0})
    with MetricsLogger(tmp_path) as second:
        second.scalars(2, {"a": 2.0})
    assert first.event_path != second.event_path
    assert len(list(tmp_path.glob("events.out.tfevents.*"))) == 2
    assert [e.step for e in read_events(second.event_path)] == [0, 2]
    assert [r["step"] for r in read_jsonl(tmp_path)] == [1, 2]


def test_flush_makes_records_readable_before_close(tmp_path):
    logger = MetricsLogger(tmp_path / "nested" / "run")
    logger.scalars(5, {"x": 0.5})
    logger.flush()
    assert [e.step for e in read_events(logger.event_path)] == [0, 5]
    assert read_jsonl(logger.logdir)[0]["values"] == {"x": 0.5}
    logger.close()
    logger.close()
    logger.flush()


def test_bad_input_is_rejected_with_the_argument_named(tmp_path):
    (tmp_path / "file").write_text("")
    with pytest.raises(NotADirectoryError, match="logdir"):
        MetricsLogger(tmp_path / "file")
    with pytest.raises(TypeError, match="logdir"):
        MetricsLogger(3)
    with MetricsLogger(tmp_path / "run") as logger:
        with pytest.raises(TypeError, match="step: expected an int"):
            logger.scalars("3", {"a": 1.0})
        with pytest.raises(TypeError, match="step: expected an int"):
            logger.scalars(True, {"a": 1.0})
        with pytest.raises(ValueError, match="step: expected an int64"):
            logger.scalars(2**63, {"a": 1.0})
        with pytest.raises(TypeError, match="values: expected a dict"):
            logger.scalars(0, [("a", 1.0)])
        with pytest.raises(TypeError, match="values: expected non-empty str tags"):
            logger.scalars(0, {1: 1.0})
        with pytest.raises(TypeError, match=r"values\['a'\]: expected a real number"):
            logger.scalars(0, {"a": "1.0"})
        with pytest.raises(TypeError, match=r"values\['a'\]: expected a real number"):
            logger.scalars(0, {"a": 1 + 2j})
        with pytest.raises(
            ValueError, match=r"values\['a'\]: expected a scalar, got an array of shape \(2,\)"
        ):
            logger.scalars(0, {"a": np.ones(2)})
        logger.scalars(0, {})  # nothing to write
    assert len(read_events(logger.event_path)) == 1 and read_jsonl(logger.logdir) == []
    with pytest.raises(RuntimeError, match="closed"):
        logger.scalars(1, {"a": 1.0})


def test_read_jsonl_tolerates_only_a_truncated_last_line(tmp_path):
    good = [json.dumps({"step": i, "wall_time": 1.0, "values": {"a": i}}) for i in range(3)]
    path = tmp_path / "metrics.jsonl"
    path.write_text("\n".join(good) + "\n\n" + good[0][:-5])
    with pytest.warns(RuntimeWarning, match="truncated last line"):
        assert [r["step"] for r in read_jsonl(path)] == [0, 1, 2]
    path.write_text(good[0] + "\n{broken\n" + good[1] + "\n")
    with pytest.raises(ValueError, match="line 2 of"):
        read_jsonl(path)
    with pytest.raises(FileNotFoundError, match="no metrics file"):
        read_jsonl(tmp_path / "absent.jsonl")


def test_purge_step_drops_what_a_resumed_run_logs_again(tmp_path):
    with MetricsLogger(tmp_path) as first:
        for step in (1, 2, 3, 4):
            first.scalars(step, {"a": float(step)})
    with MetricsLogger(tmp_path, purge_step=3) as second:  # resumed from the checkpoint at step 2
        second.scalars(3, {"a": 30.0})
    assert [(r["step"], r["values"]["a"]) for r in read_jsonl(tmp_path)] == [(1, 1.0), (2, 2.0), (3, 30.0)]
    events = read_events(second.event_path)
    # TensorBoard hides the earlier file's events at step >= 3 on this session-start event
    assert [(e.step, e.session_log.status) for e in events if e.HasField("session_log")] == [(3, 1)]
    assert [e.step for e in events if e.HasField("summary")] == [3]
    assert not list(tmp_path.glob(".metrics.jsonl.*"))  # the rewrite left no temporary file
