"""Fuzz tests (issue 19) of the device parsers: PCIC frames and chunks, Lighthouse recordings, pcap
captures, HID reports, OOTX, base-station calibration JSON, serial lines. See fuzz_harness."""
from __future__ import annotations

import struct
import zlib
from contextlib import contextmanager

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from conftest import _find_shared
from fuzz_harness import address_space_cap, fuzz_settings, mutated, run_case

SHARED = _find_shared()
LH = SHARED / "lighthouse" if SHARED else None
needs_lh = pytest.mark.skipif(LH is None or not LH.is_dir(), reason="no ../shared/data/lighthouse")


@pytest.fixture(autouse=True, scope="module")
def _cap():
    with address_space_cap():
        yield


# ---------------------------------------------------------------- PCIC (ifm)

def _pcic_seeds() -> list[bytes]:
    from devices.ifm import chunks as C
    from devices.ifm.simulator import calibration_chunks, nominal_camera

    H, W = 12, 16
    rng = np.random.default_rng(0)
    depth = rng.integers(300, 3000, (H, W)).astype(np.uint16)
    amp = rng.integers(0, 4000, (H, W)).astype(np.uint16)
    conf = np.zeros((H, W), np.uint8)
    iy, ix = np.indices((H, W), dtype=float)
    rays = np.stack([(ix - 7.5) / 20, (iy - 5.5) / 20, np.ones((H, W))], -1)
    rays = (rays / np.linalg.norm(rays, axis=-1, keepdims=True)).astype(np.float32)
    cal = calibration_chunks(nominal_camera(W, H))
    v2 = [C.encode_chunk(100, depth), C.encode_chunk(101, amp), C.encode_chunk(300, conf), cal[402]]
    v3 = [C.encode_chunk(100, depth, header_version=3, meta={"DistanceResolution": 0.0002}),
          C.encode_chunk(223, rays, header_version=3, meta={"k": [1, 2]})]
    return [C.encode_result(v2), C.encode_result(v3)]


def _pcic_case(content: bytes, header_byte: tuple[int, int] | None):
    from devices.ifm.camera import decode_result
    from devices.ifm.pcic import encode_frame, parse_header, split_frame

    frame = bytearray(encode_frame(1, content))
    if header_byte is not None:            # one byte of the 16-byte frame header changed too
        frame[header_byte[0]] = header_byte[1]
    ticket, n = parse_header(bytes(frame[:16]))
    decode_result(bytes(split_frame(ticket, frame[16:16 + n])))


@fuzz_settings(ci_examples=60)
@given(mutated(_pcic_seeds()), st.one_of(st.none(), st.none(), st.none(), st.tuples(st.integers(0, 15), st.integers(0, 255))))
def test_fuzz_pcic_frames_and_chunks(data, header_byte):
    run_case("pcic", _pcic_case, data, header_byte)


# ---------------------------------------------------------------- Lighthouse

def _rec_seeds() -> list[bytes]:
    from devices.lighthouse.gzio import read_gzip_tolerant

    out = []
    for name in ("lh2_test_cal.rec.gz", "lh1_test_cal.rec.gz"):
        lines = read_gzip_tolerant(LH / name).splitlines(keepends=True)
        cfg = [l for l in lines if b" CONFIG " in l][:1]
        body = [l for l in lines[:4000] if b" CONFIG " not in l]
        out.append(b"".join(cfg + body[::10][:300]))
    return out


def _rec_case(data: bytes):
    from devices.lighthouse.basestation import load_basestations
    from devices.lighthouse.model import object_from_config
    from devices.lighthouse.rec import parse_rec_text
    from devices.lighthouse.replay import measurements_from_recording, ootx_from_recording

    rec = parse_rec_text(data.decode("utf-8", "replace"))
    ootx_from_recording(rec)
    stations = load_basestations(LH / "lh2_test_cal.rec.gz.json")
    for name, d in rec.devices.items():
        d.poses("POSE")
        if d.config is not None:
            object_from_config(name, d.config)
            measurements_from_recording(rec, name, stations)


