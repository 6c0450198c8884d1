"""Inject Lighthouse-like faults into a real trajectory: the TUM slice's groundtruth.txt.

`inject(src, dst, plan)` writes a copy of the TUM folder `src` into `dst` (depth.txt, camera.json and the
faulted groundtruth.txt written; the image folders linked, never modified) and returns the fault times.
The untouched trajectory stays the reference. Faults (times relative to the first depth frame):
jumps (an offset for a stretch, then back), a hold (the position repeats while the orientation keeps
moving, as a tracker integrating its gyro does), and a loss (no samples) after which every pose carries
a switching bias (rotation about the camera's position when tracking comes back)."""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

SHARED_TUM = Path(__file__).resolve().parents[3] / "shared" / "data" / "tum_fr1_rpy"
if not SHARED_TUM.is_dir():
    SHARED_TUM = Path("/work/shared/data/tum_fr1_rpy")

DEFAULT_PLAN = {
    "jumps": [(0.9, 0.3, (0.012, -0.006, 0.004), 0.2), (3.1, 0.9, (-0.004, 0.009, -0.007), 0.1)],
    "hold": (2.1, 0.45),
    "loss": (4.5, 0.4, (0.010, 0.008, -0.006), 0.5),
}


def read_groundtruth(path: Path) -> np.ndarray:
    rows = [ln.split() for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    return np.array([[float(x) for x in r[:8]] for r in rows])


def _write_groundtruth(path: Path, a: np.ndarray) -> None:
    lines = ["# faulted copy of a TUM groundtruth (tests/tum_faults.py)", "# timestamp tx ty tz qx qy qz qw"]
    lines += [" ".join(f"{v:.6f}" if k else f"{v:.4f}" for k, v in enumerate(r)) for r in a]
    path.write_text("\n".join(lines) + "\n")


def inject(src: Path, dst: Path, plan: dict | None = None) -> dict:
    """Faulted copy of TUM folder src in dst; returns {"jump": [(t0, t1)], "hold": [(t0, t1)],
    "loss": [(t0, t1)], "biased_from": t} in absolute time stamps."""
    plan = DEFAULT_PLAN if plan is None else plan
    src, dst = Path(src), Path(dst)
    assert src.resolve() != dst.resolve()
    dst.mkdir(parents=True, exist_ok=True)
    for name in ("depth.txt", "camera.json", "gray.txt"):
        if (src / name).exists():
            shutil.copy(src / name, dst / name)
    for d in ("depth", "gray"):
        if (src / d).is_dir() and not (dst / d).exists():
            os.symlink((src / d).resolve(), dst / d)
    a = read_groundtruth(src / "groundtruth.txt")
    t0 = float(np.loadtxt(src / "depth.txt", usecols=0, comments="#")[0])
    t = a[:, 0]
    p, q = a[:, 1:4].copy(), a[:, 4:8].copy()
    R = Rotation.from_quat(q)
    out = {"jump": [], "hold": [], "loss": [], "biased_from": None}
    for start, dur, offset, deg in plan.get("jumps", []):
        m = (t >= t0 + start) & (t < t0 + start + dur)
        p[m] += offset
        R_off = Rotation.from_rotvec(np.radians(deg) * np.array([0.0, 0.0, 1.0]))
        R = Rotation.from_quat(np.where(m[:, None], (R_off * R).as_quat(), R.as_quat()))
        out["jump"].append((t0 + start, t0 + start + dur))
    if plan.get("hold"):
        start, dur = plan["hold"]
        m = np.flatnonzero((t >= t0 + start) & (t < t0 + start + dur))
        p[m] = p[m[0] - 1]                 # the position holds, the orientation goes on
        out["hold"].append((t0 + start, t0 + start + dur))
    keep = np.ones(len(t), bool)
    if plan.get("loss"):
        start, dur, offset, deg = plan["loss"]
        gone = (t >= t0 + start) & (t < t0 + start + dur)
        after = t >= t0 + start + dur
        pivot = p[np.flatnonzero(after)[0]]
        B = Rotation.from_rotvec(np.radians(deg) * np.array([0.3, -0.5, 0.81]) / np.linalg.norm([0.3, -0.5, 0.81]))
        p[after] = B.apply(p[after] - pivot) + pivot + offset
        R = Rotation.from_quat(np.where(after[:, None], (B * R).as_quat(), R.as_quat()))
        keep &= ~gone
        out["loss"].append((t0 + start, t0 + start + dur))
        out["biased_from"] = t0 + start + dur
    b = np.c_[t, p, R.as_quat()][keep]
    _write_groundtruth(dst / "groundtruth.txt", b)
    return out
