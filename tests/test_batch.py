"""Batches on Dask (scanmap/batch.py): a 2-worker LocalCluster against the sequential run, a real
`dask scheduler` and `dask worker` on loopback, dead workers, fsspec URLs."""
import json
import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from scanmap.cli import main

pytest.importorskip("distributed")

ROOT = Path(__file__).resolve().parents[1]
# cheap settings: the tests check the batch machinery, not the reconstruction's quality
CHEAP = """[reconstruct]
stitching = false
report = false
frame_step = 3
[registration]
enabled = false
[fusion]
voxel_size = 0.05
surface_projection = false
carve_max_frames = 0
"""
# byte for byte: everything up to the fused map. The obstacle files are compared by value, within
# 1 mm: Open3D's segment_plane (its least-squares refit) is not bit-reproducible from run to run even
# in one process on one thread, so a point at a wall's inlier threshold can flip (pipelines/obstacles)
IDENTICAL = ("map.ply", "camera_poses.txt")


@pytest.fixture(scope="module")
def sims(tmp_path_factory):
    """Three small simulated sessions (seeds not used elsewhere), a broken one and a cheap config."""
    base = tmp_path_factory.mktemp("batch")
    for seed in (31, 32, 33):
        assert main(["simulate", str(base / f"cell{seed}"), "--seed", str(seed), "--frames", "12", "--quiet"]) == 0
    bad = base / "broken"
    bad.mkdir()
    (bad / "session.json").write_text("{not json")
    cfg = base / "cheap.toml"
    cfg.write_text(CHEAP)
    return base, cfg


@pytest.fixture(scope="module")
def sequential(sims):
    """Each good session alone, in-process (the single-session path)."""
    base, cfg = sims
    outs = {}
    for seed in (31, 32, 33):
        out = base / f"seq{seed}"
        assert main(["reconstruct", str(base / f"cell{seed}" / "session"), "-o", str(out), "--quiet",
                     "--config", str(cfg)]) == 0
        outs[f"cell{seed}"] = out
    return outs


def _figures(report_json: Path) -> dict:
    rep = json.loads(report_json.read_text())
    rep.pop("timings_s")
    return rep


def _assert_same_outputs(a: Path, b: Path) -> None:
    for name in IDENTICAL:
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    ra, rb = _figures(a / "report.json"), _figures(b / "report.json")
    oa, ob = ra.pop("obstacles"), rb.pop("obstacles")
    assert ra == rb
    assert (oa["boxes"], oa["walls"]) == (ob["boxes"], ob["walls"])
    assert oa["floor_points"] == pytest.approx(ob["floor_points"], rel=0.01)   # the RANSAC planes again
    assert oa["box_volume_m3"] == pytest.approx(ob["box_volume_m3"], rel=0.03)
    ba, bb = (json.loads((d / "obstacles.json").read_text())["boxes"] for d in (a, b))
    assert [x["name"] for x in ba] == [x["name"] for x in bb]
    for x, y in zip(ba, bb):
        np.testing.assert_allclose(x["T_world_box"], y["T_world_box"], atol=1e-3)
        np.testing.assert_allclose(x["size"], y["size"], atol=1e-3)
    for name in ("obstacles.sdf", "obstacles.urdf", "obstacles.xml", "obstacles.scene"):
        assert (a / name).stat().st_size > 0 and abs((a / name).stat().st_size - (b / name).stat().st_size) < 64, name


