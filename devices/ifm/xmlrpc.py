"""O3D3xx configuration over XML-RPC (port 80) with the standard library's ``xmlrpc.client``.

Where each fact was checked (ifm's own sources, read 2026-12-13; facts only, no code taken):

* Port 80 and the main object ``/api/rpc/v1/com.ifm.efector/``; ``getParameter``,
  ``getAllParameters``, ``getSWVersion`` on it -- ifm/libo3d3xx
  ``modules/camera/src/libo3d3xx_camera/camera.cpp`` (XMLRPC_MAIN, DEFAULT_XMLRPC_PORT),
  ifm/o3d3xx-python ``o3d3xx/rpc/client.py``, ifm/ifm3d
  ``modules/device/src/libifm3d_device/legacy_device_impl.hpp`` (DeviceInfo, SWVersion).
* ``requestSession(password, session_id)`` on the main object returns the session id; an empty
  id lets the device choose one; a client-chosen id is 32 hex digits -- libo3d3xx ``camera.cpp``
  (RequestSession), o3d3xx-python ``o3d3xx/rpc/client.py`` (createSession), ifm3d
  ``modules/device/src/libifm3d_device/device.cpp`` (SESSION_ID_SZ = 32, hex check).
* The session object is ``.../session_<id>/`` with ``heartbeat(seconds)`` (int in, current
  timeout interval out; sent right after requestSession; 300 s is the libraries' MAX_HEARTBEAT),
  ``setOperatingMode(int)`` with RUN = 0, EDIT = 1, and ``cancelSession()``, which also ends any
  application still being edited -- libo3d3xx ``modules/camera/include/o3d3xx_camera/camera.hpp``
  (operating_mode enum, Heartbeat/CancelSession docs), ifm3d ``legacy_device_impl.hpp``,
  o3d3xx-python ``o3d3xx/rpc/session.py`` and ``tests/test_session.py``.
* Edit mode object ``.../session_<id>/edit/`` with ``editApplication(int index)`` and
  ``stopEditingApplication()``; application object ``.../edit/application/`` with
  ``setParameter``/``getParameter``/``save``; imager object ``.../edit/application/imager_001/``
  with ``setParameter(name, value)``, ``getParameter(name)``, ``changeType(type)``,
  ``availableTypes()`` -- libo3d3xx ``camera.hpp`` (_XCallEdit/_XCallApp/_XCallImager URL
  building), ifm3d ``legacy_device_impl.hpp``, o3d3xx-python ``o3d3xx/rpc/edit.py``,
  ``o3d3xx/rpc/application.py``.
* Values are sent as strings (ifm3d passes every setParameter value as a string; getParameter
  returns strings); imager parameter names ``FrameRate``, ``ExposureTime``, ``Resolution``,
  ``Type`` -- ifm3d ``legacy_device_impl.hpp``, libo3d3xx ``camera.cpp`` (SetImagerConfig).
* ``Resolution`` 0 = 23k (176 x 132), 1 = 100k -- libo3d3xx ``camera.cpp`` (RES_23K = 0,
  RES_100K = 1).
* Imager type names such as ``under5m_moderate``, ``under5m_low``, ``upto30m_moderate`` --
  libo3d3xx ``modules/camera/test/o3d3xx-camera-tests.cpp``, ifm/o3d3xx-ros tests; libo3d3xx
  ``camera.cpp`` sets no ``ExposureTime`` on ``*_high`` types (so neither do we).
* Order of a configuration change: requestSession, heartbeat, setOperatingMode(1),
  editApplication(index), changeType before the other imager parameters, setParameter...,
  save (application), stopEditingApplication, cancelSession (neither library switches back to
  RUN explicitly) -- libo3d3xx ``camera.cpp`` (FromJSON), ifm3d
  ``modules/device/src/libifm3d_device/legacy_device.cpp`` (FromJSON, WrapInEditSession).
* Fault codes: 100000 object not found (stale session), 100001 method not found, 101000
  invalid parameter, 101002 value out of range, 101004 edit session already active, 101013
  invalid application, 101014 application in edit mode, 101016 not editing an application --
  libo3d3xx ``camera.hpp`` (_XCall).
* Device parameters ``ActiveApplication``, ``PcicTcpPort``, ``Name``, ``ArticleNumber`` --
  libo3d3xx ``camera.cpp`` (SetDeviceConfig), ifm3d ``legacy_device.cpp`` (read-only table).

:func:`configure_for_recording` never stops a recording: if the device does not answer it warns
and returns what it knows, because PCIC alone is enough to record.
"""
from __future__ import annotations

