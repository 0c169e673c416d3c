"""Frame by frame: why ORB places few frames of the naip-years scenario, and what upright descriptors change.

    .venv/bin/python benchmarks/bench_naip_frames.py [--out DIR] [--step 2]     (data: $SKYLOC_DATA or ../shared/data)

The scenario of `bench_robustness.py` (learn a simulated flight over NAIP 2012, fly home over NAIP 2018 at 1,350 m;
its flights and default map kept in DIR, made there if missing). With the simulator's true poses:
1. the CNN search: per test frame, the best footprint overlap (truth) among its 8 candidates and the 24 of the
   wider retry, against the best of all training frames;
2. ORB on each test frame (every `--step`) against its two best-overlapping training frames: pairs registered
   right (image centre within 5 px of the truth), median true matches (within 4 px) and the keypoints' repeatability
   (3 px; `--enlarge`: the frames enlarged first), for ORB's own orientation (matching as configured, more keypoints) and for upright descriptors with the
   query steered by the true turn, off by 5–15°, matched one-way or mutually;
3. chance: 150 pairs of NAIP 2012 / 2018 crops of other ground (240 px), registrations by each way.
"""

from __future__ import annotations

import argparse
import csv
import os
import shutil
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pymap3d

from skyloc.config import Config
from skyloc.learner import learn
from skyloc.localiser import Localiser
from skyloc.registration import features, register
from skyloc.sim.render import Camera, Pose, ground_homography, load_ortho

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_robustness import DATA, naip  # noqa: E402


def truth(rows: list[dict], origin: tuple[float, float]) -> list[np.ndarray]:
    """Per frame the 3×3 map ground (east, north, 1 about `origin`, metres) → pixels, from the true pose."""
    out = []
    for r in rows:
        e, n, _ = pymap3d.geodetic2enu(float(r["true_lat"]), float(r["true_lon"]), 0.0, *origin, 0.0)
        pose = Pose(float(r["true_lat"]), float(r["true_lon"]), float(r["true_alt"]), float(r["roll_deg"]),
                    float(r["pitch_deg"]), float(r["yaw_deg"]))
        camera = Camera(320, 240, float(r["fov_deg"]))
        out.append(ground_homography(pose, camera) @ np.array([[1, 0, -e], [0, 1, -n], [0, 0, 1.0]]))
    return out


