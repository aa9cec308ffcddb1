"""The TrackVLA++ policy as one pure step: observation in, waypoints and Polar-CoT reasoning out.

Top to bottom, one control step T of one robot (`policy_step`; vmap it for many robots):

    1. TIM update (paper Eqs. 3-4): M_T from M_{T-1}, the candidate f_{T-1} read from the previous frame's
       fine features at the previous reasoning token's sector, gated by its confidence C_{T-1};
    2. encode the current views once -> fine 8x8 (this step) and coarse 2x2 (kept in the history ring);
    3. prefill [TIM | history | fine | instruction | <cot>] into a KV cache -> reasoning logits (Eq. 2);
    4. r_T = argmax, its confidence C_T = 1 - H / log K (0 for <invalid>; Eq. 5), computed right here;
    5. decode [emb(r_T), <act>] on the cache -> action token -> ActionHead -> M waypoints (Eqs. 5-6);
    6. push the coarse features into the ring; keep fine, r_T and C_T for the next step's TIM update.

Everything the policy remembers is the explicit `PolicyCarry` pytree; nothing is stored elsewhere.
The policy knows nothing of the simulator: `trackvla_jax.agent` runs it in MJX-EVT.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx, struct

from trackvla_jax import model as model_lib
from trackvla_jax import polar_cot, tim
from trackvla_jax.configs import ModelConfig
from trackvla_jax.tokenizer import PAD_ID

__all__ = [
    "PolicyCarry",
    "PolicyOutput",
    "init_carry",
    "policy_step",
]


@struct.dataclass
class PolicyCarry:
    """What the policy carries between steps (one robot; leading axes added by vmap).

    Attributes:
      tim: `tim.TIMState` ([n_tim, C] memory; a 1-token dummy without TIM).
      history: [k, N, c, c, C] coarse features of the last k frames, oldest first; history_mask: bool [k].
      prev_fine: [N, 8, 8, C] fine features of the previous frame (the next TIM candidate is read here).
      prev_token: int32 [] previous reasoning token; prev_confidence: float32 [] its confidence.
      t: int32 [] steps taken this episode.
      cfg: the `ModelConfig` (static metadata, not a leaf).
    """

    tim: tim.TIMState
    history: jax.Array
    history_mask: jax.Array
    prev_fine: jax.Array
    prev_token: jax.Array
    prev_confidence: jax.Array
    t: jax.Array
    cfg: ModelConfig = struct.field(pytree_node=False)


@struct.dataclass
class PolicyOutput:
    """One step's outputs (one robot).

    waypoints [M, 3] (x, y, theta in the robot frame, one per future control step); token int32 [] the
    reasoning token r_T; angle, distance float32 [] its sector centre; valid bool [] (False = <invalid>);
    confidence float32 [] C_T; reasoning_logits float32 [K] (zeros without CoT).
    """

    waypoints: jax.Array
    token: jax.Array
    angle: jax.Array
    distance: jax.Array
    valid: jax.Array
    confidence: jax.Array
    reasoning_logits: jax.Array


def init_carry(cfg: ModelConfig) -> PolicyCarry:
    """The carry at the start of an episode: null TIM, empty history, no previous reasoning."""
    if not isinstance(cfg, ModelConfig):
        raise ValueError(f"cfg: expected a ModelConfig, got {type(cfg).__name__}")
    c, n, g = cfg.feature_dim, cfg.num_views, cfg.coarse_grid
    return PolicyCarry(
        tim=tim.init(cfg.tim_tokens, c),
        history=jnp.zeros((cfg.history, n, g, g, c), jnp.float32),
        history_mask=jnp.zeros((cfg.history,), bool),
        prev_fine=jnp.zeros((n, cfg.fine_grid, cfg.fine_grid, c), jnp.float32),
        prev_token=jnp.asarray(cfg.polar.invalid_id, jnp.int32),
        prev_confidence=jnp.zeros((), jnp.float32),
        t=jnp.zeros((), jnp.int32),
        cfg=cfg,
    )


def _check_inputs(cfg: ModelConfig, obs, instruction) -> jax.Array:
    want = (cfg.num_views, cfg.image_size, cfg.image_size, 3)
    if tuple(np.shape(obs)) != want:
        raise ValueError(
            f"obs: expected shape {want} (N views of {cfg.image_size}x{cfg.image_size} RGB, one robot; "
            f"vmap for batches), got {tuple(np.shape(obs))}"
        )
    if jnp.asarray(obs).dtype != jnp.uint8:
        raise ValueError(f"obs: expected dtype uint8, got {jnp.asarray(obs).dtype}")
    instruction = jnp.asarray(instruction)
    if instruction.ndim != 1 or not jnp.issubdtype(instruction.dtype, jnp.integer):
        raise ValueError(
            f"instruction: expected int token ids [L], got shape {tuple(instruction.shape)} "
            f"{instruction.dtype}"
        )
    if instruction.shape[0] > cfg.instruction_len:
        raise ValueError(
            f"instruction: {instruction.shape[0]} tokens exceed instruction_len={cfg.instruction_len}"
        )
    pad = cfg.instruction_len - instruction.shape[0]
    return jnp.pad(instruction.astype(jnp.int32), (0, pad), constant_values=PAD_ID)


def _tim_step(cfg: ModelConfig, carry: PolicyCarry, hfov=None, offset=None) -> tim.TIMState:
    """Step 1: M_T from (M_{T-1}, f_{T-1}, C_{T-1}); nothing happens at T = 0 (there is no T - 1).

    hfov: float [] (None = ``cfg.hfov``), offset: float [2] or None: the cameras' rig (`policy_step`).
    """
    hfov = cfg.hfov if hfov is None else hfov
    yaws = tim.default_view_yaws(cfg.num_views)
    return tim.step(
        carry.tim, carry.prev_fine, carry.prev_token, carry.prev_confidence, cfg.polar, yaws, hfov, offset,
        live=carry.t > 0,
    )  # fmt: skip


def _check_rig(hfov, offset) -> tuple[jax.Array | None, jax.Array | None]:
    """float32 arrays of the rig `policy_step` was given (None stays None: `_tim_step` fills the default)."""
    if hfov is not None and np.shape(hfov) != ():
        raise ValueError(
            f"hfov: expected a scalar field of view in radians (one robot; vmap for batches), "
            f"got shape {np.shape(hfov)}"
        )
    if offset is not None and np.shape(offset) != (2,):
        raise ValueError(
            f"offset: expected [2] (forward, left) metres, the cameras' centre in the robot frame "
            f"(one robot; vmap for batches), got shape {np.shape(offset)}"
        )
    as_f32 = lambda x: None if x is None else jnp.asarray(x, jnp.float32)
    return as_f32(hfov), as_f32(offset)


def policy_step(
    params: nnx.State, carry: PolicyCarry, obs, instruction, hfov=None, offset=None, reasoning_token=None
) -> tuple[PolicyCarry, PolicyOutput]:
    """One control step of the TrackVLA++ policy (module docstring: the six stages).

    Args:
      params: model parameters (`model.init_params` / a checkpoint), cast to ``cfg.compute_dtype`` here:
        float32 masters are cast at every step, weights already in that dtype (what
        `train.loop.load_policy_params` gives) pass through unchanged.
      carry: `PolicyCarry` from `init_carry` or the previous step (its ``cfg`` selects the model).
      obs: uint8 [N, H, W, 3] the current views. instruction: int [L <= instruction_len] word ids.
      hfov, offset: the cameras' rig, used to place the TIM candidate strip (may be traced, e.g. a
        camera-jittered episode's: `agent.episode_rig`): hfov float [] the horizontal field of view in radians
        (None = ``cfg.hfov``); offset float [2] their centre in the robot frame, (forward, left) metres
        (None = at the robot centre).
      reasoning_token: None (the policy: r_T = argmax), or int [] a Polar-CoT token the step acts on and
        remembers instead (teacher forcing, to tell perception from action in an evaluation), or a function
        of the argmax token returning that token (to replace only some of the model's tokens); the
        confidence stays the model's (0 for ``<invalid>``).
    Returns:
      (the next carry, `PolicyOutput`). Pure and jit/vmap-able.
    """
    cfg = carry.cfg
    instruction = _check_inputs(cfg, obs, instruction)
    hfov, offset = _check_rig(hfov, offset)
    model_lib.check_params(params, cfg)
    model = model_lib.bind(params, cfg)
    memory = carry.tim
    if cfg.use_tim:
        memory = _tim_step(cfg, carry, hfov, offset)
    fine, coarse = model.encode(jnp.asarray(obs)[None])  # [1, N, 8, 8, C], [1, N, c, c, C]
    embeds, mask = model.prefix(
        memory.memory[None] if cfg.use_tim else None,
        memory.initialized[None] if cfg.use_tim else None,
        carry.history[None],
        carry.history_mask[None],
        fine,
        jnp.ones((1, cfg.num_views), bool),
        instruction[None],
    )
    k_rows = cfg.polar.vocab_size
    if cfg.use_cot:
        logits, cache = model.prefill(embeds, mask, model.init_cache(1))
        logits = logits[0]
        token = jnp.argmax(logits).astype(jnp.int32)
        conf = polar_cot.confidence(cfg.polar, logits)
        if reasoning_token is not None:
            forced = reasoning_token(token) if callable(reasoning_token) else reasoning_token
            token = jnp.asarray(forced, jnp.int32)
            conf = jnp.where(token == cfg.polar.invalid_id, 0.0, conf)
        waypoints = model.act(cache, token[None])[0]
    else:
        h, _ = model.llm.forward_embeds(embeds, mask)
        waypoints = model.action_head(h[:, -1])[0]
        logits = jnp.zeros((k_rows,), jnp.float32)
        token, conf = jnp.asarray(cfg.polar.invalid_id, jnp.int32), jnp.zeros((), jnp.float32)
    angle, dist, valid = polar_cot.decode(cfg.polar, token)
    history, history_mask = carry.history, carry.history_mask
    if cfg.history:
        history = jnp.concatenate([history[1:], coarse], axis=0)
        history_mask = jnp.concatenate([history_mask[1:], jnp.ones((1,), bool)])
    new_carry = carry.replace(
        tim=memory,
        history=history,
        history_mask=history_mask,
        prev_fine=fine[0],
        prev_token=token,
        prev_confidence=conf.astype(jnp.float32),
        t=carry.t + 1,
    )
    out = PolicyOutput(
        waypoints=waypoints.astype(jnp.float32),
        token=token,
        angle=angle,
        distance=dist,
        valid=valid,
        confidence=conf,
        reasoning_logits=logits.astype(jnp.float32),
    )
    return new_carry, out
