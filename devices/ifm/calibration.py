"""ifm calibration chunks (400 extrinsic, 401 intrinsic, 402 inverse intrinsic, 223 unit vectors,
420 O3R TOF_INFO) mapped onto :class:`scanmap.camera.CameraModel`.

ifm's "Bouguet" model (http://www.vision.caltech.edu/bouguetj/calib_doc/) comes in two directions:

* intrinsic (401, model id 0, "unprojection"): pixel -> ray. With pixel centres at ``ix + 0.5``
  (ifm's convention) ``x = (ix + 0.5 - mx) / fx``, ``y = (iy + 0.5 - my) / fy``, ``x -= alpha * y``,
  then radial ``1 + k1 r^2 + k2 r^4 + k5 r^6`` and tangential (k3, k4) terms give the undistorted ray.
* inverse intrinsic (402, model id 1, "projection"): ray -> pixel, the same polynomial applied to
  the normalised ray coordinates. That is exactly OpenCV's pinhole + (k1, k2, p1, p2, k3) model with
  ``p1 = k3_ifm, p2 = k4_ifm, k3 = k5_ifm`` and ``cx = mx - 0.5, cy = my - 0.5`` (OpenCV's pixel
  centres are integers).

Parameter order differs between device families (checked on the real payloads: the wrong order
breaks the intrinsic/inverse round trip by ~9-16 px, the right one closes it to < 0.05 px on O3D
and < 0.6 px on O3R):

* O3D3xx chunks 401/402 (16 float32): fx fy mx my alpha k1 k2 k5 k3 k4 tx ty tz rx ry rz
  (translation mm, rotation degrees, repeated from the extrinsic chunk).
* O3R TOF_INFO (420) model parameters: fx fy mx my alpha k1 k2 k3 k4 k5 (+ zeros).

The skew ``alpha`` is dropped (CameraModel has none); the error is reported by
:func:`skew_error_px` (0.04 px on the real O3D payload).

Extrinsic (400, O3D: tx ty tz in mm, rx ry rz in degrees; O3R: metres and radians) is
"optic to user": ``p_user = R p_optic + t`` with ``R = Rx(rx) @ Ry(ry) @ Rz(rz)`` (ifm's order),
returned as ``T_user_optic``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scanmap.errors import DeviceError

BOUGUET_NAMES_O3D = ("fx", "fy", "mx", "my", "alpha", "k1", "k2", "k5", "k3", "k4")
BOUGUET_NAMES_O3R = ("fx", "fy", "mx", "my", "alpha", "k1", "k2", "k3", "k4", "k5")


class CalibrationError(DeviceError):
    """Calibration payload of the wrong size or with non-finite values."""


@dataclass(frozen=True)
class Bouguet:
    """One Bouguet parameter set (either direction), named as ifm names them."""
    fx: float
    fy: float
    mx: float
    my: float
    alpha: float
    k1: float
    k2: float
    k3: float          # tangential
    k4: float          # tangential
    k5: float          # third radial (r^6)

    @property
    def opencv_distortion(self) -> tuple[float, float, float, float, float]:
        """(k1, k2, p1, p2, k3) in OpenCV's order."""
        return (self.k1, self.k2, self.k3, self.k4, self.k5)


def _floats(payload, n: int, what: str) -> np.ndarray:
    b = bytes(payload)
    if len(b) < 4 * n:
        raise CalibrationError(f"{what}: payload has {len(b)} bytes, need {4 * n} ({n} float32)")
    v = np.frombuffer(b, "<f4", count=n).astype(np.float64)
    if not np.all(np.isfinite(v)):
        raise CalibrationError(f"{what}: non-finite value in {v.tolist()}")
    return v


def _bouguet(values, names) -> Bouguet:
    d = dict(zip(names, (float(x) for x in values[:10])))
    if d["fx"] <= 0 or d["fy"] <= 0:
        raise CalibrationError(f"focal length must be positive: fx={d['fx']} fy={d['fy']}")
    return Bouguet(**d)


