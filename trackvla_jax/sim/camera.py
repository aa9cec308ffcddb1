"""Pure-JAX multi-view cameras for prism worlds: column ray casting and a per-pixel reference.

Camera conventions (shared with `trackvla_jax.polar_cot` / `trackvla_jax.tim.candidate`):
  * The robot pose is (x, y, yaw) in the world frame (metres, radians CCW from +x). Every camera sits at
    the robot's (x, y) at height `CameraConfig.height`, level (no pitch/roll); per-world `CameraParams`
    (end of this docstring) can move the centre and change the height and field of view.
  * View v looks along yaw + v * 2pi / N (counter-clockwise; N = 4: front, left, back, right).
  * Images are square, W = H = image_size, row 0 at the top, column 0 at the left edge.
  * Pinhole with square pixels, T = tan(hfov / 2) (vfov = hfov). Column c has the horizontal tangent
    u_c = 1 - (c + 0.5) * 2 / W (u = +1 at the left edge), i.e. azimuth yaw_v + atan(u_c * T); row r has
    the vertical tangent v_r = 1 - (r + 0.5) * 2 / H (up positive). The camera-frame ray of pixel (r, c)
    is forward + u_c T * left + v_r T * up. Inversely a bearing `a` (robot frame) lands at
    u = tan(a - yaw_v) / T, continuous column x = (1 - u) / 2 * W - 0.5, as Polar-CoT assumes.

Outputs of `render` / `render_reference` (per world):
  rgb    uint8   [N, H, W, 3]  Lambertian shading (fixed light, face normals), procedural patterns, fog.
  seg    int32   [N, H, W]     the hit prism's `body` (0 = static world, 1 = target, 2.. = others); floor
                               and ceiling are 0 (static world); -1 where a ray hits nothing (only possible
                               without a ceiling).
  depth  float32 [N, H, W]     Euclidean distance from the camera centre to the hit along the ray, metres;
                               `max_depth` where nothing is hit.
`render_full` / `render_reference_full` also return ``index`` int32 [N, H, W]: the hit prism's index into
the concatenation (static prisms, then dynamic ones), -1 floor, -2 ceiling, -3 nothing.

Fast path (`render`). Every object is a vertical prism, so the 3-D ray of pixel (r, c) is the 2-D ray of
column c, parameterised by horizontal distance t, with height z(t) = h + s_rc t (slope s_rc = v_r T / |h_c|,
|h_c| = sqrt(1 + (u_c T)^2)). The 2-D ray meets prism g on [t_in, t_out]; the 3-D ray hits it iff
z(t_in) in [z0, z1] (side face, at t_in), or z(t_in) > z1 >= z(t_out) (top face, at (z1 - h) / s), or
z(t_in) < z0 <= z(t_out) (bottom face, at (z0 - h) / s). Equivalently the prism covers the slope interval
[(z0 - h) / t_{in or out}, (z1 - h) / t_{in or out}] (t_in for a bound on the camera's side of the
height, t_out otherwise) at horizontal distance max(t_in, z_face / s). This is exact, not an approximation.

Per world: (0) optionally (`cull_budget`), each view keeps only the prisms whose bounding circle overlaps
its wedge of azimuths, at most `cull_budget` of them, nearest first (exact while the budget suffices);
(1) every prism is intersected with every column's 2-D ray; (2) the `k_nearest` prisms with the smallest
t_in are kept per column (`lax.top_k`); (3) every pixel takes the nearest of those k candidates and of the
floor / ceiling plane.

Failure mode of (2): if more than k prisms' footprints cross one column, the farthest (by t_in) are
dropped. Pixels whose true first hit is a dropped prism show what lies behind it (the floor, the ceiling,
or nothing). Nearer objects are never dropped, so a human in front is always drawn; a wall dropped this
way has k nearer objects in the same column in front of it. At k = 8 this needs e.g. two humans in line
plus furniture in one column (about 7 human parts can share a column). `render_reference` has no limit.
Failure mode of (0): when more than `cull_budget` prisms are in a view's wedge, the farthest (by distance
to the bounding circle) are dropped from that view, with the same consequence.

Exactness: up to float32 rounding at exact silhouette edges, the fast path equals the reference, with one
documented tie rule: the per-pixel depth comparison uses t rounded to 2^(b - 24) relative (b = bits of
the candidate number + 1, i.e. 5 for k = 8: about 2e-6), so two surfaces closer than that along one ray
go to the candidate with the smaller t_in, and a prism wins ties with the floor / ceiling. Depth itself is
recomputed exactly from the winner.

Implementation notes (XLA:CPU): intermediate tables are materialised with an identity dot (see
`_materialize`), the per-pixel winner is one packed float key, and RGB is computed as one packed uint32 per
pixel, because XLA otherwise re-evaluates shared per-column work for every pixel and the pixel pipeline
for every channel.

Everything is jittable (`cfg` is static and hashable) and vmaps over worlds; views are batched inside.

Per-world camera parameters (`CameraParams`, optional ``params`` of every renderer). ``params=None`` (the
default) renders with `cfg.height` / `cfg.hfov` at the robot's (x, y), with the per-pixel tables folded
into compile-time constants. A `CameraParams(height f32[], hfov f32[], offset f32[2])` overrides them with
array values that may be traced and vmapped over worlds (one rig per world, e.g. per-episode
randomisation): tangents, slopes, the culling wedge and the reference's pixel rays are then computed at
run time from ``params.hfov``; `cfg.height` / `cfg.hfov` are ignored (`num_views`, `image_size` and the
rest still come from `cfg`). Every view's camera centre is the robot's (x, y) + R(yaw) @ ``offset``
(``offset`` = (forward, left) in the robot frame, metres) at height ``params.height``; the views still
look along yaw + v * 2pi / N, so the pixel conventions above hold with T = tan(params.hfov / 2). Concrete
params are checked (finite; hfov in (0, pi); height > 0; ValueError naming the field); under jit they
cannot raise, and a world whose params break these rules renders a blank frame, as for a non-finite pose.
The traced path builds its per-pixel tables at run time instead of folding constants (on a 2-core CPU,
16 worlds x 1 view x 64 px, jit(vmap): about 10% fewer frames/s); with params equal to
`CameraParams.from_config(cfg)` it gives the static path's images up to float32 rounding of those tables
(tan and atan are evaluated in float32 instead of float64).
`CameraJitter` describes ranges to draw per-episode params from (`sample_camera_params`).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from trackvla_jax._checks import check_positive_int, is_concrete
from trackvla_jax.sim.prisms import BANDS, BOX, CHECKER, STRIPES, Prisms, check_prisms, concat_prisms
from trackvla_jax.sim.scene import Scene

__all__ = [
    "CEILING",
    "FLOOR",
    "NOTHING",
    "CameraConfig",
    "CameraJitter",
    "CameraParams",
    "check_camera_params",
    "pixel_rays",
    "render",
    "render_full",
    "render_reference",
    "render_reference_full",
    "sample_camera_params",
    "view_yaws",
]

FLOOR, CEILING, NOTHING = -1, -2, -3  # `index` values that are not prisms


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """Static camera rig parameters (hashable: a static jit argument).

    num_views: N >= 1 cameras at yaw offsets v * 2pi / N. image_size: square images, >= 16 px.
    hfov: horizontal (= vertical) field of view, radians in (0, pi). height: camera height, metres, > 0.
    k_nearest: prisms kept per column by the fast path (see the module docstring for what happens when
    more overlap; at most 127). cull_budget: None (default) tests every prism in every view; an int enables
    per-view frustum culling keeping at most that many prisms per view (faster; see the module
    docstring for its failure mode). max_depth: depth reported where nothing is hit.
    fog_distance: metres, colour fades to
    `fog_color` as exp(-depth / fog_distance). light_dir: world direction towards the light (normalised
    here). ambient: fraction of light on faces turned away from it.
    """

    num_views: int = 1
    image_size: int = 64
    hfov: float = math.pi / 2
    height: float = 0.7
    k_nearest: int = 8
    cull_budget: int | None = None
    max_depth: float = 100.0
    fog_distance: float = 18.0
    fog_color: tuple[float, float, float] = (0.72, 0.74, 0.78)
    light_dir: tuple[float, float, float] = (0.35, 0.55, 0.75)
    ambient: float = 0.45

    def __post_init__(self):
        check_positive_int("num_views", self.num_views)
        check_positive_int("image_size", self.image_size, minimum=16)
        check_positive_int("k_nearest", self.k_nearest)
        if self.k_nearest > 127:
            raise ValueError(f"k_nearest: expected an int in [1, 127], got {self.k_nearest}")
        if self.cull_budget is not None:
            check_positive_int("cull_budget", self.cull_budget)
        if not (isinstance(self.hfov, int | float) and 0.0 < self.hfov < math.pi):
            raise ValueError(f"hfov: expected radians in (0, pi), got {self.hfov!r}")
        for name in ("height", "max_depth", "fog_distance"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected a positive finite number, got {v!r}")
        if not 0.0 <= self.ambient <= 1.0:
            raise ValueError(f"ambient: expected a fraction in [0, 1], got {self.ambient!r}")
        if len(self.fog_color) != 3 or len(self.light_dir) != 3 or not any(self.light_dir):
            raise ValueError("fog_color/light_dir: expected 3 numbers each (light_dir not all zero)")


@struct.dataclass
class CameraParams:
    """Per-world camera rig values that may be traced (a pytree; vmap it over worlds with the scene).

    height: f32 [] camera height above the floor, metres (> 0). hfov: f32 [] horizontal (= vertical) field
    of view, radians in (0, pi). offset: f32 [2] camera centre in the robot frame, (forward, left) metres.
    """

    height: jax.Array
    hfov: jax.Array
    offset: jax.Array

    @classmethod
    def from_config(cls, cfg: CameraConfig) -> CameraParams:
        """The static rig of `cfg` as params: cfg.height, cfg.hfov, no offset (float32)."""
        if not isinstance(cfg, CameraConfig):
            raise ValueError(f"cfg: expected a CameraConfig, got {type(cfg).__name__}")
        return cls(
            height=jnp.float32(cfg.height), hfov=jnp.float32(cfg.hfov), offset=jnp.zeros(2, jnp.float32)
        )

    def as_vector(self) -> jax.Array:
        """float32 [..., 4]: (height, hfov, offset forward, offset left); leading batch axes are kept."""
        f = lambda x: jnp.asarray(x, jnp.float32)
        off = f(self.offset)
        return jnp.stack([f(self.height), f(self.hfov), off[..., 0], off[..., 1]], -1)

    @classmethod
    def from_vector(cls, v) -> CameraParams:
        """The inverse of `as_vector`: float [..., 4] (e.g. a dataset's recorded rigs) -> params [...]."""
        if np.shape(v)[-1:] != (4,):
            raise ValueError(
                f"v: expected [..., 4] = (height, hfov, offset forward, offset left), got {np.shape(v)}"
            )
        v = jnp.asarray(v, jnp.float32)
        return cls(height=v[..., 0], hfov=v[..., 1], offset=v[..., 2:])


def check_camera_params(params, name: str = "params") -> None:
    """Raise ValueError unless `params` is a `CameraParams` of one world (height [], hfov [], offset [2]);
    concrete values must also be finite with hfov in (0, pi) and height > 0 (skipped for tracers)."""
    if not isinstance(params, CameraParams):
        raise ValueError(f"{name}: expected a CameraParams (or None), got {type(params).__name__}")
    for field, shape in (("height", ()), ("hfov", ()), ("offset", (2,))):
        x = getattr(params, field)
        if np.shape(x) != shape:
            raise ValueError(
                f"{name}.{field}: expected shape {shape} for one world (vmap for batches), got {np.shape(x)}"
            )
        if not jnp.issubdtype(jnp.result_type(x), jnp.number) or jnp.issubdtype(
            jnp.result_type(x), jnp.complexfloating
        ):
            raise ValueError(f"{name}.{field}: expected real numbers, got dtype {jnp.result_type(x)}")
        if is_concrete(x) and not np.all(np.isfinite(np.asarray(x, np.float64))):
            raise ValueError(f"{name}.{field}: expected finite values, got {np.asarray(x).tolist()}")
    if is_concrete(params.hfov) and not 0.0 < float(params.hfov) < math.pi:
        raise ValueError(f"{name}.hfov: expected radians in (0, pi), got {float(params.hfov)!r}")
    if is_concrete(params.height) and not float(params.height) > 0.0:
        raise ValueError(f"{name}.height: expected a positive number of metres, got {float(params.height)!r}")


def _check_range(name, value, lo, hi, *, open_lo=False, open_hi=False):
    """A (low, high) pair of finite floats with low <= high inside [lo, hi] (or the open ends); as a tuple."""
    try:
        pair = tuple(float(x) for x in value)
    except (TypeError, ValueError):
        pair = ()
    if len(pair) != 2 or not all(math.isfinite(x) for x in pair) or pair[0] > pair[1]:
        raise ValueError(f"{name}: expected a (low, high) pair of finite numbers, low <= high, got {value!r}")
    bad_lo = pair[0] <= lo if open_lo else pair[0] < lo
    bad_hi = pair[1] >= hi if open_hi else pair[1] > hi
    if bad_lo or bad_hi:
        span = f"{'(' if open_lo else '['}{lo:g}, {hi:g}{')' if open_hi else ']'}"
        raise ValueError(f"{name}: expected both ends in {span}, got {value!r}")
    return pair


@dataclasses.dataclass(frozen=True)
class CameraJitter:
    """Ranges of per-episode camera randomisation (hashable; sampled by `sample_camera_params`).

    height_range: (low, high) metres, low > 0. hfov_range: (low, high) radians inside (0, pi).
    offset_max: metres >= 0; the camera centre moves by up to this much along each robot-frame axis
    (forward and left, independently). Every value is drawn uniformly.
    """

    height_range: tuple[float, float] = (0.55, 0.85)
    hfov_range: tuple[float, float] = (math.radians(75.0), math.radians(105.0))
    offset_max: float = 0.1

    def __post_init__(self):
        pair = _check_range("height_range", self.height_range, 0.0, math.inf, open_lo=True, open_hi=True)
        object.__setattr__(self, "height_range", pair)
        pair = _check_range("hfov_range", self.hfov_range, 0.0, math.pi, open_lo=True, open_hi=True)
        object.__setattr__(self, "hfov_range", pair)
        v = self.offset_max
        if isinstance(v, bool) or not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
            raise ValueError(f"offset_max: expected a finite number of metres >= 0, got {v!r}")
        object.__setattr__(self, "offset_max", float(v))


def sample_camera_params(key, jitter: CameraJitter) -> CameraParams:
    """`CameraParams` drawn uniformly from the ranges of `jitter` (deterministic per key; jittable)."""
    if not isinstance(jitter, CameraJitter):
        raise ValueError(f"jitter: expected a CameraJitter, got {type(jitter).__name__}")
    k_h, k_f, k_o = jax.random.split(key, 3)
    uniform = lambda k, lo, hi, shape=(): jax.random.uniform(k, shape, jnp.float32, lo, hi)
    m = jitter.offset_max
    return CameraParams(
        height=uniform(k_h, *jitter.height_range),
        hfov=uniform(k_f, *jitter.hfov_range),
        offset=uniform(k_o, -m, m, (2,)),
    )


def view_yaws(cfg: CameraConfig) -> np.ndarray:
    """float32 [N]: yaw offsets of the views, v * 2pi / N."""
    return (np.arange(cfg.num_views) * (2.0 * np.pi / cfg.num_views)).astype(np.float32)


def _tangents(cfg: CameraConfig):
    n = cfg.image_size
    t = math.tan(cfg.hfov / 2.0)
    u = 1.0 - (np.arange(n, dtype=np.float64) + 0.5) * 2.0 / n  # [W], +1 left edge
    v = 1.0 - (np.arange(n, dtype=np.float64) + 0.5) * 2.0 / n  # [H], +1 top edge
    return u, v, t


def pixel_rays(cfg: CameraConfig, dtype=np.float32) -> np.ndarray:
    """[H, W, 3] (float32 by default): unit camera-frame ray of every pixel, axes (forward, left, up)."""
    u, v, t = _tangents(cfg)
    d = np.stack(np.broadcast_arrays(np.ones((len(v), len(u))), (u * t)[None, :], (v * t)[:, None]), -1)
    return (d / np.linalg.norm(d, axis=-1, keepdims=True)).astype(dtype)


# ----------------------------------------------------------------------------------------------------
# Checks and shared pieces


def _prepare(scene, prisms_dynamic, cam_pose, cfg, params=None, dtype=jnp.float32):
    if not isinstance(cfg, CameraConfig):
        raise ValueError(f"cfg: expected a CameraConfig, got {type(cfg).__name__}")
    if params is not None:
        check_camera_params(params)
    if not isinstance(scene, Scene):
        raise ValueError(f"scene: expected a Scene, got {type(scene).__name__}")
    check_prisms("scene.prisms", scene.prisms)
    if prisms_dynamic is not None:
        check_prisms("prisms_dynamic", prisms_dynamic)
    if np.shape(cam_pose) != (3,):
        raise ValueError(
            "cam_pose: expected shape (3,) = (x, y, yaw) for one world (vmap for batches), "
            f"got {np.shape(cam_pose)}"
        )
    if is_concrete(cam_pose) and not np.all(np.isfinite(np.asarray(cam_pose, np.float64))):
        raise ValueError(f"cam_pose: expected finite (x, y, yaw), got {np.asarray(cam_pose).tolist()}")
    prisms = concat_prisms(scene.prisms, prisms_dynamic)
    if prisms.num > 1024:
        raise ValueError(f"prisms: expected at most 1024 static + dynamic prisms, got {prisms.num}")
    if is_concrete(prisms.body):
        body = np.asarray(prisms.body)
        if body.size and (body.min() < 0 or body.max() > 255):
            raise ValueError(
                f"body: expected segmentation ids in [0, 255], got range [{body.min()}, {body.max()}]"
            )
    if dtype != jnp.float32:
        if jnp.dtype(dtype) != jnp.float64 or not jax.config.jax_enable_x64:
            raise ValueError(
                f"dtype: expected float32, or float64 inside `jax.enable_x64(True)`, got {dtype}"
            )
        cast = lambda x: jnp.asarray(x, dtype) if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating) else x
        prisms = jax.tree_util.tree_map(cast, prisms)
        scene = jax.tree_util.tree_map(cast, scene)
    if params is not None:
        params = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), params)
        # The static rig fields are unused with params: normalise them so compilations are shared.
        cfg = dataclasses.replace(cfg, hfov=CameraConfig.hfov, height=CameraConfig.height)
    return scene, prisms, jnp.asarray(cam_pose, dtype), cfg, params


