"""What a user would get instead of S-BEV, on the same frames: each baseline returns, per test
frame, a node and a map pose (the matched mapping frame's pose), and its time per frame.

- ``sbev-pixels``: nearest neighbour on the raw S-BEV pixels (one-hot, 4x4 pooled), no autoencoder.
- ``rgb-global``: a global descriptor of the left image (a normalised 64x24 grey thumbnail),
  the appearance-only retrieval one would try first.
- ``orb``: ORB features of the left image matched (ratio test) against a few mapping frames of
  every node; the frame with the most matches wins.
GNSS alone needs no matcher: the runner reports the fixes and the GNSS+INS filter.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from sbev.datasets.drive import Drive


@dataclass
class MapFrames:
    """The mapping frames a baseline searches: where they are, their node, their S-BEV."""

    drives: list[Drive]
    drive: np.ndarray
    index: np.ndarray
    poses_map: np.ndarray
    node: np.ndarray
    sbev: np.ndarray  # (N, S, S) uint8


@dataclass
class BaselineRun:
    node: np.ndarray  # (N,) -1 where not run
    pose_map: np.ndarray  # (N, 3) NaN where not run
    ms_per_frame: float


def _pool_onehot(rasters: np.ndarray, num_classes: int, pool: int = 4) -> np.ndarray:
    n, s, _ = rasters.shape
    s2 = s // pool
    out = np.zeros((n, num_classes, s2, s2), np.float32)
    for c in range(1, num_classes):  # class 0 (empty) carries no evidence
        out[:, c] = (rasters[:, : s2 * pool, : s2 * pool] == c).reshape(n, s2, pool, s2, pool).mean(axis=(2, 4))
    flat = out.reshape(n, -1)
    return flat / np.maximum(np.linalg.norm(flat, axis=1, keepdims=True), 1e-6)


def _thumb(rgb: np.ndarray) -> np.ndarray:
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    t = cv2.resize(grey, (64, 24), interpolation=cv2.INTER_AREA).astype(np.float32).ravel()
    t -= t.mean()
    return t / max(float(np.linalg.norm(t)), 1e-6)


def _nearest(db: np.ndarray, queries: np.ndarray) -> np.ndarray:
    import faiss

    index = faiss.IndexFlatIP(db.shape[1])
    index.add(db.astype(np.float32))
    return index.search(queries.astype(np.float32), 1)[1][:, 0]


def _result(mapf: MapFrames, frames: np.ndarray, match: np.ndarray, n: int, ms: float) -> BaselineRun:
    node = np.full(n, -1, np.int64)
    pose = np.full((n, 3), np.nan)
    node[frames] = mapf.node[match]
    pose[frames] = mapf.poses_map[match]
    return BaselineRun(node, pose, ms)


def sbev_pixels(mapf: MapFrames, test_sbev: np.ndarray, frames: np.ndarray, num_classes: int) -> BaselineRun:
    db = _pool_onehot(mapf.sbev, num_classes)
    t = time.perf_counter()
    match = _nearest(db, _pool_onehot(test_sbev[frames], num_classes))
    ms = (time.perf_counter() - t) * 1e3 / max(len(frames), 1)
    return _result(mapf, frames, match, len(test_sbev), ms)


def rgb_global(mapf: MapFrames, test: Drive, frames: np.ndarray) -> BaselineRun:
    db = np.stack([_thumb(mapf.drives[d].left_rgb(int(i))) for d, i in zip(mapf.drive, mapf.index, strict=True)])
    images = [test.left_rgb(int(i)) for i in frames]
    t = time.perf_counter()
    match = _nearest(db, np.stack([_thumb(im) for im in images]))
    ms = (time.perf_counter() - t) * 1e3 / max(len(frames), 1)
    return _result(mapf, frames, match, len(test), ms)


def orb(mapf: MapFrames, test: Drive, frames: np.ndarray, per_node: int, features: int = 500) -> BaselineRun:
    detector = cv2.ORB_create(nfeatures=features)
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING)

    def describe(rgb: np.ndarray):
        return detector.detectAndCompute(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), None)[1]

    db_rows, db_desc = [], []
    for n in np.unique(mapf.node):
        members = np.nonzero(mapf.node == n)[0]
        for j in members[np.linspace(0, len(members) - 1, min(per_node, len(members))).astype(int)]:
            desc = describe(mapf.drives[mapf.drive[j]].left_rgb(int(mapf.index[j])))
            if desc is not None and len(desc) >= 2:
                db_rows.append(j)
                db_desc.append(desc)
    match = np.zeros(len(frames), np.int64)
    t = time.perf_counter()
    for q, i in enumerate(frames):
        desc = describe(test.left_rgb(int(i)))
        best, best_count = 0, -1
        if desc is not None and len(desc) >= 2:
            for row, d in zip(db_rows, db_desc, strict=True):
                pairs = matcher.knnMatch(desc, d, k=2)
                good = sum(1 for p in pairs if len(p) == 2 and p[0].distance < 0.75 * p[1].distance)
                if good > best_count:
                    best, best_count = row, good
        match[q] = best if best_count >= 0 else db_rows[0]
    ms = (time.perf_counter() - t) * 1e3 / max(len(frames), 1)
    return _result(mapf, frames, match, len(test), ms)