@needs_lh
@fuzz_settings(ci_examples=30)
@given(st.data())
def test_fuzz_lighthouse_rec(data):
    run_case("lighthouse rec", _rec_case, data.draw(mutated(_REC_SEEDS, max_ops=12)))


def _pcap_seed() -> list[bytes]:
    # a wired tracker, and an RF dongle (the first 120 kB hold its config, the switch to raw mode 1 and
    # watchman packets with IMU samples and LH2 sweeps)
    from devices.lighthouse.gzio import read_gzip_tolerant
    return [read_gzip_tolerant(LH / "tracker-gen2-wired-buttons.pcap.gz")[:20_000],
            read_gzip_tolerant(LH / "tracker-lh-move.pcap.gz")[:120_000]]


@needs_lh
@fuzz_settings(ci_examples=25)
@given(st.data())
def test_fuzz_lighthouse_pcap(data):
    from devices.lighthouse.pcap import replay_bytes
    run_case("lighthouse pcap", replay_bytes, data.draw(mutated(_PCAP_SEEDS, max_ops=16)))


def _report_seeds() -> list[bytes]:
    rng = np.random.default_rng(7)
    return [bytes([rid]) + rng.integers(0, 256, 63, dtype=np.uint8).tobytes()
            for rid in (0x20, 0x21, 0x23, 0x24, 0x25, 0x27, 0x28, 0x01, 0x10, 0x11)]


def _reports_case(reports: list[bytes]):
    from devices.lighthouse.reports import REPORT_CONFIG_DATA, REPORT_CONFIG_LEN, DeviceStream

    d = DeviceStream(name="fuzz")
    for i, r in enumerate(reports):
        d.handle_interrupt(0.001 * i, 0x81, r)
    # a feature-report config: zlib JSON in 0x3E-byte pieces
    blob = zlib.compress(b"".join(reports)[:4000])
    d.handle_feature(bytes([REPORT_CONFIG_LEN]))
    for i in range(0, len(blob), 0x3E):
        d.handle_feature(bytes([REPORT_CONFIG_DATA, len(blob[i:i + 0x3E])]) + blob[i:i + 0x3E])
    for r in reports:
        d.handle_feature(r)
    d.ootx_frames()
    d.imu_array()


@fuzz_settings(ci_examples=60)
@given(st.lists(mutated(_report_seeds(), max_ops=6), min_size=1, max_size=20))
def test_fuzz_lighthouse_hid_reports(reports):
    run_case("lighthouse hid reports", _reports_case, reports)


def _ootx_case(payload: bytes, bits: list[int]):
    from devices.lighthouse.ootx import OotxDecoder, decode_payload

    decode_payload(payload)
    dec = OotxDecoder()
    for b in bits:
        dec.push(b)


@fuzz_settings(ci_examples=60)
@given(st.binary(max_size=80), st.lists(st.integers(0, 1), max_size=2000))
def test_fuzz_ootx(payload, bits):
    # a valid-looking preamble (17 zeros then a 1) makes the decoder read a length and payload
    run_case("ootx", _ootx_case, payload, [0] * 17 + [1] + bits)


def _calibration_seeds() -> list[bytes]:
    return [(LH / n).read_bytes() for n in ("lh2_test_cal.rec.gz.json", "lh1_test_cal.rec.gz.json")]


def _calibration_case(data: bytes, tmp):
    from devices.lighthouse.basestation import load_basestations

    tmp.write_bytes(data)
    load_basestations(tmp)


@needs_lh
@fuzz_settings(ci_examples=60)
@given(st.data())
def test_fuzz_lighthouse_calibration_json(tmp_path_factory, data):
    tmp = tmp_path_factory.getbasetemp() / "cal.json"
    run_case("lighthouse calibration json", _calibration_case, data.draw(mutated(_CAL_SEEDS)), tmp)


_REC_SEEDS = _rec_seeds() if LH is not None and LH.is_dir() else [b""]
_PCAP_SEEDS = _pcap_seed() if LH is not None and LH.is_dir() else [b""]
_CAL_SEEDS = _calibration_seeds() if LH is not None and LH.is_dir() else [b""]


# ---------------------------------------------------------------- serial lines

