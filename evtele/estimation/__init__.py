"""Estimator E (eq. 3) and the state predictor (eq. 11)."""

from evtele.estimation.base import Estimator, joseph_update
from evtele.estimation.belief import Gaussian
from evtele.estimation.ekf import ExtendedKalmanFilter
from evtele.estimation.kf import KalmanFilter
from evtele.estimation.noise import ConstantNoise, NoiseSchedule, PiecewiseNoise, as_schedule

__all__ = [
    "Estimator",
    "Gaussian",
    "KalmanFilter",
    "ExtendedKalmanFilter",
    "NoiseSchedule",
    "ConstantNoise",
    "PiecewiseNoise",
    "as_schedule",
    "joseph_update",
]
