"""Helpers of the bad-input regression tests (issue 19): build hostile files, run the CLI on them."""
from __future__ import annotations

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
