"""Fixtures of the camera and renderer tests (helpers in `render_worlds.py`)."""

import pytest
from render_worlds import world


@pytest.fixture(scope="module")
def worlds():
    """Three generated worlds: (scene, humans [NUM_HUMANS * 7 prisms], robot pose [3]) each."""
    return [world(seed) for seed in (0, 1, 2)]
