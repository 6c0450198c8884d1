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
