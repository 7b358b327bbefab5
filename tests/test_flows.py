"""Flows against independent truth: finite differences of ψ, grid search, symmetry, statistics."""

import math

import numpy as np
import pytest
from scipy import stats

from sim.flow_catalog import flow_from_name
from sim.flows import (
    DoubleGyre,
    GaussianEddy,
    UniformFlow,
    random_double_gyre,
)

FLOWS = [
    UniformFlow(0.3, -0.2),
    DoubleGyre(0.4),
    DoubleGyre(-0.25, length_m=60e3, rotation_rad=1.1, offset_en_m=(7e3, -13e3)),
    GaussianEddy(center_en_m=(2e3, -5e3), radius_m=8e3, peak_speed_mps=0.5),
    GaussianEddy(center_en_m=(0.0, 0.0), radius_m=20e3, peak_speed_mps=-0.3),
]


def _sample_points(n=400, half_width_m=80e3, seed=3):
    return np.random.default_rng(seed).uniform(-half_width_m, half_width_m, size=(n, 2))


def _peak(flow):
    return abs(flow.peak_speed_mps) if hasattr(flow, "peak_speed_mps") else math.hypot(flow.east_mps, flow.north_mps)


@pytest.mark.parametrize("flow", FLOWS, ids=repr)
def test_velocity_is_perp_gradient_of_streamfunction(flow):
    p = _sample_points()
    h = 1.0
    de, dn = np.array([h, 0.0]), np.array([0.0, h])
    dpsi_de = (flow.streamfunction(p + de) - flow.streamfunction(p - de)) / (2 * h)
    dpsi_dn = (flow.streamfunction(p + dn) - flow.streamfunction(p - dn)) / (2 * h)
    expected = np.column_stack([dpsi_dn, -dpsi_de])
    err = np.max(np.abs(flow.velocity(p) - expected)) / _peak(flow)
    assert err < 1e-6


@pytest.mark.parametrize("flow", FLOWS, ids=repr)
def test_divergence_vanishes(flow):
    p = _sample_points()
    h = 1.0
    de, dn = np.array([h, 0.0]), np.array([0.0, h])
    div = ((flow(p + de)[:, 0] - flow(p - de)[:, 0]) + (flow(p + dn)[:, 1] - flow(p - dn)[:, 1])) / (2 * h)
    # Scale of a velocity gradient: peak speed over the field's length scale.
    length = getattr(flow, "length_m", None) or getattr(flow, "radius_m", 1e4)
    assert np.max(np.abs(div)) < 1e-6 * _peak(flow) / length
    # The test has teeth: the fields do have velocity gradients of that scale (not uniform).
    if not isinstance(flow, UniformFlow):
        dudx = (flow(p + de)[:, 0] - flow(p - de)[:, 0]) / (2 * h)
        assert np.max(np.abs(dudx)) > 0.1 * _peak(flow) / length


@pytest.mark.parametrize("flow", FLOWS, ids=repr)
def test_scalar_path_matches_vectorised(flow):
    p = _sample_points(n=50)
    scalar = np.array([flow.velocity_at(float(e), float(n)) for e, n in p])
    np.testing.assert_allclose(scalar, flow.velocity(p), rtol=1e-12, atol=1e-15)


