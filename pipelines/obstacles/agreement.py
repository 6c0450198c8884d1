"""How well two box sets of the same cell agree (two sessions, two re-solves of the base stations,
the same reference frame): per box, the distance to its best match in the other set, and the
volume the two sets' unions do not share.

A box matches another when the corner sets coincide: the distance of box a to box b is the largest
distance from a corner of either to the nearest corner of the other (a box turned by 90 deg about an
axis, with its sizes swapped, is the same box and is at distance 0).
"""
from __future__ import annotations

import numpy as np


def corner_distance(ca: np.ndarray, cb: np.ndarray) -> np.ndarray:
    """(k,) symmetric corner distance of one box's corners ca (8, 3) to each of k boxes' cb (k, 8, 3)."""
    d = np.linalg.norm(ca[None, :, None, :] - cb[:, None, :, :], axis=3)      # (k, 8, 8)
    return np.maximum(d.min(axis=2).max(axis=1), d.min(axis=1).max(axis=1))


def best_matches(corners_a: np.ndarray, corners_b: np.ndarray) -> np.ndarray:
    """(n,) distance of each box of a (corners (n, 8, 3)) to its best match among b's (m, 8, 3) (inf if m = 0)."""
    if not len(corners_b):
        return np.full(len(corners_a), np.inf)
    return np.array([float(corner_distance(c, corners_b).min()) for c in corners_a])


def _union_share(corners_a: np.ndarray, boxes_a, boxes_b, samples: int, rng) -> tuple[float, float]:
    """(volume of a's union m3, share of it outside b's union), by points drawn uniformly in a's boxes."""
    vols = np.array([b.volume for b in boxes_a])
    if not len(vols) or vols.sum() <= 0:
        return 0.0, 0.0
    k = rng.choice(len(vols), samples, p=vols / vols.sum())
    local = (rng.random((samples, 3)) - 0.5) * np.array([b.size for b in boxes_a])[k]
    T = np.array([b.T_world_box for b in boxes_a])[k]
    p = np.einsum("nij,nj->ni", T[:, :3, :3], local) + T[:, :3, 3]
    # a point in several of a's boxes is drawn more often: weigh it by 1 / its multiplicity
    mult = np.zeros(samples)
    in_b = np.zeros(samples, bool)
    for b in boxes_a:
        mult += b.contains(p, 1e-9)
    for b in boxes_b:
        in_b |= b.contains(p, 1e-9)
    w = 1.0 / np.maximum(mult, 1)
    union = float(vols.sum() * w.mean())
    return union, float((w * ~in_b).sum() / w.sum())


def box_agreement(boxes_a, boxes_b, tol: float = 0.003, samples: int = 200000, seed: int = 0) -> dict:
    """Agreement of two lists of scanmap.obstacles.Box (same frame): the share of either set's boxes
    with a match within tol (m), the median and 90th percentile of the match distances (m), and the
    volume of each union the other does not hold (m3)."""
    ca = np.array([b.corners() for b in boxes_a]).reshape(-1, 8, 3)
    cb = np.array([b.corners() for b in boxes_b]).reshape(-1, 8, 3)
    d = np.concatenate([best_matches(ca, cb), best_matches(cb, ca)])
    rng = np.random.default_rng(seed)
    ua, sa = _union_share(ca, boxes_a, boxes_b, samples, rng)
    ub, sb = _union_share(cb, boxes_b, boxes_a, samples, rng)
    return {"boxes": [len(boxes_a), len(boxes_b)],
            "matched_share": float(np.mean(d <= tol)) if len(d) else 1.0,
            "match_median_m": float(np.median(d)) if len(d) else 0.0,
            "match_p90_m": float(np.percentile(d, 90)) if len(d) else 0.0,
            "only_a_m3": ua * sa, "only_b_m3": ub * sb, "union_a_m3": ua, "union_b_m3": ub}