def _pattern_factor(pattern, scale, ta, tb):
    """Brightness factor of the procedural patterns at texture coordinates (ta, tb), metres."""
    scale = jnp.maximum(scale, 1e-3)
    m1 = jnp.floor(ta / scale).astype(jnp.int32) & 1
    m2 = jnp.floor(tb / scale).astype(jnp.int32) & 1
    dark = jnp.where(
        pattern == STRIPES, m1, jnp.where(pattern == CHECKER, m1 ^ m2, jnp.where(pattern == BANDS, m2, 0))
    )
    return 1.0 - 0.28 * dark.astype(jnp.float32)


def _shade(cfg, color, pattern, scale, nrm_dot_l, ta, tb, depth):
    """float32 [..., 3] -> uint8 [..., 3]: base colour x pattern x Lambert, faded by fog."""
    light = cfg.ambient + (1.0 - cfg.ambient) * jnp.maximum(nrm_dot_l, 0.0)
    factor = _pattern_factor(pattern, scale, ta, tb) * light
    fog = jnp.exp(-depth / cfg.fog_distance)
    rgb = color * (factor * fog)[..., None] + jnp.asarray(cfg.fog_color, jnp.float32) * (1.0 - fog)[..., None]
    return jnp.round(jnp.clip(rgb, 0.0, 1.0) * 255.0).astype(jnp.uint8)


