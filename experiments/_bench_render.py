"""Throughput of the MJX-EVT cameras: fast column path vs per-pixel reference vs per-pixel `mjx.ray`.

`bench_render(worlds, views, image_size, ...)` times one jitted, vmapped call that renders every world's
N views from one robot pose, on whatever device JAX uses, and returns plain dicts. Rates are given both
as observations/s (one observation = all N views of one world) and as images/s (single views).

    python experiments/_bench_render.py          # small CPU sweep, prints a table
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from trackvla_jax.sim import apartment, camera, mjcf, prisms, render_columns, render_pixels, scene


def _worlds(num_worlds: int, humans: int, scfg: scene.SceneConfig, seed: int = 0):
    """Batched scenes, human prisms [B, 7 * humans] and robot poses [B, 3] on spawnable cells."""
    keys = jax.random.split(jax.random.key(seed), num_worlds)
    scenes = jax.vmap(lambda k: apartment.generate_scene(k, scfg))(keys)
    rng = np.random.default_rng(seed)
    poses, hums = [], []
    for b in range(num_worlds):
        free = np.argwhere(np.asarray(scenes.spawn[b]))
        cells = free[rng.choice(len(free), humans + 1, replace=False)]
        xy = (cells[:, ::-1] + 0.5) * scfg.resolution + np.asarray(scenes.origin[b])
        poses.append([xy[0, 0], xy[0, 1], rng.uniform(-np.pi, np.pi)])
        parts = [
            prisms.stand_in_human(xy[1 + h], rng.uniform(-np.pi, np.pi), body=1 + h, hat=h % 2 == 0)
            for h in range(humans)
        ]
        hums.append(prisms.concat_prisms(*parts) if parts else prisms.empty_prisms(1))
    hums = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *hums)
    return scenes, hums, jnp.asarray(poses, jnp.float32)


def _time(fn, args, reps: int):
    """(compile + first run seconds, median seconds, best seconds) of `reps` timed calls."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0
    runs = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        runs.append(time.perf_counter() - t0)
    return compile_s, statistics.median(runs), min(runs)


