"""Data + FSDP sharding over a device mesh, by parameter name (MaxText-style logical axes).

    mesh = make_mesh(data=-1, fsdp=8)                       # all devices: 1 x 8 (or e.g. 4 x 2)
    state = shard_tree(state, train_state_shardings(state, mesh))
    train_step = trackvla_jax.train.step.sharded_train_step(run_cfg, mesh, state)  # state donated
    states = shard_tree(states, worlds_sharding(mesh, states))  # evaluation: worlds over all devices

Mesh axes: ``data`` (pure data parallelism: parameters replicated along it) and ``fsdp`` (fully sharded data
parallelism: the batch is split over it too, and every large parameter is split along one dimension). Each
parameter gets logical axis names from `PARAM_RULES` (first matching regex on its path, e.g.
``llm/layers/qkv_kernel`` -> ``("layers", "embed", "heads")``), and `LOGICAL_RULES` maps logical names to mesh
axes (``embed`` -> ``fsdp``; ``batch`` -> ``("data", "fsdp")``). A dimension whose size does not divide by its
mesh axis stays replicated. Optimizer moments follow their parameter (same path suffix and shape). XLA's
SPMD partitioner inserts the all-gathers and reduce-scatters; nothing here is hand-written communication.
Activations get one hint: `constrain_batch` keeps axis 0 of each layer's input split over the batch axes
while a mesh is set (`jax.set_mesh`, as `train.step.sharded_train_step` does); without it the partitioner
follows the sharded kernels instead, gathers the batch and runs every device on all of it.

Several hosts: call `initialize_distributed` first (flags from the CLI, or SLURM / Kubernetes environment
detection by ``jax.distributed.initialize``); the mesh then spans every process's devices.
"""

from __future__ import annotations

import logging
import math
import re
from collections.abc import Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

__all__ = [
    "LOGICAL_RULES",
    "MESH_AXES",
    "PARAM_RULES",
    "batch_sharding",
    "constrain_batch",
    "initialize_distributed",
    "logical_axes",
    "make_mesh",
    "param_shardings",
    "shard_tree",
    "train_state_shardings",
    "worlds_sharding",
]

log = logging.getLogger(__name__)

MESH_AXES = ("data", "fsdp")

#: logical axis -> mesh axis (or axes, or None = replicated)
LOGICAL_RULES: dict[str, str | tuple[str, ...] | None] = {
    "batch": ("data", "fsdp"),
    "embed": "fsdp",
    "vocab": None,
    "heads": None,
    "mlp": None,
    "layers": None,
    "channels": None,
}

#: (regex on the "/"-joined parameter path, logical axes of its dimensions); first match wins
PARAM_RULES: tuple[tuple[str, tuple[str, ...]], ...] = (
    (r"llm/(embed_tokens|lm_head)$", ("vocab", "embed")),
    (r"llm/layers/qkv_kernel$", ("layers", "embed", "heads")),
    (r"llm/layers/o_kernel$", ("layers", "heads", "embed")),
    (r"llm/layers/gate_up_kernel$", ("layers", "embed", "mlp")),
    (r"llm/layers/down_kernel$", ("layers", "mlp", "embed")),
    # fp8-stored kernels' per-output-channel scales (`nn.fp8`) follow their kernel's output axis
    (r"llm/layers/qkv_scale$", ("layers", "heads")),
    (r"llm/layers/(o|down)_scale$", ("layers", "embed")),
    (r"llm/layers/gate_up_scale$", ("layers", "mlp")),
    (r"(siglip|dinov2)/layers/(attn/(q|k|v)|mlp/(fc1|w1|w2|weights_in))/kernel$", ("layers", "embed", "mlp")),
    (r"(siglip|dinov2)/layers/(attn/o|mlp/(fc2|w3|weights_out))/kernel$", ("layers", "mlp", "embed")),
    (r"projector/fc1/kernel$", ("channels", "embed")),
    (r"projector/fc2/kernel$", ("mlp", "embed")),
    (r"action_head/fc[12]/kernel$", ("embed", "mlp")),
)


def make_mesh(data: int = -1, fsdp: int = 1, devices: Sequence | None = None) -> Mesh:
    """A ``(data, fsdp)`` mesh over ``devices`` (default: all, across processes). -1 = what is left."""
    devices = list(jax.devices() if devices is None else devices)
    n = len(devices)
    sizes = [data, fsdp]
    if sizes.count(-1) > 1 or any(s == 0 or s < -1 for s in sizes):
        raise ValueError(f"mesh: expected positive sizes with at most one -1, got data={data}, fsdp={fsdp}")
    known = math.prod(s for s in sizes if s != -1)
    if -1 in sizes:
        if n % known:
            raise ValueError(f"mesh: {n} devices do not split into groups of {known}")
        sizes[sizes.index(-1)] = n // known
    if math.prod(sizes) != n:
        raise ValueError(f"mesh: data x fsdp = {sizes[0]} x {sizes[1]} != {n} devices")
    return Mesh(np.asarray(devices, dtype=object).reshape(sizes), MESH_AXES)


def _path_str(path) -> str:
    parts = []
    for k in path:
        for attr in ("key", "name", "idx"):
            if hasattr(k, attr):
                parts.append(str(getattr(k, attr)))
                break
        else:
            parts.append(str(k))
    if parts and parts[-1] == "value":  # an NNX Variable's payload
        parts = parts[:-1]
    return "/".join(parts)


