"""What makes each large error of a localised flight: frame by frame, from `skyloc evaluate --json` or
`bench_robustness.py --json` output.

    python benchmarks/error_breakdown.py S.json [--scenario seneca-lines] [--over 10] [--offset ALONG,RIGHT]

The JSON names the map it was localised on (`bench_robustness.py` keeps its maps only with `--out`) and the test
flight. Every frame placed more than `--over` metres off, and every unregistered frame, is localised again on that map
as `skyloc evaluate` does (the manifest's altitude as a hint, `yaw_deg` where it has one), recording the registrations
the verifier found. Per frame:
- `along`, `right`: the error (estimate less truth) in the query's heading frame (gps.csv's `gps_track_deg`, else its
  `flight_yaw`, else the manifest's `yaw_deg`, else the registered heading less the map's mount angle);
- `2b`: the part a map cannot see where its tags are off the images by b in the aircraft's frame: a frame registered
  to a training frame flown another way lands off by b(training heading) − b(query heading), 2b flown back
  (`registration.offset`). b is the map's own measurement where it made one (a map flown both ways), else `--offset`
  (t15z3's, measured on the whole flight); `after` is |error − that|;
- `tilt`: the query's PnP tilt off nadir (degrees) and `sim`, the error of the best registration's similarity
  placement, which does not tilt: a PnP that trades tilt for shift tilts far and lands further off than `sim`;
- `best`: the smallest error of any other registration found, alone (its own similarity placement): far below the
  error, another candidate would have placed the frame, and the chosen one is a wrong candidate or sub-map;
- `pass`: the training frame's tag against the map's other sub-maps over its ground: the frame placed by PnP on each
  training frame of another sub-map within half a footprint (as `skyloc learn` measures b, nearer), the median distance
  from its tag once b is taken off: the truth's own noise as the map holds it, which no registration of the query
  removes (0.6 m on an exact simulated map). The same over every training frame of the map is printed below the
  table, and over its pairs taken within 30 s (one pass split between two sub-maps) and further apart (another pass)
  where the map's manifests give times; so is the registered frames' mean error along and right of their course;
- for an unregistered frame: the nearest training frame (m), the most RANSAC inliers its own keypoints reach on the
  training frames within a footprint (ORB needs 15) and what rejects them, the CNN rank of the nearest training frame,
  the fallback's error (`skyloc.fallback`: the candidates' median) and the best single candidate's.
`cause` names, in this order, each that applies: `fallback` (unregistered), `candidate` (`best` under 10 m while the
error is over 10 m more), `tilt` (tilt over `--tilt-deg` and `sim` at least 5 m better), `2b` (taking 2b off brings the
error at least 5 m closer), `tags` (`pass` at least half of what is left after 2b), `?` (none).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).parent))
from bench_fallback import own_rejection, ranked_frames  # noqa: E402

from skyloc.config import Config  # noqa: E402
from skyloc.confidence import candidate_places  # noqa: E402
from skyloc.describe import make_describer  # noqa: E402
from skyloc.errors import SkylocError  # noqa: E402
from skyloc.hint import Hint  # noqa: E402
from skyloc.io.manifest import read_manifest  # noqa: E402
from skyloc.localiser import Localiser  # noqa: E402
from skyloc.registration import offset, posefit  # noqa: E402
from skyloc.search import verify  # noqa: E402

SAME_PASS_S = 30.0  # two training frames this close in time are one pass (`bench_passes.py`'s --gap)
PASS_NEAR = 0.5  # `pass`: the training frames of other sub-maps within this share of the footprint's width
AGAIN_M = 0.5  # a frame localised again further than this from the JSON's estimate is marked (*)


class Recorder:
    """Records the verifier's registrations and its result (`Verifier._register`, `Verifier.verify`, wrapped)."""

    def __init__(self) -> None:
        self.placed: list = []
        self.verified = None
        register_, verify_ = verify.Verifier._register, verify.Verifier.verify

        def registering(v, candidates, query_for, registrar, second, placed, *a, **k):
            before = len(placed)
            register_(v, candidates, query_for, registrar, second, placed, *a, **k)
            self.placed.extend((c, p) for c, p, _ in placed[before:])

        def verifying(v, *a, **k):
            self.verified = verify_(v, *a, **k)
            return self.verified
        verify.Verifier._register, verify.Verifier.verify = registering, verifying

    def clear(self) -> None:
        self.placed, self.verified = [], None


