"""Benchmark method names: `<estimator>/<search>` for per-sub-map estimators, the bare estimator otherwise.

They come from the registries (`skyloc.estimators.ESTIMATORS`, `skyloc.search.SEARCHES`), so a new estimator or
search is benchmarked as soon as it is registered.
"""

from __future__ import annotations

from skyloc.config import EstimatorConfig
from skyloc.errors import SkylocError
from skyloc.estimators import ESTIMATORS, make_estimator
from skyloc.search import SEARCHES


def searches_submaps(estimator: str) -> bool:
    """Whether a query goes through the sub-map search: per-sub-map models, or continual ones that keep a
    snapshot per sub-map (multi-model)."""
    e = make_estimator(EstimatorConfig(kind=estimator))
    return e.scope == "submap" or (e.scope == "continual" and bool(getattr(e, "snapshots", False)))


def all_methods() -> list[str]:
    """Every estimator, per-sub-map ones with every search, in registry order."""
    return [f"{e}/{s}" if searches_submaps(e) else e for e in ESTIMATORS
            for s in (SEARCHES if searches_submaps(e) else [None])]


def parse_methods(text: str) -> list[str]:
    """'all' or a comma-separated list of estimators (every search for per-sub-map ones) and estimator/search."""
    if text.strip() == "all":
        return all_methods()
    methods: list[str] = []
    for item in (t.strip() for t in text.split(",")):
        if not item:
            continue
        estimator, _, search = item.partition("/")
        if estimator not in ESTIMATORS:
            raise SkylocError(f"--methods: unknown estimator {estimator!r} (known: {', '.join(ESTIMATORS)})")
        per_submap = searches_submaps(estimator)
        if search and search not in SEARCHES:
            raise SkylocError(f"--methods: unknown search {search!r} (known: {', '.join(SEARCHES)})")
        if search and not per_submap:
            raise SkylocError(f"--methods: {estimator} models the whole map; it has no sub-map search")
        names = [f"{estimator}/{s}" for s in ([search] if search else SEARCHES)] if per_submap else [estimator]
        methods.extend(n for n in names if n not in methods)
    if not methods:
        raise SkylocError("--methods: no method named")
    return methods


def group_by_estimator(methods: list[str]) -> dict[str, list[str | None]]:
    """estimator → the searches to evaluate its map with ([None] for whole-map estimators), in first-seen order."""
    groups: dict[str, list[str | None]] = {}
    for m in methods:
        estimator, _, search = m.partition("/")
        groups.setdefault(estimator, []).append(search or None)
    return groups
