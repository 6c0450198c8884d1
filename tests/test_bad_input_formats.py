"""Issue 19 reproducers found by this session's fuzz tests: imported folders (TUM, Redwood), the truth
and result folders of `scanmap evaluate`, stitching.json, the ifm XML-RPC client, configs built in code."""
from __future__ import annotations

import dataclasses
import gzip
import http.server
import json
import shutil
import threading
import tracemalloc

import numpy as np
import pytest

from bad_input import bounded_memory
from scanmap.errors import ConfigError, DeviceError, ScanmapError, SessionError


# ------------------------------------------------------------------ configs built in code

@pytest.mark.parametrize("build, message", [
    (lambda c: c.FusionConfig(voxel_size=-1), "fusion.voxel_size = -1 must be greater than 0"),
    (lambda c: c.FusionConfig(voxel_sise=0.02), "unknown config key fusion.voxel_sise \\(known: buffer_points"),
    (lambda c: dataclasses.replace(c.CloudConfig(), smooth_radius=100000), "clouds.smooth_radius = 100000 must be less"),
    (lambda c: c.RegistrationConfig(voxels=[]), "registration.voxels = \\[\\] must have at least 1 item"),
    (lambda c: c.SimulatorConfig(faults="some"), "simulator.faults = 'some' must be one of"),
    (lambda c: c.Config(fusion={"voxel_size": float("nan")}), "fusion.voxel_size = nan must be finite"),
    (lambda c: c.FusionConfig(0.01, 1, 5), "fusion.buffer_points = 5 must be greater than or equal to 1000"),
    (lambda c: c.StationsConfig(center=(1.0, 2.0)), "stations.center = \\(1.0, 2.0\\) has too few items"),
])
def test_config_built_in_code_raises_config_error(build, message):
    """issue 19: a section built in code raised pydantic's ValidationError (an internal error in the CLI)."""
    import scanmap.config as c

    with pytest.raises(ConfigError, match=message) as exc:
        build(c)
    assert "\n" not in str(exc.value)
    assert c.FusionConfig(voxel_size="0.02").voxel_size == 0.02      # code may still pass a numeric string


def test_config_assignment_is_validated():
    """A value assigned after construction (a CLI option, a bench, a test) was not checked:
    ``cfg.fusion.voxel_size = -1`` went through to the stage. Now the same one-line ConfigError as a
    TOML file gives, the old value kept; a valid value is converted as the constructor converts it."""
    import scanmap.config as c

    cfg = c.load_config()
    for target, key, value, message in [
            (cfg.fusion, "voxel_size", -1, "fusion.voxel_size = -1 must be greater than 0"),
            (cfg.fusion, "voxel_sise", 0.02, "unknown config key fusion.voxel_sise \\(known: buffer_points"),
            (cfg.clouds, "smooth_radius", 100000, "clouds.smooth_radius = 100000 must be less"),
            (cfg.registration, "voxels", [], "registration.voxels = \\[\\] must have at least 1 item"),
            (cfg.simulator, "faults", "some", "simulator.faults = 'some' must be one of"),
            (cfg, "fusion", {"voxel_size": float("nan")}, "fusion.voxel_size = nan must be finite"),
            (cfg.reconstruct, "workers", -1, "reconstruct.workers = -1 must be greater than or equal to 0")]:
        before = getattr(target, key, None)
        with pytest.raises(ConfigError, match=message) as exc:
            setattr(target, key, value)
        assert "\n" not in str(exc.value)
        assert getattr(target, key, None) == before
    cfg.stations.center = [1, 2, 3]
    cfg.fusion = {"voxel_size": 0.02}
    assert cfg.stations.center == (1.0, 2.0, 3.0) and cfg.fusion == c.FusionConfig(voxel_size=0.02)


# ------------------------------------------------------------------ TUM and Redwood imports

def _redwood(tmp_path, matrices):
    import cv2

    d = tmp_path / "redwood"
    (d / "depth").mkdir(parents=True)
    (d / "camera_primesense.json").write_text(json.dumps(
        {"width": 16, "height": 12, "intrinsic_matrix": [13.0, 0, 0, 0, 13.0, 0, 7.5, 5.5, 1]}))
    lines = []
    for i, T in enumerate(matrices):
        cv2.imwrite(str(d / "depth" / f"{i:06d}.png"), np.full((12, 16), 1000, np.uint16))
        lines += [f"{i} {i} {i + 1}"] + [" ".join(f"{v:.17g}" for v in row) for row in T]
    (d / "trajectory.log").write_text("\n".join(lines) + "\n")
    return d


def _skewed():
    T = np.eye(4)
    T[0, 1] = 0.3
    return T