def courses(folder: Path) -> dict[str, float]:
    """Each frame's course (degrees) from the flight folder's gps.csv: `gps_track_deg`, else `flight_yaw`."""
    path = folder / "gps.csv"
    if not path.exists():
        return {}
    found = {}
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            for key in ("gps_track_deg", "flight_yaw"):
                try:
                    found[r["file"]] = float(r[key])
                    break
                except (KeyError, TypeError, ValueError):
                    continue
    return found


def results(path: Path, scenario: str | None) -> list[tuple[str, dict]]:
    """(name, evaluate result) pairs of a `skyloc evaluate --json` or `bench_robustness.py --json` file."""
    data = json.loads(path.read_text())
    if "frames" in data:
        return [(path.stem, data)]
    return [(key, value["result"]) for key, value in data.items()
            if scenario is None or key.split("|")[0] == scenario]


def mount_and_offset(localiser: Localiser, given: tuple[float, float] | None) -> tuple[offset.TagOffset | None, str]:
    """The map's measured tag offset, else `given` (along, right) with the mount angle measured on the map's frames."""
    measured = localiser.verifier.offset
    if measured is not None:
        return measured, "the map's"
    if given is None:
        return None, "none"
    mount = []
    for frames in localiser.verifier.frames.values():
        track = posefit.track_azimuth(frames.track)
        for i in range(len(frames.track)):
            h = np.radians(frames.heading_deg(i))
            if np.isfinite(h) and np.isfinite(track[i]):
                mount.append(np.exp(1j * (h - track[i])))
    mount_deg = float(np.degrees(np.angle(np.mean(mount)))) if mount else 0.0
    return offset.TagOffset(given[0], given[1], 0.0, 0, mount_deg), "--offset"


class Passes:
    """The map's training frames, to place one on the frames of other sub-maps over its ground (`offset._placed`)."""

    def __init__(self, localiser: Localiser) -> None:
        self.frames = []
        for submap, frames in localiser.verifier.frames.items():
            for i, (k, f) in enumerate(zip(frames.keypoints, frames.factors)):
                if np.isfinite(f) and frames.poses is not None and frames.poses.known(i):
                    self.frames.append((submap, i, k, f, frames.track[i], frames.heading_deg(i), frames.poses))
        self.index = {(f[0], f[1]): n for n, f in enumerate(self.frames)}
        self.tags = np.array([f[4][:2] for f in self.frames]).reshape(-1, 2)
        self.tree = cKDTree(self.tags) if len(self.tags) else None
        widths = [abs(f[3]) * f[2].size[0] for f in self.frames]
        self.width = float(np.median(widths)) if widths else float("nan")
        self.registrar = localiser.verifier.registrar
        self.times = {}  # (sub-map, frame): seconds, from the manifests the map was learnt from (where readable)
        when = {}
        for flight in localiser.manifest.flights:
            try:
                when.update({f.path.name: f.time for f in read_manifest(Path(flight["source"])).frames
                             if f.time is not None})
            except (SkylocError, OSError, KeyError):
                continue
        for s in localiser.manifest.submaps:
            self.times.update({(s.id, i): when[name] for i, name in enumerate(s.frames) if name in when})

    def pairs(self, submap: int, frame: int, b: offset.TagOffset | None) -> list[tuple[float, float]]:
        """(seconds apart, metres) per placement of a training frame on another sub-map's frame over its ground: how
        far from its own tag it lands, b taken off (NaN seconds where a time is unknown); none without a pose."""
        n = self.index.get((submap, frame))
        if n is None or self.tree is None:
            return []
        me, found = self.frames[n], []
        for m in self.tree.query_ball_point(self.tags[n], PASS_NEAR * self.width):
            other = self.frames[m]
            if other[0] == me[0]:
                continue
            r = offset._placed(me, other, self.registrar)
            if r is not None:
                gap = abs(self.times.get(other[:2], np.nan) - self.times.get(me[:2], np.nan))
                found.append((gap, float(np.linalg.norm(r - two_b(b, other[5], me[5])))))
        return found

    def disagreement(self, submap: int, frame: int, b: offset.TagOffset | None) -> float:
        """The median of `pairs` (NaN where there are none)."""
        found = self.pairs(submap, frame, b)
        return float(np.median([d for _, d in found])) if found else float("nan")


