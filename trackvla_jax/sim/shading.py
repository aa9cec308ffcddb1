"""The renderers' shading model: procedural patterns, Lambert with one fixed light, fog."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from trackvla_jax.sim.prisms import BANDS, CHECKER, STRIPES

__all__ = ["light_direction", "pattern_factor", "shade"]


def pattern_factor(pattern, scale, ta, tb):
    """Brightness factor of the procedural patterns at texture coordinates (ta, tb), metres."""
    scale = jnp.maximum(scale, 1e-3)
    m1 = jnp.floor(ta / scale).astype(jnp.int32) & 1
    m2 = jnp.floor(tb / scale).astype(jnp.int32) & 1
    dark = jnp.where(
        pattern == STRIPES, m1, jnp.where(pattern == CHECKER, m1 ^ m2, jnp.where(pattern == BANDS, m2, 0))
    )
    return 1.0 - 0.28 * dark.astype(jnp.float32)


def shade(cfg, color, pattern, scale, nrm_dot_l, ta, tb, depth):
    """float32 [..., 3] -> uint8 [..., 3]: base colour x pattern x Lambert, faded by fog."""
    light = cfg.ambient + (1.0 - cfg.ambient) * jnp.maximum(nrm_dot_l, 0.0)
    factor = pattern_factor(pattern, scale, ta, tb) * light
    fog = jnp.exp(-depth / cfg.fog_distance)
    rgb = color * (factor * fog)[..., None] + jnp.asarray(cfg.fog_color, jnp.float32) * (1.0 - fog)[..., None]
    return jnp.round(jnp.clip(rgb, 0.0, 1.0) * 255.0).astype(jnp.uint8)


def light_direction(cfg):
    """float32 [3]: unit world direction towards the light, `cfg.light_dir` normalised."""
    ld = np.asarray(cfg.light_dir, np.float64)
    return (ld / np.linalg.norm(ld)).astype(np.float32)
