"""Benchmark: a long recording (10+ minutes) solved in bounded time and memory, its quality steady over time.

Run: PYTHONPATH=. /work/main/.venv/bin/python bench/bench_lighthouse_long.py [--source haagh-tracking.rec.gz]
     [--minutes 10] [--out /tmp/scanmap-long.rec.gz] [--reuse] [--part-mb 32] [--whole] [--stream DIR]
The long recording is a shared libsurvive recording repeated back to back (each copy's line times and
48 MHz timecodes moved on by the copy's duration plus a 0.5 s gap; config lines once), so it holds real
light and IMU data. At each seam the devices jump back to where the copy starts (a tracking loss).
A `.pcap.gz` source (e.g. tracker-lh-move.pcap.gz) is repeated the same way, each copy's packet times moved on
(the device clocks inside the packets start again at each seam: a restart of the device's clock).
Printed: wall and CPU seconds of `solve_file` (read + solve + fusion) and their ratio to real time, the
process's peak resident memory (and at the end, beside the arrays the results hold) (the recording is read and solved in parts of --part-mb of text; --whole: as
one part, the way it was read before parts), the progress lines `lighthouse solve` shows, and per device and per
minute the share of the cycles with a valid pose and their median light residual (the solution's
quality must not drift: the first and last minute alike).
--stream DIR: the poses streamed out as `lighthouse solve` writes them (offline.solve_file's sink,
poseout.DeviceWriter: DIR/poses_<serial>.csv, segment by segment), not held; the per-minute figures from
what the figures of merit keep (poseout / merit.MeritParts).
"""
from __future__ import annotations

import argparse
import gzip
import resource
import sys
import time
from pathlib import Path

import numpy as np

from devices.lighthouse.offline import PART_BYTES as OFFLINE_PART_BYTES, solve_file
from devices.lighthouse.recformat import NUMERIC_OPS

GAP_S = 0.5


def _shift_line(parts: list[str], dt: float, dticks: int) -> str:
    parts[0] = f"{float(parts[0]) + dt:.6f}"
    cols = NUMERIC_OPS.get(parts[2])
    if cols and "timecode" in cols:
        k = 3 + cols.index("timecode")
        if k < len(parts):
            parts[k] = str((int(float(parts[k])) + dticks) % (1 << 32))
    return " ".join(parts)


def build_long(src: Path, out: Path, minutes: float) -> float:
    """Write `src` repeated to at least `minutes`; returns the duration in seconds."""
    lines = gzip.open(src, "rt", errors="replace").read().splitlines()
    data = [ln.split() for ln in lines]
    times = [float(p[0]) for p in data if len(p) >= 3 and p[0].replace(".", "", 1).isdigit()]
    span = max(times) - min(times) + GAP_S
    copies = int(np.ceil(minutes * 60 / span))
    with gzip.open(out, "wt", compresslevel=1) as f:
        for k in range(copies):
            dt, dticks = k * span, int(round(k * span * 48e6))
            for ln, p in zip(lines, data):
                if len(p) < 3 or not p[0].replace(".", "", 1).isdigit():
                    continue
                if k and (p[2] not in NUMERIC_OPS or p[2] in ("LH_POSE",)):
                    continue            # configs, options, logs, disconnects: once
                f.write((_shift_line(list(p), dt, dticks) if k else ln) + "\n")
    return copies * span


