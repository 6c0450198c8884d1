"""A simulated Watchman RF dongle on Lighthouse 2 (raw mode 1): a wired recording's sync and sweep words and IMU
samples re-encoded as the dongle's v2 sub-packets, sent over a lossy radio and written as a usbmon capture.

The payload layout is the one `devices.lighthouse.watchman`'s docstring and `reports.decode_lh2_words` document
(flags byte, a 13-byte IMU sample whose time holds bits 8..15 of the clock, channel bytes `ch << 4 | 1` and
little-endian uint32 words with 24-bit times); this encoder is written from that description, not from the
decoder. What the radio does, as the shared RF captures show it (`tracker-lh-move.pcap.gz`, 4 stations, the
busier one, and `tracker-gen2-buttons.pcap.gz`):

* USB polls the dongle every 2 ms; a transfer holds the packets that arrived since, one (report 0x23) or two
  (0x24). At most 67 packets reach the host in 100 ms (lh-move's most, near saturation): one every 1.5 ms.
* A packet's payload is at most 26 bytes: a light-only packet carries up to 6 words (lh-move: 5-6 when busy),
  one with an IMU sample 2 (12 bytes left: a channel byte and two words).
* IMU samples every 4 ms (250 Hz: a 1 kHz device's every fourth).
* Light waits in the tracker for a packet: lh-move's light reaches the host 0-47 ms after its time (median
  8 ms); older words are dropped here.
* Whole packets are lost in runs: lh-move's IMU stream misses samples 4.9 times a second, runs of 1 sample
  (73 of 113), 2 (22), 3 (8), 4 (2), 5 (3), 8 (3), 15 (1), 23 (1) x 4 ms. Runs start as a Poisson process at
  that rate, lengths drawn from those counts, every packet sent in a run lost.
* Outages (optional, `outages_per_s`): runs of 0.2-1.0 s with every packet lost (the device out of the dongle's
  range or shadowed by a body), longer than half a 24-bit turn of the clock (175 ms), which the shared captures
  do not hold: light sent before the next IMU sample after one is where the light's epoch can go wrong.
"""
from __future__ import annotations

import gzip
import json
import struct

import numpy as np

from watchman_lh1_synth import PcapWriter, handshake, subpacket

RAW1 = bytes.fromhex("ff8706010100020000")
TICK_HZ = 48e6
USB_POLL_S = 0.002
PACKET_S = 0.1 / 67
IMU_S = 0.004
MAX_AGE_S = 0.047
LOSS_RUNS_PER_S = 113 / 22.9
LOSS_RUN_SAMPLES = np.array([1] * 73 + [2] * 22 + [3] * 8 + [4] * 2 + [5] * 3 + [8] * 3 + [15, 23])
MAX_PAYLOAD = 26
OUTAGE_S = (0.2, 1.0)


def sync_word(t24: int, ootx: int, gen: int) -> int:
    """Bits 0, 1 clear; time24 in bits 2..25, ootx bit 26, gen bit 27."""
    return ((t24 & 0xFFFFFF) << 2) | ((ootx & 1) << 26) | ((gen & 1) << 27)


def sweep_word(t24: int, sensor: int, half_clock: int) -> int:
    """Bit 1 set; half_clock bit 2, time24 bits 3..26, sensor bits 27..31."""
    return 2 | ((half_clock & 1) << 2) | ((t24 & 0xFFFFFF) << 3) | ((sensor & 31) << 27)


def raw_sensor_ids(config: dict, index: np.ndarray) -> np.ndarray:
    """The ids on the wire of model sensors `index` (n,): the config's `lighthouse_config.channelMap` lists the
    raw id of each model point (a recording's lines carry the indices)."""
    cmap = (config.get("lighthouse_config") or {}).get("channelMap")
    return np.asarray(index, np.int64) if cmap is None else np.asarray(cmap, np.int64)[np.asarray(index, np.int64)]


def light_events(syncs, sweeps):
    """(ticks (n,), channel (n,), word (n,)) in time order. `syncs` (m,4): channel, ticks, ootx, gen; `sweeps`
    (k,4): channel, sensor, ticks, half_clock (ticks unwrapped 48 MHz)."""
    sy, sw = np.asarray(syncs, np.int64).reshape(-1, 4), np.asarray(sweeps, np.int64).reshape(-1, 4)
    words = [sync_word(int(t), int(o), int(g)) for _, t, o, g in sy] + \
            [sweep_word(int(t), int(s), int(h)) for _, s, t, h in sw]
    ticks = np.r_[sy[:, 1], sw[:, 2]]
    ch = np.r_[sy[:, 0], sw[:, 0]]
    o = np.argsort(ticks, kind="stable")
    return ticks[o], ch[o], np.asarray(words, np.int64)[o]


def light_bytes(channels, words, room: int) -> tuple[bytes, int]:
    """The longest run of the words (a channel byte before the first and at each change) in `room` bytes:
    (bytes, words used)."""
    out, last, n = b"", -1, 0
    for ch, w in zip(channels, words):
        part = (b"" if ch == last else bytes([(int(ch) << 4) | 1])) + struct.pack("<I", int(w))
        if len(out) + len(part) > room:
            break
        out, last, n = out + part, ch, n + 1
    return out, n


