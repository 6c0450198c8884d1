"""Far and thin surfaces: the flying-pixel test on sparse far returns, per-pixel plane smoothing,
orientation-split surface projection, free-space carving, height splits and edge margins."""
import numpy as np

from pipelines.clouds import consistent_plane_depth, flying_pixel_mask, frame_to_cloud
from pipelines.fusion import VoxelFusion, free_space_votes, project_to_surface_grid
from pipelines.obstacles import MapInput, find_obstacles
from pipelines.obstacles.pieces import split_heights, yaw_box
from scanmap.camera import CameraModel, ray_directions
from scanmap.config import CloudConfig, ObstaclesConfig
from scanmap.geometry import make_T


def _camera(w=64, h=48, depth="z"):
    return CameraModel(width=w, height=h, fx=60.0, fy=60.0, cx=(w - 1) / 2, cy=(h - 1) / 2, depth=depth)


def test_sparse_far_pixels_pass_when_their_few_valid_neighbours_agree():
    rng = np.random.default_rng(0)
    depth = np.full((48, 64), 5.0, np.float32)
    valid = rng.uniform(size=depth.shape) < 0.35          # a weak far floor: most neighbours invalid
    strict = flying_pixel_mask(depth, valid, 0.015, 0.01, 4)
    share = flying_pixel_mask(depth, valid, 0.015, 0.01, 4, min_share=0.5)
    assert share[valid].mean() > 0.7 and strict[valid].mean() < 0.4
    # a mixed pixel between two surfaces still fails: it agrees with none of its valid neighbours
    d2 = np.full((48, 64), 2.0, np.float32)
    d2[:, 32:] = 1.0
    d2[:, 31] = 1.5
    m = flying_pixel_mask(d2, d2 > 0, 0.015, 0.01, 4, min_share=0.5)
    assert not m[:, 31].any() and m[5:-5, 10].all()


def test_plane_smoothing_denoises_along_the_rays_and_keeps_silhouettes_on_their_rays():
    cam = _camera(depth="radial")
    rays = ray_directions(cam)
    rng = np.random.default_rng(1)
    true = np.full((48, 64), 4.0, np.float32)
    true[:, :20] = 6.0                                      # background left of a silhouette at column 20
    noisy = true + rng.normal(0, 0.03, true.shape).astype(np.float32)
    P = rays * noisy[..., None]
    S = consistent_plane_depth(P, noisy, np.ones_like(noisy, bool), 2, 0.015, 0.01)
    err_raw = np.abs(np.linalg.norm(P, axis=-1) - true)[:, 22:]
    err = np.abs(np.linalg.norm(S, axis=-1) - true)
    assert np.median(err[:, 22:]) < 0.4 * np.median(err_raw)
    # the silhouette column: no background mixed in, and every point stays on its own ray
    assert np.median(err[:, 20]) < 0.5 * np.median(np.abs(noisy[:, 20] - true[:, 20]))
    cos = np.einsum("hwc,hwc->hw", S / np.linalg.norm(S, axis=-1, keepdims=True), rays)
    assert np.all(cos > 1 - 1e-6)


def test_plane_smoothing_at_some_pixels_equals_the_whole_grid_there():
    """at= moves exactly those pixels, to where the whole grid's smoothing puts them (the same windows,
    sums and arithmetic), and leaves every other pixel's point as it was; masked-out holes and the
    image border are neighbours that never agree."""
    cam = _camera(depth="radial")
    rng = np.random.default_rng(4)
    depth = (4.0 + rng.normal(0, 0.03, (48, 64))).astype(np.float32)
    depth[:, :20] += 2.0
    mask = rng.uniform(size=depth.shape) > 0.2
    P = ray_directions(cam).astype(np.float32) * depth[..., None]
    whole = consistent_plane_depth(P, depth, mask, 2, 0.015, 0.01)
    at = mask & (rng.uniform(size=depth.shape) > 0.5)
    at[0, :], at[:, -1] = mask[0, :], mask[:, -1]        # border pixels: windows partly outside
    part = consistent_plane_depth(P, depth, mask, 2, 0.015, 0.01, at=at)
    assert part.dtype == np.float32 and np.array_equal(part[at], whole[at]) and np.array_equal(part[~at], P[~at])
    assert np.abs(whole[mask] - P[mask]).max() > 1e-3                  # it did move points
    assert np.array_equal(whole[~mask], P[~mask])