def bench_render(
    worlds: int,
    views: int,
    image_size: int,
    *,
    humans: int = 4,
    k_nearest: int = 8,
    cull_budget: int | None = None,
    reps: int = 5,
    reference: bool = True,
    reference_chunk: int = 4,
    mjx_ray: bool = False,
    mjx_worlds: int = 1,
    scene_cfg: scene.SceneConfig | None = None,
) -> dict:
    """Time the renderers on `worlds` procedural worlds with `humans` stand-in humans each.

    Returns {"config": ..., "fast": {...}, "reference": {...} | None, "mjx_ray": {...} | None}; each timing
    dict has compile_s, step_s (median of `reps`), best_step_s, obs_per_s, images_per_s (from the median)
    and best_images_per_s. The reference runs in chunks of
    `reference_chunk` worlds (lax.map) to bound memory; `mjx.ray` runs per pixel on `mjx_worlds` poses in
    the first world's MJCF (one model: MJX cannot batch different geometry), cylinders excluded because
    `mjx.ray` does not intersect them.
    """
    scfg = scene_cfg or scene.SceneConfig()
    ccfg = camera.CameraConfig(
        num_views=views, image_size=image_size, k_nearest=k_nearest, cull_budget=cull_budget
    )
    scenes, hums, poses = _worlds(worlds, humans, scfg)
    num_prisms = int(np.asarray(scenes.prisms.active).sum(1).mean() + np.asarray(hums.active).sum(1).mean())
    out = {
        "config": dict(
            worlds=worlds,
            views=views,
            image_size=image_size,
            humans=humans,
            k_nearest=k_nearest,
            prism_slots=scfg.num_prisms + hums.kind.shape[1],
            active_prisms_mean=num_prisms,
            device=str(jax.devices()[0].device_kind),
            backend=jax.default_backend(),
        ),
        "fast": None,
        "reference": None,
        "mjx_ray": None,
    }

    def rates(compile_s, step_s, best_s, n_obs):
        return dict(
            compile_s=compile_s,
            step_s=step_s,
            best_step_s=best_s,
            obs_per_s=n_obs / step_s,
            images_per_s=n_obs * views / step_s,
            best_images_per_s=n_obs * views / best_s,
        )

    fast = jax.jit(jax.vmap(lambda s, h, p: render_columns.render(s, h, p, ccfg)))
    out["fast"] = rates(*_time(fast, (scenes, hums, poses), reps), worlds)

    if reference:
        chunk = max(1, min(reference_chunk, worlds))
        nb = worlds // chunk
        sub = jax.tree_util.tree_map(
            lambda x: x[: nb * chunk].reshape(nb, chunk, *x.shape[1:]), (scenes, hums, poses)
        )
        one = jax.vmap(lambda s, h, p: render_pixels.render_reference(s, h, p, ccfg))
        ref = jax.jit(lambda s, h, p: jax.lax.map(lambda a: one(*a), (s, h, p)))
        out["reference"] = rates(*_time(ref, sub, max(1, reps // 2)), nb * chunk)

    if mjx_ray:
        out["mjx_ray"] = _bench_mjx(scenes, poses, ccfg, mjx_worlds, max(1, reps // 2))
    return out


def _bench_mjx(scenes, poses, ccfg: camera.CameraConfig, n: int, reps: int) -> dict:
    import mujoco
    from mujoco import mjx

    one = jax.tree_util.tree_map(lambda x: np.asarray(x[0]), scenes)
    one = one.replace(prisms=one.prisms.replace(active=one.prisms.active & (one.prisms.kind == prisms.BOX)))
    xml, _ = mjcf.scene_mjcf(one)
    m = mujoco.MjModel.from_xml_string(xml)
    mx = mjx.put_model(m)
    md = mujoco.MjData(m)
    mujoco.mj_forward(m, md)  # static geoms: poses from the C library (MJX scans need >= 1 DoF)
    dx = mjx.put_data(m, md)
    rays = jnp.asarray(camera.pixel_rays(ccfg)).reshape(-1, 3)
    yaws = jnp.asarray(camera.view_yaws(ccfg))

    def obs(pose):
        c, s = jnp.cos(pose[2] + yaws)[:, None], jnp.sin(pose[2] + yaws)[:, None]
        d = jnp.stack(
            [
                c * rays[:, 0] - s * rays[:, 1],
                s * rays[:, 0] + c * rays[:, 1],
                jnp.broadcast_to(rays[:, 2], c.shape[:1] + rays.shape[:1]),
            ],
            -1,
        ).reshape(-1, 3)
        pnt = jnp.stack([pose[0], pose[1], jnp.float32(ccfg.height)])
        return jax.vmap(lambda v: mjx.ray(mx, dx, pnt, v))(d)

    fn = jax.jit(jax.vmap(obs))
    p = jnp.broadcast_to(poses[0], (n, 3))
    compile_s, step_s, best_s = _time(fn, (p,), reps)
    return dict(
        compile_s=compile_s,
        step_s=step_s,
        best_step_s=best_s,
        obs_per_s=n / step_s,
        images_per_s=n * ccfg.num_views / step_s,
        best_images_per_s=n * ccfg.num_views / best_s,
        geoms=int(m.ngeom),
        worlds=n,
    )


def _row(name, cfg, r):
    if r is None:
        return None
    worlds = r.get("worlds", cfg["worlds"])
    return (
        f"| {name} | {worlds} | {cfg['views']} | {cfg['image_size']} | {cfg['prism_slots']} "
        f"({cfg['active_prisms_mean']}) | {r['obs_per_s']:,.0f} | {r['images_per_s']:,.0f} | "
        f"{r['best_images_per_s']:,.0f} | {r['step_s'] * 1e3:.1f} | {r['compile_s']:.1f} |"
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", type=int, nargs="+", default=[16, 64])
    ap.add_argument("--views", type=int, nargs="+", default=[4])
    ap.add_argument("--size", type=int, nargs="+", default=[64])
    ap.add_argument("--humans", type=int, default=4)
    ap.add_argument("--cull", type=int, nargs="*", default=[40], help="extra fast-path runs with cull_budget")
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--no-reference", action="store_true")
    ap.add_argument("--mjx", action="store_true", help="also time per-pixel mjx.ray (slow)")
    args = ap.parse_args(argv)
    print(
        f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}), "
        f"{jax.device_count()} device(s), {os.cpu_count()} CPU cores, jax {jax.__version__}"
    )
    print(
        "| renderer | worlds | views | px | prism slots (active) | obs/s | images/s | best images/s "
        "| step ms | compile s |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for size in args.size:
        for views in args.views:
            for i, worlds in enumerate(args.worlds):
                for cull in [None, *args.cull]:
                    r = bench_render(
                        worlds,
                        views,
                        size,
                        humans=args.humans,
                        cull_budget=cull,
                        reps=args.reps,
                        reference=not args.no_reference and i == 0 and cull is None,
                        mjx_ray=args.mjx and i == 0 and cull is None,
                    )
                    fast = "fast" if cull is None else f"fast, cull_budget={cull}"
                    labels = (("fast", fast), ("reference", "reference"), ("mjx_ray", "mjx.ray (boxes only)"))
                    for name, label in labels:
                        line = _row(label, r["config"], r[name])
                        if line:
                            print(line, flush=True)


if __name__ == "__main__":
    main()