def _light(cfg):
    ld = np.asarray(cfg.light_dir, np.float64)
    return (ld / np.linalg.norm(ld)).astype(np.float32)


# ----------------------------------------------------------------------------------------------------
# Fast path: one 2-D ray per column


_BIG = 3.0e38  # stands in for +inf inside materialised tables (0 * inf would be NaN in the identity dot)


def _materialize(x):
    """Identity on the last axis that XLA:CPU does not fuse through: a dot with the identity matrix.

    XLA duplicates cheap elementwise producers into every consumer fusion (and into broadcasts): without
    this, the per-candidate table below, with its gather, divisions and atan2, is recomputed for every
    one of the H rows of a column. `lax.optimization_barrier` is dropped before fusion on CPU and a
    scatter-based copy is slow under vmap. Values must be finite (0 * inf is NaN); the product with
    exact zeros and ones is exact in float32.
    """
    eye = jnp.eye(x.shape[-1], dtype=x.dtype)
    return jnp.matmul(x, eye, precision=jax.lax.Precision.HIGHEST)


def _slab(o_, d_, h_):
    tiny = 1e-12
    d_ = jnp.where(jnp.abs(d_) < tiny, jnp.where(d_ < 0, -tiny, tiny), d_)
    inv = 1.0 / d_
    a, b = (-h_ - o_) * inv, (h_ - o_) * inv
    return jnp.minimum(a, b), jnp.maximum(a, b)


