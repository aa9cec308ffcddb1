"""How much of a trained policy's gap to the expert is its Polar-CoT perception, on a development bank.

    python experiments/perception_gap.py --workdir checkpoints/scratch64 --episodes 32 --out results

Rows on one bank of episodes drawn from ``common.DEV_KEY`` (not ``common.EVAL_KEY``, so what this says may
steer the recipe without touching the evaluation episodes), each a policy acting on:
- its own Polar-CoT token (the reference of every paired difference);
- the true token (`agent.sim_policy(reasoning=agent.true_token)`), and the true token with Gaussian errors
  of known size on its angle and distance (drawn afresh each step, re-encoded): what an error costs;
- its own token only where the target is in view (true elsewhere), then only where it is unseen;
- its own token with one part of its error taken away (`own_token_corrected`): its distance, its bearing
  or its whole sector replaced by the label's where both name a sector, or the label where only one of
  the two says ``<invalid>``, or only where it says ``<invalid>`` of a target in view;
- its own token, told another person's description (human 1's: distinct from the target on STT, a
  look-alike on DT): how much of its tracking rests on the description rather than on whom it starts
  behind;
- for a model with TIM, its TIM kept empty (every confidence handed to the next TIM step set to 0, so the
  memory stays masked) or fed the true tokens (label, confidence 1 / 0 for ``<invalid>``, as
  `tim.teacher_forced` in training) while it acts on its own: what the memory does at run time.

``--token-errors`` also measures the policy's own tokens against the labels along its own trajectories:
how often it says ``<invalid>`` wrongly or misses it, and the angle / distance error quantiles when both
are valid.

Writes ``perception_gap_[<tag>_]<card>.json`` and logs each row as it ends.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import logging
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.path.insert(0, str(Path(__file__).resolve().parent))

import common

from trackvla_jax import agent, polar_cot
from trackvla_jax.configs import get_config
from trackvla_jax.demo import paired_difference
from trackvla_jax.sim import evaluate, metrics
from trackvla_jax.sim.env import EnvConfig, make_env
from trackvla_jax.sim.instructions import instruction_ids
from trackvla_jax.train.loop import load_policy_params
from trackvla_jax.train.record import human_pixels

log = logging.getLogger("perception_gap")
NOISE = ((6.0, 0.3), (12.0, 0.6), (24.0, 1.2))  # (angle sd in degrees, distance sd in m)


def noisy_true_token(cfg, angle_sd_deg: float, dist_sd_m: float):
    """`agent.sim_policy`'s ``reasoning``: the true token with N(0, sd) errors on its angle and distance,
    drawn from the step's key and re-encoded into a sector (privileged)."""

    def reasoning(state, key):
        angle, dist, valid = polar_cot.decode(cfg.polar, state.info["label"])
        ka, kd = jax.random.split(key)
        angle = angle + jnp.deg2rad(angle_sd_deg) * jax.random.normal(ka)
        dist = dist + dist_sd_m * jax.random.normal(kd)
        return polar_cot.encode(cfg.polar, angle, dist, valid)

    return reasoning


def own_token_where(cfg, label_valid: bool):
    """`agent.sim_policy`'s ``reasoning``: the model's own token at the steps whose label is a sector
    (``label_valid``) or ``<invalid>`` (not ``label_valid``), the true token at the others (privileged)."""

    def reasoning(state, key):
        del key
        label = state.info["label"]
        own_here = (label != cfg.polar.invalid_id) == label_valid
        return lambda own: jnp.where(own_here, own, label)

    return reasoning


CORRECTED = {  # part -> the row's name
    "distance": "own token, its distance true where both name a sector",
    "angle": "own token, its bearing true where both name a sector",
    "sector": "own token, its sector true where both name a sector",
    "validity": "own token, the label where one says <invalid> and the other not",
    "missed": "own token, the label where it says <invalid> and the label names a sector",
}


