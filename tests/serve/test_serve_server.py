"""The real server on a loopback port, driven by our client: per-client memory, batching, robustness."""

from __future__ import annotations

import threading
import time
import urllib.request

import jax
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from trackvla_jax import policy as policy_lib
from trackvla_jax.serve import wire
from trackvla_jax.serve.client import PolicyClient, ServerError
from trackvla_jax.serve.engine import pick_bucket

KEY, CLIENTS = "test-key", 16  # as in conftest.py
STEPS = 3
WORDS = ["red", "blue", "green", "yellow", "white", "black", "orange", "purple"]


def _client(port, **kw) -> PolicyClient:
    return PolicyClient("127.0.0.1", port, api_key=KEY, **kw)


def _frames(cfg, seed: int) -> np.ndarray:
    shape = (STEPS, cfg.num_views, cfg.image_size, cfg.image_size, 3)
    return np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)


def test_interleaved_clients_match_policy_step_per_client(served):
    """16 clients step together (batched); each one's waypoints == policy_step on its own frames alone.

    Clients 0-3 start a new episode at step 2 (`reset`): their memory restarts, nobody else's does.
    """
    cfg, params, server, port = served
    assert server.config.api_key == KEY
    barrier, results, errors = threading.Barrier(CLIENTS), {}, []
    before = sum(n * c for n, c in server.batch_sizes.items())

    def robot(i):
        try:
            frames, text = (
                _frames(cfg, i),
                f"follow the man in {WORDS[i % 8]} with a {WORDS[(i + 3) % 8]} hat",
            )
            with _client(port) as c:
                outs = []
                for t in range(STEPS):
                    if t == 2 and i < 4:
                        c.reset()
                    barrier.wait(timeout=60)
                    outs.append(c.infer({"images": frames[t], "instruction": text}))
                results[i] = (text, outs)
        except Exception as e:  # reported below: a thread's assertion would be lost
            errors.append(e)
            barrier.abort()

    threads = [threading.Thread(target=robot, args=(i,)) for i in range(CLIENTS)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(120)
    assert not errors, errors
    assert sum(n * c for n, c in server.batch_sizes.items()) - before == CLIENTS * STEPS
    assert max(server.batch_sizes) > 1, server.batch_sizes  # requests of different clients were batched

    step = jax.jit(policy_lib.policy_step)
    tok = server.engine.tokenizer
    for i, (text, outs) in results.items():
        ids = tok.encode(text, cfg.instruction_len)[0]
        carry = policy_lib.init_carry(cfg)
        for t, (frame, got) in enumerate(zip(_frames(cfg, i), outs)):
            if t == 2 and i < 4:
                carry = policy_lib.init_carry(cfg)
            carry, want = step(params, carry, frame, ids)
            assert got["step"] == (1 if t == 2 and i < 4 else t + 1)
            assert got["waypoints"].dtype == np.float32 and got["waypoints"].shape == (cfg.num_waypoints, 3)
            np.testing.assert_allclose(
                got["waypoints"], want.waypoints, atol=1e-5, err_msg=f"client {i} t {t}"
            )
            assert got["token"] == int(want.token) and got["valid"] == bool(want.valid)
            np.testing.assert_allclose(got["confidence"], want.confidence, atol=1e-5)
            np.testing.assert_allclose(
                [got["angle"], got["distance"]], [want.angle, want.distance], atol=1e-6
            )
            assert got["server_timing"]["infer_ms"] > 0


def test_pick_bucket():
    assert [pick_bucket((1, 2, 4, 16), n) for n in (1, 2, 3, 4, 5, 16)] == [1, 2, 4, 4, 16, 16]
    with pytest.raises(ValueError, match="17 requests exceed the largest bucket 16"):
        pick_bucket((1, 16), 17)


def test_metadata_healthz_and_api_key(served):
    cfg, _, _, port = served
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=10) as r:
        assert r.status == 200
    for key in (None, "wrong"):
        with pytest.raises(InvalidStatus) as info:
            PolicyClient("127.0.0.1", port, api_key=key)
        assert info.value.response.status_code == 401
    with _client(port) as c:
        m = c.metadata
    assert m["config"] == "tiny" and m["protocol_version"] == wire.PROTOCOL_VERSION
    assert (m["num_views"], m["image_size"], m["num_waypoints"]) == (1, 64, cfg.num_waypoints)


