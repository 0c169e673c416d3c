"""The slow test's Callas flight, for `sigma_m` on a flight no fit saw, and leads for `sigma_m` not in it.

    .venv/bin/python benchmarks/sigma_unseen.py --out DIR                      (data: $SKYLOC_DATA or ../shared/data)
    .venv/bin/python benchmarks/sigma_unseen.py --leads R.json [--evaluate NAME=FILE …]
    .venv/bin/python benchmarks/sigma_unseen.py --leads R.json --attitude [--evaluate …] [--unseen NAME=FILE …]
        [--oracle MAP=M …]

`--out DIR`: the Callas orthophoto flown out and back at 20 m/s, the out leg learnt with its exact GPS and with 3 m
of GPS noise, the exact way back localised on each (as `tests/test_confidence.py`'s `callas_maps`); writes
DIR/exact.json and DIR/noisy.json (`skyloc evaluate --json`'s form), for `fit_confidence.py --evaluate`. No
constant of `sigma_m` is fitted on this flight: it confirms them (docs/confidence.md, "Eighth round").

`--leads R.json` (a `bench_robustness.py --json` file, with `--evaluate` flights as `fit_confidence.py` takes them):
each row's 1σ / 2σ coverage under the defaults and under σ terms measured and not kept, recomputed from each frame's
evidence: the agreeing candidates' spread (k × `spread_m`, on frames where two or more candidates agree), the lever
counted only beyond the frame's half-width, and the formal σ in the registered frame's pixels (÷ `height_ratio`);
then, on the maps whose images and tags disagree, the frames flown the same way and the other way over `georef_k`
and `offset_prior_m`.

`--attitude` (with `--leads`): a σ term for the map's own attitude noise, k × a per-map figure in metres added in
quadrature to a registered frame's σ, over `formal_k`, `lever_px` and k (the other constants at their defaults):
the figure measured (`georef_m`, the map's height disagreement of images and tags, the one pose-fit error a map
stores) and, with `--oracle MAP=M` (a map folder's name and the metres its fitted attitudes cost the base return:
√(learnt² − true²) of `sim_true_poses.py`'s medians), the map's true attitude error: what no measure of it can beat.
Then two per-frame forms: the lever over the 3-D distance between the query's camera and its frame's (the maps'
focal lengths read from R.json's map folders: `bench_robustness.py --out` keeps them), and the registered frame's own
attitude noise, `edge_px` × gsd × √(4 / p − 1) with p its `posed_neighbours` (and the exact simulated frames' coverage
by p). `--unseen NAME=FILE` (`--out`'s JSONs): those flights' coverage under each, not counted. Then each row's
1σ coverage with its 95 % (Wilson) interval: whether its miss of 60–80 % is more than its frames' count can tell;
and each return's 1σ on Callas against the world's, the difference over its standard error.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
from dataclasses import replace
from pathlib import Path

import numpy as np

from skyloc import confidence
from skyloc.config import Config, ConfidenceConfig

DATA = Path(os.environ.get("SKYLOC_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))


def unseen(out: Path) -> None:
    from skyloc.describe import make_describer
    from skyloc.evaluate import evaluate
    from skyloc.io.sources import read_manifest
    from skyloc.learner import learn
    from skyloc.localiser import Localiser
    from skyloc.sim.simulate import SimConfig, simulate

    describer = make_describer(Config().descriptor)
    for name, noise in (("exact", 0.0), ("noisy", 3.0)):
        simulate(DATA / "ortho" / "callas.tif", out / name, SimConfig(speed_mps=20.0, gps_noise_m=(noise, noise, 0.0)),
                 progress=False)
        learn(read_manifest(out / name / "out.csv"), out / f"map-{name}", Config(), describer, progress=False)
        result = evaluate(Localiser(out / f"map-{name}", describer), read_manifest(out / "exact" / "back.csv"),
                          progress=False)
        result["map"] = str(out / f"map-{name}")
        (out / f"{name}.json").write_text(json.dumps(result, default=float))
        print(f"{name}: within 1σ {result['sigma_coverage']['1']:.0%}, 2σ {result['sigma_coverage']['2']:.0%} "
              f"of {result['sigma_coverage']['n']} frames -> {out / f'{name}.json'}")


def leads(rows: dict) -> None:
    from fit_confidence import coverage

    default = ConfidenceConfig()
    real = confidence.sigma_m

    def spread(k: float):
        def sigma(terms, config, registered, outside_map=False):
            s = real(terms, config, registered, outside_map)
            agree = registered and not outside_map and terms.get("registered", 0) >= 2
            return math.hypot(s, k * terms["spread_m"]) if agree else s
        return sigma

    def with_terms(change):
        return lambda terms, config, registered, outside_map=False: real(
            change(dict(terms)) if registered else terms, config, registered, outside_map)

    def beyond(t):
        if np.isfinite(t.get("lever_m", np.nan)):
            t["lever_m"] = max(0.0, t["lever_m"] - t["gsd_m"])
        return t

    def frame_pixels(t):
        r = t.get("height_ratio", np.nan)
        if np.isfinite(r) and r > 0:
            t["formal_m"] = t["formal_m"] / r
        return t

    variants = {"defaults": real, "spread 0.25": spread(0.25), "spread 0.5": spread(0.5), "spread 1": spread(1.0),
                "lever beyond": with_terms(beyond), "formal ÷ ratio": with_terms(frame_pixels)}
    table = {}
    import fit_confidence
    for name, function in variants.items():
        fit_confidence.sigma_m = function
        table[name] = {n: coverage(rows[n], default)[:2] for n in rows}
    fit_confidence.sigma_m = real
    print("1σ / 2σ per row under the defaults and each lead (* on both targets)")
    print(f"  {'':<26}" + "".join(f"{n:>16}" for n in variants))
    for n in rows:
        print(f"  {n:<26}" + "".join(f"{('*' if 0.6 <= c1 <= 0.8 and c2 >= 0.9 else '') + f'{c1:.0%}/{c2:.0%}':>16}"
                                     for c1, c2 in (table[v][n] for v in variants)))
    print(f"  {'on both targets':<26}" + "".join(
        f"{sum(0.6 <= c1 <= 0.8 and c2 >= 0.9 for c1, c2 in table[v].values()):>16d}" for v in variants))


def ways(rows: dict) -> None:
    """The brief's idea of fitting the map's terms on frames flown the same way and the offset prior on turned ones:
    the 1σ coverage of each row's registered frames flown the same way as their frame (turned < 60°) and the other
    way (> 120°), over `georef_k` and `offset_prior_m` (the other constants at their defaults)."""
    from fit_confidence import frame_sigma

    print("1σ of registered frames flown the same way | the other way (n), over georef_k / offset_prior_m")
    for georef, prior in ((5.0, 0.0), (7.0, 0.0), (3.0, 0.0), (2.0, 0.0), (3.0, 2.0), (3.0, 3.0), (5.0, 2.0)):
        config = replace(ConfidenceConfig(), georef_k=georef, offset_prior_m=prior)
        line = []
        for n, frames in rows.items():
            reg = [(e, f) for e, f in frames if f["refined"] and not f["outside_map"] and f["evidence"]
                   and (f["evidence"]["tag_m"] > 0.5 or f["evidence"]["georef_m"] > 0.2)]  # maps that misfit
            turn = np.array([f["evidence"].get("turn_deg", np.nan) for _, f in reg])
            within = np.array([e <= frame_sigma(f, config) for e, f in reg])
            if len(reg):
                line.append(f"{n} " + " | ".join(f"{within[m].mean():.0%} ({m.sum()})" if m.any() else "-"
                                                 for m in (turn < 60, turn > 120)))
        print(f"  georef_k {georef:g}, offset_prior_m {prior:g}: " + "; ".join(line))


def attitude(rows: dict, maps: dict, unseen: dict, oracle: dict[str, float]) -> None:
    from fit_confidence import coverage

    import fit_confidence
    real = confidence.sigma_m

    def term(figure, k: float):
        def sigma(terms, config, registered, outside_map=False):
            s = real(terms, config, registered, outside_map)
            extra = figure(terms)
            return math.hypot(s, k * extra) if registered and not outside_map and np.isfinite(extra) else s
        return sigma

    figures = {"georef_m": lambda t: t["georef_m"]}
    if oracle:
        figures["oracle"] = lambda t: t.get("_oracle_m", 0.0)
    for n in list(rows) + list(unseen):
        for _, f in (rows.get(n) or unseen[n]):
            f["evidence"]["_oracle_m"] = oracle.get(Path(maps[n]).name, 0.0) if f["evidence"] else 0.0
    print("the map's attitude noise as a σ term: rows on both targets (of all but the unseen), the unseen flights' "
          "1σ / 2σ, the rows missed")
    for (figure, measure), formal, lever, k in itertools.product(
            figures.items(), (0.625, 0.75, 0.875, 1.0), (1.5, 2.0), (0.0, 0.5, 1.0, 1.5, 2.0)):
        fit_confidence.sigma_m = term(measure, k)
        grid_line(f"{figure} k {k:g}, formal_k {formal:g}, lever_px {lever:g}", rows, unseen,
                  replace(ConfidenceConfig(), formal_k=formal, lever_px=lever))
    fit_confidence.sigma_m = real
    lever_3d(rows, maps, unseen)
    edge(rows, unseen)
    print("1σ coverage under the defaults, with its 95 % interval (Wilson) and the frames counted")
    def counted(name: str) -> tuple[float, int]:
        """A row's 1σ coverage under the defaults and the frames it counts (those with a σ)."""
        return coverage(rows[name], ConfidenceConfig())[0], sum(
            np.isfinite(fit_confidence.frame_sigma(f, ConfidenceConfig())) for _, f in rows[name])

    for n in rows:
        c1, n_ok = counted(n)
        z = 1.96
        centre = (c1 + z * z / (2 * n_ok)) / (1 + z * z / n_ok)
        half = z * math.sqrt(c1 * (1 - c1) / n_ok + z * z / (4 * n_ok * n_ok)) / (1 + z * z / n_ok)
        low, high = centre - half, centre + half
        verdict = "in the band" if 0.6 <= c1 <= 0.8 else "miss, the band inside the interval" if \
            low <= 0.8 and high >= 0.6 else "miss beyond the interval"
        print(f"  {n:<26}{c1:5.0%}  [{low:.0%}, {high:.0%}] of {n_ok:3d}  {verdict}")
    print("the same return over the two simulated worlds: Callas' 1σ | the world's, and the difference over its "
          "standard error (two proportions, pooled)")
    for n in [n for n in rows if n.startswith("callas:") and "world:" + n[7:] in rows]:
        (a, na), (b, nb) = counted(n), counted("world:" + n[7:])
        pooled = (a * na + b * nb) / (na + nb)
        se = math.sqrt(pooled * (1 - pooled) * (1 / na + 1 / nb))
        print(f"  {n[7:]:<24}{a:5.0%} | {b:4.0%}  z {(b - a) / se if se > 0 else float('nan'):+5.1f}")


