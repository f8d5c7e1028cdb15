"""Constant-velocity Kalman filters for boxes, as in SORT (Bewley et al. 2016).

State per track (7,): ``[u, v, s, r, du, dv, ds]`` -- box centre (px), area (px^2), aspect
ratio w/h (unitless, modelled as constant, as the paper says), and the per-frame velocities of
centre and area. Measurement (4,): ``[u, v, s, r]``. One time step is one frame.

Two interchangeable banks hold the filters of all live tracks:

- :class:`VectorisedBoxFilters` keeps every track's state in one (T, 7) array and covariance in
  one (T, 7, 7) array, and runs predict/update for all tracks in a few batched numpy calls.
- :class:`FilterpyBoxFilters` keeps one ``filterpy.kalman.KalmanFilter`` per track and loops in
  Python: the straightforward reference. Both use the matrices of :func:`box_model`, and the
  tests check that they agree to round-off.

The model matrices are built with filterpy (``Q_discrete_white_noise``), so the filter is the
one its documentation describes; only the batching is ours.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

DIM_X = 7
DIM_Z = 4


@dataclass(frozen=True)
class BoxModel:
    """The matrices of the box filter (float64).

    Attributes:
        F: (7, 7) state transition for one frame.
        H: (4, 7) measurement matrix (picks ``u, v, s, r``).
        Q: (7, 7) process noise covariance per frame.
        R: (4, 4) measurement noise covariance.
        P0: (7, 7) covariance of a track created from one detection.
    """

    F: np.ndarray
    H: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    P0: np.ndarray


def box_model(
    *,
    centre_std_px: float = 2.0,
    area_std_px2: float = 100.0,
    ratio_std: float = 0.1,
    centre_accel_std: float = 0.5,
    area_accel_std: float = 1.0,
    ratio_drift_std: float = 1e-3,
    initial_velocity_std: float = 100.0,
) -> BoxModel:
    """Build the constant-velocity box model.

    Args:
        centre_std_px: detector noise on the box centre, px: a detector localises a 30-150 px
            box to a couple of pixels, so the filtered centre stays close to the detections.
        area_std_px2: detector noise on the area, px^2: about 6 % of a 40 x 40 px peg and
            well under 1 % of a pedestrian box, so the filter follows the measured size; the
            area velocity, not the raw area, is what carries a box through a miss.
        ratio_std: detector noise on w/h. Aspect ratio is modelled as constant (SORT paper),
            so the ratio moves only slowly towards the measurements.
        centre_accel_std: white-noise acceleration of the centre, px/frame^2: how much a
            target may change its image velocity between frames; walking people and slowly
            moved pegs change it by well under a pixel per frame.
        area_accel_std: white-noise acceleration of the area, px^2/frame^2; kept low so one
            jittery box size does not become a fast shrink that collapses a coasting track.
        ratio_drift_std: random walk of w/h per frame; tiny because the ratio is constant.
        initial_velocity_std: prior std of the velocities of a new track, px/frame (px^2 per
            frame for area): large, since one detection says nothing about motion and the
            second matched detection should set the velocity almost entirely.

    Returns:
        The :class:`BoxModel`.
    """
    F = np.eye(DIM_X)
    F[0, 4] = F[1, 5] = F[2, 6] = 1.0  # position += velocity * (1 frame)
    H = np.eye(DIM_Z, DIM_X)
    R = np.diag([centre_std_px**2, centre_std_px**2, area_std_px2**2, ratio_std**2])
    Q = np.zeros((DIM_X, DIM_X))
    # Discrete white-noise acceleration blocks (position, velocity) for u, v and s.
    for pos, vel, std in ((0, 4, centre_accel_std), (1, 5, centre_accel_std), (2, 6, area_accel_std)):
        block = Q_discrete_white_noise(dim=2, dt=1.0, var=std**2)
        Q[np.ix_([pos, vel], [pos, vel])] = block
    Q[3, 3] = ratio_drift_std**2
    P0 = np.zeros((DIM_X, DIM_X))
    P0[:4, :4] = R  # a new track knows its box as well as the detector measured it
    P0[4:, 4:] = np.eye(3) * initial_velocity_std**2
    return BoxModel(F=F, H=H, Q=Q, R=R, P0=P0)


def _guard_area_velocity(x: np.ndarray) -> None:
    """Stop an area velocity that would make the predicted area non-positive (in place).

    Args:
        x: float (T, 7) states.
    """
    shrinking_to_nothing = x[:, 2] + x[:, 6] <= 0
    x[shrinking_to_nothing, 6] = 0.0


class VectorisedBoxFilters:
    """All tracks' Kalman filters in batched arrays (see module docstring).

    Attributes:
        x: float64 (T, 7) states.
        P: float64 (T, 7, 7) covariances.
    """

    def __init__(self, model: BoxModel):
        self.model = model
        self.x = np.zeros((0, DIM_X))
        self.P = np.zeros((0, DIM_X, DIM_X))
        self._I = np.eye(DIM_X)

    def __len__(self) -> int:
        return len(self.x)

    def add(self, z: np.ndarray) -> None:
        """Start filters at measurements ``z`` float (K, 4) ``[u, v, s, r]`` (zero velocity)."""
        x = np.zeros((len(z), DIM_X))
        x[:, :4] = z
        self.x = np.concatenate([self.x, x])
        self.P = np.concatenate([self.P, np.broadcast_to(self.model.P0, (len(z), DIM_X, DIM_X))])

    def keep(self, mask: np.ndarray) -> None:
        """Keep only the filters where bool (T,) ``mask`` is true (order preserved)."""
        self.x = self.x[mask]
        self.P = self.P[mask]

    def place(self, row: int, z: np.ndarray) -> None:
        """Put filter ``row`` at measurement-space state ``z`` (4,) ``[u, v, s, r]``, at rest
        (zero velocities; the covariance is kept): an object moved by a known amount."""
        self.x[row, :DIM_Z] = z
        self.x[row, DIM_Z:] = 0.0

    def predict(self) -> None:
        """Advance every filter by one frame."""
        if len(self.x) == 0:
            return
        x = self.x.copy()
        _guard_area_velocity(x)
        F, Q = self.model.F, self.model.Q
        self.x = x @ F.T
        self.P = F @ self.P @ F.T + Q

    def update(self, rows: np.ndarray, z: np.ndarray) -> None:
        """Correct the filters at int (K,) ``rows`` with measurements float (K, 4).

        Uses the Joseph form ``P = (I - KH) P (I - KH)^T + K R K^T``, as filterpy does, so
        the covariance stays symmetric positive definite.
        """
        if len(rows) == 0:
            return
        H, R = self.model.H, self.model.R
        x = self.x[rows]
        P = self.P[rows]
        PHt = P[:, :, :DIM_Z]  # P H^T, since H selects the first four state entries
        S = P[:, :DIM_Z, :DIM_Z] + R
        # K = P H^T S^-1, solved as S K^T = (P H^T)^T (S is symmetric).
        K = np.linalg.solve(S, PHt.transpose(0, 2, 1)).transpose(0, 2, 1)
        y = z - x[:, :DIM_Z]
        x = x + np.einsum("kij,kj->ki", K, y)
        I_KH = self._I - K @ H
        P = I_KH @ P @ I_KH.transpose(0, 2, 1) + K @ R @ K.transpose(0, 2, 1)
        self.x[rows] = x
        self.P[rows] = P


class FilterpyBoxFilters:
    """One ``filterpy.kalman.KalmanFilter`` per track, updated in a Python loop.

    The same interface and model as :class:`VectorisedBoxFilters`; the reference
    implementation and the benchmark baseline.
    """

    def __init__(self, model: BoxModel):
        self.model = model
        self.filters: list[KalmanFilter] = []

    def __len__(self) -> int:
        return len(self.filters)

    @property
    def x(self) -> np.ndarray:
        """float64 (T, 7) states."""
        if not self.filters:
            return np.zeros((0, DIM_X))
        return np.stack([kf.x[:, 0] for kf in self.filters])

    @property
    def P(self) -> np.ndarray:
        """float64 (T, 7, 7) covariances."""
        if not self.filters:
            return np.zeros((0, DIM_X, DIM_X))
        return np.stack([kf.P for kf in self.filters])

    def add(self, z: np.ndarray) -> None:
        for zi in z:
            kf = KalmanFilter(dim_x=DIM_X, dim_z=DIM_Z)
            kf.F = self.model.F.copy()
            kf.H = self.model.H.copy()
            kf.Q = self.model.Q.copy()
            kf.R = self.model.R.copy()
            kf.P = self.model.P0.copy()
            kf.x[:DIM_Z, 0] = zi
            self.filters.append(kf)

    def keep(self, mask: np.ndarray) -> None:
        self.filters = [kf for kf, k in zip(self.filters, mask) if k]

    def place(self, row: int, z: np.ndarray) -> None:
        kf = self.filters[int(row)]
        kf.x[:DIM_Z, 0] = z
        kf.x[DIM_Z:, 0] = 0.0

    def predict(self) -> None:
        for kf in self.filters:
            if kf.x[2, 0] + kf.x[6, 0] <= 0:  # same guard as _guard_area_velocity
                kf.x[6, 0] = 0.0
            kf.predict()

    def update(self, rows: np.ndarray, z: np.ndarray) -> None:
        for r, zi in zip(rows, z):
            self.filters[int(r)].update(zi)


#: Kalman bank implementations by name (the ``kalman`` config key).
KALMAN_BANKS = {"vectorised": VectorisedBoxFilters, "filterpy": FilterpyBoxFilters}
