"""Benchmark method names, in two pipelines.

- `papers:<estimator>[/<search>]`: a method as the papers published it: their search (`PAPERS_SEARCHES`), their
  estimator, no registration or camera model (`Config.papers()`, whatever the base configuration says of those);
- `<estimator>[/<search>]`: our pipeline, the base configuration (by default search + verification + camera
  model) over the estimator.

Per-sub-map estimators take a search (`<estimator>/<search>`), the others none. The names come from the
registries (`skyloc.estimators.ESTIMATORS`, `skyloc.search.SEARCHES`), so a new estimator or search is benchmarked
as soon as it is registered.
"""

from __future__ import annotations

from skyloc.config import Config, EstimatorConfig
from skyloc.errors import SkylocError
from skyloc.estimators import ESTIMATORS, make_estimator
from skyloc.search import SEARCHES

PAPERS = "papers"
SKYLOC = "skyloc"
PREFIX = f"{PAPERS}:"
OUR_SEARCHES = ("cnn",)  # ours, not in the papers; every other registered search is one of theirs
PAPERS_SEARCHES = tuple(s for s in SEARCHES if s not in OUR_SEARCHES)


def searches_submaps(estimator: str) -> bool:
    """Whether a query goes through the sub-map search: per-sub-map models, or continual ones that keep a
    snapshot per sub-map (multi-model)."""
    e = make_estimator(EstimatorConfig(kind=estimator))
    return e.scope == "submap" or (e.scope == "continual" and bool(getattr(e, "snapshots", False)))


def split(method: str) -> tuple[str, str, str | None]:
    """(pipeline, estimator, search or None) of a method name."""
    pipeline = PAPERS if method.startswith(PREFIX) else SKYLOC
    estimator, _, search = method.removeprefix(PREFIX).partition("/")
    return pipeline, estimator, search or None


def name(pipeline: str, estimator: str, search: str | None) -> str:
    base = estimator if search is None else f"{estimator}/{search}"
    return PREFIX + base if pipeline == PAPERS else base


def _searches(pipeline: str) -> tuple[str, ...]:
    return PAPERS_SEARCHES if pipeline == PAPERS else tuple(SEARCHES)


def all_methods(pipelines: tuple[str, ...] = (PAPERS, SKYLOC)) -> list[str]:
    """Every estimator, per-sub-map ones with every search of the pipeline, in registry order; papers' first."""
    return [name(p, e, s) for p in pipelines for e in ESTIMATORS
            for s in (_searches(p) if searches_submaps(e) else [None])]


def parse_methods(text: str) -> list[str]:
    """'all', 'papers', 'skyloc' or a comma-separated list of estimators (every search of the pipeline for
    per-sub-map ones) and estimator/search, each optionally prefixed 'papers:'."""
    methods: list[str] = []
    for item in (t.strip() for t in text.split(",")):
        if not item:
            continue
        if item in ("all", PAPERS, SKYLOC):
            names = all_methods((PAPERS, SKYLOC) if item == "all" else (item,))
            methods.extend(n for n in names if n not in methods)
            continue
        pipeline, estimator, search = split(item)
        if estimator not in ESTIMATORS:
            raise SkylocError(f"--methods: unknown estimator {estimator!r} (known: {', '.join(ESTIMATORS)})")
        per_submap = searches_submaps(estimator)
        if search and search not in SEARCHES:
            raise SkylocError(f"--methods: unknown search {search!r} (known: {', '.join(SEARCHES)})")
        if search and pipeline == PAPERS and search not in PAPERS_SEARCHES:
            raise SkylocError(f"--methods: {search} is our search, not the papers' "
                              f"(theirs: {', '.join(PAPERS_SEARCHES)})")
        if search and not per_submap:
            raise SkylocError(f"--methods: {estimator} models the whole map; it has no sub-map search")
        names = [name(pipeline, estimator, s) for s in ([search] if search else _searches(pipeline))] \
            if per_submap else [name(pipeline, estimator, None)]
        methods.extend(n for n in names if n not in methods)
    if not methods:
        raise SkylocError("--methods: no method named")
    return methods


def group_by_estimator(methods: list[str]) -> dict[tuple[str, str], list[str | None]]:
    """(pipeline, estimator) → the searches to evaluate its map with ([None] for whole-map estimators), in
    first-seen order: one learnt map each."""
    groups: dict[tuple[str, str], list[str | None]] = {}
    for m in methods:
        pipeline, estimator, search = split(m)
        groups.setdefault((pipeline, estimator), []).append(search)
    return groups


def papers_config(base: Config) -> Config:
    """The base configuration with every setting in which the papers' pipeline differs from ours set as theirs
    (`Config.papers()`: their search, no learnt rotations, no registration, every frame learnt)."""
    ours, theirs = Config().to_dict(), Config.papers().to_dict()
    merged = base.to_dict()
    for section, values in theirs.items():
        for key, value in values.items():
            if ours[section][key] != value:
                merged[section][key] = value
    return Config.from_dict(merged)
