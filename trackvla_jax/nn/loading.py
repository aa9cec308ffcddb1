"""Loading Hugging Face safetensors folders into Flax NNX modules through a declarative key map.

A backbone declares a list of `Rule`s, each naming one parameter of the NNX module (a path in its
state), the HF key it comes from (``{i}`` stands for the layer index of a scanned/stacked parameter), and
an optional reshape hook. `load_into` then

  1. checks every rule against the file headers (missing keys, unexpected keys, shapes after the hook,
     via ``jax.eval_shape`` so nothing is read) and raises one `KeyMismatchError` listing every problem;
  2. reads one parameter at a time from memory-mapped files, casts it, and places it on the device, so the
     peak host memory is one parameter, never a second copy of the model.

Files are read with the ``safetensors`` library (memory-mapped, one tensor at a time); a truncated or
corrupt file fails on opening with a `CheckpointError` naming it, not with a crash later.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
from flax import nnx
from safetensors import SafetensorError, safe_open
from safetensors.numpy import save_file

__all__ = [
    "CheckpointError",
    "KeyMismatchError",
    "Rule",
    "SafetensorsFolder",
    "load_into",
    "read_config",
    "transpose",
    "write_safetensors",
]

_DTYPES: dict[str, np.dtype] = {
    "F64": np.dtype(np.float64),
    "F32": np.dtype(np.float32),
    "F16": np.dtype(np.float16),
    "BF16": np.dtype(ml_dtypes.bfloat16),
    "I64": np.dtype(np.int64),
    "I32": np.dtype(np.int32),
    "I16": np.dtype(np.int16),
    "I8": np.dtype(np.int8),
    "U8": np.dtype(np.uint8),
    "BOOL": np.dtype(np.bool_),
}
_NAMES = {v: k for k, v in _DTYPES.items()}


class CheckpointError(ValueError):
    """A checkpoint folder or file that cannot be read (absent, truncated, corrupt header)."""


class KeyMismatchError(ValueError):
    """The checkpoint's keys or shapes do not match the module; the message lists every problem."""

    def __init__(self, missing: Sequence[str], unexpected: Sequence[str], misshaped: Sequence[str]):
        self.missing, self.unexpected, self.misshaped = list(missing), list(unexpected), list(misshaped)
        parts = []
        for title, items in (("missing", missing), ("unexpected", unexpected), ("mis-shaped", misshaped)):
            if items:
                parts.append(f"{len(items)} {title} key(s):\n  " + "\n  ".join(items))
        super().__init__("checkpoint does not match the module\n" + "\n".join(parts))


@dataclasses.dataclass(frozen=True)
class _TensorInfo:
    file: Path
    key: str  # the key in the file (before `strip_prefixes`)
    dtype: np.dtype
    shape: tuple[int, ...]


def _open(file: Path):
    try:
        return safe_open(str(file), framework="numpy")
    except SafetensorError as e:
        raise CheckpointError(f"{file}: truncated or corrupt safetensors file ({e})") from e


def _read_header(handle, file: Path) -> dict[str, _TensorInfo]:
    out: dict[str, _TensorInfo] = {}
    for key in handle.keys():
        info = handle.get_slice(key)
        name = info.get_dtype()
        if name not in _DTYPES:
            raise CheckpointError(
                f"{file}: tensor {key!r} has dtype {name}, expected one of {sorted(_DTYPES)}"
            )
        out[key] = _TensorInfo(file, key, _DTYPES[name], tuple(int(d) for d in info.get_shape()))
    return out


