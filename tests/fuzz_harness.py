"""Fuzzing every parser (issue 19): mutations of real inputs, each case bounded in time and memory.

A case passes when the parser returns or raises the project's own ScanmapError; any other exception is
a bug that hypothesis shrinks to a small reproducer. CI runs a fixed, derandomised handful of cases per
parser; ``pytest --slow`` runs 10^4 per parser and writes the figures to ``$SCANMAP_FUZZ_REPORT``
(default ``fuzz-report.json`` in the working directory).
"""
from __future__ import annotations

import json
import os
import resource
import time
import tracemalloc
from collections import Counter, defaultdict
from contextlib import contextmanager

from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

from scanmap.errors import ScanmapError

SLOW = os.environ.get("SCANMAP_FUZZ_SLOW") == "1"
MAX_SECONDS = 2.0 if SLOW else 10.0      # CI shares its cores: the figure that counts is the --slow run's
MAX_BYTES = 500e6
SAFETY_NET_BYTES = 3e9                   # address space above the start: a regression is a MemoryError, not the OOM killer


def _rss_peak_available() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


# a case's memory: the growth of the process's peak resident set (Linux resets the peak through
# clear_refs), which counts C allocations (OpenCV, Open3D) too and costs nothing; tracemalloc where that
# is not available or SCANMAP_FUZZ_TRACEMALLOC=1 (it hooks every allocation: 3-4x on scipy's fits)
USE_RSS = os.environ.get("SCANMAP_FUZZ_TRACEMALLOC") != "1" and _rss_peak_available()


def _status_kb(*keys: str) -> list[int]:
    vals = dict.fromkeys(keys, 0)
    for line in open("/proc/self/status"):
        k = line.split(":", 1)[0]
        if k in vals:
            vals[k] = int(line.split()[1])
    return [vals[k] for k in keys]


class _Memory:
    """Peak bytes a block adds to the process (RSS growth) or allocates (tracemalloc)."""

    def start(self):
        if USE_RSS:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")                 # VmHWM := VmRSS
            self.rss0 = _status_kb("VmRSS")[0]
        else:
            tracemalloc.start()

    def stop(self) -> float:
        if USE_RSS:
            return max(0, _status_kb("VmHWM")[0] - self.rss0) * 1024.0
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        return float(peak)


def fuzz_settings(ci_examples: int = 40, slow_examples: int = 10_000):
    slow_examples = int(os.environ.get("SCANMAP_FUZZ_EXAMPLES", slow_examples))
    return settings(max_examples=slow_examples if SLOW else ci_examples, derandomize=True, deadline=None,
                    database=None, print_blob=True,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.filter_too_much])


STATS: dict[str, dict] = defaultdict(lambda: {"cases": 0, "clean": 0, "errors": Counter(), "max_s": 0.0,
                                              "max_mb": 0.0, "total_s": 0.0, "max_wall_s": 0.0,
                                              "max_traced_s": 0.0})


_WARM: set[str] = set()


def run_case(name: str, fn, *args):
    """Run ``fn(*args)``: a clean result or a ScanmapError passes; its time and memory are bounded (a
    case slow under tracemalloc is timed again without it)."""
    if name not in _WARM:
        _WARM.add(name)       # the first call imports scipy, OpenCV, ...: not the parser's own time
        try:
            fn(*args)
        except ScanmapError:
            pass
    mem = _Memory()
    mem.start()
    t0, c0 = time.perf_counter(), time.process_time()
    outcome = "clean"
    try:
        fn(*args)
    except ScanmapError as exc:
        outcome = type(exc).__name__
        assert "\n" not in str(exc).strip(), f"{name}: error message is not one line: {str(exc)[:200]!r}"
    except BaseException as exc:
        outcome = f"other {type(exc).__name__}"     # counted apart from the project's errors, then raised
        raise
    finally:
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        # the case's own time: wall-clock on a loaded machine counts other processes, CPU time counts
        # BLAS threads; the smaller of the two is what the parser itself cost
        dt = min(wall, cpu)
        peak = mem.stop()
        s = STATS[name]
        s["max_traced_s"] = max(s["max_traced_s"], dt)
        if not USE_RSS and dt > MAX_SECONDS / 4 and not outcome.startswith("other"):
            # tracemalloc hooks every allocation (3-4x on scipy's fits, measured): the time that counts
            # is the parser's own, so a slow case is timed again untraced
            dt = min(dt, _untraced_time(fn, args))
        s["cases"] += 1
        s["total_s"] += dt
        s["max_s"] = max(s["max_s"], dt)
        s["max_wall_s"] = max(s["max_wall_s"], wall)
        s["max_mb"] = max(s["max_mb"], peak / 1e6)
        if outcome == "clean":
            s["clean"] += 1
        else:
            s["errors"][outcome] += 1
        if SLOW and s["cases"] % 250 == 0:
            write_report()          # a campaign stopped early still leaves its figures
        if SLOW and dt > MAX_SECONDS / 2:
            _keep_slow_case(name, dt, args)
    assert dt <= MAX_SECONDS, f"{name}: one case took {dt:.2f} s (limit {MAX_SECONDS} s)"
    assert peak <= MAX_BYTES, f"{name}: one case took {peak / 1e6:.0f} MB (limit {MAX_BYTES / 1e6:.0f} MB)"


def _untraced_time(fn, args) -> float:
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        fn(*args)
    except ScanmapError:
        pass
    return min(time.perf_counter() - t0, time.process_time() - c0)


