"""ifm chunk parser and calibration on the real bytes in ../shared/data/ifm, plus a parser fuzz."""
import resource

import numpy as np
import pytest

from devices.ifm import calibration as cal
from devices.ifm import chunks as C
from devices.ifm.camera import decode_result
from devices.ifm.pcic import PcicError, parse_header


@pytest.fixture(scope="module")
def o3r_frame(shared_data):
    return (shared_data / "ifm" / "o3r_pcic_frame.data").read_bytes()


def _payload(shared_data, name):
    return (shared_data / "ifm" / name).read_bytes()[16:]      # ifm3d's test buffers add 16 bytes


def test_o3r_frame_chunks(o3r_frame):
    assert o3r_frame[:4] == b"0000"                       # ticket of an asynchronous result
    ch = C.parse_result(o3r_frame[4:])
    assert sorted(ch) == [100, 101, 105, 106, 300, 420]
    d = ch[100]
    assert (d.width, d.height, d.pixel_format, d.header_version) == (224, 172, 2, 3)
    assert d.meta["DistanceResolution"] == pytest.approx(0.000152590219)
    assert "AmpNormalizationFactors" in ch[101].meta
    assert ch[300].header_version == 2 and ch[300].image().dtype == np.uint8
    img = d.image()
    assert img.shape == (172, 224) and img.max() > 0
    assert d.frame_count == ch[300].frame_count


def test_o3r_tof_info_intrinsics_round_trip(o3r_frame):
    info = cal.parse_tof_info(C.parse_result(o3r_frame[4:])[420].data)
    assert info.distance_resolution == pytest.approx(0.000152590219)
    assert info.intrinsic.fx == pytest.approx(124.344284, rel=1e-6)
    rays = cal.unproject_bouguet(info.intrinsic, 224, 172)
    uv = cal.project_bouguet(info.inverse, rays)
    iy, ix = np.indices((172, 224))
    err = np.hypot(uv[..., 0] - ix, uv[..., 1] - iy)
    assert err.max() < 1.0            # ifm's 3-term inverse is approximate, ~0.3 px mean
    f = decode_result(o3r_frame[4:])
    assert f.depth_scale == pytest.approx(0.000152590219)
    assert f.camera.width == 224 and f.camera.cx == pytest.approx(111.0)
    assert f.amplitude.shape == f.depth_raw.shape == f.confidence.shape


def test_o3d_intrinsic_values(shared_data):
    intr, T = cal.parse_o3d_intrinsic(_payload(shared_data, "o3d_instrinsic.data"))
    assert intr.fx == pytest.approx(508.4707336) and intr.fy == pytest.approx(506.8594971)
    assert intr.mx == pytest.approx(176.9667969) and intr.my == pytest.approx(123.1218262)
    assert intr.alpha == pytest.approx(-0.0002990705252)
    assert (intr.k1, intr.k2) == pytest.approx((0.394803375, 0.2100338787))
    # O3D order: index 7 is k5 (third radial), 8 and 9 are the tangential k3 k4
    assert (intr.k5, intr.k3, intr.k4) == pytest.approx((-0.001663302886, 8.30209392e-05, 0.0007391835679))
    assert T[:3, 3] == pytest.approx([2.961698532e-3, 0.1753021479e-3, -14.72486496e-3])


def test_o3d_extrinsic_and_other_payloads(shared_data):
    T = cal.parse_o3d_extrinsic(_payload(shared_data, "o3d_extrinsic.data"))
    assert T[:3, 3] == pytest.approx([2.961719751e-3, 0.1753033996e-3, -14.72496986e-3], rel=1e-6)
    R = T[:3, :3]
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9)
    # rz = -0.384 deg dominates the rotation
    assert np.degrees(np.arctan2(R[1, 0], R[0, 0])) == pytest.approx(-0.3839920163, abs=1e-4)
    exp = np.frombuffer(_payload(shared_data, "o3d_exposure_times.data"), "<u4")
    assert exp.tolist() == [125, 5000, 0]
    assert np.frombuffer(_payload(shared_data, "o3d_illu_temp.data"), "<f4")[0] == pytest.approx(50.20000076)


def test_o3d_intrinsic_inverse_round_trip_and_camera_model(shared_data):
    import cv2

    intr, _ = cal.parse_o3d_intrinsic(_payload(shared_data, "o3d_instrinsic.data"))
    inv, _ = cal.parse_o3d_intrinsic(_payload(shared_data, "o3d_inverse_instrinsic.data"))
    W, H = 352, 264
    rays = cal.unproject_bouguet(intr, W, H)
    uv = cal.project_bouguet(inv, rays)
    iy, ix = np.indices((H, W))
    err = np.hypot(uv[..., 0] - ix, uv[..., 1] - iy)
    assert err.max() < 0.06 and err.mean() < 0.01
    # the CameraModel (OpenCV) projects the 401 rays back onto their pixels
    cam = cal.camera_model_from_bouguet(W, H, inv)
    assert cam.cx == pytest.approx(176.4667969) and cam.distortion[4] == pytest.approx(inv.k5)
    pts = rays.reshape(-1, 3)
    uv_cv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), cam.K, np.array(cam.distortion))
    e = np.hypot(uv_cv[:, 0, 0] - ix.ravel(), uv_cv[:, 0, 1] - iy.ravel())
    assert e.max() < 0.1                    # skew dropped: <= 0.04 px on this unit
    assert cal.skew_error_px(inv, H) < 0.05


