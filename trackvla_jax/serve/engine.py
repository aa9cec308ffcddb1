"""Batched inference for many connections: one compiled, vmapped `policy.policy_step` per batch bucket.

Every connection owns a slot of a device-resident table of `PolicyCarry` rows ([slots + 1, ...]; the last
row is scratch for padding). A batch of B requests pads to the smallest bucket >= B and runs

    table, out = step(params, table, slots int32 [b], obs uint8 [b, N, H, W, 3], ids int32 [b, L],
                      start bool [b])

which gathers the rows, starts a fresh carry where ``start``, steps them and scatters them back. Every
bucket is compiled when the engine is built, so no request waits on a compile. Not thread-safe: call
`Engine.step` from one thread (the server's inference worker).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from trackvla_jax import policy as policy_lib
from trackvla_jax.configs import ModelConfig
from trackvla_jax.tokenizer import WordTokenizer

__all__ = ["DEFAULT_BUCKETS", "Engine", "StepInput", "pick_bucket"]

DEFAULT_BUCKETS = (1, 2, 4, 8, 16)


@dataclasses.dataclass(frozen=True)
class StepInput:
    """One connection's request: its slot, images uint8 [N, H, W, 3], word ids int32 [L], episode start."""

    slot: int
    images: np.ndarray
    ids: np.ndarray
    start: bool


def pick_bucket(buckets: Sequence[int], n: int) -> int:
    """The smallest of the sorted ``buckets`` holding ``n`` requests."""
    for b in buckets:
        if b >= n:
            return b
    raise ValueError(f"batch: {n} requests exceed the largest bucket {buckets[-1]}")


def _batched_step(cfg: ModelConfig):
    fresh = policy_lib.init_carry(cfg)
    vstep = jax.vmap(policy_lib.policy_step, in_axes=(None, 0, 0, 0))

    def step(params, table, slots, obs, ids, start):
        carry = jax.tree.map(lambda t: t[slots], table)
        pick = lambda f, c: jnp.where(start.reshape((-1,) + (1,) * f.ndim), f[None], c)
        carry = jax.tree.map(pick, fresh, carry)
        carry, out = vstep(params, carry, obs, ids)
        table = jax.tree.map(lambda t, c: t.at[slots].set(c), table, carry)
        out = {
            "waypoints": out.waypoints, "token": out.token, "angle": out.angle, "distance": out.distance,
            "valid": out.valid, "confidence": out.confidence,
        }  # fmt: skip
        return table, out

    return step


class Engine:
    """The policy of ``cfg`` with ``params`` for up to ``slots`` connections, batched in ``buckets``."""

    def __init__(
        self, params: nnx.State, cfg: ModelConfig, slots: int = 64, buckets: Sequence[int] = DEFAULT_BUCKETS
    ):
        buckets = tuple(sorted(set(buckets)))
        if not buckets or any(not isinstance(b, int) or b < 1 for b in buckets):
            raise ValueError(f"buckets: expected ints >= 1, got {buckets!r}")
        if slots < 1:
            raise ValueError(f"slots: expected an int >= 1, got {slots}")
        self.cfg, self.params, self.slots, self.buckets = cfg, params, slots, buckets
        self.tokenizer = WordTokenizer()
        init = policy_lib.init_carry(cfg)
        self._table = jax.tree.map(lambda x: jnp.broadcast_to(x, (slots + 1, *x.shape)).copy(), init)
        self.compile_s: dict[int, float] = {}
        self._compiled = {b: self._compile(b) for b in buckets}

    @property
    def max_batch(self) -> int:
        return self.buckets[-1]

    def _compile(self, b: int):
        m, t0 = self.cfg, time.perf_counter()
        args = (
            self.params,
            self._table,
            jax.ShapeDtypeStruct((b,), jnp.int32),
            jax.ShapeDtypeStruct((b, m.num_views, m.image_size, m.image_size, 3), jnp.uint8),
            jax.ShapeDtypeStruct((b, m.instruction_len), jnp.int32),
            jax.ShapeDtypeStruct((b,), bool),
        )
        compiled = jax.jit(_batched_step(m), donate_argnums=1).lower(*args).compile()
        self.compile_s[b] = time.perf_counter() - t0
        return compiled

    def encode(self, instruction: str) -> np.ndarray:
        """The instruction's word ids int32 [instruction_len]; ValueError naming it when too long."""
        try:
            return self.tokenizer.encode(instruction, self.cfg.instruction_len)[0]
        except ValueError:
            n = len(self.tokenizer.words(instruction))
            raise ValueError(
                f"instruction: expected at most {self.cfg.instruction_len} words, got {n}"
            ) from None

    def step(self, items: Sequence[StepInput]) -> list[dict]:
        """One policy step for each item (distinct slots), as host values: waypoints float32 [M, 3],
        token int, angle / distance / confidence float, valid bool."""
        n = len(items)
        b, m = pick_bucket(self.buckets, n), self.cfg
        slots = np.full((b,), self.slots, np.int32)  # padding lanes use the scratch row
        obs = np.zeros((b, m.num_views, m.image_size, m.image_size, 3), np.uint8)
        ids = np.zeros((b, m.instruction_len), np.int32)
        start = np.ones((b,), bool)
        for i, it in enumerate(items):
            slots[i], obs[i], ids[i], start[i] = it.slot, it.images, it.ids, it.start
        self._table, out = self._compiled[b](self.params, self._table, slots, obs, ids, start)
        out = jax.device_get(out)
        return [
            {
                "waypoints": np.asarray(out["waypoints"][i], np.float32),
                "token": int(out["token"][i]),
                "angle": float(out["angle"][i]),
                "distance": float(out["distance"][i]),
                "valid": bool(out["valid"][i]),
                "confidence": float(out["confidence"][i]),
            }
            for i in range(n)
        ]
