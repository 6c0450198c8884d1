"""The stitching stage: Session + StitchConfig -> StitchResult, and its outputs.

run_stitching reads frames only through the Session it receives. write_outputs writes
OUT/panoramas/*.png and OUT/stitching.json; report_items gives the reconstruction report what it
shows (per-pair consistency figures, panorama paths).
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from scanmap.config import StitchConfig
from scanmap.errors import ScanmapError, SessionError, warn
from scanmap.memory import trim_heap

from . import binning, consistency
from .amplitude import feature_image
from .decompose import MotionEstimate, MotionSettings, PairMatches, estimate_motion
from .features import Features, detect_features, match_features
from .gain import overlap_log_ratio, panorama_images, solve_gains
from .homography import HomographyResult, estimate_homography
from .panorama import (Panorama, alignment_residuals, chain_homographies, components, maximum_spanning_forest,
                       render_panorama,
                       tree_reference)

FORMAT = "scanmap-stitching"
VERSION = 1


@dataclass
class View:
    """One frame prepared for stitching (undistorted pixel grid)."""
    index: int
    feat_img: np.ndarray | None   # (H,W) uint8 scaled by this frame's own pixels (CLAHE'd if configured): what SIFT sees
    amp: np.ndarray           # (H,W) float32 amplitude (the recorded uint16 in a panorama-only view of undistorted pixels)
    mask: np.ndarray          # (H,W) bool
    depth_m: np.ndarray | None    # (H,W) float32 (feat_img and depth_m None: prepared for a panorama only)
    features: Features | None = None


@dataclass
class PairResult:
    i: int
    j: int
    hom: HomographyResult
    motion: MotionEstimate | None = None
    tracker_T: np.ndarray | None = None       # T_cj_ci from the tracker (None without valid poses)
    rotation_deg: float = float("nan")
    translation_mm: float = float("nan")
    flagged: bool = False
    cross_group: bool = False


@dataclass
class GroupResult:
    id: int
    frames: list[int]
    panoramas: list[Panorama] = field(default_factory=list)
    left_out: dict = field(default_factory=dict)     # frame index -> reason


@dataclass
class StitchResult:
    session_name: str
    K: np.ndarray
    width: int
    height: int
    config: StitchConfig
    groups: list[GroupResult]
    pairs: list[PairResult]                 # accepted pairs (homography passed the checks)
    rejected: list[tuple[int, int, str]]
    merged: list[tuple[list[int], Panorama]] = field(default_factory=list)   # (group ids, panorama)
    undistorted: bool = False
    frame_step: int = 1                     # every n-th frame was stitched (stitch_step)
    frames_used: list[int] | None = None    # the frames the stage was to stitch (after min_new_view)

    def consistency_summary(self) -> dict:
        chk = [p for p in self.pairs if p.tracker_T is not None and p.motion is not None and p.motion.R is not None]
        return consistency.summarize(np.array([p.rotation_deg for p in chk]),
                                     np.array([p.translation_mm for p in chk]),
                                     np.array([p.flagged for p in chk], bool))


# ------------------------------------------------------------------------------------------ helpers

class _Undistorter:
    """Remaps images to the pinhole model of the same K, so homographies and rays are exact."""

    def __init__(self, camera):
        import cv2
        self.K = np.asarray(camera.K, float)
        dist = np.asarray(camera.distortion, float)
        self.active = bool(np.any(dist != 0))
        if self.active:
            self.mx, self.my = cv2.initUndistortRectifyMap(self.K, dist, None, self.K,
                                                           (camera.width, camera.height), cv2.CV_32FC1)

    def __call__(self, img: np.ndarray, nearest: bool) -> np.ndarray:
        if not self.active:
            return img
        import cv2
        return cv2.remap(img, self.mx, self.my, cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def _depth_as_radial(camera) -> str:
    return "radial" if camera.depth == "radial" else "z"


def _amp_mask(frame) -> np.ndarray:
    """Where the amplitude image is meaningful: with a ToF confidence image, where the pixel is valid
    (an invalid ToF pixel's amplitude is saturated or noise); without one (a camera image imported as
    amplitude, e.g. TUM grey), wherever it is positive: its texture does not depend on the depth's holes."""
    if frame.amplitude is None:
        return frame.valid
    if frame.confidence is None:
        return frame.amplitude > 0
    return frame.valid & (frame.amplitude > 0)


def _prepare(session, rec_positions, und, cfg: StitchConfig, images_only: bool = False,
             features: dict | None = None) -> dict[int, View]:
    """{frame index: View} of the frames at rec_positions; images_only: amplitude and mask alone (no
    feature image, no depth: all a panorama of matched frames needs; 1.5 of 3.3 MB at 640 x 480).
    features {frame index: Features} found before: those frames' views hold them, and no feature image."""
    features = {} if features is None else features
    views = {}
    idx = [session.frames[p].index for p in rec_positions]
    for fr in session.iter_frames(idx):
        if fr.amplitude is None:
            warn(f"frame {fr.index}: no amplitude image, left out of stitching")
            continue
        mask = und(_amp_mask(fr).astype(np.uint8), True) > 0
        if images_only and not und.active and fr.amplitude.dtype == np.uint16:
            # the recorded array itself (the frame cache's, no copy): its users convert it to float32
            # exactly as below (numpy's ufuncs take uint16 to float32 too), and a merged panorama
            # of hundreds of frames would hold hundreds of float32 copies
            views[fr.index] = View(fr.index, None, fr.amplitude, mask, None)
            continue
        amp = und(fr.amplitude.astype(np.float32), False)
        if images_only:
            views[fr.index] = View(fr.index, None, amp, mask, None)
            continue
        depth = und(np.where(fr.valid, fr.depth_m, 0).astype(np.float32), True)
        found = features.get(fr.index)
        feat = None if found is not None else feature_image(
            amp, mask, scaling=cfg.feature_scaling, lo_pct=cfg.lo_percentile, hi_pct=cfg.hi_percentile,
            gamma=cfg.gamma, clahe=cfg.clahe, clahe_clip=cfg.clahe_clip)
        views[fr.index] = View(fr.index, feat, amp, mask, depth, found)
    return views


