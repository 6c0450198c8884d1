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


def _stream_summary(key, d) -> dict:
    import numpy as np
    imu = d.imu_array()
    span = float(imu[-1, 0] - imu[0, 0]) if len(imu) > 1 else 0.0
    cfg = d.config or {}
    sync = np.asarray(d.lh2_sync).reshape(-1, 5)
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
                  if isinstance(k, tuple) and isinstance(k[0], str) and k[0] != "feature"}} if d.rf_packets else None,
        "imu_samples": len(imu), "imu_hz": round(len(imu) / span, 1) if span > 0 else None,
        "lh1_pulses": len(d.light_lh1), "lh2_sweeps": len(d.lh2_sweep), "rf_packets": len(d.rf_packets),
        "lh2_channels": sorted(int(c) for c in np.unique(sync[:, 1])) if len(sync) else [],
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
        from devices.lighthouse.pcap import replay_pcap
        cap = replay_pcap(target)
        out.update(packets=cap.packets, duration_s=round(cap.duration, 3), warnings=cap.warnings,
                   streams=[_stream_summary(k, d) for k, d in cap.devices.items()])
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
          f"IMU {s['imu_samples']} samples ({s['imu_hz']} Hz), LH1 pulses {s['lh1_pulses']}, "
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


def _cal_line(c: dict) -> str:
    keys = ("phase", "tilt", "curve", "gibphase", "gibmag", "ogeephase", "ogeemag")
    return " ".join(f"{k}={c.get(k + '0', 0):+.6f}/{c.get(k + '1', 0):+.6f}" for k in keys)


def _run_solve(args) -> int:
    from pathlib import Path

    import numpy as np

    from devices.lighthouse.basestation import load_basestations
    from devices.lighthouse.solver import SolverConfig
    from scanmap.errors import ScanmapError, warn
    from scanmap.session import PoseStream, write_poses_csv

    kind, target = _kind(args.source)
    if kind == "usb":
        raise ScanmapError("live USB solving runs through `scanmap record --tracker usb://`; "
                           "give a FILE.rec.gz or pcap://FILE here")
    calib_path = Path(args.calibration) if args.calibration else Path(target + ".json")
    if not calib_path.exists():
        raise ScanmapError(f"base-station calibration not found: {calib_path} (give --calibration FILE.json)")
    stations = load_basestations(calib_path)
    results = []
    if kind == "rec":
        from devices.lighthouse.rec import read_rec
        from devices.lighthouse.replay import solve_recording_device, stations_for_recording
        rec = read_rec(target)
        for m in rec.warnings:
            warn(f"{Path(target).name}: {m}")
        stations, src = stations_for_recording(rec, stations)
        print(f"base-station poses: {src}", file=sys.stderr)
        names = [n for n, d in sorted(rec.devices.items()) if d.config is not None and (d.count("B") or d.count("A"))]
        for name in names:
            serial = str(rec.devices[name].config.get("device_serial_number", "") or "")
            if args.device and name not in args.device and serial not in args.device:
                continue
            cfg = SolverConfig(cycle_s=args.cycle or (0.02 if all(b.gen == 2 for b in stations) else 1 / 30))
            obj, sol = solve_recording_device(rec, name, stations, cfg, args.frame)
            results.append((name, serial, sol))
    else:
        from devices.lighthouse.pcap import replay_pcap
        from devices.lighthouse.replay import solve_stream
        cap = replay_pcap(target)
        for m in cap.warnings:
            warn(f"{Path(target).name}: {m}")
        for d in cap.devices.values():
            serial = str((d.config or {}).get("device_serial_number", "") or "")
            if args.device and d.name not in args.device and serial not in args.device:
                continue
            if d.config is None or not d.lh2_sweep:
                warn(f"{d.name}: no device config or no LH2 raw sweeps in the capture; skipped "
                     "(LH1 pulses, and RF-dongle payloads outside raw mode 1, are not solved from captures)")
                continue
            obj, sol = solve_stream(d, stations, SolverConfig(cycle_s=args.cycle or 0.02), args.frame)
            results.append((d.name, serial, sol))
    if not results:
        raise ScanmapError(f"no device with angles to solve in {target}")
    out = Path(args.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    for name, serial, sol in results:
        path = out if len(results) == 1 else out.with_name(f"{out.stem}_{serial or name}{out.suffix}")
        write_poses_csv(path, PoseStream(sol.t, sol.T_world_obj, sol.valid))
        q = path.with_suffix(".quality.csv")
        rows = "".join(f"{t:.6f},{r:.6g},{s},{m},{k},{j}\n" for t, r, s, m, k, j in
                       zip(sol.t, np.nan_to_num(sol.rms_rad, nan=-1), sol.sensors, sol.measurements,
                           sol.stations, sol.rejected))
        q.write_text("t,rms_rad,sensors,measurements,stations,rejected\n" + rows)
        print(f"{name} ({serial or 'no serial'}): {len(sol)} poses, {int(sol.valid.sum())} valid, "
              f"median residual {np.nanmedian(sol.rms_rad) * 1e3 if len(sol) else float('nan'):.3f} mrad "
              f"-> {path}", file=sys.stderr)
    return 0
