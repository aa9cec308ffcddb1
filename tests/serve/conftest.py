"""One real server for the whole directory: tiny with random params, its one batch bucket compiled once."""

from __future__ import annotations

import pytest

KEY, CLIENTS = "test-key", 16


@pytest.fixture(scope="session")
def served():
    """(model cfg, params, PolicyServer, port) of a server running in a background thread.

    A single bucket of 16 (every batch pads to it) keeps the compile to one; ``max_frame_bytes`` is small
    so the size limits are cheap to reach.
    """
    from trackvla_jax import model as model_lib
    from trackvla_jax.configs import get_config
    from trackvla_jax.serve.engine import Engine
    from trackvla_jax.serve.server import PolicyServer, ServerConfig, ServerThread

    cfg = get_config("tiny", ("model.history=3",)).model
    params = model_lib.init_params(cfg, 0)
    engine = Engine(params, cfg, slots=CLIENTS + 4, buckets=(CLIENTS,))
    server = PolicyServer(engine, ServerConfig(port=0, api_key=KEY, max_frame_bytes=32 << 10), "tiny")
    with ServerThread(server) as thread:
        yield cfg, params, server, thread.port
