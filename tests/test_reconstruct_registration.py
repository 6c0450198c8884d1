"""Registration: a switching bias is recovered as one rigid correction, frozen frames are bridged,
healthy frames keep their tracker pose, implausible corrections are rejected."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipelines.poses import PriorPoses
from pipelines.registration import FrameCloud, register
from scanmap import geometry
from scanmap.config import RegistrationConfig


def _scene(rng):
    """A floor, two walls and two boxes: (n, 3) points and normals in the world frame."""
    parts = []

    def plane(n, origin, u, v, lu, lv, normal):
        a, b = rng.uniform(0, lu, n), rng.uniform(0, lv, n)
        p = origin + a[:, None] * u + b[:, None] * v
        parts.append((p, np.tile(normal, (n, 1))))

    X, Y, Z = np.eye(3)
    plane(6000, np.array([-1.5, -1.5, 0]), X, Y, 3, 3, Z)
    plane(3000, np.array([-1.5, 1.5, 0]), X, Z, 3, 1.5, -Y)
    plane(3000, np.array([1.5, -1.5, 0]), Y, Z, 3, 1.5, -X)
    for c, s in (((-0.3, 0.2), 0.5), ((0.6, -0.6), 0.3)):
        x0, y0 = c[0] - s / 2, c[1] - s / 2
        plane(800, np.array([x0, y0, s]), X, Y, s, s, Z)
        plane(600, np.array([x0, y0, 0]), X, Z, s, s, -Y)
        plane(600, np.array([x0, y0, 0]), Y, Z, s, s, -X)
    p = np.concatenate([q for q, _ in parts])
    n = np.concatenate([m for _, m in parts])
    return p, n


def _setup(seed=0, m=14):
    rng = np.random.default_rng(seed)
    p_w, n_w = _scene(rng)
    t = np.arange(m) * 0.2
    T_true = []
    for ti in t:
        ang = 0.4 * ti
        eye = np.array([-2.2 * np.cos(ang), -2.2 * np.sin(ang), 1.4])
        z = -eye / np.linalg.norm(eye)
        x = np.cross(z, [0, 0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        T_true.append(geometry.make_T(np.column_stack([x, y, z]), eye))
    T_true = np.array(T_true)
    clouds = []
    for T in T_true:
        Ti = geometry.invert(T)
        pc = geometry.transform_points(Ti, p_w) + rng.normal(0, 0.003, p_w.shape)
        clouds.append(FrameCloud(pc, n_w @ Ti[:3, :3].T))
    return t, T_true, clouds


def _observe(T_world_camera, p_w, n_w, rng):
    """Each camera's view of the world points p_w (n, 3) and normals n_w (n, 3), with 3 mm noise."""
    clouds = []
    for T in T_world_camera:
        Ti = geometry.invert(T)
        clouds.append(FrameCloud(geometry.transform_points(Ti, p_w) + rng.normal(0, 0.003, p_w.shape),
                                 n_w @ Ti[:3, :3].T))
    return clouds


def _priors(t, T, **flags):
    m = len(t)
    f = {k: np.zeros(m, bool) for k in ("invalid", "frozen", "jump", "after_loss")}
    f.update(flags)
    seg = np.cumsum(np.r_[0, np.diff(f["after_loss"].astype(int)) > 0])
    return PriorPoses(t, T.copy(), f, seg.astype(int))


def test_switching_bias_and_frozen_frames_are_repaired():
    t, T_true, clouds = _setup()
    T_prior = T_true.copy()
    bias = geometry.make_T(Rotation.from_euler("z", 0.3, degrees=True).as_matrix(), [0.012, -0.008, 0.004])
    after = t >= 1.6
    T_prior[after] = bias @ T_prior[after]
    frozen = (t >= 0.6) & (t < 1.0)
    T_prior[frozen] = T_prior[np.flatnonzero(frozen)[0] - 1]
    pri = _priors(t, T_prior, after_loss=after, frozen=frozen)
    res = register(pri, clouds, RegistrationConfig())
    d, a = geometry.pose_error(res.T_world_camera, T_true)
    assert res.used.all()
    assert d[after].max() < 0.002 and np.degrees(a[after]).max() < 0.05, (d[after], np.degrees(a[after]))
    assert d[frozen].max() < 0.005, d[frozen]
    healthy = ~after & ~frozen
    np.testing.assert_allclose(res.T_world_camera[healthy], T_true[healthy])  # tracker kept where healthy
    assert res.segments[0]["status"] == "corrected"
    assert all(res.status[i] == "repaired" for i in np.flatnonzero(frozen))   # held pose replaced by ICP
    assert {d["frame"] for d in res.decisions} >= set(np.flatnonzero(frozen | after).tolist())


