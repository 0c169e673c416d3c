"""Fit `sigma_m`'s constants on the robustness benchmark's frames, leave one flight out, and re-check `--max-sigma`.

    .venv/bin/python benchmarks/bench_robustness.py --json results.json
    .venv/bin/python benchmarks/fit_confidence.py results.json [--evaluate NAME=FILE …] [--formal-k 1.5,2,…]
        [--misfit-k …] [--georef-k 2,3,…] [--resolution-px 0,1] [--floor-px 1] [--outside-footprints 1,2,…]
        [--rival-sigmas 3,…] [--offset-prior-m 0,2,4,…] [--lever-px 0,1,…] [--config NAME]
        [--setting misfit_k=1.25,georef_k=6 …] [--unseen NAME=FILE …]

Reads every frame's evidence (`docs/confidence.md`) from a `bench_robustness.py --json` file and recomputes
every frame's `sigma_m` (`skyloc.confidence.sigma_m`, the "georef" method; registered or not, flagged
`outside_map` or not) over a grid of the constants. `--evaluate NAME=FILE` adds a flight from
`skyloc evaluate MAP TEST --json FILE` (the real default splits: Seneca's and Brighton's `train.csv` / `test.csv`).
A flight is the set of scenarios localised on one map (Callas's base, height and heading variants are one flight:
one map). First prints what each scenario's registered errors are made of (`diagnose`: the bias they share, the
scatter about it, the error over the formal σ, flown the same way as the frame registered on or the other way).
The constants chosen put the most scenarios on both targets (60–80 % at 1σ, ≥ 90 % at 2σ), then the fewest under
90 % at 2σ, then the least loss: per scenario how far its 1σ / 2σ coverage lies from 68 % / 95 % (a miss of the
targets weighing 4×), summed. Prints each scenario's coverage under method "tilt", the "georef" σ before the
misfit and the default, the fit on every flight, then for each flight the constants fitted on all the others and
its coverage under them (figures on data the constants were not chosen on). With several `--offset-prior-m` or
`--lever-px` values, each scenario's coverage under each (the other constants at their defaults). Then, for the
defaults (and each of those values), what `skyloc fly --max-sigma T` would send: the share of frames placed, not
`outside_map`, with `sigma_m` ≤ T, and their p90 / max horizontal error, on the real flights, on naip-years and on
the simulated flights, and the rank correlation of σ with the registered frames' errors. `--setting K=V,…`: for
the defaults and each such change of them, every scenario's 1σ / 2σ coverage (unrounded), how many are on both
targets, the `--unseen NAME=FILE` flights' coverage (`sigma_unseen.py --out`'s JSONs: neither fitted nor counted)
and its `fly` line.
"""

from __future__ import annotations

import argparse
import itertools
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr

from skyloc.config import ConfidenceConfig
from skyloc.confidence import sigma_m


def load(path: Path, evaluated: list[str], config: str = "default") -> tuple[dict[str, list[tuple[float, dict]]],
                                                                           dict[str, str]]:
    """{scenario: [(horizontal error, frame)]} of one configuration's rows (`config`, its name in the table), and
    {scenario: its map}; each of `evaluated` ("NAME=FILE", `skyloc evaluate --json`) a scenario of its own."""
    results = {key: value["result"] for key, value in json.loads(path.read_text()).items()
               if key.split("|")[1] == config}
    for item in evaluated:
        name, file = item.split("=", 1)
        results[name] = json.loads(Path(file).read_text(), object_hook=lambda d: {  # its JSON writes NaN as null
            k: float("nan") if v is None else [float("nan") if x is None else x for x in v] if isinstance(v, list)
            else v for k, v in d.items()})
    out = {key.split("|")[0]: [(float(np.hypot(f["estimate"][0] - f["truth"][0], f["estimate"][1] - f["truth"][1])), f)
                               for f in value["frames"] if np.isfinite(f["estimate"]).all()]
           for key, value in results.items()}
    return out, {key.split("|")[0]: value["map"] for key, value in results.items()}


def coverage(rows: list[tuple[float, dict]], config: ConfidenceConfig) -> tuple[float, float, float]:
    """1σ and 2σ coverage and the median σ of a scenario's frames under `config`, every frame's σ recomputed from
    its evidence (registered or not, flagged `outside_map` or not)."""
    sigma = np.array([frame_sigma(f, config) for _, f in rows], float)
    error = np.array([e for e, _ in rows])
    ok = np.isfinite(sigma)
    return float(np.mean(error[ok] <= sigma[ok])), float(np.mean(error[ok] <= 2 * sigma[ok])), float(np.median(sigma))


