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