def test_boundaries_without_bias_are_merged_before_the_map_frame_is_chosen():
    # one frame before a spurious boundary (a step the stream read as a new segment), a real switching
    # bias later: the first frame's tracking frame stays the map frame, the biased frames are corrected
    t, T_true, clouds = _setup(3)
    T_prior = T_true.copy()
    bias = geometry.make_T(Rotation.from_euler("z", 0.3, degrees=True).as_matrix(), [0.010, 0.008, -0.006])
    late = t >= 1.6
    T_prior[late] = bias @ T_prior[late]
    seg = np.where(late, 2, np.where(t >= 0.2, 1, 0))
    f = {k: np.zeros(len(t), bool) for k in ("invalid", "frozen", "jump")}
    f["after_loss"] = seg > 0
    res = register(PriorPoses(t, T_prior, f, seg), clouds, RegistrationConfig())
    merged = [s for s in res.segments if s.get("merged_into") is not None]
    assert [(s["segment"], s["merged_into"]) for s in merged] == [(1, 0)]
    np.testing.assert_allclose(res.T_world_camera[~late], T_true[~late])
    d, _ = geometry.pose_error(res.T_world_camera, T_true)
    assert res.used.all() and d[late].max() < 0.002, d[late]


def test_small_segment_offsets_are_not_applied():
    t, T_true, clouds = _setup(1, m=10)
    after = t >= 1.0
    pri = _priors(t, T_true, after_loss=after)
    res = register(pri, clouds, RegistrationConfig())
    assert res.segments[0]["status"] == "no bias"
    np.testing.assert_allclose(res.T_world_camera, T_true)


def test_wild_segment_offsets_are_not_fused():
    t, T_true, clouds = _setup(1, m=10)
    after = t >= 1.0
    # a bias far beyond what a Lighthouse does (30 cm) is not "repaired" into the map
    T_prior = T_true.copy()
    T_prior[after] = geometry.make_T(np.eye(3), [0.3, 0, 0]) @ T_prior[after]
    res = register(_priors(t, T_prior, after_loss=after), clouds, RegistrationConfig())
    assert res.used[~after].all()
    # no frame is fused at the 30 cm guess: a frame of that segment is used only if the depth found its pose
    d, _ = geometry.pose_error(res.T_world_camera, T_true)
    assert d[after & res.used].max(initial=0.0) < 0.005, d[after]
    # the misfit alone cannot see it (the floor and one wall still fit): the overlap share does
    assert not any(res.status[i] in ("tracker", "verified", "segment") for i in np.flatnonzero(after))


def _floor_and_wall(seed, m):
    """A floor and one wall along x (sliding along x is free), seen by a camera moving along x."""
    rng = np.random.default_rng(seed)
    X, Y, Z = np.eye(3)
    a, b = rng.uniform(-3, 3, 8000), rng.uniform(-1.5, 1.5, 8000)
    floor = np.c_[a, b, np.zeros_like(a)]
    a, c = rng.uniform(-3, 3, 4000), rng.uniform(0, 1.5, 4000)
    wall = np.c_[a, np.full_like(a, 1.5), c]
    p_w = np.concatenate([floor, wall])
    n_w = np.concatenate([np.tile(Z, (len(floor), 1)), np.tile(-Y, (len(wall), 1))])
    t = np.arange(m) * 0.2
    z = np.array([0.0, 1.0, -0.6]) / np.linalg.norm([0.0, 1.0, -0.6])
    x = np.cross(z, Z) / np.linalg.norm(np.cross(z, Z))
    T_true = np.array([geometry.make_T(np.column_stack([x, np.cross(z, x), z]), [-1.0 + 0.3 * ti, -1.2, 1.4])
                       for ti in t])
    return t, T_true, _observe(T_true, p_w, n_w, rng)


def test_a_direction_the_geometry_leaves_free_is_not_repaired():
    # a floor and one wall: sliding along the wall is free. Held frames whose error lies along it are
    # left out (constraint below the floor), even though the scene's own frames are as weak
    t, T_true, clouds = _floor_and_wall(5, 10)
    frozen = (t >= 1.0) & (t < 1.5)
    T_prior = T_true.copy()
    T_prior[frozen] = T_prior[np.flatnonzero(frozen)[0] - 1]          # the held position lags along x
    res = register(_priors(t, T_prior, frozen=frozen), clouds, RegistrationConfig())
    dec = {d["frame"]: d for d in res.decisions}
    for i in np.flatnonzero(frozen)[1:]:
        assert dec[i]["status"] == "rejected" and "constrain" in dec[i]["reason"], dec[i]