def test_far_points_are_smoothed_near_points_are_not():
    cam = _camera(depth="radial")
    rng = np.random.default_rng(2)
    depth = (np.full((48, 64), 1.5, np.float32) + rng.normal(0, 0.01, (48, 64))).astype(np.float32)
    depth[:, 32:] += 2.0                                    # right half at 3.5 m: smoothed
    cfg = CloudConfig(smooth_radius=2, smooth_min_range=2.5)
    c = frame_to_cloud(depth, cam, cfg)
    c0 = frame_to_cloud(depth, cam, CloudConfig(smooth_radius=0))
    r, r0 = np.linalg.norm(c.points, axis=1), np.linalg.norm(c0.points, axis=1)
    near = r0 < 2.5
    assert np.allclose(r[near], r0[near])
    assert np.std(r[~near]) < 0.5 * np.std(r0[~near])


def _leg_map(split: bool):
    """A 5 cm square leg: front face densely sampled, one side face sparsely (seen obliquely)."""
    rng = np.random.default_rng(3)
    z = rng.uniform(0, 0.7, 3000)
    front = np.c_[rng.uniform(-0.025, 0.025, 3000), np.full(3000, -0.025), z]
    zs = rng.uniform(0, 0.7, 600)
    side = np.c_[np.full(600, 0.025), rng.uniform(-0.025, 0.025, 600), zs]
    f = VoxelFusion(0.01)
    for _ in range(2):
        f.integrate(np.r_[front, side], np.r_[np.tile([0, -1.0, 0], (3000, 1)), np.tile([1.0, 0, 0], (600, 1))])
    m = f.result()
    out = project_to_surface_grid(m, 0.04, drop_beyond=0.02, split_orientations=split)
    return m, out


def test_orientation_split_keeps_the_side_faces_of_a_thin_leg():
    m, out = _leg_map(split=True)
    side = out.normals[:, 0] > 0.9
    assert side.sum() > 0.9 * (m.normals[:, 0] > 0.9).sum()
    assert np.median(np.abs(out.points[side, 0] - 0.025)) < 0.003
    _, mixed = _leg_map(split=False)
    # without the split the side face is pulled onto the front face's plane or dropped
    on_side = np.abs(mixed.points[:, 0] - 0.025) < 0.005
    assert on_side.sum() < 0.5 * side.sum()


def test_free_space_votes_remove_what_other_frames_looked_through():
    cam = _camera(depth="radial")
    rays = ray_directions(cam)
    wall = np.full((48, 64), 3.0, np.float32)              # a wall 3 m in front of every frame
    frames = [(wall, np.ones_like(wall, bool), make_T(np.eye(3), np.array([dx, 0.0, 0.0]))) for dx in (0.0, 0.3, 0.6)]
    wall_pt = rays[24, 32] * 3.0
    ghost = rays[24, 40] * 2.0                               # floating 1 m in front of the wall
    votes = free_space_votes(np.array([wall_pt, ghost]), frames, cam)
    assert votes[0] == 0 and votes[1] >= 2


def test_height_split_separates_two_legs_joined_by_a_strip_under_a_top():
    rng = np.random.default_rng(4)
    leg = lambda x: np.c_[x + rng.uniform(-0.025, 0.025, 800), rng.uniform(-0.025, 0.025, 800), rng.uniform(0, 0.68, 800)]
    strip = np.c_[rng.uniform(-0.4, 0.4, 300), rng.uniform(-0.02, 0.02, 300), rng.uniform(0.68, 0.72, 300)]
    p = np.r_[leg(-0.4), leg(0.4), strip]
    parts = split_heights(p, 0.02, 0.6, 5)
    assert len(parts) >= 3
    assert sum(len(i) for i, _, _ in parts) == len(p)
    vol = sum(np.prod(np.ptp(p[i], axis=0) + 0.02) for i, _, _ in parts)
    assert vol < 0.3 * np.prod(np.ptp(p, axis=0) + 0.02)
    # a plain box is left whole
    box = rng.uniform([0, 0, 0], [0.5, 0.4, 0.6], (2000, 3))
    assert len(split_heights(box, 0.02, 0.6, 5)) == 1


