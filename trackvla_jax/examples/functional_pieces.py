"""Polar-CoT, TIM and grid pooling on a toy batch of episodes, in one jitted ``vmap(lax.scan)``.

Each robot watches a target (four cameras); the target is occluded for a stretch longer than the
32-frame history window. The fake reasoning logits peak on the true sector (``<invalid>`` while occluded).
We report how well the memory still matches the target's appearance after the occlusion, with the paper's
confidence gate and with a naive memory that averages every step.
"""

from __future__ import annotations

import math
import time

import jax
import jax.numpy as jnp

from trackvla_jax import polar_cot, pooling, tim

CFG = polar_cot.PolarCoTConfig()
N_VIEWS, GRID, C, N_TOKENS = 4, 16, 16, 4


def fake_episode(key: jax.Array, steps: int):
    """One toy episode: patches [T, N, 16, 16, C], reasoning logits [T, K], appearance [C], occluded [T]."""
    k_app, k_walk, k_noise, k_logit, k_occ = jax.random.split(key, 5)
    appearance = jax.random.normal(k_app, (C,))
    appearance = appearance / jnp.linalg.norm(appearance)
    t = jnp.arange(steps, dtype=jnp.float32)
    phase = jax.random.uniform(k_walk, (), minval=0, maxval=2 * math.pi)
    bearing = polar_cot.wrap_angle(1.2 * jnp.sin(t / 30.0 + phase) + 0.01 * t)
    dist = 2.0 + 0.8 * jnp.sin(t / 19.0 + phase)
    start = jax.random.randint(k_occ, (), steps // 4, steps // 2)
    occluded = (t >= start) & (t < start + 48)

    yaws = tim.default_view_yaws(N_VIEWS)
    rel = polar_cot.wrap_angle(bearing[:, None] - yaws[None])  # [T, N]
    view = jnp.argmin(jnp.abs(rel), axis=1)
    u = jnp.clip(jnp.tan(jnp.take_along_axis(rel, view[:, None], 1)[:, 0]), -1, 1)
    col = jnp.clip(((1 - u) / 2 * GRID).astype(jnp.int32), 0, GRID - 1)
    cols = jnp.arange(GRID)
    hit = (jnp.arange(N_VIEWS)[None, :, None] == view[:, None, None]) & (
        jnp.abs(cols[None, None] - col[:, None, None]) <= 1
    )
    hit = hit & ~occluded[:, None, None]  # [T, N, W]
    patches = 0.3 * jax.random.normal(k_noise, (steps, N_VIEWS, GRID, GRID, C))
    patches = patches + hit[:, :, None, :, None] * appearance

    ids = polar_cot.encode(CFG, bearing, dist, ~occluded)
    logits = jax.random.normal(k_logit, (steps, CFG.vocab_size))
    logits = logits + 8.0 * jax.nn.one_hot(ids, CFG.vocab_size)
    return patches, logits, appearance, occluded


def track(patches, logits, gated: bool):
    """Scan the memory over one episode: patches [T, N, 16, 16, C], logits [T, K] -> memory mean [T, C]."""
    fine = pooling.grid_pool(patches, 8)  # [T, N, 8, 8, C]

    def step(state, xs):
        fine_t, logits_t = xs
        conf = polar_cot.confidence(CFG, logits_t)
        angle, _, _ = polar_cot.decode(CFG, jnp.argmax(logits_t))
        cand = tim.candidate(fine_t, angle, N_TOKENS)
        state = tim.update(state, cand, conf if gated else jnp.float32(1.0))
        return state, state.memory.mean(axis=0)

    _, mem = jax.lax.scan(step, tim.init(N_TOKENS, C), (fine, logits))
    return mem


def main(steps: int = 200, robots: int = 16, seed: int = 0) -> dict:
    if steps < 100:
        raise ValueError(f"steps: expected at least 100 (the occlusion lasts 48 steps), got {steps}")
    keys = jax.random.split(jax.random.PRNGKey(seed), robots)

    episodes = jax.jit(jax.vmap(lambda k: fake_episode(k, steps)))(keys)

    @jax.jit
    def evaluate(patches, logits, appearance, occluded):
        out = {}
        for name, gated in (("confidence-gated TIM", True), ("ungated running memory", False)):
            mem = jax.vmap(lambda p, lg, g=gated: track(p, lg, g))(patches, logits)
            cos = jnp.einsum("btc,bc->bt", mem, appearance) / (jnp.linalg.norm(mem, axis=-1) + 1e-9)
            out[name] = (jnp.sum(cos * occluded, 1) / jnp.sum(occluded, 1), jnp.mean(cos, 1))
        return out

    print(f"tracking {robots} toy episodes x {steps} steps (4 views, 48-step occlusion) ...", flush=True)
    t0 = time.perf_counter()
    res = jax.block_until_ready(evaluate(*episodes))
    t1 = time.perf_counter()
    res = jax.block_until_ready(evaluate(*episodes))
    t2 = time.perf_counter()
    n = 2 * robots * steps  # two memories
    print(
        f"compile + first run {t1 - t0:.2f} s; steady run {1e3 * (t2 - t1):.1f} ms for {n:,} steps of "
        f"pooling + confidence + candidate + update on {jax.devices()[0].platform}"
    )
    print(f"\n{'memory':<26}{'cos to target, occluded':>26}{'cos to target, all steps':>27}")
    summary = {}
    for name, (occ, allsteps) in res.items():
        summary[name] = (float(occ.mean()), float(allsteps.mean()))
        print(f"{name:<26}{summary[name][0]:>26.3f}{summary[name][1]:>27.3f}")
    return summary


if __name__ == "__main__":
    main()