def feature_scale(width: int, height: int, cfg: StitchConfig) -> float:
    """The resize factor of the feature image SIFT sees: stitch.feature_scale, lowered so that the
    image has at most stitch.feature_max_pixels pixels (0: no cap)."""
    cap = cfg.feature_max_pixels
    if cap <= 0 or width * height <= cap:
        return cfg.feature_scale
    return min(cfg.feature_scale, float(np.sqrt(cap / (width * height))))


def _features(v: View, cfg: StitchConfig) -> Features:
    if v.features is None:
        h, w = v.feat_img.shape
        v.features = detect_features(v.feat_img, v.mask, n_features=cfg.n_features,
                                     contrast_threshold=cfg.contrast_threshold, scale=feature_scale(w, h, cfg))
    return v.features


def _match_pair(vi: View, vj: View, cfg: StitchConfig, K, w, h, depth_kind, T_prior: dict) -> PairResult:
    fi, fj = _features(vi, cfg), _features(vj, cfg)
    mm = match_features(fi, fj, ratio=cfg.ratio)
    xi, xj = fi.xy[mm[:, 0]], fj.xy[mm[:, 1]]
    hom = estimate_homography(xi, xj, w, h, method=cfg.method, threshold_px=cfg.threshold_px,
                              min_inliers=cfg.min_inliers, min_inlier_ratio=cfg.min_inlier_ratio,
                              max_scale=cfg.max_scale, max_perspective=cfg.max_perspective, seed=cfg.seed)
    pr = PairResult(vi.index, vj.index, hom)
    if not hom.ok:
        return pr
    if vi.index in T_prior and vj.index in T_prior:
        pr.tracker_T = consistency.relative_motion(T_prior[vi.index], T_prior[vj.index])
    R_prior = None if pr.tracker_T is None else pr.tracker_T[:3, :3]
    depth_ok = np.count_nonzero(vi.depth_m > 0) > 0
    matches = PairMatches(xi, xj, hom.inliers, vi.depth_m if depth_ok else None, vj.depth_m if depth_ok else None)
    pr.motion = estimate_motion(hom.H, matches, K, (w, h), depth_kind, R_prior, MotionSettings.from_config(cfg))
    if pr.tracker_T is not None and pr.motion.R is not None:
        pr.rotation_deg, pr.translation_mm = consistency.pair_consistency(pr.motion.R, pr.motion.t_m, pr.tracker_T)
        pr.flagged = consistency.is_flagged(pr.rotation_deg, pr.translation_mm, pr.motion.sigma_rotation_deg,
                                            pr.motion.sigma_translation_mm, cfg.flag_rotation_deg,
                                            cfg.flag_translation_mm, cfg.flag_sigma)
    return pr


def _panoramas_of(nodes: list[int], pairs: list[PairResult], views: dict[int, View], cfg: StitchConfig,
                  ratios: dict | None = None) -> tuple[list[Panorama], dict]:
    """Panoramas of the connected parts (>= 2 frames) of the match graph on nodes; singletons -> left_out.

    After chaining the tree's homographies, every accepted pair (tree edge or not) is checked
    against the chain; the frame whose pairs disagree most (parallax, a bad match) is left out and
    the tree rebuilt, until all frames agree within cfg.max_misalignment_px. So a panorama loses
    images rather than shows ghosts. ratios: the pairs' overlap log ratios measured so far (see
    _display_images), extended here.
    """
    h, w = next(iter(views.values())).mask.shape
    H_all = {(p.i, p.j): p.hom.H for p in pairs if p.i in views and p.j in views}
    E_all = {(p.i, p.j): float(p.hom.n_inliers) for p in pairs if p.i in views and p.j in views}
    out, left = [], {}
    todo = [list(nodes)]
    spare: list[int] = []        # frames dropped for misalignment get one more chance among themselves
    second = False
    while todo or (spare and not second):
        if not todo:
            todo, spare, second = [spare], [], True
            for k in todo[0] if len(todo[0]) > 1 else []:    # one frame alone keeps why it was dropped
                left.pop(k, None)
        cur = todo.pop(0)
        cs = set(cur)
        edges = {e: v for e, v in E_all.items() if e[0] in cs and e[1] in cs}
        tree = maximum_spanning_forest(cur, edges)
        comps = components(cur, tree)
        for comp in comps[1:]:
            todo.append(comp) if len(comp) > 1 else left.setdefault(comp[0], "no accepted homography to "
                                                                              "any other frame of its group")
        comp = comps[0]
        if len(comp) < 2:
            left.setdefault(comp[0], "no accepted homography to any other frame of its group")
            continue
        ref, H_ref, score = _chain_and_score(comp, E_all, H_all, w, h)
        worst = max(comp, key=lambda k: score[k])
        if score[worst] > cfg.max_misalignment_px:
            left[worst] = f"misaligned by {score[worst]:.1f} px with its neighbours in the panorama"
            if not second:
                spare.append(worst)
            todo.insert(0, [k for k in comp if k != worst])
            continue
        if _take_back(comp, todo, spare, left, out, nodes, E_all, H_all, w, h, cfg.max_misalignment_px):
            ref, H_ref, _ = _chain_and_score(comp, E_all, H_all, w, h)
        images, gains = _display_images(comp, H_all, views, cfg, ratios)
        pano = render_panorama(images, {k: views[k].mask for k in comp}, H_ref, ref,
                               max_canvas_factor=cfg.max_canvas_factor, sharpness=cfg.blend_sharpness)
        pano.gains = {k: gains[k] for k in pano.members} if cfg.gain_compensation else {}
        for k, why in pano.dropped.items():
            left[k] = why
        if len(pano.members) >= 2:
            out.append(pano)
    return out, left


