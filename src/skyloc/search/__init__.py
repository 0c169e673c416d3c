"""Which sub-map a query belongs to: every search by name, one registry (`--search`, the config and
`benchmark` list these same names). Each has `add(submap, keyframe_histograms, keyframe_features)` and
`remove(submap)` (a refitted cell's sub-map is removed, then added again) and
`search(histogram, feature, weigh=None) -> Match`, where `weigh(owners, distances)` may re-score the candidates'
distances first (the sequence filter's prior, `skyloc.search.sequence`).
"""

from __future__ import annotations

from typing import Callable, Protocol

import numpy as np

from skyloc.errors import SkylocError
from skyloc.mapstore import Submap, fitted
from skyloc.search.hierarchical import HierarchicalSearch
from skyloc.search.keyframe import Match, Recogniser
from skyloc.search.ranges import RangeSearch

__all__ = ["SEARCHES", "Search", "Match", "add_submap", "check_method", "make_search", "needs_histogram"]


class Search(Protocol):
    def add(self, submap: int, keyframe_histograms: np.ndarray, keyframe_features: np.ndarray) -> None: ...

    def remove(self, submap: int) -> None: ...

    def search(self, histogram: np.ndarray | None, feature: np.ndarray, weigh=None) -> Match: ...


# name → (factory, whether a query needs its colour histogram, one line for --help and the docs)
SEARCHES: dict[str, tuple[Callable[[], Search], bool, str]] = {
    "cnn": (lambda: Recogniser("cnn"), False, "nearest keyframe by cosine over CNN features (our default)"),
    "histogram": (lambda: Recogniser("histogram"), True, "nearest keyframe by χ² over colour histograms (003/004)"),
    "ranges": (RangeSearch, False, "sub-map whose per-dimension CNN feature ranges fit the query best (000–002)"),
    "hierarchical": (HierarchicalSearch, True, "histogram shortlist of 3 sub-maps, CNN keyframe decides (002)"),
}


def check_method(name: str, where: str = "config") -> None:
    """SkylocError starting with `where` (the file the name came from) unless `name` is a search."""
    if name not in SEARCHES:
        raise SkylocError(f"{where}: search.method must be one of {', '.join(SEARCHES)}, not {name!r}")


def make_search(name: str) -> Search:
    """An empty search of the named kind."""
    check_method(name)
    return SEARCHES[name][0]()


def needs_histogram(name: str) -> bool:
    return SEARCHES[name][1]


# Searches that pool a sub-map's keyframes into one summary (the ranges' per-dimension box) take the keyframes at
# `mapstore.FITTED_TURNS` only: the quarter-turned copies widen every box until it holds every query (sub-map
# accuracy on tests/test_search_ranges.py's line, out / home turned 180°: 0.27 / 0.21 with every quarter turn,
# 0.67 / 0.64 at 0° and 180°, 0.87 / 0.00 at 0° alone). The nearest-keyframe searches keep every learnt turn: a
# query under any heading finds its sub-map (docs/robustness.md).
POOLING = ("ranges",)


def add_submap(search: Search, name: str, submap: Submap) -> None:
    """A sub-map's keyframes join the search `name` (at every learnt rotation, or at FITTED_TURNS where it pools)."""
    keep = np.ones(len(submap.keyframes), bool) if name not in POOLING else fitted(submap.rotations[submap.keyframes])
    search.add(submap.id, submap.keyframe_histograms[keep], submap.features[submap.keyframes[keep]])