import gzip
import http.client
import io
import math
import re
import secrets
import socket
import threading
import xmlrpc.client
import zlib
from typing import Any
from xml.parsers.expat import ExpatError

from scanmap.errors import DeviceError, warn

RPC_PATH = "/api/rpc/v1/com.ifm.efector/"
RESOLUTIONS = {"23k": "0", "100k": "1"}          # imager parameter "Resolution"
OPERATING_MODE_RUN, OPERATING_MODE_EDIT = 0, 1
MAX_HEARTBEAT_S = 300
SESSION_ID_LEN = 32
MAX_RESPONSE_BYTES = 16 << 20     # the largest answer (getAllParameters) is a few kB
FAULTS = {
    100000: "object not found (session expired or cancelled?)",
    100001: "method not found",
    100002: "EIP error",
    101000: "invalid parameter",
    101002: "value out of range",
    101004: "an edit session is already active",
    101013: "invalid application",
    101014: "application is in edit mode",
    101015: "too many applications",
    101016: "not editing an application",
}
_HEX32 = re.compile(r"^[0-9a-fA-F]{32}$")
_SESSION_ID = re.compile(r"^[0-9a-zA-Z]{1,64}$")


class XmlRpcError(DeviceError):
    def __init__(self, msg: str, code: int | None = None):
        super().__init__(msg)
        self.code = code


# what the standard library's XML-RPC parser raises on a malformed response besides its own errors
_MALFORMED = (ExpatError, xmlrpc.client.ResponseError, ValueError, TypeError, IndexError, KeyError,
              AttributeError, OverflowError, EOFError, zlib.error, gzip.BadGzipFile)


class _Transport(xmlrpc.client.Transport):
    def __init__(self, timeout: float):
        super().__init__()
        self._timeout = timeout

    def make_connection(self, host):
        conn = super().make_connection(host)
        conn.timeout = self._timeout
        return conn

    def parse_response(self, response):
        """``Transport.parse_response`` with the body read in bounded chunks (at most
        MAX_RESPONSE_BYTES, compressed or not) and a malformed body raised as XmlRpcError; a
        well-formed fault still raises ``xmlrpc.client.Fault``."""
        p, u = self.getparser()
        try:
            if response.getheader("Content-Encoding", "") == "gzip":
                body = gzip.GzipFile(fileobj=io.BytesIO(b"".join(_chunks(response))))
                for data in _chunks(body):
                    p.feed(data)
            else:
                for data in _chunks(response):
                    p.feed(data)
            p.close()
            return u.close()
        except _MALFORMED as e:
            raise XmlRpcError(f"camera sent a malformed XML-RPC response ({type(e).__name__}: {str(e)[:100]})") from None


def _chunks(stream, chunk: int = 1 << 16):
    total = 0
    while data := stream.read(chunk):
        total += len(data)
        if total > MAX_RESPONSE_BYTES:
            raise XmlRpcError(f"camera sent an XML-RPC response larger than {MAX_RESPONSE_BYTES >> 20} MiB")
        yield data


