"""`pcap://` pose source: a usbmon capture replayed through the live USB decoding and solver."""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from devices.lighthouse.source import PcapLighthouseSource
from devices.trackers.registry import open_pose_source
from scanmap.cli import main
from scanmap.errors import DeviceError
from scanmap.session import read_poses_csv


@pytest.fixture(scope="module")
def cap(shared_data):
    p = shared_data / "lighthouse" / "lh2_test_cal.pcap.gz"
    if not p.exists():
        pytest.skip("no lighthouse capture")
    return p


@pytest.fixture(scope="module")
def fast_samples(cap):
    src = open_pose_source(f"pcap://{cap}?pace=0")
    assert isinstance(src, PcapLighthouseSource)
    src.open()
    out = list(src.samples())
    return src, out


def test_url_options():
    s = PcapLighthouseSource.from_url("pcap:///x/y.pcap.gz?pace=0&calibration=c.json&device=T2&loop=1")
    assert (str(s.path), s.pace, s.calibration, s.device, s.loop) == ("/x/y.pcap.gz", 0.0, "c.json", "T2", True)
    with pytest.raises(DeviceError, match="unknown option"):
        PcapLighthouseSource.from_url("pcap://a.pcap.gz?speed=3")
    with pytest.raises(DeviceError, match="not a number"):
        PcapLighthouseSource.from_url("pcap://a.pcap.gz?pace=fast")
    with pytest.raises(DeviceError, match="needs a capture"):
        open_pose_source("pcap://")


def test_fast_replay_gives_valid_poses_at_the_solver_rate(fast_samples, cap):
    src, S = fast_samples
    t_dev = np.array([s.t_device for s in S])
    t_host = np.array([s.t_host for s in S])
    valid = np.array([s.valid for s in S])
    assert len(S) > 500 and valid.mean() > 0.95
    assert np.all(np.diff(t_dev) > 0) and np.all(np.diff(t_host) > 0)
    # stamps keep the capture's spacing; one solve per 20 ms window at most (LH2 rotors ~50 Hz)
    rate = len(S) / (t_dev[-1] - t_dev[0])
    assert 35 < rate <= 51
    np.testing.assert_allclose(np.diff(t_host), np.diff(t_dev), atol=1e-6)
    P = np.array([s.T_tracking_tracker[:3, 3] for s in S if s.valid])
    assert np.all(np.linalg.norm(P, axis=1) < 5)          # metres from the base-station frame origin
    assert {s.device_id for s in S} == {"LHR-EA80BDA9"}
    d = src.describe()
    assert d["kind"] == "lighthouse-pcap" and d["serial"] == "LHR-EA80BDA9" and len(d["base_stations"]) == 2
    with pytest.raises(DeviceError, match="ended"):     # no silent restart: the recorder records the gap
        src.open()


def test_same_decoding_as_the_whole_file_replay(fast_samples, cap):
    """Every packet went through the DeviceStream handlers, as in `replay_pcap` (and live USB)."""
    from devices.lighthouse.pcap import replay_pcap
    src, _ = fast_samples
    ref = next(d for d in replay_pcap(cap).devices.values() if d.config is not None and d.lh2_sweep)
    assert src.stream.counts == ref.counts and src.stream.errors == ref.errors
    assert src.stream.ootx_frames().keys() == ref.ootx_frames().keys()


def test_paced_replay_sleeps_to_the_capture_clock(cap):
    now = [100.0]
    slept = []

    def sleep(s):
        slept.append(s)
        now[0] += s

    src = PcapLighthouseSource(cap, pace=2.0, clock=lambda: now[0], sleep=sleep).open()
    S = []
    for s in src.samples():
        S.append(s)
        if len(S) == 40:
            break
    t_host = np.array([s.t_host for s in S])
    t_dev = np.array([s.t_device for s in S])
    np.testing.assert_allclose(np.diff(t_host), np.diff(t_dev) / 2.0, atol=1e-9)
    assert abs(now[0] - t_host[-1]) < 1e-9 and sum(slept) > 0.3


def test_calibration_option_and_missing_calibration(cap, tmp_path, monkeypatch):
    c = tmp_path / "capture.pcap.gz"
    shutil.copy(cap, c)
    shutil.copy(str(cap) + ".json", tmp_path / "stations.json")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.delenv("SCANMAP_LIGHTHOUSE_CALIBRATION", raising=False)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(DeviceError, match="calibration"):
        open_pose_source(f"pcap://{c}").open()
    with pytest.raises(DeviceError, match="not found"):
        open_pose_source(f"pcap://{c}?calibration=nope.json").open()
    src = open_pose_source(f"pcap://{c}?pace=0&calibration=stations.json").open()
    first = next(iter(src.samples()))
    assert first.device_id == "LHR-EA80BDA9"
    assert [b["channel"] for b in src.describe()["base_stations"]] == [10, 6]


def test_record_session_from_a_capture(cap, tmp_path, capsys):
    out = tmp_path / "s"
    rc = main(["record", "--camera", "sim", "--sim-fps", "25", "--tracker", f"pcap://{cap}?pace=1",
               "-o", str(out), "--duration", "3"])
    assert rc == 0, capsys.readouterr().err
    ps = read_poses_csv(out / "poses.csv")
    v = ps.valid
    assert v.sum() > 80 and v.mean() > 0.9
    # the solver's rate: one pose per 20 ms LH2 window (the capture's first pose is an early invalid
    # one, ~1 s before the tracker's sweeps start in earnest)
    tv = ps.t[v]
    rate = (len(tv) - 1) / (tv[-1] - tv[0])
    assert 35 < rate < 55 and 0.015 < np.median(np.diff(ps.t)) < 0.025
    T = ps.T_tracking_tracker[v]
    assert np.allclose(np.einsum("nij,nkj->nik", T[:, :3, :3], T[:, :3, :3]), np.eye(3), atol=1e-6)
    assert np.all(np.diff(ps.t) > 0)
