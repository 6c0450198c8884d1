"""The camera model of a session and the conversion of depth images to points.

Pixel ``(u, v)`` has its centre at integer coordinates; the optical frame has x right, y down and z
forward. ToF cameras measure ``radial`` depth (distance along the pixel's ray); RGB-D sensors such as
the PrimeSense store ``z`` depth. Both go through per-pixel ray directions computed once per model.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from functools import lru_cache

import numpy as np

from scanmap.errors import SessionError

DEPTH_KINDS = ("radial", "z")
MAX_SIDE = 1 << 15          # no depth sensor is wider; a bigger size is a corrupt file (and a huge ray table)


@dataclass(frozen=True)
class CameraModel:
    """Pinhole intrinsics with OpenCV distortion ``(k1, k2, p1, p2, k3)`` and the depth convention."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = field(default=(0.0, 0.0, 0.0, 0.0, 0.0))
    depth: str = "radial"
    depth_scale: float = 0.001
    model: str = "pinhole"

    def __post_init__(self) -> None:
        object.__setattr__(self, "distortion", tuple(float(d) for d in self.distortion))
        if self.model != "pinhole":
            raise SessionError(f"camera model {self.model!r} is not supported (only 'pinhole')")
        if self.depth not in DEPTH_KINDS:
            raise SessionError(f"camera depth {self.depth!r} must be 'radial' or 'z'")
        if not (0 < self.width <= MAX_SIDE and 0 < self.height <= MAX_SIDE):
            raise SessionError(f"camera size {self.width}x{self.height} must be positive and at most {MAX_SIDE} px a side")
        values = (self.fx, self.fy, self.cx, self.cy, self.depth_scale)
        if not all(np.isfinite(v) for v in values) or self.fx <= 0 or self.fy <= 0 or self.depth_scale <= 0:
            raise SessionError(f"camera intrinsics fx={self.fx} fy={self.fy} depth_scale={self.depth_scale} are invalid")
        if len(self.distortion) not in (4, 5, 8, 12, 14):
            raise SessionError(f"camera distortion has {len(self.distortion)} terms; OpenCV takes 4, 5, 8, 12 or 14")

    @property
    def K(self) -> np.ndarray:
        """The ``(3, 3)`` camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist(self) -> np.ndarray:
        return np.asarray(self.distortion, dtype=float)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["distortion"] = list(self.distortion)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "CameraModel":
        """Read the ``camera`` object of ``session.json``; unknown keys are ignored."""
        try:
            return cls(
                width=int(d["width"]), height=int(d["height"]),
                fx=float(d["fx"]), fy=float(d["fy"]), cx=float(d["cx"]), cy=float(d["cy"]),
                distortion=tuple(d.get("distortion", (0.0,) * 5)),
                depth=str(d.get("depth", "radial")), depth_scale=float(d.get("depth_scale", 0.001)),
                model=str(d.get("model", "pinhole")),
            )
        except KeyError as exc:
            raise SessionError(f"camera is missing the field {exc.args[0]!r}") from None
        except (TypeError, ValueError, OverflowError) as exc:
            raise SessionError(f"camera has a bad value: {str(exc)[:120]}") from None


@lru_cache(maxsize=16)
def _rays(camera: CameraModel) -> np.ndarray:
    v, u = np.mgrid[0 : camera.height, 0 : camera.width].astype(np.float64)
    uv = np.stack([u.ravel(), v.ravel()], axis=-1)
    if np.any(camera.dist != 0):
        import cv2

        xy = cv2.undistortPoints(uv.reshape(-1, 1, 2), camera.K, camera.dist,
                                 criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10))
        xy = xy.reshape(-1, 2)
    else:
        xy = (uv - (camera.cx, camera.cy)) / (camera.fx, camera.fy)
    rays = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
    if camera.depth == "radial":
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    rays = rays.reshape(camera.height, camera.width, 3)
    rays.setflags(write=False)
    return rays


def ray_directions(camera: CameraModel) -> np.ndarray:
    """Per-pixel rays ``(H, W, 3)`` with distortion removed: unit vectors for radial depth, ``z = 1``
    vectors for z-depth, so that ``depth * ray`` is the point in the optical frame either way."""
    return _rays(camera)


def pixel_pitch(camera: CameraModel) -> float:
    """Median angle (rad) between the rays of horizontally neighbouring pixels: one pixel's footprint
    at range r is r * pixel_pitch."""
    R = ray_directions(camera)
    R = R / np.linalg.norm(R, axis=-1, keepdims=True)
    cos = np.clip(np.einsum("hwc,hwc->hw", R[:, 1:], R[:, :-1]), -1.0, 1.0)
    return float(np.median(np.arccos(cos)))


def depth_to_points(depth_m: np.ndarray, camera: CameraModel,
                    mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Points ``(n, 3)`` in the optical frame of the valid pixels of ``depth_m (H, W)`` (metres), and
    their flat pixel indices ``(n,)``. Depth <= 0 or non-finite is invalid; ``mask (H, W)`` narrows further."""
    depth_m = np.asarray(depth_m)
    if depth_m.shape != (camera.height, camera.width):
        raise SessionError(f"depth image is {depth_m.shape[1]}x{depth_m.shape[0]}, camera is {camera.width}x{camera.height}")
    valid = np.isfinite(depth_m) & (depth_m > 0)
    if mask is not None:
        valid &= mask
    idx = np.flatnonzero(valid)
    d = depth_m.reshape(-1)[idx].astype(np.float64)
    return ray_directions(camera).reshape(-1, 3)[idx] * d[:, None], idx