def loss_runs(t0: float, t1: float, rng, outages_per_s: float = 0.0) -> np.ndarray:
    """(n,2) start, end s of the radio's loss runs between t0 and t1, start-sorted; with `outages_per_s`, outages
    (OUTAGE_S long) among them, drawn after the short runs so that a seed's short runs stay as they were."""
    n = rng.poisson(LOSS_RUNS_PER_S * (t1 - t0))
    start = np.sort(rng.uniform(t0, t1, n))
    runs = np.column_stack([start, start + IMU_S * rng.choice(LOSS_RUN_SAMPLES, n)])
    if outages_per_s > 0:
        m = rng.poisson(outages_per_s * (t1 - t0))
        s = rng.uniform(t0, t1, m)
        runs = np.vstack([runs, np.column_stack([s, s + rng.uniform(*OUTAGE_S, m)])])
        runs = runs[np.argsort(runs[:, 0], kind="stable")]
        runs[:, 1] = np.maximum.accumulate(runs[:, 1])      # overlapping runs: lost until the last one ends
    return runs


def radio_packets(light, imu, rng, lose: bool = True, outages_per_s: float = 0.0):
    """[(send s, time32, payload)] of the device's packets, lost ones left out. `light` from `light_events`,
    `imu` (n,7): timecode ticks, acc x3, gyro x3 counts, 250 Hz. Times are device seconds (ticks / 48 MHz).
    Without `lose`, no packet is lost on the air (the tracker's queue still drops light it cannot send);
    `outages_per_s`: see `loss_runs`."""
    from watchman_lh1_synth import imu_payload
    lt, lch, lw = light
    t_imu = imu[:, 0] / TICK_HZ
    t = min(lt[0], imu[0, 0]) / TICK_HZ
    t_end = max(lt[-1], imu[-1, 0]) / TICK_HZ + 0.05
    runs = loss_runs(t, t_end, rng, outages_per_s) if lose else np.zeros((0, 2))
    out, i_l, i_i = [], 0, 0
    while t < t_end:
        while i_l < len(lt) and lt[i_l] / TICK_HZ < t - MAX_AGE_S:      # waited too long: dropped in the tracker
            i_l += 1
        n_l = int(np.searchsorted(lt, t * TICK_HZ, side="right")) - i_l
        have_imu = i_i < len(imu) and t_imu[i_i] <= t
        if not (n_l > 0 or have_imu):
            t += PACKET_S / 4
            continue
        flags, body, time32 = 0, b"", int(t * TICK_HZ)
        if have_imu:
            r = imu[i_i]
            flags, body, time32 = 0x80, imu_payload(int(r[0]), r[1:4], r[4:7])[1:], int(r[0])
            i_i += 1
        if n_l > 0:
            lb, k = light_bytes(lch[i_l:i_l + n_l], lw[i_l:i_l + n_l], MAX_PAYLOAD - 1 - len(body))
            if k:
                flags, body, i_l = flags | 0x10, body + lb, i_l + k
        j = np.searchsorted(runs[:, 0], t, side="right") - 1
        if not (j >= 0 and t < runs[j, 1]):
            out.append((t, time32, bytes([flags]) + body))
        t += PACKET_S
    return out


def usb_transfers(packets, rng):
    """[(host-side device s, report bytes)]: every 2 ms poll takes up to two of the packets sent before it."""
    out, k = [], 0
    poll = packets[0][0] + rng.uniform(0, USB_POLL_S) if packets else 0.0
    while k < len(packets):
        while packets[k][0] > poll:
            poll += USB_POLL_S
        take = 2 if k + 1 < len(packets) and packets[k + 1][0] <= poll else 1
        data = (b"\x24" if take == 2 else b"\x23") + b"".join(subpacket(tc, p) for _, tc, p in packets[k:k + take])
        out.append((poll + rng.uniform(5e-5, 3e-4), data))
        k += take
        poll += USB_POLL_S
    return out


def write_rf_lh2_capture(path, config: dict, syncs, sweeps, imu, t0_host: float, seed: int = 0,
                         imu_scales: tuple[int, int] | None = None, lose: bool = True,
                         outages_per_s: float = 0.0) -> dict:
    """Capture of a Watchman dongle in raw mode 1 (see the module's docstring). `syncs`, `sweeps` as
    `light_events` takes them, `imu` (n,7) at 250 Hz; host time = t0_host + ticks / 48 MHz + the radio's
    and USB's delays. `imu_scales`: (gyro, acc) range modes, answered as feature report 0x01. Returns counts
    of what was sent. `lose`, `outages_per_s`: see `radio_packets`."""
    rng = np.random.default_rng(seed)
    light = light_events(syncs, sweeps)
    packets = radio_packets(light, imu, rng, lose, outages_per_s)
    w = PcapWriter()
    t = t0_host + min(light[0][0], imu[0, 0]) / TICK_HZ - 1.0       # the handshake, 1 s before the data
    assert t >= 0, "host times before the epoch"
    handshake(w, config, t, RAW1, imu_scales)
    for tt, data in usb_transfers(packets, rng):
        w.interrupt(t0_host + tt, data)
    path.write_bytes(gzip.compress(w.bytes(), compresslevel=1))
    path.with_name(path.name + ".usbdevs").write_text("10462 8449 1 2 WM0\n")
    return {"packets": len(packets), "light_words": len(light[0]), "imu": len(imu)}


