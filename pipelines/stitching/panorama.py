"""Panoramas from a match graph: maximum spanning tree order, canvas from warped corners, feathering."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .homography import check_homography


@dataclass
class Panorama:
    """image (h,w) uint8, mask (h,w) bool, members: frame keys placed, H_canvas: key -> (3,3)
    mapping that frame's pixels to canvas pixels, dropped: key -> reason, gains: key -> the factor its
    amplitude was multiplied by (gain compensation; empty when none was applied)."""
    image: np.ndarray
    mask: np.ndarray
    members: list
    reference: object
    H_canvas: dict = field(default_factory=dict)
    dropped: dict = field(default_factory=dict)
    gains: dict = field(default_factory=dict)


def maximum_spanning_forest(nodes: list, edges: dict) -> list[tuple]:
    """Edges (a, b) of a maximum spanning forest of the graph {(a, b): weight > 0}.

    One pass over the match graph (Kruskal on descending weight) replaces the original's repeated
    search for the best match between the growing panorama and every remaining image.
    """
    parent = {n: n for n in nodes}

    def find(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    tree = []
    for (a, b), w in sorted(edges.items(), key=lambda kv: (-kv[1], kv[0])):
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[ra] = rb
            tree.append((a, b))
    return tree


def components(nodes: list, tree: list[tuple]) -> list[list]:
    """Connected components (lists of nodes, largest first) of a forest."""
    adj = {n: [] for n in nodes}
    for a, b in tree:
        adj[a].append(b)
        adj[b].append(a)
    seen, comps = set(), []
    for n in nodes:
        if n in seen:
            continue
        stack, comp = [n], []
        seen.add(n)
        while stack:
            x = stack.pop()
            comp.append(x)
            for y in adj[x]:
                if y not in seen:
                    seen.add(y)
                    stack.append(y)
        comps.append(comp)
    return sorted(comps, key=len, reverse=True)


def tree_reference(comp: list, tree: list[tuple], edges: dict):
    """The tree's centre (least eccentricity, so homography chains stay short; ties: strongest node).

    A tree's nodes of least eccentricity are its one or two centres, left when its leaves are peeled
    layer by layer: O(n), where a search from every node would be O(n^2) per panorama round."""
    adj = {n: [] for n in comp}
    cs = set(comp)
    for a, b in tree:
        if a in cs:
            adj[a].append(b)
            adj[b].append(a)
    strength = {n: 0.0 for n in comp}
    for (a, b), w in edges.items():
        if a in cs and b in cs:
            strength[a] += w
            strength[b] += w
    return min(tree_centres(adj), key=lambda n: (-strength[n], str(n)))


def tree_centres(adj: dict) -> list:
    """The one or two nodes of least eccentricity of a tree given as {node: [neighbours]}."""
    degree = {n: len(v) for n, v in adj.items()}
    layer = [n for n, d in degree.items() if d <= 1]
    left = len(adj)
    while left > 2:
        left -= len(layer)
        nxt = []
        for x in layer:
            for y in adj[x]:
                degree[y] -= 1
                if degree[y] == 1:
                    nxt.append(y)
        layer = nxt
    return layer


def chain_homographies(ref, tree: list[tuple], H_pairs: dict) -> dict:
    """key -> H mapping that frame's pixels to the reference's, by walking the tree from ref.

    H_pairs[(a, b)] maps pixels of a to pixels of b (its inverse is used for the other direction).
    """
    adj = {}
    for a, b in tree:
        adj.setdefault(a, []).append(b)
        adj.setdefault(b, []).append(a)
    out = {ref: np.eye(3)}
    stack = [ref]
    while stack:
        x = stack.pop()
        for y in adj.get(x, []):
            if y in out:
                continue
            H_y_x = H_pairs[(y, x)] if (y, x) in H_pairs else np.linalg.inv(H_pairs[(x, y)])
            H = out[x] @ H_y_x
            out[y] = H / H[2, 2]
            stack.append(y)
    return out


def _warped_corners(H: np.ndarray, w: int, h: int, mask: np.ndarray | None = None) -> np.ndarray:
    """Corners of the image (or of its valid pixels' bounding box) mapped by H, (4,2)."""
    x0, y0, x1, y1 = 0, 0, w, h
    if mask is not None and mask.any():
        # the rows and columns holding a valid pixel (np.nonzero of a 640 x 480 mask takes 7x as long)
        ys, xs = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
        x0, y0, x1, y1 = xs[0], ys[0], xs[-1] + 1, ys[-1] + 1
    c = np.array([[x0, y0, 1], [x1, y0, 1], [x1, y1, 1], [x0, y1, 1]], np.float64) @ H.T
    return c[:, :2] / c[:, 2:3]


def _canvas_box(H: np.ndarray, w: int, h: int, cw: int, ch: int) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) of the canvas (cw, ch) that a (w, h) image warped by H can reach: its pixels'
    bilinear footprint (-1..w, -1..h) mapped by H, a pixel more on each side; the whole canvas where a
    corner maps behind the horizon."""
    c = np.array([[-1, -1, 1], [w, -1, 1], [w, h, 1], [-1, h, 1]], np.float64) @ H.T
    if np.any(c[:, 2] <= 1e-9):
        return 0, 0, cw, ch
    xy = c[:, :2] / c[:, 2:3]
    lo, hi = np.floor(xy.min(axis=0)) - 1, np.ceil(xy.max(axis=0)) + 2
    return (int(np.clip(lo[0], 0, cw)), int(np.clip(lo[1], 0, ch)), int(np.clip(hi[0], 0, cw)),
            int(np.clip(hi[1], 0, ch)))


def alignment_residuals(H_ref: dict, H_pairs: dict, w: int, h: int, n: int = 7) -> dict:
    """How well the chained homographies agree with every accepted pair, including the pairs that
    are not tree edges (a loop that does not close shows as ghosting in the panorama).

    For (a, b) with H_ab: grid points of a that H_ab maps inside b are placed on the canvas via a
    and via b; returns {(a, b): median distance in reference pixels}. All pairs in one batch: the
    panorama's misalignment loop calls this once per left-out frame on every pair of the set.
    """
    keys = [(a, b) for a, b in H_pairs if a in H_ref and b in H_ref]
    if not keys:
        return {}
    g = np.stack(np.meshgrid(np.linspace(0, w, n), np.linspace(0, h, n)), -1).reshape(-1, 2)
    gh = np.hstack([g, np.ones((len(g), 1))])

    def mapped(H, p):
        # (m, 3, 3) homographies of (m, k, 3) or (k, 3) points -> (m, k, 2) pixels, (m, k) weights
        q = p @ np.transpose(H, (0, 2, 1))
        return q[..., :2] / q[..., 2:3], q[..., 2]

    H_ab = np.array([H_pairs[e] for e in keys])
    pb, wb = mapped(H_ab, gh)
    inside = (wb > 0) & (pb[..., 0] >= 0) & (pb[..., 0] <= w) & (pb[..., 1] >= 0) & (pb[..., 1] <= h)
    via_a, _ = mapped(np.array([H_ref[a] for a, _ in keys]), gh)
    via_b, _ = mapped(np.array([H_ref[b] for _, b in keys]), np.concatenate([pb, np.ones(wb.shape + (1,))], -1))
    dist = np.where(inside, np.linalg.norm(via_a - via_b, axis=2), np.inf)
    dist.sort(axis=1)
    count = inside.sum(axis=1)
    rows = np.arange(len(keys))
    hi = dist[rows, np.minimum(count // 2, dist.shape[1] - 1)]
    lo = dist[rows, np.maximum((count - 1) // 2, 0)]
    med = np.where(count % 2 == 1, hi, (lo + hi) / 2)          # np.median's middle value(s)
    return {e: float(m) for e, m, c in zip(keys, med, count) if c >= 3}


def render_panorama(images: dict, masks: dict, H_to_ref: dict, reference, *, max_canvas_factor: float = 4.0,
                    max_scale: float = 3.0, max_perspective: float = 1.2, feather_px: float = 0.0,
                    sharpness: float = 1.0) -> Panorama:
    """Warp the images onto one canvas and blend them.

    images/masks: key -> (h,w) uint8 / bool. The canvas is the bounding box of the warped corners.
    A frame whose chained homography is degenerate (too much scale or perspective after several
    hops) or that would blow the canvas beyond max_canvas_factor times the image size in either
    direction is left out (recorded in .dropped), never forced in.
    Blending: each pixel's weight is its distance to the frame's invalid pixels and border raised to
    `sharpness`, so overlaps fade smoothly (feathering) and no seam appears where frames meet. With
    sharpness > 1 the frame whose centre is nearest dominates and the fade narrows: a homography maps
    one plane, and objects off it (table legs over the floor) would otherwise show as double images.
    """
    import cv2
    h, w = next(iter(images.values())).shape
    dropped = {}
    keep = {}
    for k, H in H_to_ref.items():
        why = "" if k == reference else check_homography(H, w, h, max_scale=max_scale, max_perspective=max_perspective)
        if why:
            dropped[k] = f"chained homography: {why}"
        else:
            keep[k] = H
    cap_w, cap_h = max_canvas_factor * w, max_canvas_factor * h
    while True:
        corners = {k: _warped_corners(H, w, h, masks[k]) for k, H in keep.items()}
        allc = np.vstack(list(corners.values()))
        lo, hi = np.floor(allc.min(axis=0)), np.ceil(allc.max(axis=0))
        if (hi[0] - lo[0]) <= cap_w and (hi[1] - lo[1]) <= cap_h or len(keep) <= 1:
            break
        # drop the frame reaching farthest from the reference's centre
        far = max((k for k in keep if k != reference),
                  key=lambda k: np.abs(corners[k] - [w / 2, h / 2]).max())
        dropped[far] = "canvas would exceed the size limit"
        del keep[far]
    cw, ch = int(hi[0] - lo[0]), int(hi[1] - lo[1])
    offset = np.array([[1, 0, -lo[0]], [0, 1, -lo[1]], [0, 0, 1]], np.float64)
    acc = np.zeros((ch, cw), np.float32)
    wsum = np.zeros((ch, cw), np.float32)
    H_canvas = {}
    for k, H in keep.items():
        Hc = offset @ H
        H_canvas[k] = Hc
        m = np.pad(masks[k].astype(np.uint8), 1)      # image border counts as invalid
        dist = cv2.distanceTransform(m, cv2.DIST_L2, 3)[1:-1, 1:-1]
        if feather_px > 0:
            dist = np.minimum(dist, feather_px)
        dist = dist / max(float(dist.max()), 1e-6)
        if sharpness != 1.0:
            dist = dist ** sharpness
        # every valid pixel keeps a small weight: no holes where all frames are near their borders.
        # In place on the float32 array the division made (np.where and a cast: two more image passes)
        dist = dist.astype(np.float32, copy=False)
        np.maximum(dist, np.float32(1e-4), out=dist)
        dist[~masks[k]] = 0.0
        # weights premultiplied before warping: where interpolation mixes a frame's edge with the
        # black outside, image and weight shrink together, so no dark line marks the frame's border.
        # Warped into the frame's own box of the canvas (outside it the warp is 0): a merged panorama's
        # canvas is many frames wide
        bx0, by0, bx1, by1 = _canvas_box(Hc, w, h, cw, ch)
        if bx1 <= bx0 or by1 <= by0:
            continue
        Hb = np.array([[1, 0, -bx0], [0, 1, -by0], [0, 0, 1]], np.float64) @ Hc
        box, size = (slice(by0, by1), slice(bx0, bx1)), (bx1 - bx0, by1 - by0)
        acc[box] += cv2.warpPerspective(images[k].astype(np.float32) * dist, Hb, size, flags=cv2.INTER_LINEAR)
        wsum[box] += cv2.warpPerspective(dist, Hb, size, flags=cv2.INTER_LINEAR)
    mask = wsum > 1e-6
    pano = np.zeros((ch, cw), np.uint8)
    pano[mask] = np.clip(np.round(acc[mask] / wsum[mask]), 0, 255).astype(np.uint8)
    return Panorama(pano, mask, list(keep), reference, H_canvas, dropped)