def project_points(camera: CameraModel, p_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates ``(n, 2)`` of optical-frame points ``(n, 3)`` with distortion, and whether
    each point lies in front of the camera ``(n,)``."""
    p = np.asarray(p_camera, dtype=float).reshape(-1, 3)
    in_front = p[:, 2] > 1e-9
    z = np.where(in_front, p[:, 2], 1.0)
    xy = p[:, :2] / z[:, None]
    k = np.zeros(5)
    k[: min(5, len(camera.dist))] = camera.dist[:5]
    k1, k2, p1, p2, k3 = k
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    uv = np.stack([camera.fx * xd + camera.cx, camera.fy * yd + camera.cy], axis=-1)
    return uv, in_front


def radial_to_z(depth_m: np.ndarray, camera: CameraModel) -> np.ndarray:
    """Convert a radial depth image ``(H, W)`` to z-depth (``camera.depth`` must be 'radial')."""
    if camera.depth != "radial":
        raise SessionError("radial_to_z needs a camera with radial depth")
    return depth_m * ray_directions(camera)[..., 2]


def z_to_radial(depth_m: np.ndarray, camera: CameraModel) -> np.ndarray:
    """Convert a z-depth image ``(H, W)`` to radial depth (``camera.depth`` must be 'z')."""
    if camera.depth != "z":
        raise SessionError("z_to_radial needs a camera with z depth")
    return depth_m * np.linalg.norm(ray_directions(camera), axis=-1)


def fit_ray_table(xyz: np.ndarray, radial: np.ndarray, valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel unit rays ``(H, W, 3)`` and the ray origin ``(3,)`` from a camera's own point cloud.

    ToF cameras such as ifm's report XYZ ``(H, W, 3)`` in their housing frame, whose origin is a few
    millimetres from the optical centre, beside the radial distance ``(H, W)`` measured from that centre.
    The origin ``t`` is the point from which every pixel's distance equals its radial value
    (``|xyz - t| = radial``, solved by Gauss-Newton); the rays are then ``(xyz - t) / radial``. Pixels
    without a measurement get NaN rays.
    """
    xyz = np.asarray(xyz, dtype=float)
    r = np.asarray(radial, dtype=float)
    ok = np.isfinite(r) & (r > 0) & np.all(np.isfinite(xyz), axis=-1)
    if valid is not None:
        ok &= valid
    P, d = xyz[ok], r[ok]
    if len(d) < 10:
        raise ValueError(f"fit_ray_table needs at least 10 valid pixels, got {len(d)}")
    t = np.zeros(3)
    for _ in range(20):
        diff = P - t
        n = np.linalg.norm(diff, axis=1)
        res = n - d
        J = -diff / n[:, None]
        step = np.linalg.lstsq(J, -res, rcond=None)[0]
        t += step
        if np.linalg.norm(step) < 1e-9:
            break
    rays = np.full(xyz.shape, np.nan)
    rays[ok] = (P - t) / d[:, None]
    return rays, t
