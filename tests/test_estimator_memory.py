"""What the estimator keeps: no telemetry tracks of past dives, and a compact cycle that
rebuilds the same estimate bit for bit."""

import gc
import tracemalloc

import numpy as np

from agent.core.records import Cycle
from agent.estimation.estimator import CurrentEstimator
from sim.flows import DoubleGyre
from sim.vehicle import VehicleConfig, run_route, square_route


def dense_cycles(n=4, samples=20000, still_s=(0.0, 0.0)):
    """Simulated dives with their tracks resampled to `samples` samples (a dense telemetry stream),
    optionally `still_s` seconds at the surface before the dive and before the fix (dead reckoning
    not moving there)."""
    flow = DoubleGyre(0.3, 100e3, 0.7, (20e3, -15e3))
    route = square_route(25e3, (3e3, -2e3))
    out = []
    for sc in run_route(flow, np.roll(route, -1, axis=0), route[0], n, VehicleConfig(gps_std_m=10.0), seed=2):
        c = sc.cycle
        t = np.linspace(c.time_s[0] - still_s[0], c.time_s[-1] + still_s[1], samples)
        dr = np.column_stack([np.interp(t, c.time_s, c.dr_en_m[:, i]) for i in range(2)])
        out.append(Cycle(t, dr, c.fix_en_m, c.start_std_m, c.fix_std_m))
    return out


def test_the_estimator_does_not_keep_the_tracks_of_past_dives():
    tracemalloc.start()   # before the cycles are made: their memory is traced
    try:
        before = tracemalloc.get_traced_memory()[0]
        cycles = dense_cycles()
        track_bytes = sum(c.time_s.nbytes + c.dr_en_m.nbytes for c in cycles)
        est = CurrentEstimator(learn_every=0)
        for c in cycles:
            est.add_cycle(c)
        est.refine()   # re-solves every dive: what it needs is kept
        del cycles, c
        gc.collect()
        held = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    assert held < 0.1 * track_bytes, (held, track_bytes)


def test_a_compact_cycle_gives_the_same_estimate_bit_for_bit():
    """Also with the vehicle waiting at the surface (the drift noise's surface time), and learning."""
    cycles = dense_cycles(3, samples=5001, still_s=(300.0, 420.0))
    full, compact = CurrentEstimator(learn_every=1, n_segments=25), CurrentEstimator(learn_every=1, n_segments=25)
    for c in cycles:
        small = compact.compact_cycle(c)
        assert 51 <= len(small.time_s) <= 55
        a, b = full.add_cycle(c), compact.add_cycle(small)
        assert a.hyperparameters == b.hyperparameters
        for name in ("current_en_mps", "trajectory_en_m", "predicted_drift_en_m", "predicted_drift_cov_m2"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    pts = np.array([[0.0, 0.0], [4e3, -7e3]])
    for x, y in zip(full.predict(pts), compact.predict(pts)):
        np.testing.assert_array_equal(x, y)
