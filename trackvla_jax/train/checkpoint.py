"""Checkpoints of the training state, and parameter exports for inference, stored with orbax.

A training state is any pytree of arrays, for example ``{"params": nnx.State, "opt_state": optax state,
"step": int32 [], "rng": jax.random.key_data(key)}``. `Checkpointer` keeps one directory per saved step,
``<directory>/<step>/``, holding three orbax items:

* ``state``: the pytree itself (orbax ``StandardSave``);
* ``meta``: a JSON dict chosen by the caller (the config, the data cursor, ...);
* ``layout``: a JSON list of every leaf's key path, shape and dtype, written by this module. `restore` checks
  a target against it, so a mismatch names the first disagreeing leaf instead of failing deep in orbax,
  and a step directory only counts as a checkpoint when its layout can be read.

Crash safety: orbax writes a step into ``<step>.orbax-checkpoint-tmp-<n>/`` and renames it to ``<step>/``
only once every item is on disk, so a save that dies midway leaves a temporary directory that is never
listed as a step (opening a `Checkpointer` on the directory deletes such leftovers). A directory that is
named like a step but misses one of the three items (say a copy that was cut short) is skipped with a
warning, and replaced when that step is saved again.

`export_params` / `load_params` write and read a parameters-only orbax checkpoint for inference (items
``params``, ``meta`` and ``layout``), also through a temporary directory and a rename.

Restoring onto a target: pass an abstract pytree of ``jax.ShapeDtypeStruct`` (``jax.eval_shape``,
``nnx.eval_shape``) or a concrete example. The result then has the target's pytree structure (named tuples
of optax states and ``nnx.State`` included), its dtypes (orbax casts when the stored dtype differs) and its
shardings; a ``ShapeDtypeStruct`` without a sharding is placed on the first local device. Concrete numpy
leaves come back as numpy arrays, Python scalars as Python scalars. Without a target the stored tree comes
back as orbax rebuilds it: nested dicts and lists, named tuples turned into dicts and empty nodes into
``None``.
"""

from __future__ import annotations

import json
import operator
import os
import shutil
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from trackvla_jax._checks import check_positive_int

__all__ = ["Checkpointer", "export_params", "load_export_meta", "load_params"]

_STEP_ITEMS = ("state", "meta", "layout")
_EXPORT_ITEMS = ("params", "meta", "layout")
_LAYOUT_FORMAT = "trackvla_jax.train.checkpoint/1"

# (key path, shape, dtype name) of one leaf.
_Leaf = tuple[str, tuple[int, ...], str]


# ---------------------------------------------------------------------------------------------------------
# argument checks and pytree descriptions


def _as_path(name: str, value) -> Path:
    if not isinstance(value, str | os.PathLike):
        raise TypeError(f"{name}: expected a str or os.PathLike path, got {type(value).__name__}")
    text = os.fspath(value)
    if not isinstance(text, str) or not text:
        raise ValueError(f"{name}: expected a non-empty text path, got {value!r}")
    return Path(text).expanduser().resolve()


def _as_step(name: str, value) -> int:
    if isinstance(value, bool):
        raise TypeError(f"{name}: expected a non-negative int, got {value!r}")
    try:
        step = operator.index(value)
    except TypeError:
        raise TypeError(
            f"{name}: expected a non-negative int, got {type(value).__name__} {value!r}"
        ) from None
    if step < 0:
        raise ValueError(f"{name}: expected a non-negative int, got {step}")
    return step


def _as_json_meta(name: str, meta) -> dict:
    """`meta` as it will read back: JSON-encoded and decoded once (tuples become lists, int keys strings)."""
    if meta is None:
        return {}
    if not isinstance(meta, Mapping):
        raise TypeError(
            f"{name}: expected a dict of JSON-serialisable values or None, got {type(meta).__name__}"
        )
    try:
        text = json.dumps(dict(meta))
    except (TypeError, ValueError) as err:
        raise TypeError(f"{name}: expected a dict of JSON-serialisable values ({err})") from None
    return json.loads(text)