class SafetensorsFolder:
    """Memory-mapped read access to a HF folder's tensors (single file, or sharded with an index).

    Args:
      path: a folder with ``model.safetensors`` or ``model.safetensors.index.json`` (+ shards), or the
        path of one ``.safetensors`` file.
      strip_prefixes: key prefixes removed when present (e.g. ``("vision_model.",)``), so checkpoints saved
        from a sub-module and from the full model load alike.
    """

    def __init__(self, path: str | os.PathLike, strip_prefixes: Sequence[str] = ()):
        path = Path(path)
        if not path.exists():
            raise CheckpointError(f"path: {path} does not exist")
        if path.is_file():
            files = [path]
        elif (path / "model.safetensors.index.json").exists():
            index_file = path / "model.safetensors.index.json"
            try:
                weight_map = json.loads(index_file.read_text())["weight_map"]
            except (json.JSONDecodeError, KeyError, TypeError) as e:
                raise CheckpointError(f"{index_file}: corrupt index ({e})") from e
            files = [path / f for f in sorted(set(weight_map.values()))]
            absent = [str(f) for f in files if not f.exists()]
            if absent:
                raise CheckpointError(f"{index_file}: shard file(s) missing: {', '.join(absent)}")
        elif (path / "model.safetensors").exists():
            files = [path / "model.safetensors"]
        else:
            raise CheckpointError(
                f"path: {path} has neither model.safetensors nor model.safetensors.index.json"
            )
        self.path = path
        self.tensors: dict[str, _TensorInfo] = {}
        self._handles = {f: _open(f) for f in files}
        for f, handle in self._handles.items():
            for key, info in _read_header(handle, f).items():
                for prefix in strip_prefixes:
                    if key.startswith(prefix):
                        key = key[len(prefix) :]
                        break
                if key in self.tensors:
                    raise CheckpointError(f"{f}: tensor {key!r} appears twice in the folder")
                self.tensors[key] = info

    def keys(self) -> set[str]:
        return set(self.tensors)

    def __contains__(self, key: str) -> bool:
        return key in self.tensors

    def shape(self, key: str) -> tuple[int, ...]:
        return self.tensors[key].shape

    def dtype(self, key: str) -> np.dtype:
        return self.tensors[key].dtype

    def get(self, key: str) -> np.ndarray:
        """One tensor, read from its memory-mapped file."""
        info = self.tensors[key]
        return self._handles[info.file].get_tensor(info.key)


