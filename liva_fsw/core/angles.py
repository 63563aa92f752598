"""Angle wrapping without numba: the one definition of the arithmetic that the compiled
``liva_fsw.core.kinematics.wrap_angle`` inlines, run by numpy for tools that need no compiler
(``liva-fsw log metrics`` must not pay numba's import)."""
from __future__ import annotations

import numpy as np


def wrap(a):
    """Wrap an angle (a number or an array) to [-pi, pi)."""
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def wrap_pi(a):
    """Wrap angles (a number or an array) to [-pi, pi)."""
    return wrap(np.asarray(a))
