"""Named configurations: ``tiny`` (CPU, minutes), ``scratch64`` (64 px, trained from scratch online on one GPU
in minutes), ``small`` (one GPU) and ``paper-7b`` (the paper's model).

A `RunConfig` bundles the model, the training recipe and the data to train on; every field is reachable from
the command line as a dotted override::

    trackvla-jax train --config tiny --set train.steps=400 model.use_tim=false data.episodes=32

(`trackvla_jax.overrides.override` parses the values against the field's current type).
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp

from trackvla_jax.nn.dinov2 import CONFIGS as DINOV2_CONFIGS
from trackvla_jax.nn.dinov2 import Dinov2Config
from trackvla_jax.nn.qwen2_config import QWEN2_0_5B, QWEN2_7B, Qwen2Config
from trackvla_jax.nn.siglip import CONFIGS as SIGLIP_CONFIGS
from trackvla_jax.nn.siglip import SiglipVisionConfig
from trackvla_jax.overrides import override
from trackvla_jax.polar_cot import PolarCoTConfig
from trackvla_jax.tokenizer import VOCAB

__all__ = [
    "CONFIGS", "DaggerConfig", "DataConfig", "ModelConfig", "RunConfig", "TrainConfig", "from_json",
    "get_config", "override",
]  # fmt: skip


def _check_ints(cfg, section: str, names: tuple[str, ...], minimum: int) -> None:
    """Raise a ValueError naming ``section.name`` unless each field is an int >= ``minimum``."""
    for name in names:
        v = getattr(cfg, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
            raise ValueError(f"{section}.{name}: expected an int >= {minimum}, got {v!r}")


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """The TrackVLA++ model (paper, "Architecture"; docs/design.md, section 4).

    Attributes:
      siglip, dinov2: the two vision towers; their features are concatenated on channels (C = D_s + D_d).
      siglip_input, dinov2_input: side (pixels) the observations are resized to (bilinear) for each tower;
        None = the tower's native ``image_size``. Other sizes must be multiples of the patch size (position
        embeddings are then resized bicubically, as transformers' ``interpolate_pos_encoding`` does).
      llm: the decoder. Its ``vocab_size`` is the TEXT vocabulary; the model appends ``<cot>``, ``<act>`` and
        the Polar-CoT reasoning vocabulary (K = ``polar.vocab_size``) after it.
      polar: the Polar-CoT discretisation.
      num_views: N cameras. image_size: observation side in pixels (square).
      history: k coarse history frames (paper: 32). fine_grid / coarse_grid: 8 / 2 (paper).
      tim_tokens: 4 or 16 TIM tokens. use_cot / use_tim: the paper's ablation switches (TIM needs CoT: its
        candidate is read at the predicted sector).
      num_waypoints: M predicted waypoints (x, y, theta). instruction_len: padded instruction length.
      hfov: camera field of view assumed by the TIM candidate (radians).
      train_vision: whether the vision towers are trained (paper: pretrained towers; tiny: from scratch).
      history_grad: whether, in training, gradients reach the towers through the k history frames too. False
        encodes the history forward only (the towers learn from the current frames): the backward pass then
        covers 1 of k + 1 frames, about 3x less vision compute per sample.
      remat: rematerialise every transformer layer in the backward pass.
      compute_dtype: dtype of the forward pass; parameters are stored in float32 (mixed precision).
    """

    siglip: SiglipVisionConfig
    dinov2: Dinov2Config
    llm: Qwen2Config
    polar: PolarCoTConfig = PolarCoTConfig()
    siglip_input: int | None = None
    dinov2_input: int | None = None
    num_views: int = 1
    image_size: int = 64
    history: int = 32
    fine_grid: int = 8
    coarse_grid: int = 2
    tim_tokens: int = 4
    use_cot: bool = True
    use_tim: bool = True
    num_waypoints: int = 8
    instruction_len: int = 16
    hfov: float = math.pi / 2
    train_vision: bool = True
    history_grad: bool = True
    remat: bool = False
    compute_dtype: str = "float32"

    def __post_init__(self):
        _check_ints(self, "model", ("num_views", "image_size", "num_waypoints", "instruction_len"), 1)
        _check_ints(self, "model", ("history",), 0)
        if self.fine_grid != 8:
            raise ValueError(f"model.fine_grid: the TIM candidate reads an 8x8 grid, got {self.fine_grid}")
        if self.coarse_grid < 1:
            raise ValueError(f"model.coarse_grid: expected >= 1, got {self.coarse_grid}")
        if self.tim_tokens not in (4, 16):
            raise ValueError(f"model.tim_tokens: expected 4 or 16 (paper), got {self.tim_tokens!r}")
        if self.use_tim and not self.use_cot:
            raise ValueError(
                "model.use_tim: TIM needs use_cot=True (its candidate is read at the CoT sector)"
            )
        if not 0 < self.hfov < math.pi:
            raise ValueError(f"model.hfov: expected radians in (0, pi), got {self.hfov!r}")
        if self.compute_dtype not in ("float32", "bfloat16"):
            raise ValueError(
                f"model.compute_dtype: expected 'float32' or 'bfloat16', got {self.compute_dtype!r}"
            )
        for name in ("siglip", "dinov2"):
            tower, size = getattr(self, name), getattr(self, f"{name}_input")
            if size is not None and size != tower.image_size and (size < 1 or size % tower.patch_size):
                raise ValueError(
                    f"model.{name}_input: expected the native {tower.image_size} or a multiple of the patch "
                    f"size {tower.patch_size}, got {size!r}"
                )

    def tower_input(self, name: str) -> int:
        """Input side in pixels of tower ``name`` ('siglip' or 'dinov2')."""
        size = getattr(self, f"{name}_input")
        return getattr(self, name).image_size if size is None else size

    # ---- derived sizes
    @property
    def feature_dim(self) -> int:
        """C: channels of the pooled visual features (SigLIP + DINOv2)."""
        return self.siglip.hidden_size + self.dinov2.hidden_size

    @property
    def text_vocab(self) -> int:
        return self.llm.vocab_size

    @property
    def cot_id(self) -> int:
        return self.text_vocab

    @property
    def act_id(self) -> int:
        return self.text_vocab + 1

    @property
    def reason_offset(self) -> int:
        """LLM id of Polar-CoT token 0 (reasoning token r has LLM id ``reason_offset + r``)."""
        return self.text_vocab + 2

    @property
    def llm_vocab(self) -> int:
        return self.text_vocab + 2 + self.polar.vocab_size

    @property
    def dtype(self):
        return jnp.dtype(self.compute_dtype)

    @property
    def num_tim(self) -> int:
        """TIM tokens in the sequence (0 without TIM)."""
        return self.tim_tokens if self.use_tim else 0

    @property
    def prefix_len(self) -> int:
        """Tokens up to and including the query (``<cot>``, or ``<act>`` without CoT)."""
        n, c, f = self.num_views, self.coarse_grid, self.fine_grid
        return self.num_tim + self.history * n * c * c + n * f * f + self.instruction_len + 1

    @property
    def tokens_per_step(self) -> int:
        """LLM tokens processed per control step: the prefix plus ``[emb(r_T), <act>]`` with CoT."""
        return self.prefix_len + (2 if self.use_cot else 0)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """The training recipe (paper: L = L_traj + 0.2 L_reason + 0.5 L_text, one epoch, AdamW)."""

    steps: int = 300
    batch_size: int = 16
    qa_batch_size: int = 16  # 1:1 with tracking samples, as in the paper
    lr: float = 1e-3
    warmup_steps: int = 30
    end_lr_frac: float = 0.05
    weight_decay: float = 0.01
    b1: float = 0.9
    b2: float = 0.98
    clip_norm: float = 1.0
    alpha_reason: float = 0.2
    reason_sigma_angle: float = 0.0  # soft Polar-CoT target widths, bins (0: the paper's one-hot CE)
    reason_sigma_dist: float = 0.0
    own_token_prob: float = 0.0  # online: share of samples acting on their own token (model.forward)
    side_view_weight: float = 1.0  # online: how much likelier a frame only a side camera sees the target in
    near_weight: float = 1.0  # online: how much likelier a frame labelled nearer than near_dist (m)
    near_dist: float = 1.2
    beta_text: float = 0.5
    view_dropout: float = 0.5
    seed: int = 0
    init_from: str = ""  # an export (or its workdir) whose parameters start a fresh run (loop.warm_start)
    save_every: int = 100
    log_every: int = 10
    keep_checkpoints: int = 2

    def __post_init__(self):
        _check_ints(self, "train", ("steps", "batch_size", "save_every", "log_every", "keep_checkpoints"), 1)
        _check_ints(self, "train", ("qa_batch_size", "warmup_steps", "seed"), 0)
        ranges = {  # name: (low, high, low inclusive, high inclusive)
            "lr": (0.0, 1.0, False, True),
            "end_lr_frac": (0.0, 1.0, True, True),
            "weight_decay": (0.0, 1.0, True, True),
            "b1": (0.0, 1.0, True, False),
            "b2": (0.0, 1.0, True, False),
            "clip_norm": (0.0, math.inf, False, False),
            "alpha_reason": (0.0, math.inf, True, False),
            "reason_sigma_angle": (0.0, math.inf, True, False),
            "reason_sigma_dist": (0.0, math.inf, True, False),
            "beta_text": (0.0, math.inf, True, False),
            "view_dropout": (0.0, 1.0, True, True),
            "own_token_prob": (0.0, 1.0, True, True),
            "side_view_weight": (0.0, math.inf, False, False),
            "near_weight": (0.0, math.inf, False, False),
            "near_dist": (0.0, math.inf, False, False),
        }
        if not isinstance(self.init_from, str):
            raise ValueError(f"train.init_from: expected a path (str, '' for none), got {self.init_from!r}")
        for name, (lo, hi, lo_in, hi_in) in ranges.items():
            v = getattr(self, name)
            ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
            ok = ok and (lo <= v if lo_in else lo < v) and (v <= hi if hi_in else v < hi)
            if not ok:
                span = f"{'[' if lo_in else '('}{lo}, {hi}{']' if hi_in else ')'}"
                raise ValueError(f"train.{name}: expected a finite number in {span}, got {v!r}")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Expert data generation in MJX-EVT (paper, "Dataset Construction")."""

    split: str = "STT"
    episodes: int = 32
    worlds: int = 16
    shard_episodes: int = 16
    steps: int = 300
    camera_jitter: bool = True
    seed: int = 0
    # training draws no held-out appearance (`sim.holdout`), so the zero-shot protocol's targets are unseen
    appearances: str = "seen"

    def __post_init__(self):
        _check_ints(self, "data", ("episodes", "worlds", "shard_episodes", "steps"), 1)
        if self.appearances not in ("all", "seen"):
            raise ValueError(f"data.appearances: expected 'seen' or 'all', got {self.appearances!r}")


