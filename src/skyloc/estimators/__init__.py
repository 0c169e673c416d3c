"""Position estimators, one file each, chosen by name from one registry (`learn`, `localise`, the config and
`benchmark` all list these same names).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Callable

import numpy as np

from skyloc.errors import SkylocError
from skyloc.estimators.base import ContinualEstimator, Estimator, Model
from skyloc.estimators.bitnet import NetEstimator
from skyloc.estimators.ewc import EwcEstimator
from skyloc.estimators.nearest import NearestEstimator, NearestModel
from skyloc.estimators.orb import OrbEstimator, OrbModel
from skyloc.estimators.posenet import PoseNetEstimator
from skyloc.estimators.replay import ReplayEstimator
from skyloc.estimators.svr import SvrEstimator, SvrModel
from skyloc.mapstore import fitted

if TYPE_CHECKING:
    from skyloc.config import EstimatorConfig

__all__ = ["ESTIMATORS", "ContinualEstimator", "Estimator", "Model", "NearestEstimator", "NearestModel",
           "OrbEstimator", "OrbModel",
           "SvrEstimator", "SvrModel", "check_kind", "learnt_rows", "make_estimator"]


def _svr(config: EstimatorConfig) -> Estimator:
    return SvrEstimator(config.C, config.epsilon_m)


def _single(config: EstimatorConfig) -> Estimator:
    return SvrEstimator(config.C, config.epsilon_m, kind="single", scope="map")


def _nearest(config: EstimatorConfig) -> Estimator:
    return NearestEstimator()


def _net(binary: bool, scope: str) -> Callable[[EstimatorConfig], Estimator]:
    def make(config: EstimatorConfig) -> Estimator:
        kind = ("bitnet" if binary else "cnn4") + ("-single" if scope == "map" else "")
        return NetEstimator(binary, config.epochs, config.lr, config.net_input_size, seed=config.seed, kind=kind,
                            scope=scope)
    return make


def _replay(snapshots: bool) -> Callable[[EstimatorConfig], Estimator]:
    def make(config: EstimatorConfig) -> Estimator:
        return ReplayEstimator(snapshots, config.replay_classes, config.replay_memory, config.replay_epochs,
                               config.lr, config.replay_batch, config.seed,
                               kind="replay" if snapshots else "replay-single")
    return make


def _posenet(config: EstimatorConfig) -> Estimator:
    return PoseNetEstimator(config.epochs, config.lr, seed=config.seed)


def _ewc(config: EstimatorConfig) -> Estimator:
    return EwcEstimator(config.epochs, config.lr, ewc_lambda=config.ewc_lambda, seed=config.seed)


def _orb(config: EstimatorConfig) -> Estimator:
    return OrbEstimator()


# name → (factory from the estimator config, one line for --help and the docs)
ESTIMATORS: dict[str, tuple[Callable[[EstimatorConfig], Estimator], str]] = {
    "svr": (_svr, "three RBF SVRs (x, y, z) per sub-map, the papers' headline method"),
    "single": (_single, "the same SVRs on the whole map (papers' SVR-single baseline)"),
    "nearest": (_nearest, "GPS of the most similar training frame (retrieval baseline)"),
    "bitnet": (_net(True, "submap"), "BitNet per sub-map: 4 binarised conv layers on pixels, 8-bit activations (001)"),
    "bitnet-single": (_net(True, "map"), "the same BitNet on the whole map (001's single-model baseline)"),
    "cnn4": (_net(False, "submap"), "the unbinarised 4-layer network per sub-map (000/001 NN-multiple)"),
    "cnn4-single": (_net(False, "map"), "the unbinarised 4-layer network on the whole map (NN-single)"),
    "replay": (_replay(True), "AR1* latent replay classifier, a snapshot per sub-map picked by the search (002-004)"),
    "replay-single": (_replay(False), "the same AR1* classifier, one model updated at every sub-map (003/004)"),
    "posenet": (_posenet, "PoseNet: a regression head on the frozen backbone, trained on the whole map"),
    "posenet-ewc": (_ewc, "PoseNet's head trained sub-map after sub-map with elastic weight consolidation (003)"),
    "orb": (_orb, "ORB bag of words + RANSAC relocalisation to a training frame, or a break (ORB-SLAM2 baseline)"),
}


def check_kind(kind: str, where: str = "config") -> None:
    """SkylocError starting with `where` (the file the name came from) unless `kind` is an estimator."""
    if kind not in ESTIMATORS:
        raise SkylocError(f"{where}: estimator.kind must be one of {', '.join(ESTIMATORS)}, not {kind!r}")


def make_estimator(config: EstimatorConfig) -> Estimator:
    """The estimator of the configured kind."""
    check_kind(config.kind)
    return ESTIMATORS[config.kind][0](config)


def learnt_rows(estimator: Estimator | ContinualEstimator, rotations: np.ndarray) -> np.ndarray:
    """Which samples of a sub-map an estimator learns, from the rotation each was learnt turned by
    (`skyloc.mapstore.Submap.rotations`): every one for the nearest frame (retrieval: a turned query finds the
    turned copy, and nothing is fitted across copies), those at `mapstore.FITTED_TURNS` for every other (without
    the 180° copies a return over the outbound track is 26 m off, not < 10 m: tests/test_learner.py)."""
    return np.ones(len(rotations), bool) if isinstance(estimator, NearestEstimator) else fitted(rotations)