def calibration_with_poses(text: str, poses: dict[int, np.ndarray]) -> str:
    """A libsurvive config (`text`) as JSON with the stations' poses replaced: channel -> T_world_lh (4,4)."""
    from scipy.spatial.transform import Rotation
    from devices.lighthouse.basestation import parse_libsurvive_config
    cfg = parse_libsurvive_config(text)
    for k, v in cfg.items():
        if k.startswith("lighthouse") and isinstance(v, dict) and int(v.get("mode", -1)) in poses:
            T = poses[int(v["mode"])]
            x, y, z, qw = Rotation.from_matrix(T[:3, :3]).as_quat()
            v["pose"] = [str(a) for a in (*T[:3, 3], qw, x, y, z)]
    return json.dumps(cfg)


def _ticks(tab) -> np.ndarray:
    """A recording table's 32-bit timecodes unwrapped: the turn each is in follows from its line's host time."""
    tc = tab["timecode"].astype(np.int64)
    off = tab["t"] - tc / TICK_HZ
    return tc + (np.round((off - off[0]) / (2 ** 32 / TICK_HZ)).astype(np.int64) << 32)


def _on_imu_clock(tab, imu, within_s: float = 1.0) -> dict:
    """The rows of a recording table whose device clock runs with the IMU's (haagh's T20 logs 6 sweeps and a sync
    of an earlier clock, 45 s off, before its IMU starts): over RF both are one clock."""
    ref = np.median(imu["t"] - imu["timecode"] / TICK_HZ)
    off = tab["t"] - tab["timecode"] / TICK_HZ
    keep = np.abs((off - ref + 2 ** 31 / TICK_HZ) % (2 ** 32 / TICK_HZ) - 2 ** 31 / TICK_HZ) < within_s
    return {k: v[keep] for k, v in tab.items()}


def rf_capture_of(d, path, seed: int, host_offset: float, lose: bool = True, outages_per_s: float = 0.0) -> dict:
    """Device `d` (a `rec.RecDevice` with LH2 `Y`/`W` lines and 250 Hz or faster `i` lines) as an RF capture at
    `path` (write_rf_lh2_capture). Host clock = the recording's (its device clock mapped by the least line delay
    of the sweeps) + `host_offset`. Returns the counts, with `t_first` / `t_last` of the data in recording time."""
    Y, W, I = (_on_imu_clock(d.table(op), d.table("i")) for op in ("Y", "W", "i"))
    ty, tw, ti = _ticks(Y), _ticks(W), _ticks(I)
    t0 = float(np.min(W["t"] - tw / TICK_HZ))
    syncs = np.column_stack([Y["channel"], ty, Y["ootx"], Y["gen"]]).astype(np.int64)
    sweeps = np.column_stack([W["channel"], raw_sensor_ids(d.config, W["sensor"].astype(np.int64)), tw,
                              W["half_clock"]]).astype(np.int64)
    step = max(1, int(round(IMU_S * TICK_HZ / np.median(np.diff(ti)))))
    imu = np.column_stack([ti] + [I[k] for k in ("ax", "ay", "az", "gx", "gy", "gz")]).astype(np.int64)[::step]
    sc = d.table("IMU_SCALES")
    scales = (int(sc["gyro_scale_mode"][-1]), int(sc["acc_scale_mode"][-1])) if len(sc["t"]) else None
    info = write_rf_lh2_capture(path, d.config, syncs, sweeps, imu, t0 + host_offset, seed, scales, lose, outages_per_s)
    info.update(t_first=t0 + min(tw.min(), ti.min()) / TICK_HZ, t_last=t0 + max(tw.max(), ti.max()) / TICK_HZ)
    return info


def agreement(sol, ref_sol, max_gap: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """(position m, rotation rad) differences of `sol`'s valid poses from `ref_sol`'s valid ones interpolated at
    their times (only where two of those less than `max_gap` s apart bracket them)."""
    from scanmap.geometry import interpolate_poses, pose_error
    v = ref_sol.valid
    tr, Tr = ref_sol.t[v], ref_sol.T_world_obj[v]
    m = np.flatnonzero(sol.valid & (sol.t > tr[0]) & (sol.t < tr[-1]))
    k = np.searchsorted(tr, sol.t[m])
    m = m[tr[k] - tr[k - 1] < max_gap]
    return pose_error(interpolate_poses(tr, Tr, sol.t[m]), sol.T_world_obj[m])