@dataclasses.dataclass(frozen=True)
class DaggerConfig:
    """Online training in MJX-EVT (`trackvla_jax.train.dagger`): DAgger rounds with DART noise.

    Round r collects ``worlds`` episodes (``data.steps`` steps each, ``data.split``) with the mixture policy:
    the expert's command (plus Gaussian noise of std ``noise`` x the robot's limits) with probability
    beta_r = max(``beta_decay`` ** r, ``beta_min``), else the learner's; every visited state is labelled with
    the expert's waypoints from it. The newest ``buffer_rounds`` rounds stay on the device (`ring_rounds`);
    the ``train.steps`` updates are spread evenly over the ``rounds``. ``teacher_gap`` (lo, hi): the expert
    that drives keeps a route gap drawn per episode from U(lo, hi) metres, so the data sees the target at
    other distances than the nominal one; the relabel is always the nominal expert's (gap 2 m).
    ``tim_own_tokens``: the training memory is placed by the learner's own reasoning tokens and confidences,
    recorded as it collected, as at run time, instead of by the labels with confidence 1.
    ``collect_chunks``: a collection plays its worlds in this many equal chunks, one after another (the
    same episodes; less device memory while collecting, for a buffer that leaves little beside it).
    """

    rounds: int = 4
    worlds: int = 32
    buffer_rounds: int = 4
    beta_decay: float = 0.5
    beta_min: float = 0.0
    noise: float = 0.1
    teacher_gap: tuple[float, float] = (2.0, 2.0)
    tim_own_tokens: bool = False
    collect_chunks: int = 1

    def __post_init__(self):
        g = self.teacher_gap
        number = lambda x: isinstance(x, int | float) and not isinstance(x, bool)
        ok = isinstance(g, tuple) and len(g) == 2 and all(number(x) for x in g)
        if not (ok and all(math.isfinite(x) for x in g) and 0.5 <= g[0] <= g[1]):
            raise ValueError(f"dagger.teacher_gap: expected (lo, hi) metres with 0.5 <= lo <= hi, got {g!r}")
        _check_ints(self, "dagger", ("rounds", "worlds", "buffer_rounds", "collect_chunks"), 1)
        if self.worlds % self.collect_chunks:
            w, c = self.worlds, self.collect_chunks
            raise ValueError(f"dagger.collect_chunks: expected a divisor of dagger.worlds ({w}), got {c}")
        for name in ("beta_decay", "beta_min"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"dagger.{name}: expected a value in [0, 1], got {getattr(self, name)!r}")
        if not self.noise >= 0.0:
            raise ValueError(f"dagger.noise: expected >= 0, got {self.noise!r}")
        if not isinstance(self.tim_own_tokens, bool):
            raise ValueError(f"dagger.tim_own_tokens: expected True or False, got {self.tim_own_tokens!r}")

    @property
    def ring_rounds(self) -> int:
        """Rounds the device buffer holds: ``buffer_rounds``, or every round of a run of fewer (a slot no
        round would fill is never allocated)."""
        return min(self.buffer_rounds, self.rounds)

    def beta(self, round_index: int) -> float:
        """Probability that the expert drives in round ``round_index`` (0-based)."""
        return max(self.beta_decay**round_index, self.beta_min)


