"""A device's solved poses written out as they come (`offline.solve_file`'s `sink`): the `poses.csv`,
`poses.quality.csv` and `poses.merit.json` of `scanmap lighthouse solve`, segment by segment, so a long
recording's poses are not held (an hour of a three-device recording held ~2 GB of results).

Rows go to hidden files beside the output while the recording is solved; `DeviceWriter.finish` renames
them into place (the final names depend on how many devices the file has), `abort` removes them.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .basestation import BaseStation
from .merit import FigureOfMerit, MeritConfig, MeritParts

QUALITY_HEADER = "t,rms_rad,sensors,measurements,stations,rejected"


def in_core(t: np.ndarray, core: tuple[float, float]) -> np.ndarray:
    """(n,) bool: the times `t` (n,) a segment owns (core[0] <= t < core[1])."""
    return (t >= core[0]) & (t < core[1])


def quality_rows(sol, keep: np.ndarray) -> str:
    """`poses.quality.csv` rows (no header) of the cycles of `sol` where `keep` (n,) bool."""
    return "".join(f"{t:.6f},{r:.6g},{s},{m},{k},{j}\n" for t, r, s, m, k, j in
                   zip(sol.t[keep], np.nan_to_num(sol.rms_rad[keep], nan=-1), sol.sensors[keep],
                       sol.measurements[keep], sol.stations[keep], sol.rejected[keep]))


class FusionSummary:
    """The fusion's figures over a device's segments (per segment: poses fused and its medians), for the terminal."""

    def __init__(self):
        self.gyro, self.accel, self.gyro_factor = [], [], 1.0

    def add(self, ds, keep: np.ndarray) -> None:
        sm, af = ds.smoothed, ds.accel
        if sm is not None and (sm.used & keep).any():
            u = sm.used & keep
            self.gyro.append((int(u.sum()), float(np.median(sm.moved_deg[u])), sm.consistency,
                              float(np.linalg.norm(sm.bias))))
            self.gyro_factor = sm.gyro_factor
        if af is not None and sm is not None and (af.used & keep).any():
            u = af.used & keep
            moved = np.linalg.norm(af.T_world_obj[u, :3, 3] - sm.T_world_obj[u, :3, 3], axis=1)
            self.accel.append((int(u.sum()), float(np.median(moved)), af.consistency, float(np.linalg.norm(af.bias)),
                               float(np.linalg.norm(af.gravity))))

    def lines(self) -> list[str]:
        """One line per fusion that ran; over several segments the medians are the segments' medians."""
        out = []
        med = lambda rows, k: float(np.median([r[k] for r in rows]))
        many = lambda rows: f" in {len(rows)} segments" if len(rows) > 1 else ""
        if self.gyro:
            g = self.gyro
            out.append(f"  fused with the gyro: {sum(r[0] for r in g)} poses{many(g)}, orientation moved by "
                       f"{med(g, 1):.2f} deg median ({med(g, 2):.2f} sigma), residual gyro bias {med(g, 3) * 1e3:.1f} "
                       "mrad/s" + (f", gyro range x{self.gyro_factor:g} (the light turns {self.gyro_factor:g} times "
                                   "as fast)" if self.gyro_factor != 1.0 else ""))
        if self.accel:
            a = self.accel
            out.append(f"  positions fused with the accelerometer: {sum(r[0] for r in a)} poses{many(a)}, moved by "
                       f"{med(a, 1) * 1e3:.2f} mm median ({med(a, 2):.2f} sigma), accelerometer bias {med(a, 3):.3f} "
                       f"m/s^2, gravity {med(a, 4):.3f} m/s^2")
        return out


class DeviceWriter:
    """One device's output files, written a segment at a time (`add`), put in place by `finish`."""

    def __init__(self, name: str, serial: str, out: Path, imu_rate: bool = False):
        from scanmap.session import POSES_HEADER
        self.name, self.serial, self.imu_rate = name, serial, imu_rate
        self.no_imu = False                 # --imu asked for, but a segment had no IMU samples
        self.merit, self.fusion, self.seen = MeritParts(), FusionSummary(), []
        tag = f".{out.name}.{serial or name}"
        self._tmp = (out.with_name(tag + ".poses.part"), out.with_name(tag + ".quality.part"))
        self._files = [p.open("w", encoding="utf-8") for p in self._tmp]
        self._files[0].write(POSES_HEADER + "\n")
        self._files[1].write(QUALITY_HEADER + "\n")

    def add(self, ds, core: tuple[float, float]) -> None:
        """The cycles of DeviceSolve `ds` inside `core` (and at --imu its IMU-rate poses there)."""
        from scanmap.session import format_pose_rows
        sol = ds.sol
        keep = in_core(sol.t, core)
        if self.imu_rate and ds.imu is not None:
            t, T, v = ds.imu_poses()
            m = in_core(t, core)
            self._files[0].write(format_pose_rows(t[m], T[m], v[m]))
        else:
            self.no_imu |= self.imu_rate
            self._files[0].write(format_pose_rows(sol.t[keep], sol.T_world_obj[keep], sol.valid[keep]))
        self._files[1].write(quality_rows(sol, keep))
        self.merit.add(sol, keep, ds.t_span)
        self.fusion.add(ds, keep)
        self.seen = ds.stations_seen

    def finish(self, path: Path, stations: list[BaseStation], cfg: MeritConfig | None = None) -> FigureOfMerit:
        """Close the files, move them to `path` (and its .quality.csv), write its .merit.json; the figure."""
        for f in self._files:
            f.close()
        self._tmp[0].replace(path)
        self._tmp[1].replace(path.with_suffix(".quality.csv"))
        fm = self.merit.figure(self.name, stations, self.seen, cfg)
        path.with_suffix(".merit.json").write_text(json.dumps(fm.to_dict(), indent=2, default=float))
        return fm

    def abort(self) -> None:
        for f, p in zip(self._files, self._tmp):
            f.close()
            p.unlink(missing_ok=True)
