"""O3D3xx configuration over XML-RPC (port 80) with the standard library's ``xmlrpc.client``.

Objects (ifm's O3D3xx operations manual): the device at ``/api/rpc/v1/com.ifm.efector/``
(``getParameter``, ``getAllParameters``, ``getSWVersion``, ``requestSession``); a session at
``.../session_<id>/`` (``heartbeat``, ``setOperatingMode`` 0 run / 1 edit, ``cancelSession``); edit
mode at ``.../session_<id>/edit/`` (``editApplication``, ``stopEditingApplication``); the
application being edited at ``.../edit/application/`` and its imager at
``.../edit/application/imager_001/`` (``setParameter``, ``getParameter``, ``changeType``, ``save``
on the application). All parameter values travel as strings.

:func:`configure_for_recording` never stops a recording: if the device does not answer it warns
and returns what it knows, because PCIC alone is enough to record.
"""
from __future__ import annotations

import http.client
import secrets
import socket
import threading
import xmlrpc.client
from typing import Any

from scanmap.errors import DeviceError, warn

RPC_PATH = "/api/rpc/v1/com.ifm.efector/"
RESOLUTIONS = {"23k": "0", "100k": "1"}          # imager parameter "Resolution"


class XmlRpcError(DeviceError):
    pass


class _Transport(xmlrpc.client.Transport):
    def __init__(self, timeout: float):
        super().__init__()
        self._timeout = timeout

    def make_connection(self, host):
        conn = super().make_connection(host)
        conn.timeout = self._timeout
        return conn


class O3DConfig:
    """XML-RPC session with the camera; a heartbeat thread keeps the session alive while open."""

    def __init__(self, host: str, port: int = 80, timeout: float = 2.0, heartbeat_s: float = 10.0):
        self.base = f"http://{host}:{port}{RPC_PATH}"
        self.timeout, self.heartbeat_s = timeout, heartbeat_s
        self.session_id: str | None = None
        self._hb_stop = threading.Event()
        self._hb: threading.Thread | None = None
        self._lock = threading.Lock()

    def _proxy(self, sub: str = "") -> xmlrpc.client.ServerProxy:
        return xmlrpc.client.ServerProxy(self.base + sub, transport=_Transport(self.timeout), allow_none=True)

    def _call(self, sub: str, method: str, *args) -> Any:
        try:
            with self._lock:
                return getattr(self._proxy(sub), method)(*args)
        except xmlrpc.client.Fault as e:
            raise XmlRpcError(f"camera refused {method}{args!r}: {e.faultString}") from None
        except (OSError, socket.timeout, http.client.HTTPException, xmlrpc.client.ProtocolError) as e:
            raise XmlRpcError(f"XML-RPC {method} at {self.base}{sub} failed: {e}") from None

    # -- device ------------------------------------------------------------------------------
    def device_info(self) -> dict:
        params = self._call("", "getAllParameters")
        sw = {}
        try:
            sw = self._call("", "getSWVersion")
        except XmlRpcError:
            pass
        return {"parameters": params, "sw_version": sw}

    def get_parameter(self, name: str) -> str:
        return self._call("", "getParameter", name)

    # -- session / edit mode -----------------------------------------------------------------
    @property
    def _session(self) -> str:
        if self.session_id is None:
            raise XmlRpcError("no XML-RPC session open")
        return f"session_{self.session_id}/"

    def open_session(self, password: str = "") -> str:
        sid = secrets.token_hex(16)
        got = self._call("", "requestSession", password, sid)
        self.session_id = got or sid
        self._hb_stop.clear()
        self._hb = threading.Thread(target=self._heartbeat, name="o3d-heartbeat", daemon=True)
        self._hb.start()
        return self.session_id

    def _heartbeat(self) -> None:
        while not self._hb_stop.wait(self.heartbeat_s):
            try:
                self._call(self._session, "heartbeat", int(self.heartbeat_s * 3))
            except XmlRpcError as e:
                warn(f"camera XML-RPC heartbeat failed: {e}")

    def close_session(self) -> None:
        self._hb_stop.set()
        if self._hb:
            self._hb.join(timeout=1)
        if self.session_id is not None:
            try:
                self._call(self._session, "cancelSession")
            except XmlRpcError:
                pass
        self.session_id = None

    def edit_mode(self, on: bool) -> None:
        self._call(self._session, "setOperatingMode", 1 if on else 0)

    def edit_application(self, index: int) -> None:
        self._call(self._session + "edit/", "editApplication", int(index))

    def stop_editing(self) -> None:
        self._call(self._session + "edit/", "stopEditingApplication")

    def set_imager(self, name: str, value) -> None:
        self._call(self._session + "edit/application/imager_001/", "setParameter", name, str(value))

    def get_imager(self, name: str) -> str:
        return self._call(self._session + "edit/application/imager_001/", "getParameter", name)

    def change_imager_type(self, mode: str) -> None:
        self._call(self._session + "edit/application/imager_001/", "changeType", mode)

    def save_application(self) -> None:
        self._call(self._session + "edit/application/", "save")

    def __enter__(self):
        self.open_session()
        return self

    def __exit__(self, *exc):
        self.close_session()