def test_shapes_and_dtypes():
    flow = DoubleGyre(0.2)
    assert flow.velocity([1.0, 2.0]).shape == (1, 2)
    assert flow.velocity(np.zeros((5, 2), dtype=np.int32)).dtype == np.float64
    assert flow.streamfunction(np.zeros((5, 2))).shape == (5,)
    assert flow([3.0, 4.0]).shape == (1, 2)
    with pytest.raises(ValueError, match=r"\(3,\)"):
        flow.velocity([1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="length_m"):
        DoubleGyre(0.2, length_m=0.0)
    with pytest.raises(ValueError, match="radius_m"):
        GaussianEddy((0, 0), -1.0, 0.1)


def test_uniform_flow_values():
    flow = UniformFlow(0.3, -0.2)
    np.testing.assert_array_equal(flow(_sample_points(n=7)), np.tile([0.3, -0.2], (7, 1)))


@pytest.mark.parametrize("flow", [
    DoubleGyre(0.37),
    DoubleGyre(-0.12, length_m=40e3, rotation_rad=0.7, offset_en_m=(3e3, 9e3)),
], ids=repr)
def test_double_gyre_peak_speed_by_grid_search(flow):
    half = flow.length_m  # a 2L × 2L window holds every kind of point of the periodic field
    g = np.linspace(-half, half, 1201)
    e, n = np.meshgrid(g, g)
    speed = np.hypot(*flow(np.column_stack([e.ravel(), n.ravel()])).T)
    assert speed.max() <= abs(flow.peak_speed_mps) * (1 + 1e-12)
    assert speed.max() >= abs(flow.peak_speed_mps) * (1 - 1e-4)


def test_eddy_peak_speed_at_radius_and_sense():
    flow = GaussianEddy(center_en_m=(4e3, -2e3), radius_m=5e3, peak_speed_mps=0.6)
    g = np.linspace(-20e3, 20e3, 1601)
    e, n = np.meshgrid(g + 4e3, g - 2e3)
    pts = np.column_stack([e.ravel(), n.ravel()])
    speed = np.hypot(*flow(pts).T)
    assert speed.max() <= 0.6 * (1 + 1e-12)
    assert speed.max() >= 0.6 * (1 - 1e-4)
    r_at_max = np.hypot(*(pts[np.argmax(speed)] - (4e3, -2e3)))
    assert abs(r_at_max - 5e3) < 50.0
    # Counter-clockwise for positive peak speed: east of the centre the water runs north.
    w_east = flow([4e3 + 5e3, -2e3])[0]
    assert w_east[1] == pytest.approx(0.6, rel=1e-12) and abs(w_east[0]) < 1e-12
    w_north = flow([4e3, -2e3 + 5e3])[0]
    assert w_north[0] == pytest.approx(-0.6, rel=1e-12) and abs(w_north[1]) < 1e-12
    np.testing.assert_allclose(
        GaussianEddy((4e3, -2e3), 5e3, -0.6)(pts[::97]), -flow(pts[::97]), atol=1e-15)


def test_double_gyre_known_values():
    L, U = 100e3, 0.3
    flow = DoubleGyre(U, length_m=L)
    # Cell centre: ψ = A, no flow; at (L/2, 0) the flow is +U east (∂ψ/∂n = A π/L).
    assert flow.streamfunction([L / 2, L / 2])[0] == pytest.approx(U * L / math.pi)
    np.testing.assert_allclose(flow([L / 2, L / 2])[0], [0, 0], atol=1e-15)
    np.testing.assert_allclose(flow([L / 2, 0.0])[0], [U, 0.0], atol=1e-15)
    np.testing.assert_allclose(flow([0.0, L / 2])[0], [0.0, -U], atol=1e-15)
    np.testing.assert_allclose(DoubleGyre(-U, length_m=L)([L / 2, 0.0])[0], [-U, 0.0], atol=1e-15)


def test_rotation_and_offset_move_the_field():
    L, U = 50e3, 0.2
    base = DoubleGyre(U, length_m=L)
    theta, off = 0.9, np.array([12e3, -7e3])
    moved = DoubleGyre(U, length_m=L, rotation_rad=theta, offset_en_m=tuple(off))
    c, s = math.cos(theta), math.sin(theta)
    R = np.array([[c, -s], [s, c]])
    p = _sample_points(n=200, half_width_m=L)
    # The moved field at offset + R p is the base field at p, rotated by R.
    np.testing.assert_allclose(moved(off + p @ R.T), base(p) @ R.T, atol=1e-14)
    np.testing.assert_allclose(moved.streamfunction(off + p @ R.T), base.streamfunction(p), atol=1e-9)
    # Offset alone is a pure translation; a quarter turn maps east onto north.
    shifted = DoubleGyre(U, length_m=L, offset_en_m=tuple(off))
    np.testing.assert_allclose(shifted(p + off), base(p), atol=1e-15)
    quarter = DoubleGyre(U, length_m=L, rotation_rad=math.pi / 2)
    np.testing.assert_allclose(quarter([0.0, L / 2])[0], [0.0, U], atol=1e-15)
    # And the cell centre lands where it should.
    centre = off + R @ np.array([L / 2, L / 2])
    np.testing.assert_allclose(moved(centre)[0], [0, 0], atol=1e-15)
    assert moved.streamfunction(centre)[0] == pytest.approx(U * L / math.pi)


def test_random_double_gyre_distribution():
    L = 100e3
    rng = np.random.default_rng(12345)
    gyres = [random_double_gyre(rng, length_m=L) for _ in range(2000)]
    theta = np.array([g.rotation_rad for g in gyres])
    off = np.array([g.offset_en_m for g in gyres])
    speed = np.array([g.peak_speed_mps for g in gyres])
    assert all(g.length_m == L for g in gyres)
    assert theta.min() >= 0 and theta.max() < 2 * math.pi
    assert off.min() >= -L / 2 and off.max() <= L / 2
    assert np.abs(speed).min() >= 0.1 and np.abs(speed).max() <= 0.4
    assert 0.45 < np.mean(speed > 0) < 0.55
    # Uniform on the stated ranges (KS at a generous level; the seed is fixed).
    assert stats.kstest(theta, stats.uniform(0, 2 * math.pi).cdf).pvalue > 1e-3
    assert stats.kstest(off[:, 0], stats.uniform(-L / 2, L).cdf).pvalue > 1e-3
    assert stats.kstest(off[:, 1], stats.uniform(-L / 2, L).cdf).pvalue > 1e-3
    assert stats.kstest(np.abs(speed), stats.uniform(0.1, 0.3).cdf).pvalue > 1e-3
    # Same seed, same field.
    assert random_double_gyre(np.random.default_rng(7)) == random_double_gyre(np.random.default_rng(7))


def test_flow_from_name():
    assert flow_from_name("uniform", east_mps=0.1, north_mps=0.2) == UniformFlow(0.1, 0.2)
    assert flow_from_name("double-gyre", peak_speed_mps=0.3) == DoubleGyre(0.3)
    assert flow_from_name("double_gyre", peak_speed_mps=0.3) == DoubleGyre(0.3)
    assert flow_from_name("eddy", center_en_m=(0, 0), radius_m=1e3, peak_speed_mps=0.1) == \
        GaussianEddy((0.0, 0.0), 1e3, 0.1)
    assert flow_from_name("random", seed=5) == random_double_gyre(np.random.default_rng(5))
    assert flow_from_name("random", seed=5) != flow_from_name("random", seed=6)
    with pytest.raises(ValueError, match="'vortex'"):
        flow_from_name("vortex")
    with pytest.raises(TypeError, match="uniform"):
        flow_from_name("uniform", speed=1.0)