_SERIAL_SEEDS = [b"OBJ0\t123456\t1000\t0.1\t0.2\t0.3\t0\t0.7071\t0\t0\t0.7071\n",
                 b"OBJ1\t5\t800\t1\t2\t3\t4\n", b"OBJ2\t5\t0\n",
                 b"0.125,0.1,0.2,0.3,0,0,0.7071,0.7071,1\n"]


def _serial_case(line: bytes):
    from devices.trackers.serial import parse_csv_line, parse_diy_line

    text = line.decode("utf-8", "replace")
    parse_diy_line(text)
    parse_csv_line(text)


@fuzz_settings(ci_examples=100)
@given(mutated(_SERIAL_SEEDS))
def test_fuzz_serial_lines(line):
    run_case("serial lines", _serial_case, line)


# ---------------------------------------------------------------- ifm XML-RPC (client and fake device)

@contextmanager
def _fake_camera():
    """The loopback fake camera, its server polling for shutdown every 10 ms (the default 0.5 s made
    each case half a second)."""
    import threading

    from devices.ifm.xmlrpc import FakeO3DXmlRpc

    fake = FakeO3DXmlRpc()
    thread = threading.Thread(target=fake.srv.serve_forever, kwargs={"poll_interval": 0.01}, daemon=True)
    thread.start()
    try:
        yield fake
    finally:
        fake.stop()
        thread.join()


def _xmlrpc_case(plan: dict[int, bytes | None], settings: dict):
    """configure_for_recording against the fake camera whose k-th response is replaced by ``plan[k]``
    (a mutation of the real response drawn beforehand; None = the real one)."""
    import json

    from devices.ifm.xmlrpc import configure_for_recording

    with _fake_camera() as fake:
        real = fake.srv._marshaled_dispatch
        count = [0]

        def dispatch(data, dispatch_method=None, path=None):
            k, count[0] = count[0], count[0] + 1
            body = real(data, dispatch_method, path)
            return plan[k](body) if plan.get(k) is not None else body

        fake.srv._marshaled_dispatch = dispatch
        out = configure_for_recording("127.0.0.1", fake.port, timeout=2.0, **settings)
    json.dumps(out)       # the summary goes into session.json


def _response_mutation(ops: list[tuple[int, int, int]]):
    """A deterministic mutation of a response body from ``(op, position share, token index)`` triples."""
    from fuzz_harness import TOKENS

    def apply(body: bytes) -> bytes:
        b = bytearray(body)
        for op, share, tok in ops:
            pos = share * len(b) // 1000
            t = TOKENS[tok % len(TOKENS)]
            if op == 0 and b:
                b[min(pos, len(b) - 1)] ^= 1 << (tok % 8)
            elif op == 1:
                b[pos:pos] = t
            elif op == 2:
                b[pos:pos + len(t)] = t
            elif op == 3:
                del b[pos:pos + 1 + tok]
            else:
                del b[pos:]
        return bytes(b)
    return apply


_op = st.tuples(st.integers(0, 4), st.integers(0, 1000), st.integers(0, 200))
_XMLRPC_SETTINGS = [{}, {"frame_rate": 10.0, "exposure_us": 2000},
                    {"imager_mode": "under5m_moderate", "resolution": "100k", "frame_rate": 5}]


@fuzz_settings(ci_examples=20, slow_examples=3000)
@given(st.dictionaries(st.integers(0, 12), st.lists(_op, min_size=1, max_size=6).map(_response_mutation), max_size=3),
       st.sampled_from(_XMLRPC_SETTINGS))
def test_fuzz_ifm_xmlrpc_client(plan, settings):
    run_case("ifm xml-rpc client", _xmlrpc_case, plan, settings)


def _xmlrpc_requests() -> list[bytes]:
    import xmlrpc.client as xc
    return [xc.dumps(args, method, allow_none=True).encode() for method, args in [
        ("getAllParameters", ()), ("requestSession", ("", "")), ("getParameter", ("ArticleNumber",)),
        ("heartbeat", (30,)), ("setOperatingMode", (1,)), ("editApplication", (1,)),
        ("setParameter", ("FrameRate", "10")), ("changeType", ("under5m_low",))]]


