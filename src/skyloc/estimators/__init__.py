"""Position estimators, one file each, chosen by name from one registry (`learn`, `localise`, the config and
`benchmark` all list these same names).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Callable

from skyloc.estimators.base import Estimator, Model
from skyloc.estimators.nearest import NearestEstimator, NearestModel
from skyloc.estimators.svr import SvrEstimator, SvrModel

if TYPE_CHECKING:
    from skyloc.config import EstimatorConfig

__all__ = ["ESTIMATORS", "Estimator", "Model", "NearestEstimator", "NearestModel", "SvrEstimator", "SvrModel",
           "make_estimator"]


def _svr(config: EstimatorConfig) -> Estimator:
    return SvrEstimator(config.C, config.epsilon_m)


def _single(config: EstimatorConfig) -> Estimator:
    return SvrEstimator(config.C, config.epsilon_m, kind="single", scope="map")


def _nearest(config: EstimatorConfig) -> Estimator:
    return NearestEstimator()


# name → (factory from the estimator config, one line for --help and the docs)
ESTIMATORS: dict[str, tuple[Callable[[EstimatorConfig], Estimator], str]] = {
    "svr": (_svr, "three RBF SVRs (x, y, z) per sub-map, the papers' headline method"),
    "single": (_single, "the same SVRs on the whole map (papers' SVR-single baseline)"),
    "nearest": (_nearest, "GPS of the most similar training frame (retrieval baseline)"),
}


def make_estimator(config: EstimatorConfig) -> Estimator:
    """The estimator of the configured kind."""
    return ESTIMATORS[config.kind][0](config)