def _chain_and_score(comp: list[int], E_all: dict, H_all: dict, w: int, h: int) -> tuple:
    """(reference, {frame: H to the reference}, {frame: its worst pair's misalignment px}) of the
    frames comp (connected by the accepted pairs E_all {(a, b): inliers}, H_all {(a, b): (3, 3)})
    through their maximum spanning tree."""
    cc = set(comp)
    edges = {e: v for e, v in E_all.items() if e[0] in cc and e[1] in cc}
    tree = maximum_spanning_forest(comp, edges)
    ref = tree_reference(comp, tree, edges)
    H_ref = chain_homographies(ref, tree, H_all)
    res = alignment_residuals(H_ref, {e: H for e, H in H_all.items() if e[0] in cc and e[1] in cc}, w, h)
    score = {k: 0.0 for k in comp}
    for (a, b), r in res.items():
        score[a], score[b] = max(score[a], r), max(score[b], r)
    return ref, H_ref, score


def _take_back(comp: list[int], todo: list[list[int]], spare: list[int], left: dict, out: list[Panorama],
               nodes: list[int], E_all: dict, H_all: dict, w: int, h: int, max_px: float) -> bool:
    """Grow comp (frames that agree, about to be rendered) in place by the frames _regrow takes back
    from the misalignment loop's state (todo, spare, left: updated in place), whether any was."""
    cc = set(comp)
    placed = {k for p in out for k in p.members}
    pending = {k for t in todo for k in t}
    # a frame alone, or a frame of a pending part of >= 3; a part of two is consistent by itself (one
    # pair) and goes whole, so taking one frame never leaves the other in no panorama
    units = [[k] for k in nodes if k not in cc and k not in placed and k not in pending]
    units += [[k] for t in todo if len(t) > 2 for k in t] + [t for t in todo if len(t) == 2]
    grown = _regrow(comp, units, E_all, H_all, w, h, max_px)
    back = set(grown) - cc
    if not back:
        return False
    comp[:] = grown
    spare[:] = [k for k in spare if k not in back]
    for k in back:
        left.pop(k, None)
    rest = [[k for k in t if k not in back] for t in todo]
    for t in rest:
        if len(t) == 1:       # its part's other frames joined the panorama; it did not fit
            left[t[0]] = f"misaligned by more than {max_px:g} px with the panorama its pairs join"
    todo[:] = [t for t in rest if len(t) > 1]
    return True


def _regrow(comp: list[int], units: list[list[int]], E_all: dict, H_all: dict, w: int, h: int,
            max_px: float) -> list[int]:
    """comp with those of units added back that keep it within max_px: comp is a
    set of frames that agree; units are the parts the misalignment loop has not placed (a frame it
    dropped, a part cut off when the frame linking it went), tried whole, one at a time, those with
    most inliers to comp first. The loop drops the worst frame of the moment; once the culprit of a
    disagreement has gone, a frame dropped before it, and the part only it linked, may fit again
    (TUM: a group cut off the merged panorama by the drop of the frame that linked it). A unit is
    taken whole or not at all."""
    comp, units = list(comp), [list(u) for u in units]
    while units:
        cc = set(comp)
        link = [sum(v for e, v in E_all.items() if (e[0] in cc) != (e[1] in cc) and (e[0] in u or e[1] in u))
                for u in units]
        for n in sorted(range(len(units)), key=lambda n: (-link[n], units[n])):
            if link[n] <= 0:
                return comp
            _, _, score = _chain_and_score(comp + units[n], E_all, H_all, w, h)
            if max(score.values()) <= max_px:
                comp += units.pop(n)
                break
        else:
            return comp
    return comp