def test_calibration_payload_errors():
    with pytest.raises(cal.CalibrationError, match="need 64"):
        cal.parse_o3d_intrinsic(b"\0" * 20)
    bad = np.full(16, np.nan, np.float32).tobytes()
    with pytest.raises(cal.CalibrationError, match="non-finite"):
        cal.parse_o3d_intrinsic(bad)


@pytest.mark.parametrize("hv", [1, 2, 3])
def test_encode_parse_round_trip(hv):
    rng = np.random.default_rng(hv)
    d = rng.integers(0, 9000, (5, 7), dtype=np.uint16)
    c = rng.integers(0, 255, (5, 7), dtype=np.uint8)          # 35 bytes: needs padding
    u = rng.standard_normal((5, 7, 3)).astype(np.float32)
    res = C.encode_result([
        C.encode_chunk(100, d, header_version=hv, frame_count=9, timestamp_ns=1_500_000_123, meta={"a": 1}),
        C.encode_chunk(300, c, header_version=hv),
        C.encode_chunk(223, u, header_version=hv),
    ])
    ch = C.parse_result(res + b"\r\n")
    assert np.array_equal(ch[100].image(), d) and np.array_equal(ch[300].image(), c)
    assert np.array_equal(ch[223].image(), u)
    assert ch[100].frame_count == 9 and ch[100].header_version == hv
    if hv >= 2:
        assert ch[100].timestamp_ns == 1_500_000_123
    if hv == 3:
        assert ch[100].meta == {"a": 1}


def test_lying_lengths_raise_cleanly(o3r_frame):
    body = bytearray(o3r_frame[4:])
    body[4 + 4:4 + 8] = (2 ** 31).to_bytes(4, "little")        # first chunk size: 2 GiB
    with pytest.raises(C.ChunkError, match="exceeds"):
        C.parse_result(bytes(body))
    body = bytearray(o3r_frame[4:])
    body[4 + 16:4 + 20] = (60000).to_bytes(4, "little")         # width
    with pytest.raises(C.ChunkError):
        C.parse_result(bytes(body))
    with pytest.raises(PcicError, match="outside"):
        parse_header(b"0000L999999999\r\n")
    with pytest.raises(PcicError, match="bad PCIC frame header"):
        parse_header(b"0000X000000010\r\n")


def test_fuzz_mutated_and_truncated_frames(o3r_frame):
    """Thousands of corrupted results: every one parses or raises ChunkError; memory stays bounded."""
    rng = np.random.default_rng(1234)
    good = o3r_frame[4:]
    # header regions are where lengths live: mutate them much more often than pixel bytes
    starts = [4]
    off = 4
    while off < len(good) - 8:
        size = int.from_bytes(good[off + 4:off + 8], "little")
        starts.append(off)
        off += size
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    outcomes = {"ok": 0, "error": 0}
    for i in range(3000):
        b = bytearray(good)
        kind = i % 4
        if kind == 0:
            b = b[: int(rng.integers(0, len(b)))]                 # truncated
        else:
            for _ in range(int(rng.integers(1, 6))):
                base = int(rng.choice(starts)) if kind != 3 else int(rng.integers(0, len(b)))
                pos = min(len(b) - 1, base + int(rng.integers(0, 48)))
                if rng.random() < 0.5:
                    b[pos] = int(rng.integers(0, 256))
                else:                                              # whole-word lie
                    p4 = pos - pos % 4
                    b[p4:p4 + 4] = int(rng.choice([0, 1, 35, 2**16, 2**31, 2**32 - 1])).to_bytes(4, "little")
        try:
            ch = C.parse_result(bytes(b))
            for c in ch.values():
                c.image()
            try:
                decode_result(bytes(b))
            except C.ChunkError:
                pass
            outcomes["ok"] += 1
        except C.ChunkError:
            outcomes["error"] += 1
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    assert outcomes["error"] > 1000 and outcomes["ok"] > 50
    assert (rss1 - rss0) < 200_000          # KiB: no lying length allocated anything big


@pytest.mark.parametrize("meta", [{"DistanceResolution": "x"}, {"DistanceResolution": None}, {"DistanceResolution": 5}])
def test_bad_distance_resolution_is_chunk_error(meta):
    res = C.encode_result([C.encode_chunk(100, np.ones((2, 2), np.uint16), header_version=3, meta=meta)])
    with pytest.raises(C.ChunkError, match="DistanceResolution"):
        decode_result(res)