@pytest.mark.parametrize("bad, what", [
    (lambda T: T.__setitem__((0, 3), 1e300), "1e300 translation"),
    (lambda T: T.__setitem__((1, 1), np.nan), "NaN"),
    (lambda T: T.__setitem__(slice(0, 3), _skewed()[:3]), "sheared rotation"),
    (lambda T: T.__setitem__((2, 2), -1.0), "reflection"),
    (lambda T: T.__setitem__((3, 0), 0.5), "last row not 0 0 0 1"),
])
def test_redwood_non_rigid_or_huge_pose_is_an_error(tmp_path, bad, what):
    """issue 19: trajectory.log matrices that are not rigid transforms were used as camera poses."""
    from scanmap.session import open_session

    T = np.eye(4)
    bad(T)
    d = _redwood(tmp_path, [np.eye(4), T, np.eye(4)])
    with pytest.raises(SessionError, match=r"pose 1 .* is not a rigid transform") as exc:
        open_session(d)
    assert "\n" not in str(exc.value), what


def test_redwood_real_log_and_bad_intrinsics(tmp_path, shared_data):
    from scanmap.importers import read_trajectory_log
    from scanmap.session import open_session

    assert read_trajectory_log(shared_data / "redwood" / "trajectory.log").shape[1:] == (4, 4)
    d = _redwood(tmp_path, [np.eye(4)] * 2)
    for text, message in [(b"\xff\xfe{}", "not UTF-8"), (b"[1, 2]", "must be an object"),
                          (b'{"width": 16, "height": 12, "intrinsic_matrix": [1, 2]}', "intrinsic_matrix must be 9")]:
        (d / "camera_primesense.json").write_bytes(text)
        with pytest.raises(SessionError, match=message):
            open_session(d)
    (d / "trajectory.log").write_bytes(b"\x80\x81")
    with pytest.raises(SessionError, match="not UTF-8"):
        open_session(d)


def test_tum_file_name_too_long_is_skipped(tmp_path):
    """issue 19: a 5000-character name in depth.txt made Path.is_file raise ENAMETOOLONG."""
    import cv2

    from scanmap.session import open_session

    d = tmp_path / "tum"
    (d / "depth").mkdir(parents=True)
    cv2.imwrite(str(d / "depth" / "a.png"), np.full((12, 16), 5000, np.uint16))
    (d / "depth.txt").write_text(f"1.0 depth/a.png\n2.0 depth/{'9' * 5000}.png\n")
    (d / "camera.json").write_text(json.dumps({"fx": 13.0, "fy": 13.0, "cx": 7.5, "cy": 5.5, "width": 16, "height": 12}))
    (d / "groundtruth.txt").write_text("1.0 0 0 1 0 0 0 1\n")
    s = open_session(d)
    assert len(s.frames) == 1


def test_parse_tum_rejects_positions_beyond_bounds(tmp_path):
    from scanmap.trajectory import parse_tum, read_tum

    with pytest.raises(ScanmapError, match=r"traj:2: position .* beyond 1e\+06 m"):
        parse_tum("0 0 0 1 0 0 0 1\n1 1e300 0 1 0 0 0 1\n", "traj")
    with pytest.raises(ScanmapError, match="quaternion"):
        parse_tum("0 0 0 1 0 0 1e200 1e200\n", "traj")
    (tmp_path / "t.txt").write_bytes(b"\xff\xfe0 0 0")
    with pytest.raises(ScanmapError, match="not UTF-8"):
        read_tum(tmp_path / "t.txt")


# ------------------------------------------------------------------ scanmap evaluate: truth and result folders

def _result(tmp_path, obstacles):
    d = tmp_path / "result"
    d.mkdir()
    (d / "obstacles.json").write_text(json.dumps(obstacles))
    return d


@pytest.mark.parametrize("obstacles, message", [
    (None, "must be an object"),
    ({"boxes": [{"name": "b", "T_world_box": np.eye(4).tolist(), "size": [1e300, 1, 1]}]}, "'b' has a position or size"),
    ({"boxes": [{"name": "b", "T_world_box": np.eye(4).tolist(), "size": [float("nan"), 1, 1]}]}, "not finite"),
    ({"spheres": [{"name": "s", "center": [0, 0, 0], "radius": -1}]}, "negative"),
    ({"boxes": None}, "bad or missing field"),
])
def test_result_obstacles_bounded_when_read(tmp_path, obstacles, message):
    from pipelines.evaluate import load_result

    with pytest.raises(ScanmapError, match=message):
        load_result(_result(tmp_path, obstacles))


