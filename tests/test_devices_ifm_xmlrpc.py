"""XML-RPC configuration against a fake O3D endpoint on loopback.

The expected call sequence is the one checked against ifm's libraries (see the module docstring of
devices/ifm/xmlrpc.py): requestSession(password, "") -> heartbeat -> setOperatingMode(1) ->
editApplication -> changeType -> setParameter... -> save -> stopEditingApplication -> cancelSession.
"""
import logging
import socket
import time

import pytest

from devices.ifm.xmlrpc import FakeO3DXmlRpc, O3DConfig, XmlRpcError, configure_for_recording


def _seq(fake):
    return [(p, m, a) for p, m, a in fake.calls if m != "getParameter"]


def test_configure_call_sequence_paths_and_values():
    with FakeO3DXmlRpc() as fake:
        out = configure_for_recording("127.0.0.1", fake.port, frame_rate=25.0, exposure_us=1000,
                                      imager_mode="under5m_moderate", resolution="100k")
    assert [a for p, m, a in fake.calls if m == "requestSession"] == [("", "")]   # camera picks the id
    s = next(p for p, m, a in fake.calls if m == "heartbeat")
    assert s.startswith("session_") and len(s) == len("session_") + 32 + 1 and s.endswith("/")
    e, app, im = s + "edit/", s + "edit/application/", s + "edit/application/imager_001/"
    assert _seq(fake) == [
        ("", "getAllParameters", ()),
        ("", "getSWVersion", ()),
        ("", "requestSession", ("", "")),
        (s, "heartbeat", (30,)),
        (s, "setOperatingMode", (1,)),
        (e, "editApplication", (1,)),
        (im, "changeType", ("under5m_moderate",)),
        (im, "setParameter", ("Resolution", "1")),
        (im, "setParameter", ("FrameRate", "25")),
        (im, "setParameter", ("ExposureTime", "1000")),
        (app, "save", ()),
        (e, "stopEditingApplication", ()),
        (s, "cancelSession", ()),
    ]
    assert out["imager"] == {"Type": "under5m_moderate", "FrameRate": "25", "ExposureTime": "1000", "Resolution": "1"}
    assert out["device"]["ArticleNumber"] == "O3D303"
    assert fake.saved and fake.mode == 0 and fake.session_id is None    # cancelSession ended edit mode


def test_resolution_values_and_fractional_frame_rate():
    with FakeO3DXmlRpc() as fake:
        configure_for_recording("127.0.0.1", fake.port, resolution="23k", frame_rate=12.5)
    sets = [a for p, m, a in fake.calls if m == "setParameter"]
    assert sets == [("Resolution", "0"), ("FrameRate", "12.5")]
    assert not any(m == "changeType" for _, m, _ in fake.calls)       # no imager mode asked: type kept


def test_exposure_not_set_on_high_types(caplog):
    with FakeO3DXmlRpc() as fake:
        with caplog.at_level(logging.WARNING, logger="scanmap"):
            out = configure_for_recording("127.0.0.1", fake.port, imager_mode="upto30m_high", exposure_us=900)
    assert not any(a[:1] == ("ExposureTime",) for p, m, a in fake.calls if m == "setParameter")
    assert "ExposureTime" in caplog.text and "error" not in out


def test_client_chosen_session_id_and_stale_session():
    with FakeO3DXmlRpc() as fake:
        cfg = O3DConfig("127.0.0.1", fake.port)
        sid = "0123456789abcdef" * 2
        assert cfg.open_session(sid) == sid
        assert fake.calls[0] == ("", "requestSession", ("", sid))
        cfg.close_session()
        with pytest.raises(XmlRpcError, match="32 hex"):
            cfg.open_session("xyz")
        cfg.session_id = sid                                 # cancelled: the object is gone
        with pytest.raises(XmlRpcError, match="100000") as ei:
            cfg.edit_mode()
        assert ei.value.code == 100000


def test_editing_needs_edit_mode_and_an_application():
    with FakeO3DXmlRpc() as fake:
        with O3DConfig("127.0.0.1", fake.port) as cfg:
            with pytest.raises(XmlRpcError):
                cfg.edit_application(1)                      # not in edit mode yet
            cfg.edit_mode()
            with pytest.raises(XmlRpcError, match="101013"):
                cfg.edit_application(7)
            with pytest.raises(XmlRpcError, match="100000"):
                cfg.set_imager("FrameRate", 5)               # no application attached
            cfg.edit_application(1)
            cfg.set_imager("FrameRate", 5)
            assert cfg.get_imager("FrameRate") == "5"


def test_heartbeat_keeps_session_alive():
    with FakeO3DXmlRpc() as fake:
        with O3DConfig("127.0.0.1", fake.port, heartbeat_s=0.05):
            time.sleep(0.3)
    hb = [a for p, m, a in fake.calls if m == "heartbeat"]
    assert len(hb) >= 3 and all(a == (1,) for a in hb)       # 3 periods rounded, at least 1 s
    assert fake.calls[-1][1] == "cancelSession"


def test_unreachable_camera_warns_and_returns(caplog):
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    with caplog.at_level(logging.WARNING, logger="scanmap"):
        out = configure_for_recording("127.0.0.1", port, frame_rate=25, timeout=0.5)
    assert "error" in out
    assert "recording from PCIC alone" in caplog.text


def test_refused_parameter_is_warning_not_crash(caplog):
    with FakeO3DXmlRpc() as fake:
        del fake.imager["ExposureTime"]
        with caplog.at_level(logging.WARNING, logger="scanmap"):
            out = configure_for_recording("127.0.0.1", fake.port, exposure_us=1000)
    assert "refused" in out["error"] and "101000" in out["error"]
    assert fake.mode == 0 and fake.session_id is None and not fake.saved
    assert fake.calls[-1][1] == "cancelSession"
