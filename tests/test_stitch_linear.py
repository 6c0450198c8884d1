"""The stitching stage's linear-time helpers give what the quadratic originals gave."""
import numpy as np

from pipelines.stitching.panorama import tree_reference


def _reference_by_search(comp, tree, edges):
    """The original: a breadth-first search from every node, least (eccentricity, -strength, name)."""
    adj = {n: [] for n in comp}
    for a, b in tree:
        adj[a].append(b)
        adj[b].append(a)
    strength = {n: 0.0 for n in comp}
    for (a, b), w in edges.items():
        strength[a] += w
        strength[b] += w

    def ecc(s):
        depth, frontier = {s: 0}, [s]
        while frontier:
            frontier = [y for x in frontier for y in adj[x] if y not in depth and not depth.update({y: depth[x] + 1})]
        return max(depth.values())

    return min(comp, key=lambda n: (ecc(n), -strength[n], str(n)))


def test_tree_reference_is_the_least_eccentric_strongest_node():
    rng = np.random.default_rng(3)
    for n in [1, 2, 3, 4, 5, 8, 13, 40, 41]:
        for _ in range(30):
            comp = [int(x) for x in rng.permutation(n) + 100]
            tree = [(comp[k], comp[int(rng.integers(k))]) for k in range(1, n)]       # random tree
            tree = [(min(e), max(e)) for e in tree]
            extra = [(min(comp[a], comp[b]), max(comp[a], comp[b])) for a, b in rng.integers(n, size=(n, 2)) if a != b]
            # integer weights: ties of strength happen and must go to the smaller name, as before
            edges = {e: float(rng.integers(1, 4)) for e in tree + extra}
            assert tree_reference(comp, tree, edges) == _reference_by_search(comp, tree, edges)


def test_tree_reference_of_a_path_and_a_star():
    path = [(k, k + 1) for k in range(6)]                       # 0-1-...-6: centre 3
    assert tree_reference(list(range(7)), path, {e: 1.0 for e in path}) == 3
    even = [(k, k + 1) for k in range(5)]                       # 0-...-5: centres 2 and 3, 3 stronger
    assert tree_reference(list(range(6)), even, {**{e: 1.0 for e in even}, (3, 5): 5.0}) == 3
    star = [(0, k) for k in range(1, 6)]
    assert tree_reference(list(range(6)), star, {e: 1.0 for e in star}) == 0


def _residuals_pair_by_pair(H_ref, H_pairs, w, h, n=7):
    """The original loop over pairs."""
    g = np.stack(np.meshgrid(np.linspace(0, w, n), np.linspace(0, h, n)), -1).reshape(-1, 2)
    gh = np.hstack([g, np.ones((len(g), 1))])

    def mapped(H, p):
        q = p @ H.T
        return q[:, :2] / q[:, 2:3], q[:, 2]

    out = {}
    for (a, b), H in H_pairs.items():
        if a not in H_ref or b not in H_ref:
            continue
        pb, wb = mapped(H, gh)
        inside = (wb > 0) & (pb[:, 0] >= 0) & (pb[:, 0] <= w) & (pb[:, 1] >= 0) & (pb[:, 1] <= h)
        if inside.sum() < 3:
            continue
        via_a, _ = mapped(H_ref[a], gh[inside])
        via_b, _ = mapped(H_ref[b], np.hstack([pb[inside], np.ones((int(inside.sum()), 1))]))
        out[(a, b)] = float(np.median(np.linalg.norm(via_a - via_b, axis=1)))
    return out


def _random_homography(rng, w, h, shift):
    H = np.eye(3) + rng.normal(0, [[0.05, 0.05, 0], [0.05, 0.05, 0], [2e-4, 2e-4, 0]])
    H[:2, 2] = rng.uniform(-shift, shift, 2) * [w, h]
    return H / H[2, 2]