def test_a_switching_bias_along_a_free_direction_is_not_passed_as_no_bias():
    # after a loss every pose is 14 mm off along the wall, which the geometry leaves free: the tracker
    # poses look consistent, but that says nothing there (seed 4279: a clutter scene at pair constraint
    # 0.0003 kept a 14 mm bias as "no bias"). The segment's frames are left out
    t, T_true, clouds = _floor_and_wall(7, 14)
    after = t >= 1.4
    T_prior = T_true.copy()
    T_prior[after] = geometry.make_T(np.eye(3), [0.014, 0.0, 0.0]) @ T_prior[after]
    res = register(_priors(t, T_prior, after_loss=after), clouds, RegistrationConfig())
    assert res.segments[0]["status"] != "no bias", res.segments[0]
    d, _ = geometry.pose_error(res.T_world_camera, T_true)
    assert not res.used[after].any() and d[res.used].max() < 0.002, (res.used, d)
    np.testing.assert_allclose(res.T_world_camera[~after], T_true[~after])


def test_no_healthy_stretch_is_a_clear_error():
    from scanmap.errors import ScanmapError

    t, T_true, clouds = _setup(2, m=6)
    pri = _priors(t, T_true, frozen=np.ones(len(t), bool))
    with pytest.raises(ScanmapError, match="no healthy stretch"):
        register(pri, clouds, RegistrationConfig())


def test_with_a_reference_a_camera_step_segment_is_not_the_map_frame():
    """bench/eval_reference.py --pair 311 9311: 1 healthy frame before an unreturned step of the camera's
    tracker, 6 in the stepped segment, 4 after the next loss. Alone, the largest segment is the map
    frame; with a reference (which cancels changes of tracking frame) the step is the camera tracker's
    fault and the segment after the loss, in the reference's frame, is the map frame."""
    from types import SimpleNamespace

    from pipelines.registration import _reference_segment

    seg = np.array([0, 0, 1, 1, 1, 1, 1, 1, 2, 2, 2, 2])
    t = np.arange(len(seg)) * 0.2
    f = {k: np.zeros(len(seg), bool) for k in ("invalid", "frozen", "jump", "after_loss")}
    f["frozen"][1] = True
    f["after_loss"] = seg > 0
    for referenced, want in ((False, 1), (True, 2)):
        pri = PriorPoses(t, np.tile(np.eye(4), (len(seg), 1, 1)), f, seg, segment_causes={1: "step", 2: "loss"},
                         referenced=referenced)
        st = SimpleNamespace(priors=pri, have=np.ones(len(seg), bool), segment=seg.copy())
        assert _reference_segment(st) == want


def test_a_run_of_repairs_stays_anchored_to_tracker_frames():
    """A frame is checked against the nearest frames at a tracker pose as well as against frames repaired
    by single-frame ICP just before it (a run of repairs registered only to each other drifts)."""
    from pipelines.registration import _State, _WorldFrames

    t, T_true, clouds = _setup(m=14)
    pri = _priors(t, T_true)
    cfg = RegistrationConfig()
    st = _State(pri, clouds, cfg, np.ones(14, bool), _WorldFrames(clouds, T_true.copy(), cfg), np.ones(14, bool),
                ["tracker"] * 4 + ["repaired"] * 9 + ["pending"], [""] * 14, np.full(14, np.nan))
    st.trusted[13] = False
    n = st.neighbours(13)
    assert len(n) == cfg.neighbours
    assert sum(st.status[j] == "tracker" for j in n) == (cfg.neighbours + 1) // 2      # 3, 2, 1 ...
    assert set(n.tolist()) >= {3, 2, 1} and set(n.tolist()) >= {12, 11, 10}
    st.status[:4] = ["verified", "segment", "tracker", "tracker"]
    assert set(st.neighbours(13).tolist()) >= {3, 2, 1}
    st.status = ["tracker"] * 13 + ["pending"]       # all anchors: simply the nearest in time
    assert sorted(st.neighbours(13).tolist()) == list(range(7, 13))