def _footprint_interval(olx, oly, hx, hy, is_box, dlx, dly):
    """Entry/exit distances (t_near, t_far) of unit 2-D rays (local frame) with box / disc footprints."""
    nx, fx = _slab(olx, dlx, hx)
    ny, fy = _slab(oly, dly, hy)
    b = olx * dlx + oly * dly
    disc = b * b - (olx * olx + oly * oly - hx * hx)
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    tn = jnp.where(is_box, jnp.maximum(nx, ny), -b - sq)
    tf = jnp.where(is_box, jnp.minimum(fx, fy), jnp.where(disc >= 0, -b + sq, -jnp.inf))
    return tn, tf


def _u32_to_rgb(packed):
    """uint32 [...] holding r | g << 8 | b << 16 -> uint8 [..., 3] (byte order independent)."""
    if np.little_endian:
        return jax.lax.bitcast_convert_type(packed, jnp.uint8)[..., :3]
    return jnp.stack([(packed >> (8 * i)).astype(jnp.uint8) for i in range(3)], -1)


def _bad_params(params):
    """bool []: traced params outside their domain (non-finite, hfov not in (0, pi), height <= 0)."""
    finite = jnp.isfinite(params.height) & jnp.isfinite(params.hfov) & jnp.all(jnp.isfinite(params.offset))
    return ~(finite & (params.hfov > 0) & (params.hfov < jnp.pi) & (params.height > 0))


def _camera_origin(pose, params):
    """(x, y, yaw) of the camera centre: the robot's (x, y) + R(yaw) @ params.offset, same yaw."""
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    ox, oy = params.offset[0], params.offset[1]
    return jnp.stack([pose[0] + c * ox - s * oy, pose[1] + s * ox + c * oy, pose[2]])


def _blank_if_bad(pose, out, cfg, params=None):
    """A non-finite pose or, with params, params outside their domain (only possible under jit, where
    they cannot raise) render a blank frame: rgb 0, seg -1, depth max_depth, index NOTHING; never NaN."""
    bad = ~jnp.all(jnp.isfinite(pose))
    if params is not None:
        bad = bad | _bad_params(params)
    return {
        "rgb": jnp.where(bad, jnp.uint8(0), out["rgb"]),
        "seg": jnp.where(bad, -1, out["seg"]),
        "depth": jnp.where(bad, jnp.asarray(cfg.max_depth, out["depth"].dtype), out["depth"]),
        "index": jnp.where(bad, NOTHING, out["index"]),
    }


def _ray_tables(cfg: CameraConfig, params):
    """Per-pixel slope, 1 / slope (0 where level), distance factor sqrt(1 + slope^2) [H, W], the
    downward mask [H, W], the camera height, the cos / sin of every column's azimuth offset [V, W] and
    the half field of view. params None: compile-time constants from cfg (float64, rounded once);
    otherwise float32 arrays computed from the (possibly traced) params."""
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    u, v, tt = _tangents(cfg)
    if params is None:
        hnorm = np.sqrt(1.0 + (u * tt) ** 2)  # [W]
        slope_np = (v[:, None] * tt) / hnorm[None, :]  # [H, W]
        with np.errstate(divide="ignore"):
            inv_np = np.where(slope_np != 0, 1.0 / np.where(slope_np != 0, slope_np, 1.0), 0.0)
        az = view_yaws(cfg)[:, None].astype(np.float64) + np.arctan(u * tt)[None, :]  # [V, W] offsets
        return dict(
            slope=f32(slope_np),
            inv_s=f32(inv_np),
            dist_factor=f32(np.sqrt(1.0 + slope_np**2)),
            down=jnp.asarray(slope_np < 0),
            zc=jnp.float32(cfg.height),
            ca=f32(np.cos(az)),
            sa=f32(np.sin(az)),
            half_fov=cfg.hfov / 2,
        )
    t = jnp.tan(params.hfov / 2)
    ut = f32(u) * t  # [W]
    slope = f32(v)[:, None] * (t / jnp.sqrt(1.0 + ut * ut))[None, :]  # [H, W]
    level = v[:, None] == 0  # exact zero slopes, static (odd sizes only)
    az = f32(view_yaws(cfg))[:, None] + jnp.arctan(ut)[None, :]
    return dict(
        slope=slope,
        inv_s=jnp.where(level, 0.0, 1.0 / jnp.where(level, 1.0, slope)),
        dist_factor=jnp.sqrt(1.0 + slope * slope),
        down=jnp.asarray(np.broadcast_to(v[:, None] < 0, (len(v), len(u)))),
        zc=params.height,
        ca=jnp.cos(az),
        sa=jnp.sin(az),
        half_fov=params.hfov / 2,
    )


