"""A wall fills its face; the vertical plane through a pipe on two posts (or a shelf's posts and
boards' edges) is a plane, not a wall, and its box would hold the open rectangle under the pipe."""
import numpy as np

from pipelines.obstacles.walls import filled_share, find_walls
from scanmap.config import ObstaclesConfig


def _pipe(rng, n=20000):
    """A 4 cm pipe 1.8 m long at 1.1 m on two 2.5 cm posts, in the plane y = 0 (points on its surface)."""
    t = rng.uniform(0, 2 * np.pi, n)
    pipe = np.c_[rng.uniform(-0.9, 0.9, n), 0.04 * np.cos(t), 1.1 + 0.04 * np.sin(t)]
    posts = [np.c_[x + 0.025 * np.cos(t[:n // 4]), 0.025 * np.sin(t[:n // 4]), rng.uniform(0.03, 1.06, n // 4)]
             for x in (-0.85, 0.85)]
    return np.concatenate([pipe] + posts)


def _shelf_front(rng, x0: float, x1: float, m: int = 6000):
    """Points (n, 3) and normals (n, 3) of a shelf's front plane y = 0 from x0 to x1: four 3 cm boards'
    front edges, and 2.5 cm of their tops and bottoms in the plane's band."""
    pts, nrm = [], []
    for z in (0.3, 0.6, 0.9, 1.2):
        face = rng.integers(0, 3, m)          # 0 front edge (normal -y), 1 top (+z), 2 bottom (-z)
        y = np.where(face == 0, 0.0, rng.uniform(0, 0.025, m))
        dz = np.where(face == 0, rng.uniform(-0.015, 0.015, m), np.where(face == 1, 0.015, -0.015))
        pts.append(np.c_[rng.uniform(x0, x1, m), y, z + dz])
        nrm.append(np.c_[np.zeros(m), np.where(face == 0, -1.0, 0.0), np.select([face == 1, face == 2], [1.0, -1.0], 0.0)])
    return np.concatenate(pts), np.concatenate(nrm)


def _face(rng, x0: float, x1: float, k: int = 20000):
    """Points and normals (-y) of a machine's front face in the plane y = 0 from x0 to x1, 1.4 m high."""
    p = np.c_[rng.uniform(x0, x1, k), rng.normal(0, 0.002, k), rng.uniform(0.03, 1.4, k)]
    return p, np.tile([0.0, -1.0, 0.0], (k, 1))


def test_a_pipe_on_posts_is_no_wall_and_a_fence_is():
    rng = np.random.default_rng(4)
    cfg = ObstaclesConfig()
    pipe = _pipe(rng)
    fence = np.c_[rng.uniform(-1.5, 1.5, 30000), 2.0 + rng.normal(0, 0.003, 30000), rng.uniform(0.03, 1.2, 30000)]
    assert filled_share(pipe[:, 0] + 0.9, pipe[:, 2], 0.1) < 0.3
    assert filled_share(fence[:, 0] + 1.5, fence[:, 2], 0.1) > 0.95
    walls = find_walls(np.r_[pipe, fence], cfg)
    assert len(walls) == 1 and np.all(walls[0] >= len(pipe))            # the fence alone
    planes = find_walls(pipe, ObstaclesConfig(wall_min_fill=0.0))
    assert len(planes) == 1                                              # as before: the pipe's plane was a "wall"
    assert find_walls(pipe, cfg) == []


def test_a_shelfs_front_plane_is_no_wall_and_a_panel_seen_from_both_sides_is():
    """A shelf's front plane (boards' edges with their tops and bottoms, posts' sides) fills its face
    but its points' normals are not the plane's; a thin panel's two faces point both ways along it."""
    rng = np.random.default_rng(5)
    cfg = ObstaclesConfig()
    p, n = _shelf_front(rng, -0.9, 0.9)
    assert len(find_walls(p, ObstaclesConfig(wall_min_facing=0.0), n_F=n)) == 1      # the plane passes the fill test
    assert find_walls(p, cfg, n_F=n) == []
    k = 30000
    panel = np.c_[rng.uniform(-1.5, 1.5, k), 2.0 + np.where(rng.random(k) < 0.5, 0.0, 0.03), rng.uniform(0.03, 1.2, k)]
    n_panel = np.zeros_like(panel)
    n_panel[:, 1] = np.where(panel[:, 1] > 2.01, 1.0, -1.0)
    assert len(find_walls(panel, cfg, n_F=n_panel)) == 1


def test_a_machine_face_in_line_with_a_shelfs_front_is_a_wall_only_where_it_faces():
    """One plane through a machine's face and a shelf's front beside it (simulated cell 12476): its
    points face along it as a whole (more than half), but not in the shelf's columns; a box over
    both held the free space above and inside the shelf."""
    rng = np.random.default_rng(6)
    cfg = ObstaclesConfig()
    shelf, n_shelf = _shelf_front(rng, 0.02, 1.3)
    for x0, walls_found in ((-1.0, 0), (-1.8, 1)):       # a 1.0 m face is too short for a wall, a 1.8 m one is not
        face, n_face = _face(rng, x0, 0.0)
        p, n = np.r_[face, shelf], np.r_[n_face, n_shelf]
        assert len(find_walls(p, ObstaclesConfig(wall_min_facing=0.0), n_F=n)) == 1
        walls = find_walls(p, cfg, n_F=n)
        assert len(walls) == walls_found
        for w in walls:
            assert p[w, 0].max() < 0.1                       # the face's columns alone
