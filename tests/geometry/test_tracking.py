"""The constant-velocity tracker: smoothing, velocity, gating and recovery."""

from __future__ import annotations

import numpy as np

from gateway.geometry.tracking import RobotTracker

COV = np.eye(3) * 0.02**2
JUMP = np.array([2.0, 0.0, 0.0])


def _line(t: float) -> np.ndarray:
    return np.array([1.0 + 0.4 * t, 2.0 - 0.3 * t, 0.5])


def test_noise_free_constant_velocity_is_followed_exactly() -> None:
    tracker = RobotTracker()
    for k in range(60):
        state = tracker.update(0.5 * k, _line(0.5 * k), COV)
    assert np.allclose(state.position, _line(29.5), atol=1e-6)
    assert np.allclose(state.velocity, [0.4, -0.3, 0.0], atol=1e-6)
    assert state.accepted


def test_tracking_halves_the_error_of_noisy_positions() -> None:
    rng = np.random.default_rng(1)
    tracker = RobotTracker(accel_std=0.002)
    raw_err, tracked_err = [], []
    for k in range(400):
        t = 0.5 * k
        z = _line(t) + rng.normal(0, 0.02, 3)
        state = tracker.update(t, z, COV)
        if k >= 20:
            raw_err.append(np.linalg.norm(state.raw_position - _line(t)))
            tracked_err.append(np.linalg.norm(state.position - _line(t)))
    assert np.mean(tracked_err) < 0.5 * np.mean(raw_err)


def test_an_implausible_jump_is_rejected_and_the_track_goes_on() -> None:
    tracker = RobotTracker()
    for k in range(10):
        tracker.update(0.5 * k, _line(0.5 * k), COV)
    jump = tracker.update(5.0, _line(5.0) + JUMP, COV)
    assert not jump.accepted
    assert jump.mahalanobis2 > 16.266
    assert np.allclose(jump.position, _line(5.0), atol=1e-3)  # the prediction
    assert np.array_equal(jump.raw_position, _line(5.0) + JUMP)
    after = tracker.update(5.5, _line(5.5), COV)
    assert after.accepted
    assert np.allclose(after.position, _line(5.5), atol=1e-3)


def test_speed_gate_rejects_a_jump_the_young_track_would_allow() -> None:
    """Right after the start the velocity is unknown (1 m/s std), so the Mahalanobis gate
    alone lets a 1.9 m jump in 0.5 s through; the speed gate (3 m/s) does not."""
    small = np.eye(3) * 0.01**2
    loose = RobotTracker(max_speed=100.0)
    strict = RobotTracker(max_speed=3.0)
    for tracker in (loose, strict):
        tracker.update(0.0, [0.0, 0.0, 0.0], small)
    assert loose.update(0.5, [1.9, 0.0, 0.0], small).accepted
    state = strict.update(0.5, [1.9, 0.0, 0.0], small)
    assert not state.accepted
    assert state.mahalanobis2 < 16.266


def test_track_restarts_after_repeated_rejections() -> None:
    tracker = RobotTracker(accel_std=0.3, reset_after=3)
    for k in range(10):
        tracker.update(0.5 * k, _line(0.5 * k), COV)
    moved = np.array([4.0, 4.0, 0.5])
    states = [tracker.update(5.0 + 0.5 * i, moved, COV) for i in range(3)]
    assert [s.accepted for s in states] == [False, False, True]
    assert states[-1].reset
    assert np.array_equal(states[-1].position, moved)
    assert np.array_equal(states[-1].velocity, np.zeros(3))


def test_out_of_order_measurement_is_rejected() -> None:
    tracker = RobotTracker()
    tracker.update(1.0, _line(1.0), COV)
    tracker.update(1.5, _line(1.5), COV)
    late = tracker.update(1.2, _line(1.2), COV)
    assert not late.accepted
    assert late.t == 1.5


def test_every_state_is_that_of_the_full_kalman_step() -> None:
    """Accepted, rejected and reset measurements (seeded jumps among noisy points) give
    exactly the state `_kalman_step` computes (its prediction when rejected), bit for bit."""
    from gateway.geometry.tracking import _kalman_step, _measurement_cov

    rng = np.random.default_rng(7)
    tracker = RobotTracker()
    kinds = set()
    for k in range(300):
        t = 0.5 * k
        z = _line(t) + rng.normal(0.0, 0.01, 3) + (JUMP if rng.random() < 0.2 else 0.0)
        cov = COV * rng.uniform(0.5, 2.0)
        x, P, t0 = tracker._x, tracker._P, tracker._t
        state = tracker.update(t, z, cov)
        if x is None:
            continue
        R = _measurement_cov(cov, tracker.min_meas_std**2)
        xp, Pp, _d2, _jump, xn, Pn = _kalman_step(x, P, t - t0, tracker.accel_std**2, z, R)
        if state.reset:
            expected_x, expected_P = np.concatenate([z, np.zeros(3)]), tracker._P
            assert np.array_equal(tracker._P[:3, :3], R)
        elif state.accepted:
            expected_x, expected_P = xn, Pn
        else:
            expected_x, expected_P = xp, Pp
        kinds.add((state.accepted, state.reset))
        assert np.array_equal(state.position, expected_x[:3])
        assert np.array_equal(state.velocity, expected_x[3:])
        assert np.array_equal(state.covariance, expected_P[:3, :3])
    assert kinds == {(True, False), (False, False), (True, True)}
