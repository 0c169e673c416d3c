"""A sub-map's frame factors: each training frame's pixel → east/north map (metres per pixel and rotation, one complex
factor), fitted from the registrations between its frames and their GPS baselines when the sub-map closes.

A registration of frame i to frame j gives j's centre in i's pixels (`register.relation`'s offset); the GPS tags
give the same baseline in metres: factor_i · offset_ij ≈ ground_j − ground_i. Frame by frame that is a least squares
per frame (`factors_from_pairs`); with the registrations' relative rotations and scales (factor_i = factor_j · m_ij)
every factor of the sub-map is fitted at once (`_joint_factors`), far surer than one baseline. `explains_gps` checks
a fit against the baselines (a joint fit of contradicting registrations can shrink every factor towards 0).
"""

from __future__ import annotations

import numpy as np

RELATION_WEIGHT = 30.0  # see _joint_factors
PAIR_BASELINE_M = 5.0  # `explains_gps`: baselines shorter than this are GPS noise as much as distance
GPS_MISFIT = 0.5  # ... and the median misfit, as a share of the baseline, beyond which factors are degenerate


def factors_from_pairs(positions: np.ndarray, offsets: dict[tuple[int, int], complex],
                       relations: dict[tuple[int, int], complex] | None = None) -> np.ndarray:
    """Per frame i, the complex factor turning a pixel offset in it into an east/north offset in metres (scale
    and rotation), fitted by least squares on `offsets[(i, j)]` (frame j's centre in frame i); NaN without any.

    With `relations[(i, j)] = m` (factor_i = factor_j · m, from registering i to j) all factors of the sub-map
    are fitted together: a registration gives two frames' relative rotation to a small fraction of a degree,
    while one GPS baseline of ~10 m, shifted by a degree of camera tilt at 80 m (1.4 m), gives it to ~8°; tied
    together, every baseline of the sub-map constrains every factor.
    """
    if relations:
        return _joint_factors(positions, offsets, relations)
    factors = np.full(len(positions), np.nan, complex)
    ground = positions[:, 0] + 1j * positions[:, 1]
    for i in range(len(positions)):
        pairs = [(offset, ground[j] - ground[i]) for (k, j), offset in offsets.items() if k == i and abs(offset) > 1]
        if pairs:  # metres ≈ factor · pixels
            p, m = np.array(pairs).T
            factors[i] = np.vdot(p, m) / np.vdot(p, p)
    return factors


def explains_gps(positions: np.ndarray, offsets: dict[tuple[int, int], complex], factors: np.ndarray) -> bool:
    """Whether fitted factors explain a sub-map's GPS baselines: the median over its registrations (baselines of at
    least PAIR_BASELINE_M) of |factor_i · offset_ij − baseline_ij| / |baseline_ij| is at most GPS_MISFIT. A joint
    fit whose registrations contradict each other (a loop of chance or banked-turn registrations) can shrink every
    factor towards 0, leaving the GPS unexplained; a frame-by-frame fit cannot."""
    ground = positions[:, 0] + 1j * positions[:, 1]
    misfit = []
    for (i, j), z in offsets.items():
        baseline = ground[j] - ground[i]
        if abs(baseline) >= PAIR_BASELINE_M and np.isfinite(factors[i]):
            misfit.append(abs(factors[i] * z - baseline) / abs(baseline))
    return not misfit or float(np.median(misfit)) <= GPS_MISFIT


def _joint_factors(positions: np.ndarray, offsets: dict[tuple[int, int], complex],
                   relations: dict[tuple[int, int], complex]) -> np.ndarray:
    """Complex least squares over every factor at once: GPS rows f_i · offset_ij = ground_j − ground_i (metres),
    registration rows (f_i − f_j · m_ij) · L · w = 0, L a typical pixel offset (the rows are then in metres) and
    w = RELATION_WEIGHT: a registration's metres are that much surer than a GPS baseline's."""
    n = len(positions)
    ground = positions[:, 0] + 1j * positions[:, 1]
    gps = [(i, j, z) for (i, j), z in offsets.items() if abs(z) > 1]
    if not gps:
        return np.full(n, np.nan, complex)
    scale = RELATION_WEIGHT * float(np.median([abs(z) for _, _, z in gps]))
    rows, rhs = [], []
    for i, j, z in gps:
        row = np.zeros(n, complex)
        row[i] = z
        rows.append(row)
        rhs.append(ground[j] - ground[i])
    for (i, j), m in relations.items():
        row = np.zeros(n, complex)
        row[i], row[j] = scale, -scale * m
        rows.append(row)
        rhs.append(0.0)
    factors = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)[0]
    known = np.zeros(n, bool)
    known[[i for i, _, _ in gps]] = True
    return np.where(_connected_to(known, relations, n), factors, np.nan)


def _connected_to(known: np.ndarray, relations: dict[tuple[int, int], complex], n: int) -> np.ndarray:
    """Frames joined to a frame with a GPS row by a chain of registrations (the others' factors are unknown)."""
    reached = known.copy()
    for _ in range(n):
        before = reached.copy()
        for i, j in relations:
            if reached[i] or reached[j]:
                reached[i] = reached[j] = True
        if (reached == before).all():
            break
    return reached
