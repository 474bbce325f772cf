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

The filter's arithmetic (prediction, gate, Joseph-form update) is one compiled numba kernel
(`_kalman_step`, scalar loops on the 6 x 6 matrices; see robust_kernel.py for why): the fusion
updates a tracker per pose, and numpy on 6 x 6 arrays costs its call overhead, about 130 us an
update against about 10 us compiled.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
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


@numba.njit(cache=True)
def _measurement_cov(R: FloatArray, floor: float) -> FloatArray:
    """(R + R^T) / 2 + floor I of a (3, 3) covariance; 1e6 I + floor I when R is not finite."""
    finite = True
    for i in range(3):
        for j in range(3):
            finite = finite and math.isfinite(R[i, j])
    out = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            out[i, j] = 0.5 * (R[i, j] + R[j, i]) if finite else (1e6 if i == j else 0.0)
        out[i, i] += floor
    return out


@numba.njit(cache=True)
def _predict(x: FloatArray, P: FloatArray, dt: float, q: float) -> tuple[FloatArray, FloatArray]:
    """x (6,), P (6, 6) -> F x, F P F^T + Q for a step of dt seconds, spectral density q."""
    xp = x.copy()
    for i in range(3):
        xp[i] += dt * x[i + 3]
    # F P F^T with F = [[I, dt I], [0, I]]: first rows/columns gain dt times the velocity ones
    T = P.copy()
    for i in range(3):
        for j in range(6):
            T[i, j] += dt * P[i + 3, j]
    Pp = T.copy()
    for i in range(6):
        for j in range(3):
            Pp[i, j] += dt * T[i, j + 3]
    q3, q2, q1 = q * dt**3 / 3.0, q * dt**2 / 2.0, q * dt
    for i in range(3):
        Pp[i, i] += q3
        Pp[i, i + 3] += q2
        Pp[i + 3, i] += q2
        Pp[i + 3, i + 3] += q1
    return xp, Pp


@numba.njit(cache=True)
def _kalman_step(
    x: FloatArray, P: FloatArray, dt: float, q: float, z: FloatArray, R: FloatArray
) -> tuple[FloatArray, FloatArray, float, float, FloatArray, FloatArray]:
    """Prediction by dt, the gate and the update with measurement z (3,), covariance R (3, 3):
    returns x_pred (6,), P_pred (6, 6), the squared Mahalanobis distance of the innovation,
    the jump |z - x[:3]| (metres), and the updated x (6,), P (6, 6) (Joseph form)."""
    xp, Pp = _predict(x, P, dt, q)
    S = Pp[:3, :3] + R
    c00 = S[1, 1] * S[2, 2] - S[1, 2] * S[2, 1]
    c01 = S[1, 2] * S[2, 0] - S[1, 0] * S[2, 2]
    c02 = S[1, 0] * S[2, 1] - S[1, 1] * S[2, 0]
    det = S[0, 0] * c00 + S[0, 1] * c01 + S[0, 2] * c02
    Si = np.empty((3, 3))
    Si[0, 0], Si[1, 0], Si[2, 0] = c00 / det, c01 / det, c02 / det
    Si[0, 1] = (S[0, 2] * S[2, 1] - S[0, 1] * S[2, 2]) / det
    Si[1, 1] = (S[0, 0] * S[2, 2] - S[0, 2] * S[2, 0]) / det
    Si[2, 1] = (S[0, 1] * S[2, 0] - S[0, 0] * S[2, 1]) / det
    Si[0, 2] = (S[0, 1] * S[1, 2] - S[0, 2] * S[1, 1]) / det
    Si[1, 2] = (S[0, 2] * S[1, 0] - S[0, 0] * S[1, 2]) / det
    Si[2, 2] = (S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]) / det
    innov = z - xp[:3]
    d2 = 0.0
    jump2 = 0.0
    for i in range(3):
        jump2 += (z[i] - x[i]) ** 2
        for j in range(3):
            d2 += innov[i] * Si[i, j] * innov[j]
    K = np.zeros((6, 3))
    for i in range(6):
        for j in range(3):
            for k in range(3):
                K[i, j] += Pp[i, k] * Si[k, j]
    xn = xp.copy()
    for i in range(6):
        for j in range(3):
            xn[i] += K[i, j] * innov[j]
    IKH = np.eye(6)
    for i in range(6):
        for j in range(3):
            IKH[i, j] -= K[i, j]
    A = np.zeros((6, 6))  # IKH P_pred
    for i in range(6):
        for j in range(6):
            for k in range(6):
                A[i, j] += IKH[i, k] * Pp[k, j]
    KR = np.zeros((6, 3))
    for i in range(6):
        for j in range(3):
            for k in range(3):
                KR[i, j] += K[i, k] * R[k, j]
    Pn = np.zeros((6, 6))  # A IKH^T + K R K^T
    for i in range(6):
        for j in range(6):
            s = 0.0
            for k in range(6):
                s += A[i, k] * IKH[j, k]
            for k in range(3):
                s += KR[i, k] * K[j, k]
            Pn[i, j] = s
    return xp, Pp, d2, math.sqrt(jump2), xn, Pn


@numba.njit(cache=True)
def _measured_step(
    x: FloatArray, P: FloatArray, dt: float, q: float, z: FloatArray, cov: FloatArray, floor: float
) -> tuple[float, float, float, FloatArray, FloatArray]:
    """`_measurement_cov` R of cov (3, 3) and `_kalman_step` with it, in one call: returns
    R's trace, the squared Mahalanobis distance, the jump and the updated x (6,), P (6, 6).
    The prediction and R are not returned (each returned array costs its boxing): a caller
    that needs them (a rejected or reset measurement) computes them again with `_predict` and
    `_measurement_cov`, the same arithmetic on the same inputs."""
    R = _measurement_cov(cov, floor)
    _, _, d2, jump, xn, Pn = _kalman_step(x, P, dt, q, z, R)
    return R[0, 0] + R[1, 1] + R[2, 2], d2, jump, xn, Pn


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
        return _measurement_cov(R, self.min_meas_std**2)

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
        return _predict(self._x, self._P, max(t - self._t, 0.0), self.accel_std**2)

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
        z = np.array(position, dtype=np.float64).reshape(3)  # a copy
        if self._x is None:
            self._start(t, z, self._measurement_cov(covariance))
            return self._state(t, z, True, True, 0.0)
        if t < self._t:
            return self._state(self._t, z, False, False, float("inf"))
        dt = t - self._t
        cov = np.ascontiguousarray(covariance, dtype=np.float64).reshape(3, 3)
        trace_R, d2, jump, x_new, P_new = _measured_step(
            self._x, self._P, dt, self.accel_std**2, z, cov, self.min_meas_std**2
        )
        slack = 3.0 * math.sqrt(trace_R)
        too_fast = jump > self.max_speed * dt + slack
        if d2 > self.gate_chi2 or too_fast:
            self._rejected += 1
            if self._rejected >= self.reset_after:
                self._start(t, z, _measurement_cov(cov, self.min_meas_std**2))
                return self._state(t, z, True, True, d2)
            x_pred, P_pred = _predict(self._x, self._P, dt, self.accel_std**2)
            return self._state(t, z, False, False, d2, x_pred, P_pred)
        self._x, self._P = x_new, P_new  # Joseph form: P stays symmetric and positive
        self._t = t
        self._rejected = 0
        return self._state(t, z, True, False, d2)
