"""PCIC facts checked against ifm's sources (see the docstring of devices/ifm/pcic.py): the ``p``
bit mask, the ``c`` framing and schema layout, async error/notification content, the simulator's
``V?`` reply, and the camera's fallbacks for older firmware. A scripted peer records every command."""
import json
import socket
import threading


from devices.ifm.camera import IfmCamera
from devices.ifm.pcic import (DEFAULT_SCHEMA, AsyncMessage, FrameSocket, PcicClient, encode_frame,
                              output_command, schema_without_intrinsics)
from devices.ifm.simulator import PcicSimulator, SimFrame, nominal_camera


class ScriptedPeer:
    """Accepts one client, answers each command with ``reply(cmd)`` on the same ticket, records
    ``(ticket, cmd)``."""

    def __init__(self, reply):
        self.reply, self.commands = reply, []
        self.srv = socket.create_server(("127.0.0.1", 0))
        self.port = self.srv.getsockname()[1]
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self):
        conn, _ = self.srv.accept()
        fs = FrameSocket(conn, timeout=2.0)
        try:
            while True:
                ticket, content = fs.read_frame()
                cmd = bytes(content)
                self.commands.append((ticket, cmd))
                fs.send(encode_frame(ticket, self.reply(cmd)))
        except Exception:
            pass
        finally:
            conn.close()
            self.srv.close()


def test_output_bit_mask():
    assert output_command(False) == "p0"
    assert output_command(True) == "p1"
    assert output_command(True, errors=True) == "p3"
    assert output_command(True, errors=True, notifications=True) == "p7"


def test_default_schema_layout():
    s = DEFAULT_SCHEMA
    assert s["layouter"] == "flexible" and s["format"] == {"dataencoding": "ascii"}
    first, *blobs, last = s["elements"]
    assert first == {"type": "string", "value": "star", "id": "start_string"}
    assert last == {"type": "string", "value": "stop", "id": "end_string"}
    assert all(b["type"] == "blob" for b in blobs)
    assert {b["id"] for b in blobs} == {"distance_image", "normalized_amplitude_image", "confidence_image",
                                        "extrinsic_calibration", "intrinsic_calibration",
                                        "inverse_intrinsic_calibration"}
    reduced = {e["id"] for e in schema_without_intrinsics(s)["elements"]}
    assert "intrinsic_calibration" not in reduced and "extrinsic_calibration" in reduced
    assert "start_string" in reduced and "end_string" in reduced


def test_c_and_p_commands_on_the_wire():
    peer = ScriptedPeer(lambda cmd: b"*")
    c = PcicClient("127.0.0.1", peer.port, timeout=1.0).connect()
    c.output(False)
    c.set_schema()
    c.output(True, errors=True, notifications=True)
    c.trigger()
    c.close()
    cmds = [cmd for _, cmd in peer.commands]
    assert cmds[0] == b"p0" and cmds[2] == b"p7" and cmds[3] == b"t"
    js = cmds[1]
    assert js[:1] == b"c" and js[1:10].isdigit() and int(js[1:10]) == len(js) - 10
    assert json.loads(js[10:]) == DEFAULT_SCHEMA
    tickets = [t for t, _ in peer.commands]
    assert len(set(tickets)) == len(tickets)
    assert all(t.isdigit() and 1000 <= int(t) <= 9999 for t in tickets)


def test_async_error_and_notification_content():
    e = AsyncMessage(b"0001", b"000101005:camera overheated")
    assert e.code == 101005 and e.text == "camera overheated"
    n = AsyncMessage(b"0010", b"000500000")
    assert n.code == 500000 and n.text == ""
    assert AsyncMessage(b"0001", b"junk").code is None


def test_camera_falls_back_without_intrinsics_and_without_async_messages(caplog):
    import logging

    def reply(cmd):
        if cmd.startswith(b"c") and b"intrinsic_calibration" in cmd:
            return b"!"                  # an older firmware
        if cmd == b"p7":
            return b"?"
        return b"*"
    peer = ScriptedPeer(reply)
    cam = IfmCamera("127.0.0.1", peer.port, timeout=1.0)
    with caplog.at_level(logging.WARNING, logger="scanmap"):
        cam.open()
    cam.client.close()
    cmds = [cmd for _, cmd in peer.commands]
    assert cmds[0] == b"p0" and cmds[-2:] == [b"p7", b"p1"]
    assert sum(1 for x in cmds if x.startswith(b"c")) == 2
    assert b"intrinsic" not in cmds[2]
    assert "without the intrinsic chunks" in caplog.text


def test_simulator_version_and_p_mask():
    import numpy as np

    f = SimFrame(np.full((12, 16), 1000, np.uint16), np.ones((12, 16), np.uint16), np.zeros((12, 16), np.uint8))
    with PcicSimulator([f], nominal_camera(16, 12), triggered=True) as sim:
        c = PcicClient(sim.host, sim.port, timeout=1.0).connect()
        assert c.protocol_version() == "03 01 04"
        c.output(True, errors=True, notifications=True)       # p7 accepted
        c.output(False)
        c.close()