def test_strong_face_normals_set_the_yaw_against_a_few_strays():
    rng = np.random.default_rng(5)
    # two faces of a 0.6 x 0.3 box seen from one corner, plus a fringe of strays off one face
    a = np.c_[rng.uniform(0, 0.6, 2000), np.zeros(2000), rng.uniform(0, 0.5, 2000)]
    b = np.c_[np.zeros(1000), rng.uniform(0, 0.3, 1000), rng.uniform(0, 0.5, 1000)]
    s = np.c_[rng.uniform(0.55, 0.75, 60), rng.uniform(0.2, 0.35, 60), rng.uniform(0, 0.5, 60)]
    n = np.r_[np.tile([0, -1.0, 0], (2000, 1)), np.tile([-1.0, 0, 0], (1000, 1)), np.tile([0, 1.0, 0], (60, 1))]
    _, yaw, _ = yaw_box(np.r_[a, b, s], n)
    assert min(abs(np.degrees(yaw)) % 90, 90 - abs(np.degrees(yaw)) % 90) < 1.0


def test_box_margins_grow_with_the_range_the_box_was_seen_from():
    rng = np.random.default_rng(6)
    floor = np.c_[rng.uniform(-3, 3, 40000), rng.uniform(-3, 3, 40000), np.zeros(40000)]
    near = rng.uniform([0.5, -0.2, 0.0], [0.9, 0.2, 0.4], (3000, 3))
    far = rng.uniform([-2.9, -0.2, 0.0], [-2.5, 0.2, 0.4], (3000, 3))
    pts = np.r_[floor, near, far]
    cams = np.array([[1.5, 0.0, 1.5]])
    res = find_obstacles(MapInput(pts, 0.01, camera_positions=cams, pixel_angle=0.002),
                         ObstaclesConfig(walls=False))
    by_x = sorted(res.scene.boxes, key=lambda b: b.T_world_box[0, 3])
    size_far, size_near = np.sort(by_x[0].size[:2]), np.sort(by_x[-1].size[:2])
    assert np.all(size_far > size_near + 2 * 0.002 * 2.5)
    plain = find_obstacles(MapInput(pts, 0.01), ObstaclesConfig(walls=False))
    assert np.all(np.sort(sorted(plain.scene.boxes, key=lambda b: b.T_world_box[0, 3])[0].size[:2]) < size_far)


def test_stacked_boxes_of_one_object_merge_but_a_top_and_its_leg_do_not():
    from pipelines.obstacles.boxes import Box
    from pipelines.obstacles.cover import merge_stacked

    def box(c, s):
        return Box(make_T(np.eye(3), np.array(c, float)), np.array(s, float), "yaw", np.arange(3))

    lower = box([0, 0, 0.2], [0.60, 0.80, 0.4])       # a face's base receded by multipath: narrower
    upper = box([0, 0, 0.7], [0.62, 0.86, 0.6])
    top = box([2, 0, 0.74], [1.2, 0.8, 0.04])
    leg = box([2.5, 0.3, 0.36], [0.05, 0.05, 0.72])
    out = merge_stacked([lower, upper, top, leg], ObstaclesConfig())
    assert len(out) == 3
    m = next(b for b in out if abs(b.T[0, 3]) < 1)
    assert np.allclose(m.size, [0.62, 0.86, 1.0], atol=1e-6) and np.isclose(m.T[2, 3], 0.5)
    assert len(m.members) == 6


def test_the_stray_trim_keeps_a_round_top_whole():
    from pipelines.obstacles.pieces import box_from

    rng = np.random.default_rng(7)
    r = 0.25
    a = rng.uniform(0, 2 * np.pi, 6000)
    a[:4000] = rng.uniform(-np.pi / 3, np.pi / 3, 4000)    # the side seen from one direction only
    side = np.c_[r * np.cos(a[:4000]), r * np.sin(a[:4000]), rng.uniform(0.03, 0.7, 4000)]
    rr = r * np.sqrt(rng.uniform(0, 1, 2000))
    top = np.c_[rr * np.cos(a[4000:]), rr * np.sin(a[4000:]), np.full(2000, 0.7)]
    n = np.r_[np.c_[np.cos(a[:4000]), np.sin(a[:4000]), np.zeros(4000)], np.tile([0, 0, 1.0], (2000, 1))]
    b = box_from(np.r_[side, top], ObstaclesConfig(allow_oriented=False), n)
    T, size = b.T, b.size
    q = (top - T[:3, 3]) @ T[:3, :3]
    assert np.all(np.abs(q[:, :2]) <= size[:2] / 2 + 1e-9)