def test_a_frame_without_tracker_pose_far_from_the_map_origin_is_bridged():
    """A frame of a loss whose bridged guess is 2 deg off (the hand tilted): ICP finds it, and the move is
    measured on the frame (2 deg, millimetres), not as a world-frame correction (2 deg times the
    frame's 2.6 m from the map origin: 9 cm, which read as implausible)."""
    t, T_true, clouds = _setup(5)
    T_true = T_true.copy()
    k = 7
    twist = geometry.make_T(Rotation.from_euler("x", 2.0, degrees=True).as_matrix(), np.zeros(3))
    T_true[k] = T_true[k] @ twist                 # a tilt about the camera's own origin
    rng = np.random.default_rng(9)
    p_w, n_w = _scene(np.random.default_rng(5))
    Ti = geometry.invert(T_true[k])
    clouds[k] = FrameCloud(geometry.transform_points(Ti, p_w) + rng.normal(0, 0.003, p_w.shape), n_w @ Ti[:3, :3].T)
    invalid = np.zeros(len(t), bool)
    invalid[k] = True
    T_prior = T_true.copy()
    T_prior[k] = np.eye(4)
    res = register(_priors(t, T_prior, invalid=invalid), clouds, RegistrationConfig())
    d, a = geometry.pose_error(res.T_world_camera[k], T_true[k])
    assert res.status[k] == "bridged", [x for x in res.decisions if x["frame"] == k]
    assert d < 0.003 and np.degrees(a) < 0.1, (d, np.degrees(a))


def test_biases_carried_over_two_losses_are_corrected():
    """Two losses, each re-solve adding 45 mm to the tracking frame's bias: the second segment is 90 mm off
    the map frame, beyond max_correction_m, but only 45 mm off the first segment's corrected frame."""
    t, T_true, clouds = _setup(7, m=16)
    T_prior = T_true.copy()
    step = geometry.make_T(Rotation.from_euler("z", 0.2, degrees=True).as_matrix(), [0.036, -0.027, 0.0])
    seg = np.where(t >= 2.2, 2, np.where(t >= 1.2, 1, 0))
    for s_ in (1, 2):
        T_prior[seg >= s_] = step @ T_prior[seg >= s_]
    f = {k: np.zeros(len(t), bool) for k in ("invalid", "frozen", "jump")}
    f["after_loss"] = seg > 0
    res = register(PriorPoses(t, T_prior, f, seg), clouds, RegistrationConfig())
    d, a = geometry.pose_error(res.T_world_camera, T_true)
    assert [s["status"] for s in res.segments] == ["corrected", "corrected"], res.segments
    assert res.used.all() and d.max() < 0.003 and np.degrees(a).max() < 0.1, (d, np.degrees(a))


def test_a_map_frame_segment_whose_frames_disagree_gives_way_to_the_next(caplog):
    """The first segment's 3 healthy frames are each 15-25 mm off in another direction (a drift the stream
    analysis missed): the next segment is the map frame, with a warning, instead of an error."""
    t, T_true, clouds = _setup(2)
    T_prior = T_true.copy()
    for k, dx in enumerate(([0.015, 0, 0], [0, -0.02, 0.01], [-0.01, 0.02, -0.015])):
        T_prior[k, :3, 3] += dx
    seg = (t >= 0.6).astype(int)
    f = {k: np.zeros(len(t), bool) for k in ("invalid", "frozen", "jump")}
    f["after_loss"] = seg > 0
    res = register(PriorPoses(t, T_prior, f, seg), clouds, RegistrationConfig())
    assert "another segment is the map frame" in caplog.text
    later = seg == 1
    np.testing.assert_allclose(res.T_world_camera[later], T_true[later])
    d, _ = geometry.pose_error(res.T_world_camera, T_true)
    assert all(res.status[k] in ("repaired", "rejected") for k in range(3))
    assert np.all(d[:3][res.used[:3]] < 0.005), d[:3]


def _weak_scene(seed, m=14, face_points=10):
    """A floor, one wall along x and a 5 cm box whose two small faces (face_points points each) are the only
    surfaces facing along x: sliding along x is constrained, weakly."""
    rng = np.random.default_rng(seed)
    X, Y, Z = np.eye(3)
    a, b = rng.uniform(-3, 3, 8000), rng.uniform(-1.5, 1.5, 8000)
    parts = [(np.c_[a, b, np.zeros_like(a)], Z)]
    a, c = rng.uniform(-3, 3, 4000), rng.uniform(0, 1.5, 4000)
    parts.append((np.c_[a, np.full_like(a, 1.5), c], -Y))
    for x0, normal in ((0.0, -X), (0.05, X)):
        y, z = rng.uniform(0.3, 0.6, face_points), rng.uniform(0, 0.05, face_points)
        parts.append((np.c_[np.full_like(y, x0), y, z], normal))
    p_w = np.concatenate([p for p, _ in parts])
    n_w = np.concatenate([np.tile(n, (len(p), 1)) for p, n in parts])
    t = np.arange(m) * 0.2
    T_true = []
    for ti in t:
        z = np.array([0.3, 1.0, -0.7]) / np.linalg.norm([0.3, 1.0, -0.7])
        x = np.cross(z, Z)
        x /= np.linalg.norm(x)
        T_true.append(geometry.make_T(np.column_stack([x, np.cross(z, x), z]), [-0.6 + 0.1 * ti, -1.2, 1.4]))
    T_true = np.array(T_true)
    clouds = _observe(T_true, p_w, n_w, rng)
    return t, T_true, clouds


