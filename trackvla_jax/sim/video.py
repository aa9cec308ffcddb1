"""Episode videos: camera views beside a top-down map with the Polar-CoT sector (as in the paper's figure).

`record_episode` plays one episode (one jitted `sim.rollout.rollout`) and keeps what a viewer needs;
`write_video` draws each step with matplotlib: left, the N camera views (front first) with the target's
mask outlined; right, the apartment's occupancy map, the humans (target red), the robot's path and
heading, and the Polar-CoT sector around the robot: the predicted token's (angle, distance) bin when a
policy provides one, else the ground-truth label; ``<invalid>`` is written on the map instead. mp4 when
imageio-ffmpeg is installed, else an animated GIF.
"""

from __future__ import annotations

import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from trackvla_jax.polar_cot import sector_bounds
from trackvla_jax.sim.env import Env
from trackvla_jax.sim.policies import Policy
from trackvla_jax.sim.rollout import rollout

__all__ = ["record_episode", "write_video"]


def record_episode(
    env: Env, policy: Policy, key, steps: int | None = None, token_fn=None, state=None
) -> dict:
    """Play one episode from ``env.reset(key)``; returns numpy arrays over time (T = steps run).

    Entry t is the state step t acted in (its observation, poses, label) with the token the policy
    predicted from that observation; ``done[t]``: the episode ended with step t. ``token_fn(carry) -> int32
    []`` extracts the predicted reasoning token from the carry after acting (for drawing); without it the
    ground-truth label is drawn. ``state``: a reset `State` of one world to start from instead (e.g. an
    episode of an evaluation bank, whose reset is compiled already); ``key`` then draws the policy's keys.
    """
    steps = steps or env.cfg.eval_protocol.max_steps
    k_reset, k_run = jax.random.split(key)
    if state is None:
        state = jax.jit(env.reset)(k_reset)
    elif jnp.ndim(state.done) != 0:
        raise ValueError(f"state: expected the State of one world, got done of shape {jnp.shape(state.done)}")

    def record(tr):
        s = tr.state
        tok = token_fn(tr.next_carry) if token_fn is not None else s.info["label"]
        return {
            "obs": s.obs, "seg": s.info["seg"], "robot": s.info["robot_pose"], "humans": s.sim.humans.xy,
            "token": tok, "label": s.info["label"], "dist": s.info["target_rel"][1],
            "following": s.metrics.following, "done": tr.next_state.done,
        }  # fmt: skip

    run = lambda s: rollout(env, policy, s, policy.init(s), k_run, steps, record)[2]
    traj = jax.jit(run)(state)
    traj = jax.tree.map(np.asarray, traj)
    done = traj["done"]
    t_end = int(np.argmax(done)) + 1 if done.any() else steps
    traj = {k: v[:t_end] for k, v in traj.items()}
    sc = state.sim.scene
    traj["occ"] = np.asarray(sc.occ)
    traj["origin"] = np.asarray(sc.origin)
    traj["resolution"] = float(sc.resolution)
    traj["active"] = np.asarray(state.sim.humans.active)
    traj["instruction"] = np.asarray(state.instruction)
    traj["start_robot"] = np.asarray(state.info["robot_pose"])
    return traj