class O3DConfig:
    """XML-RPC session with the camera; a heartbeat thread keeps the session alive while open."""

    def __init__(self, host: str, port: int = 80, timeout: float = 2.0, heartbeat_s: float = 10.0,
                 password: str = ""):
        self.base = f"http://{host}:{port}{RPC_PATH}"
        self.timeout, self.heartbeat_s, self.password = timeout, heartbeat_s, password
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
            code = e.faultCode if isinstance(e.faultCode, int) else None
            meaning = FAULTS.get(code)
            what = f" [{code}: {meaning}]" if meaning else f" [{_plain(e.faultCode)}]"
            raise XmlRpcError(f"camera refused {method}{args!r}: {_plain(e.faultString)}{what}", code) from None
        except (OSError, socket.timeout, http.client.HTTPException, xmlrpc.client.ProtocolError) as e:
            raise XmlRpcError(f"XML-RPC {method} at {self.base}{sub} failed: {e}") from None

    # -- main object -------------------------------------------------------------------------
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

    @property
    def _hb_seconds(self) -> int:
        """Seconds until the next heartbeat is due, as told to the camera: three periods, <= 300."""
        return int(min(MAX_HEARTBEAT_S, max(1, round(3 * self.heartbeat_s))))

    def open_session(self, session_id: str = "") -> str:
        """``requestSession(password, id)``; an empty id lets the camera choose (the usual way)."""
        if session_id and not _HEX32.match(session_id):
            raise XmlRpcError(f"a session id is {SESSION_ID_LEN} hex digits, got {session_id!r}")
        got = self._call("", "requestSession", self.password, session_id)
        if not isinstance(got, str) or not _SESSION_ID.match(got):      # it becomes part of every URL
            raise XmlRpcError(f"camera returned no usable session id ({_plain(got, 60)!r})")
        self.session_id = got
        self._call(self._session, "heartbeat", self._hb_seconds)
        self._hb_stop.clear()
        self._hb = threading.Thread(target=self._heartbeat, name="o3d-heartbeat", daemon=True)
        self._hb.start()
        return self.session_id

    def _heartbeat(self) -> None:
        while not self._hb_stop.wait(self.heartbeat_s):
            try:
                self._call(self._session, "heartbeat", self._hb_seconds)
            except XmlRpcError as e:
                warn(f"camera XML-RPC heartbeat failed: {e}")

    def close_session(self) -> None:
        """``cancelSession``: also ends editing and returns the camera to run mode."""
        self._hb_stop.set()
        if self._hb:
            self._hb.join(timeout=1)
        if self.session_id is not None:
            try:
                self._call(self._session, "cancelSession")
            except XmlRpcError as e:
                warn(f"camera XML-RPC cancelSession failed (the session will time out): {e}")
        self.session_id = None

    def set_operating_mode(self, mode: int) -> None:
        self._call(self._session, "setOperatingMode", int(mode))

    def edit_mode(self) -> None:
        self.set_operating_mode(OPERATING_MODE_EDIT)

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


def _plain(v, n: int = 200):
    """A value the camera sent, as session.json can hold it: numbers, booleans and short one-line
    strings as they are, anything else (dates, binary, nested values) as a short string."""
    if v is None or isinstance(v, bool):
        return v
    if (isinstance(v, int) and abs(v) < 1 << 63) or (isinstance(v, float) and math.isfinite(v)):
        return v
    text = " ".join(str(v).split())
    return text if len(text) <= n else text[:n] + "..."


def _fmt_number(v) -> str:
    """25.0 -> "25", 12.5 -> "12.5" (values travel as strings)."""
    f = float(v)
    return str(int(f)) if f.is_integer() else repr(f)


def _imager_summary(cfg: O3DConfig) -> dict:
    got = {}
    for k in ("Type", "FrameRate", "ExposureTime", "Resolution"):
        try:
            got[k] = _plain(cfg.get_imager(k))
        except XmlRpcError as e:
            if e.code is None:
                raise
    return got