def _keep_slow_case(name: str, dt: float, args) -> None:
    """Pickle the arguments of a case that took over half the bound beside the report, so that a slow
    case seen once under load can be rerun alone (``pickle.load`` then ``fn(*args)``)."""
    import pickle

    d = os.path.join(os.path.dirname(os.path.abspath(os.environ.get("SCANMAP_FUZZ_REPORT", "fuzz-report.json"))),
                     "slow-cases")
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, f"{name.replace(' ', '_')}-{dt:.2f}s-{time.time():.0f}.pickle"), "wb") as f:
        pickle.dump(args, f)


def write_report(path: str | None = None) -> None:
    if not STATS:
        return
    path = path or os.environ.get("SCANMAP_FUZZ_REPORT", "fuzz-report.json")
    old = {}
    if os.path.exists(path):
        try:
            old = json.loads(open(path).read())
        except ValueError:
            old = {}
    for name, s in STATS.items():
        old[name] = {**s, "errors": dict(s["errors"]), "mean_s": s["total_s"] / max(1, s["cases"]),
                     "memory": "peak RSS growth" if USE_RSS else "tracemalloc peak"}
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        json.dump(old, f, indent=1, sort_keys=True)


@contextmanager
def address_space_cap(extra: float = SAFETY_NET_BYTES):
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    vm = 0
    for line in open("/proc/self/status"):
        if line.startswith("VmSize:"):
            vm = int(line.split()[1]) * 1024
    cap = int(vm + extra) if vm else soft
    if hard != resource.RLIM_INFINITY:
        cap = min(cap, hard)
    resource.setrlimit(resource.RLIMIT_AS, (cap, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


# ---- mutations of a seed input ----

TOKENS = [b"1e400", b"-1e400", b"nan", b"inf", b"-inf", b"9" * 5000, b"[" * 3000, b"{" * 3000, b"1e155",
          b"1e300", b"-0", b"0", b"-1", b"4294967295", b"18446744073709551616", b"\x00", b"\xff\xfe",
          b"\xc3\x28", b",", b";", b"\n", b"\r\n", b"\t", b" ", b'"', b"'", b"=", b"[", b"]", b"{}", b"[]",
          b"true", b"null", b"e", b".", b"#", b"\\", b"\x1f\x8b"]


@st.composite
def mutated(draw, seeds: list[bytes], max_ops: int = 8):
    """A seed (drawn from ``seeds``) with up to ``max_ops`` byte flips, token insertions or replacements,
    deletions, truncations and duplications."""
    data = bytearray(draw(st.sampled_from(seeds)))
    for _ in range(draw(st.integers(0, max_ops))):
        op = draw(st.integers(0, 6))
        pos = draw(st.integers(0, max(0, len(data))))
        if op == 0 and data:
            data[min(pos, len(data) - 1)] ^= 1 << draw(st.integers(0, 7))
        elif op == 1:
            data[pos:pos] = draw(st.sampled_from(TOKENS))
        elif op == 2:
            n = draw(st.integers(1, 64))
            data[pos:pos + n] = draw(st.sampled_from(TOKENS))
        elif op == 3:
            del data[pos:pos + draw(st.integers(1, 256))]
        elif op == 4:
            del data[pos:]
        elif op == 5:
            data[pos:pos] = data[pos:pos + draw(st.integers(1, 512))]
        elif op == 6 and data:
            data[min(pos, len(data) - 1)] = draw(st.integers(0, 255))
    return bytes(data)


# ---- structure-aware mutations of a JSON document: hostile values where the readers expect others ----

HOSTILE_VALUES = [None, True, False, 0, -1, 1, 2 ** 63, 10 ** 400, 1e300, -1e300, 1e-300, float("nan"),
                  float("inf"), "", "x", "/etc/passwd", "../../x", [], {}, [[]], {"a": 1}, [1e300, 1e300, 1e300],
                  [0, 0, 0], list(range(16)), "9" * 5000, [[[[[[[[]]]]]]]]]


def _json_slots(obj, out: list) -> list:
    """(container, key) of every value inside ``obj``."""
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, list) else ()
    for k, v in items:
        out.append((obj, k))
        _json_slots(v, out)
    return out


@st.composite
def json_mutated(draw, seed: bytes, max_ops: int = 4):
    """The JSON document ``seed`` with up to ``max_ops`` values replaced by hostile ones (wrong types,
    1e300, NaN, 400-digit integers, paths, empty containers) or keys deleted; encoded as JSON text
    (NaN and Infinity as Python writes them, which Python's reader accepts)."""
    import copy

    root = [json.loads(seed)]
    for _ in range(draw(st.integers(1, max_ops))):
        slots = _json_slots(root, [])
        container, key = draw(st.sampled_from(slots))
        if isinstance(container, dict) and draw(st.integers(0, 4)) == 0:
            del container[key]
        else:
            container[key] = copy.deepcopy(draw(st.sampled_from(HOSTILE_VALUES)))
    return json.dumps(root[0]).encode()


def file_mutation(name: str, seed: bytes, max_ops: int = 10):
    """Byte mutations of a file's seed; for a JSON file, structure-aware mutations half of the time."""
    byte_level = mutated([seed], max_ops=max_ops)
    if name.endswith(".json"):
        return st.one_of(byte_level, json_mutated(seed))
    return byte_level
