"""The reference analysis on real Lighthouse streams: libsurvive's lh1_test_cal recording, a Tracker
(T20) and an HMD both at rest, solved by libsurvive (../shared/data/lighthouse)."""
import numpy as np
import pytest

from scanmap.config import ReferenceConfig
from scanmap.session import PoseStream

from pipelines.reference import analyse_reference, relative_stream


@pytest.fixture(scope="module")
def streams(shared_data):
    from devices.lighthouse.rec import read_rec

    p = shared_data / "lighthouse" / "lh1_test_cal.rec.gz"
    if not p.exists():
        pytest.skip("no lighthouse recording")
    rec = read_rec(p)
    out = {}
    for name in ("T20", "HMD"):
        t, T = rec.devices[name].poses()
        keep = np.concatenate([[True], np.diff(t) > 0])
        out[name] = PoseStream(t[keep], T[keep], np.ones(int(keep.sum()), bool))
    return out


def test_a_real_resting_tracker_is_a_usable_reference(streams):
    ref, cam = streams["T20"], streams["HMD"]
    a = analyse_reference(ref, cam, ReferenceConfig(), float(cam.t[0]))
    # libsurvive's solution wanders by about a millimetre; that is its noise, not a motion
    assert a.used, a.reason
    assert len(a.segments) == 1 and 0.3 < a.noise_mm < 3.0 and a.moved_mm < 1.0
    rel = relative_stream(cam, a)
    assert np.allclose(rel.T_tracking_tracker, cam.T_tracking_tracker, atol=1e-9)   # one frame: unchanged


@pytest.mark.parametrize("push_mm", [3.0, 8.0])
def test_a_real_tracker_pushed_is_reported(streams, push_mm):
    ref, cam = streams["T20"], streams["HMD"]
    T = ref.T_tracking_tracker.copy()
    t_mid = 0.5 * (ref.t[0] + ref.t[-1])
    T[:, 0, 3] += np.clip((ref.t - t_mid) / 1.0, 0, 1) * push_mm / 1000
    a = analyse_reference(PoseStream(ref.t, T, ref.valid), cam, ReferenceConfig(), float(cam.t[0]))
    assert not a.used and "moved" in a.reason


def test_an_occlusion_of_the_real_reference_is_no_change_of_frame(streams):
    """Its pose before and after an occlusion differs by its wander: no re-solve, no move."""
    ref, cam = streams["T20"], streams["HMD"]
    valid = ref.valid.copy()
    for a in (8.0, 12.5):
        valid[(ref.t > a) & (ref.t < a + 0.8)] = False
    a = analyse_reference(PoseStream(ref.t, ref.T_tracking_tracker, valid), cam, ReferenceConfig(), float(cam.t[0]))
    assert a.used, a.reason
    assert len(a.segments) == 1 and [e.kind for e in a.events].count("loss") == 2