def _render_fast(scene: Scene, p: Prisms, pose, cfg: CameraConfig, params=None):
    n, nv = cfg.image_size, cfg.num_views
    k = min(cfg.k_nearest, p.num)
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    robot_pose = pose
    if params is not None:
        pose = _camera_origin(pose, params)  # from here on pose[:2] is the camera centre
    tab = _ray_tables(cfg, params)
    slope, inv_s, dist_factor, down, zc = (tab[f] for f in ("slope", "inv_s", "dist_factor", "down", "zc"))
    ceil = scene.ceiling_height
    light = _light(cfg)

    # --- column stage: every prism against the 2-D ray of every column, [V, W, G]
    ca, sa = tab["ca"], tab["sa"]
    cyaw, syaw = jnp.cos(pose[2]), jnp.sin(pose[2])
    dirs = _materialize(jnp.stack([cyaw * ca - syaw * sa, syaw * ca + cyaw * sa], -1))  # [V, W, 2] unit
    dx, dy = dirs[..., 0], dirs[..., 1]
    c, s = jnp.cos(p.yaw), jnp.sin(p.yaw)
    rx, ry = pose[0] - p.center[:, 0], pose[1] - p.center[:, 1]
    live = p.active & (p.z1 > p.z0)
    table = _materialize(
        jnp.stack(
            [
                c,
                s,
                c * rx + s * ry,
                -s * rx + c * ry,
                p.half[:, 0],
                p.half[:, 1],
                p.z0,
                p.z1,
                f32(p.kind == BOX),
                p.color[:, 0],
                p.color[:, 1],
                p.color[:, 2],
                f32(p.pattern),
                p.scale,
                f32(p.body),
                f32(jnp.arange(p.num)),
                f32(live),
            ],
            -1,
        )
    )  # [G, 17]
    (
        P_COS,
        P_SIN,
        P_OLX,
        P_OLY,
        P_HX,
        P_HY,
        P_Z0,
        P_Z1,
        P_BOX,
        P_R,
        P_G,
        P_B,
        P_PAT,
        P_SCALE,
        P_BODY,
        P_INDEX,
        P_LIVE,
    ) = range(17)
    gv = p.num if cfg.cull_budget is None else min(cfg.cull_budget, p.num)
    if gv < p.num:
        # Frustum culling: keep, per view, the `gv` live prisms nearest to the camera whose bounding circle
        # overlaps the view's wedge of azimuths (exact: a culled prism cannot meet any column ray).
        q = p.center - pose[:2]
        dist = jnp.hypot(q[:, 0], q[:, 1])
        rho = jnp.where(p.kind == BOX, jnp.hypot(p.half[:, 0], p.half[:, 1]), p.half[:, 0])
        alpha = jnp.where(dist > rho, jnp.arcsin(jnp.clip(rho / jnp.maximum(dist, 1e-9), 0.0, 1.0)), jnp.pi)
        psi = pose[2] + jnp.asarray(view_yaws(cfg))
        delta = jnp.mod(jnp.arctan2(q[:, 1], q[:, 0])[None, :] - psi[:, None] + jnp.pi, 2 * jnp.pi) - jnp.pi
        vis = live & (jnp.abs(delta) <= tab["half_fov"] + alpha + 1e-3)  # [V, G]
        score, sel = jax.lax.top_k(-jnp.where(vis, dist - rho, jnp.inf), gv)  # [V, gv]
        vtable = table[sel]  # [V, gv, 17]
        vtable = vtable.at[..., P_LIVE].set(jnp.where(jnp.isfinite(score), vtable[..., P_LIVE], 0.0))
    else:
        vtable = jnp.broadcast_to(table, (nv, *table.shape))
    col = lambda i: vtable[:, None, :, i]  # [V, 1, gv]
    dlx = col(P_COS) * dx[..., None] + col(P_SIN) * dy[..., None]  # [V, W, gv]
    dly = -col(P_SIN) * dx[..., None] + col(P_COS) * dy[..., None]
    tn, tf = _footprint_interval(col(P_OLX), col(P_OLY), col(P_HX), col(P_HY), col(P_BOX) > 0, dlx, dly)
    t_in = jnp.where((col(P_LIVE) > 0) & (tn <= tf) & (tf > 0), jnp.maximum(tn, 0.0), jnp.inf)
    # Nearest k by t_in. (Dropping prisms behind the first full-height one first would not change this set.)
    neg, idx = jax.lax.top_k(-t_in, k)  # [V, W, k]

    # --- the k candidates of each column, laid out [V, k, W] (W minor, as the pixel loop wants): re-intersect
    # (cheap) for t_out, the side-face normal and texture coordinate.
    idx_t, tin = jnp.swapaxes(idx, 1, 2), -jnp.swapaxes(neg, 1, 2)  # [V, k, W]
    valid = jnp.isfinite(tin)
    rows = jax.vmap(lambda t, i: t[i])(vtable, idx_t)  # [V, k, W, 17]
    r = lambda i: rows[..., i]
    dxk, dyk = dx[:, None, :], dy[:, None, :]
    cdlx = r(P_COS) * dxk + r(P_SIN) * dyk
    cdly = -r(P_SIN) * dxk + r(P_COS) * dyk
    is_box = r(P_BOX) > 0
    _, tout = _footprint_interval(r(P_OLX), r(P_OLY), r(P_HX), r(P_HY), is_box, cdlx, cdly)
    tin0 = jnp.where(valid, tin, 0.0)
    lx, ly = r(P_OLX) + tin0 * cdlx, r(P_OLY) + tin0 * cdly  # side hit point, local frame
    # Box face: the local axis the hit point is extreme along; discs use the same rule (hx = hy) for
    # their texture coordinate and the radial normal.
    on_x = jnp.abs(lx) * r(P_HY) >= jnp.abs(ly) * r(P_HX)
    rad = jnp.maximum(r(P_HX), 1e-6)
    nlx = jnp.where(is_box, jnp.where(on_x, jnp.sign(lx), 0.0), lx / rad)
    nly = jnp.where(is_box, jnp.where(on_x, 0.0, jnp.sign(ly)), ly / rad)
    nwx = r(P_COS) * nlx - r(P_SIN) * nly
    nwy = r(P_SIN) * nlx + r(P_COS) * nly
    side_light = cfg.ambient + (1.0 - cfg.ambient) * jnp.maximum(nwx * light[0] + nwy * light[1], 0.0)
    tex_a = jnp.where(on_x, ly, lx)
    z0k, z1k = r(P_Z0), r(P_Z1)
    tin_safe = jnp.maximum(tin0, 1e-9)
    # Slope interval [lo, hi] in which the candidate is hit; empty for invalid slots.
    lo = jnp.where(z0k <= zc, (z0k - zc) / tin_safe, (z0k - zc) / jnp.maximum(tout, tin_safe))
    hi = jnp.where(z1k >= zc, (z1k - zc) / tin_safe, (z1k - zc) / jnp.maximum(tout, tin_safe))
    lo = jnp.clip(jnp.where(valid, lo, _BIG), -_BIG, _BIG)
    hi = jnp.clip(jnp.where(valid, hi, -_BIG), -_BIG, _BIG)
    ids = r(P_INDEX) + 1024.0 * r(P_BODY) + 262144.0 * r(P_PAT)  # exact integers < 2^24
    fields = [lo, hi, tin0, z1k - zc, z0k - zc, r(P_R), r(P_G), r(P_B), side_light, r(P_SCALE), tex_a, ids]
    LO, HI, TIN, ZDN, ZUP, CR, CG, CB, SL, SC, TEX, IDS = range(len(fields))
    # [F, V, k, W], materialised by an identity dot.
    eye = jnp.eye(len(fields), dtype=jnp.float32)
    cand = jnp.einsum("fg,vkwg->fvkw", eye, jnp.stack(fields, -1), precision=jax.lax.Precision.HIGHEST)

    # --- row stage, per pixel [V, H, W]: nearest of the k candidates and the floor/ceiling plane.
    # Each candidate's hit distance t is packed with (candidate number, side-face flag) into the low
    # mantissa bits of a positive float, so one elementwise min chain finds the winner (nearer t first,
    # then the lower number = the nearer t_in; the plane has the highest number so prisms win its ties).
    # The packed key is then materialised once and every output decodes it; the exact t is recomputed
    # from the winner's fields, the quantised t (relative error < 2^(bits - 24)) only feeds shading.
    cj = lambda f, j: cand[f, :, j, None, :]  # [V, 1, W]
    shape = (nv, n, n)
    nbits = (k + 1).bit_length() + 1
    low = (1 << nbits) - 1
    as_int = lambda x: jax.lax.bitcast_convert_type(x, jnp.int32)
    as_float = lambda x: jax.lax.bitcast_convert_type(x, jnp.float32)
    pack = lambda t, j, side: as_float((as_int(jnp.clip(t, 1e-30, _BIG)) & ~low) | (j << 1) | side)
    t_plane = jnp.where(down, -zc * inv_s, jnp.where(slope > 0, (ceil - zc) * inv_s, _BIG))
    key = jnp.broadcast_to(pack(t_plane, k, 0), shape)
    for j in range(k):
        tface = jnp.where(down, cj(ZDN, j), cj(ZUP, j)) * inv_s
        tin_j = cj(TIN, j)
        inside = (slope >= cj(LO, j)) & (slope <= cj(HI, j))
        kj = pack(jnp.maximum(tin_j, tface), j, (tin_j >= tface).astype(jnp.int32))
        key = jnp.minimum(key, jnp.where(inside, kj, _BIG))
    key = _materialize(key)
    kbits = as_int(key)
    bj = (kbits >> 1) & ((1 << (nbits - 1)) - 1)
    plane = bj == k
    side = (kbits & 1) > 0
    t_quant = as_float(kbits & ~low)
    hit = t_quant < 0.5 * _BIG

    def winner(f, plane_value):
        acc = jnp.broadcast_to(jnp.asarray(plane_value, jnp.float32), shape)
        for j in range(k):
            acc = jnp.where(bj == j, cj(f, j), acc)
        return acc

    fcol, ccol = scene.floor_color, scene.ceiling_color
    tface_b = jnp.where(down, winner(ZDN, 0.0), winner(ZUP, 0.0)) * inv_s
    best = jnp.where(plane, t_plane, jnp.maximum(winner(TIN, 0.0), tface_b))
    depth = jnp.where(hit, best * dist_factor, cfg.max_depth)
    tb_ = jnp.where(hit, t_quant, 0.0)
    cap_light = jnp.where(
        down,
        cfg.ambient + (1.0 - cfg.ambient) * max(light[2], 0.0),
        cfg.ambient + (1.0 - cfg.ambient) * max(-light[2], 0.0),
    )
    lit = jnp.where(side, winner(SL, 0.0), cap_light)
    wx = pose[0] + tb_ * dx[:, None, :]
    wy = pose[1] + tb_ * dy[:, None, :]
    ta = jnp.where(side, winner(TEX, 0.0), wx)
    tb = jnp.where(side, zc + tb_ * slope, wy)
    ids = winner(IDS, 0.0).astype(jnp.int32)
    pattern = jnp.where(plane, jnp.where(down, scene.floor_pattern, 0), ids >> 18)
    scale = winner(SC, jnp.where(down, scene.floor_scale, 1.0))
    factor = _pattern_factor(pattern, scale, ta, tb) * lit
    fog = jnp.where(hit, jnp.exp(-tb_ * dist_factor / cfg.fog_distance), 0.0)
    # Channels packed into one uint32 per pixel, then viewed as bytes: a channel-minor stack would make
    # XLA evaluate the whole pixel pipeline once per channel.
    packed = jnp.zeros(shape, jnp.uint32)
    for i, f in enumerate((CR, CG, CB)):
        base = winner(f, jnp.where(down, fcol[i], ccol[i]))
        val = base * factor * fog + cfg.fog_color[i] * (1.0 - fog)
        packed = packed | (jnp.round(jnp.clip(val, 0.0, 1.0) * 255.0).astype(jnp.uint32) << (8 * i))
    # Materialise the 24-bit value once (exact in float32): the byte view below is per output byte.
    packed = _materialize(packed.astype(jnp.float32)).astype(jnp.uint32)
    rgb = _u32_to_rgb(packed)
    seg = jnp.where(hit, jnp.where(plane, 0, (ids >> 10) & 255), -1)
    index = jnp.where(hit, jnp.where(plane, jnp.where(down, FLOOR, CEILING), ids & 1023), NOTHING)
    out = {"rgb": rgb, "seg": seg, "depth": depth, "index": index}
    return _blank_if_bad(robot_pose, out, cfg, params)


