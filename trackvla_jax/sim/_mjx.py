"""MuJoCo and MJX, imported once for the simulator.

MJX probes for its optional Warp backend on import and prints a line per missing module to stdout; the
simulator does not use that backend, so those lines are kept off the console here (only here).
"""

from __future__ import annotations

import contextlib
import io

import mujoco

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx

__all__ = ["mjx", "mujoco"]
