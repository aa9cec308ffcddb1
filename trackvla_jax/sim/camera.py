"""Camera rigs of MJX-EVT: pixel conventions, static and per-world rig parameters, render input checks.

The renderers are `sim.render_columns` (`render`, `render_full`: fast column ray casting) and
`sim.render_pixels` (`render_reference`, `render_reference_full`: one 3-D ray per pixel).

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

Outputs of every renderer (per world):
  rgb    uint8   [N, H, W, 3]  Lambertian shading (fixed light, face normals), procedural patterns, fog.
  seg    int32   [N, H, W]     the hit prism's `body` (0 = static world, 1 = target, 2.. = others); floor
                               and ceiling are 0 (static world); -1 where a ray hits nothing (only possible
                               without a ceiling).
  depth  float32 [N, H, W]     Euclidean distance from the camera centre to the hit along the ray, metres;
                               `max_depth` where nothing is hit.
`render_full` / `render_reference_full` also return ``index`` int32 [N, H, W]: the hit prism's index into
the concatenation (static prisms, then dynamic ones), `FLOOR`, `CEILING` or `NOTHING`.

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
Both renderers check their inputs with `prepare_render_inputs` and blank a frame with `blank_if_bad`.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from trackvla_jax._checks import check_positive_int, is_concrete
from trackvla_jax.sim.prisms import check_prisms, concat_prisms
from trackvla_jax.sim.scene import Scene

__all__ = [
    "CEILING",
    "FLOOR",
    "NOTHING",
    "CameraConfig",
    "CameraJitter",
    "CameraParams",
    "blank_if_bad",
    "camera_origin",
    "check_camera_params",
    "pixel_rays",
    "pixel_tangents",
    "prepare_render_inputs",
    "sample_camera_params",
    "view_yaws",
]

FLOOR, CEILING, NOTHING = -1, -2, -3  # `index` values that are not prisms


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """Static camera rig parameters (hashable: a static jit argument).

    num_views: N >= 1 cameras at yaw offsets v * 2pi / N. image_size: square images, >= 16 px.
    hfov: horizontal (= vertical) field of view, radians in (0, pi). height: camera height, metres, > 0.
    k_nearest: prisms kept per column by the fast path (see `sim.render_columns` for what happens when
    more overlap; at most 127). cull_budget: None (default) tests every prism in every view; an int enables
    per-view frustum culling keeping at most that many prisms per view (faster; see `sim.render_columns`
    for its failure mode). max_depth: depth reported where nothing is hit.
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


def pixel_tangents(cfg: CameraConfig):
    """(u [W], v [H], T): float64 column and row tangents (+1 at the left / top edge), T = tan(hfov / 2)."""
    n = cfg.image_size
    t = math.tan(cfg.hfov / 2.0)
    u = 1.0 - (np.arange(n, dtype=np.float64) + 0.5) * 2.0 / n  # [W], +1 left edge
    v = 1.0 - (np.arange(n, dtype=np.float64) + 0.5) * 2.0 / n  # [H], +1 top edge
    return u, v, t


def pixel_rays(cfg: CameraConfig, dtype=np.float32) -> np.ndarray:
    """[H, W, 3] (float32 by default): unit camera-frame ray of every pixel, axes (forward, left, up)."""
    u, v, t = pixel_tangents(cfg)
    d = np.stack(np.broadcast_arrays(np.ones((len(v), len(u))), (u * t)[None, :], (v * t)[:, None]), -1)
    return (d / np.linalg.norm(d, axis=-1, keepdims=True)).astype(dtype)


def camera_origin(pose, params):
    """(x, y, yaw) of the camera centre: the robot's (x, y) + R(yaw) @ params.offset, same yaw."""
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    ox, oy = params.offset[0], params.offset[1]
    return jnp.stack([pose[0] + c * ox - s * oy, pose[1] + s * ox + c * oy, pose[2]])


# ----------------------------------------------------------------------------------------------------
# Render inputs and the blank frame (shared by the renderers)


def prepare_render_inputs(scene, prisms_dynamic, cam_pose, cfg, params=None, dtype=jnp.float32):
    """Checked renderer inputs: (scene, static + dynamic prisms, pose, cfg, params), cast to `dtype`.

    Raises ValueError naming the argument; with params, the static rig fields of `cfg` are normalised.
    """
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


def _bad_params(params):
    """bool []: traced params outside their domain (non-finite, hfov not in (0, pi), height <= 0)."""
    finite = jnp.isfinite(params.height) & jnp.isfinite(params.hfov) & jnp.all(jnp.isfinite(params.offset))
    return ~(finite & (params.hfov > 0) & (params.hfov < jnp.pi) & (params.height > 0))


def blank_if_bad(pose, out, cfg, params=None):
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