def _frames(env: Env, traj: dict, every: int = 1):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Wedge

    from trackvla_jax.sim.instructions import instruction_text

    cfg = env.cfg
    n = cfg.num_views
    occ, o, res = traj["occ"], traj["origin"], traj["resolution"]
    extent = [o[0], o[0] + occ.shape[1] * res, o[1], o[1] + occ.shape[0] * res]
    lo, hi, dlo, dhi, valid = (np.asarray(x) for x in sector_bounds(cfg.polar, jnp.asarray(traj["token"])))
    cols = min(n, 2)
    rows = math.ceil(n / cols)
    fig = plt.figure(figsize=(2.6 * cols + 4.6, 4.8), dpi=80)
    grid = fig.add_gridspec(rows, cols + 2, left=0.02, right=0.98, top=0.88, bottom=0.05, wspace=0.15)
    names = ["front", "left", "back", "right"] if n == 4 else [f"view {v}" for v in range(n)]
    title = instruction_text(traj["instruction"])
    for t in range(0, len(traj["done"]), every):
        fig.clf()
        grid = fig.add_gridspec(rows, cols + 2, left=0.02, right=0.98, top=0.88, bottom=0.05, wspace=0.15)
        for v in range(n):
            ax = fig.add_subplot(grid[v // cols, v % cols])
            ax.imshow(traj["obs"][t, v])
            if (traj["seg"][t, v] == 1).any():
                ax.contour(traj["seg"][t, v] == 1, levels=[0.5], colors="red", linewidths=0.8)
            ax.set_title(names[v], fontsize=8)
            ax.axis("off")
        ax = fig.add_subplot(grid[:, cols:])
        ax.imshow(occ, origin="lower", extent=extent, cmap="Greys", alpha=0.45, vmin=0, vmax=1.6)
        rp = traj["robot"]
        ax.plot(rp[: t + 1, 0], rp[: t + 1, 1], "-", color="tab:blue", lw=1.2)
        hx = traj["humans"][t]
        for k in range(hx.shape[0]):
            if traj["active"][k]:
                ax.plot(
                    hx[k, 0], hx[k, 1], "o", color="red" if k == 0 else "0.35", ms=4, mec="white", mew=0.5
                )
        x, y, yaw = rp[t]
        # the annular field of Polar-CoT sectors, and the predicted one
        pc = cfg.polar
        ax.add_patch(
            Wedge((x, y), pc.max_dist, 0, 360, width=pc.max_dist - pc.min_dist, color="orange", alpha=0.06)
        )
        if valid[t]:
            a0, a1 = math.degrees(yaw + lo[t]), math.degrees(yaw + hi[t])
            ax.add_patch(
                Wedge(
                    (x, y),
                    dhi[t],
                    a0,
                    a1,
                    width=dhi[t] - dlo[t],
                    facecolor="orange",
                    alpha=0.9,
                    edgecolor="black",
                    lw=0.6,
                )
            )
            mid = yaw + (lo[t] + hi[t]) / 2
            ax.plot(
                [x, x + dlo[t] * math.cos(mid)],
                [y, y + dlo[t] * math.sin(mid)],
                ":",
                color="darkorange",
                lw=0.8,
            )
        else:
            ax.text(x, y + 0.5, "<invalid>", fontsize=8, color="darkorange", ha="center")
        ax.arrow(x, y, 0.5 * math.cos(yaw), 0.5 * math.sin(yaw), width=0.06, color="tab:blue")
        ax.set_xlim(x - 5, x + 5)
        ax.set_ylim(y - 5, y + 5)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=6)
        state = "start" if t == 0 else "following" if traj["following"][t] else "not following"
        ax.set_title(f"t={t}  d={traj['dist'][t]:.2f} m  {state}", fontsize=8)
        fig.suptitle(title, fontsize=9)
        fig.canvas.draw()
        frame = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
        yield frame
    plt.close(fig)


def write_video(env: Env, traj: dict, path: str | Path, fps: int = 10, every: int = 1) -> Path:
    """Write the recorded episode to ``path`` (.mp4 if imageio-ffmpeg is available, else .gif); returns it."""
    import imageio.v2 as imageio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    frames = _frames(env, traj, every)
    if path.suffix == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            path = path.with_suffix(".gif")
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    if path.suffix == ".mp4":
        with imageio.get_writer(tmp, fps=fps, macro_block_size=1) as w:
            for f in frames:
                w.append_data(f)
    else:
        imageio.mimsave(tmp, list(frames), duration=1.0 / fps, loop=0)
    tmp.replace(path)
    return path
