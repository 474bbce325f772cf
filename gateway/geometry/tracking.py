"""Constant-velocity Kalman tracking of one robot, with gating of implausible jumps.

State [x, y, z, vx, vy, vz] in metres and metres per second; white-acceleration process
noise with spectral density accel_std^2 per axis. A measurement is a PoseEstimate's position
and covariance (plus a floor `min_meas_std` so that optimistic covariances cannot pin the
track). A measurement is rejected when its innovation's squared Mahalanobis distance exceeds
`gate_chi2` (default: 99.9 % of chi-square with 3 degrees of freedom) or when reaching it
would need more than `max_speed`. After `reset_after` rejections in a row the track is
restarted at the newest measurement: the robot was really there and the track was lost.

The tracker is deterministic and keeps no clock: time only comes in with `update`.
Measurements older than the last one accepted are rejected (out of order).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

CHI2_3DOF_999 = 16.266

# A tracker's whole state: x (6,) or None, P (6, 6), t, rejections in a row. The arrays are
# never written in place (every update makes new ones), so a snapshot shares them safely.
TrackerSnapshot = tuple[FloatArray | None, FloatArray, float, int]


@dataclass(frozen=True, slots=True, eq=False)
class TrackedState:
    """The raw measurement and the tracked estimate after an update.

    accepted: whether the raw measurement passed the gate; reset: whether the track was
    (re)started at this measurement.
    """

    t: float
    raw_position: FloatArray
    position: FloatArray
    velocity: FloatArray
    covariance: FloatArray
    accepted: bool
    reset: bool
    mahalanobis2: float


class RobotTracker:
    """One robot's constant-velocity Kalman filter."""

    def __init__(
        self,
        accel_std: float = 0.5,
        gate_chi2: float = CHI2_3DOF_999,
        max_speed: float = 3.0,
        reset_after: int = 3,
        min_meas_std: float = 0.005,
        initial_velocity_std: float = 1.0,
    ) -> None:
        self.accel_std = accel_std
        self.gate_chi2 = gate_chi2
        self.max_speed = max_speed
        self.reset_after = reset_after
        self.min_meas_std = min_meas_std
        self.initial_velocity_std = initial_velocity_std
        self._x: FloatArray | None = None
        self._P = np.zeros((6, 6))
        self._t = 0.0
        self._rejected = 0

    def snapshot(self) -> TrackerSnapshot:
        """The state, to `restore` later (cheap: shares the immutable arrays)."""
        return self._x, self._P, self._t, self._rejected

    def restore(self, snap: TrackerSnapshot) -> None:
        """Go back to a state taken by `snapshot` of a tracker with the same parameters."""
        self._x, self._P, self._t, self._rejected = snap

    @property
    def initialised(self) -> bool:
        return self._x is not None

    def _measurement_cov(self, covariance: ArrayLike) -> FloatArray:
        R = np.asarray(covariance, dtype=np.float64).reshape(3, 3)
        if not np.all(np.isfinite(R)):
            R = np.eye(3) * 1e6
        out: FloatArray = 0.5 * (R + R.T) + np.eye(3) * self.min_meas_std**2
        return out

    def _start(self, t: float, z: FloatArray, R: FloatArray) -> None:
        self._x = np.concatenate([z, np.zeros(3)])
        self._P = np.zeros((6, 6))
        self._P[:3, :3] = R
        self._P[3:, 3:] = np.eye(3) * self.initial_velocity_std**2
        self._t = t
        self._rejected = 0

    def predict(self, t: float) -> tuple[FloatArray, FloatArray]:
        """State (6,) and covariance (6, 6) predicted to time t (seconds) without updating."""
        if self._x is None:
            raise RuntimeError("tracker has no measurement yet")
        dt = max(t - self._t, 0.0)
        F = np.eye(6)
        F[:3, 3:] = np.eye(3) * dt
        q = self.accel_std**2
        Q = np.zeros((6, 6))
        Q[:3, :3] = np.eye(3) * q * dt**3 / 3.0
        Q[:3, 3:] = Q[3:, :3] = np.eye(3) * q * dt**2 / 2.0
        Q[3:, 3:] = np.eye(3) * q * dt
        return F @ self._x, F @ self._P @ F.T + Q

    def _state(
        self,
        t: float,
        z: FloatArray,
        accepted: bool,
        reset: bool,
        d2: float,
        x: FloatArray | None = None,
        P: FloatArray | None = None,
    ) -> TrackedState:
        x = self._x if x is None else x
        P = self._P if P is None else P
        assert x is not None
        return TrackedState(
            t=t,
            raw_position=z,
            position=x[:3].copy(),
            velocity=x[3:].copy(),
            covariance=P[:3, :3].copy(),
            accepted=accepted,
            reset=reset,
            mahalanobis2=d2,
        )

    def update(self, t: float, position: ArrayLike, covariance: ArrayLike) -> TrackedState:
        """Feed one raw position (3,) metres with covariance (3, 3) m^2 measured at t seconds.

        Returns the tracked state at t: updated when accepted, predicted when gated out, and
        the last accepted state (at its own time) when the measurement is out of order."""
        z = np.asarray(position, dtype=np.float64).reshape(3).copy()
        R = self._measurement_cov(covariance)
        if self._x is None:
            self._start(t, z, R)
            return self._state(t, z, True, True, 0.0)
        if t < self._t:
            return self._state(self._t, z, False, False, float("inf"))
        x_pred, P_pred = self.predict(t)
        S = P_pred[:3, :3] + R
        innov = z - x_pred[:3]
        d2 = float(innov @ np.linalg.solve(S, innov))
        dt = t - self._t
        jump = float(np.linalg.norm(z - self._x[:3]))
        slack = 3.0 * float(np.sqrt(np.trace(R)))
        too_fast = jump > self.max_speed * dt + slack
        if d2 > self.gate_chi2 or too_fast:
            self._rejected += 1
            if self._rejected >= self.reset_after:
                self._start(t, z, R)
                return self._state(t, z, True, True, d2)
            return self._state(t, z, False, False, d2, x_pred, P_pred)
        K = P_pred[:, :3] @ np.linalg.inv(S)
        self._x = x_pred + K @ innov
        IKH = np.eye(6)
        IKH[:, :3] -= K
        # Joseph form keeps P symmetric and positive.
        self._P = IKH @ P_pred @ IKH.T + K @ R @ K.T
        self._t = t
        self._rejected = 0
        return self._state(t, z, True, False, d2)