def test_evaluator_volume_grid_of_a_thin_sheet_is_bounded():
    """issue 19: a 1 km x 1 km box 1 um thick asked for 4.4e9 grid cells (every axis gets one cell)."""
    from types import SimpleNamespace

    from pipelines.evaluate import obstacle_metrics
    from scanmap.obstacles import Box, ObstacleScene

    truth = SimpleNamespace(obstacles=[], labels=np.zeros(3, int), obstacle_kinds={}, samples=np.zeros((3, 3)))
    scene = ObstacleScene([Box("sheet", np.eye(4), [1000.0, 1000.0, 1e-6])])
    with bounded_memory(300e6):
        out = obstacle_metrics(scene, truth, max_samples=100_000)
    assert out["box_volume_m3"] == pytest.approx(1.0, rel=1e-6)


def test_truth_folder_of_the_wrong_shape(tmp_path):
    from devices.simulator.truth import TRUTH_FORMAT, load_truth, write_labelled_ply
    from scanmap.trajectory import write_tum

    d = tmp_path / "truth"
    d.mkdir()
    write_tum(d / "camera_poses.txt", np.zeros(1), np.eye(4)[None])
    write_labelled_ply(d / "surface_samples.ply", np.zeros((2, 3)), np.zeros(2, int))
    (d / "obstacles.json").write_text('{"obstacles": []}')
    meta = {"format": TRUTH_FORMAT, "version": 1}
    for text, message in [("null", "must be an object"), (json.dumps({**meta, "files": None}), "'files' must map"),
                          (json.dumps({**meta, "settings": []}), "'settings' must be an object")]:
        (d / "truth.json").write_text(text)
        with pytest.raises(ScanmapError, match=message):
            load_truth(d)
    (d / "truth.json").write_text(json.dumps(meta))
    for text, message in [('{"events": [null]}', "list of objects"), ('{"events": [{"type": "jump"}]}', "t_start"),
                          ('{"events": [{"type": "jump", "t_start": NaN, "t_end": 1}]}', "finite")]:
        (d / "faults.json").write_text(text)
        with pytest.raises(ScanmapError, match=message):
            load_truth(d)
    (d / "faults.json").unlink()
    # a faults name too long for the file system (the slow truth-folder campaign): no faults, no OSError
    (d / "truth.json").write_text(json.dumps({**meta, "files": {"faults": "f" * 5000}}))
    assert load_truth(d).faults is None
    (d / "truth.json").write_text(json.dumps(meta))
    (d / "surface_samples.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex\nend_header\n")
    with pytest.raises(ScanmapError, match="expected a binary little-endian PLY"):
        load_truth(d)


# ------------------------------------------------------------------ stitching.json (the report reads it)

@pytest.mark.parametrize("doc, message", [
    (None, "must be an object"),
    ({"format": "scanmap-stitching"}, "not a stitching result"),
    ({"format": "scanmap-stitching", "groups": [{"panoramas": [{"path": "/etc/passwd"}]}], "merged": [],
      "pairs": [], "consistency": {}, "frames_flagged": {}}, "inside the output folder"),
    ({"format": "scanmap-stitching", "groups": [], "merged": [], "pairs": [{"i": float("inf"), "j": 1, "inliers": 3}],
      "consistency": {}, "frames_flagged": {}}, "not a stitching result"),
])
def test_stitching_json_of_the_wrong_shape(tmp_path, doc, message):
    from pipelines.stitching.run import report_items

    (tmp_path / "stitching.json").write_text(json.dumps(doc))
    with pytest.raises(ScanmapError, match=message):
        report_items(tmp_path)


# ------------------------------------------------------------------ ifm XML-RPC: what a hostile camera answers

class _Hostile(http.server.BaseHTTPRequestHandler):
    body, headers_out = b"", {}

    def do_POST(self):
        self.rfile.read(int(self.headers.get("Content-Length", 0)))
        self.send_response(200)
        for k, v in {"Content-Type": "text/xml", "Content-Length": str(len(self.body)), **self.headers_out}.items():
            self.send_header(k, v)
        self.end_headers()
        self.wfile.write(self.body)

    def log_message(self, *a):
        pass


@pytest.fixture
def hostile_camera():
    servers = []

    def serve(body: bytes, **headers):
        handler = type("H", (_Hostile,), {"body": body, "headers_out": headers})
        srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
        threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.01}, daemon=True).start()
        servers.append(srv)
        return srv.server_address[1]
    yield serve
    for srv in servers:
        srv.shutdown()
        srv.server_close()


def _fault(code, text) -> bytes:
    import xmlrpc.client as xc
    return xc.dumps(xc.Fault(0, "x"), methodresponse=True).replace(
        "<int>0</int>", code).replace("<string>x</string>", f"<string>{text}</string>").encode()


