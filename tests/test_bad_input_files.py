"""Issue 19 reproducers: hostile JSON / TOML, files that are directories or symlink loops, wrong types."""
from __future__ import annotations

import json
import zlib

import numpy as np
import pytest

from bad_input import DEEP_JSON, HUGE_INT, cli_error, write_session
from scanmap.config import load_config
from scanmap.errors import ConfigError, ScanmapError, SessionError
from scanmap.session import open_session


def _edit_meta(path, **fields):
    meta = json.loads((path / "session.json").read_text())
    meta.update(fields)
    return meta


@pytest.mark.parametrize("text", [
    '{"format": "scanmap-session", "version": 1, "x": %s}' % HUGE_INT,
    DEEP_JSON,
    '{"format": "scanmap-session", "version": 1, "x": ' + "[" * 50000 + "]" * 50000 + "}",
])
def test_session_json_huge_int_or_deep_nesting(tmp_path, text):
    s = write_session(tmp_path / "s")
    (s / "session.json").write_text(text)
    with pytest.raises(SessionError, match="session.json"):
        open_session(s)


def test_session_json_non_utf8_and_directory_and_loop(tmp_path, capsys):
    s = write_session(tmp_path / "s")
    (s / "session.json").write_bytes(b"\xff\xfe{\x00}\x00")
    with pytest.raises(SessionError):
        open_session(s)
    (s / "session.json").unlink()
    (s / "session.json").mkdir()
    with pytest.raises(SessionError, match="directory"):
        open_session(s)
    (s / "session.json").rmdir()
    (s / "session.json").symlink_to(s / "session.json")
    with pytest.raises(SessionError, match="session.json"):
        open_session(s)
    cli_error(capsys, ["info", s])


@pytest.mark.parametrize("name", ["frames.csv", "poses.csv"])
def test_session_csv_is_a_directory_or_a_loop(tmp_path, name):
    s = write_session(tmp_path / "s")
    (s / name).unlink()
    (s / name).mkdir()
    with pytest.raises(SessionError, match=name):
        open_session(s)
    (s / name).rmdir()
    (s / name).symlink_to(s / name)
    if name == "frames.csv":
        with pytest.raises(SessionError, match=name):
            open_session(s)
    else:                   # a poses.csv that does not resolve is a session without poses (warned)
        assert len(open_session(s).poses) == 0


def test_session_json_wrong_types(tmp_path):
    s = write_session(tmp_path / "s")
    for field, value in [("devices", "camera"), ("devices", [1, 2]), ("camera", {"width": 32}),
                         ("T_tracker_camera", [[int(HUGE_INT[:400])] * 4] * 4),
                         ("T_tracker_camera", "eye")]:
        meta = json.loads((s / "session.json").read_text())
        good = json.dumps(meta)
        meta[field] = value
        (s / "session.json").write_text(json.dumps(meta))
        with pytest.raises(SessionError):
            open_session(s)
        (s / "session.json").write_text(good)


@pytest.mark.parametrize("cam", [
    {"width": 1e400, "height": 24, "fx": 30, "fy": 30, "cx": 15, "cy": 11},            # inf -> int()
    {"width": 32, "height": 24, "fx": int("9" * 400), "fy": 30, "cx": 15, "cy": 11},  # float() overflow
    {"width": 32, "height": 24, "fx": 30, "fy": 30, "cx": 15, "cy": 11, "distortion": [int("9" * 400)] * 5},
    {"width": 32, "height": 24, "fx": 30, "fy": 30, "cx": 15, "cy": 11, "distortion": 5},
    {"width": 10**12, "height": 10**12, "fx": 30, "fy": 30, "cx": 15, "cy": 11},
])
def test_session_camera_overflow(tmp_path, cam):
    s = write_session(tmp_path / "s")
    meta = json.loads((s / "session.json").read_text())
    meta["camera"] = cam
    # json.dumps writes 1e400 as Infinity
    (s / "session.json").write_text(json.dumps(meta).replace("Infinity", "1e400"))
    with pytest.raises(SessionError, match="camera"):
        open_session(s)


@pytest.mark.parametrize("data", [
    f"[fusion]\nvoxel_size = {HUGE_INT}\n".encode(),
    ("x = " + "[" * 5000 + "]" * 5000 + "\n").encode(),
    "[fusion]\nvoxel_size = 0.02\n".encode("utf-16"),
    bytes(range(256)) * 4,
])
def test_config_hostile_toml(tmp_path, data):
    p = tmp_path / "c.toml"
    p.write_bytes(data)
    with pytest.raises(ConfigError, match="c.toml"):
        load_config(p)


def test_config_directory_and_symlink_loop(tmp_path, capsys):
    with pytest.raises(ConfigError, match="directory"):
        load_config(tmp_path)
    loop = tmp_path / "loop.toml"
    loop.symlink_to(loop)
    with pytest.raises(ConfigError, match="loop.toml"):
        load_config(loop)
    cli_error(capsys, ["tracker-check", tmp_path / "none.csv", "-o", tmp_path / "o", "--config", loop])


# ---- Lighthouse: CONFIG lines, feature reports, calibration JSON ----