def _xmlrpc_server_case(body: bytes, path_k: int):
    """A hostile request to the fake camera: it answers (a response or a fault) and keeps serving."""
    import http.client
    import xmlrpc.client as xc

    from devices.ifm.xmlrpc import RPC_PATH

    with _fake_camera() as fake:
        sid = xc.ServerProxy(f"http://127.0.0.1:{fake.port}{RPC_PATH}").requestSession("", "")
        path = RPC_PATH + ["", f"session_{sid}/", f"session_{sid}/edit/"][path_k]
        conn = http.client.HTTPConnection("127.0.0.1", fake.port, timeout=5)
        conn.request("POST", path, body, {"Content-Type": "text/xml"})
        resp = conn.getresponse()
        data = resp.read()
        conn.close()
        if resp.status == 200:
            try:
                xc.loads(data)
            except xc.Fault:
                pass
        assert xc.ServerProxy(f"http://127.0.0.1:{fake.port}{RPC_PATH}").getParameter("Name") == "fake"


@fuzz_settings(ci_examples=10, slow_examples=2000)
@given(mutated(_xmlrpc_requests(), max_ops=8), st.integers(0, 2))
def test_fuzz_ifm_xmlrpc_fake_server(body, path_k):
    run_case("ifm xml-rpc fake server", _xmlrpc_server_case, body, path_k)


# ---------------------------------------------------------------- Lighthouse RF dongle over USB (watchman)

def _rf_seed():
    from lighthouse_fakes import captured_reports

    features, reports = captured_reports(LH / "tracker-lh-move.pcap.gz")
    (ep, rep), = reports.items()
    return features, ep, rep[:400]


class _FastClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        self.t += 0.002
        return self.t


def _hostile_dongle(features, reports):
    from lighthouse_fakes import FakeDevice

    class HostileDongle(FakeDevice):
        """Answers each GET_REPORT with the next captured (mutated) feature response, whatever was
        asked, empty ones included; interrupt reads as the capture."""

        def ctrl_transfer(self, rtype, req, wvalue, windex, data_or_len, timeout=None):
            if rtype == 0xA1 and req == 0x01:
                return bytearray(self.features.pop(0) if self.features else b"")
            return super().ctrl_transfer(rtype, req, wvalue, windex, data_or_len, timeout)

    return HostileDongle(0x2101, features, {_RF_EP: reports})


def _rf_case(features: list[bytes], reports: list[bytes]):
    """The live `usb://` pose source on a fake RF dongle: config read, raw-mode switch, interrupt reads,
    watchman payloads, LH2 words, measurements and the solver; ends when the reports run out."""
    from devices.lighthouse import usb as lusb
    from devices.lighthouse.source import UsbLighthouseSource
    from lighthouse_fakes import FakeUtil, core
    from scanmap.errors import DeviceError

    clock = _FastClock()

    def opener(serial):
        return lusb.UsbTracker(_hostile_dongle(features, reports), core=core, util=FakeUtil(), clock=clock).open()

    src = UsbLighthouseSource(calibration=LH / "tracker-lh-move.pcap.gz.json", opener=opener, clock=clock)
    try:
        for k, _ in enumerate(src.samples()):
            if k >= 3:
                break
    except DeviceError as exc:
        if "no reports for" not in str(exc):      # the reports ran out: how a live stream ends too
            raise
    finally:
        src.describe()
        src.close()


@needs_lh
@fuzz_settings(ci_examples=12, slow_examples=3000)
@given(st.data())
def test_fuzz_lighthouse_rf_dongle(data):
    which = data.draw(st.sampled_from(["features", "reports", "both"]))
    features = [data.draw(mutated([f], max_ops=3)) if which != "reports" and data.draw(st.booleans()) else f
                for f in _RF_FEATURES]
    reports = list(_RF_REPORTS)
    if which != "features":
        for _ in range(data.draw(st.integers(1, 12))):
            k = data.draw(st.integers(0, len(reports) - 1))
            reports[k] = data.draw(mutated([reports[k]], max_ops=4))
    run_case("lighthouse rf dongle (usb)", _rf_case, features, reports)


_RF_FEATURES, _RF_EP, _RF_REPORTS = _rf_seed() if LH is not None and LH.is_dir() else ([], 0x81, [])