def project(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    return cv2.perspectiveTransform(np.asarray(xy, np.float64)[None], H)[0] if len(xy) else np.zeros((0, 2))


def overlap(H: np.ndarray) -> float:
    grid = np.mgrid[0:320:16, 0:240:16].reshape(2, -1).T
    p = project(H, grid)
    return float(np.mean((p[:, 0] >= 0) & (p[:, 0] < 320) & (p[:, 1] >= 0) & (p[:, 1] < 240)))


def turn_of(H: np.ndarray) -> float:
    """The clockwise turn (degrees, image pixels) of the map query → training frame at the image centre."""
    Hn = H / H[2, 2]
    return float(np.degrees(np.arctan2(Hn[1, 0], Hn[0, 0])))


def orb(grey: np.ndarray, n: int, angle: float | None) -> tuple[np.ndarray, np.ndarray]:
    return features.get("orb").detect(grey, n, angle=angle)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, help="the flights and map of `bench_robustness.py --out` (made if missing)")
    p.add_argument("--step", type=int, default=2, help="every step-th test frame in part 2")
    p.add_argument("--enlarge", type=float, default=1.0, help="part 2: frames enlarged by this before detection "
                                                                "(finer pixels than the imagery, as the prior maps')")
    args = p.parse_args()
    work = args.out or Path(tempfile.mkdtemp())
    scenario = naip(work)
    folder = work / "maps" / "naip-2012-default"
    if not (folder / "manifest.json").is_file():
        shutil.rmtree(folder, ignore_errors=True)
        learn(scenario.train, folder, Config(), progress=False)
    loc = Localiser(folder)
    test_rows = list(csv.DictReader(open(work / "sim" / "naip-2018" / "back.csv")))
    train_rows = list(csv.DictReader(open(work / "sim" / "naip-2012" / "out.csv")))
    origin = (float(train_rows[0]["true_lat"]), float(train_rows[0]["true_lon"]))
    g_train, g_test = truth(train_rows, origin), truth(test_rows, origin)
    load = lambda leg, r: cv2.cvtColor(cv2.imread(str(work / "sim" / leg / r["file"])), cv2.COLOR_BGR2RGB)
    train_img = [load("naip-2012", r) for r in train_rows]
    test_img = [load("naip-2018", r) for r in test_rows]

    # 1. the CNN search: which training frame each candidate is (by its tag), and how much of the query it sees
    tags = np.array([pymap3d.geodetic2enu(float(r["lat"]), float(r["lon"]), 0.0, *origin, 0.0)[:2] for r in train_rows])
    anchor = loc.manifest.anchor
    best, top8, top24 = [], [], []
    for img, Gq in zip(test_img, g_test):
        ov = np.array([overlap(Gt @ np.linalg.inv(Gq)) for Gt in g_train])
        feature = loc.describer.describe(img).feature
        share = []
        for widen in (1, 3):
            found = []
            for c in loc.verifier.candidates(feature, widen):
                lat, lon, _ = anchor.to_geodetic(loc.verifier.frames[c.submap].track[c.frame])
                en = np.array(pymap3d.geodetic2enu(lat, lon, 0.0, *origin, 0.0)[:2])
                found.append(ov[int(np.argmin(np.linalg.norm(tags - en, axis=1)))])
            share.append(max(found, default=0.0))
        best.append(ov.max())
        top8.append(share[0])
        top24.append(share[1])
    best, top8, top24 = map(np.array, (best, top8, top24))
    print(f"1. CNN search, {len(best)} test frames: best overlap of any training frame median {np.median(best):.2f}; "
          f"a candidate overlapping ≥ 50 %: {np.mean(top8 >= 0.5):.0%} of frames among the 8, "
          f"{np.mean(top24 >= 0.5):.0%} among the wider 24")

    # 2. ORB against the two best-overlapping training frames
    grey = lambda img: cv2.resize(register.equalise(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)), None, fx=args.enlarge,
                                  fy=args.enlarge, interpolation=cv2.INTER_LINEAR)
    pairs = []
    for img, Gq in list(zip(test_img, g_test))[::args.step]:
        Hs = [Gt @ np.linalg.inv(Gq) for Gt in g_train]
        for j in np.argsort([-overlap(H) for H in Hs])[:2]:
            pairs.append((grey(img), grey(train_img[j]), Hs[j]))
    print(f"2. ORB, {len(pairs)} pairs (each test frame against its two best-overlapping training frames), "
          f"enlarged {args.enlarge:g}×")

    def run(label: str, nq: int, nt: int, off_deg: float | None, matching: str) -> None:
        right, good, repeat = 0, [], []
        for q, t, H in pairs:
            qa, da = orb(q, nq, None if off_deg is None else -(turn_of(H) + off_deg))
            tb, db = orb(t, nt, None if off_deg is None else 0.0)
            qa, tb = qa / args.enlarge, tb / args.enlarge
            d = np.linalg.norm(project(H, qa)[:, None] - tb[None], axis=2)
            repeat.append(np.mean(d.min(1) < 3))
            m = features.get("orb").match(da, db, matching)
            pa, pb = qa[m[:, 0]], tb[m[:, 1]]
            good.append(int((np.linalg.norm(project(H, pa) - pb, axis=1) < 4).sum()))
            if len(pa) >= register.MIN_INLIERS:
                M, inl = cv2.estimateAffinePartial2D(pa, pb, method=cv2.RANSAC, ransacReprojThreshold=3.0)
                if M is not None and inl.sum() >= register.MIN_INLIERS:
                    c = np.array([[159.5, 119.5]])
                    right += bool(np.linalg.norm(c @ M[:, :2].T + M[:, 2] - project(H, c)) < 5)
        print(f"   {label:52s} right {right:3d}/{len(pairs)}  true matches median {np.median(good):5.1f}  "
              f"repeatability {np.mean(repeat):.2f}", flush=True)

    run("own orientation, 500 / 1000 keypoints, nearest", 500, 1000, None, "nearest")
    run("own orientation, 500 / 1000, mutual", 500, 1000, None, "cross")
    run("own orientation, 2000 / 2000, nearest", 2000, 2000, None, "nearest")
    for off in (0.0, 5.0, 10.0, 15.0):
        run(f"upright, steered by the true turn + {off:g}°, nearest", 500, 1000, off, "nearest")
    run("upright, steered by the true turn, mutual (the default)", 500, 1000, 0.0, "cross")

    # 3. chance: crops of other ground
    old, new = (load_ortho(next((DATA / "naip").glob(f"*_{y}*.tif"))).image[:, :, :3] for y in ("2012", "2018"))
    rng = np.random.default_rng(9)
    size, n, chance = 240, 0, {"own orientation": [], "upright nearest": [], "upright mutual": []}
    query_r = register.Registrar(n_features=500)
    while n < 150:
        y1, x1, y2, x2 = (int(rng.integers(0, s - size)) for s in (old.shape[0], old.shape[1]) * 2)
        if abs(y1 - y2) < size and abs(x1 - x2) < size:
            continue
        n += 1
        train = register.Registrar(upright=True).detect(old[y1:y1 + size, x1:x1 + size])
        image = new[y2:y2 + size, x2:x2 + size]
        steered = query_r.detect(image, steer=0.0)
        for label, a, b, matching in (("own orientation", query_r.detect(image), train, "nearest"),
                                      ("upright nearest", steered, train.upright, "nearest"),
                                      ("upright mutual", steered, train.upright, "cross")):
            saved = register.STEERED_MATCHING
            register.STEERED_MATCHING = matching
            r = query_r.register(a, b)
            register.STEERED_MATCHING = saved
            chance[label].append(0 if r is None else r.inliers)
    print("3. chance, 150 crop pairs of other ground: "
          + "; ".join(f"{k} {sum(v > 0 for v in x)} registered (max {max(x)} inliers)" for k, x in chance.items()))


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    main()