_render_fast_jit = jax.jit(_render_fast, static_argnums=3)


def render_full(
    scene: Scene,
    prisms_dynamic: Prisms | None,
    cam_pose,
    cfg: CameraConfig,
    params: CameraParams | None = None,
) -> dict:
    """Fast column renderer; dict with rgb, seg, depth and index (see the module docstring)."""
    scene, p, pose, cfg, params = _prepare(scene, prisms_dynamic, cam_pose, cfg, params)
    return _render_fast_jit(scene, p, pose, cfg, params)


def render(
    scene: Scene,
    prisms_dynamic: Prisms | None,
    cam_pose,
    cfg: CameraConfig,
    params: CameraParams | None = None,
):
    """Render N views of one world from the robot pose (fast column ray casting).

    Args:
      scene: `Scene` (unbatched; vmap this function over worlds).
      prisms_dynamic: `Prisms` [G_dyn] posed this step (humans; never the robot itself), or None. They are
        appended after the static prisms (their indices start at scene.prisms.num).
      cam_pose: float [3] robot (x, y, yaw), metres / radians; must be finite (a ValueError when concrete;
        under jit a non-finite pose renders a blank frame: rgb 0, seg -1, depth max_depth).
      cfg: `CameraConfig` (static).
      params: None (the static rig of `cfg`, camera at the robot's (x, y)), or `CameraParams` of this world
        (arrays, may be traced): its height, hfov and robot-frame offset replace cfg.height / cfg.hfov
        (see the module docstring).
    Returns:
      (rgb uint8 [N, H, W, 3], seg int32 [N, H, W], depth float32 [N, H, W]).
    """
    out = render_full(scene, prisms_dynamic, cam_pose, cfg, params)
    return out["rgb"], out["seg"], out["depth"]