def parse_o3d_intrinsic(payload) -> tuple[Bouguet, np.ndarray]:
    """O3D chunk 401/402 payload (16 float32) -> (Bouguet, T_user_optic from its last 6 values)."""
    v = _floats(payload, 16, "O3D intrinsic calibration")
    return _bouguet(v, BOUGUET_NAMES_O3D), extrinsic_to_T(v[10:16], mm_deg=True)


def parse_o3d_extrinsic(payload) -> np.ndarray:
    """O3D chunk 400 payload (6 float32, mm and degrees) -> T_user_optic (4,4), metres."""
    return extrinsic_to_T(_floats(payload, 6, "O3D extrinsic calibration"), mm_deg=True)


def extrinsic_to_T(v, mm_deg: bool) -> np.ndarray:
    """(tx ty tz rx ry rz) -> T_user_optic (4,4) with R = Rx Ry Rz."""
    t = np.asarray(v[:3], float) * (1e-3 if mm_deg else 1.0)
    r = np.asarray(v[3:6], float) * (np.pi / 180.0 if mm_deg else 1.0)
    c, s = np.cos(r), np.sin(r)
    Rx = np.array([[1, 0, 0], [0, c[0], -s[0]], [0, s[0], c[0]]])
    Ry = np.array([[c[1], 0, s[1]], [0, 1, 0], [-s[1], 0, c[1]]])
    Rz = np.array([[c[2], -s[2], 0], [s[2], c[2], 0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = Rx @ Ry @ Rz
    T[:3, 3] = t
    return T


@dataclass(frozen=True)
class TofInfoV3:
    """O3R chunk 420 (TOF_INFO v3, 312 bytes) fields used here."""
    distance_resolution: float
    amplitude_resolution: float
    T_user_optic: np.ndarray
    intrinsic_model: int
    intrinsic: Bouguet
    inverse_model: int
    inverse: Bouguet


def parse_tof_info(payload) -> TofInfoV3:
    b = bytes(payload)
    if len(b) < 312:
        raise CalibrationError(f"TOF_INFO: payload has {len(b)} bytes, need 312")
    version = int(np.frombuffer(b, "<u4", count=1)[0])
    if version < 3 and version != 1:
        # ifm3d's test frame says 1 in the version field but has the v3 layout
        raise CalibrationError(f"TOF_INFO: unsupported version {version}")
    f = lambda off, n: np.frombuffer(b, "<f4", count=n, offset=off).astype(np.float64)  # noqa: E731
    u = lambda off: int(np.frombuffer(b, "<u4", count=1, offset=off)[0])  # noqa: E731
    res = f(4, 2)
    intr_id, inv_id = u(48), u(180)
    if intr_id != 0 or inv_id != 1:
        raise CalibrationError(f"TOF_INFO: model ids {intr_id}/{inv_id} are not Bouguet (0/1); fish-eye is not supported")
    return TofInfoV3(float(res[0]), float(res[1]), extrinsic_to_T(f(24, 6), mm_deg=False),
                     intr_id, _bouguet(f(52, 10), BOUGUET_NAMES_O3R),
                     inv_id, _bouguet(f(184, 10), BOUGUET_NAMES_O3R))


def unproject_bouguet(p: Bouguet, width: int, height: int) -> np.ndarray:
    """Unit ray per pixel from an intrinsic (model 0) parameter set: (H, W, 3) float64, optical frame."""
    iy, ix = np.indices((height, width), dtype=np.float64)
    x = (ix + 0.5 - p.mx) / p.fx
    y = (iy + 0.5 - p.my) / p.fy
    x = x - p.alpha * y
    r2 = x * x + y * y
    rad = 1 + r2 * (p.k1 + r2 * (p.k2 + r2 * p.k5))
    h = 2 * x * y
    dx = rad * x + p.k3 * h + p.k4 * (r2 + 2 * x * x)
    dy = rad * y + p.k3 * (r2 + 2 * y * y) + p.k4 * h
    v = np.stack([dx, dy, np.ones_like(dx)], axis=-1)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def project_bouguet(p: Bouguet, rays: np.ndarray) -> np.ndarray:
    """Pixel (OpenCV convention, integer centres) of rays (..., 3) through an inverse (model 1) set."""
    x = rays[..., 0] / rays[..., 2]
    y = rays[..., 1] / rays[..., 2]
    r2 = x * x + y * y
    rad = 1 + r2 * (p.k1 + r2 * (p.k2 + r2 * p.k5))
    h = 2 * x * y
    u = rad * x + p.k3 * h + p.k4 * (r2 + 2 * x * x)
    v = rad * y + p.k3 * (r2 + 2 * y * y) + p.k4 * h
    u = u + p.alpha * v
    return np.stack([u * p.fx + p.mx - 0.5, v * p.fy + p.my - 0.5], axis=-1)


def skew_error_px(p: Bouguet, height: int) -> float:
    """Largest pixel shift from dropping the skew term (at the top/bottom image rows)."""
    return abs(p.alpha) * p.fx * max(abs(p.my), abs(height - p.my)) / p.fy


def camera_model_from_bouguet(width: int, height: int, inverse: Bouguet, *, depth_scale: float = 0.001):
    """CameraModel (OpenCV pinhole + k1 k2 p1 p2 k3, radial depth) from the projection-direction set."""
    from scanmap.camera import CameraModel

    return CameraModel(width=int(width), height=int(height), fx=inverse.fx, fy=inverse.fy,
                       cx=inverse.mx - 0.5, cy=inverse.my - 0.5,
                       distortion=tuple(float(x) for x in inverse.opencv_distortion),
                       depth="radial", depth_scale=float(depth_scale), model="pinhole")


def unit_vectors(chunk_image: np.ndarray) -> np.ndarray:
    """Chunk 223 image (H, W, 3) float32 -> (H, W, 3) float64 unit rays (renormalised)."""
    v = np.asarray(chunk_image, np.float64)
    if v.ndim != 3 or v.shape[2] != 3:
        raise CalibrationError(f"unit vector chunk must be (H, W, 3), got {v.shape}")
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    if not np.all(np.isfinite(n)) or np.any(n < 1e-6):
        raise CalibrationError("unit vector chunk holds zero or non-finite vectors")
    return v / n


def camera_model_from_unit_vectors(rays: np.ndarray, *, depth_scale: float = 0.001):
    """Pinhole fit (no distortion) to chunk 223's per-pixel rays (H, W, 3) -> (CameraModel, rms px).

    Used only when a camera sends unit vectors but no inverse intrinsics; the residual says how much
    distortion the pinhole leaves out.
    """
    from scanmap.camera import CameraModel

    v = unit_vectors(rays)
    H, W = v.shape[:2]
    if np.any(v[..., 2] <= 1e-3):
        raise CalibrationError("unit vectors reach 90 degrees off axis: not a pinhole camera")
    iy, ix = np.indices((H, W), dtype=np.float64)
    xn, yn = (v[..., 0] / v[..., 2]).ravel(), (v[..., 1] / v[..., 2]).ravel()
    A = np.stack([xn, np.ones_like(xn)], -1)
    (fx, cx), *_ = np.linalg.lstsq(A, ix.ravel(), rcond=None)
    A = np.stack([yn, np.ones_like(yn)], -1)
    (fy, cy), *_ = np.linalg.lstsq(A, iy.ravel(), rcond=None)
    rms = float(np.sqrt(np.mean((fx * xn + cx - ix.ravel()) ** 2 + (fy * yn + cy - iy.ravel()) ** 2)))
    return CameraModel(width=W, height=H, fx=float(fx), fy=float(fy), cx=float(cx), cy=float(cy),
                       depth="radial", depth_scale=float(depth_scale)), rms