def two_b(b: offset.TagOffset | None, trained_deg: float, query_deg: float) -> np.ndarray:
    """East/north metres a query (image "up" at `query_deg`) registered to a training frame (at `trained_deg`) is
    placed off its own tag when every tag is off its image by b in the aircraft's frame: the training frame's offset
    carried over, less the query's own; −2b flown back, none flown alike or without b."""
    if b is None:
        return np.zeros(2)
    return b.vector(trained_deg) - b.vector(query_deg)


def heading_frame(error: np.ndarray, course_deg: float) -> tuple[float, float]:
    """(along, right) of an east/north vector for a course."""
    h = np.radians(course_deg)
    along, right = np.array([np.sin(h), np.cos(h)]), np.array([np.cos(h), -np.sin(h)])
    return float(error @ along), float(error @ right)


def unregistered(localiser: Localiser, image: np.ndarray, feature: np.ndarray, truth: np.ndarray) -> dict:
    """Why a frame registers nowhere, and where its fallback and its best candidate lie."""
    v = localiser.verifier
    frames, gaps, rank = ranked_frames(v, feature, truth)
    nearest = int(np.argmin(gaps))
    candidates = v.candidates(feature)
    points, footprint = candidate_places(v, candidates)
    query = v.registrar.detect(image, first_only=True)
    own = (0, "-")
    for k in np.flatnonzero(gaps <= footprint):
        s, i = frames[k]
        n, why = own_rejection(v.registrar, query, v.frames[s].keypoints[i])
        if why == "ok" or n > own[0] and own[1] != "ok":
            own = (n, why)
    return {"nearest": float(gaps[nearest]), "rank": int(rank[nearest]), "own": own, "footprint": footprint,
            "median": float(np.linalg.norm(np.median(points, axis=0) - truth)),
            "best_candidate": float(np.linalg.norm(points - truth, axis=1).min())}


