"""Checkpoints of a training state, and parameter exports for inference, stored with orbax.

    with Checkpointer("runs/x/checkpoints", save_every=100, max_to_keep=3) as ckpt:
        ckpt.maybe_save(step, state, {"config": config})          # at steps 0, 100, 200, ...
        state, meta = ckpt.restore(target=jax.eval_shape(init))   # the latest complete step
    export_params("runs/x/params", params, meta)

A step ``<directory>/<step>/`` and an export hold three orbax items: the pytree (``state`` | ``params``),
``meta`` (the caller's JSON dict) and ``layout`` (`train.layout`: each leaf's key path, shape and dtype; a
restore target is checked against it). A restore target is an abstract pytree of ``jax.ShapeDtypeStruct``
or a concrete example: the result has its structure, dtypes and shardings (a ``ShapeDtypeStruct`` without
one goes to the first local device). Without one the tree comes back as orbax rebuilds it: nested dicts
and lists, named tuples as dicts, empty nodes as ``None``.
"""

from __future__ import annotations

import json
import operator
import os
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from trackvla_jax._checks import check_positive_int
from trackvla_jax.train.layout import (
    Layout,
    check_against_layout,
    check_digests,
    describe,
    digests,
    layout_json,
    parse_layout,
)

__all__ = ["Checkpointer", "as_json_meta", "as_path", "as_step", "restore_args", "save_args"]

_STEP_ITEMS = ("state", "meta", "layout")


# ---------------------------------------------------------------------------------------------------------
# argument checks and orbax arguments


def as_path(name: str, value) -> Path:
    if not isinstance(value, str | os.PathLike):
        raise TypeError(f"{name}: expected a str or os.PathLike path, got {type(value).__name__}")
    text = os.fspath(value)
    if not isinstance(text, str) or not text:
        raise ValueError(f"{name}: expected a non-empty text path, got {value!r}")
    return Path(text).expanduser().resolve()


def as_step(name: str, value) -> int:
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


def as_json_meta(name: str, meta) -> dict:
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


def restore_args(name: str, target, saved_layout, where: str):
    if target is None:
        return ocp.args.StandardRestore()
    check_against_layout(name, describe(name, target), saved_layout, where)
    return ocp.args.StandardRestore(_abstract_target(target))


def save_args(tree_name: str, item: str, tree, meta) -> ocp.args.Composite:
    leaves = describe(tree_name, tree)
    if not leaves:
        raise ValueError(f"{tree_name}: expected a pytree with at least one array leaf, got none")
    items = {item: ocp.args.StandardSave(tree), "meta": ocp.args.JsonSave(meta)}
    items["layout"] = ocp.args.JsonSave(layout_json(leaves, digests(tree)))
    return ocp.args.Composite(**items)


# ---------------------------------------------------------------------------------------------------------
# training checkpoints


class _Unreadable(Exception):
    def __init__(self, where: str, err: Exception):
        first = str(err).splitlines()[0][:200] if str(err) else ""
        super().__init__(f"Checkpointer: checkpoint {where} is unreadable ({type(err).__name__}: {first})")