def frame_sigma(frame: dict, config: ConfidenceConfig) -> float:
    """A frame's `sigma_m` under `config`, from its evidence (its own where the evidence is too old to hold the
    terms)."""
    try:
        return sigma_m(frame["evidence"], config, bool(frame["refined"]), bool(frame["outside_map"]))
    except KeyError:
        return frame["sigma_m"]


def loss(c1: float, c2: float) -> float:
    return ((c1 - 0.68) ** 2 + 4 * max(0.0, 0.60 - c1) ** 2 + 4 * max(0.0, c1 - 0.80) ** 2
            + 0.5 * (c2 - 0.95) ** 2 + 4 * max(0.0, 0.90 - c2) ** 2)


def diagnose(rows: dict[str, list[tuple[float, dict]]]) -> None:
    """Per scenario, what its registered frames' errors are made of: the mean error vector (a bias shared by every
    frame: an offset the map cannot see) and the RMS scatter about it, their median error over the formal PnP σ,
    and the median error of the frames flown the same way as the frame they registered on (turned < 60°) and of
    those flown the other way (> 120°): an offset fixed in the aircraft's frame cancels in the first and doubles in
    the second; then their 1σ coverage under the defaults, and the bias along and across the query's heading."""
    print("registered frames: n, bias m (mean error vector) / scatter m (RMS about it), median error / formal σ, "
          "median error (n) same way | other way (m), 1σ same way | other way, bias along / across the query's "
          "heading (m)")
    default = ConfidenceConfig()
    for name, frames in rows.items():
        reg = [f for _, f in frames if f["refined"] and not f["outside_map"]]
        if not reg:
            continue
        d = np.array([np.subtract(f["estimate"][:2], f["truth"][:2]) for f in reg])
        e = np.linalg.norm(d, axis=1)
        formal = np.array([f["evidence"]["formal_m"] for f in reg])
        turn = np.array([f["evidence"].get("turn_deg", np.nan) for f in reg])
        bias = d.mean(axis=0)
        h = np.radians([f.get("heading_deg") or np.nan for f in reg])  # the image "up" of each query
        along = np.nanmean(d[:, 0] * np.sin(h) + d[:, 1] * np.cos(h))
        across = np.nanmean(d[:, 0] * np.cos(h) - d[:, 1] * np.sin(h))
        sigma = np.array([frame_sigma(f, default) for f in reg])
        way = [f"{np.median(e[m]):.2f} ({m.sum()})" if m.any() else "-" for m in (turn < 60, turn > 120)]
        within = [f"{np.mean(e[m] <= sigma[m]):.0%}" if m.any() else "-" for m in (turn < 60, turn > 120)]
        scatter = np.sqrt(np.mean(np.sum((d - bias) ** 2, axis=1)))
        print(f"  {name:<24}{len(reg):>4} {np.linalg.norm(bias):6.2f} / {scatter:5.2f}  {np.median(e / formal):5.2f}"
              f"  {way[0]} | {way[1]}  {within[0]} | {within[1]}  {along:+6.2f} / {across:+6.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("results", type=Path, help="bench_robustness.py --json output")
    parser.add_argument("--evaluate", action="append", default=[], metavar="NAME=FILE",
                        help="a flight from `skyloc evaluate --json` (repeatable)")
    parser.add_argument("--config", default="default", help="the configuration's rows to read (its name in the table)")
    parser.add_argument("--formal-k", default="1,1.25,1.5,1.75,2,2.5,3,4", help="comma-separated grid")
    parser.add_argument("--misfit-k", default="0,0.5,0.75,1,1.25")
    parser.add_argument("--georef-k", default="4,5,6,7,8,9,10,12")
    parser.add_argument("--resolution-px", default="0,1")
    parser.add_argument("--floor-px", default="1")
    parser.add_argument("--outside-footprints", default="1,1.5,2,2.5,3")
    parser.add_argument("--rival-sigmas", default="3")
    parser.add_argument("--offset-prior-m", default="0")
    parser.add_argument("--lever-px", default="0")
    parser.add_argument("--setting", action="append", default=[], metavar="K=V,…",
                        help="ConfidenceConfig fields changed from the defaults, compared row by row")
    parser.add_argument("--unseen", action="append", default=[], metavar="NAME=FILE",
                        help="with --setting: a flight shown under each setting, neither fitted nor counted")
    args = parser.parse_args()
    rows, maps = load(args.results, args.evaluate, args.config)
    diagnose(rows)
    flights: dict[str, list[str]] = {}
    for name in rows:
        flights.setdefault(maps[name], []).append(name)
    label = {m: Path(m).name.removesuffix("-default") for m in flights}  # the map's folder: what was learnt
    grid = [ConfidenceConfig(formal_k=a, misfit_k=m, georef_k=b, georef_resolution_px=r, georef_floor_px=c,
                             outside_footprints=o, rival_sigmas=rp, offset_prior_m=op, lever_px=lp)
            for a, m, b, r, c, o, rp, op, lp in itertools.product(*[[float(v) for v in g.split(",")] for g in (
                args.formal_k, args.misfit_k, args.georef_k, args.resolution_px, args.floor_px,
                args.outside_footprints, args.rival_sigmas, args.offset_prior_m, args.lever_px)])]
    cache: dict[tuple[int, str], tuple[float, float, float]] = {}

    def cov(k: int, name: str) -> tuple[float, float, float]:
        if (k, name) not in cache:
            cache[k, name] = coverage(rows[name], grid[k])
        return cache[k, name]

    def best(chosen: list[str]) -> int:
        """The most scenarios of the `chosen` flights on both targets, then the fewest under 90 % at 2σ (a wrong
        fix sent with a small σ), then the least loss, then the smallest constants."""
        def key(k: int) -> tuple[int, int, float, float]:
            c = [cov(k, n)[:2] for f in chosen for n in flights[f]]
            return (-sum(0.6 <= c1 <= 0.8 and c2 >= 0.9 for c1, c2 in c), sum(c2 < 0.9 for _, c2 in c),
                    sum(loss(*x) for x in c), grid[k].formal_k + grid[k].misfit_k + grid[k].georef_k)
        return min(range(len(grid)), key=key)

    def constants(k: int) -> str:
        c = grid[k]
        return (f"formal_k {c.formal_k:g}, misfit_k {c.misfit_k:g}, georef_k {c.georef_k:g}, "
                f"resolution_px {c.georef_resolution_px:g}, floor_px {c.georef_floor_px:g}, "
                f"outside_footprints {c.outside_footprints:g}, rival_sigmas {c.rival_sigmas:g}, "
                f"offset_prior_m {c.offset_prior_m:g}, lever_px {c.lever_px:g}")

    def figures(k: int, flight: str) -> str:
        return "; ".join(f"{n} {cov(k, n)[0]:.0%} / {cov(k, n)[1]:.0%} (median σ {cov(k, n)[2]:.2f} m)"
                         for n in flights[flight])

    print("per scenario, 1σ / 2σ coverage and median σ (m): method \"tilt\" | \"georef\" before (formal_k 4, "
          "georef_k 8, misfit_k 0, resolution_px 0) | the default")
    before = ConfidenceConfig(formal_k=4.0, misfit_k=0.0, georef_k=8.0, georef_resolution_px=0.0, georef_floor_px=1.0)
    for name in rows:
        print(f"  {name:<24}" + " | ".join(f"{c1:>5.0%} {c2:>5.0%} {s:>7.2f}" for c1, c2, s in (
            coverage(rows[name], c) for c in (ConfidenceConfig(method="tilt"), before, ConfidenceConfig()))))
    every = list(flights)
    k = best(every)
    print(f"fitted on every flight: {constants(k)}")
    for f in every:
        print(f"  {label[f]:<26}{figures(k, f)}")
    print("leave one flight out (the constants fitted on the others; the held-out flight's 1σ / 2σ coverage):")
    for f in every:
        held = best([g for g in every if g != f])
        print(f"  {label[f]:<26}{constants(held)} | {figures(held, f)}")
    for setting in ("offset_prior_m", "lever_px"):
        values = sorted({float(v) for v in getattr(args, setting).split(",")})
        if len(values) > 1:
            sweep(rows, setting, values)
    configs = [ConfidenceConfig()] + [replace(ConfidenceConfig(), **{setting: float(v)})
                                      for setting in ("offset_prior_m", "lever_px")
                                      for v in getattr(args, setting).split(",")]
    for i, config in enumerate(configs):  # each once, the defaults first
        if config not in configs[:i]:
            fly(rows, config)
    if args.setting:
        unseen = load(args.results, args.unseen, config="")[0] if args.unseen else {}  # no table row is named ""
        compare(rows, unseen, args.setting)


def compare(rows: dict[str, list[tuple[float, dict]]], unseen: dict[str, list[tuple[float, dict]]],
            settings: list[str]) -> None:
    """Each scenario's 1σ / 2σ coverage under the defaults and under each setting (fields changed from them), the
    count on both targets, the unseen flights' coverage (not counted) and the setting's `fly` line."""
    configs = {"the defaults": ConfidenceConfig()}
    for text in settings:
        change = {k: float(v) for k, v in (item.split("=") for item in text.split(","))}
        configs[text] = replace(ConfidenceConfig(), **change)
    for text, config in configs.items():
        table = {n: coverage(r, config)[:2] for n, r in rows.items()}
        on = [n for n, (c1, c2) in table.items() if 0.6 <= c1 <= 0.8 and c2 >= 0.9]
        print(f"{text}: {len(on)} of {len(table)} scenarios on both targets (* below)")
        print("  " + "; ".join(f"{n}{'*' if n in on else ''} {c1:.1%} / {c2:.1%}" for n, (c1, c2) in table.items()))
        if unseen:
            print("  unseen: " + "; ".join(f"{n} {c1:.1%} / {c2:.1%}" for n, (c1, c2, _) in (
                (n, coverage(r, config)) for n, r in unseen.items())))
        fly(rows, config, text)


def sweep(rows: dict[str, list[tuple[float, dict]]], setting: str, values: list[float]) -> None:
    """Each scenario's 1σ / 2σ coverage over the values of one setting (the other constants at their defaults)."""
    print(f"per scenario over --{setting.replace('_', '-')} (the other constants at their defaults), 1σ / 2σ; "
          "the scenarios that move:")
    table = {n: [coverage(rows[n], replace(ConfidenceConfig(), **{setting: v}))[:2] for v in values] for n in rows}
    print(f"  {'':<24}" + "".join(f"{v:>12g}" for v in values))
    for n, row in table.items():
        if len(set(row)) > 1:
            print(f"  {n:<24}" + "".join(f"{c1:>6.0%}/{c2:<5.0%}" for c1, c2 in row))
    print(f"  {'on both targets':<24}" + "".join(
        f"{sum(0.6 <= table[n][i][0] <= 0.8 and table[n][i][1] >= 0.9 for n in rows):>12d}"
        for i in range(len(values))))


def fly(rows: dict[str, list[tuple[float, dict]]], config: ConfidenceConfig, label: str = "") -> None:
    """What `skyloc fly --max-sigma T` would send under `config`: the share of frames placed, not `outside_map`,
    with σ ≤ T, their p90 / max error, on the real and the simulated flights; and how well σ ranks the registered
    frames' errors (Spearman's rank correlation)."""
    label = label or f"offset_prior_m {config.offset_prior_m:g}, lever_px {config.lever_px:g}"
    print(f"skyloc fly --max-sigma T, {label} (the other constants at their defaults): sent (placed, not "
          "outside_map, σ ≤ T), p90 / max error (m)")
    for kind, names in (("real", [n for n in rows if ":" not in n and n != "naip-years"]),
                        ("naip-years", [n for n in rows if n == "naip-years"]),
                        ("simulated, mapped", [n for n in rows if ":" in n and not n.endswith("no-common")])):
        if not names:
            continue
        frames = [(e, frame_sigma(f, config), f["outside_map"], f["refined"])
                  for n in names for e, f in rows[n]]
        line = []
        for t in (5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 40.0, 50.0, float("inf")):
            sent = np.array([e for e, s, out, _ in frames if not out and s <= t])
            p90, top = (np.percentile(sent, 90), sent.max()) if len(sent) else (float("nan"),) * 2
            line.append(f"T {t:g}: {len(sent) / len(frames):.0%}, {p90:.1f} / {top:.1f}")
        far = [s for e, s, out, _ in frames if not out and e > 30.0]
        placed = np.array([(e, s) for e, s, out, reg in frames if reg and not out])
        rank = spearmanr(placed[:, 1], placed[:, 0])[0] if len(placed) > 2 else float("nan")
        print(f"  {kind:<18}" + " | ".join(line) + f"; the smallest σ of a fix > 30 m off: "
              f"{min(far) if far else float('nan'):.1f} m; rank correlation of σ with the error (registered) "
              f"{rank:.2f}")


if __name__ == "__main__":
    main()