def _display_images(comp: list[int], H_all: dict, views: dict[int, View], cfg: StitchConfig,
                    known: dict | None = None) -> tuple[dict, dict]:
    """The panorama's grey images: amplitudes times per-frame gains solved from the accepted pairs'
    overlaps (so no seam shows where the exposure or the range changed), then one range for all.
    known {(a, b, H bytes): ratio}: overlaps measured for another panorama of the same frames (a merged
    panorama's pairs are its groups'; the frames' amplitudes are the same), read and extended."""
    amps = {k: views[k].amp for k in comp}
    masks = {k: views[k].mask for k in comp}
    gains = {k: 1.0 for k in comp}
    if cfg.gain_compensation:
        cs = set(comp)
        known = {} if known is None else known
        ratios = {}
        for (a, b), H in H_all.items():
            if a in cs and b in cs:
                key = (a, b, np.asarray(H).tobytes())
                if key not in known:
                    known[key] = overlap_log_ratio(amps[a], masks[a], amps[b], masks[b], H)
                ratios[(a, b)] = known[key]
        gains = solve_gains(comp, ratios)
    return panorama_images(amps, masks, gains, lo_pct=cfg.lo_percentile, hi_pct=cfg.hi_percentile,
                           gamma=cfg.panorama_gamma), gains


# ------------------------------------------------------------------------------------------ stage

def stitch_step(t: np.ndarray, cfg: StitchConfig) -> int:
    """Every how many-th frame is stitched: ``cfg.frame_step``, or more where the frames (times ``t``
    (n,) s) come faster than ``cfg.max_rate_hz``."""
    step = cfg.frame_step
    dt = np.diff(np.asarray(t, float))
    dt = dt[np.isfinite(dt) & (dt > 0)]
    if cfg.max_rate_hz > 0 and len(dt):
        step = max(step, int(round(1.0 / (cfg.max_rate_hz * float(np.median(dt))))))
    return step


def _bin(name: str, sel, valid_all, T_all, depth, cfg: StitchConfig, K, size, step: int) -> list[list[int]]:
    """Groups (lists of frame positions) of the selected frames `sel` (n,) bool: by pose where there
    are poses (valid_all (n,), T_all (n,4,4), scene depth (n,) m), the rest by time order.
    size: (width, height) of the images; step: the positions' spacing (stitch_step)."""
    have_pose = sel & valid_all
    if have_pose.sum() == 0:
        warn(f"{name}: no frame has a tracker pose; grouping consecutive frames "
             f"{cfg.max_group_size} at a time")
        p_ok = np.flatnonzero(sel)
        groups_pos = [list(p_ok[k:k + cfg.max_group_size]) for k in range(0, len(p_ok), cfg.max_group_size)]
    else:
        if cfg.binning == "coordinate":
            groups_pos = binning.bin_by_coordinate(T_all, have_pose, axis=cfg.bin_axis, tolerance=cfg.bin_tolerance,
                                                   max_group_size=cfg.max_group_size)
        else:
            groups_pos = binning.bin_by_view(T_all, have_pose, K, *size, depth,
                                             min_overlap=cfg.min_overlap,
                                             max_baseline_ratio=cfg.max_baseline_ratio, max_group_size=cfg.max_group_size)
        if (sel & ~valid_all).any():
            warn(f"{name}: {int((sel & ~valid_all).sum())} frames without a valid tracker pose "
                 "grouped by time (their pairs are not checked against the tracker)")
        # a frame alone in its group could never be stitched: frames without a pose (a tracking loss)
        # and those binning left alone (a fast close pass outruns the baseline limit) go by time order,
        # as consecutive frames of a hand-held camera overlap most; the homography checks decide
        alone = [g[0] for g in groups_pos if len(g) == 1]
        groups_pos = [g for g in groups_pos if len(g) > 1]
        loose = np.union1d(np.flatnonzero(sel & ~valid_all), np.asarray(alone, int))
        groups_pos += binning.group_by_time(loose, groups_pos, cfg.max_group_size, step)
    return groups_pos


def pairs_to_match(nodes: list[int], T_prior: dict, depth_of: dict, K, w: int, h: int, k: int) -> list[tuple[int, int]]:
    """The pairs (i, j), i before j in ``nodes`` (a group's frame indices, in time order), to match:
    each frame with its ``k`` partners of largest predicted overlap (tracker poses ``T_prior`` {index:
    (4, 4)}, scene depths ``depth_of`` {index: m}), or nearest in time if a frame of the group has no
    pose; every pair if ``k`` is 0 or the group is small. A frame's best partners are the pairs with
    most inliers, which the panorama's spanning tree uses anyway; pairs of little overlap are the
    ones most often rejected, after a full matching."""
    n = len(nodes)
    if k <= 0 or n <= k + 1:
        return [(nodes[a], nodes[b]) for a in range(n) for b in range(a + 1, n)]
    if all(i in T_prior for i in nodes):
        Tb = np.array([T_prior[i] for i in nodes])
        db = np.array([depth_of[i] for i in nodes])
        score = binning.overlap_matrix(Tb, db, Tb, db, K, w, h)
    else:
        pos = np.arange(n)
        score = -np.abs(pos[:, None] - pos[None, :]).astype(float)
    np.fill_diagonal(score, -np.inf)
    chosen = set()
    for a in range(n):
        # ties (equal overlap) go to the nearer frame in time
        order = sorted(range(n), key=lambda b: (-score[a, b], abs(a - b)))[:k]
        chosen.update((min(a, b), max(a, b)) for b in order)
    return [(nodes[a], nodes[b]) for a, b in sorted(chosen)]