def test_local_cluster_matches_the_sequential_run(sims, sequential, capsys):
    base, cfg = sims
    out = base / "cluster"
    # one session as a file:// URL: fsspec locations reach the workers like paths
    sources = [str(base / "cell31" / "session"), str(base / "broken"), f"file://{base / 'cell32'}",
               str(base / "cell33" / "session")]
    rc = main(["reconstruct", *sources, "-o", str(out), "--workers", "2", "--config", str(cfg)])
    err = capsys.readouterr().err
    assert rc == 1
    assert "error:" in err and "broken" in err and "not valid JSON" in err
    assert "1 of 4 sessions failed" in err
    # the batch's progress beside the running sessions' stages, and its time left once one is done
    assert re.search(r"^\[\d/4 done[^\]]*\] cell3\d: \w[\w ]* \d+/\d+", err, re.M), err
    assert re.search(r"^\[\d/4 done(, 1 failed)?, ~\d+:\d\d left\]", err, re.M), err
    summary = json.loads((out / "batch.json").read_text())
    assert (summary["total"], summary["ok"], summary["failed"], summary["workers"]) == (4, 3, 1, 2)
    by_name = {r["name"]: r for r in summary["sessions"]}
    assert [r["name"] for r in summary["sessions"]] == ["cell31", "broken", "cell32", "cell33"]
    assert by_name["broken"]["status"] == "failed" and "not valid JSON" in by_name["broken"]["error"]
    for name, seq in sequential.items():
        rec = by_name[name]
        assert rec["status"] == "ok" and rec["error"] is None and rec["attempts"] == 1
        assert rec["figures"]["map_points"] == json.loads((seq / "report.json").read_text())["map_points"]
        assert rec["worker"].startswith("tcp://127.0.0.1")
        _assert_same_outputs(out / name, seq)
    index = (out / "index.html").read_text()
    assert 'href="cell31/report.json"' in index and "not valid JSON" in index
    assert len({r["worker"] for r in summary["sessions"]}) == 2   # both workers took sessions


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_port(port: int, proc: subprocess.Popen, timeout: float) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        assert proc.poll() is None, "the dask scheduler exited"
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            return
        except OSError:
            time.sleep(0.3)
    raise AssertionError(f"no dask scheduler on port {port} after {timeout} s")


def test_real_scheduler_and_worker_on_loopback(sims, sequential, tmp_path, capsys):
    base, cfg = sims
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES": "1"}
    logs = tmp_path / "logs"
    logs.mkdir()
    procs = []
    try:
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port", str(port),
             "--no-dashboard"], cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
            stderr=open(logs / "scheduler.log", "w")))
        _wait_port(port, procs[0], 60)
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "dask", "worker", address, "--host", "127.0.0.1", "--nthreads", "1",
             "--nworkers", "1", "--no-dashboard", "--local-directory", str(tmp_path / "worker")],
            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=open(logs / "worker.log", "w")))
        out = tmp_path / "out"
        rc = main(["reconstruct", str(base / "cell31" / "session"), str(base / "cell33"), "-o", str(out),
                   "--scheduler", address, "--config", str(cfg), "--quiet"])
        err = capsys.readouterr().err
        assert rc == 0, err + (logs / "worker.log").read_text()[-3000:]
        summary = json.loads((out / "batch.json").read_text())
        assert summary["scheduler"] == address and summary["ok"] == 2 and summary["workers"] == 1
        for name in ("cell31", "cell33"):
            _assert_same_outputs(out / name, sequential[name])
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in reversed(procs):
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=10)


def test_unreachable_scheduler_is_a_clear_error(sims, tmp_path, capsys):
    base, cfg = sims
    port = _free_port()   # nothing listens there
    rc = main(["reconstruct", str(base / "cell31"), str(base / "cell32"), "-o", str(tmp_path / "o"),
               "--scheduler", f"tcp://127.0.0.1:{port}", "--config", str(cfg)])
    assert rc == 2
    assert f"cannot reach the Dask scheduler at tcp://127.0.0.1:{port}" in capsys.readouterr().err


# -------------------------------------------------------------------- dead workers (batch API directly)

def _die_once(source: str, out: str, progress) -> dict:
    """Kills its worker process the first time (a marker file remembers), then succeeds."""
    marker = Path(out) / "attempted"
    if not marker.exists():
        Path(out).mkdir(parents=True, exist_ok=True)
        marker.write_text("1")
        time.sleep(1.0)   # dies mid-task, as an OOM kill would: the client has gathered earlier results
        os._exit(1)
    progress("work", 1, 1)
    return {"answer": 42, "files": {}}


def _fails(source: str, out: str, progress) -> dict:
    from scanmap.errors import ScanmapError

    raise ScanmapError(f"{source} is not usable")