def own_token_corrected(cfg, part: str):
    """`agent.sim_policy`'s ``reasoning``: the model's own token with one part of its error taken away
    (privileged). ``part`` "distance", "angle" or both ("sector"): that part of the label's sector where
    both name one, the own token elsewhere, so what is left is the other part and the choice between a
    sector and ``<invalid>``; "validity": the label where only one of the two is ``<invalid>``, so what is
    left is the sector error where both name one; "missed": the label only where the own token is
    ``<invalid>`` and the label a sector (the target in view, called unseen)."""
    if part not in CORRECTED:
        raise ValueError(f"part: expected one of {sorted(CORRECTED)}, got {part!r}")

    def reasoning(state, key):
        del key
        label = state.info["label"]
        t_angle, t_dist, t_valid = polar_cot.decode(cfg.polar, label)

        def corrected(own):
            o_angle, o_dist, o_valid = polar_cot.decode(cfg.polar, own)
            if part == "validity":
                return jnp.where(o_valid != t_valid, label, own)
            if part == "missed":
                return jnp.where(t_valid & ~o_valid, label, own)
            angle = o_angle if part == "distance" else t_angle
            dist = o_dist if part == "angle" else t_dist
            both = o_valid & t_valid
            return jnp.where(both, polar_cot.encode(cfg.polar, angle, dist, True), own)

        return corrected

    return reasoning


def paired_to_policy(rows: dict) -> dict:
    """Each row's success minus the ``policy`` row's over the same episodes (mean and 95% interval), where
    both were played; rows as `main` writes them (``{name: {"success": [0/1 per episode], ...}}``)."""
    if "policy" not in rows:
        return {}
    own = rows["policy"]["success"]
    return {n: paired_difference(r["success"], own) for n, r in rows.items() if n != "policy"}


def told_of_another(policy, index: int = 1):
    """``policy`` given the description of human ``index`` of the episode (slot 0 is the target) in place
    of the target's, everything else as it is (privileged: the instruction is rebuilt from the scene)."""

    def act(carry, state, key):
        told = instruction_ids(state.sim.humans.appearance, index)
        return policy.act(carry, state.replace(instruction=told), key)

    return _privileged(policy, f"{policy.name} told human {index}'s description", act)


def _privileged(policy, name: str, act):
    """``policy`` acting through ``act`` under ``name``, marked privileged; its params are constants of
    ``act`` now, so it has no `bind`."""
    return dataclasses.replace(policy, name=name, act=act, privileged=True, params=None, bind=None)


def tim_fed(policy, polar, how: str):
    """``policy`` with what its next TIM step reads replaced after every step (privileged): ``how`` is
    "empty" (confidence 0: the memory never adopts a candidate) or "true" (the state's label as the token,
    confidence 1 for a sector and 0 for ``<invalid>``, as `tim.teacher_forced` gives it in training)."""
    if how not in ("empty", "true"):
        raise ValueError(f"how: expected 'empty' or 'true', got {how!r}")

    def act(carry, state, key):
        carry, command = policy.act(carry, state, key)
        label = state.info["label"]
        if how == "empty":
            return carry.replace(prev_confidence=jnp.zeros_like(carry.prev_confidence)), command
        conf = (label != polar.invalid_id).astype(carry.prev_confidence.dtype)
        return carry.replace(prev_token=label.astype(carry.prev_token.dtype), prev_confidence=conf), command

    name = {"empty": "TIM kept empty", "true": "TIM fed the true tokens, acting on its own"}[how]
    return _privileged(policy, name, act)


