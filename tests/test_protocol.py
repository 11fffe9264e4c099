"""Piecewise-linear trajectories and protocols."""

import numpy as np
import pytest

import rheojax as rj


def test_trajectory_values_velocities_kinks():
    tr = rj.Trajectory([0.0, 4.0, 8.0, 12.0], [0.0, -0.025, -0.025, 0.0])
    assert np.allclose(tr.position_np([-1.0, 2.0, 6.0, 10.0, 20.0]), [0, -0.0125, -0.025, -0.0125, 0])
    assert float(tr.velocity(2.0)) == pytest.approx(-0.025 / 4)
    assert float(tr.velocity(6.0)) == 0.0
    assert np.allclose(tr.kinks, [0.0, 4.0, 8.0, 12.0])
    # a stage evaluated just past a kink with ref inside the step extrapolates that piece
    assert float(tr.position(4.5, ref=3.9)) == pytest.approx(-0.025 / 4 * 4.5)
    assert float(tr.position(4.5)) == pytest.approx(-0.025)


def test_push_hold_release_and_errors():
    p = rj.push_hold_release(1e-3, 5.0, 5.0, 20.0)
    assert p.release_time == 10.0 and p.end_time == 20.0
    assert np.allclose(p.trajectory.position_np([5.0, 7.0]), [-5e-3, -5e-3])
    assert np.allclose(p.kinks, [5.0])
    with pytest.raises(ValueError, match="speed must be > 0"):
        rj.push_hold_release(0.0, 5.0, 5.0)
    with pytest.raises(ValueError, match="increase strictly"):
        rj.Trajectory([0.0, 1.0, 1.0], [0, 1, 2])
    with pytest.raises(ValueError, match="3 times but 2 values"):
        rj.Trajectory([0.0, 1.0, 2.0], [0, 1])