def _describe(name: str, tree) -> list[_Leaf]:
    """Key path, shape and dtype of every leaf; rejects leaves orbax cannot store as arrays."""
    described = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        key = jax.tree_util.keystr(path) or "<root>"
        if isinstance(leaf, jax.core.Tracer):
            raise TypeError(
                f"{name}: the leaf at {key} is a traced value; save and restore outside jit/grad/vmap"
            )
        if isinstance(leaf, jax.Array | np.ndarray | np.generic | jax.ShapeDtypeStruct):
            described.append((key, tuple(int(d) for d in leaf.shape), str(leaf.dtype)))
        elif isinstance(leaf, bool | int | float | complex):
            described.append((key, (), type(leaf).__name__))
        else:
            raise TypeError(
                f"{name}: the leaf at {key} is a {type(leaf).__name__}; expected jax/numpy arrays, "
                "jax.ShapeDtypeStruct or Python numbers"
            )
    return described


def _layout_json(leaves: list[_Leaf]) -> dict:
    return {"format": _LAYOUT_FORMAT, "leaves": [[key, list(shape), dtype] for key, shape, dtype in leaves]}


def _parse_layout(raw, where: str) -> dict[str, tuple[tuple[int, ...], str]]:
    if not isinstance(raw, Mapping) or raw.get("format") != _LAYOUT_FORMAT or "leaves" not in raw:
        raise ValueError(f"{where}: the layout item was not written by trackvla_jax.train.checkpoint")
    return {key: (tuple(shape), dtype) for key, shape, dtype in raw["leaves"]}


def _check_against_layout(
    name: str, target: list[_Leaf], saved: dict[str, tuple[tuple[int, ...], str]], where: str
) -> None:
    """Raise on the first leaf where `target` and the stored layout disagree in key path or shape."""
    seen = set()
    for key, shape, _ in target:
        if key not in saved:
            preview = ", ".join(list(saved)[:3]) or "nothing"
            raise ValueError(
                f"{name}: the target has a leaf at {key} that the checkpoint {where} does not hold "
                f"(its first leaves: {preview})"
            )
        stored_shape = saved[key][0]
        if stored_shape != shape:
            raise ValueError(
                f"{name}: the leaf at {key} has shape {shape} in the target but {stored_shape} in the "
                f"checkpoint {where}"
            )
        seen.add(key)
    extra = [key for key in saved if key not in seen]
    if extra:
        more = f" (and {len(extra) - 1} more)" if len(extra) > 1 else ""
        raise ValueError(
            f"{name}: the checkpoint {where} holds a leaf at {extra[0]}{more} that the target lacks"
        )


def _abstract_target(target):
    """The target as orbax restores onto it: jax arrays become ShapeDtypeStructs with their sharding."""
    device_sharding = None

    def convert(leaf):
        nonlocal device_sharding
        if isinstance(leaf, jax.ShapeDtypeStruct):
            if leaf.sharding is not None:
                return leaf
            if device_sharding is None:
                device_sharding = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
            return jax.ShapeDtypeStruct(
                leaf.shape, leaf.dtype, sharding=device_sharding, weak_type=leaf.weak_type
            )
        if isinstance(leaf, jax.Array):
            return jax.ShapeDtypeStruct(leaf.shape, leaf.dtype, sharding=leaf.sharding)
        if isinstance(leaf, np.generic):
            return np.asarray(leaf)
        return leaf

    return jax.tree.map(convert, target)


def _restore_args(name: str, target, saved_layout, where: str):
    if target is None:
        return ocp.args.StandardRestore()
    _check_against_layout(name, _describe(name, target), saved_layout, where)
    return ocp.args.StandardRestore(_abstract_target(target))