def configure_for_recording(host: str, port: int = 80, *, frame_rate: float | None = None,
                            exposure_us: int | None = None, imager_mode: str | None = None,
                            resolution: str | None = None, timeout: float = 2.0) -> dict:
    """Apply the requested imager settings (edit mode, save, cancel the session) and return a
    summary for session.json. Unreachable or refusing camera: warn and return what is known; only
    a bad ``resolution`` argument raises."""
    if resolution is not None and resolution not in RESOLUTIONS:
        raise DeviceError(f"resolution must be one of {sorted(RESOLUTIONS)}, got {resolution!r}")
    cfg = O3DConfig(host, port, timeout)
    out: dict = {"xmlrpc": cfg.base}
    try:
        params = cfg.device_info()["parameters"]
        out["device"] = {k: _plain(params.get(k)) for k in ("ArticleNumber", "Name", "ActiveApplication", "PcicTcpPort")
                         if isinstance(params, dict) and k in params}
    except XmlRpcError as e:
        warn(f"camera configuration skipped (recording from PCIC alone): {e}")
        out["error"] = str(e)
        return out
    wanted = {}
    if frame_rate is not None:
        wanted["FrameRate"] = _fmt_number(frame_rate)
    if exposure_us is not None:
        wanted["ExposureTime"] = str(int(exposure_us))
    if not wanted and imager_mode is None and resolution is None:
        return out
    app = out.get("device", {}).get("ActiveApplication") or "1"
    try:
        with cfg:
            cfg.edit_mode()
            if not str(app).isdigit() or len(str(app)) > 3:
                raise XmlRpcError(f"camera reports the active application {app!r}, not an index")
            cfg.edit_application(int(app))
            if imager_mode is not None:
                cfg.change_imager_type(imager_mode)      # before the other imager parameters
            kind = imager_mode if imager_mode is not None else cfg.get_imager("Type")
            if "ExposureTime" in wanted and str(kind).endswith("_high"):
                warn(f"imager type {kind} takes no ExposureTime: --exposure ignored")
                del wanted["ExposureTime"]
            if resolution is not None:
                cfg.set_imager("Resolution", RESOLUTIONS[resolution])
            for k, v in wanted.items():
                cfg.set_imager(k, v)
            out["imager"] = _imager_summary(cfg)
            cfg.save_application()
            cfg.stop_editing()
    except XmlRpcError as e:
        warn(f"camera configuration failed, recording with the camera's current settings: {e}")
        out["error"] = str(e)
    return out


# ---------------------------------------------------------------------------------------- fake device