@dataclasses.dataclass(frozen=True)
class RunConfig:
    name: str
    model: ModelConfig
    train: TrainConfig = TrainConfig()
    data: DataConfig = DataConfig()
    dagger: DaggerConfig = DaggerConfig()


_TINY = RunConfig(
    name="tiny",
    model=ModelConfig(
        siglip=SiglipVisionConfig(
            hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=4,
            image_size=64, patch_size=8, use_head=False,
        ),
        dinov2=Dinov2Config(
            hidden_size=64, num_hidden_layers=2, num_attention_heads=4, mlp_ratio=2, image_size=64,
            patch_size=8, use_mask_token=False,
        ),
        llm=Qwen2Config(
            vocab_size=len(VOCAB), hidden_size=128, intermediate_size=256, num_hidden_layers=2,
            num_attention_heads=4, num_key_value_heads=2, rope_theta=10000.0,
        ),
        num_views=1, image_size=64, history=8,
    ),
    train=TrainConfig(steps=400, batch_size=8, qa_batch_size=8, lr=2e-3, warmup_steps=30, save_every=100),
    data=DataConfig(episodes=64, worlds=32, shard_episodes=32),
)  # fmt: skip

_SCRATCH64 = RunConfig(
    name="scratch64",
    model=ModelConfig(
        siglip=SiglipVisionConfig(
            hidden_size=128, intermediate_size=256, num_hidden_layers=4, num_attention_heads=4,
            image_size=64, patch_size=8, use_head=False,
        ),
        dinov2=Dinov2Config(
            hidden_size=128, num_hidden_layers=4, num_attention_heads=4, mlp_ratio=2, image_size=64,
            patch_size=8, use_mask_token=False,
        ),
        llm=Qwen2Config(
            vocab_size=len(VOCAB), hidden_size=256, intermediate_size=768, num_hidden_layers=4,
            num_attention_heads=4, num_key_value_heads=2, rope_theta=10000.0,
        ),
        num_views=1, image_size=64, history=16, compute_dtype="bfloat16", history_grad=False,
    ),
    train=TrainConfig(
        steps=8000, batch_size=128, qa_batch_size=0, lr=1e-3, warmup_steps=300, save_every=500, log_every=50
    ),
    data=DataConfig(steps=300, seed=1),
    dagger=DaggerConfig(rounds=10, worlds=512, buffer_rounds=10, beta_decay=0.7, noise=0.1),
)  # fmt: skip

