"""``scanmap lighthouse info|solve``: Lighthouse trackers over USB, captures and libsurvive recordings."""
from __future__ import annotations

import argparse
import json
import sys

HELP = "Lighthouse trackers without SteamVR: inspect devices/captures/recordings, solve poses"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="lh_command", metavar="SUBCOMMAND", required=True)
    p = sub.add_parser("info", help="devices, serials, sensors, base stations seen, calibration decoded")
    p.add_argument("source", nargs="?", default="usb",
                   help="usb[://SERIAL] (default: list USB devices), pcap://FILE, FILE.pcap.gz or FILE.rec.gz")
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    p.add_argument("--listen", type=float, default=1.0, help="seconds to read a live USB device (default 1)")
    p.add_argument("--merit", action="store_true", help="also solve the file and give each device's figure of "
                   "merit (share of time with a valid pose, residual, stations, jumps, verdict)")
    p.add_argument("--calibration", help="with --merit: libsurvive base-station .json (default: SOURCE.json)")
    p.set_defaults(_lh=_run_info)
    s = sub.add_parser("solve", help="solve poses into poses.csv (one file per device)")
    s.add_argument("source", help="FILE.rec.gz, pcap://FILE or FILE.pcap.gz")
    s.add_argument("--calibration", help="libsurvive base-station .json (default: SOURCE.json beside it)")
    s.add_argument("-o", "--output", required=True, help="poses.csv path; with several devices "
                   "poses_<serial>.csv files are written beside it")
    s.add_argument("--device", action="append", help="only this device (codename or serial); repeatable")
    s.add_argument("--frame", choices=("head", "imu", "trackref"), default="head",
                   help="device frame the poses describe (default head, libsurvive's)")
    s.add_argument("--cycle", type=float, help="solve window in seconds (default: one rotor turn)")
    s.add_argument("--imu", action="store_true", help="poses at the IMU rate: the gyro carries the orientation "
                   "and the accelerometer the position between optical fixes (default: one pose per optical cycle)")
    s.set_defaults(_lh=_run_solve)


def run(args: argparse.Namespace) -> int:
    return args._lh(args)


def _kind(source: str) -> tuple[str, str]:
    from pathlib import Path
    if source.startswith("pcap://"):
        return "pcap", source[len("pcap://"):].split("?", 1)[0]    # replay options (?pace=..) are for record
    if source == "usb" or source.startswith("usb://"):
        return "usb", source[len("usb://"):] if source.startswith("usb://") else ""
    name = Path(source).name
    if ".pcap" in name:
        return "pcap", source
    if ".rec" in name:
        return "rec", source
    from scanmap.errors import ScanmapError
    raise ScanmapError(f"unknown source {source!r}: expected usb[://SERIAL], pcap://FILE, FILE.pcap.gz or FILE.rec.gz")


def _sensors(cfg: dict) -> int:
    """Number of sensors a device config lists (0 when its lighthouse_config is malformed)."""
    lc = cfg.get("lighthouse_config")
    pts = lc.get("modelPoints") if isinstance(lc, dict) else None
    return len(pts) if isinstance(pts, list) else 0


class _Tally:
    """What a device's summary needs of the rows taken out of its stream, part by part (`DeviceStream.take_rows`):
    counts, the first and last IMU sample's time, the LH2 channels seen."""

    def __init__(self) -> None:
        self.n = {"imu": 0, "light_lh1": 0, "lh2_sweep": 0, "rf_packets": 0}
        self.t_imu: list[float] = []
        self.channels: set[int] = set()

    def take(self, d) -> "_Tally":
        rows = d.take_rows()
        for k in self.n:
            self.n[k] += len(rows[k])
        if rows["imu"]:
            self.t_imu = [self.t_imu[0] if self.t_imu else float(rows["imu"][0][0]), float(rows["imu"][-1][0])]
        self.channels.update(int(r[1]) for r in rows["lh2_sync"])
        return self