@pytest.mark.parametrize("bias", [[0.008, 0.002, -0.002], [0.002, 0.008, -0.002]])
def test_a_weakly_constrained_segment_is_corrected_where_a_thin_object_constrains_it(bias):
    # the 5 cm box's two faces are the only surfaces that hold x (constraint 0.0016, below min_constraint
    # but as well as the scene's own frames are held). It used to go wrong two ways: the ICP target
    # averaged the two faces (and the floor) into one and every vote came out 6-9.5 mm off along x; and
    # one vote whose ICP slid 51 mm along the wall (from its bridged init) moved the fused correction 6 mm
    t, T_true, clouds = _weak_scene(4)
    after = t >= 1.4
    T_prior = T_true.copy()
    T_prior[after] = geometry.make_T(np.eye(3), bias) @ T_prior[after]
    res = register(_priors(t, T_prior, after_loss=after), clouds, RegistrationConfig())
    assert res.segments[0]["status"] == "corrected", res.segments[0]
    assert res.segments[0]["constraint"] < RegistrationConfig().min_constraint
    d, a = geometry.pose_error(res.T_world_camera, T_true)
    assert res.used.all() and d.max() < 0.001 and np.degrees(a).max() < 0.05, (d, np.degrees(a))
    np.testing.assert_allclose(res.T_world_camera[~after], T_true[~after])


def test_the_icp_target_keeps_the_two_faces_of_a_thin_object_apart():
    from pipelines.registration import _project_faces

    rng = np.random.default_rng(3)
    X, Z = np.eye(3)[0], np.eye(3)[2]
    floor = np.c_[rng.uniform(-0.3, 0.3, 2000), rng.uniform(-0.3, 0.3, 2000), rng.normal(0, 0.002, 2000)]
    faces = [np.c_[np.full(40, x0) + rng.normal(0, 0.002, 40), rng.uniform(-0.1, 0.1, 40), rng.uniform(0, 0.05, 40)]
             for x0 in (0.0, 0.03)]
    p = np.concatenate([floor] + faces)
    n = np.concatenate([np.tile(Z, (2000, 1)), np.tile(-X, (40, 1)), np.tile(X, (40, 1))])
    q, m = _project_faces(p, n, np.ones(len(p)))
    assert abs(np.median(q[2000:2040, 0]) - 0.0) < 0.002 and abs(np.median(q[2040:, 0]) - 0.03) < 0.002
    assert np.abs(q[:2000, 2]).max() < 0.003 and np.all(m[:2000] @ Z > 0.99)   # the floor denoised, its normals kept


def test_the_frame_cache_is_bounded_and_rebuilds_evicted_frames_equal():
    from pipelines.registration import _WorldFrames

    t, T_true, clouds = _setup(1, m=6)
    frames = _WorldFrames(clouds, T_true.copy(), RegistrationConfig(), keep=2)
    first = [a.copy() for a in frames.get(0)[:2]]
    for i in range(1, 6):
        frames.get(i)
    assert len(frames._cache) == 2
    again = frames.get(0)
    np.testing.assert_array_equal(again[0], first[0])
    np.testing.assert_array_equal(again[1], first[1])
    assert again[2].query(first[0][:5])[0].max() == 0.0


def test_without_segment_0_the_earliest_segment_is_the_map_frame():
    """Each loss or step may add a bias to the tracking frame, so when segment 0 has too few healthy frames the
    earliest segment with 2 is the map frame, not the largest (seed 803: the largest came after two unreturned
    steps, 40 and 4 mm, and the whole map was 49 mm off)."""
    from types import SimpleNamespace

    from pipelines.registration import _reference_segment

    seg = np.array([0, 1, 1, 1, 2, 2, 2, 2, 2, 2, 2])
    f = {k: np.zeros(len(seg), bool) for k in ("invalid", "frozen", "jump", "after_loss")}
    f["after_loss"] = seg > 0
    pri = PriorPoses(np.arange(len(seg)) * 0.2, np.tile(np.eye(4), (len(seg), 1, 1)), f, seg)
    st = SimpleNamespace(priors=pri, have=np.ones(len(seg), bool), segment=seg.copy())
    assert _reference_segment(st) == 1
    assert _reference_segment(st, frozenset({1})) == 2


