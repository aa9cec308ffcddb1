"""Parameter exports for inference: the params of a run with their meta (e.g. the config), stored with orbax.

    export_params("runs/x/params", state.params, {"config": config_json(cfg)})
    params = load_params("runs/x/params", target=model.abstract_params(cfg.model))

An export holds three orbax items, as a training checkpoint does (`train.checkpoint`): ``params``, ``meta``
(JSON) and ``layout`` (`train.layout`: each leaf's key path, shape, dtype and checksum).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import orbax.checkpoint as ocp

from trackvla_jax.train.checkpoint import as_json_meta, as_path, restore_args, save_args
from trackvla_jax.train.layout import check_digests, parse_layout

__all__ = ["export_params", "load_export_meta", "load_params"]

_EXPORT_ITEMS = ("params", "meta", "layout")


def _read_export_layout(checkpointer, path: Path) -> dict:
    """The stored layout JSON of the export at ``path`` (checked to be one)."""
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
    parse_layout(raw, str(path))
    return raw


def export_params(path, params, meta: dict | None = None, *, overwrite: bool = False) -> Path:
    """Write `params` (a pytree of arrays) and `meta` (a JSON dict) as a standalone orbax checkpoint.

    The export is written to a temporary directory and renamed to `path`, so `path` never holds a partial
    export. An existing `path` raises ``FileExistsError`` unless `overwrite`; then the new export is
    written beside it first and swapped in by two renames. Returns the absolute path.
    """
    path = as_path("path", path)
    if not isinstance(overwrite, bool):
        raise TypeError(f"overwrite: expected a bool, got {type(overwrite).__name__}")
    meta = as_json_meta("meta", meta)
    args = save_args("params", "params", params, meta)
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
    tree comes back as orbax rebuilds it (nested dicts of arrays). Bytes that changed on disk since the
    export raise a ``ValueError`` naming the leaf (exports written with checksums).
    """
    path = as_path("path", path)
    with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as checkpointer:
        raw = _read_export_layout(checkpointer, path)
        params_args = restore_args("target", target, parse_layout(raw, str(path)), str(path))
        params = checkpointer.restore(path, args=ocp.args.Composite(params=params_args))["params"]
    check_digests(params, raw, str(path))
    return params


def load_export_meta(path) -> dict:
    """The `meta` dict stored by `export_params` at `path`."""
    path = as_path("path", path)
    with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as checkpointer:
        _read_export_layout(checkpointer, path)
        meta = checkpointer.restore(path, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
    return dict(meta or {})