def _stream_summary(key, d, tally: _Tally | None = None) -> dict:
    tally = tally if tally is not None else _Tally()
    tally.take(d)
    n = tally.n
    span = tally.t_imu[1] - tally.t_imu[0] if n["imu"] > 1 else 0.0
    cfg = d.config or {}
    return {
        "device": d.name, "usb": list(key) if key else None, "product_id": f"0x{d.product_id:04x}",
        "serial": cfg.get("device_serial_number"), "model": cfg.get("model_number"),
        "sensors": _sensors(cfg),
        "reports": {(f"0x{k:02x}" if isinstance(k, int) else f"feature 0x{k[1]:02x}" if isinstance(k, tuple)
                     else str(k)): v for k, v in d.counts.items()
                    if not (isinstance(k, tuple) and isinstance(k[0], str) and k[0] != "feature")},
        # RF dongles: protocol switches seen and payloads skipped/cut short, by reason
        "rf": {"mode": d.rf_mode, "battery": d.battery,
               **{f"{k[0]}: {k[1]}": v for k, v in d.counts.items()
                  if isinstance(k, tuple) and isinstance(k[0], str) and k[0] != "feature"}} if n["rf_packets"] else None,
        "imu_samples": n["imu"], "imu_hz": round(n["imu"] / span, 1) if span > 0 else None,
        "lh1_pulses": n["light_lh1"], "lh2_sweeps": n["lh2_sweep"], "rf_packets": n["rf_packets"],
        "lh2_channels": sorted(tally.channels),
        "calibration": {int(ch): {k: (round(v, 6) if isinstance(v, float) else v) for k, v in f.fields.items()}
                        for ch, f in d.ootx_frames().items()},
        "errors": d.errors[:5],
    }


def _run_info(args) -> int:
    kind, target = _kind(args.source)
    out: dict = {"source": args.source}
    if kind == "usb":
        from devices.lighthouse import usb as lusb
        devs = lusb.find_devices()
        out["devices"] = [vars(lusb.describe(d)) for d in devs]
        if target or (devs and args.listen > 0):
            t = lusb.open_tracker(target or None)
            try:
                t.poll(args.listen)
            finally:
                t.close()
            out["streams"] = [_stream_summary(None, t.stream)]
    elif kind == "pcap":
        from devices.lighthouse.offline import PART_S
        from devices.lighthouse.pcap import iter_capture_parts
        tallies: dict = {}
        for cap in iter_capture_parts(target, PART_S):      # a part at a time: flat memory on long captures
            for k, d in cap.devices.items():
                tallies.setdefault(k, _Tally()).take(d)
        out.update(packets=cap.packets, duration_s=round(cap.duration, 3), warnings=cap.warnings,
                   streams=[_stream_summary(k, d, tallies[k]) for k, d in cap.devices.items()])
    else:
        from devices.lighthouse.rec import read_rec
        from devices.lighthouse.replay import ootx_from_recording
        rec = read_rec(target)
        devs = []
        for name, d in sorted(rec.devices.items()):
            if d.config is None and not any(op in d.events for op in ("B", "A", "i")):
                continue
            cfg = d.config or {}
            devs.append({"device": name, "serial": cfg.get("device_serial_number"),
                         "sensors": _sensors(cfg),
                         "events": {op: len(tab["t"]) for op, tab in d.events.items()}})
        out.update(lines=rec.lines, duration_s=round(rec.duration, 3), warnings=rec.warnings, devices=devs,
                   basestation_poses=sorted(rec.lh_poses),
                   calibration={int(ch): {k: (round(v, 6) if isinstance(v, float) else v)
                                          for k, v in f.fields.items()}
                                for ch, f in ootx_from_recording(rec).items()})
    if args.merit and kind != "usb":
        args.device = None
        out["merit"] = [m.to_dict() for m in _merits(args, target)]
    if args.json:
        print(json.dumps(out, indent=2, default=str))
    else:
        _print_info(out)
    return 0


def _print_info(out: dict) -> None:
    w = sys.stdout.write
    w(f"source: {out['source']}\n")
    for k in ("packets", "lines", "duration_s"):
        if k in out:
            w(f"{k}: {out[k]}\n")
    for m in out.get("warnings", []):
        w(f"warning: {m}\n")
    if "devices" in out and not out["devices"]:
        w("no devices\n")
    for d in out.get("devices", []):
        w("device: " + ", ".join(f"{k}={v}" for k, v in d.items()) + "\n")
    for s in out.get("streams", []):
        w(f"device {s['device']} ({s['product_id']}) serial {s['serial']} sensors {s['sensors']}: "
          f"IMU {s['imu_samples']} samples ({s['imu_hz']} Hz), bare light pulses {s['lh1_pulses']}, "
          f"LH2 sweeps {s['lh2_sweeps']} on channels {s['lh2_channels']}, RF packets {s['rf_packets']}\n")
        if s.get("rf"):
            w("  RF: " + ", ".join(f"{k}={v}" for k, v in s["rf"].items()) + "\n")
        for ch, c in s["calibration"].items():
            w(f"  base station ch{ch} id {c.get('id')}: " + _cal_line(c) + "\n")
        for e in s["errors"]:
            w(f"  error: {e}\n")
    if out.get("basestation_poses"):
        w("base-station poses in recording: " + ", ".join(out["basestation_poses"]) + "\n")
    for ch, c in out.get("calibration", {}).items():
        w(f"base station ch{ch} id {c.get('id')}: " + _cal_line(c) + "\n")
    if out.get("merit"):
        from devices.lighthouse.merit import FigureOfMerit, format_merit
        for m in out["merit"]:
            w(format_merit(FigureOfMerit(**m)) + "\n")