def test_an_unconfirmed_segment_is_given_up_where_its_nearest_frames_found_no_pose():
    """A 30 cm bias after a loss: no frame of the segment finds a pose consistent with the trusted frames.
    Once give_up_after of them, the nearest the trusted frames, failed against the same neighbours, the
    rest are left out unchecked, with why; the same frames are left out as when every one is checked."""
    t, T_true, clouds = _setup(1, m=10)
    after = t >= 1.2
    T_prior = T_true.copy()
    T_prior[after] = geometry.make_T(np.eye(3), [0.3, 0, 0]) @ T_prior[after]
    pri = _priors(t, T_prior, after_loss=after)
    full = register(pri, clouds, RegistrationConfig(give_up_after=0))
    res = register(pri, clouds, RegistrationConfig(give_up_after=2))
    assert res.status == full.status and (res.used == full.used).all()
    np.testing.assert_allclose(res.T_world_camera, full.T_world_camera)
    skipped = [d for d in res.decisions if "not checked" in d["reason"]]
    assert len(skipped) >= 2 and all(d["frame"] in np.flatnonzero(after) for d in skipped), res.decisions
    assert not any("not checked" in d["reason"] for d in full.decisions)



def test_an_unconfirmed_segment_whose_icp_slides_beyond_the_priors_doubt_is_given_up(monkeypatch):
    """Frames of an unconfirmed segment whose ICP pose lies beyond max_correction from every init count
    toward giving the segment up even where their constraint is low: it is measured at a wrong overlap
    and says nothing of their own view (seed 65398: 15 frames slid 9 cm to metres at 1.3-1.8 mm misfit, the
    16th slid 57 mm and was repaired 47 mm off, 11 more against it). The slide is injected into the
    real check (20 cm along the wall, which a floor and a wall leave free); a real one needs a scene
    that repeats itself, as 65398's clutter does."""
    import pipelines.registration as registration
    real = registration._check_frame

    def sliding(st, i, T_prior, inits, neigh=None):
        r = real(st, i, T_prior, inits, neigh)
        if r["T"] is not None and st.priors.flags["after_loss"][i]:
            r["T"] = geometry.make_T(np.eye(3), [0.2, 0.0, 0.0]) @ r["T"]
        return r
    monkeypatch.setattr(registration, "_check_frame", sliding)
    t, T_true, clouds = _floor_and_wall(3, 14)
    after = t >= 1.2
    T_prior = T_true.copy()
    T_prior[after] = geometry.make_T(np.eye(3), [0.0, -0.01, 0.01]) @ T_prior[after]
    pri = _priors(t, T_prior, after_loss=after)
    full = register(pri, clouds, RegistrationConfig(give_up_after=0))
    res = register(pri, clouds, RegistrationConfig(give_up_after=2))
    assert res.status == full.status and (res.used == full.used).all()
    assert not res.used[after].any(), res.decisions
    skipped = [d["frame"] for d in res.decisions if "not checked" in d["reason"]]
    assert len(skipped) == after.sum() - 2 and set(skipped) <= set(np.flatnonzero(after)), res.decisions


def test_a_jump_frames_repair_keeps_its_prior_along_a_direction_the_depth_leaves_free():
    """A frame flagged only as a jump (offset removed by the stream: a tracker pose within a few mm)
    takes ICP's correction where the depth determines it and keeps its prior along a direction it
    leaves free (seed 65398: jump frames 4-6 mm off repaired up to 22.6 mm off by slides along the one
    weak direction of their neighbours). A held frame's prior is no such pose and takes ICP's whole."""
    from types import SimpleNamespace
    from scipy.spatial import cKDTree
    import pipelines.registration as registration
    t, T_true, clouds = _floor_and_wall(4, 3)
    p_w = geometry.transform_points(T_true[1], clouds[1].points)
    n_w = clouds[1].normals @ T_true[1][:3, :3].T
    prior = geometry.make_T(Rotation.from_euler("x", 0.3, degrees=True).as_matrix(), [0.0, 0.004, -0.003]) @ T_true[1]
    T_icp = geometry.make_T(np.eye(3), [0.02, 0.0, 0.0]) @ T_true[1]          # right but for a 20 mm slide along x
    pivot = T_icp[:3, 3]
    H, count, rms = registration._information(clouds[1].points, T_icp, p_w, n_w, cKDTree(p_w), pivot, 0.05)
    rss = (0.003 ** 2 + rms ** 2) * count
    r = dict(T=T_icp, H=H, count=count, rss=rss, pivot=pivot,
             length=float(np.median(np.linalg.norm(clouds[1].points, axis=1))))
    for flag, x_want in (("jump", 0.0), ("frozen", 0.02)):
        pri = _priors(t, T_true, **{flag: np.array([False, True, False])})
        st = SimpleNamespace(priors=pri, cfg=RegistrationConfig())
        T = registration._keep_prior_where_weak(st, 1, r, prior)
        d_true = T[:3, 3] - T_true[1][:3, 3]
        # x of the prior (jump) or of ICP (held); y, z and the turn from ICP, which the floor and wall fix
        assert np.allclose(d_true, [x_want, 0, 0], atol=1e-4), (flag, d_true)
        assert np.degrees(geometry.pose_error(T[None], T_true[1][None])[1][0]) < 0.01, flag


