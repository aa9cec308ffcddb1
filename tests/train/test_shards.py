"""The shard store: a rerun rewrites only missing or damaged shards; loading refuses damaged ones."""

import json
import shutil

import numpy as np
import pytest
from recorded import EPISODES, generate_small

from trackvla_jax.train import data, shards


def test_resume_rewrites_only_the_missing_shard(generated, tmp_path):
    out, _, ds = generated
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    first, last = copy / "shard-00000.npz", copy / "shard-00001.npz"
    first_stat = first.stat()
    last.unlink()
    (copy / ".shard-00001.npz.x1y2.tmp").write_bytes(b"PK\x03\x04 half a zip")  # a crash mid-write
    again = generate_small(copy)
    assert again.complete and (copy / "shard-00001.npz").is_file()
    assert first.stat().st_mtime_ns == first_stat.st_mtime_ns and first.stat().st_ino == first_stat.st_ino
    assert not list(copy.glob(".*.tmp"))
    np.testing.assert_equal(data.Dataset(copy).arrays, ds.arrays)
    # a finished directory is a no-op returning the same manifest
    before = (copy / shards.MANIFEST).read_text()
    assert generate_small(copy).shards == again.shards
    assert (copy / shards.MANIFEST).read_text() == before
    # a shard damaged in place (same size) fails its checksum and is rewritten too
    raw = bytearray(first.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    first.write_bytes(bytes(raw))
    generate_small(copy)
    np.testing.assert_equal(data.Dataset(copy).arrays, ds.arrays)
    # other arguments in the same directory: refused, naming what differs
    with pytest.raises(ValueError, match="num_episodes"):
        generate_small(copy, num_episodes=EPISODES + 1)


def test_missing_and_corrupt_directories_raise(generated, tmp_path):
    with pytest.raises(FileNotFoundError, match="out_dir"):
        data.Dataset(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="manifest"):
        data.Dataset(tmp_path / "empty")
    out, _, _ = generated
    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    shard = bad / "shard-00001.npz"
    raw = bytearray(shard.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    shard.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match=r"shard .*shard-00001\.npz is corrupt"):
        data.Dataset(bad)
    shard.write_bytes(bytes(raw[: len(raw) // 3]))  # truncated
    with pytest.raises(ValueError, match="corrupt"):
        data.Dataset(bad)
    shard.unlink()
    with pytest.raises(FileNotFoundError, match="missing"):
        data.Dataset(bad)
    old = json.loads((bad / shards.MANIFEST).read_text()) | {"version": shards.FORMAT_VERSION - 1}
    (bad / shards.MANIFEST).write_text(json.dumps(old))  # a store an earlier format wrote
    with pytest.raises(ValueError, match=f"format version {shards.FORMAT_VERSION - 1}, this code reads"):
        data.Dataset(bad)
    (bad / shards.MANIFEST).write_text("{not json")
    with pytest.raises(ValueError, match="manifest"):
        data.Dataset(bad)