class Checkpointer:
    """Crash-safe checkpoints of a training state pytree plus a JSON `meta` dict, one per saved step.

    `maybe_save` writes at the steps orbax's ``FixedIntervalPolicy(save_every)`` picks (multiples of
    `save_every`, each after the latest saved step) or when forced; orbax keeps the newest `max_to_keep`
    steps (``None``: all). Saving is synchronous unless ``asynchronous=True``: then orbax copies the arrays
    to host memory, returns and writes in a background thread; `wait` (and `close`, `restore` and the next
    save) block until that write is done. Steps written later by another process are not seen. Use as a
    context manager, or call `close` when done.

    Crash safety: orbax writes a step into a temporary directory and renames it to ``<step>/`` once every
    item is on disk (opening a `Checkpointer` deletes temporary leftovers). A step directory that lacks an
    item or a readable layout (a copy cut short) is skipped with a warning and replaced when that step is
    saved again.
    """

    def __init__(
        self, directory, save_every: int, max_to_keep: int | None = 3, *, asynchronous: bool = False
    ):
        self._directory = as_path("directory", directory)
        self._save_every = check_positive_int("save_every", save_every)
        self._max_to_keep = None if max_to_keep is None else check_positive_int("max_to_keep", max_to_keep)
        if not isinstance(asynchronous, bool):
            raise TypeError(f"asynchronous: expected a bool, got {type(asynchronous).__name__}")
        if self._directory.exists() and not self._directory.is_dir():
            raise NotADirectoryError(f"directory: expected a directory, but {self._directory} is a file")
        self._asynchronous = asynchronous
        options = ocp.CheckpointManagerOptions(
            save_decision_policy=ocp.checkpoint_managers.FixedIntervalPolicy(self._save_every),
            max_to_keep=self._max_to_keep,
            create=True,
            cleanup_tmp_directories=True,
            enable_async_checkpointing=asynchronous,
        )
        self._manager = ocp.CheckpointManager(self._directory, options=options, item_names=_STEP_ITEMS)
        self._complete: set[int] = set()
        self._warned: set[int] = set()
        self._closed = False

    @property
    def directory(self) -> Path:
        """The absolute checkpoint directory."""
        return self._directory

    @property
    def save_every(self) -> int:
        """The interval of the save policy."""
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

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"Checkpointer for {self._directory} is closed")

    def _where(self, step: int) -> str:
        return f"{self._directory / str(step)}"

    def _read_layout(self, step: int) -> tuple[dict, Layout]:
        """(the stored layout JSON, its parsed `Layout`) of checkpoint ``step``."""
        stored = self._manager.restore(step, args=ocp.args.Composite(layout=ocp.args.JsonRestore()))["layout"]
        return stored, parse_layout(stored, self._where(step))

    def _is_complete(self, step: int) -> bool:
        """Whether the directory of a step orbax lists holds every item and a readable layout."""
        if step in self._complete:
            return True
        step_dir = self._directory / str(step)
        if not step_dir.exists() and self._manager.is_saving_in_progress():
            return False  # an asynchronous save still writing into its temporary directory
        missing = [item for item in _STEP_ITEMS if not (step_dir / item).is_dir()]
        reason = f"missing {', '.join(missing)}" if missing else ""
        if not missing:
            try:
                self._read_layout(step)
            except Exception as err:  # any unreadable layout means the directory is not a checkpoint
                reason = f"unreadable layout ({type(err).__name__}: {err})"
        if not reason:
            self._complete.add(step)
        elif step not in self._warned:
            self._warned.add(step)
            message = f"Checkpointer: skipping incomplete checkpoint directory {step_dir} ({reason})"
            warnings.warn(message, RuntimeWarning, stacklevel=3)
        return not reason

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
        """Whether `maybe_save` writes at `step` unforced (orbax's ``CheckpointManager.should_save``)."""
        self._check_open()
        return self._manager.should_save(as_step("step", step))

    def maybe_save(self, step: int, state, meta: dict | None = None, *, force: bool = False) -> bool:
        """Save when `should_save` or `force`; returns whether a checkpoint was written.

        A step that already has a complete checkpoint is left alone (returns ``False``), so a loop that
        resumes at a saved step does not fail.
        """
        self._check_open()
        step = as_step("step", step)
        if not isinstance(force, bool):
            raise TypeError(f"force: expected a bool, got {type(force).__name__}")
        if not (force or self._manager.should_save(step)):
            return False
        self.wait()
        if step in self.all_steps():
            return False
        self.save(step, state, meta)
        return True

    def save(self, step: int, state, meta: dict | None = None) -> None:
        """Write `state` (a pytree of arrays) and `meta` (a JSON dict) as checkpoint `step`, unconditionally.

        Raises ``FileExistsError`` if `step` already has a complete checkpoint (checkpoints are never
        overwritten); an incomplete directory of that step is replaced. After the save orbax keeps only the
        newest `max_to_keep` steps, so saving a step older than those deletes it again right away.
        """
        self._check_open()
        step = as_step("step", step)
        args = save_args("state", "state", state, as_json_meta("meta", meta))
        self.wait()
        if step in self._manager.all_steps():
            if self._is_complete(step):
                raise FileExistsError(
                    f"step: a checkpoint for step {step} already exists at {self._where(step)}; "
                    "checkpoints are never overwritten"
                )
            message = f"Checkpointer: replacing the incomplete checkpoint directory {self._where(step)}"
            warnings.warn(message, RuntimeWarning, stacklevel=2)
            self._manager.delete(step)
        elif (self._directory / str(step)).exists():
            raise FileExistsError(
                f"step: {self._where(step)} appeared after this Checkpointer opened {self._directory} "
                "(another process writing there?); refusing to overwrite it"
            )
        if not self._manager.save(step, args=args, force=True):
            raise RuntimeError(f"orbax declined to save step {step} in {self._directory}")

    def restore(self, step: int | None = None, target=None) -> tuple[Any, dict]:
        """Read checkpoint `step` (default: the newest readable one); returns ``(state, meta)``.

        `target`: an abstract or concrete pytree (module docstring) whose key paths and shapes must match
        the stored tree; the first difference is named in a ``ValueError``. Raises ``FileNotFoundError``
        when there is no (such) complete checkpoint. Without `step`, a checkpoint that cannot be read
        (a file deleted, truncated or damaged) is skipped with a warning naming it and the error, and the
        next older one is tried; the error of the newest is raised when none can be read.
        """
        self._check_open()
        self.wait()
        steps = self.all_steps()
        if step is not None:
            step = as_step("step", step)
            if step not in steps:
                raise FileNotFoundError(
                    f"step: no complete checkpoint for step {step} in {self._directory} "
                    f"(complete steps: {steps or 'none'})"
                )
            try:
                return self._restore_step(step, target)
            except _Unreadable as err:
                raise err.__cause__ from None  # no older step to fall back to: the read error itself
        if not steps:
            raise FileNotFoundError(f"restore: no complete checkpoint in {self._directory}")
        first_error, broken = None, []
        for candidate in reversed(steps):
            try:
                restored = self._restore_step(candidate, target)
            except _Unreadable as err:
                first_error, broken = first_error or err.__cause__, [*broken, candidate]
                warnings.warn(f"{err}; trying the previous one", RuntimeWarning, stacklevel=2)
                continue
            self._set_aside(broken)
            return restored
        raise first_error

    def _set_aside(self, steps: list[int]) -> None:
        """Rename unreadable newer checkpoints to ``<step>.unreadable[-n]`` (kept for inspection, no longer
        steps), so a resumed run writes those steps afresh."""
        for step in steps:
            src, n = self._directory / str(step), 0
            dst = src.with_name(f"{step}.unreadable")
            while dst.exists():
                n += 1
                dst = src.with_name(f"{step}.unreadable-{n}")
            src.rename(dst)
            self._complete.discard(step)
            warnings.warn(f"Checkpointer: moved the unreadable {src} to {dst}", RuntimeWarning, stacklevel=3)
        if steps:
            self._manager.reload()

    def _restore_step(self, step: int, target) -> tuple[Any, dict]:
        """Checkpoint ``step``; a read failure raises `_Unreadable` from it, a target mismatch ValueError."""
        where = self._where(step)
        try:
            stored, layout = self._read_layout(step)
        except Exception as err:
            raise _Unreadable(where, err) from err
        state_args = restore_args("target", target, layout, where)  # a mismatch is the caller's: raise it
        try:
            restored = self._manager.restore(
                step, args=ocp.args.Composite(state=state_args, meta=ocp.args.JsonRestore())
            )
            check_digests(restored["state"], stored, where)
        except Exception as err:
            raise _Unreadable(where, err) from err
        return restored["state"], dict(restored["meta"] or {})

    def wait(self) -> None:
        """Block until an asynchronous save in progress is on disk (no-op when saving synchronously)."""
        if not self._closed:
            self._manager.wait_until_finished()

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
