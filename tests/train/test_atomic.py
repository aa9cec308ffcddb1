"""`train.atomic.atomic_write`: the file is whole or untouched, and gets a plain file's permissions."""

from __future__ import annotations

import os
import stat

import pytest

from trackvla_jax.train.atomic import atomic_write


def _mode(path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_atomic_write_keeps_the_old_file_when_writing_fails(tmp_path):
    path = tmp_path / "manifest.json"
    path.write_bytes(b"old")

    def fail(f):
        f.write(b"half of the new")
        raise RuntimeError("disk on fire")

    with pytest.raises(RuntimeError, match="disk on fire"):
        atomic_write(path, fail)
    assert path.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["manifest.json"]  # no temporary left behind
    atomic_write(path, lambda f: f.write(b"new"))
    assert path.read_bytes() == b"new"


@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_atomic_write_gives_a_new_file_the_umask_mode(tmp_path, umask):
    old = os.umask(umask)
    try:
        atomic_write(tmp_path / "a.txt", lambda f: f.write(b"x"))
        with open(tmp_path / "b.txt", "wb") as f:
            f.write(b"x")
    finally:
        os.umask(old)
    assert _mode(tmp_path / "a.txt") == _mode(tmp_path / "b.txt") == 0o666 & ~umask


def test_atomic_write_keeps_the_mode_of_the_file_it_replaces(tmp_path):
    path = tmp_path / "run.sh"
    path.write_bytes(b"#!/bin/sh\n")
    path.chmod(0o750)
    atomic_write(path, lambda f: f.write(b"#!/bin/sh\necho hi\n"))
    assert _mode(path) == 0o750
    assert path.read_bytes().endswith(b"echo hi\n")
