"""XML-RPC configuration against a fake O3D endpoint on loopback."""
import logging
import socket

from devices.ifm.xmlrpc import FakeO3DXmlRpc, O3DConfig, configure_for_recording


def test_configure_sets_imager_in_edit_mode_and_saves():
    with FakeO3DXmlRpc() as fake:
        out = configure_for_recording("127.0.0.1", fake.port, frame_rate=25, exposure_us=1000,
                                      imager_mode="under5m_moderate", resolution="100k")
    assert out["imager"] == {"Type": "under5m_moderate", "FrameRate": "25", "ExposureTime": "1000", "Resolution": "1"}
    assert fake.saved and fake.mode == 0                      # back in run mode
    assert fake.calls.index("changeType") < fake.calls.index("setParameter")
    assert fake.calls[-1] == "cancelSession"
    assert out["device"]["ArticleNumber"] == "O3D303"


def test_heartbeat_keeps_session_alive():
    import time

    with FakeO3DXmlRpc() as fake:
        with O3DConfig("127.0.0.1", fake.port, heartbeat_s=0.05):
            time.sleep(0.3)
    assert fake.heartbeats >= 2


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
    assert "refused" in out["error"] and fake.mode == 0