def _rec(tmp_path, lines: list[str]):
    p = tmp_path / "x.rec"
    p.write_text("".join(l + "\n" for l in lines))
    return p


@pytest.mark.parametrize("cfg", ['{"a": %s}' % HUGE_INT, DEEP_JSON, "[1, 2, 3]", '"text"',
                                 '{"lighthouse_config": [1], "device_serial_number": {}}',
                                 '{"lighthouse_config": {"modelPoints": 7}}'])
def test_rec_config_line_hostile(tmp_path, capsys, cfg):
    from devices.lighthouse.rec import read_rec

    p = _rec(tmp_path, [f"0.1 T20 CONFIG {cfg}", "0.2 T20 i 0 1 0 0 1 0 0 0"])
    read_rec(p)              # no exception; the line is skipped or kept as data
    from scanmap.cli import main
    rc = main(["lighthouse", "info", str(p), "--json"])
    err = capsys.readouterr().err
    assert rc in (0, 2) and "Traceback" not in err


@pytest.mark.parametrize("payload", [b'{"a": ' + HUGE_INT.encode() + b"}", DEEP_JSON.encode(), b"[1]",
                                     b"\xff\xfe\xfa"])
def test_feature_report_config_hostile(payload):
    from devices.lighthouse.reports import REPORT_CONFIG_DATA, REPORT_CONFIG_LEN, DeviceStream

    d = DeviceStream(name="x")
    blob = zlib.compress(payload)
    d.handle_feature(bytes([REPORT_CONFIG_LEN]))
    for i in range(0, len(blob), 0x3E):
        part = blob[i:i + 0x3E]
        d.handle_feature(bytes([REPORT_CONFIG_DATA, len(part)]) + part)
    d.handle_feature(bytes([REPORT_CONFIG_DATA, 0]))
    assert d.config is None or isinstance(d.config, dict)
    if d.config is None:
        assert d.errors


@pytest.mark.parametrize("data", [b'{"lighthouse0": {"index": %s}}' % HUGE_INT.encode(), DEEP_JSON.encode(),
                                  b"\xff\xfe\x00{", b"[1, 2]",
                                  b'{"lighthouse0": {"fcalphase": 3, "pose": "abc"}}',
                                  b'{"lighthouse0": {"pose": [1e400, 0, 0, 1, 0, 0, 0]}}'])
def test_basestation_calibration_hostile(tmp_path, data):
    from devices.lighthouse.basestation import load_basestations

    p = tmp_path / "cal.json"
    p.write_bytes(data)
    with pytest.raises(ScanmapError, match="cal"):
        load_basestations(p)


def test_basestation_calibration_directory(tmp_path):
    from devices.lighthouse.basestation import load_basestations

    with pytest.raises(ScanmapError, match="directory"):
        load_basestations(tmp_path)


@pytest.mark.parametrize("meta", [b'{"a": ' + HUGE_INT.encode() + b"}", b"[" * 3000 + b"]" * 3000, b"\xff\xfe", b"[1]"])
def test_pcic_chunk_metadata_hostile(meta):
    from devices.ifm.chunks import ChunkError, encode_chunk, parse_chunk

    good = encode_chunk(100, np.zeros((2, 2), np.uint16), header_version=3, meta={"k": "x" * len(meta)})
    raw = bytearray(good)
    hsize = int.from_bytes(raw[8:12], "little")
    js = meta[: hsize - 48].ljust(hsize - 48, b" ")
    raw[48:hsize] = js
    try:
        chunk, _ = parse_chunk(bytes(raw))
    except ChunkError:
        return
    assert isinstance(chunk.meta, dict)


@pytest.mark.parametrize("text, message", [
    ("[registration]\nvoxels = []\n", "registration.voxels = \\[\\] must have at least 1 item"),
    ("[registration]\nvoxels = [0.04, -0.01]\n", r"registration.voxels\[1\] = -0.01 must be greater than 0"),
    ("[clouds]\nsmooth_radius = 100000\n", "clouds.smooth_radius = 100000 must be less than or equal to 64"),
    ("[obstacles]\ngrid = 0.0\n", "obstacles.grid = 0.0 must be greater than 0"),
    ("[fusion]\nvoxel_size = inf\n", "fusion.voxel_size = inf must be finite"),
    ("[fusion]\ntsdf_mesh = 1\n", "fusion.tsdf_mesh = 1 must be true or false"),
    ("[fusion]\nmin_frames = 1.5\n", "fusion.min_frames = 1.5 must be an integer"),
    ("[fusion]\nvoxel_size = '0.02'\n", "must be a number"),
    ("fusion = 3\n", "fusion must be a table"),
    ("[stations]\ncenter = [1, 2]\n", "stations.center = \\(1, 2\\) has too few items"),
    (f"[simulator]\nframes = {HUGE_INT[:4000]}\n", "simulator.frames = 9+... must be less than or equal to 1000000"),
])
def test_config_values_range_checked_when_loaded(tmp_path, text, message):
    """issue 19: registration.voxels = [] was an IndexError in reconstruct, smooth_radius = 100000 ran
    73 s before failing; now the config load names the key."""
    p = tmp_path / "c.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=message):
        load_config(p)