def _cal_line(c: dict) -> str:
    keys = ("phase", "tilt", "curve", "gibphase", "gibmag", "ogeephase", "ogeemag")
    return " ".join(f"{k}={c.get(k + '0', 0):+.6f}/{c.get(k + '1', 0):+.6f}" for k in keys)


class _Progress:
    """`progress` callback of offline.solve_file: one stderr line every few seconds with the time left."""

    def __init__(self, every_s: float = 3.0):
        import time
        self.every, self.last, self.clock = every_s, time.perf_counter(), time.perf_counter

    def __call__(self, device: str, done_s: float, total_s: float, wall_s: float) -> None:
        if self.clock() - self.last < self.every or done_s <= 0:
            return
        self.last = self.clock()
        left = wall_s * (total_s - done_s) / done_s
        print(f"{device}: {done_s:.1f} of {total_s:.1f} s solved ({done_s / total_s:.0%}), "
              f"about {left:.0f} s left", file=sys.stderr)


def _solve(args, target: str, sink):
    """Solve `target`, its devices' results handed to `sink` (offline.solve_file) as they are done."""
    from pathlib import Path

    from devices.lighthouse.offline import solve_file
    from scanmap.errors import warn
    res = solve_file(f"pcap://{target}" if _kind(args.source)[0] == "pcap" else target, args.calibration,
                     args.device, getattr(args, "frame", "head"), getattr(args, "cycle", None), progress=_Progress(),
                     sink=sink)
    for m in res.warnings:
        warn(f"{Path(target).name}: {m}")
    print(f"base-station poses: {res.station_source}", file=sys.stderr)
    return res


def _no_device(target: str):
    from scanmap.errors import ScanmapError
    return ScanmapError(f"no device with angles to solve in {target}")


def _merits(args, target: str) -> list:
    """Each device's figure of merit, its poses streamed through (not held: a long recording's)."""
    from devices.lighthouse.merit import MeritParts
    from devices.lighthouse.poseout import in_core
    parts: dict = {}

    def sink(ds, core):
        m, _ = parts.setdefault(ds.name, (MeritParts(), []))
        m.add(ds.sol, in_core(ds.sol.t, core), ds.t_span)
        parts[ds.name] = (m, ds.stations_seen)
    res = _solve(args, target, sink)
    if not parts:
        raise _no_device(target)
    return [m.figure(name, res.stations, seen) for name, (m, seen) in parts.items()]


def _run_solve(args) -> int:
    from pathlib import Path

    from devices.lighthouse.merit import format_merit
    from devices.lighthouse.poseout import DeviceWriter
    from scanmap.errors import ScanmapError, warn

    kind, target = _kind(args.source)
    if kind == "usb":
        raise ScanmapError("live USB solving runs through `scanmap record --tracker usb://`; "
                           "give a FILE.rec.gz or pcap://FILE here")
    out = Path(args.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    writers: dict[str, DeviceWriter] = {}

    def sink(ds, core):
        if ds.name not in writers:
            writers[ds.name] = DeviceWriter(ds.name, ds.serial, out, args.imu)
        writers[ds.name].add(ds, core)
    try:
        res = _solve(args, target, sink)
    except BaseException:
        for w in writers.values():
            w.abort()
        raise
    if not writers:
        raise _no_device(target)
    many = len(writers) > 1
    for w in writers.values():
        path = out if not many else out.with_name(f"{out.stem}_{w.serial or w.name}{out.suffix}")
        if w.no_imu:
            warn(f"{w.name}: no IMU samples; poses at the optical rate")
        fm = w.finish(path, res.stations)
        print(f"{w.name} ({w.serial or 'no serial'}): {fm.poses} poses, {fm.valid} valid, "
              f"median residual {fm.median_rms_mrad:.3f} mrad -> {path}", file=sys.stderr)
        print(format_merit(fm), file=sys.stderr)
        for line in w.fusion.lines():
            print(line, file=sys.stderr)
    print(f"solved {res.duration_s:.1f} s of data in {res.read_s + res.solve_s:.1f} s "
          f"(read {res.read_s:.1f} s, solve {res.solve_s:.1f} s)", file=sys.stderr)
    return 0