def test_alignment_residuals_equal_the_pair_by_pair_medians():
    from pipelines.stitching.panorama import alignment_residuals
    rng = np.random.default_rng(5)
    w, h = 352, 264
    for _ in range(5):
        H_ref = {k: _random_homography(rng, w, h, 0.6) for k in range(12)}
        # pairs from barely to fully overlapping: inside counts of 0 to 49, odd and even
        H_pairs = {(a, b): _random_homography(rng, w, h, rng.uniform(0.05, 1.1))
                   for a in range(13) for b in range(a + 1, 13) if rng.random() < 0.6}
        got = alignment_residuals(H_ref, H_pairs, w, h)
        want = _residuals_pair_by_pair(H_ref, H_pairs, w, h)
        assert got.keys() == want.keys() and len(want) > 20
        # bit-identical here (779 of 779 pairs over 20 draws); a BLAS of another CPU may round its 3-term
        # dot products otherwise
        assert max(abs(got[e] - want[e]) for e in want) <= 1e-9 * max(1.0, max(want.values()))


def _refine_joint_column_by_column(xy_i, xy_j, X_i, ok_i, X_j, ok_j, K, R0, t0, gate_px=2.5):
    """The original Gauss-Newton loop: seven residual evaluations per step, one per Jacobian column."""
    import cv2
    from pipelines.stitching.decompose import reprojection_errors
    a = ok_i & (reprojection_errors(X_i, xy_j, K, R0, t0) <= gate_px)
    b = ok_j & (reprojection_errors((X_j - t0) @ R0, xy_i, K, R0.T, np.zeros(3)) <= gate_px)
    c = a & ok_j
    Xa, ua, Xb, ub, Xc, rc = X_i[a], xy_j[a], X_j[b], xy_i[b], X_i[c], np.linalg.norm(X_j[c], axis=1)
    sr = 0.003 + 0.006 * rc

    def proj(P):
        z = np.maximum(P[:, 2], 1e-6)
        return np.stack([K[0, 0] * P[:, 0] / z + K[0, 2], K[1, 1] * P[:, 1] / z + K[1, 2]], 1)

    def res(R, t):
        return np.concatenate([(proj(Xa @ R.T + t) - ua).ravel() / 0.5, (proj((Xb - t) @ R) - ub).ravel() / 0.5,
                               (np.linalg.norm(Xc @ R.T + t, axis=1) - rc) / sr])

    R, t = R0.copy(), t0.copy()
    for _ in range(6):
        r = res(R, t)
        J = np.empty((len(r), 6))
        for k in range(6):
            d = np.zeros(6)
            d[k] = 1e-6
            J[:, k] = (res(cv2.Rodrigues(d[:3])[0] @ R, t + d[3:]) - r) / 1e-6
        w = np.where(np.abs(r) <= 2.0, 1.0, 2.0 / np.maximum(np.abs(r), 1e-12))
        A = J.T @ (J * w[:, None])
        step = -np.linalg.solve(A, J.T @ (w * r))
        R, t = cv2.Rodrigues(step[:3])[0] @ R, t + step[3:]
        if np.linalg.norm(step) < 1e-7:
            break
    return R, t


