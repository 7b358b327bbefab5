"""Central finite differences of a planar vector field f((N, 2) points) -> (N, 2)."""

from __future__ import annotations

import numpy as np


def divergence_fd(f, pts, h=10.0):
    ex, ey = np.array([h, 0.0]), np.array([0.0, h])
    return (f(pts + ex)[:, 0] - f(pts - ex)[:, 0] + f(pts + ey)[:, 1] - f(pts - ey)[:, 1]) / (2 * h)


def vorticity_fd(f, pts, h=10.0):
    ex, ey = np.array([h, 0.0]), np.array([0.0, h])
    return (f(pts + ex)[:, 1] - f(pts - ex)[:, 1] - f(pts + ey)[:, 0] + f(pts - ey)[:, 0]) / (2 * h)


def gradient_fd(f, x, h=1e-4):
    """Central differences of a scalar function f at the vector x, one coordinate at a time."""
    x = np.asarray(x, dtype=np.float64)
    out = np.empty(len(x))
    for i in range(len(x)):
        step = np.zeros(len(x))
        step[i] = h
        out[i] = (f(x + step) - f(x - step)) / (2 * h)
    return out