def causes(row: dict, tilt_deg: float) -> str:
    """The causes a frame's figures name, comma-separated (the module docstring's `cause`; `?`: none)."""
    if not row["registered"]:
        return "fallback"
    found, error = [], row["error"]
    if row["best"] < 10.0 and error - row["best"] > 10.0:
        found.append("candidate")
    if row["tilt"] > tilt_deg and row["sim"] <= error - 5.0:
        found.append("tilt")
    if error - row["after"] >= 5.0:
        found.append("2b")
    if row["pass"] >= 0.5 * row["after"]:
        found.append("tags")
    return ",".join(found) or "?"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("json", type=Path, nargs="+")
    parser.add_argument("--scenario", help="a bench_robustness.py JSON's scenario (default: every one in it)")
    parser.add_argument("--over", type=float, default=10.0, help="frames off by more than this (m) are broken down")
    parser.add_argument("--offset", help="ALONG,RIGHT metres: the tags' offset where the map measured none "
                                         "(seneca-lines: -3.5,2.4; thermal-m2ea: 5.9,-0.3, t15z3)")
    parser.add_argument("--tilt-deg", type=float, default=5.0, help="a PnP tilted more than this may trade tilt "
                                                                    "for shift")
    args = parser.parse_args()
    given = tuple(float(x) for x in args.offset.split(",")) if args.offset else None
    describer = make_describer(Config().descriptor)
    recorder = Recorder()
    for path in args.json:
        for name, r in results(path, args.scenario):
            localiser = Localiser(Path(r["map"]), describer)
            anchor = localiser.manifest.anchor
            b, source = mount_and_offset(localiser, given)
            passes = Passes(localiser)
            names = {s.id: s.frames for s in localiser.manifest.submaps}
            folder = Path(r["test_flight"]).parent
            course = courses(folder)
            rows = []
            for f in r["frames"]:
                truth, estimate = np.array(f["truth"]), np.array(f["estimate"])
                error = float(np.linalg.norm(estimate[:2] - truth[:2]))
                if error <= args.over and f["refined"]:
                    continue
                image_path = next(p for p in (folder / "images" / f["file"], folder / f["file"]) if p.exists())
                alt = float(anchor.to_geodetic(truth)[2])
                yaw = float(f["true_heading_deg"].get("yaw_deg", float("nan")))
                recorder.clear()
                image = describer.load(image_path, localiser.config.estimator.refine_image_px)
                again = localiser.localise(image, hint=Hint(alt, yaw))
                moved = float(np.linalg.norm(again.enu[:2] - estimate[:2]))
                e = estimate[:2] - truth[:2]
                v = recorder.verified
                q_course = course.get(f["file"], yaw)
                if not np.isfinite(q_course) and v is not None:
                    q_course = v.heading_deg - (b.mount_deg if b is not None else 0.0)
                row = {"file": f["file"], "error": error, "registered": bool(f["refined"]), "moved": moved,
                       "along_right": heading_frame(e, q_course) if np.isfinite(q_course) else (np.nan, np.nan),
                       "course": q_course}
                if v is not None and recorder.placed:
                    alone = [(c, p, float(np.linalg.norm(p.en - truth[:2]))) for c, p in recorder.placed]
                    c, p, sim = max(alone, key=lambda a: a[1].inliers)
                    frames = localiser.verifier.frames[c.submap]
                    predicted = two_b(b, frames.heading_deg(c.frame), v.heading_deg)
                    trained = names.get(c.submap, [])[c.frame] if c.frame < len(names.get(c.submap, [])) else "?"
                    row.update({
                        "trained": trained, "inliers": p.inliers, "n_reg": len(alone),
                        "turn": abs((frames.heading_deg(c.frame) - v.heading_deg + 180.0) % 360.0 - 180.0),
                        "2b": heading_frame(predicted, q_course) if np.isfinite(q_course) else (np.nan, np.nan),
                        "after": float(np.linalg.norm(e - predicted)),
                        "tilt": v.pose.tilt_deg if v.pose is not None else float("nan"), "sim": sim,
                        "best": min((a[2] for a in alone if a[1] is not p), default=float("nan")),
                        "pass": passes.disagreement(c.submap, c.frame, b)})
                else:
                    feature = describer.describe(image).feature
                    row.update(unregistered(localiser, image, feature, truth[:2]))
                rows.append(row)
            print_table(name, r, rows, source, b, args)
            bias = [heading_frame(np.subtract(f["estimate"][:2], f["truth"][:2]),
                                  course.get(f["file"], f["true_heading_deg"].get("yaw_deg", float("nan"))))
                    for f in r["frames"] if f["refined"]]
            bias = np.array([x for x in bias if np.isfinite(x).all()]).reshape(-1, 2)
            if len(bias):
                print(f"mean error of the {len(bias)} registered frames with a course: "
                      f"{bias[:, 0].mean():+.1f} m along, {bias[:, 1].mean():+.1f} m right")
            every = [passes.pairs(f[0], f[1], b) for f in passes.frames]
            medians = [np.median([d for _, d in found]) for found in every if found]
            if medians:
                print(f"the map's own tags between sub-maps (`pass` of each of its {len(medians)} placed training "
                      f"frames): median {np.median(medians):.1f} m, p90 {np.percentile(medians, 90):.1f} m")
                placed = [p for found in every for p in found]
                for label, keep in ((f"within {SAME_PASS_S:g} s (one pass)", lambda g: g <= SAME_PASS_S),
                                    (f"over {SAME_PASS_S:g} s apart (another pass)", lambda g: g > SAME_PASS_S)):
                    d = [m for g, m in placed if keep(g)]
                    if d:
                        print(f"  its frame pairs {label}: {len(d)}, median {np.median(d):.1f} m, "
                              f"p90 {np.percentile(d, 90):.1f} m")