def test_bad_frames_get_a_text_error_and_leave_the_connection_and_others_working(served):
    cfg, _, _, port = served
    good = {"images": _frames(cfg, 0)[0], "instruction": "follow the woman in blue"}
    headers = {"Authorization": f"Api-Key {KEY}"}
    with _client(port) as other, connect(f"ws://127.0.0.1:{port}", additional_headers=headers) as raw:
        wire.unpackb(raw.recv(10))  # metadata
        assert other.infer(good)["step"] == 1
        bad = [
            ("not binary", "frame: expected a binary"),
            (b"\xc1\xc1", "frame: expected one msgpack"),
            (wire.packb({**good, "images": good["images"][..., :1]}), "images: expected 3 channels"),
            (wire.packb({**good, "instruction": 7}), "instruction: expected a str"),
            (wire.packb({**good, "instruction": "follow " * 40}), "instruction: expected at most 16 words"),
            (wire.packb({**good, "extra": 1}), "unknown key"),
            (b"\x00" * (40 << 10), "exceed the limit"),  # over max_frame_bytes, under the close limit
        ]
        for frame, words in bad:
            raw.send(frame)
            reply = raw.recv(10)
            assert isinstance(reply, str) and words in reply, (words, reply)
            assert other.infer(good)["step"] >= 2  # unaffected
        raw.send(wire.packb(good))  # the connection still serves; its episode starts here
        assert wire.unpackb(raw.recv(10))["step"] == 1
        raw.send(b"\x00" * (200 << 10))  # past 4x the limit: a clean close (1009), nothing else
        with pytest.raises(ConnectionClosed) as info:
            raw.recv(10)
        assert info.value.rcvd.code == 1009
        assert other.infer(good)["step"] >= 3
    with pytest.raises(ServerError, match="images"), _client(port) as c:
        c.infer({**good, "images": good["images"].astype(np.int16)})


def test_a_client_leaving_mid_request_frees_its_slot(served):
    cfg, _, server, port = served
    good = {"images": _frames(cfg, 1)[0], "instruction": "follow the man", "episode_start": True}
    free = server.engine.slots  # every slot, once the earlier tests' connections have been let go
    for _ in range(3):
        ws = connect(f"ws://127.0.0.1:{port}", additional_headers={"Authorization": f"Api-Key {KEY}"})
        ws.recv(10)
        ws.send(wire.packb(good))
        ws.close()  # before the answer
    deadline = time.monotonic() + 20
    while len(server._free) != free and time.monotonic() < deadline:
        time.sleep(0.05)
    assert len(server._free) == free
    with _client(port) as c:
        assert c.infer(good)["step"] == 1


def test_the_loop_answers_while_a_step_runs(served, monkeypatch):
    """A slow batch (1 s) holds only its own clients: healthz, pings and new connections answer at once."""
    cfg, _, server, port = served
    step, started = server.engine.step, threading.Event()

    def slow_step(items):
        started.set()
        time.sleep(1.0)
        return step(items)

    monkeypatch.setattr(server.engine, "step", slow_step)
    good = {"images": _frames(cfg, 2)[0], "instruction": "follow the man"}
    with _client(port) as busy, _client(port) as idle:
        worker = threading.Thread(target=busy.infer, args=(good,))
        worker.start()
        assert started.wait(10)
        t0 = time.perf_counter()
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=10) as r:
            assert r.status == 200
        assert idle._ws.ping().wait(5)
        with _client(port) as fresh:
            assert fresh.metadata["config"] == "tiny"
        assert time.perf_counter() - t0 < 0.5
        worker.join(10)
