"""PCIC client against the loopback simulator and against misbehaving peers (real sockets)."""
import socket
import threading
import time

import numpy as np
import pytest

from devices.ifm.camera import IfmCamera
from devices.ifm.pcic import PcicClient, PcicError, PcicTimeout, encode_frame, parse_address
from devices.ifm.simulator import PcicSimulator, SimFrame, nominal_camera, synthetic_frames
from devices.recorder import Recorder
from scanmap.camera import CameraModel
from scanmap.session import SessionWriter, open_session


def _frames(n=4, w=32, h=24, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        d = rng.integers(0, 8000, (h, w), dtype=np.uint16)
        c = np.where(d == 0, 1, rng.integers(0, 2, (h, w)) * 2).astype(np.uint8)
        out.append(SimFrame(d, rng.integers(0, 65535, (h, w), dtype=np.uint16), c))
    return out


def test_parse_address():
    assert parse_address("ifm://192.168.0.69") == ("192.168.0.69", 50010)
    assert parse_address("ifm://cam:50011/") == ("cam", 50011)
    with pytest.raises(Exception, match="ifm://HOST"):
        parse_address("tcp://x")


def test_stream_free_running_and_calibration():
    frames = _frames()
    cam = CameraModel(32, 24, 30.0, 31.0, 15.5, 11.5, distortion=(-0.2, 0.05, 0.001, -0.001, 0.0))
    with PcicSimulator(frames, cam, fps=100) as sim:
        c = IfmCamera(sim.host, sim.port).open()
        got = []
        for f in c.frames():
            got.append(f)
            if len(got) == 6:
                break
        assert c.client.protocol_version().startswith("03")
        c.close()
    assert [f.frame_count for f in got] == sorted(f.frame_count for f in got)
    for i, f in enumerate(got):
        src = frames[sim.sent_indices[f.frame_count]]
        assert np.array_equal(f.depth_raw, src.depth_mm)
        assert np.array_equal(f.amplitude, src.amplitude) and np.array_equal(f.confidence, src.confidence)
    m = got[0].camera
    assert (m.fx, m.fy, m.cx, m.cy) == pytest.approx((30.0, 31.0, 15.5, 11.5), rel=1e-6)
    assert m.distortion == pytest.approx(cam.distortion, rel=1e-6)


def test_triggered_mode_sends_one_frame_per_trigger():
    with PcicSimulator(_frames(), nominal_camera(32, 24), triggered=True) as sim:
        c = PcicClient(sim.host, sim.port, timeout=0.5).connect()
        c.output(True)
        with pytest.raises(PcicTimeout):
            c.next_result()                  # nothing arrives without a trigger
        c.trigger()
        c.next_result()
        c.trigger()
        c.next_result()
        c.close()
    assert sim.frame_count == 2


def test_recorded_frame_is_pixel_identical_to_served(tmp_path):
    """Serve an existing session over PCIC, record it, compare raw pixels frame by frame."""
    frames, cam = synthetic_frames(nominal_camera(88, 66), n=5, seed=3)
    src = tmp_path / "src"
    with SessionWriter(src, cam) as w:
        for i, f in enumerate(frames):
            w.add_frame(i * 0.04, f.depth_mm, f.amplitude, f.confidence)
    from devices.ifm.simulator import frames_from_session

    served, cam2 = frames_from_session(src)
    with PcicSimulator(served, cam2, fps=50) as sim:
        Recorder(IfmCamera(sim.host, sim.port), tmp_path / "rec", frames=12).run()
    s = open_session(tmp_path / "rec")
    assert len(s.frames) == 12
    for rec in s.frames:
        fr = s.load_frame(rec)
        # which served frame was it? amplitudes differ frame to frame (noise), so match on them
        k = None
        for j, f in enumerate(frames):
            if np.array_equal(fr.amplitude, f.amplitude):
                k = j
                break
        assert k is not None
        raw = np.round(fr.depth_m / s.camera.depth_scale).astype(np.uint16)
        assert np.array_equal(raw, frames[k].depth_mm)
        assert np.array_equal(fr.confidence, frames[k].confidence)
    assert s.camera.fx == pytest.approx(cam.fx, rel=1e-6)


def _fake_server(handler):
    srv = socket.create_server(("127.0.0.1", 0))
    port = srv.getsockname()[1]

    def run():
        conn, _ = srv.accept()
        try:
            handler(conn)
        finally:
            time.sleep(0.3)
            conn.close()
            srv.close()

    threading.Thread(target=run, daemon=True).start()
    return port


def test_lying_length_does_not_allocate_or_hang():
    port = _fake_server(lambda c: c.sendall(b"0000L999999999\r\n0000star"))
    c = PcicClient("127.0.0.1", port, timeout=0.5).connect()
    t0 = time.monotonic()
    with pytest.raises(PcicError, match="outside"):
        c.next_result()
    assert time.monotonic() - t0 < 1.0
    c.close()


def test_stalled_peer_times_out():
    # announces 1000 bytes, sends 10, then goes quiet
    port = _fake_server(lambda c: (c.sendall(b"0000L000001000\r\n0000star.."), time.sleep(2)))
    c = PcicClient("127.0.0.1", port, timeout=0.3).connect()
    t0 = time.monotonic()
    with pytest.raises(PcicTimeout):
        c.next_result()
    assert time.monotonic() - t0 < 1.5
    c.close()


def test_partial_reads_and_async_messages():
    """A frame dribbled out a few bytes at a time, with an error ticket first, still arrives whole."""
    from devices.ifm import chunks as C

    content = C.encode_result([C.encode_chunk(100, np.arange(12, dtype=np.uint16).reshape(3, 4))])

    def h(conn):
        data = encode_frame(b"0001", b"000500000000") + encode_frame(b"0000", content)
        for i in range(0, len(data), 7):
            conn.sendall(data[i:i + 7])
            time.sleep(0.001)
    port = _fake_server(h)
    c = PcicClient("127.0.0.1", port, timeout=1.0).connect()
    _, got = c.next_result()
    assert bytes(got) == content
    assert c.messages[0].ticket == b"0001"
    c.close()


def test_bad_reply_ticket_and_refused_command():
    def h(conn):
        conn.recv(100)
        conn.sendall(encode_frame(b"1001", b"!"))
    port = _fake_server(h)
    c = PcicClient("127.0.0.1", port, timeout=0.5).connect()
    with pytest.raises(PcicError, match="refused"):
        c.output(True)
    c.close()


def test_connection_refused_is_device_error():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    with pytest.raises(PcicError, match="cannot connect"):
        PcicClient("127.0.0.1", port, timeout=0.3).connect()


def test_fuzz_framing_over_a_socket(shared_data):
    """Mutated/truncated PCIC streams through a real socket pair: each read returns a frame or raises
    PcicError within the timeout; no read allocates more than max_frame."""
    import resource

    from devices.ifm.pcic import FrameSocket

    good = (shared_data / "ifm" / "o3r_pcic_frame.data").read_bytes()
    frame = b"0000L%09d\r\n" % len(good) + good
    rng = np.random.default_rng(7)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    outcomes = {"frame": 0, "error": 0}
    for i in range(300):
        b = bytearray(frame)
        if i % 3 == 0:
            b = b[: int(rng.integers(0, len(b)))]
        else:
            for _ in range(int(rng.integers(1, 4))):
                pos = int(rng.integers(0, 40)) if rng.random() < 0.7 else int(rng.integers(0, len(b)))
                b[pos] = int(rng.integers(0, 256))
        a, c = socket.socketpair()
        fs = FrameSocket(c, timeout=0.05, max_frame=1 << 20)

        def feed(data=bytes(b), sock=a):
            try:
                sock.sendall(data)
                sock.shutdown(socket.SHUT_WR)
            except OSError:
                pass                     # the reader gave up and closed: expected for corrupt headers
        th = threading.Thread(target=feed, daemon=True)
        th.start()
        t0 = time.monotonic()
        try:
            fs.read_frame()
            outcomes["frame"] += 1
        except PcicError:
            outcomes["error"] += 1
        assert time.monotonic() - t0 < 2.0
        c.close()
        th.join()
        a.close()
    assert outcomes["error"] > 100 and outcomes["frame"] > 10
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0 < 100_000


def test_unit_vector_chunk_gives_camera_model_and_last_image():
    from devices.ifm.simulator import chunk_types_from_schema  # noqa: F401
    from devices.ifm.pcic import DEFAULT_SCHEMA

    cam = nominal_camera(40, 30)
    schema = {**DEFAULT_SCHEMA, "elements": [{"type": "string", "value": "star", "id": "start_string"},
                                             {"type": "blob", "id": "distance_image"},
                                             {"type": "blob", "id": "all_unit_vector_matrices"},
                                             {"type": "string", "value": "stop", "id": "end_string"}]}
    with PcicSimulator(_frames(w=40, h=30), cam, fps=100) as sim:
        c = IfmCamera(sim.host, sim.port, schema=schema).open()
        f = next(c.frames())
        again = c.client.last_image()
        c.close()
    m = f.camera
    assert (m.fx, m.fy, m.cx, m.cy) == pytest.approx((cam.fx, cam.fy, cam.cx, cam.cy), rel=1e-4, abs=1e-3)
    assert f.amplitude is None and again.startswith(b"star")


def test_non_mm_depth_unit_travels_in_v3_metadata():
    cam = CameraModel(16, 12, 20.0, 20.0, 7.5, 5.5, depth_scale=0.0002)
    fr = _frames(w=16, h=12)
    with PcicSimulator(fr, cam, fps=100) as sim:
        c = IfmCamera(sim.host, sim.port).open()
        f = next(c.frames())
        c.close()
    assert f.depth_scale == pytest.approx(0.0002) and f.camera.depth_scale == pytest.approx(0.0002)


def test_real_o3d303_frames_survive_pcic_round_trip(shared_data, tmp_path):
    """The three real O3D303 frames (h5) served over PCIC and recorded come back bit for bit."""
    h5py = pytest.importorskip("h5py")
    with h5py.File(shared_data / "ifm" / "o3d303_3frames.h5", "r") as f:
        g = f["o3d3xx/camera"]
        keys = sorted(g["depth"].keys())
        frames = [SimFrame(g["depth"][k][:], g["amplitude"][k][:], g["confidence"][k][:]) for k in keys]
    for fr in frames:                      # the README's fact: bit 0 set <=> depth 0
        assert np.array_equal((fr.confidence & 1) == 1, fr.depth_mm == 0)
    with PcicSimulator(frames, nominal_camera(176, 132), fps=50) as sim:
        Recorder(IfmCamera(sim.host, sim.port), tmp_path / "rec", frames=6).run()
    s = open_session(tmp_path / "rec")
    assert (s.camera.width, s.camera.height) == (176, 132)
    for rec in s.frames:
        got = s.load_frame(rec)
        src = next(f for f in frames if np.array_equal(f.amplitude, got.amplitude))
        assert np.array_equal(np.round(got.depth_m / 0.001).astype(np.uint16), src.depth_mm)
        assert np.array_equal(got.confidence, src.confidence)
        assert np.array_equal(got.valid, src.depth_mm > 0)