@pytest.mark.parametrize("kind", ["offset", "frame"])
def test_a_step_segments_correction_follows_the_depth_on_its_far_frames(kind):
    """An unreturned step, here after a loss's rigid world bias, is either an offset of the tracker's own
    pose (its position by a fixed vector, its orientation turned about itself: the simulator's,
    devices/simulator/tracker.py) or a change of tracking frame (one rigid world transform, a turn about
    the cell's centre). The votes near the step's start fix the correction there; read the other way
    its 0.6 deg turn would move the frames 1-2 m on by 10-20 mm, so the frames far from the votes,
    compared with the trusted frames that see the same, choose the reading."""
    t, T_true, clouds = _setup(4, m=24)
    T_prior = T_true.copy()
    seg = np.where(t >= 1.4, 2, np.where(t >= 0.8, 1, 0))
    loss = geometry.make_T(Rotation.from_euler("z", 0.25, degrees=True).as_matrix(), [0.012, -0.006, 0.004])
    T_prior[seg >= 1] = loss @ T_prior[seg >= 1]
    R_step = Rotation.from_euler("xz", [0.3, -0.6], degrees=True).as_matrix()
    if kind == "offset":
        T_prior[seg == 2, :3, :3] = R_step @ T_prior[seg == 2, :3, :3]
        T_prior[seg == 2, :3, 3] += [-0.014, 0.010, 0.006]
    else:
        T_prior[seg == 2] = geometry.make_T(R_step, [-0.014, 0.010, 0.006]) @ T_prior[seg == 2]
    f = {k: np.zeros(len(t), bool) for k in ("invalid", "frozen", "jump")}
    f["after_loss"] = seg > 0
    res = register(PriorPoses(t, T_prior, f, seg, segment_causes={1: "loss", 2: "step"}), clouds, RegistrationConfig())
    d, a = geometry.pose_error(res.T_world_camera, T_true)
    assert [s["status"] for s in res.segments] == ["corrected", "corrected"], res.segments
    assert res.segments[1]["step_model"] == ("offset" if kind == "offset" else "rigid"), res.segments[1]
    assert res.used.all() and d.max() < 0.003 and np.degrees(a).max() < 0.1, (d, np.degrees(a))


@pytest.mark.parametrize("bias, corrected", [([0.0, 0.008, -0.003], True), ([0.008, 0.002, -0.002], False)])
def test_a_segment_held_weakly_in_one_direction_is_corrected_in_the_others_only_if_its_bias_is_not_there(bias, corrected):
    # the thin box holds x weakly; with the scene's own frames not counting as a measure (constraint_ratio 2)
    # no vote is constrained in every direction. A bias in y and z is corrected there, x kept from the tracker
    # (segment_partial); a bias along x, where the tracker's pose is the faulted one, leaves the segment out
    t, T_true, clouds = _weak_scene(4)
    after = t >= 1.4
    T_prior = T_true.copy()
    T_prior[after] = geometry.make_T(np.eye(3), bias) @ T_prior[after]
    res = register(_priors(t, T_prior, after_loss=after), clouds, RegistrationConfig(constraint_ratio=2.0))
    seg = res.segments[0]
    d, _ = geometry.pose_error(res.T_world_camera, T_true)
    if corrected:
        assert seg["status"] == "corrected" and seg["partial_directions"] < 6, seg
        assert res.used.all() and d.max() < 0.001, d
    else:
        assert seg["status"] == "unconfirmed" and "weakly constrained" in seg["partial_refused"], seg
        assert d[res.used].max() < 0.002, d
    np.testing.assert_allclose(res.T_world_camera[~after], T_true[~after])


