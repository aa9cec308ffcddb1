"""The websocket policy server: per-connection policy memory, cross-client batching, inference off the loop.

On connect the server sends one metadata map (`ServerConfig`'s model facts and ``protocol``); then each
binary request frame (`request.decode_request`) gets one binary response frame

    {"waypoints": float32 [M, 3], "token": int, "angle": float, "distance": float, "valid": bool,
     "confidence": float, "step": int, "server_timing": {"infer_ms": float}}

or, for a request it cannot act on, one text frame naming the problem (the connection stays open). An
episode starts at a connection's first request and at each ``episode_start: true``. Requests that wait
together are stepped as one batch (`engine.Engine`) on a single worker thread, so the event loop keeps
answering pings, ``GET /healthz`` and other clients. ``api_key`` is checked at the handshake
(``Authorization: Api-Key <key>``; HTTP 401 otherwise).
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import dataclasses
import hmac
import logging
import statistics
import threading
import time
from http import HTTPStatus

from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from trackvla_jax.serve import wire
from trackvla_jax.serve.engine import Engine, StepInput
from trackvla_jax.serve.request import RequestError, RequestSpec, decode_request

__all__ = ["PolicyServer", "ServerConfig", "ServerThread", "run_forever"]

log = logging.getLogger("trackvla_jax.serve")


@dataclasses.dataclass(frozen=True)
class ServerConfig:
    """Where and how to serve. ``port=0`` picks a free port (`PolicyServer.port` tells which)."""

    host: str = "127.0.0.1"
    port: int = 8000
    api_key: str | None = None
    max_frame_bytes: int = 8 << 20
    max_instruction_chars: int = 1000

    def __post_init__(self):
        if not 0 <= self.port < 65536:
            raise ValueError(f"port: expected 0..65535, got {self.port}")
        if self.api_key is not None and not self.api_key:
            raise ValueError("api_key: expected a non-empty key or None")
        if self.max_frame_bytes < 1024:
            raise ValueError(f"max_frame_bytes: expected >= 1024, got {self.max_frame_bytes}")


@dataclasses.dataclass
class _Pending:
    item: StepInput
    future: asyncio.Future


class PolicyServer:
    """Serves ``engine`` (already compiled) as ``config_name`` under ``config``; `run` until stopped."""

    def __init__(self, engine: Engine, config: ServerConfig, config_name: str = ""):
        self.engine, self.config = engine, config
        m = engine.cfg
        self.spec = RequestSpec(
            m.num_views, m.image_size, config.max_frame_bytes, config.max_instruction_chars
        )
        self.metadata = {
            "protocol": "trackvla-openpi", "protocol_version": wire.PROTOCOL_VERSION,
            "config": config_name, "num_views": m.num_views, "image_size": m.image_size,
            "num_waypoints": m.num_waypoints, "instruction_len": m.instruction_len,
            "max_frame_bytes": config.max_frame_bytes, "batch_buckets": list(engine.buckets),
        }  # fmt: skip
        self.port: int | None = None
        self.batch_sizes: collections.Counter[int] = collections.Counter()  # batches stepped, by size
        self._free = list(range(engine.slots))
        self._queue: asyncio.Queue[_Pending] | None = None
        self._worker = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="trackvla-infer")

    def _process_request(self, connection: ServerConnection, request):
        if request.path == "/healthz":
            return connection.respond(HTTPStatus.OK, "ok\n")
        key = self.config.api_key
        if key is not None:
            got = request.headers.get("Authorization", "")
            if not hmac.compare_digest(got.encode(), f"Api-Key {key}".encode()):
                log.warning("refused %s: missing or wrong API key", _peer(connection))
                return connection.respond(
                    HTTPStatus.UNAUTHORIZED, "expected header Authorization: Api-Key <key>\n"
                )
        return None

    async def run(self, stop: asyncio.Future, ready: threading.Event | None = None) -> None:
        """Serve until ``stop`` is done; then close every connection (1001) and the worker."""
        self._queue = asyncio.Queue()
        batcher = asyncio.create_task(self._batch_loop())
        limit = 4 * self.config.max_frame_bytes  # larger frames close the connection (1009); smaller ones
        try:  # over max_frame_bytes get a text error from the decoder and the connection stays open
            async with serve(
                self._handle, self.config.host, self.config.port, process_request=self._process_request,
                max_size=limit, compression=None,
            ) as server:  # fmt: skip
                self.port = server.sockets[0].getsockname()[1]
                log.info(
                    "serving %s on ws://%s:%d (buckets %s, %d slots)", self.metadata["config"],
                    self.config.host, self.port, list(self.engine.buckets), self.engine.slots,
                )  # fmt: skip
                if ready is not None:
                    ready.set()
                await stop
                log.info("shutting down")
        finally:
            batcher.cancel()
            self._worker.shutdown(wait=True)

    async def _batch_loop(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            batch = [await self._queue.get()]
            while len(batch) < self.engine.max_batch and not self._queue.empty():
                batch.append(self._queue.get_nowait())
            t0 = time.perf_counter()
            try:
                outs = await loop.run_in_executor(self._worker, self.engine.step, [p.item for p in batch])
            except Exception as e:
                log.exception("inference failed for a batch of %d", len(batch))
                for p in batch:
                    if not p.future.done():
                        p.future.set_exception(RuntimeError(f"inference: failed ({type(e).__name__}: {e})"))
                continue
            infer_ms = 1e3 * (time.perf_counter() - t0)
            self.batch_sizes[len(batch)] += 1
            for p, out in zip(batch, outs):
                if not p.future.done():
                    p.future.set_result((out, infer_ms, len(batch)))

    async def _handle(self, ws: ServerConnection) -> None:
        peer = _peer(ws)
        if not self._free:
            log.warning("refused %s: all %d slots busy", peer, self.engine.slots)
            await ws.close(1013, f"server full: {self.engine.slots} clients connected; try again later")
            return
        slot = self._free.pop()
        log.info("client %s connected (slot %d)", peer, slot)
        latencies: list[float] = []
        try:
            await ws.send(wire.packb(self.metadata))
            await self._serve_client(ws, slot, latencies)
        except ConnectionClosed:
            pass
        finally:
            self._free.append(slot)
            lat = f", latency p50 {statistics.median(latencies):.1f} ms" if latencies else ""
            log.info("client %s disconnected after %d steps%s", peer, len(latencies), lat)

    async def _serve_client(self, ws: ServerConnection, slot: int, latencies: list[float]) -> None:
        step = 0  # steps taken in this connection's current episode; 0 = the next request starts one
        async for frame in ws:
            t0 = time.perf_counter()
            try:
                req = decode_request(frame, self.spec)
                ids = self.engine.encode(req.instruction)
            except (RequestError, ValueError) as e:
                log.info("client %s: bad request: %s", _peer(ws), e)
                await ws.send(f"error: {e}")
                continue
            start = req.episode_start or step == 0
            future = asyncio.get_running_loop().create_future()
            await self._queue.put(_Pending(StepInput(slot, req.images, ids, start), future))
            try:
                out, infer_ms, batch = await future
            except RuntimeError as e:
                await ws.send(f"error: {e}")
                step = 0  # the slot's memory is unknown after a failed step: start afresh
                continue
            step = 1 if start else step + 1
            out.update(step=step, server_timing={"infer_ms": infer_ms})
            await ws.send(wire.packb(out))
            latencies.append(1e3 * (time.perf_counter() - t0))
            log.debug("client %s step %d: %.1f ms (batch %d)", _peer(ws), step, latencies[-1], batch)


def _peer(ws: ServerConnection) -> str:
    addr = ws.remote_address
    return f"{addr[0]}:{addr[1]}" if isinstance(addr, tuple) and len(addr) >= 2 else str(addr)


class ServerThread:
    """A `PolicyServer` on its own event loop in a background thread (tests, benchmarks, notebooks).

    ``with ServerThread(server) as s: PolicyClient("127.0.0.1", s.port)``; `stop` ends it gracefully.
    """

    def __init__(self, server: PolicyServer):
        self.server = server
        self._ready = threading.Event()
        self._loop = asyncio.new_event_loop()
        self._stop: asyncio.Future | None = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._main, name="trackvla-serve", daemon=True)

    def _main(self) -> None:
        asyncio.set_event_loop(self._loop)
        self._stop = self._loop.create_future()
        try:
            self._loop.run_until_complete(self.server.run(self._stop, self._ready))
        except BaseException as e:
            self._error = e
            self._ready.set()
        finally:
            self._loop.close()

    @property
    def port(self) -> int:
        return self.server.port

    def start(self, timeout: float = 30.0) -> ServerThread:
        self._thread.start()
        if not self._ready.wait(timeout) or self._error is not None:
            raise RuntimeError(f"server: did not start ({self._error!r})")
        return self

    def stop(self, timeout: float = 30.0) -> None:
        if self._thread.is_alive():
            self._loop.call_soon_threadsafe(lambda: self._stop.done() or self._stop.set_result(None))
            self._thread.join(timeout)

    def __enter__(self) -> ServerThread:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def run_forever(server: PolicyServer) -> None:
    """Serve in this thread until SIGTERM or SIGINT, then shut down gracefully."""
    import signal

    async def main():
        loop = asyncio.get_running_loop()
        stop = loop.create_future()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, lambda s=sig: stop.done() or stop.set_result(s))
        await server.run(stop)

    asyncio.run(main())