def run_stitching(session, cfg: StitchConfig | None = None, merge_after=None) -> StitchResult:
    """Stitch a session's amplitude images. Frames come only through session.load_frame/iter_frames.
    merge_after: called (and waited for) before the groups are merged, whose panorama holds the images
    of all its frames at once (0.6 GiB for 400 frames of 640 x 480): a host running stitching beside
    stages of high memory holds it back until they are done.

    Raises SessionError when the session has no amplitude images at all.
    """
    cfg = StitchConfig() if cfg is None else cfg
    if cfg.frame_step < 1 or cfg.max_group_size < 2:
        raise ScanmapError(f"stitch.frame_step = {cfg.frame_step} must be >= 1 and stitch.max_group_size = "
                           f"{cfg.max_group_size} >= 2")
    cam = session.camera
    K, w, h = np.asarray(cam.K, float), cam.width, cam.height
    if not any(r.amplitude for r in session.frames):
        raise SessionError(f"{session.path}: no amplitude images; stitching needs them")
    und = _Undistorter(cam)
    depth_kind = _depth_as_radial(cam)
    t_all, T_all, valid_all = session.camera_poses_prior()
    step = stitch_step(t_all, cfg)
    positions = list(range(0, len(session.frames), step))

    # pass 1: scene depth per frame (for binning); the amplitude is scaled per frame (features) and
    # per panorama after gain compensation, never by one range for the session
    med_depth = np.full(len(session.frames), np.nan)
    any_amplitude = False
    pos_of = {r.index: p for p, r in enumerate(session.frames)}
    for fr in session.iter_frames([session.frames[p].index for p in positions]):
        v = fr.valid
        if v.any():
            med_depth[pos_of[fr.index]] = float(np.median(fr.depth_m[v]))
        any_amplitude |= fr.amplitude is not None
    if not any_amplitude:
        raise SessionError(f"{session.path}: no readable frame with an amplitude image")
    loaded = np.isfinite(med_depth)
    sel = np.zeros(len(session.frames), bool)
    sel[positions] = True
    sel &= loaded
    if cfg.min_new_view > 0:
        sel &= binning.frames_adding_view(T_all, sel & valid_all, K, w, h, med_depth, cfg.min_new_view)
    have_pose = sel & valid_all
    groups_pos = _bin(session.name, sel, valid_all, T_all, np.where(loaded, med_depth, 0.0), cfg, K, (w, h), step)
    T_prior = {session.frames[p].index: T_all[p] for p in np.flatnonzero(have_pose)}

    groups: list[GroupResult] = []
    pairs: list[PairResult] = []
    rejected: list[tuple[int, int, str]] = []
    features: dict[int, Features] = {}      # of the panoramas' frames, for merging (not their images)
    ratios: dict = {}                       # the pairs' overlap log ratios (gains), for merging too
    for gid, gp in enumerate(groups_pos):
        frames_idx = [session.frames[p].index for p in gp]
        g = GroupResult(gid, frames_idx)
        groups.append(g)
        if len(gp) < 2:
            continue
        views = _prepare(session, gp, und, cfg)
        nodes = [k for k in frames_idx if k in views]
        gpairs = []
        depth_of = {k: med_depth[pos_of[k]] for k in nodes}
        for a, b in pairs_to_match(nodes, T_prior, depth_of, K, w, h, cfg.pair_neighbours):
            pr = _match_pair(views[a], views[b], cfg, K, w, h, depth_kind, T_prior)
            if pr.hom.ok:
                gpairs.append(pr)
            else:
                rejected.append((pr.i, pr.j, pr.hom.reason))
        pairs.extend(gpairs)
        g.panoramas, g.left_out = _panoramas_of(nodes, gpairs, views, cfg, ratios)
        for k, why in g.left_out.items():
            warn(f"group {gid}: frame {k} left out of the panorama ({why})")
        features.update({k: v.features for k, v in views.items() if any(k in p.members for p in g.panoramas)})

    res = StitchResult(session.name, K, w, h, cfg, groups, pairs, rejected, undistorted=und.active, frame_step=step,
                       frames_used=[session.frames[p].index for p in np.flatnonzero(sel)])
    if cfg.merge_groups and T_prior:
        def views_of(frames, images_only=False):
            # prepared again from the session (the same arrays), features kept: a long recording's
            # images are not all held at once (3.3 MB a frame at 640 x 480)
            return _prepare(session, sorted(pos_of[k] for k in frames), und, cfg, images_only, features)

        if merge_after is not None:
            merge_after()
        res.merged = _merge_groups(res, views_of, T_prior, med_depth, pos_of, cfg, K, w, h, depth_kind, ratios)
    return res