def build_long_pcap(src: Path, out: Path, minutes: float) -> float:
    """Write the usbmon capture `src` repeated to at least `minutes`; returns the duration in seconds."""
    import struct
    from devices.lighthouse.gzio import read_gzip_tolerant
    raw = read_gzip_tolerant(src)
    head, recs, pos = raw[:24], [], 24
    while pos + 16 <= len(raw):
        ts, frac, incl, orig = struct.unpack_from("<IIII", raw, pos)
        if pos + 16 + incl > len(raw):
            break
        t = ts + frac * 1e-6
        pos += 16 + incl
        if recs and abs(t - recs[0][0]) > 86400 * 7:
            continue            # trailing junk read as a record (iter_usbmon skips these too)
        recs.append((t, raw[pos - 8 - incl:pos]))
    span = recs[-1][0] - recs[0][0] + GAP_S
    copies = int(np.ceil(minutes * 60 / span))
    with gzip.open(out, "wb", compresslevel=1) as f:
        f.write(head)
        for k in range(copies):
            for t, rest in recs:
                us = int(round((t + k * span) * 1e6))
                f.write(struct.pack("<II", us // 1_000_000, us % 1_000_000) + rest)
    return copies * span


def per_minute(d) -> list[tuple[float, float]]:
    sol = d.sol
    t0 = sol.t.min()
    rows = []
    for m in range(int((sol.t.max() - t0) // 60) + 1):
        sel = (sol.t >= t0 + 60 * m) & (sol.t < t0 + 60 * (m + 1))
        ok = sel & sol.valid
        rows.append((ok.sum() / max(sel.sum(), 1), float(np.median(sol.rms_rad[ok])) * 1e3 if ok.any() else np.nan))
    return rows


def per_minute_kept(m) -> list[tuple[float, float]]:
    """Per minute of a streamed device, from its MeritParts (the valid cycles' times and residuals): the share of
    the minute with a valid pose (merit.covered_share, as the figure of merit counts it) and the median residual."""
    from devices.lighthouse.merit import MeritConfig, covered_share
    t, rms = np.concatenate(m.t), np.concatenate(m.rms)
    t0, t1 = m.span
    rows = []
    for k in range(int((t1 - t0) // 60) + 1):
        a, b = t0 + 60 * k, min(t0 + 60 * (k + 1), t1)
        sel = (t >= a) & (t < b)
        rows.append((covered_share(t[sel], (a, b), MeritConfig().cover_s),
                     float(np.median(rms[sel])) * 1e3 if sel.any() else np.nan))
    return rows


def _rss_now_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return float(line.split()[1]) / 1024
    return float("nan")


def _result_mb(res) -> float:
    """The arrays the devices' results hold (each counted once), MB."""
    seen, total = set(), 0

    def walk(x):
        nonlocal total
        if isinstance(x, np.ndarray):
            b = x if x.base is None else x.base
            if id(b) not in seen and isinstance(b, np.ndarray):
                seen.add(id(b))
                total += b.nbytes
        elif isinstance(x, (list, tuple)):
            for y in x:
                walk(y)
        elif hasattr(x, "__dict__"):
            for y in vars(x).values():
                walk(y)
    walk(res.devices)
    return total / 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(Path(__file__).resolve().parents[1].parent / "shared/data/lighthouse"))
    ap.add_argument("--source", default="haagh-tracking.rec.gz")
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--out", default="/tmp/scanmap-long.rec.gz")
    ap.add_argument("--reuse", action="store_true", help="solve --out as it is (built by an earlier run)")
    ap.add_argument("--part-mb", type=float, default=OFFLINE_PART_BYTES / 2 ** 20, help="text per part, MiB")
    ap.add_argument("--whole", action="store_true", help="read and solve the recording as one part")
    ap.add_argument("--stream", help="write the poses to this folder as they are solved (not held)")
    a = ap.parse_args()
    data = Path(a.data)
    if not data.is_dir():
        data = Path("/work/shared/data/lighthouse")
    src, out = data / a.source, Path(a.out)
    side = out.with_name(out.name + ".duration")
    pcap = ".pcap" in src.name
    if a.reuse and out.exists() and side.exists():
        dur = float(side.read_text())
    else:
        dur = (build_long_pcap if pcap else build_long)(src, out, a.minutes)
        side.write_text(f"{dur}\n")
    for side_ext in (".json", ".usbdevs"):
        if (data / (a.source + side_ext)).exists():
            out.with_name(out.name + side_ext).write_bytes((data / (a.source + side_ext)).read_bytes())
    print(f"{out}: {dur / 60:.1f} min, {out.stat().st_size / 1e6:.0f} MB gzip", flush=True)
    last = [0.0]

    def progress(dev, done, total, wall):
        if wall - last[0] >= 10:
            last[0] = wall
            print(f"  {dev}: {done:.0f}/{total:.0f} s, about {wall * (total - done) / max(done, 1e-9):.0f} s left", flush=True)

    w0, c0 = time.perf_counter(), time.process_time()
    part = 1 << 62 if a.whole else int(a.part_mb * 2 ** 20)
    writers, sink = {}, None
    if a.stream:
        from devices.lighthouse.poseout import DeviceWriter
        Path(a.stream).mkdir(parents=True, exist_ok=True)

        def sink(ds, core):
            if ds.name not in writers:
                writers[ds.name] = DeviceWriter(ds.name, ds.serial, Path(a.stream) / "poses.csv")
            writers[ds.name].add(ds, core)
    res = solve_file(f"pcap://{out}" if pcap else out, progress=progress, part_bytes=part, sink=sink)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"read {res.read_s:.1f} s, solve {res.solve_s:.1f} s; total wall {wall:.1f} s (x{dur / wall:.1f} real time), "
          f"CPU {cpu:.1f} s (x{dur / cpu:.1f}); peak RSS {rss:.0f} MB (at the end {_rss_now_mb():.0f} MB, the results "
          f"{_result_mb(res):.0f} MB); {len(res.warnings)} warnings")
    for name, w in writers.items():
        fm = w.finish(Path(a.stream) / f"poses_{w.serial or name}.csv", res.stations)
        rows = per_minute_kept(w.merit)
        print(f"  {name}: valid {fm.valid}/{fm.poses} over {fm.valid_share:.1%}, median {fm.median_rms_mrad:.3f} mrad, "
              f"{len(fm.jumps)} jumps, {fm.verdict}")
        print(f"  {name}: time with a valid pose per minute {' '.join(f'{v:.0%}' for v, _ in rows)}\n"
              f"  {name}: median rms mrad per minute {' '.join(f'{r:.2f}' for _, r in rows)}")
    for d in res.devices:
        rows = per_minute(d)
        share = " ".join(f"{v:.0%}" for v, _ in rows)
        rms = " ".join(f"{r:.2f}" for _, r in rows)
        print(f"  {d.name}: valid per minute {share}\n  {d.name}: median rms mrad per minute {rms}")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
