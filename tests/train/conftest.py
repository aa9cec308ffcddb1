"""Datasets shared by the data tests: one recorded by the expert, one synthetic."""

import pytest
from recorded import generate_small
from synthetic import write_synthetic

from trackvla_jax.train import data


@pytest.fixture(scope="session")
def generated(tmp_path_factory):
    """(directory, manifest, Dataset) of the one small generated dataset shared by the data tests."""
    out = tmp_path_factory.mktemp("expert") / "stt"
    manifest = generate_small(out)
    return out, manifest, data.Dataset(out)


@pytest.fixture(scope="module")
def fake(tmp_path_factory):
    """A synthetic 3-view dataset written through the shard writer (no simulation): for sampler logic."""
    out = tmp_path_factory.mktemp("fake")
    return out, write_synthetic(out, episodes=3, frames=12, views=3, size=16, humans=4, lengths=[11, 5, 1])