_SMALL = RunConfig(
    name="small",
    model=ModelConfig(
        siglip=SiglipVisionConfig(image_size=224, patch_size=16, use_head=False),  # SigLIP-B/16 sizes
        dinov2=DINOV2_CONFIGS["dinov2-small"],
        dinov2_input=224,
        llm=dataclasses.replace(QWEN2_0_5B, vocab_size=len(VOCAB)),
        num_views=4, image_size=224, history=32, compute_dtype="bfloat16", remat=True,
    ),
    train=TrainConfig(
        steps=20_000, batch_size=32, qa_batch_size=32, lr=2e-4, warmup_steps=500, save_every=1000
    ),
    data=DataConfig(episodes=4096, worlds=512, shard_episodes=64),
)  # fmt: skip

_PAPER_7B = RunConfig(
    name="paper-7b",
    model=ModelConfig(
        siglip=dataclasses.replace(SIGLIP_CONFIGS["siglip-so400m-patch14-384"], use_head=False),
        dinov2=DINOV2_CONFIGS["dinov2-large"],  # native 518 (checkpoint-compatible), fed 224 px: 16 x 16 grid
        dinov2_input=224,
        llm=QWEN2_7B,
        num_views=4, image_size=224, history=32, tim_tokens=4, train_vision=False,
        compute_dtype="bfloat16", remat=True,
    ),
    train=TrainConfig(
        steps=62_500, batch_size=16, qa_batch_size=16, lr=2e-5, warmup_steps=1000, save_every=2000
    ),
    data=DataConfig(episodes=100_000, worlds=2048, shard_episodes=256),
)  # fmt: skip

