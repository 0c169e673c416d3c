"""What the learner holds until a sub-map is written: its learnt frames and the group they gather in.

Along the track a group is the open sub-map; in cells, one cell's frames (a cell flown before is read back from its
sub-map's file first, `read_cell`, so that its sub-map is refitted on its old and new frames). The registrations
between a group's frames are kept with it, for the factors and camera poses fitted when it closes
(`skyloc.learner.Learner`). A cell's keyframes are spread over its ground per heading (`cell_keyframes`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from skyloc import mapstore
from skyloc.describe import Description
from skyloc.registration import camera, packing, register
from skyloc.submap import spread_keyframes


@dataclass
class LearntFrame:
    """A frame as held until its sub-map is written: one description per learnt rotation, keypoints to register."""

    name: str
    enu: np.ndarray
    descriptions: list[Description]
    keypoints: register.Keypoints | None
    focal: float = float("nan")  # focal length in image widths (placement "camera")
    angles: np.ndarray | None = None  # exact attitude (roll, pitch, yaw radians) of a rendered view, whose `enu` is
    # the exact camera centre (a prior map, `skyloc.sim.prior`): its pose is stored as it is, never fitted


@dataclass
class Group:
    """The frames on their way into one sub-map and the registrations between them (indices into `frames`).

    Along the track: the open sub-map. In cells: one cell's frames, its sub-map's old frames first when it has
    one (`record`), then the new ones."""

    frames: list[LearntFrame] = field(default_factory=list)
    offsets: dict[tuple[int, int], complex] = field(default_factory=dict)  # (i, j): frame j's centre in i, pixels
    relations: dict[tuple[int, int], complex] = field(default_factory=dict)  # (i, j): factor_i = factor_j · m
    pairs: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)  # inlier pixels i, j
    record: mapstore.SubmapRecord | None = None  # the cell's sub-map as on disk
    old: int = 0  # frames that came from that sub-map
    ground_z: float | None = None  # the ground's height (ENU up) where frames with exact poses say it


def read_cell(map_dir: Path, record: mapstore.SubmapRecord, rotations: int) -> Group:
    """A cell's written sub-map read back as a group: its frames (each with its `rotations` learnt descriptions,
    keypoints, focal length and, for a rendered view, its exact attitude) and the registrations between them."""
    group = Group()
    submap = mapstore.load_submap(map_dir, record)
    n = len(submap.track)
    keypoints = packing.unpack(submap.refine)[0] if submap.refine else [None] * n
    poses = camera.unpack(submap.refine) if submap.refine else None
    focal = poses.focal if poses is not None else np.full(n, np.nan)
    fixed = submap.refine.get("pose_fixed", np.zeros(n, bool))
    for k in range(n):
        samples = [r * n + k for r in range(rotations)]
        descriptions = [Description(submap.features[i], None if submap.histograms is None
                                    else submap.histograms[i], thumbnail=None if submap.thumbnails is None
                                    else submap.thumbnails[i]) for i in samples]
        group.frames.append(LearntFrame(record.frames[k], submap.track[k], descriptions, keypoints[k],
                                        float(focal[k]), poses.angles[k].copy() if fixed[k] else None))
    group.offsets, group.relations = packing.unpack_pairs(submap.refine)
    group.ground_z = poses.ground_z if fixed.any() else None
    group.record, group.old = record, n
    return group


def cell_keyframes(group: Group, track: np.ndarray, k: int) -> list[int]:
    """A cell's `k` keyframes spread over its ground, separately among the flown frames and among the rendered
    views of each heading (a prior's views at several headings: each heading is then searched)."""
    yaw = [None if f.angles is None else round(float(np.degrees(f.angles[2])) % 360.0, 1) for f in group.frames]
    picks: list[int] = []
    for heading in sorted(set(yaw), key=lambda h: -1.0 if h is None else h):
        members = np.array([i for i, h in enumerate(yaw) if h == heading])
        picks += members[spread_keyframes(track[members], k)].tolist()
    return sorted(picks)