# ----------------------------------------------------------------------------------------------------
# Reference: one 3-D ray per pixel against every prism


def _reference_rays(cfg: CameraConfig, params, dt):
    """[H, W, 3] unit camera-frame pixel rays: constants from cfg, or computed from params.hfov."""
    if params is None:
        return jnp.asarray(pixel_rays(cfg, np.float64), dt)
    u, v, _ = _tangents(cfg)
    t = jnp.tan(params.hfov / 2)
    one = jnp.ones((len(v), len(u)), dt)
    d = jnp.stack([one, one * (jnp.asarray(u, dt) * t)[None, :], one * (jnp.asarray(v, dt) * t)[:, None]], -1)
    return d / jnp.linalg.norm(d, axis=-1, keepdims=True)


def _render_reference(scene: Scene, p: Prisms, pose, cfg: CameraConfig, params=None):
    dt = pose.dtype  # float32, or float64 for precision checks
    robot_pose = pose
    if params is not None:
        pose = _camera_origin(pose, params)  # from here on pose[:2] is the camera centre
    cam = _reference_rays(cfg, params, dt)  # [H, W, 3] (forward, left, up)
    yaw = pose[2] + jnp.asarray(np.arange(cfg.num_views) * (2.0 * np.pi / cfg.num_views), dt)  # [V]
    cy, sy = jnp.cos(yaw)[:, None, None], jnp.sin(yaw)[:, None, None]
    d = jnp.stack(
        [
            cy * cam[..., 0] - sy * cam[..., 1],
            sy * cam[..., 0] + cy * cam[..., 1],
            jnp.broadcast_to(cam[..., 2], (cfg.num_views, *cam.shape[:2])),
        ],
        -1,
    )  # [V, H, W, 3]
    origin = jnp.stack([pose[0], pose[1], jnp.asarray(cfg.height if params is None else params.height, dt)])

    # Rays in every prism's local frame: [V, H, W, G].
    gc, gs = jnp.cos(p.yaw), jnp.sin(p.yaw)
    zmid, hz = (p.z0 + p.z1) / 2, (p.z1 - p.z0) / 2
    rel = jnp.stack([origin[0] - p.center[:, 0], origin[1] - p.center[:, 1], origin[2] - zmid], -1)  # [G, 3]
    o = jnp.stack([gc * rel[:, 0] + gs * rel[:, 1], -gs * rel[:, 0] + gc * rel[:, 1], rel[:, 2]], -1)
    dd = d[..., None, :]
    dl = jnp.stack(
        [
            gc * dd[..., 0] + gs * dd[..., 1],
            -gs * dd[..., 0] + gc * dd[..., 1],
            jnp.broadcast_to(dd[..., 2], (*d.shape[:-1], p.num)),
        ],
        -1,
    )  # [V, H, W, G, 3]
    size = jnp.stack([p.half[:, 0], p.half[:, 1], hz], -1)  # [G, 3]

    safe = jnp.where(jnp.abs(dl) < 1e-12, jnp.where(dl < 0, -1e-12, 1e-12), dl)
    ta, tb = (-size - o) / safe, (size - o) / safe
    near3, far3 = jnp.minimum(ta, tb), jnp.maximum(ta, tb)  # [V, H, W, G, 3]
    box_near = jnp.max(near3, -1)
    box_far = jnp.min(far3, -1)

    a = dl[..., 0] ** 2 + dl[..., 1] ** 2
    b = o[:, 0] * dl[..., 0] + o[:, 1] * dl[..., 1]
    c = o[:, 0] ** 2 + o[:, 1] ** 2 - p.half[:, 0] ** 2
    disc = b * b - a * c
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    a_safe = jnp.maximum(a, 1e-12)
    side_near, side_far = (-b - sq) / a_safe, (-b + sq) / a_safe
    side_far = jnp.where(disc >= 0, side_far, -jnp.inf)
    cyl_near = jnp.maximum(side_near, near3[..., 2])
    cyl_far = jnp.minimum(side_far, far3[..., 2])

    is_box = p.kind == BOX
    t_near = jnp.where(is_box, box_near, cyl_near)
    t_far = jnp.where(is_box, box_far, cyl_far)
    hit = p.active & (t_near <= t_far) & (t_far > 0)
    t_hit = jnp.where(hit, jnp.maximum(t_near, 0.0), jnp.inf)
    g_best = jnp.argmin(t_hit, axis=-1)  # [V, H, W]
    t_best = jnp.take_along_axis(t_hit, g_best[..., None], -1)[..., 0]

    dz = d[..., 2]
    with np.errstate(divide="ignore"):
        t_floor = jnp.where(dz < 0, -origin[2] / jnp.where(dz < 0, dz, -1.0), jnp.inf)
        t_ceil = jnp.where(dz > 0, (scene.ceiling_height - origin[2]) / jnp.where(dz > 0, dz, 1.0), jnp.inf)
    t_plane = jnp.minimum(t_floor, t_ceil)
    on_prism = t_best <= t_plane
    t_all = jnp.where(on_prism, t_best, t_plane)
    hit_any = jnp.isfinite(t_all)
    index = jnp.where(on_prism & jnp.isfinite(t_best), g_best, jnp.where(t_floor < t_ceil, FLOOR, CEILING))
    index = jnp.where(hit_any, index, NOTHING).astype(jnp.int32)

    # Face and texture of the hit.
    g = jnp.maximum(index, 0)
    pick = lambda arr: jnp.take_along_axis(arr, g[..., None], -1)[..., 0]
    pick3 = lambda arr: jnp.take_along_axis(arr, g[..., None, None], -2)[..., 0, :]
    nearv = pick3(near3)  # [V, H, W, 3]
    tsel = jnp.where(hit_any, t_all, 0.0)
    pw = origin + tsel[..., None] * d  # world hit point
    gyaw, gcen = p.yaw[g], p.center[g]
    cgy, sgy = jnp.cos(gyaw), jnp.sin(gyaw)
    qx, qy = pw[..., 0] - gcen[..., 0], pw[..., 1] - gcen[..., 1]
    lx, ly = cgy * qx + sgy * qy, -sgy * qx + cgy * qy
    g_box = p.kind[g] == BOX
    via = jnp.argmax(nearv, -1)  # slab that gave the entry
    cyl_cap = nearv[..., 2] >= pick(side_near)
    vertical = jnp.where(g_box, via == 2, cyl_cap) | (index < 0)
    rad = jnp.maximum(p.half[g, 0], 1e-6)
    nwx = jnp.where(
        g_box,
        jnp.where(via == 0, cgy * -jnp.sign(pick(dl[..., 0])), -sgy * -jnp.sign(pick(dl[..., 1]))),
        qx / rad,
    )
    nwy = jnp.where(
        g_box,
        jnp.where(via == 0, sgy * -jnp.sign(pick(dl[..., 0])), cgy * -jnp.sign(pick(dl[..., 1]))),
        qy / rad,
    )
    light = _light(cfg)
    ndl = jnp.where(vertical, jnp.where(dz < 0, light[2], -light[2]), nwx * light[0] + nwy * light[1])
    tex_side = jnp.where(g_box, jnp.where(via == 0, ly, lx), jnp.where(jnp.abs(lx) >= jnp.abs(ly), ly, lx))
    tex_a = jnp.where(vertical, pw[..., 0], tex_side)
    tex_b = jnp.where(vertical, pw[..., 1], pw[..., 2])

    is_floor, is_ceil = index == FLOOR, index == CEILING
    color = jnp.where(
        is_floor[..., None], scene.floor_color, jnp.where(is_ceil[..., None], scene.ceiling_color, p.color[g])
    )
    color = jnp.where((index == NOTHING)[..., None], jnp.asarray(cfg.fog_color, jnp.float32), color)
    pattern = jnp.where(is_floor, scene.floor_pattern, jnp.where(index >= 0, p.pattern[g], 0))
    scale = jnp.where(is_floor, scene.floor_scale, jnp.where(index >= 0, p.scale[g], 1.0))
    depth = jnp.where(hit_any, t_all, cfg.max_depth)
    rgb = _shade(cfg, color, pattern, scale, ndl, tex_a, tex_b, jnp.where(hit_any, t_all, jnp.inf))
    seg = jnp.where(index >= 0, p.body[g], jnp.where(hit_any, 0, -1)).astype(jnp.int32)
    out = {"rgb": rgb, "seg": seg, "depth": depth.astype(dt), "index": index}
    return _blank_if_bad(robot_pose, out, cfg, params)