def _merge_groups(res: StitchResult, views_of, T_prior: dict, med_depth, pos_of, cfg, K, w, h,
                  depth_kind, ratios: dict | None = None, per_pair: int = 3, min_pred_overlap: float = 0.3,
                  neighbours: int = 3) -> list:
    """Join group panoramas that share a view: match the few cross-group frame pairs the tracker
    predicts to overlap most, and render the union of the groups from the original frames (warping
    panoramas into each other would compound their distortions). Each part is tried against its
    ``neighbours`` best-overlapping other parts only, so the matching grows linearly with the
    recording even where the path loops back over itself. views_of(frame indices) -> {index: View}
    prepares the frames (with the features their groups found)."""
    owner = {}
    for g in res.groups:
        for p_i, p in enumerate(g.panoramas):
            for k in p.members:
                owner[k] = (g.id, p_i)
    parts = sorted(set(owner.values()))
    if len(parts) < 2:
        return []
    members = {pt: [k for k, o in owner.items() if o == pt] for pt in parts}
    posed = {pt: [k for k in ks if k in T_prior] for pt, ks in members.items()}     # candidates need poses
    cross: list[PairResult] = []
    tried = {(p.i, p.j) for p in res.pairs} | {(i, j) for i, j, _ in res.rejected}
    candidates: dict[tuple[int, int], list] = {}
    near = _near_cameras(posed, T_prior, med_depth, pos_of, 2 * cfg.max_baseline_ratio)
    for a in range(len(parts)):
        for b in range(a + 1, len(parts)):
            if parts[a][0] == parts[b][0]:
                continue      # two parts of one group were split on purpose (misaligned): not re-joined
            mb = posed[parts[b]]
            rows = near(parts[a], parts[b])
            if not mb or not rows.any():
                continue
            ma = [int(k) for k in np.array(posed[parts[a]])[rows]]
            ov = _cross_overlap(ma, mb, T_prior, med_depth, pos_of, K, w, h, 2 * cfg.max_baseline_ratio)
            cand = [(float(o), min(ki, kj), max(ki, kj)) for ki, row in zip(ma, ov) for kj, o in zip(mb, row)
                    if o >= min_pred_overlap and (min(ki, kj), max(ki, kj)) not in tried]
            if cand:
                candidates[(a, b)] = sorted(cand, reverse=True)[:per_pair]
    best_of: dict[int, list] = {}
    for (a, b), cand in candidates.items():
        best_of.setdefault(a, []).append((cand[0][0], (a, b)))
        best_of.setdefault(b, []).append((cand[0][0], (a, b)))
    chosen = {ab for lst in best_of.values() for _, ab in sorted(lst, reverse=True)[:neighbours]}
    views = views_of({k for ab in chosen for _, ki, kj in candidates[ab] for k in (ki, kj)})
    for ab in sorted(chosen):
        for _, ki, kj in candidates[ab]:
            pr = _match_pair(views[ki], views[kj], cfg, K, w, h, depth_kind, T_prior)
            why = _cross_group_problem(pr, cfg)
            if not why:
                pr.cross_group = True
                cross.append(pr)
            else:
                res.rejected.append((pr.i, pr.j, "cross-group: " + why))
    del views       # the cross pairs' full views (3.3 MB a frame at 640 x 480), before the merged panoramas
    trim_heap()
    res.pairs.extend(cross)
    if not cross:
        return []
    # union of parts joined by cross edges
    parent = {pt: pt for pt in parts}

    def find(x):
        while parent[x] != x:
            x = parent[x]
        return x

    for pr in cross:
        ra, rb = find(owner[pr.i]), find(owner[pr.j])
        if ra != rb:
            parent[ra] = rb
    merged = []
    for root in sorted({find(pt) for pt in parts}):
        set_parts = [pt for pt in parts if find(pt) == root]
        if len(set_parts) < 2:
            continue
        nodes = sorted(k for pt in set_parts for k in members[pt])
        ns = set(nodes)
        use = [p for p in res.pairs if p.i in ns and p.j in ns]
        panos, left = _panoramas_of(nodes, use, views_of(nodes, images_only=True), cfg, ratios)
        for pano in panos:
            gids = sorted({owner[k][0] for k in pano.members})
            if len(gids) >= 2:
                merged.append((gids, pano))
    return merged


def _cross_overlap(ma: list[int], mb: list[int], T_prior: dict, med_depth, pos_of: dict, K, w: int, h: int,
                   ratio: float) -> np.ndarray:
    """(len(ma), len(mb)) predicted overlap of cameras ma with cameras mb, 0 where their baseline
    exceeds ``ratio`` times the smaller scene depth."""
    Ta, Tb = np.array([T_prior[k] for k in ma]), np.array([T_prior[k] for k in mb])
    da, db = np.array([med_depth[pos_of[k]] for k in ma]), np.array([med_depth[pos_of[k]] for k in mb])
    ov = binning.overlap_matrix(Ta, da, Tb, db, K, w, h)
    base = np.linalg.norm(Tb[None, :, :3, 3] - Ta[:, None, :3, 3], axis=2)
    return np.where(base <= ratio * np.minimum(db[None, :], da[:, None]), ov, 0.0)


def _near_cameras(posed: dict, T_prior: dict, med_depth, pos_of: dict, ratio: float):
    """near(part_a, part_b) -> (len(posed[part_a]),) bool: which of a's cameras lie within ``ratio``
    times the smaller scene depth of some camera of b, the baseline beyond which the cross-group
    candidates' predicted overlap is zeroed anyway. The close pairs come from one k-d tree of all
    cameras, so the parts that cannot overlap cost no projection (the pairs of parts grow
    quadratically with the recording) and no matrix of all camera pairs is made."""
    from scipy.spatial import cKDTree

    order = [k for ks in posed.values() for k in ks]
    partners: dict[int, set] = {k: set() for k in order}
    depth = np.array([med_depth[pos_of[k]] for k in order])
    if len(order) > 1 and np.isfinite(depth).any():
        xyz = np.array([T_prior[k][:3, 3] for k in order])
        reach = ratio * float(np.nanmax(depth)) * (1 + 1e-9) + 1e-12
        ij = cKDTree(xyz).query_pairs(reach, output_type="ndarray")
        base = np.linalg.norm(xyz[ij[:, 1]] - xyz[ij[:, 0]], axis=1)
        for i, j in ij[base <= ratio * np.minimum(depth[ij[:, 0]], depth[ij[:, 1]])]:
            partners[order[i]].add(order[j])
            partners[order[j]].add(order[i])

    def near(pa, pb):
        others = set(posed[pb])
        return np.array([not partners[k].isdisjoint(others) for k in posed[pa]], bool)

    return near