def logical_axes(path: str, ndim: int) -> tuple[str | None, ...]:
    """Logical axis names of the parameter at ``path`` (``None`` per dimension when no rule matches)."""
    for pattern, axes in PARAM_RULES:
        if re.search(pattern, path) and len(axes) == ndim:
            return axes
    return (None,) * ndim


def _spec(mesh: Mesh, shape: tuple[int, ...], axes: tuple[str | None, ...]) -> PartitionSpec:
    out, used = [], set()
    for size, name in zip(shape, axes, strict=True):
        mesh_axes = LOGICAL_RULES.get(name) if name is not None else None
        if mesh_axes is None:
            out.append(None)
            continue
        group = (mesh_axes,) if isinstance(mesh_axes, str) else tuple(mesh_axes)
        group = tuple(a for a in group if a not in used and mesh.shape[a] > 1)
        width = math.prod(mesh.shape[a] for a in group)
        if not group or size % width:
            out.append(None)
            continue
        used.update(group)
        out.append(group[0] if len(group) == 1 else group)
    return PartitionSpec(*out)


def param_shardings(params, mesh: Mesh):
    """`NamedSharding` per parameter leaf (same tree as ``params``; arrays or ShapeDtypeStructs)."""

    def one(path, leaf):
        shape = tuple(np.shape(leaf))
        return NamedSharding(mesh, _spec(mesh, shape, logical_axes(_path_str(path), len(shape))))

    return jax.tree_util.tree_map_with_path(one, params)


def train_state_shardings(state, mesh: Mesh):
    """Shardings of a whole `TrainState`: params by rule, optimizer leaves like the parameter they track.

    An optimizer leaf follows the parameter whose path is a suffix of its own and whose shape it shares
    (Adam's mu / nu); every other leaf (counts, the step) is replicated.
    """
    by_path = {}
    for path, leaf in jax.tree_util.tree_leaves_with_path(state.params):
        p = _path_str(path)
        by_path[p] = _spec(mesh, tuple(np.shape(leaf)), logical_axes(p, np.ndim(leaf)))
    replicated = NamedSharding(mesh, PartitionSpec())

    def opt_leaf(path, leaf):
        p = _path_str(path)
        for param_path, spec in by_path.items():
            if p.endswith(param_path) and len(spec) <= np.ndim(leaf):
                return NamedSharding(mesh, spec)
        return replicated

    return state.replace(
        params=param_shardings(state.params, mesh),
        opt_state=jax.tree_util.tree_map_with_path(opt_leaf, state.opt_state),
        step=replicated,
    )


def batch_sharding(mesh: Mesh, tree):
    """Shardings splitting axis 0 of every leaf of ``tree`` (a batch) over ``data`` x ``fsdp``."""
    width = mesh.shape["data"] * mesh.shape["fsdp"]

    def one(leaf):
        if np.ndim(leaf) == 0 or np.shape(leaf)[0] % width:
            raise ValueError(
                f"batch: leading axis {np.shape(leaf)[:1]} does not split over {width} devices "
                f"(data x fsdp); use a batch size that is a multiple of {width}"
            )
        return NamedSharding(mesh, PartitionSpec(("data", "fsdp")))

    return jax.tree.map(one, tree)


def constrain_batch(x: jax.Array) -> jax.Array:
    """``x`` [B, ...] with axis 0 constrained to the ``batch`` mesh axes of the mesh set by `jax.set_mesh`
    (inside a jitted function); unchanged without such a mesh or when B does not split over it."""
    mesh = jax.sharding.get_abstract_mesh()
    if mesh.empty or not set(MESH_AXES) <= set(mesh.axis_names):
        return x
    spec = _spec(mesh, tuple(x.shape[:1]), ("batch",))
    if spec == PartitionSpec(None):
        return x
    return jax.lax.with_sharding_constraint(x, PartitionSpec(*spec, *(None,) * (x.ndim - 1)))


def worlds_sharding(mesh: Mesh, tree):
    """Shardings for a batch of simulator worlds (axis 0 over all devices), e.g. `evaluate.episode_bank`."""
    return batch_sharding(mesh, tree)


def shard_tree(tree, shardings):
    """``jax.device_put`` every leaf onto its sharding (works across processes for global arrays)."""
    return jax.device_put(tree, shardings)


def initialize_distributed(
    coordinator_address: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    local_device_ids: Sequence[int] | None = None,
) -> None:
    """Join a multi-host job (``jax.distributed.initialize``); with no arguments JAX reads the cluster's
    environment (SLURM, Open MPI, Kubernetes via its own detectors). Call before anything touches devices."""
    kwargs = {
        k: v
        for k, v in {
            "coordinator_address": coordinator_address,
            "num_processes": num_processes,
            "process_id": process_id,
            "local_device_ids": local_device_ids,
        }.items()
        if v is not None
    }
    jax.distributed.initialize(**kwargs)
    log.info(
        "process %d of %d: %d local / %d global devices",
        jax.process_index(), jax.process_count(), jax.local_device_count(), jax.device_count(),
    )  # fmt: skip