class FakeO3DXmlRpc:
    """A small XML-RPC endpoint on loopback with the object tree above (for tests and demos).

    It records every call as ``(path, method, args)`` in :attr:`calls`, ``path`` relative to
    ``RPC_PATH`` (``""`` for the main object, ``"session_<id>/edit/"`` ...). Objects exist only
    while they would on the device: the session after requestSession until cancelSession, ``edit/``
    in edit mode, ``edit/application/`` and its ``imager_001/`` between editApplication and
    stopEditingApplication (libo3d3xx camera.hpp: editApplication "attaches an application-object
    to the RPC interface"); calls to an absent object fail with fault 100000, as on the device.
    Refusals use ifm's fault codes (see ``FAULTS``). Its own strictness, not a device fact: every
    setParameter value must be a string, and the edit object appears only in edit mode.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 0, applications=(1,)):
        from xmlrpc.server import MultiPathXMLRPCServer, SimpleXMLRPCDispatcher, SimpleXMLRPCRequestHandler

        class Handler(SimpleXMLRPCRequestHandler):
            rpc_paths = ()          # every object path is served by its own dispatcher

        class Server(MultiPathXMLRPCServer):
            def _marshaled_dispatch(srv, data, dispatch_method=None, path=None):
                if path not in srv.dispatchers:
                    return xmlrpc.client.dumps(xmlrpc.client.Fault(100000, f"no object at {path}"),
                                               methodresponse=True).encode()
                return super()._marshaled_dispatch(data, dispatch_method, path)

        self._Dispatcher = SimpleXMLRPCDispatcher
        self.device = {"ArticleNumber": "O3D303", "Name": "fake", "ActiveApplication": "1", "PcicTcpPort": "50010"}
        self.imager = {"Type": "upto30m_moderate", "FrameRate": "5", "ExposureTime": "5000", "Resolution": "0"}
        self.applications = set(applications)
        self.calls: list[tuple[str, str, tuple]] = []
        self.mode = OPERATING_MODE_RUN
        self.session_id: str | None = None
        self.editing: int | None = None
        self.saved = False
        self.heartbeats = 0
        self.srv = Server((host, port), requestHandler=Handler, logRequests=False, allow_none=True)
        self.port = self.srv.server_address[1]
        self._paths: list[str] = []
        self._lock = threading.Lock()
        self._register("", {"getAllParameters": lambda: dict(self.device),
                            "getParameter": self._device_param,
                            "getSWVersion": lambda: {"IFM_Software": "fake-1.0"},
                            "requestSession": self._request_session})
        self._thread = threading.Thread(target=self.srv.serve_forever, daemon=True)

    # -- object tree -------------------------------------------------------------------------
    def _register(self, sub: str, methods: dict) -> None:
        d = self._Dispatcher(allow_none=True)
        for name, fn in methods.items():
            d.register_function(self._logged(sub, name, fn), name)
        self.srv.add_dispatcher(RPC_PATH + sub, d)
        if sub:
            self._paths.append(sub)

    def _drop(self, prefix: str) -> None:
        for sub in [p for p in self._paths if p.startswith(prefix)]:
            self.srv.dispatchers.pop(RPC_PATH + sub, None)
            self._paths.remove(sub)

    def _logged(self, sub, name, fn):
        def f(*a):
            with self._lock:
                self.calls.append((sub, name, a))
                return fn(*a)
        return f

    @property
    def _s(self) -> str:
        return f"session_{self.session_id}/"

    # -- behaviour ---------------------------------------------------------------------------
    def _device_param(self, name):
        if name not in self.device:
            raise xmlrpc.client.Fault(101000, f"unknown parameter {name}")
        return self.device[name]

    def _request_session(self, password, sid):
        if self.session_id is not None:
            raise xmlrpc.client.Fault(101004, "edit session already active")
        if sid and not _HEX32.match(sid):
            raise xmlrpc.client.Fault(101000, "bad session id")
        self.session_id = sid or secrets.token_hex(16)
        self._register(self._s, {"heartbeat": self._heartbeat,
                                 "setOperatingMode": self._set_mode,
                                 "cancelSession": self._cancel})
        return self.session_id

    def _heartbeat(self, seconds):
        if not isinstance(seconds, int) or not 0 < seconds <= MAX_HEARTBEAT_S:
            raise xmlrpc.client.Fault(101002, f"heartbeat {seconds!r} out of range")
        self.heartbeats += 1
        return seconds

    def _set_mode(self, mode):
        if mode not in (OPERATING_MODE_RUN, OPERATING_MODE_EDIT):
            raise xmlrpc.client.Fault(101002, f"operating mode {mode!r}")
        if mode == OPERATING_MODE_EDIT and self.mode != OPERATING_MODE_EDIT:
            self._register(self._s + "edit/", {"editApplication": self._edit_app,
                                               "stopEditingApplication": self._stop_editing})
        elif mode == OPERATING_MODE_RUN:
            self._stop_editing_quiet()
            self._drop(self._s + "edit/")
        self.mode = mode
        return True

    def _edit_app(self, index):
        if index not in self.applications:
            raise xmlrpc.client.Fault(101013, f"no application {index!r}")
        if self.editing is not None:
            raise xmlrpc.client.Fault(101014, "an application is in edit mode")
        self.editing = index
        a = self._s + "edit/application/"
        self._register(a, {"save": self._save, "getParameter": lambda n: "fake"})
        self._register(a + "imager_001/", {"setParameter": self._set_imager,
                                            "getParameter": self._get_imager,
                                            "changeType": self._change_type})
        return True

    def _stop_editing_quiet(self):
        self.editing = None
        self._drop(self._s + "edit/application/")

    def _stop_editing(self):
        if self.editing is None:
            raise xmlrpc.client.Fault(101016, "not editing an application")
        self._stop_editing_quiet()
        return True

    def _cancel(self):
        self._drop(self._s)
        self.srv.dispatchers.pop(RPC_PATH + self._s, None)
        self._paths = [p for p in self._paths if not p.startswith(self._s)]
        self.editing, self.mode, self.session_id = None, OPERATING_MODE_RUN, None
        return True

    def _save(self):
        self.saved = True
        return True

    def _get_imager(self, name):
        if name not in self.imager:
            raise xmlrpc.client.Fault(101000, f"unknown parameter {name}")
        return self.imager[name]

    def _set_imager(self, name, value):
        if name not in self.imager or name == "Type":
            raise xmlrpc.client.Fault(101000, f"unknown or read-only parameter {name}")
        if not isinstance(value, str):
            raise xmlrpc.client.Fault(101000, "parameter values are strings")
        self.imager[name] = value
        return True

    def _change_type(self, kind):
        if not re.match(r"^[a-zA-Z0-9]+_(low|moderate|high)$", kind):
            raise xmlrpc.client.Fault(101000, f"unknown imager type {kind}")
        self.imager["Type"] = kind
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
