"""Helpers of the bad-input regression tests (issue 19): build hostile files, run the CLI on them."""
from __future__ import annotations

import resource
import tracemalloc
from contextlib import contextmanager

import numpy as np

from scanmap import geometry
from scanmap.camera import CameraModel
from scanmap.cli import main
from scanmap.session import SessionWriter

CAM = CameraModel(32, 24, 30.0, 30.0, 15.5, 11.5, depth="radial", depth_scale=0.001)
HUGE_INT = "9" * 5000          # past Python's int-to-str digit limit: json/tomllib raise ValueError
DEEP_JSON = "[" * 100_000 + "]" * 100_000   # RecursionError in json


def write_session(path, n_frames=3, n_poses=100):
    rng = np.random.default_rng(0)
    with SessionWriter(path, CAM, np.eye(4), "lighthouse", devices={"camera": {"kind": "test"}}) as w:
        t = np.linspace(0, 1.0, n_poses)
        T = geometry.make_T(np.eye(3)[None].repeat(len(t), 0), np.column_stack([t * 0.3, 0 * t, 1 + 0 * t]))
        w.add_poses(t, T, np.ones(len(t), bool))
        for i in range(n_frames):
            w.add_frame(0.1 + 0.2 * i, rng.integers(500, 3000, (24, 32)).astype(np.uint16),
                        rng.integers(0, 4000, (24, 32)).astype(np.uint16), np.zeros((24, 32), np.uint8))
    return path


def cli_error(capsys, argv, code=2) -> str:
    """Run the CLI, assert it exits with ``code`` and one ``error:`` line, no traceback; return stderr."""
    rc = main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert rc == code, err
    assert "Traceback" not in err
    assert any(line.startswith("error: ") for line in err.splitlines()), err
    return err


@contextmanager
def bounded_memory(peak_bytes: float = 500e6, safety_net_bytes: float = 2e9):
    """Assert that the block allocates at most ``peak_bytes`` on the Python/numpy heap (tracemalloc) and
    cap the address space ``safety_net_bytes`` above its current size, so that a regression is a
    MemoryError in the test and not the kernel's OOM killer taking a process of the machine."""
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    vm = _vm_size()
    if vm:
        cap = int(vm + safety_net_bytes)
        if hard != resource.RLIM_INFINITY:
            cap = min(cap, hard)
        resource.setrlimit(resource.RLIMIT_AS, (cap, hard))
    tracemalloc.start()
    try:
        yield
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))
    assert peak <= peak_bytes, f"peak allocation {peak / 1e6:.0f} MB > {peak_bytes / 1e6:.0f} MB"


def _vm_size() -> int:
    try:
        for line in open("/proc/self/status"):
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0