def test_dead_worker_is_retried_once_and_the_summary_says_so(tmp_path):
    import cloudpickle

    from scanmap import batch

    cloudpickle.register_pickle_by_value(sys.modules[__name__])   # the workers cannot import this test module
    jobs = [batch.Job("once", str(tmp_path), str(tmp_path / "once")),
            batch.Job("plain", str(tmp_path), str(tmp_path / "plain"))]
    works = {"once": _die_once, "plain": _fails}

    def work(source, out, progress):
        return works[Path(out).name](source, out, progress)

    done = []
    with batch.dask_client(None, workers=2) as client:
        summary = batch.run_batch(client, jobs, work, on_done=done.append)
    recs = {r["name"]: r for r in summary["sessions"]}
    assert recs["once"]["status"] == "ok" and recs["once"]["attempts"] == 2
    assert recs["once"]["figures"] == {"answer": 42}
    # an ordinary failure is not retried: it would fail the same way again
    assert recs["plain"]["status"] == "failed" and recs["plain"]["attempts"] == 1, summary
    assert recs["plain"]["error"] == f"{tmp_path} is not usable"
    assert summary["retried"] == 1 and summary["failed"] == 1 and len(done) == 2
    assert "retried: 2 attempts" in batch.index_html(summary, str(tmp_path))


def test_a_task_whose_workers_died_twice_is_a_failed_record():
    from distributed.scheduler import KilledWorker

    from scanmap import batch

    from types import SimpleNamespace

    exc = KilledWorker("scanmap-session-1", SimpleNamespace(address="tcp://127.0.0.1:1"), 1)
    rec = batch._failed_task(batch.Job("c", "/s/c", "/o/c"), exc)
    assert rec["status"] == "failed" and rec["attempts"] == 2 and "died twice" in rec["error"]


# -------------------------------------------------------------------- storage, naming, missing extra

def test_sessions_and_outputs_at_fsspec_urls(sims):
    """A remote session is staged in and its outputs uploaded (memory:// stands in for s3://)."""
    import fsspec

    from scanmap import batch
    from scanmap.commands.reconstruct import reconstruct_one
    from scanmap.config import load_config

    base, cfg = sims
    fs = fsspec.filesystem("memory")
    fs.put(str(base / "cell32" / "session") + "/", "/bucket/cell32/session/", recursive=True)
    job = batch.Job("cell32", "memory://bucket/cell32/session", "memory://bucket/out/cell32")

    def work(source, out, progress):
        return reconstruct_one(source, out, progress, cfg=load_config(cfg))

    rec = batch.run_job(work, job)
    assert rec["status"] == "ok", rec["error"]
    rep = json.loads(fs.cat("/bucket/out/cell32/report.json"))
    assert Path(rep["session"]).parent.name == "cell32"     # staged under its own name
    assert fs.isfile("/bucket/out/cell32/obstacles.sdf") and fs.isfile("/bucket/out/cell32/map.ply")
    missing = batch.run_job(work, batch.Job("gone", "memory://bucket/nothing", "memory://bucket/out/gone"))
    assert missing["status"] == "failed" and "memory://bucket/nothing does not exist" in missing["error"]
    batch.write_summary({"sessions": [rec], "total": 1, "ok": 1, "failed": 0, "retried": 0, "seconds": 1.0,
                         "workers": 1}, "memory://bucket/out")
    assert 'href="cell32/report.json"' in fs.cat("/bucket/out/index.html").decode()


def test_job_names_and_locations(tmp_path):
    from scanmap import batch

    jobs = batch.plan_jobs([str(tmp_path / "a" / "session"), str(tmp_path / "a"), "s3://bkt/line/c7/",
                            "rel/b"], "s3://bkt/out/")
    assert [j.name for j in jobs] == ["a", "a-2", "c7", "b"]
    assert jobs[2].out == "s3://bkt/out/c7" and jobs[3].source == str(Path("rel/b").resolve())
    one = batch.plan_jobs(["rel/b"], "out")
    assert one[0].out == str(Path("out").resolve())


def test_missing_dask_names_the_extra(monkeypatch, sims, tmp_path, capsys):
    base, cfg = sims
    monkeypatch.setitem(sys.modules, "distributed", None)   # import distributed -> ImportError
    rc = main(["reconstruct", str(base / "cell31"), str(base / "cell32"), "-o", str(tmp_path / "o"),
               "--config", str(cfg)])
    assert rc == 2
    assert "pip install scanmap[cluster]" in capsys.readouterr().err