def token_errors(env, policy, bank, polar) -> dict:
    """The policy's own Polar-CoT tokens against the labels of the states they were predicted in, over the
    first episode of every world of ``bank`` (steps before the episode ends). Angle errors are wrapped to
    (-180, 180] degrees. ``by_view`` splits the labelled steps by whether the front camera alone shows the
    target (the label's pixel rule applied to view 0): with several views, the others are the steps only a
    side or rear camera shows it; with one view, every labelled step is a front one."""
    front_px = env.cfg.label_pixels

    def record(tr):  # next_carry.prev_token: the token predicted from tr.state's views
        s = tr.state
        pose, humans = s.info["robot_pose"], s.sim.humans
        d = humans.xy[1:] - pose[:2]  # the other people, robot frame
        seg = s.info["seg"]
        px = human_pixels(seg, humans.xy.shape[0], seg.shape[-1])[0].sum(0)[1:]  # all views, slots 1..
        return {
            "token": tr.next_carry.prev_token,
            "label": s.info["label"],
            "live": ~s.done,
            "dist": s.info["target_rel"][1],
            "front": s.info["target_pixels"][..., 0] >= front_px,
            "others_bearing": polar_cot.wrap_angle(jnp.arctan2(d[:, 1], d[:, 0]) - pose[2]),
            "others_seen": humans.active[1:] & (px >= front_px),
        }

    recs = common.first_episodes(env, policy, bank, record)
    live = recs["live"]
    pa, pd, pv = (np.asarray(x) for x in polar_cot.decode(polar, jnp.asarray(recs["token"])))
    la, ld, lv = (np.asarray(x) for x in polar_cot.decode(polar, jnp.asarray(recs["label"])))
    both = live & pv & lv
    ang_all = _angle_deg(pa - la)
    ang = ang_all[both]
    dist = (pd - ld)[both]
    q = lambda x: {f"p{k}": float(np.percentile(np.abs(x), k)) for k in (50, 75, 90, 99)} if x.size else {}
    n_valid, n_invalid = int((live & lv).sum()), int((live & ~lv).sum())
    far = live & ~lv & (recs["dist"] > polar.max_dist)  # invalid because too far, not unseen
    near = live & ~lv & ~far
    return {
        "steps": int(live.sum()),
        "label_valid_steps": n_valid,
        "label_invalid_steps": n_invalid,
        "said_invalid_when_valid": float((live & lv & ~pv).sum() / max(n_valid, 1)),
        "said_valid_when_invalid": float((live & ~lv & pv).sum() / max(n_invalid, 1)),
        "label_invalid_beyond_max_dist": int(far.sum()),
        "said_valid_when_invalid_beyond_max_dist": float((far & pv).sum() / max(far.sum(), 1)),
        "said_valid_when_unseen_within_max_dist": float((near & pv).sum() / max(near.sum(), 1)),
        "exact_sector": float((recs["token"] == recs["label"])[live & lv].mean()) if n_valid else None,
        "abs_angle_error_deg": q(ang),
        "abs_distance_error_m": q(dist),
        "signed_distance_error_m_mean": float(dist.mean()) if dist.size else None,
        "angle_over_12deg": float((np.abs(ang) > 12).mean()) if ang.size else None,
        "angle_over_24deg": float((np.abs(ang) > 24).mean()) if ang.size else None,
        "distance_over_0.6m": float((np.abs(dist) > 0.6).mean()) if dist.size else None,
        "distance_over_1.2m": float((np.abs(dist) > 1.2).mean()) if dist.size else None,
        "by_true_distance": _by_distance(recs["dist"], live & lv, pv, pd - ld),
        "by_view": _by_view(recs["front"], live & lv, pv, recs["token"] == recs["label"], ang_all),
        "angle_over_24deg_at_another_person": _at_another_person(
            pa, la, recs["others_bearing"], recs["others_seen"], both & (np.abs(ang_all) > 24)
        ),
    }


def _angle_deg(radians):
    """Angle differences in radians -> degrees wrapped to (-180, 180]."""
    return np.rad2deg(np.angle(np.exp(1j * radians)))


def _at_another_person(
    own_angle, label_angle, others_angle, others_seen, wrong, within_deg: float = 12.0
) -> dict:
    """Over the ``wrong`` steps (a bearing missed by more than 24 degrees): how many; the share where the
    own bearing lies within ``within_deg`` of another person the cameras show (``others_seen`` [..., H - 1],
    bearings ``others_angle`` in rad), i.e. the model points at someone else; the share where any other
    person is shown at all; and, as chance, the share within ``within_deg`` of that person's bearing
    mirrored about the target's (``label_angle``): the same geometry, no person there."""

    def near(bearings):
        off = np.abs(_angle_deg(own_angle[..., None] - bearings))
        return np.any(others_seen & (off <= within_deg), axis=-1)

    n = int(wrong.sum())
    share = lambda x: float(x[wrong].mean()) if n else None
    mirrored = 2.0 * label_angle[..., None] - others_angle
    return {"steps": n, "share": share(near(others_angle)), "another_seen": share(others_seen.any(-1)),
            "share_mirrored": share(near(mirrored)), "within_deg": within_deg}  # fmt: skip


def _by_distance(true_dist, labelled, said_valid, dist_err, edges=common.DIST_BANDS) -> dict:
    """Per band of true distance (m) over the steps labelled in view: how many, how often the model says
    ``<invalid>``, and its mean signed distance error where it names a sector (+ = says farther)."""
    out = {}
    for lo, hi in itertools.pairwise(edges):
        band = labelled & (true_dist >= lo) & (true_dist < hi)
        named = band & said_valid
        out[f"{lo:g}-{hi:g} m"] = {
            "steps": int(band.sum()),
            "said_invalid": float((band & ~said_valid).sum() / max(band.sum(), 1)),
            "signed_distance_error_m": float(dist_err[named].mean()) if named.any() else None,
        }
    return out