def _textured_keypoints(t, T_true, seed):
    """frame -> texture.Keypoints of 400 textured points on the floor and the wall of _floor_and_wall, seen
    by every camera (unique descriptors, 2 mm noise), and the frames asked for."""
    from pipelines.stitching.features import Features
    from pipelines.texture import Keypoints

    rng = np.random.default_rng(seed)
    a, b = rng.uniform(-1, 1.5, 400), rng.uniform(0, 1.5, 400)
    on_wall = rng.random(400) < 0.5
    pts = np.where(on_wall[:, None], np.c_[a, np.full_like(a, 1.5), b], np.c_[a, b - 0.5, np.zeros_like(a)])
    desc = rng.integers(0, 256, size=(400, 128)).astype(np.uint8)
    asked = []

    def keypoints(i):
        asked.append(i)
        p = geometry.transform_points(geometry.invert(T_true[i]), pts) + rng.normal(0, 0.002, pts.shape)
        return Keypoints(Features(np.zeros((len(p), 2), np.float32), desc, np.ones(len(p), np.float32)), p, 500.0)
    return keypoints, asked


def test_texture_fixes_a_switching_bias_along_the_direction_the_depth_leaves_free():
    # as above (14 mm along the wall, free for the depth), with texture on the floor and the wall: the
    # keypoints' vote fixes every direction and corrects the segment, within a few of its own sigma
    t, T_true, clouds = _floor_and_wall(7, 14)
    after = t >= 1.4
    T_prior = T_true.copy()
    T_prior[after] = geometry.make_T(np.eye(3), [0.014, 0.0, 0.0]) @ T_prior[after]
    keypoints, asked = _textured_keypoints(t, T_true, 3)
    res = register(_priors(t, T_prior, after_loss=after), clouds, RegistrationConfig(texture=True), keypoints=keypoints)
    seg = res.segments[0]
    assert seg["status"] == "corrected" and seg["by"] == "texture", seg
    d, _ = geometry.pose_error(res.T_world_camera, T_true)
    assert res.used.all() and d.max() < max(4 * seg["texture"]["sigma_mm"] / 1000, 0.001), d
    np.testing.assert_allclose(res.T_world_camera[~after], T_true[~after])
    assert len(set(asked)) < len(t)


def test_texture_is_not_asked_where_the_depth_decides():
    t, T_true, clouds = _setup()
    after = t >= 1.4
    T_prior = T_true.copy()
    T_prior[after] = geometry.make_T(Rotation.from_euler("z", 0.4, degrees=True).as_matrix(), [0.012, -0.008, 0.004]) \
        @ T_prior[after]
    keypoints, asked = _textured_keypoints(t, T_true, 3)
    res = register(_priors(t, T_prior, after_loss=after), clouds, RegistrationConfig(texture=True), keypoints=keypoints)
    assert res.segments[0]["status"] == "corrected" and "by" not in res.segments[0], res.segments[0]
    assert asked == []


def test_a_segments_votes_are_checked_against_the_map_frames_own_tracker_poses_first(monkeypatch):
    """A correction measured against frames another correction placed inherits its error (seed 47141):
    the boundary frames vote against the map segment's frames at their tracker poses (nearest in view),
    and against the trusted frames nearest in time only where those decide nothing."""
    from types import SimpleNamespace

    import pipelines.registration as R

    calls = []

    def votes(st, near, pivot, C_prev=None, pool=None):
        calls.append(None if pool is None else sorted(pool.tolist()))
        return answers.pop(0)
    monkeypatch.setattr(R, "_segment_votes", votes)
    st = SimpleNamespace(cfg=RegistrationConfig(), segment=np.array([0] * 8 + [1] * 4 + [2] * 4),
                         trusted=np.array([True] * 7 + [False] + [True] * 4 + [False] * 4),
                         status=["tracker"] * 5 + ["verified", "repaired", "pending"] + ["segment"] * 4 + ["pending"] * 4)
    near = np.arange(12, 16)
    answers = [{"bias": [12, 13], "none": 0}]
    assert R._boundary_votes(st, 0, near, np.zeros(3), None)["bias"] == [12, 13]
    assert calls == [[0, 1, 2, 3, 4, 5]]          # not the repaired frame, not segment 1's corrected ones
    calls.clear()
    answers = [{"bias": [12], "none": 1}, {"bias": [12, 13, 14], "none": 0}]
    assert R._boundary_votes(st, 0, near, np.zeros(3), None)["bias"] == [12, 13, 14]
    assert calls == [[0, 1, 2, 3, 4, 5], None]    # undecided: the trusted frames nearest in time vote
    calls.clear()
    st.status[5] = "repaired"                     # fewer own frames than neighbours: straight to time
    answers = [{"bias": [], "none": 3}]
    assert R._boundary_votes(st, 0, near, np.zeros(3), None)["none"] == 3 and calls == [None]