def _cross_group_problem(pr: PairResult, cfg: StitchConfig) -> str:
    """Why a cross-group pair may not join two panoramas ('' if it may). Inside a group every pair is
    checked against the others through the chained homographies; a cross-group pair is mostly the only
    link between its two parts, so its one check is the tracker's, which cannot catch a wrong match
    whose own rotation uncertainty exceeds the flag limit (seed 7: a 19-inlier pair 3.2 deg off the
    truth, sigma 1.6 deg, unflagged)."""
    if not pr.hom.ok:
        return pr.hom.reason
    sigma = pr.motion.sigma_rotation_deg if pr.motion is not None else float("nan")
    if np.isfinite(sigma) and sigma > cfg.flag_rotation_deg:
        return (f"rotation uncertain by {sigma:.1f} deg, more than stitch.flag_rotation_deg = "
                f"{cfg.flag_rotation_deg:g}: too weak to join panoramas")
    return ""


# ------------------------------------------------------------------------------------------ outputs

def _pair_dict(p: PairResult) -> dict:
    m = p.motion
    d = {"i": p.i, "j": p.j, "H": p.hom.H.tolist(), "inliers": p.hom.n_inliers, "matches": p.hom.n_matches,
         "confidence": round(p.hom.confidence, 3),
         "reproj_median_px": float(np.median(p.hom.reproj_px)) if p.hom.reproj_px.size else None,
         "cross_group": p.cross_group}
    if m is not None and m.R is not None:
        d.update({"R": m.R.tolist(), "t_m": None if m.t_m is None else [float(x) for x in m.t_m],
                  "n": [float(x) for x in m.n], "choice": m.choice,
                  "R_decomposition": m.R_decomp.tolist(),
                  "t_decomposition_m": None if m.t_decomp_m is None else [float(x) for x in m.t_decomp_m],
                  "plane_matches": m.n_plane, "plane_distance_m": None if not np.isfinite(m.plane_d_m) else m.plane_d_m,
                  "n_depth": None if m.n_depth is None else [float(x) for x in m.n_depth],
                  "refined_matches": m.n_refine,
                  "R_3d": None if m.R3 is None else m.R3.tolist(),
                  "t_3d_m": None if m.t3_m is None else [float(x) for x in m.t3_m], "matches_3d": m.n_3d,
                  "sigma_rotation_deg": None if not np.isfinite(m.sigma_rotation_deg) else m.sigma_rotation_deg,
                  "sigma_translation_mm": None if not np.isfinite(m.sigma_translation_mm) else m.sigma_translation_mm,
                  "refined_rms_px": None if not np.isfinite(m.refine_rms_px) else m.refine_rms_px,
                  "candidates": [{"R": c.R.tolist(), "t_over_d": c.t_over_d.tolist(), "n": c.n.tolist(),
                                  "visible": k in m.visible} for k, c in enumerate(m.candidates)],
                  "chosen": m.chosen, "chosen_before_refinement": m.chosen_initial,
                  "choice_before_refinement": m.choice_initial})
        if m.reason:
            d["motion_problem"] = m.reason
    if p.tracker_T is not None:
        d["tracker"] = {"R": p.tracker_T[:3, :3].tolist(), "t_m": p.tracker_T[:3, 3].tolist()}
        if m is not None and m.R is not None:
            d["consistency"] = {"rotation_deg": p.rotation_deg,
                                "translation_mm": None if not np.isfinite(p.translation_mm) else p.translation_mm,
                                "flagged": p.flagged}
    return d


def _gains_dict(p: Panorama) -> dict:
    return {str(k): round(float(g), 4) for k, g in sorted(p.gains.items())}


