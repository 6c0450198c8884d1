"""Issue 19: the CLI's last line of defence (an unexpected exception is one line and exit code 3)."""
from __future__ import annotations

import pytest

from scanmap import cli


def _boom(exc):
    def run(args):
        raise exc
    return run


@pytest.fixture
def failing_info(monkeypatch):
    import scanmap.commands.info as info

    def use(exc):
        monkeypatch.setattr(info, "run", _boom(exc))
    return use


def test_internal_error_is_one_line_and_exit_3(failing_info, capsys, tmp_path):
    failing_info(IndexError("index 5 is out of bounds\nfor axis 1"))
    assert cli.main(["info", str(tmp_path)]) == 3
    err = capsys.readouterr().err
    assert err.startswith("error: internal error: IndexError: index 5 is out of bounds for axis 1")
    assert "--debug" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_debug_shows_the_traceback(failing_info, tmp_path):
    failing_info(ZeroDivisionError("x"))
    with pytest.raises(ZeroDivisionError):
        cli.main(["--debug", "info", str(tmp_path)])


def test_memory_error_and_user_errors(failing_info, capsys, tmp_path):
    failing_info(MemoryError())
    assert cli.main(["info", str(tmp_path)]) == 3
    assert "out of memory" in capsys.readouterr().err
    from scanmap.errors import SessionError
    failing_info(SessionError("bad session"))
    assert cli.main(["info", str(tmp_path)]) == 2
    assert capsys.readouterr().err == "error: bad session\n"


def _raiser(*a, **k):
    raise RuntimeError("a bug\ndeep inside")


# every command group, with an unexpected exception raised from a function its real run() calls
_COMMANDS = [
    (["calibrate", "hand-eye", "samples.csv", "-o", "cal.json"], "scanmap.config", "load_config"),
    (["calibrate", "stations", "-o", "stations.csv"], "scanmap.config", "load_config"),
    (["calibrate", "camera-tracker", "session", "-o", "T.json"], "scanmap.config", "load_config"),
    (["demo", "-o", "demo"], "scanmap.config", "load_config"),
    (["evaluate", "result", "--truth", "truth"], "scanmap.config", "load_config"),
    (["probe", "pivot", "poses.csv", "-o", "tip.json"], "scanmap.config", "load_config"),
    (["probe", "points", "poses.csv", "--tip", "tip.json", "-o", "points.csv"], "scanmap.config", "load_config"),
    (["probe", "build", "points.csv", "-o", "out"], "scanmap.config", "load_config"),
    (["reconstruct", "session", "-o", "out"], "scanmap.config", "load_config"),
    (["simulate", "out"], "scanmap.config", "load_config"),
    (["stitch", "session", "-o", "out"], "scanmap.config", "load_config"),
    (["tracker-check", "poses.csv", "-o", "out"], "scanmap.config", "load_config"),
    (["info", "session"], "scanmap.session", "open_session"),
    (["import", "tum", "-o", "out"], "scanmap.session", "open_session"),
    (["record", "--camera", "sim://", "-o", "out"], "devices.cameras", "open_camera"),
    (["lighthouse", "info", "x.rec.gz"], "devices.lighthouse.rec", "read_rec"),
    (["lighthouse", "solve", "x.rec.gz", "-o", "out"], "devices.lighthouse.offline", "solve_file"),
]


def test_every_command_is_covered():
    names = {name for name, _ in cli._command_modules()}
    assert names == {argv[0] for argv, _, _ in _COMMANDS}


@pytest.mark.parametrize("argv, module, name", _COMMANDS, ids=[" ".join(c[0][:2]) for c in _COMMANDS])
def test_internal_error_in_every_command_is_one_line_and_exit_3(argv, module, name, monkeypatch, capsys, tmp_path):
    """issue 19: the last line of defence holds for each command group, not only where it was first tested."""
    import importlib

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(importlib.import_module(module), name, _raiser)
    assert cli.main(argv) == 3
    err = capsys.readouterr().err
    last = err.strip().splitlines()[-1]
    assert last.startswith("error: internal error: RuntimeError: a bug deep inside (rerun as scanmap --debug"), err
    assert "Traceback" not in err