def _save_args(tree_name: str, item: str, tree, meta) -> ocp.args.Composite:
    leaves = _describe(tree_name, tree)
    if not leaves:
        raise ValueError(f"{tree_name}: expected a pytree with at least one array leaf, got none")
    items = {item: ocp.args.StandardSave(tree), "meta": ocp.args.JsonSave(meta)}
    items["layout"] = ocp.args.JsonSave(_layout_json(leaves))
    return ocp.args.Composite(**items)


# ---------------------------------------------------------------------------------------------------------
# training checkpoints


class Checkpointer:
    """Periodic, crash-safe checkpoints of a training state pytree plus a JSON `meta` dict.

    Wraps ``orbax.checkpoint.CheckpointManager``: `maybe_save` writes every `save_every` steps, the newest
    `max_to_keep` steps are kept (``None`` keeps all) and `restore` reads the latest complete step. Saving
    is synchronous by default: when `save` returns the step is on disk. With ``asynchronous=True`` orbax
    copies the arrays to host memory, returns, and writes in a background thread; `wait` (and `close`,
    `restore` and the next `save`) block until that write is done.

    The steps listed are those found when the directory was opened plus those saved since; steps written
    by another process later are not seen. Use as a context manager, or call `close` when done.
    """

    def __init__(
        self, directory, save_every: int, max_to_keep: int | None = 3, *, asynchronous: bool = False
    ):
        self._directory = _as_path("directory", directory)
        self._save_every = check_positive_int("save_every", save_every)
        self._max_to_keep = None if max_to_keep is None else check_positive_int("max_to_keep", max_to_keep)
        if not isinstance(asynchronous, bool):
            raise TypeError(f"asynchronous: expected a bool, got {type(asynchronous).__name__}")
        if self._directory.exists() and not self._directory.is_dir():
            raise NotADirectoryError(f"directory: expected a directory, but {self._directory} is a file")
        self._asynchronous = asynchronous
        options = ocp.CheckpointManagerOptions(
            max_to_keep=self._max_to_keep,
            create=True,
            cleanup_tmp_directories=True,
            enable_async_checkpointing=asynchronous,
        )
        self._manager = ocp.CheckpointManager(self._directory, options=options, item_names=_STEP_ITEMS)
        self._complete: set[int] = set()
        self._warned: set[int] = set()
        self._in_flight: int | None = None
        self._closed = False

    # -- properties ------------------------------------------------------------------------------------

    @property
    def directory(self) -> Path:
        """The absolute checkpoint directory."""
        return self._directory

    @property
    def save_every(self) -> int:
        """`maybe_save` writes when ``step % save_every == 0``."""
        return self._save_every

    @property
    def max_to_keep(self) -> int | None:
        """How many of the newest steps are kept (``None``: all)."""
        return self._max_to_keep

    def __repr__(self) -> str:
        return (
            f"Checkpointer({str(self._directory)!r}, save_every={self._save_every}, "
            f"max_to_keep={self._max_to_keep}, asynchronous={self._asynchronous})"
        )

    # -- step bookkeeping ------------------------------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"Checkpointer for {self._directory} is closed")

    def _where(self, step: int) -> str:
        return f"{self._directory / str(step)}"

    def _read_layout(self, step: int) -> dict[str, tuple[tuple[int, ...], str]]:
        raw = self._manager.restore(step, args=ocp.args.Composite(layout=ocp.args.JsonRestore()))["layout"]
        return _parse_layout(raw, self._where(step))

    def _is_complete(self, step: int) -> bool:
        if step in self._complete:
            return True
        step_dir = self._directory / str(step)
        if step == self._in_flight and not step_dir.exists():
            return False  # an asynchronous save still writing into its temporary directory
        missing = [item for item in _STEP_ITEMS if not (step_dir / item).is_dir()]
        reason = f"missing {', '.join(missing)}" if missing else ""
        if not missing:
            try:
                self._read_layout(step)
            except Exception as err:  # any unreadable layout means the directory is not a checkpoint
                reason = f"unreadable layout ({type(err).__name__}: {err})"
        if reason:
            if step not in self._warned:
                self._warned.add(step)
                warnings.warn(
                    f"Checkpointer: skipping incomplete checkpoint directory {step_dir} ({reason})",
                    RuntimeWarning,
                    stacklevel=3,
                )
            return False
        self._complete.add(step)
        return True

    def all_steps(self) -> list[int]:
        """Steps with a complete checkpoint, ascending."""
        self._check_open()
        known = set(self._manager.all_steps())
        self._complete &= known
        return [step for step in sorted(known) if self._is_complete(step)]

    def latest_step(self) -> int | None:
        """The newest step with a complete checkpoint, or ``None`` when there is none."""
        steps = self.all_steps()
        return steps[-1] if steps else None

    def should_save(self, step: int) -> bool:
        """Whether `maybe_save` writes at `step` (``step % save_every == 0``)."""
        return _as_step("step", step) % self._save_every == 0

    # -- saving ----------------------------------------------------------------------------------------

    def maybe_save(self, step: int, state, meta: dict | None = None, *, force: bool = False) -> bool:
        """Save when ``step % save_every == 0`` or `force`; returns whether a checkpoint was written.

        A step that already has a complete checkpoint is left alone (returns ``False``), so a loop that
        resumes at a saved step does not fail.
        """
        self._check_open()
        step = _as_step("step", step)
        if not isinstance(force, bool):
            raise TypeError(f"force: expected a bool, got {type(force).__name__}")
        if not (force or step % self._save_every == 0):
            return False
        self.wait()
        if step in self._manager.all_steps() and self._is_complete(step):
            return False
        self.save(step, state, meta)
        return True

    def save(self, step: int, state, meta: dict | None = None) -> None:
        """Write `state` (a pytree of arrays) and `meta` (a JSON dict) as checkpoint `step`.

        Raises ``FileExistsError`` if `step` already has a complete checkpoint (checkpoints are never
        overwritten); an incomplete directory of that step is replaced. After the save only the newest
        `max_to_keep` steps remain, so saving a step older than those deletes it again right away.
        """
        self._check_open()
        step = _as_step("step", step)
        meta = _as_json_meta("meta", meta)
        args = _save_args("state", "state", state, meta)
        self.wait()
        if step in self._manager.all_steps():
            if self._is_complete(step):
                raise FileExistsError(
                    f"step: a checkpoint for step {step} already exists at {self._where(step)}; "
                    "checkpoints are never overwritten"
                )
            warnings.warn(
                f"Checkpointer: replacing the incomplete checkpoint directory {self._where(step)}",
                RuntimeWarning,
                stacklevel=2,
            )
            self._manager.delete(step)
        elif (self._directory / str(step)).exists():
            raise FileExistsError(
                f"step: {self._where(step)} appeared after this Checkpointer opened {self._directory} "
                "(another process writing there?); refusing to overwrite it"
            )
        if not self._manager.save(step, args=args, force=True):
            raise RuntimeError(f"orbax declined to save step {step} in {self._directory}")
        if self._asynchronous:
            self._in_flight = step

    # -- restoring -------------------------------------------------------------------------------------

    def restore(self, step: int | None = None, target=None) -> tuple[Any, dict]:
        """Read checkpoint `step` (default: the latest complete one); returns ``(state, meta)``.

        `target` is an abstract pytree (``jax.ShapeDtypeStruct`` leaves, e.g. from ``jax.eval_shape``) or a
        concrete example; the restored state then has its structure, dtypes and shardings (see the module
        docstring). Its key paths and shapes must match the stored tree; the first difference is named in
        a ``ValueError``. Raises ``FileNotFoundError`` when there is no (such) complete checkpoint.
        """
        self._check_open()
        self.wait()
        steps = self.all_steps()
        if step is None:
            if not steps:
                raise FileNotFoundError(f"restore: no complete checkpoint in {self._directory}")
            step = steps[-1]
        else:
            step = _as_step("step", step)
            if step not in steps:
                raise FileNotFoundError(
                    f"step: no complete checkpoint for step {step} in {self._directory} "
                    f"(complete steps: {steps or 'none'})"
                )
        state_args = _restore_args("target", target, self._read_layout(step), self._where(step))
        restored = self._manager.restore(
            step, args=ocp.args.Composite(state=state_args, meta=ocp.args.JsonRestore())
        )
        return restored["state"], dict(restored["meta"] or {})

    # -- lifetime --------------------------------------------------------------------------------------

    def wait(self) -> None:
        """Block until an asynchronous save in progress is on disk (no-op when saving synchronously)."""
        if self._closed:
            return
        self._manager.wait_until_finished()
        self._in_flight = None

    def close(self) -> None:
        """Finish pending work and release orbax's resources; further calls raise. Safe to call twice."""
        if self._closed:
            return
        self.wait()
        self._manager.close()
        self._closed = True

    def __enter__(self) -> Checkpointer:
        self._check_open()
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