def grid_line(label: str, rows: dict, unseen: dict, config: ConfidenceConfig) -> None:
    """One grid point of `--attitude`: the rows on both coverage targets (of `rows`), the unseen flights' 1σ / 2σ
    (not counted) and the rows missed, under `config` and whatever `fit_confidence.sigma_m` is now."""
    from fit_confidence import coverage

    cov = {n: coverage(r, config)[:2] for n, r in {**rows, **unseen}.items()}
    on = [n for n in rows if 0.6 <= cov[n][0] <= 0.8 and cov[n][1] >= 0.9]
    print(f"  {label}: {len(on)} / {len(rows)}; " + ", ".join(f"{n} {cov[n][0]:.0%}/{cov[n][1]:.0%}" for n in unseen)
          + "; missed: " + ", ".join(f"{n} {cov[n][0]:.0%}/{cov[n][1]:.0%}" for n in rows if n not in on))


def focal(folder: str) -> float:
    """A map's median training focal length (image widths) from its sub-maps' fitted cameras (NaN without)."""
    values = [np.load(p)["refine.pose_focal"] for p in sorted(Path(folder).glob("submaps/*.npz"))
              if "refine.pose_focal" in np.load(p).files]
    return float(np.median(np.concatenate(values))) if values else float("nan")


def lever_3d(rows: dict, maps: dict, unseen: dict) -> None:
    """The lever over the query camera's 3-D distance from its frame's camera, not the horizontal one: a frame's
    attitude error is absorbed by a query at the frame's own camera (the same rays), and grows with the distance from
    it in height as across. The vertical part is 2 |r − 1| H / w = 2 |r − 1| × gsd × focal (r the query's height over
    the frame's, H the frame's height, w its width: H = gsd × focal × w)."""
    import fit_confidence
    real = confidence.sigma_m
    focals = {m: focal(m) for m in set(maps.values())}
    lost = sorted(n for n in list(rows) + list(unseen) if not np.isfinite(focals[maps[n]]))
    if lost:
        print(f"  no fitted focal length where the map is not kept (bench_robustness.py --out): {', '.join(lost)} keep "
              "the horizontal lever")

    def sigma(terms, config, registered, outside_map=False):
        r, f = terms.get("height_ratio", np.nan), terms.get("_focal", np.nan)
        if registered and np.isfinite(r) and np.isfinite(f) and np.isfinite(terms.get("lever_m", np.nan)):
            terms = {**terms, "lever_m": math.hypot(terms["lever_m"], 2.0 * (r - 1.0) * terms["gsd_m"] * f)}
        return real(terms, config, registered, outside_map)

    for n in list(rows) + list(unseen):
        for _, f in (rows.get(n) or unseen[n]):
            if f["evidence"]:
                f["evidence"]["_focal"] = focals[maps[n]]
    fit_confidence.sigma_m = sigma
    print("the lever in 3-D (the query's height off its frame's as well): rows on both targets, the unseen flights, "
          "the rows missed")
    for formal, lever in itertools.product((0.875, 1.0), (1.0, 1.25, 1.5, 2.0)):
        grid_line(f"formal_k {formal:g}, lever_px {lever:g}", rows, unseen,
                  replace(ConfidenceConfig(), formal_k=formal, lever_px=lever))
    fit_confidence.sigma_m = real


