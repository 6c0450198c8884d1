"""Generic trackers through SteamVR/OpenVR (optional extra: ``pip install scanmap[openvr]``).

Poses come from ``IVRSystem.getDeviceToAbsoluteTrackingPose`` in the standing universe: a row-major
3x4 matrix ``mDeviceToAbsoluteTracking`` (metres) mapping the tracker's frame into OpenVR's
tracking space, which is y-up (x right, y up, -z forward from the calibrated room centre).

Convention recorded in sessions (``tracking_frame = "openvr_zup"``): the tracking frame is OpenVR's
standing space turned z-up, ``x_zup = x_vr, y_zup = -z_vr, z_zup = y_vr`` (a proper rotation,
``C_ZUP_VR`` below), so ``T_tracking_tracker = C_ZUP_VR @ T_vr_tracker``. The tracker's own frame is
left as OpenVR reports it (T_tracker_camera from hand-eye calibration absorbs it).
"""
from __future__ import annotations

import time
from typing import Iterator

import numpy as np

from devices.trackers.base import BackendMissing, PoseSample, PoseSource
from scanmap.errors import DeviceError

C_ZUP_VR = np.array([[1.0, 0, 0, 0], [0, 0, -1.0, 0], [0, 1.0, 0, 0], [0, 0, 0, 1.0]])


def openvr_matrix_to_T(m34) -> np.ndarray:
    """3x4 OpenVR matrix (nested sequence or HmdMatrix34_t-like with ``m[i][j]``) -> T_tracking_tracker (4,4)."""
    rows = getattr(m34, "m", m34)
    T = np.eye(4)
    T[:3, :4] = np.array([[float(rows[i][j]) for j in range(4)] for i in range(3)])
    return C_ZUP_VR @ T


def _import_openvr():
    try:
        import openvr  # noqa: PLC0415
    except ImportError:
        raise BackendMissing("the OpenVR tracker needs the optional 'openvr' package: pip install scanmap[openvr]") from None
    return openvr


class OpenVRPoseSource(PoseSource):
    """Polls generic trackers at ``rate_hz``; ``serial`` picks one tracker (default: the first found)."""

    name = "openvr"
    tracking_frame = "openvr_zup"

    def __init__(self, serial: str | None = None, rate_hz: float = 250.0, clock=time.monotonic):
        super().__init__(clock)
        self.serial, self.rate_hz = serial, rate_hz
        self.serials: dict[int, str] = {}
        self._vr = None
        self._ovr = None

    def set_reference(self, serial: str) -> bool:
        """One OpenVR runtime per process: the reference comes from the same poll as the camera's tracker."""
        self.reference = serial
        return True

    def open(self) -> "OpenVRPoseSource":
        ovr = _import_openvr()
        try:
            ovr.init(ovr.VRApplication_Other)
        except Exception as e:  # noqa: BLE001 - pyopenvr raises its own error types per failure
            raise DeviceError(f"no OpenVR runtime (is SteamVR installed and running?): {e}") from None
        self._ovr, self._vr = ovr, ovr.VRSystem()
        self.serials = {}
        for i in range(ovr.k_unMaxTrackedDeviceCount):
            if self._vr.getTrackedDeviceClass(i) == ovr.TrackedDeviceClass_GenericTracker:
                self.serials[i] = self._vr.getStringTrackedDeviceProperty(i, ovr.Prop_SerialNumber_String)
        if not self.serials:
            self.close()
            raise DeviceError("OpenVR runtime found but no generic tracker is connected")
        if self.serial is not None and self.serial not in self.serials.values():
            found = ", ".join(self.serials.values())
            self.close()
            raise DeviceError(f"OpenVR tracker {self.serial!r} not found (connected: {found})")
        if self.reference is not None and self.reference not in self.serials.values():
            found = ", ".join(self.serials.values())
            self.close()
            raise DeviceError(f"OpenVR reference tracker {self.reference!r} not found (connected: {found})")
        return self

    def close(self) -> None:
        if self._ovr is not None:
            try:
                self._ovr.shutdown()
            except Exception:  # noqa: BLE001
                pass
        self._ovr = self._vr = None

    def describe(self) -> dict:
        return {**super().describe(), "serials": sorted(self.serials.values()), "selected": self.serial,
                "convention": "T_tracking_tracker = C_ZUP_VR @ mDeviceToAbsoluteTracking (standing universe)"}

    def samples(self) -> Iterator[PoseSample]:
        ovr, vr = self._ovr, self._vr
        if vr is None:
            raise DeviceError("OpenVR source is not open")
        idx = next((i for i, s in self.serials.items() if s == self.serial or (self.serial is None and s != self.reference)),
                   None)
        if idx is None:
            raise DeviceError(f"OpenVR: no tracker besides the reference {self.reference!r}")
        ref_idx = next((i for i, s in self.serials.items() if s == self.reference), None)
        dev = self.serials[idx]
        period = 1.0 / self.rate_hz
        t_next = self.clock()
        while True:
            now = self.clock()
            if now < t_next:
                time.sleep(t_next - now)
            t_next += period
            try:
                poses = vr.getDeviceToAbsoluteTrackingPose(ovr.TrackingUniverseStanding, 0,
                                                           ovr.k_unMaxTrackedDeviceCount)
            except Exception as e:  # noqa: BLE001
                raise DeviceError(f"OpenVR pose query failed: {e}") from None
            p = poses[idx]
            t = self.clock()
            ok = bool(p.bPoseIsValid) and bool(p.bDeviceIsConnected)
            if not p.bDeviceIsConnected:
                raise DeviceError(f"OpenVR tracker {dev} disconnected")
            yield PoseSample(t, openvr_matrix_to_T(p.mDeviceToAbsoluteTracking), ok, dev)
            if ref_idx is not None:     # a reference that drops out is recorded as invalid, not fatal
                r = poses[ref_idx]
                yield PoseSample(t, openvr_matrix_to_T(r.mDeviceToAbsoluteTracking),
                                 bool(r.bPoseIsValid) and bool(r.bDeviceIsConnected), self.reference, reference=True)