def _by_view(front, labelled, said_valid, exact, ang_err) -> dict:
    """Over the steps labelled in view, split by ``front`` (the front camera shows the target) and not:
    how many, how often the model says ``<invalid>``, names the exact sector, or misses the angle by more
    than 24 degrees where it names one."""
    out = {}
    for name, here in (("front view", labelled & front), ("other views only", labelled & ~front)):
        named = here & said_valid
        out[name] = {
            "steps": int(here.sum()),
            "said_invalid": float((here & ~said_valid).sum() / max(here.sum(), 1)),
            "exact_sector": float(exact[here].mean()) if here.any() else None,
            "angle_over_24deg": float((np.abs(ang_err[named]) > 24).mean()) if named.any() else None,
        }
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="scratch64")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="the run's config overrides")
    p.add_argument("--workdir", default="checkpoints/scratch64", help="a training workdir or its params")
    p.add_argument("--split", default="STT", choices=["STT", "DT", "AT"])
    p.add_argument("--episodes", type=int, default=32)
    p.add_argument("--out", default="results")
    p.add_argument("--token-errors", action="store_true", help="also the own token's errors (docstring)")
    p.add_argument("--tag", default=None, help="the output file's name part (default: none)")
    p.add_argument(
        "--only",
        nargs="*",
        default=[""],
        help="play only the policy row (the pairs' reference) and those whose name contains one of these",
    )
    p.add_argument("--no-rows", action="store_true", help="leave out the success-rate rows")
    args = p.parse_args(argv)
    common.setup_logging()
    cfg = get_config(args.config, args.set)
    params = load_policy_params(args.workdir, cfg)
    env = make_env(
        EnvConfig(split=args.split, num_views=cfg.model.num_views, image_size=cfg.model.image_size)
    )
    n = args.episodes
    bank = evaluate.episode_bank(env, jax.random.PRNGKey(common.DEV_KEY), n, 1)
    own = agent.sim_policy(params, cfg.model, "policy")
    pols = [
        own,
        told_of_another(own),
        agent.sim_policy(params, cfg.model, "true token", reasoning=agent.true_token),
        *(
            agent.sim_policy(
                params,
                cfg.model,
                f"true token + N(0, {a:g} deg, {d:g} m)",
                reasoning=noisy_true_token(cfg.model, a, d),
            )
            for a, d in NOISE
        ),
        agent.sim_policy(params, cfg.model, "own token where the target is in view, else true",
                         reasoning=own_token_where(cfg.model, True)),
        agent.sim_policy(params, cfg.model, "own token where the target is unseen, else true",
                         reasoning=own_token_where(cfg.model, False)),
        *(
            agent.sim_policy(params, cfg.model, name, reasoning=own_token_corrected(cfg.model, part))
            for part, name in CORRECTED.items()
        ),
        *(tim_fed(own, cfg.model.polar, how) for how in ("empty", "true") if cfg.model.use_tim),
    ]  # fmt: skip
    rows, errors = {}, None
    if args.token_errors:
        t0 = time.perf_counter()
        errors = token_errors(env, pols[0], bank, cfg.model.polar)
        log.info("own-token errors (%.0f s): %s", time.perf_counter() - t0, errors)
    for pol in [] if args.no_rows else [own, *(q for q in pols[1:] if any(o in q.name for o in args.only))]:
        t0 = time.perf_counter()
        recs, _ = evaluate.run_episodes(env, pol, jax.random.PRNGKey(0), n, n, bank=bank, progress=False)
        s = metrics.summarize(recs)
        rows[pol.name] = {"summary": s, "success": recs["success"].astype(int).tolist()}
        log.info(
            "%-40s SR %5.1f%% [%.1f, %.1f]  TR %5.1f%%  CR %5.1f%%  (%.0f s)", pol.name,
            100 * s["success"]["mean"], 100 * s["success"]["lo"], 100 * s["success"]["hi"],
            100 * s["tracking_rate"]["mean"], 100 * s["collision"]["mean"], time.perf_counter() - t0,
        )  # fmt: skip
    res = {
        "config": cfg.name, "card": common.card(), "split": args.split, "episodes": n,
        "dev_key": common.DEV_KEY, "params": str(args.workdir), "noise": NOISE, "rows": rows,
        "success_minus_policy": paired_to_policy(rows), "token_errors": errors,
    }  # fmt: skip
    common.write_json(
        Path(args.out)
        / f"perception_gap_{args.tag + '_' if args.tag else ''}{common.slug(common.card())}.json",
        res,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