def configure_for_recording(host: str, port: int = 80, *, frame_rate: float | None = None,
                            exposure_us: int | None = None, imager_mode: str | None = None,
                            resolution: str | None = None, timeout: float = 2.0) -> dict:
    """Apply the requested imager settings (edit mode, save, back to run) and return a summary for
    session.json. Unreachable or refusing camera: warn and return what is known; never raises."""
    cfg = O3DConfig(host, port, timeout)
    out: dict = {"xmlrpc": cfg.base}
    try:
        params = cfg.device_info()["parameters"]
        out["device"] = {k: params.get(k) for k in ("ArticleNumber", "Name", "ActiveApplication", "PcicTcpPort")
                         if isinstance(params, dict) and k in params}
    except XmlRpcError as e:
        warn(f"camera configuration skipped (recording from PCIC alone): {e}")
        out["error"] = str(e)
        return out
    wanted = {k: v for k, v in (("FrameRate", frame_rate), ("ExposureTime", exposure_us)) if v is not None}
    if resolution is not None and resolution not in RESOLUTIONS:
        raise DeviceError(f"resolution must be one of {sorted(RESOLUTIONS)}, got {resolution!r}")
    if not wanted and imager_mode is None and resolution is None:
        return out
    app = out.get("device", {}).get("ActiveApplication") or "1"
    try:
        with cfg:
            cfg.edit_mode(True)
            try:
                cfg.edit_application(int(app))
                if imager_mode is not None:
                    cfg.change_imager_type(imager_mode)      # resets the imager's parameters: first
                if resolution is not None:
                    cfg.set_imager("Resolution", RESOLUTIONS[resolution])
                for k, v in wanted.items():
                    cfg.set_imager(k, v)
                out["imager"] = {k: cfg.get_imager(k) for k in ("Type", "FrameRate", "ExposureTime", "Resolution")}
                cfg.save_application()
                cfg.stop_editing()
            finally:
                cfg.edit_mode(False)
    except XmlRpcError as e:
        warn(f"camera configuration failed, recording with the camera's current settings: {e}")
        out["error"] = str(e)
    return out


# ---------------------------------------------------------------------------------------- fake device

class FakeO3DXmlRpc:
    """A small XML-RPC endpoint on loopback with the object paths above (for tests and demos)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0):
        from xmlrpc.server import MultiPathXMLRPCServer, SimpleXMLRPCDispatcher, SimpleXMLRPCRequestHandler

        class Handler(SimpleXMLRPCRequestHandler):
            rpc_paths = ()          # every object path is served by its own dispatcher

        self._Dispatcher = SimpleXMLRPCDispatcher
        self.device = {"ArticleNumber": "O3D303", "Name": "fake", "ActiveApplication": "1", "PcicTcpPort": "50010"}
        self.imager = {"Type": "upto30m_moderate", "FrameRate": "5", "ExposureTime": "5000", "Resolution": "0"}
        self.calls: list[str] = []
        self.mode = 0
        self.saved = False
        self.heartbeats = 0
        self.srv = MultiPathXMLRPCServer((host, port), requestHandler=Handler, logRequests=False, allow_none=True)
        self.port = self.srv.server_address[1]
        d = self._disp(RPC_PATH)
        d.register_function(lambda: dict(self.device), "getAllParameters")
        d.register_function(lambda n: self.device[n], "getParameter")
        d.register_function(lambda: {"IFM_Software": "fake-1.0"}, "getSWVersion")
        d.register_function(self._request_session, "requestSession")
        self._thread = threading.Thread(target=self.srv.serve_forever, daemon=True)

    def _disp(self, path):
        d = self._Dispatcher(allow_none=True)
        self.srv.add_dispatcher(path, d)
        return d

    def _log(self, name, fn):
        def f(*a):
            self.calls.append(name)
            return fn(*a)
        return f

    def _request_session(self, password, sid):
        base = f"{RPC_PATH}session_{sid}/"
        s = self._disp(base)
        s.register_function(self._log("heartbeat", lambda n: setattr(self, "heartbeats", self.heartbeats + 1) or n), "heartbeat")
        s.register_function(self._log("setOperatingMode", lambda m: setattr(self, "mode", m) or True), "setOperatingMode")
        s.register_function(self._log("cancelSession", lambda: True), "cancelSession")
        e = self._disp(base + "edit/")
        e.register_function(self._log("editApplication", lambda i: self._need_edit() or True), "editApplication")
        e.register_function(self._log("stopEditingApplication", lambda: True), "stopEditingApplication")
        a = self._disp(base + "edit/application/")
        a.register_function(self._log("save", lambda: setattr(self, "saved", True) or True), "save")
        im = self._disp(base + "edit/application/imager_001/")
        im.register_function(self._log("setParameter", self._set_imager), "setParameter")
        im.register_function(lambda n: self.imager[n], "getParameter")
        im.register_function(self._log("changeType", lambda t: self.imager.update(Type=t) or True), "changeType")
        self.calls.append("requestSession")
        return sid

    def _need_edit(self):
        if self.mode != 1:
            raise ValueError("not in edit mode")

    def _set_imager(self, name, value):
        self._need_edit()
        if name not in self.imager:
            raise ValueError(f"unknown parameter {name}")
        if not isinstance(value, str):
            raise ValueError("parameter values are strings")
        self.imager[name] = value
        return True

    def start(self) -> "FakeO3DXmlRpc":
        self._thread.start()
        return self

    def stop(self) -> None:
        self.srv.shutdown()
        self.srv.server_close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()