def print_table(name: str, r: dict, rows: list[dict], source: str, b, args) -> None:
    errors = np.array([np.linalg.norm(np.array(f["estimate"][:2]) - np.array(f["truth"][:2])) for f in r["frames"]])
    print(f"\n{name}: {len(errors)} frames, median {np.median(errors):.1f} m, p90 {np.percentile(errors, 90):.1f} m, "
          f"{np.mean([f['refined'] for f in r['frames']]):.0%} registered; {len(rows)} over {args.over:g} m or "
          f"unregistered; b ({source}) "
          + (f"{b.along_m:+.1f} along / {b.across_m:+.1f} right, mount {b.mount_deg:+.1f}°" if b is not None else "-"))
    print(f"{'frame':<14}{'error':>6}{'along':>7}{'right':>7}{'course':>7} {'training frame':<16}{'inl':>4}{'reg':>4}"
          f"{'turn':>5}{'2b al':>7}{'2b ri':>6}{'after':>6}{'tilt':>6}{'sim':>6}{'best':>6}{'pass':>6}  cause")
    for row in rows:
        mark = "*" if row["moved"] > AGAIN_M else " "
        along, right = row["along_right"]
        head = (f"{Path(row['file']).stem[-13:]:<13}{mark}{row['error']:6.1f}{along:7.1f}{right:7.1f}"
                f"{row['course']:7.0f} ")
        if row["registered"] and "trained" in row:
            print(head + f"{Path(row['trained']).stem[-15:]:<16}{row['inliers']:4d}{row['n_reg']:4d}{row['turn']:5.0f}"
                  f"{row['2b'][0]:7.1f}{row['2b'][1]:6.1f}{row['after']:6.1f}{row['tilt']:6.1f}{row['sim']:6.1f}"
                  f"{row['best']:6.1f}{row['pass']:6.1f}  {causes(row, args.tilt_deg)}")
        elif row["registered"]:
            print(head + "(registered in the JSON, not when localised again)")
        else:
            print(head + f"unregistered: nearest training frame {row['nearest']:.0f} m (CNN rank {row['rank']}), "
                  f"own keypoints {row['own'][0]} inliers ({row['own'][1]}) within a footprint "
                  f"({row['footprint']:.0f} m); fallback {row['error']:.1f} m, candidates' median "
                  f"{row['median']:.1f} m, best candidate {row['best_candidate']:.1f} m  fallback")
    tally: dict[str, list[float]] = {}
    for row in rows:
        cause = causes(row, args.tilt_deg) if "trained" in row or not row["registered"] else "?"
        for c in cause.split(","):
            tally.setdefault(c, []).append(row["error"])
    print("causes (a frame may have several): " + "; ".join(
        f"{c} {len(e)} (mean {np.mean(e):.1f} m)" for c, e in sorted(tally.items(), key=lambda t: -len(t[1]))))
    print("(* localised again more than 0.5 m from the JSON's estimate: the figures are the new localisation's)")


if __name__ == "__main__":
    main()
