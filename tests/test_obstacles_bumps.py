"""Low obstacles inside the floor's clearance: a cable on a noisy floor becomes a box, the floor's
own noise and the feet of what stands on it do not."""
import numpy as np

from pipelines.obstacles import MapInput, find_obstacles
from scanmap.config import ObstaclesConfig


def _floor(rng, sigma=0.001, step=0.01):
    g = np.arange(-1.5, 1.5, step)
    xy = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    return np.c_[xy, rng.normal(0, sigma, len(xy))]


def _cable(rng, r=0.006, step=0.005):
    """The upper half of a 1.2 m cable of radius r lying along x at y = 0.5 (a map shows its top)."""
    x = np.arange(-0.6, 0.6, step)
    a = np.linspace(0.15 * np.pi, 0.85 * np.pi, 9)
    X, A = np.meshgrid(x, a, indexing="ij")
    p = np.c_[X.ravel(), 0.5 + r * np.cos(A.ravel()), r + r * np.sin(A.ravel())]
    return p + rng.normal(0, 0.0005, p.shape)


def _crate(lo, hi, step=0.01):
    """The sides and top of a box standing on the floor."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    ax = [np.arange(lo[i], hi[i] + 1e-9, step) for i in range(3)]
    out = []
    for i in range(3):
        for v in ((lo[i], hi[i]) if i < 2 else (hi[i],)):
            g = np.stack(np.meshgrid(*[ax[j] if j != i else [v] for j in range(3)], indexing="ij"), -1)
            out.append(g.reshape(-1, 3))
    return np.vstack(out)


def test_a_cable_inside_the_clearance_gets_a_box_and_floor_noise_does_not():
    rng = np.random.default_rng(3)
    floor, cable = _floor(rng), _cable(rng)
    crate = _crate([-1.0, -1.0, 0.0], [-0.6, -0.6, 0.4])
    cfg = ObstaclesConfig(walls=False)
    res = find_obstacles(MapInput(np.vstack([floor, cable, crate]), 0.01, up=np.array([0, 0, 1.0])), cfg)
    assert res.stats["floor_clearance_m"] > cable[:, 2].max()     # the cable lies inside it
    held = np.zeros(len(cable), bool)
    for b in res.scene.boxes:
        held |= b.contains(cable, 1e-6)
    assert held[cable[:, 2] > 0.006].mean() > 0.95
    # the floor's points stay floor (but those at the cable's side), the crate keeps its one box
    n_floor = len(floor)
    assert np.mean(res.point_labels[:n_floor] == -2) > 0.995
    assert res.stats["boxes"] == 2
    off = cfg.__class__(walls=False, floor_bump_sigma=0.0)
    res_off = find_obstacles(MapInput(np.vstack([floor, cable, crate]), 0.01, up=np.array([0, 0, 1.0])), off)
    assert res_off.stats["boxes"] == 1 and res_off.stats["floor_bump_points"] == 0


def test_a_noisy_floor_alone_has_no_bumps():
    rng = np.random.default_rng(4)
    res = find_obstacles(MapInput(_floor(rng, sigma=0.003), 0.01, up=np.array([0, 0, 1.0])), ObstaclesConfig(walls=False))
    assert res.stats["floor_bump_points"] == 0 and res.stats["floor_found"]


def test_a_cable_the_map_flattened_is_kept_where_it_rises_above_the_threshold_only_in_one_stretch():
    # The fused map holds a thin cable as a ridge of a few mm (1.5 cm voxels): here 3.2 mm high, its
    # 2 cm cells' mean about 2.3 mm (under the 3 mm threshold), and 5.5 mm only over 14 cm, fewer
    # cells than a run needs. The low stretches join the high one's run (hysteresis at half the threshold).
    rng = np.random.default_rng(5)
    g = np.arange(-1.0, 1.0, 0.01)
    xy = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    peak = np.where(np.abs(xy[:, 0]) < 0.07, 0.0055, 0.0032) * (np.abs(xy[:, 0]) < 0.6)
    z = peak * np.exp(-0.5 * ((xy[:, 1] - 0.51) / 0.008) ** 2) + rng.normal(0, 0.0003, len(xy))
    pts = np.c_[xy, z]
    ridge = (np.abs(xy[:, 0]) < 0.58) & (np.abs(xy[:, 1] - 0.51) < 0.005)     # its crest
    cfg = ObstaclesConfig(walls=False)
    res = find_obstacles(MapInput(pts, 0.015, up=np.array([0, 0, 1.0])), cfg)
    held = np.zeros(len(pts), bool)
    for b in res.scene.boxes:
        held |= b.contains(pts, 1e-6)
    assert held[ridge].mean() > 0.95
    assert held[np.abs(xy[:, 1] - 0.51) > 0.1].mean() < 0.001     # the floor away from it is no obstacle