def read_config(path: str | os.PathLike) -> dict:
    """The ``config.json`` of a HF folder, as a dict."""
    file = Path(path) / "config.json"
    if not file.exists():
        raise CheckpointError(f"path: {path} has no config.json")
    try:
        return json.loads(file.read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{file}: corrupt JSON ({e})") from e


Hook = Callable[[jax.Array], jax.Array]


@dataclasses.dataclass(frozen=True)
class Rule:
    """One entry of a declarative key map.

    Attributes:
      target: path of the parameter in the module's NNX state, dotted (``"layers.attn.q.kernel"``).
      source: HF key; ``{i}`` marks a stacked parameter whose leading axis is the layer index. A tuple of
        keys fills one fused parameter: each tensor goes through ``hook``, then they are concatenated
        along ``concat_axis`` in the order given (e.g. q, k and v projections into one kernel).
      hook: reshape/transpose applied to the HF tensor (written with array methods or ``jnp`` so that it
        also runs under ``jax.eval_shape`` for the dry shape check).
      optional: a missing source key is not an error (the target keeps its initial value).
      concat_axis: the axis (of the hooked tensors) along which a tuple of sources is joined.
    """

    target: str
    source: str | tuple[str, ...]
    hook: Hook | None = None
    optional: bool = False
    concat_axis: int = -1

    @property
    def parts(self) -> tuple[str, ...]:
        return (self.source,) if isinstance(self.source, str) else tuple(self.source)

    @property
    def stacked(self) -> bool:
        return any("{i}" in s for s in self.parts)

    def keys(self, n_layers: int) -> list[tuple[str, ...]]:
        """The checkpoint keys of each layer (one entry when not stacked), each a tuple of parts."""
        if not self.stacked:
            return [self.parts]
        return [tuple(s.format(i=i) for s in self.parts) for i in range(n_layers)]

    def join(self, xs: Sequence[jax.Array]) -> jax.Array:
        """The target's value (one layer of it, when stacked) from the tensors of its parts, in order."""
        if self.hook:
            xs = [self.hook(x) for x in xs]
        if len(xs) == 1:
            return xs[0]
        host = all(isinstance(x, np.ndarray) for x in xs)  # read from disk: join on the host
        return (np if host else jnp).concatenate(xs, axis=self.concat_axis)


def transpose(x):
    """Hook: torch Linear [out, in] -> Flax kernel [in, out]."""
    return x.T


def _path_str(path: tuple) -> str:
    return ".".join(str(p) for p in path)


def _flat_params(module: nnx.Module) -> dict[str, nnx.Variable]:
    return {_path_str(path): var for path, var in nnx.to_flat_state(nnx.state(module, nnx.Param))}


def _check_rules(module, params: dict, reader: SafetensorsFolder, rules: list[Rule]):
    """The dry check of `load_into` (headers only): (missing keys and uncovered parameters, mis-shaped or
    mistyped entries, the plan [(rule, per-layer keys)], the checkpoint keys the rules consume)."""
    missing, misshaped, plan = [], [], []
    consumed: set[str] = set()
    covered: set[str] = set()
    for rule in rules:
        if rule.target not in params:
            raise ValueError(f"rules: target {rule.target!r} is not a parameter of {type(module).__name__}")
        covered.add(rule.target)
        want = tuple(params[rule.target].get_value().shape)
        per_layer = want[1:] if rule.stacked else want
        layers = rule.keys(want[0] if rule.stacked else 1)
        absent = [k for keys in layers for k in keys if k not in reader]
        if absent:
            abstract = isinstance(params[rule.target].get_value(), jax.ShapeDtypeStruct)
            if not rule.optional or abstract:
                # an abstract parameter has no initial value to fall back on
                missing.extend(absent)
            if len(absent) == sum(len(keys) for keys in layers):
                continue
        for keys in layers:
            if any(k not in reader for k in keys):
                consumed.update(k for k in keys if k in reader)  # expected, only their sibling is missing
                continue
            specs = [jax.ShapeDtypeStruct(reader.shape(k), reader.dtype(k)) for k in keys]
            if jnp.issubdtype(params[rule.target].get_value().dtype, jnp.inexact):
                misshaped.extend(  # an integer or boolean tensor is not a weight: never cast it silently
                    f"{k}: dtype {sp.dtype}, expected a floating-point tensor for {rule.target}"
                    for k, sp in zip(keys, specs, strict=True)
                    if not jnp.issubdtype(sp.dtype, jnp.inexact)
                )
            try:
                got = tuple(jax.eval_shape(lambda *xs, r=rule: r.join(xs), *specs).shape)
            except (TypeError, ValueError) as e:  # parts that cannot be joined
                got = f"not joinable ({str(e).splitlines()[0][:80]})"
            if got != per_layer:
                shapes = ", ".join(f"{k}: {sp.shape}" for k, sp in zip(keys, specs, strict=True))
                misshaped.append(f"{shapes} -> {got}, expected {per_layer} for {rule.target}")
            consumed.update(keys)
        plan.append((rule, layers))
    uncovered = [
        f"(module parameter {t} has no rule)"
        for t, v in params.items()
        if t not in covered and isinstance(v.get_value(), jax.ShapeDtypeStruct)
    ]
    return sorted(missing) + uncovered, misshaped, plan, consumed


def load_into(
    module: nnx.Module,
    reader: SafetensorsFolder,
    rules: Iterable[Rule],
    dtype=jnp.float32,
    ignore: Sequence[str] = (),
) -> nnx.Module:
    """Fill ``module``'s parameters from ``reader`` following ``rules``; returns the module.

    Args:
      module: the NNX module (concrete, or abstract from ``nnx.eval_shape``: then every parameter must be
        covered by a non-optional rule or already concrete).
      reader: the opened checkpoint.
      rules: the key map.
      dtype: parameter dtype after loading.
      ignore: regular expressions of checkpoint keys that are expected and skipped (buffers such as
        ``rotary_emb.inv_freq`` or ``position_ids``).
    Raises:
      KeyMismatchError listing all missing, unexpected and mis-shaped keys, and integer or boolean tensors
      where a floating-point parameter belongs (nothing is loaded then).
    """
    params = _flat_params(module)
    missing, misshaped, plan, consumed = _check_rules(module, params, reader, list(rules))
    patterns = [re.compile(p) for p in ignore]
    unexpected = sorted(k for k in reader.keys() - consumed if not any(p.search(k) for p in patterns))
    if missing or unexpected or misshaped:
        raise KeyMismatchError(missing, unexpected, misshaped)

    np_dtype = np.dtype(jnp.dtype(dtype))
    for rule, layers in plan:
        var = params[rule.target]
        shape = tuple(var.get_value().shape)
        buf = np.empty(shape, np_dtype) if rule.stacked else None
        present = [all(k in reader for k in keys) for keys in layers]
        for i, keys in enumerate(layers):
            if not present[i]:
                continue
            x = np.asarray(rule.join([reader.get(k) for k in keys])).astype(np_dtype, copy=False)
            if rule.stacked:
                buf[i] = x
            else:
                buf = x
        if rule.stacked and not all(present):
            # optional stacked rule partly present: keep the initial values of the absent layers
            init = np.asarray(var.get_value()).astype(np_dtype)
            for i, ok in enumerate(present):
                if not ok:
                    buf[i] = init[i]
        var.set_value(jax.device_put(np.ascontiguousarray(buf)))
        del buf
    return module


def write_safetensors(
    path: str | os.PathLike, tensors: Mapping[str, np.ndarray], metadata: dict | None = None
):
    """Write ``tensors`` as one safetensors file, atomically (temp file + rename). For tests and exports."""
    path = Path(path)
    arrays = {}
    for key in sorted(tensors):
        arr = np.ascontiguousarray(np.asarray(tensors[key]))
        if arr.dtype not in _NAMES:
            raise ValueError(f"tensors[{key!r}]: dtype {arr.dtype} has no safetensors name")
        arrays[key] = arr
    tmp = path.with_name(path.name + ".tmp")
    save_file(arrays, str(tmp), metadata=metadata or {"format": "np"})
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)