def test_joint_refinement_equals_the_column_by_column_jacobian():
    from scipy.spatial.transform import Rotation

    from pipelines.stitching.decompose import refine_joint
    K = np.array([[300.0, 0, 176], [0, 300, 132], [0, 0, 1]])
    rng = np.random.default_rng(0)
    for n in [40, 90, 400]:
        X_i = np.c_[rng.uniform(-1, 1, (n, 2)), rng.uniform(1, 4, n)]
        R = Rotation.from_rotvec(rng.normal(0, 0.1, 3)).as_matrix()
        t = rng.normal(0, 0.1, 3)
        X_j = X_i @ R.T + t + rng.normal(0, 0.003, (n, 3))
        xy_i = X_i[:, :2] / X_i[:, 2:] * 300 + [176, 132] + rng.normal(0, 0.5, (n, 2))
        xy_j = X_j[:, :2] / X_j[:, 2:] * 300 + [176, 132] + rng.normal(0, 0.5, (n, 2))
        xy_j[:n // 10] += rng.normal(0, 5, (n // 10, 2))        # outliers: Huber weights below 1
        ok_i, ok_j = rng.random(n) < 0.9, rng.random(n) < 0.9
        R0 = Rotation.from_rotvec(rng.normal(0, 0.002, 3)).as_matrix() @ R
        t0 = t + rng.normal(0, 0.002, 3)
        R_got, t_got, _, _ = refine_joint(xy_i, xy_j, X_i, ok_i, X_j, ok_j, K, R0, t0)
        R_want, t_want = _refine_joint_column_by_column(xy_i, xy_j, X_i, ok_i, X_j, ok_j, K, R0, t0)
        # bit-identical here (200 of 200 random problems); another CPU's BLAS may round otherwise
        assert np.abs(R_got - R_want).max() <= 1e-12 and np.abs(t_got - t_want).max() <= 1e-12
        assert np.abs(R_got - R).max() < 0.01


def test_merging_from_prepared_again_frames_equals_merging_from_the_groups_views(tmp_path, monkeypatch):
    """The merge pass keeps the groups' features, not their images (3.3 MB a frame at 640 x 480): it
    prepares the frames it uses again from the session. Same panoramas and pairs as when it reused
    the groups' own views (what it did before)."""
    from pipelines.stitching import run
    from pipelines.stitching.synthetic import sweep_poses, write_synthetic_session
    from scanmap.config import StitchConfig
    from scanmap.session import open_session

    write_synthetic_session(tmp_path / "s", sweep_poses(9, pan_m=0.5), width=160, height=120, f=140.0)
    cfg = StitchConfig(binning="coordinate", bin_tolerance=10.0, max_group_size=3, pair_neighbours=0)
    fresh = run.run_stitching(open_session(tmp_path / "s"), cfg)
    kept, original = {}, run._prepare

    def reuse(session, positions, und, cfg, images_only=False, features=None):
        views = original(session, positions, und, cfg)          # the full views, as the groups made them
        views = {k: kept.setdefault(k, v) for k, v in views.items()}
        for k, v in views.items():
            if features is not None:                            # the merge pass hands the groups' features
                v.features = features.get(k)
        return views

    monkeypatch.setattr(run, "_prepare", reuse)
    reused = run.run_stitching(open_session(tmp_path / "s"), cfg)
    assert [len(g.frames) for g in fresh.groups] == [3, 3, 3]
    assert fresh.merged and len(fresh.merged) == len(reused.merged)
    for (ga, a), (gb, b) in zip(fresh.merged, reused.merged):
        assert ga == gb and a.members == b.members and np.array_equal(a.image, b.image) and len(a.members) >= 6
    cross = [(p.i, p.j, p.hom.H.tobytes()) for p in fresh.pairs if p.cross_group]
    assert cross and cross == [(p.i, p.j, p.hom.H.tobytes()) for p in reused.pairs if p.cross_group]


def test_near_cameras_equal_the_baseline_test_of_every_pair():
    from pipelines.stitching.run import _near_cameras
    rng = np.random.default_rng(2)
    n = 120
    T = {k: np.eye(4) for k in range(n)}
    for k in range(n):
        T[k][:3, 3] = rng.uniform(0, 3, 3)
    depth = rng.uniform(0.5, 3.0, n)
    depth[::17] = np.nan                       # frames without a scene depth are never near
    posed = {(g, 0): list(range(g * 10, g * 10 + 10)) for g in range(12)}
    near = _near_cameras(posed, T, depth, {k: k for k in range(n)}, 0.3)
    for pa in posed:
        for pb in (p for p in posed if p != pa):         # parts are disjoint; a camera is not its own partner
            want = [any(np.linalg.norm(T[j][:3, 3] - T[i][:3, 3]) <= 0.3 * np.minimum(depth[i], depth[j])
                        for j in posed[pb])
                    for i in posed[pa]]
            assert near(pa, pb).tolist() == want