# ---------------------------------------------------------------------------------------------------------
# parameter exports


def _read_export_layout(checkpointer, path: Path) -> dict[str, tuple[tuple[int, ...], str]]:
    if not path.exists():
        raise FileNotFoundError(f"path: no parameter export at {path}")
    if not path.is_dir():
        raise NotADirectoryError(f"path: expected an export directory, but {path} is a file")
    missing = [item for item in _EXPORT_ITEMS if not (path / item).is_dir()]
    if missing:
        raise ValueError(
            f"path: {path} is not a complete parameter export (missing {', '.join(missing)}); "
            "expected a directory written by export_params"
        )
    raw = checkpointer.restore(path, args=ocp.args.Composite(layout=ocp.args.JsonRestore()))["layout"]
    return _parse_layout(raw, str(path))


def export_params(path, params, meta: dict | None = None, *, overwrite: bool = False) -> Path:
    """Write `params` (a pytree of arrays) and `meta` (a JSON dict) as a standalone orbax checkpoint.

    The export is written to a temporary directory and renamed to `path`, so `path` never holds a partial
    export. An existing `path` raises ``FileExistsError`` unless `overwrite`; then the new export is
    written beside it first and swapped in by two renames. Returns the absolute path.
    """
    path = _as_path("path", path)
    if not isinstance(overwrite, bool):
        raise TypeError(f"overwrite: expected a bool, got {type(overwrite).__name__}")
    meta = _as_json_meta("meta", meta)
    args = _save_args("params", "params", params, meta)
    replacing = path.exists() or path.is_symlink()
    if replacing and not overwrite:
        raise FileExistsError(f"path: {path} already exists; pass overwrite=True to replace it")
    path.parent.mkdir(parents=True, exist_ok=True)
    staging = path.with_name(f"{path.name}.incoming-{os.getpid()}") if replacing else path
    if staging.exists():
        shutil.rmtree(staging)
    with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as checkpointer:
        checkpointer.save(staging, args=args)
    if replacing:
        retired = path.with_name(f"{path.name}.outgoing-{os.getpid()}")
        os.replace(path, retired)
        os.replace(staging, path)
        if retired.is_dir() and not retired.is_symlink():
            shutil.rmtree(retired)
        else:
            retired.unlink()
    return path


def load_params(path, target=None):
    """Read the parameters written by `export_params` at `path`.

    With `target` (abstract or concrete pytree) the result has its structure, dtypes and shardings, and a
    key path or shape that differs from the export raises a ``ValueError`` naming it; without, the stored
    tree comes back as orbax rebuilds it (nested dicts of arrays).
    """
    path = _as_path("path", path)
    with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as checkpointer:
        layout = _read_export_layout(checkpointer, path)
        params_args = _restore_args("target", target, layout, str(path))
        return checkpointer.restore(path, args=ocp.args.Composite(params=params_args))["params"]


def load_export_meta(path) -> dict:
    """The `meta` dict stored by `export_params` at `path`."""
    path = _as_path("path", path)
    with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as checkpointer:
        _read_export_layout(checkpointer, path)
        meta = checkpointer.restore(path, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
    return dict(meta or {})