def result_to_dict(res: StitchResult, panorama_paths: dict | None = None) -> dict:
    """The stitching.json content. panorama_paths: id -> relative path (from write_outputs)."""
    panorama_paths = panorama_paths or {}
    groups = []
    for g in res.groups:
        groups.append({"id": g.id, "frames": g.frames,
                       "panoramas": [{"path": panorama_paths.get(("group", g.id, k)), "frames": sorted(p.members),
                                      "reference": p.reference, "gains": _gains_dict(p)}
                                     for k, p in enumerate(g.panoramas)],
                       "left_out": {str(k): v for k, v in g.left_out.items()}})
    merged = [{"id": k, "groups": gids, "frames": sorted(p.members), "reference": p.reference,
               "path": panorama_paths.get(("merged", k)), "left_out": {str(a): b for a, b in p.dropped.items()},
               "gains": _gains_dict(p)}
              for k, (gids, p) in enumerate(res.merged)]
    chk = [p for p in res.pairs if p.tracker_T is not None and p.motion is not None and p.motion.R is not None]
    return {
        "format": FORMAT, "version": VERSION, "session": res.session_name,
        "camera": {"K": res.K.tolist(), "width": res.width, "height": res.height,
                   "pixels": "undistorted" if res.undistorted else "as recorded"},
        "convention": "H maps pixels of frame i to pixels of frame j; X_j = R X_i + t_m (camera i to camera j); "
                      "n is the plane normal in camera i, n.X = d > 0",
        "config": dataclasses.asdict(res.config), "frame_step_used": res.frame_step,
        "frames_used": res.frames_used,
        "groups": groups, "merged": merged,
        "pairs": [_pair_dict(p) for p in res.pairs],
        "rejected": [{"i": i, "j": j, "reason": r} for i, j, r in res.rejected],
        "consistency": res.consistency_summary(),
        "frames_flagged": {str(k): v for k, v in consistency.flag_frames([(p.i, p.j) for p in chk],
                                                                         np.array([p.flagged for p in chk])).items()},
    }


def write_outputs(res: StitchResult, out_dir: str | Path) -> Path:
    """Write OUT/panoramas/group_GGG[_k].png, OUT/panoramas/merged_MMM.png and OUT/stitching.json.
    Returns the path of stitching.json."""
    import cv2
    out = Path(out_dir)
    (out / "panoramas").mkdir(parents=True, exist_ok=True)
    for old in [*(out / "panoramas").glob("group_*.png"), *(out / "panoramas").glob("merged_*.png")]:
        old.unlink()      # a previous run's panoramas must not pass for this run's
    paths = {}
    for g in res.groups:
        for k, p in enumerate(g.panoramas):
            rel = f"panoramas/group_{g.id:03d}" + (f"_{k}" if k else "") + ".png"
            if not cv2.imwrite(str(out / rel), p.image):
                raise ScanmapError(f"could not write {out / rel}")
            paths[("group", g.id, k)] = rel
    for k, (_, p) in enumerate(res.merged):
        rel = f"panoramas/merged_{k:03d}.png"
        if not cv2.imwrite(str(out / rel), p.image):
            raise ScanmapError(f"could not write {out / rel}")
        paths[("merged", k)] = rel
    js = out / "stitching.json"
    tmp = js.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result_to_dict(res, paths), indent=1))
    tmp.replace(js)
    return js


def report_items(out_dir: str | Path) -> dict:
    """What the reconstruction report shows, read from a stitching stage's output folder.

    Returns {"panoramas": [absolute png paths, groups then merged], "pairs": [{"i", "j", "inliers",
    "rotation_deg", "translation_mm", "flagged"}], "summary": consistency summary, "frames_flagged": {...}}.
    Raises ScanmapError if OUT/stitching.json is missing or not a stitching result.
    """
    from scanmap.safeio import read_json

    out = Path(out_dir)
    js = out / "stitching.json"
    d = read_json(js, f"{js} (stitching output)", expect=dict)
    if d.get("format") != FORMAT:
        raise ScanmapError(f"{js}: format {d.get('format')!r} is not {FORMAT}")
    try:     # a file edited or truncated by hand: a missing key or a value of another type
        return _report_items(out, d)
    except (KeyError, TypeError, AttributeError, ValueError, OverflowError) as exc:
        raise ScanmapError(f"{js}: not a stitching result ({type(exc).__name__}: {str(exc)[:80]})") from None


def _report_items(out: Path, d: dict) -> dict:
    paths = [p.get("path") for g in d["groups"] for p in g["panoramas"]] + [m.get("path") for m in d["merged"]]
    paths = [p for p in paths if p]
    if not all(isinstance(p, str) and ".." not in Path(p).parts and not Path(p).is_absolute() for p in paths):
        raise ValueError("panorama paths must lie inside the output folder")
    pngs = [str(out / p) for p in paths]
    pairs = []
    for p in d["pairs"]:
        c = p.get("consistency") or {}
        pairs.append({"i": int(p["i"]), "j": int(p["j"]), "inliers": int(p["inliers"]),
                      "rotation_deg": _number_or_none(c.get("rotation_deg")),
                      "translation_mm": _number_or_none(c.get("translation_mm")),
                      "flagged": None if c.get("flagged") is None else bool(c["flagged"])})
    summary, flagged = d["consistency"], d["frames_flagged"]
    if not isinstance(summary, dict) or not isinstance(flagged, dict):
        raise TypeError("consistency and frames_flagged must be objects")
    return {"panoramas": pngs, "pairs": pairs, "summary": summary, "frames_flagged": flagged}


def _number_or_none(v) -> float | None:
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise TypeError(f"{v!r} is not a number")
    return float(v)


def stitch_stage(session, cfg: StitchConfig | None, out_dir: str | Path, merge_after=None) -> dict:
    """The stage as `scanmap reconstruct` embeds it: run, write OUT/panoramas + OUT/stitching.json,
    and return :func:`report_items` (panorama paths and per-pair consistency figures). merge_after:
    see :func:`run_stitching`."""
    write_outputs(run_stitching(session, cfg, merge_after), out_dir)
    trim_heap()     # a merged panorama's frames were freed: their pages back to the system
    return report_items(out_dir)
