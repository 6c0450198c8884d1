"""The clouds stage's kept clouds give fusion the same map as clouds made again from the frames."""
import numpy as np

from pipelines.reconstruct import _no_progress, cloud_stage, fusion_cloud, fusion_stage
from pipelines.stitching.synthetic import sweep_poses, write_synthetic_session
from scanmap.config import Config
from scanmap.session import open_session


def test_kept_clouds_fuse_to_the_same_map_as_remade_ones(tmp_path):
    T = sweep_poses(4, pan_m=0.3)
    write_synthetic_session(tmp_path / "s", T, width=160, height=120, f=140.0)
    session, cfg = open_session(tmp_path / "s"), Config()
    cfg.fusion.carve_max_frames, cfg.fusion.surface_projection = 0, False     # not what is checked here
    kept = cloud_stage(session, cfg.clouds, cfg.registration, _no_progress, keep_bytes=1 << 30)
    assert sorted(kept.camera_clouds) == [0, 1, 2, 3]
    for k, c in kept.camera_clouds.items():
        full = fusion_cloud(session, session.load_frame(session.frames[k]), cfg.clouds)
        assert c.pixels is None and len(c) == len(full) > 1000 and np.array_equal(c.points, full.points)
    size = [sum(a.nbytes for a in (c.points, c.normals, c.weights, c.tentative, c.amplitude) if a is not None)
            for _, c in sorted(kept.camera_clouds.items())]
    half = cloud_stage(session, cfg.clouds, cfg.registration, _no_progress, keep_bytes=size[0] + size[1])
    assert sorted(half.camera_clouds) == [0, 1]          # the bound holds: the rest is made again in fusion
    used = np.ones(4, bool)
    maps = [fusion_stage(session, T, used, cfg.fusion, cfg.clouds, _no_progress, c.camera_clouds).fused
            for c in (kept, half)]
    remade = fusion_stage(session, T, used, cfg.fusion, cfg.clouds, _no_progress, {}).fused
    for m in maps:
        assert len(m) == len(remade) > 0 and np.array_equal(m.points, remade.points)
        assert np.array_equal(m.normals, remade.normals) and np.array_equal(m.amplitude, remade.amplitude,
                                                                            equal_nan=True)