CONFIGS: dict[str, RunConfig] = {c.name: c for c in (_TINY, _SCRATCH64, _SMALL, _PAPER_7B)}


def get_config(name: str, overrides: list[str] | tuple[str, ...] = ()) -> RunConfig:
    """The named config with dotted ``key=value`` overrides applied (see `override`)."""
    if name not in CONFIGS:
        raise ValueError(f"config: expected one of {sorted(CONFIGS)}, got {name!r}")
    cfg = CONFIGS[name]
    for item in overrides:
        cfg = override(cfg, item)
    return cfg


def from_json(saved: dict) -> RunConfig:
    """The `RunConfig` a run saved (``train.loop.config_json``: ``config.json`` / checkpoint meta).

    Starts from the named config the run was made from and puts back every saved field, so a field added
    since then keeps its default; a saved field the config does not have is an error naming it.
    """
    if not isinstance(saved, dict) or saved.get("name") not in CONFIGS:
        got = saved.get("name") if isinstance(saved, dict) else type(saved).__name__
        raise ValueError(f"config: expected a saved run config naming one of {sorted(CONFIGS)}, got {got!r}")

    def merge(obj, d: dict, where: str):
        fields = {f.name for f in dataclasses.fields(obj)}
        unknown = sorted(set(d) - fields)
        if unknown:
            raise ValueError(f"config: {where or 'the run config'} has no field(s) {unknown}")
        changes = {}
        for name, value in d.items():
            current, path = getattr(obj, name), f"{where}.{name}".lstrip(".")
            if dataclasses.is_dataclass(current):
                changes[name] = merge(current, value, path)
            elif isinstance(current, tuple):
                changes[name] = tuple(value)
            else:
                changes[name] = value
        return dataclasses.replace(obj, **changes)

    return merge(CONFIGS[saved["name"]], saved, "")