def edge(rows: dict, unseen: dict) -> None:
    """The registered frame's own attitude noise as a σ term: `edge_px` ground pixels × √(4 / p − 1), p its posed
    neighbours (`confidence.posed_neighbours`, two each side in its sub-map): an attitude pinned by p neighbours' pairs
    has a variance ∝ 1 / p, an interior frame's (p = 4) is in σ already. Rows on both targets over `formal_k`,
    `lever_px` and `edge_px`; then the exact simulated returns' registered frames by p, 1σ / 2σ, and σ's rank
    correlation with their errors."""
    from scipy.stats import spearmanr

    from fit_confidence import frame_sigma

    import fit_confidence
    real = confidence.sigma_m
    k = [0.0]

    def sigma(terms, config, registered, outside_map=False):
        s, p = real(terms, config, registered, outside_map), terms.get("posed_neighbours", np.nan)
        if registered and not outside_map and np.isfinite(p) and np.isfinite(s):
            return math.hypot(s, k[0] * terms["gsd_m"] * math.sqrt(max(4.0 / max(p, 1.0) - 1.0, 0.0)))
        return s

    fit_confidence.sigma_m = sigma
    print("the frame's own attitude noise (edge_px × √(4 / p − 1) ground pixels): rows on both targets, the unseen "
          "flights, the rows missed")
    for formal, lever, k[0] in itertools.product((0.75, 0.875, 1.0), (1.5, 2.0), (0.0, 0.5, 1.0, 1.5, 2.0)):
        grid_line(f"formal_k {formal:g}, lever_px {lever:g}, edge_px {k[0]:g}", rows, unseen,
                  replace(ConfidenceConfig(), formal_k=formal, lever_px=lever))
    exact = [f for n, r in {**rows, **unseen}.items() if (":" in n or n in unseen) and "no-common" not in n
             for f in r if f[1]["evidence"] and f[1]["evidence"].get("tag_m", np.nan) < 0.5]  # simulated, exact GPS
    print("the exact simulated returns' registered frames by posed neighbours p: n, 1σ / 2σ; rank correlation")
    for formal, lever, k[0] in ((1.0, 1.5, 0.0), (0.875, 1.5, 1.0), (0.875, 1.5, 1.5), (0.75, 2.0, 1.0)):
        config = replace(ConfidenceConfig(), formal_k=formal, lever_px=lever)
        reg = [(e, frame_sigma(f, config), f["evidence"].get("posed_neighbours", np.nan)) for e, f in exact
               if f["refined"] and not f["outside_map"] and f["evidence"]]
        e, s, p = (np.array(x) for x in zip(*reg))
        print(f"  formal_k {formal:g}, lever_px {lever:g}, edge_px {k[0]:g}: " + "; ".join(
            f"p {q:g}: {(p == q).sum()} {np.mean(e[p == q] <= s[p == q]):.0%} / {np.mean(e[p == q] <= 2 * s[p == q]):.0%}"
            for q in sorted(set(p[np.isfinite(p)]))) + f"; rank {spearmanr(s, e)[0]:.2f}")
    fit_confidence.sigma_m = real


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, help="write the unseen Callas flight's two evaluations here")
    parser.add_argument("--leads", type=Path, help="a bench_robustness.py --json file")
    parser.add_argument("--evaluate", action="append", default=[], metavar="NAME=FILE")
    parser.add_argument("--attitude", action="store_true", help="with --leads: the map's attitude noise as a σ term")
    parser.add_argument("--unseen", action="append", default=[], metavar="NAME=FILE", help="with --attitude")
    parser.add_argument("--oracle", action="append", default=[], metavar="MAP=M", help="with --attitude")
    args = parser.parse_args()
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        unseen(args.out)
    if args.leads:
        from fit_confidence import load
        rows, maps = load(args.leads, args.evaluate)
        if args.attitude:
            unseen_rows, unseen_maps = load(args.leads, args.unseen)
            unseen_rows = {n: unseen_rows[n] for n in unseen_rows if n not in rows}
            oracle = {m: float(v) for m, v in (item.split("=", 1) for item in args.oracle)}
            attitude(rows, {**maps, **unseen_maps}, unseen_rows, oracle)
        else:
            leads(rows)
            ways(rows)


if __name__ == "__main__":
    main()