@pytest.mark.parametrize("body, message", [
    (b"<?xml version='1.0'?><methodResponse><params><param><value><member>", "malformed XML-RPC response"),
    (b"\x00\x01not xml", "malformed XML-RPC response"),
    (b"<methodResponse><params><param><value><int>12x</int></value></param></params></methodResponse>", "ValueError"),
    (_fault("<array><data><value><int>1</int></value></data></array>", "line one\nline two"),
     "camera refused getAllParameters\\(\\): line one line two"),
])
def test_xmlrpc_malformed_answers_are_device_errors(hostile_camera, body, message):
    from devices.ifm.xmlrpc import O3DConfig, XmlRpcError, configure_for_recording

    port = hostile_camera(body)
    with pytest.raises(XmlRpcError, match=message) as exc:
        O3DConfig("127.0.0.1", port, timeout=2).device_info()
    assert "\n" not in str(exc.value) and isinstance(exc.value, DeviceError)
    out = configure_for_recording("127.0.0.1", port, frame_rate=5, timeout=2)   # warns, records from PCIC
    assert "error" in out and json.dumps(out)


def test_xmlrpc_gzip_bomb_is_refused(hostile_camera):
    """A 20 KB gzip answer inflating to 20 MiB is refused after 16 MiB, not parsed whole."""
    from devices.ifm.xmlrpc import O3DConfig, XmlRpcError

    inner = b"<methodResponse><params><param><value><string>" + b" " * (20 << 20)
    port = hostile_camera(gzip.compress(inner, 9), **{"Content-Encoding": "gzip"})
    with bounded_memory(120e6):
        with pytest.raises(XmlRpcError, match="larger than 16 MiB"):
            O3DConfig("127.0.0.1", port, timeout=5).device_info()


def test_xmlrpc_odd_values_go_into_session_json_as_plain_values(tmp_path):
    import xmlrpc.client as xc

    from devices.ifm.xmlrpc import FakeO3DXmlRpc, configure_for_recording

    with FakeO3DXmlRpc() as fake:
        fake.device.update(Name=xc.DateTime("20261217T12:00:00"), ActiveApplication="one",
                           ArticleNumber=xc.Binary(b"\x00\x01"))
        out = configure_for_recording("127.0.0.1", fake.port, frame_rate=5, timeout=2)
    assert out["device"]["Name"] == "20261217T12:00:00" and "not an index" in out["error"]
    json.dumps(out)


# ------------------------------------------------------------------ reading small files costs small memory

def test_reading_a_small_file_allocates_little(tmp_path):
    """issue 19: safeio read f.read(64 MiB + 1), which allocates 64 MiB whatever the file's size: the
    '67 MB traced peak' of the session, config, calibration and rec fuzz campaigns."""
    from scanmap.safeio import read_bytes, read_json

    p = tmp_path / "a.json"
    p.write_text('{"a": 1}')
    tracemalloc.start()
    try:
        assert read_json(p) == {"a": 1}
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 1e6
    (tmp_path / "big").write_bytes(b"x" * (3 << 20))
    assert len(read_bytes(tmp_path / "big")) == 3 << 20
    with pytest.raises(ScanmapError, match="larger than 2 MiB"):
        read_bytes(tmp_path / "big", max_bytes=2 << 20)


def test_xmlrpc_session_id_that_is_a_path_is_refused(hostile_camera):
    """The session id becomes part of every URL: '../x' or a 10 kB string is not one."""
    import xmlrpc.client as xc

    from devices.ifm.xmlrpc import O3DConfig, XmlRpcError

    for sid in ["../../api", "a" * 10_000, ""]:
        port = hostile_camera(xc.dumps((sid,), methodresponse=True).encode())
        with pytest.raises(XmlRpcError, match="no usable session id"):
            O3DConfig("127.0.0.1", port, timeout=2).open_session()


@pytest.mark.parametrize("head", [{"plus_x": [1, 0, 0]}, {"plus_x": [0, 0, 0], "plus_z": [0, 0, 1]},
                                  {"plus_x": "x", "plus_z": [0, 0, 1]}])
def test_lighthouse_config_with_a_malformed_frame(head):
    """issue 19 (rec fuzz, this session): a device config whose head frame lacks plus_z was a KeyError;
    zero axes gave NaN sensor positions."""
    from devices.lighthouse.model import object_from_config

    cfg = {"lighthouse_config": {"modelPoints": [[0, 0, 0], [0.01, 0, 0]]}, "head": head}
    with pytest.raises(ScanmapError, match="head frame .* is malformed"):
        object_from_config("T20", cfg)
    assert object_from_config("T20", {**cfg, "head": {"plus_x": [1, 0, 0], "plus_z": [0, 0, 1]}}).sensor_count == 2


def test_lighthouse_config_with_an_infinite_channel_id():
    """issue 19 (rec fuzz, this session): channelMap [0, Infinity] was an OverflowError."""
    from devices.lighthouse.model import object_from_config

    cfg = {"lighthouse_config": {"modelPoints": [[0, 0, 0], [0.01, 0, 0]], "channelMap": [0, float("inf")]}}
    assert list(object_from_config("T20", cfg).raw_to_index[:2]) == [0, 1]