_render_reference_jit = jax.jit(_render_reference, static_argnums=3)


def render_reference_full(
    scene: Scene,
    prisms_dynamic: Prisms | None,
    cam_pose,
    cfg: CameraConfig,
    dtype=jnp.float32,
    *,
    params: CameraParams | None = None,
) -> dict:
    """Brute-force reference; same outputs as `render_full`. `dtype=jnp.float64` (inside
    ``jax.enable_x64(True)``) casts every input (params too) to float64 for precision checks (depth then
    float64). `params` as for `render`."""
    scene, p, pose, cfg, params = _prepare(scene, prisms_dynamic, cam_pose, cfg, params, dtype)
    # The fast-path knobs do not affect the reference: normalise them so its compilations are shared.
    cfg = dataclasses.replace(cfg, k_nearest=8, cull_budget=None)
    return _render_reference_jit(scene, p, pose, cfg, params)


def render_reference(
    scene: Scene,
    prisms_dynamic: Prisms | None,
    cam_pose,
    cfg: CameraConfig,
    params: CameraParams | None = None,
):
    """Brute-force reference renderer: every pixel's 3-D ray against every prism (exact slab test for
    boxes, quadratic + caps for cylinders), the floor and the ceiling. Same arguments and outputs as
    `render`; memory grows as N * H * W * G, so keep it to tests and small batches."""
    out = render_reference_full(scene, prisms_dynamic, cam_pose, cfg, params=params)
    return out["rgb"], out["seg"], out["depth"]
