"""TrackVLA++: dual vision encoder, grid pooling, projector, Qwen2 with Polar-CoT vocabulary, action head.

Paper, "Architecture"; docs/design.md, section 4 (the token layout, the masks and the vocabulary). One
control step reads ``[TIM | history coarse | current fine | instruction | <cot>]`` -> reasoning logits
(Eq. 2), then ``[emb(r_T), <act>]`` -> ActionHead -> M waypoints (Eqs. 5-6). Training
(`TrackVLA.forward`) runs one causal pass with the label token teacher-forced; inference
(`TrackVLA.prefill` then `TrackVLA.act`) fills a KV cache and decodes the two tokens; both give the same
numbers (tested). Without CoT the query is ``<act>`` and there is no second pass.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from trackvla_jax import tim
from trackvla_jax._checks import check_rank, check_shape, is_concrete
from trackvla_jax.configs import ModelConfig
from trackvla_jax.nn import fp8
from trackvla_jax.nn.dinov2 import Dinov2
from trackvla_jax.nn.heads import ActionHead, Projector, init_reasoning_rows
from trackvla_jax.nn.kv_cache import KVCache
from trackvla_jax.nn.qwen2 import Qwen2
from trackvla_jax.nn.siglip import SiglipVision
from trackvla_jax.pooling import grid_pool, tokens_to_grid
from trackvla_jax.tokenizer import PAD_ID, UNK_ID

__all__ = [
    "TrackVLA",
    "abstract_params",
    "bind",
    "cast_floating",
    "check_params",
    "count_params",
    "graphdef",
    "init_params",
    "quantize_params",
]

_SIGLIP_MEAN, _SIGLIP_STD = (0.5, 0.5, 0.5), (0.5, 0.5, 0.5)
_DINO_MEAN, _DINO_STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
_EMBED_STD = 0.02


def _resize(x: jax.Array, size: int) -> jax.Array:
    """[B, H, W, 3] -> [B, size, size, 3] (bilinear, antialiased when shrinking); identity at equal size."""
    if x.shape[1] == size and x.shape[2] == size:
        return x
    return jax.image.resize(x, (x.shape[0], size, size, x.shape[3]), "bilinear")


def _normalize(x: jax.Array, mean, std) -> jax.Array:
    return (x - jnp.asarray(mean, x.dtype)) / jnp.asarray(std, x.dtype)


def cast_floating(tree, dtype):
    """Cast every floating leaf of ``tree`` to ``dtype`` (mixed precision: f32 master -> compute dtype);
    fp8-stored kernels (`nn.fp8`) stay as they are, the decoder dequantizes them layer by layer."""
    dtype = jnp.dtype(dtype)
    castable = lambda x: jnp.issubdtype(x.dtype, jnp.floating) and not fp8.is_fp8(x)
    return jax.tree.map(lambda x: x.astype(dtype) if castable(x) else x, tree)


class TrackVLA(nnx.Module):
    """The TrackVLA++ model; see the module docstring for the sequence layout."""

    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        self.siglip = SiglipVision(cfg.siglip, remat=cfg.remat, rngs=rngs)
        self.dinov2 = Dinov2(cfg.dinov2, remat=cfg.remat, rngs=rngs)
        llm_cfg = dataclasses.replace(
            cfg.llm, vocab_size=cfg.llm_vocab, dtype=cfg.dtype, param_dtype=jnp.float32, remat=cfg.remat
        )
        self.llm = Qwen2(llm_cfg, rngs=rngs)
        init_reasoning_rows(self.llm, cfg.polar, cfg.reason_offset, rngs.params())
        d = llm_cfg.hidden_size
        self.projector = Projector(cfg.feature_dim, d, rngs=rngs)
        init = nnx.initializers.normal(_EMBED_STD)
        self.view_embed = nnx.Param(init(rngs.params(), (cfg.num_views, d), jnp.float32))
        self.age_embed = nnx.Param(init(rngs.params(), (cfg.history + 1, d), jnp.float32))
        self.tim_embed = (
            nnx.Param(init(rngs.params(), (cfg.tim_tokens, d), jnp.float32)) if cfg.use_tim else None
        )
        self.action_head = ActionHead(d, cfg.num_waypoints, rngs=rngs)

    # ---- observation encoding (paper: "Observation Encoding")

    def encode(self, images: jax.Array) -> tuple[jax.Array, jax.Array]:
        """uint8 images [..., H, W, 3] -> (fine [..., 8, 8, C], coarse [..., c, c, C]), float32.

        Each image is encoded once by both towers; their patch grids are grid-pooled separately (each to the
        same fine and coarse sizes) and concatenated on channels (C = D_siglip + D_dinov2).
        """
        cfg = self.cfg
        if images.dtype != jnp.uint8:
            raise ValueError(f"images: expected uint8 RGB, got dtype {images.dtype}")
        if images.ndim < 4 or images.shape[-1] != 3:
            raise ValueError(f"images: expected [..., H, W, 3] RGB, got shape {tuple(images.shape)}")
        lead, (h, w) = images.shape[:-3], images.shape[-3:-1]
        x = images.reshape(-1, h, w, 3).astype(jnp.float32) / 255.0
        grids = []
        for name, tower, mean, std, skip in (
            ("siglip", self.siglip, _SIGLIP_MEAN, _SIGLIP_STD, 0),
            ("dinov2", self.dinov2, _DINO_MEAN, _DINO_STD, self.dinov2.num_prefix_tokens),
        ):
            size, patch = cfg.tower_input(name), tower.cfg.patch_size
            xin = _normalize(_resize(x, size), mean, std).astype(cfg.dtype)
            tokens = tower(xin)[:, skip:].astype(jnp.float32)
            grids.append(tokens_to_grid(tokens, size // patch, size // patch))
        fine = jnp.concatenate([grid_pool(g, cfg.fine_grid) for g in grids], -1)
        coarse = jnp.concatenate([grid_pool(g, cfg.coarse_grid) for g in grids], -1)
        if not cfg.train_vision:
            fine, coarse = jax.lax.stop_gradient(fine), jax.lax.stop_gradient(coarse)
        f, c = cfg.fine_grid, cfg.coarse_grid
        return fine.reshape(*lead, f, f, -1), coarse.reshape(*lead, c, c, -1)

    # ---- the input sequence (docs/design.md, section 4)

    def _project(self, x: jax.Array) -> jax.Array:
        return self.projector(x.astype(jnp.float32))

    def prefix(
        self,
        tim_memory: jax.Array | None,
        tim_valid: jax.Array | None,
        history: jax.Array,
        history_mask: jax.Array,
        fine: jax.Array,
        view_mask: jax.Array,
        instruction: jax.Array,
    ) -> tuple[jax.Array, jax.Array]:
        """Embeddings and attention mask of the first ``S = cfg.prefix_len`` tokens.

        Args:
          tim_memory: [B, n_tim, C] TIM features (ignored without TIM; may be None then).
          tim_valid: bool [B]: the TIM holds a target (``TIMState.initialized``).
          history: [B, k, N, c, c, C] coarse features, oldest first; history_mask: bool [B, k].
          fine: [B, N, 8, 8, C] current frame; view_mask: bool [B, N] (dropped views are masked everywhere).
          instruction: int [B, L] word ids, ``<pad>`` (0) masked. Ids outside the text vocabulary raise
            ValueError on concrete input and read as ``<unk>`` under jit.
        Returns:
          (embeds [B, S, D] in the compute dtype, mask bool [B, S]).
        """
        cfg = self.cfg
        b = fine.shape[0]
        n, k, c, f = cfg.num_views, cfg.history, cfg.coarse_grid, cfg.fine_grid
        c_dim = cfg.feature_dim
        check_shape("fine", fine, (b, n, f, f, c_dim), "[B, N, 8, 8, C]")
        check_shape("view_mask", view_mask, (b, n), "bool [B, N]")
        check_shape("instruction", instruction, (b, cfg.instruction_len), "int [B, L]")
        instruction = _text_ids(instruction, cfg.llm.vocab_size)
        views = self.view_embed[...]
        ages = self.age_embed[...]
        parts, masks = [], []
        if cfg.use_tim:
            check_shape("tim_memory", tim_memory, (b, cfg.tim_tokens, c_dim), "[B, n_tim, C]")
            check_shape("tim_valid", tim_valid, (b,), "bool [B]")
            parts.append(self._project(tim_memory) + self.tim_embed[...])
            masks.append(jnp.broadcast_to(jnp.asarray(tim_valid, bool)[:, None], (b, cfg.tim_tokens)))
        if k:
            check_shape("history", history, (b, k, n, c, c, c_dim), "[B, k, N, c, c, C]")
            check_shape("history_mask", history_mask, (b, k), "bool [B, k]")
            e = (
                self._project(history)
                + views[None, None, :, None, None]
                + ages[k - np.arange(k)][None, :, None, None, None]
            )
            parts.append(e.reshape(b, k * n * c * c, -1))
            m = jnp.asarray(history_mask, bool)[:, :, None] & jnp.asarray(view_mask, bool)[:, None, :]
            masks.append(jnp.repeat(m.reshape(b, k * n), c * c, axis=1))
        e = self._project(fine) + views[None, :, None, None] + ages[0]
        parts.append(e.reshape(b, n * f * f, -1))
        masks.append(jnp.repeat(jnp.asarray(view_mask, bool), f * f, axis=1))
        parts.append(self.llm.embed(instruction).astype(jnp.float32))
        masks.append(instruction != PAD_ID)
        query = cfg.cot_id if cfg.use_cot else cfg.act_id
        parts.append(
            jnp.broadcast_to(self.llm.embed(jnp.asarray([query])).astype(jnp.float32), (b, 1, e.shape[-1]))
        )
        masks.append(jnp.ones((b, 1), bool))
        embeds = jnp.concatenate([p.astype(cfg.dtype) for p in parts], axis=1)
        return embeds, jnp.concatenate(masks, axis=1)

    def _tail(self, token: jax.Array) -> jax.Array:
        """[emb(r_T), <act>] for reasoning tokens ``token`` int [B] -> [B, 2, D]."""
        cfg = self.cfg
        ids = jnp.stack([cfg.reason_offset + token, jnp.full_like(token, cfg.act_id)], axis=1)
        return self.llm.embed(ids.astype(jnp.int32))

    def reasoning_logits(self, hidden: jax.Array) -> jax.Array:
        """[..., D] hidden state at ``<cot>`` -> float32 [..., K] logits of the reasoning vocabulary."""
        lo = self.cfg.reason_offset
        return self.llm.logits(hidden, rows=slice(lo, lo + self.cfg.polar.vocab_size))

    # ---- training: one teacher-forced pass

    def forward(
        self, embeds: jax.Array, mask: jax.Array, token: jax.Array | None, own_token: jax.Array | None = None
    ) -> tuple[jax.Array, jax.Array]:
        """Teacher-forced step: (reasoning logits [B, K] or None without CoT, waypoints [B, M, 3]).

        ``embeds``/``mask`` are `prefix` outputs; ``token`` int [B] is the reasoning token fed back as
        ``emb(r_T)`` (the label in training). Without CoT ``token`` is ignored. ``own_token`` bool [B]: where
        True the action is conditioned on the model's own argmax token instead (no gradient through the
        choice; the prefill and 2-token decode of inference), so the action head learns to act on the
        tokens it will see (docs/design.md, "Acting on its own tokens").
        """
        if not self.cfg.use_cot:
            h, _ = self.llm.forward_embeds(embeds, mask)
            return None, self.action_head(h[:, -1])
        b, s = mask.shape
        token = jnp.asarray(token, jnp.int32)
        check_shape("token", token, (b,), "int [B] reasoning token ids")
        if own_token is not None:
            check_shape("own_token", own_token, (b,), "bool [B]")
            logits, cache = self.prefill(embeds, mask, self.llm.init_cache(b, s + 2))
            own = jax.lax.stop_gradient(jnp.argmax(logits, axis=-1)).astype(jnp.int32)
            return logits, self.act(cache, jnp.where(own_token, own, token))
        x = jnp.concatenate([embeds, self._tail(token).astype(embeds.dtype)], axis=1)
        m = jnp.concatenate([mask, jnp.ones((b, 2), bool)], axis=1)
        h, _ = self.llm.forward_embeds(x, m)
        return self.reasoning_logits(h[:, s - 1]), self.action_head(h[:, -1])

    # ---- inference: prefill, then a 2-token decode

    def prefill(self, embeds: jax.Array, mask: jax.Array, cache: KVCache) -> tuple[jax.Array, KVCache]:
        """Prefill the S prefix tokens into ``cache`` (room for S + 2).

        Returns (reasoning logits [B, K] with CoT, else waypoints [B, M, 3]; the cache).
        """
        h, cache = self.llm.forward_embeds(embeds, mask, cache=cache)
        if not self.cfg.use_cot:
            return self.action_head(h[:, -1]), cache
        return self.reasoning_logits(h[:, -1]), cache

    def act(self, cache: KVCache, token: jax.Array) -> jax.Array:
        """Decode ``[emb(token), <act>]`` on the prefilled ``cache`` -> waypoints [B, M, 3]."""
        h, _ = self.llm.forward_embeds(self._tail(jnp.asarray(token, jnp.int32)), cache=cache)
        return self.action_head(h[:, -1])

    def init_cache(self, batch: int) -> KVCache:
        return self.llm.init_cache(batch, self.cfg.tokens_per_step)

    def forward_tracking(
        self,
        frames: jax.Array,
        frame_mask: jax.Array,
        view_mask: jax.Array,
        labels: jax.Array,
        instruction: jax.Array,
        hfov: jax.Array | None = None,
        offset: jax.Array | None = None,
        own_token: jax.Array | None = None,
        tim_reasoning: tuple[jax.Array, jax.Array] | None = None,
    ) -> tuple[jax.Array, jax.Array]:
        """A tracking sample end to end (training). Returns (reasoning logits [B, K] or None, waypoints).

        Args:
          frames: uint8 [B, k + 1, N, H, W, 3], frames T-k .. T (the last is the current one).
          frame_mask: bool [B, k + 1]; view_mask: bool [B, N]; labels: int [B, k + 1] Polar-CoT labels of the
            same frames (history labels drive the TIM, the last one is teacher-forced);
          instruction: int [B, L]; hfov: float [B] and offset: float [B, 2], each sample's camera rig for
            placing the TIM candidates (see `tim.teacher_forced`); None = ``cfg.hfov`` and no offset;
          own_token: bool [B] or None, see `forward`.
          tim_reasoning: (int [B, k], float [B, k]) or None: the tokens and confidences that place the TIM
            over the history frames (e.g. a policy's own, recorded as it ran); None = the labels with
            confidence 1 (0 for ``<invalid>``).
        """
        cfg = self.cfg
        k = cfg.history
        check_rank("frames", frames, 6, "uint8 [B, k + 1, N, H, W, 3]")
        b = frames.shape[0]
        check_shape("frames", frames, (b, k + 1, cfg.num_views, cfg.image_size, cfg.image_size, 3),
                "uint8 [B, k + 1, N, H, W, 3]")  # fmt: skip
        check_shape("labels", labels, (b, k + 1), "int [B, k + 1]")
        check_shape("frame_mask", frame_mask, (b, k + 1), "bool [B, k + 1]")
        if cfg.history_grad or k == 0:
            fine, coarse = self.encode(frames)
        else:  # two tower calls, so that no backward pass runs over the history frames
            past = jax.lax.stop_gradient(self.encode(frames[:, :k]))
            now = self.encode(frames[:, k:])
            fine, coarse = (jnp.concatenate([p, c], 1) for p, c in zip(past, now))
        frame_mask = jnp.asarray(frame_mask, bool)
        memory = valid = None
        if cfg.use_tim:
            hfov = jnp.full((b,), cfg.hfov, jnp.float32) if hfov is None else hfov
            tokens, conf = (labels[:, :k], None) if tim_reasoning is None else tim_reasoning
            state = tim.teacher_forced(
                fine[:, :k], tokens, frame_mask[:, :k], cfg.polar, cfg.tim_tokens, hfov, offset, conf
            )
            memory, valid = state.memory, state.initialized
        embeds, mask = self.prefix(
            memory, valid, coarse[:, :k], frame_mask[:, :k], fine[:, k], view_mask, instruction
        )
        return self.forward(embeds, mask, labels[:, k] if cfg.use_cot else None, own_token)

    # ---- question answering (L_text)

    def text_logits(self, frames: jax.Array, view_mask: jax.Array, tokens: jax.Array) -> jax.Array:
        """QA sample: [current fine (N * 64) | tokens] -> float32 logits [B, T, text_vocab] at the tokens.

        Args: frames uint8 [B, N, H, W, 3]; view_mask bool [B, N]; tokens int [B, T] (question then answer).
        Logit j predicts token j + 1 (next-token prediction over the text vocabulary rows).
        """
        cfg = self.cfg
        check_rank("frames", frames, 5, "uint8 [B, N, H, W, 3]")
        b, n = frames.shape[:2]
        check_shape("view_mask", view_mask, (b, cfg.num_views), "bool [B, N]")
        fine, _ = self.encode(frames)
        f = cfg.fine_grid
        vis = self._project(fine) + self.view_embed[...][None, :, None, None] + self.age_embed[...][0]
        vis = vis.reshape(b, n * f * f, -1)
        txt = self.llm.embed(tokens).astype(jnp.float32)
        x = jnp.concatenate([vis, txt], axis=1).astype(cfg.dtype)
        m = jnp.concatenate([jnp.repeat(jnp.asarray(view_mask, bool), f * f, axis=1), tokens != PAD_ID], 1)
        h, _ = self.llm.forward_embeds(x, m)
        return self.llm.logits(h[:, n * f * f :], rows=slice(0, cfg.text_vocab))


def _text_ids(ids, vocab_size: int) -> jax.Array:
    """Word ids [B, L] checked against the text vocabulary: out-of-range ids raise eagerly, read as
    ``<unk>`` under jit (they would otherwise index the reasoning rows or past the table)."""
    if is_concrete(ids):
        arr = np.asarray(ids)
        bad = (arr < 0) | (arr >= vocab_size)
        if bad.any():
            raise ValueError(
                f"instruction: expected word ids in [0, {vocab_size}) (the text vocabulary), got "
                f"{int(bad.sum())} outside it (e.g. {int(arr[bad][0])})"
            )
    ids = jnp.asarray(ids, jnp.int32)
    return jnp.where((ids >= 0) & (ids < vocab_size), ids, UNK_ID)


# ---- functional boundary: graphdef + params


@functools.lru_cache(maxsize=16)
def _abstract(cfg: ModelConfig):
    return nnx.split(nnx.eval_shape(lambda: TrackVLA(cfg, rngs=nnx.Rngs(0))))


def graphdef(cfg: ModelConfig) -> nnx.GraphDef:
    """The model's structure for ``cfg`` (static; `bind` merges it with params inside jitted code)."""
    return _abstract(cfg)[0]


def bind(params, cfg: ModelConfig) -> TrackVLA:
    """The model of ``cfg`` holding ``params`` cast to its compute dtype: what a forward pass calls (inside
    jitted code, where the merge is free)."""
    return nnx.merge(graphdef(cfg), cast_floating(params, cfg.dtype))


def abstract_params(cfg: ModelConfig) -> nnx.State:
    """Parameter shapes and dtypes (``jax.ShapeDtypeStruct`` leaves); nothing is allocated."""
    return _abstract(cfg)[1]


def check_params(params, cfg: ModelConfig) -> None:
    """Raise ValueError, naming the first differing entry, unless ``params`` has the structure and the
    shapes of ``cfg``'s model (e.g. a checkpoint of another config). Static: free under jit."""
    want = jax.tree_util.tree_flatten_with_path(abstract_params(cfg))[0]
    try:
        got = jax.tree_util.tree_flatten_with_path(params)[0]
    except Exception as e:
        raise ValueError(f"params: expected the model's parameter tree, got {type(params).__name__}") from e
    got_map = {jax.tree_util.keystr(k): np.shape(v) for k, v in got}
    for k, v in want:
        name = jax.tree_util.keystr(k)
        if name not in got_map:
            raise ValueError(f"params: missing {name} (shape {v.shape}); are they of another model config?")
        if tuple(got_map[name]) != tuple(v.shape):
            raise ValueError(
                f"params: {name} has shape {tuple(got_map[name])}, the config's model expects {v.shape} "
                "(parameters of another model config?)"
            )
    if len(got_map) != len(want):
        extra = sorted(set(got_map) - {jax.tree_util.keystr(k) for k, _ in want})
        raise ValueError(f"params: entries the config's model does not have, e.g. {extra[:3]}")


def quantize_params(params, cfg: ModelConfig) -> nnx.State:
    """Dense parameters of ``cfg``'s model -> the same model's parameters with the LLM's decoder kernels
    in fp8 (`nn.fp8.quantize_stack`), for ``cfg`` with ``llm.weight_format="fp8"``. Other leaves keep
    their dtype (cast them first, e.g. `cast_floating` to the compute dtype)."""
    if cfg.llm.weight_format != "fp8":
        raise ValueError(f"cfg: expected llm.weight_format='fp8', got {cfg.llm.weight_format!r}")
    dense = dataclasses.replace(cfg, llm=dataclasses.replace(cfg.llm, weight_format="dense"))
    check_params(params, dense)
    pure = nnx.State(params).to_pure_dict()
    pure["llm"]["layers"] = fp8.quantize_stack(pure["llm"]["layers"])
    out = jax.tree.map(lambda x: x, abstract_params(cfg))  # a copy: the abstract state is cached
    nnx.replace_by_pure_dict(out, pure)
    return out


def init_params(cfg: ModelConfig, key) -> nnx.State:
    """Freshly initialised parameters (float32), deterministic per ``key`` (a PRNG key or int seed)."""
    key = jax.random.key(key) if isinstance(key, int) else key
    if not jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.wrap_key_data(key)
    return _init_jit(cfg)(key)


@functools.lru_cache(maxsize=16)
def _init_jit(cfg: ModelConfig):
    return jax.jit(lambda key: nnx.split(TrackVLA(cfg, rngs=nnx.Rngs(key)))[1])


def count_params(cfg: ModelConfig) -> dict[str, int]:
    """Parameter scalars per top-level group and in total (from `abstract_params`)."""
    out: dict[str, int] = {}
    for path, leaf in jax.tree_util.tree_leaves_with_path(abstract_params(cfg)):
        group = str(getattr(path[0], "key", path[0]))
        out[group] = out.get(group, 0) + int(np.prod(leaf.shape))
    out["total"] = sum(out.values())
    return out
