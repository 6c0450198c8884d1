"""Batches on Dask (scanmap/batch.py): a 2-worker LocalCluster against the sequential run, a real
`dask scheduler` and `dask worker` on loopback, dead workers, fsspec URLs."""
import contextlib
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
    # threads for one session's independent stages: the single session takes one per core, a batch's
    # sessions one each (the cluster shares the cores out); the outputs do not depend on it
    rep["config"]["reconstruct"].pop("workers")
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


@contextlib.contextmanager
def _dask_processes(tmp_path: Path, *worker_args: str):
    """A real `dask scheduler` and one `dask worker` (one thread) on loopback; yields the address.
    Both are terminated (then killed) on the way out."""
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    # tests/ too: a task function of this module travels by reference (as test_batch.NAME)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "tests")]),
           "DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES": "1"}
    logs = tmp_path / "logs"
    logs.mkdir(exist_ok=True)
    procs = []
    try:
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port", str(port),
             "--no-dashboard"], cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
            stderr=open(logs / "scheduler.log", "w")))
        _wait_port(port, procs[0], 60)
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "dask", "worker", address, "--host", "127.0.0.1", "--nthreads", "1",
             "--no-dashboard", "--local-directory", str(tmp_path / "worker"), *worker_args],
            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=open(logs / "worker.log", "w")))
        yield address
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in reversed(procs):
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=10)


def test_real_scheduler_and_worker_on_loopback(sims, sequential, tmp_path, capsys):
    base, cfg = sims
    with _dask_processes(tmp_path, "--nworkers", "1") as address:
        out = tmp_path / "out"
        rc = main(["reconstruct", str(base / "cell31" / "session"), str(base / "cell33"), "-o", str(out),
                   "--scheduler", address, "--config", str(cfg), "--quiet"])
        err = capsys.readouterr().err
        assert rc == 0, err + (tmp_path / "logs" / "worker.log").read_text()[-3000:]
        summary = json.loads((out / "batch.json").read_text())
        assert summary["scheduler"] == address and summary["ok"] == 2 and summary["workers"] == 1
        for name in ("cell31", "cell33"):
            _assert_same_outputs(out / name, sequential[name])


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


def _threads_seen(source: str, out: str, progress) -> dict:
    import cv2

    from scanmap import threads

    return {"available": threads.available(), "opencv": cv2.getNumThreads(), "files": {}}


def test_each_task_gets_its_share_of_the_cores(tmp_path):
    """Two sessions side by side on a machine each get half of its cores (OpenCV's pool included):
    two processes each with a pool of every core oversubscribe it."""
    import cloudpickle

    from scanmap import batch

    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    jobs = [batch.Job(f"j{k}", str(tmp_path), str(tmp_path / f"j{k}")) for k in range(2)]
    with batch.dask_client(None, workers=2) as client:
        summary = batch.run_batch(client, jobs, _threads_seen)
    share = max(1, (os.cpu_count() or 1) // 2)
    for rec in summary["sessions"]:
        assert rec["figures"] == {"available": share, "opencv": share}, rec


def test_thread_shares_split_each_machine_among_its_workers():
    from types import SimpleNamespace

    from scanmap import batch

    workers = {"tcp://a:1": {"host": "a", "nthreads": 1}, "tcp://a:2": {"host": "a", "nthreads": 1},
               "tcp://b:1": {"host": "b", "nthreads": 2}, "tcp://c:1": {"host": "c", "nthreads": 4}}
    cores = {"tcp://a:1": 8, "tcp://a:2": 8, "tcp://b:1": 8, "tcp://c:1": 2}
    client = SimpleNamespace(run=lambda fn, on_error=None: cores,
                             scheduler_info=lambda n_workers=-1: {"workers": workers})
    assert batch.thread_shares(client) == {"tcp://a:1": 4, "tcp://a:2": 4, "tcp://b:1": 4, "tcp://c:1": 1}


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


def test_largest_session_goes_first(tmp_path):
    from scanmap import batch

    for name, size in (("small", 10), ("big", 3000), ("mid", 200), ("mid2", 200)):
        (tmp_path / name / "frames").mkdir(parents=True)
        (tmp_path / name / "frames" / "0.bin").write_bytes(b"x" * size)
    sources = [str(tmp_path / n) for n in ("small", "mid", "missing", "big", "mid2")]
    sources[1] = "file://" + sources[1]          # a URL is measured through fsspec
    jobs = batch.plan_jobs(sources, str(tmp_path / "out"))
    assert [j.name for j in batch.largest_first(jobs)] == ["big", "mid", "mid2", "small", "missing"]


def test_missing_dask_names_the_extra(monkeypatch, sims, tmp_path, capsys):
    base, cfg = sims
    monkeypatch.setitem(sys.modules, "distributed", None)   # import distributed -> ImportError
    rc = main(["reconstruct", str(base / "cell31"), str(base / "cell32"), "-o", str(tmp_path / "o"),
               "--config", str(cfg)])
    assert rc == 2
    assert "pip install scanmap[cluster]" in capsys.readouterr().err


# -------------------------------------------------------------------- a batch never waits forever

def _kills_its_worker(source: str, out: str, progress) -> dict:
    os._exit(1)


def test_a_batch_whose_workers_are_all_gone_reports_its_sessions_failed(tmp_path, monkeypatch):
    """A worker without a nanny dies with the first task: the scheduler is left with no worker, and the
    batch gives up on both sessions (the running one and the one never started) instead of waiting."""
    import cloudpickle
    import distributed

    from scanmap import batch

    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    monkeypatch.setattr(batch, "HEALTH_CHECK_S", 0.5)
    jobs = [batch.Job(n, str(tmp_path), str(tmp_path / n)) for n in ("first", "second")]
    with _dask_processes(tmp_path, "--no-nanny") as address, distributed.Client(address, timeout=30) as client:
        client.wait_for_workers(1, timeout=60)
        t = time.monotonic()
        summary = batch.run_batch(client, jobs, _kills_its_worker, worker_lost_s=2.0)
        assert time.monotonic() - t < 30
    assert summary["failed"] == 2 and summary["ok"] == 0
    for rec in summary["sessions"]:
        assert "has had no worker" in rec["error"] and "all workers gone" in rec["error"], rec


def test_two_quick_deaths_on_a_one_worker_cluster_end_the_batch(tmp_path, monkeypatch):
    """The task kills its worker at once, twice (the nanny restarts it in between): the session fails
    as "died twice", or, if the restarted worker never comes back, as "no worker"; either way the
    batch ends, and the other session still runs once a worker is there."""
    import cloudpickle

    from scanmap import batch

    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    monkeypatch.setattr(batch, "HEALTH_CHECK_S", 0.5)
    jobs = [batch.Job("dies", str(tmp_path), str(tmp_path / "dies")),
            batch.Job("plain", str(tmp_path), str(tmp_path / "plain"))]

    def work(source, out, progress):
        if Path(out).name == "dies":
            os._exit(1)
        return {"answer": 1, "files": {}}

    t = time.monotonic()
    with batch.dask_client(None, workers=1) as client:
        summary = batch.run_batch(client, jobs, work, worker_lost_s=20.0)
    assert time.monotonic() - t < 90
    recs = {r["name"]: r for r in summary["sessions"]}
    assert recs["dies"]["status"] == "failed"
    assert "died twice" in recs["dies"]["error"] or "no worker" in recs["dies"]["error"], recs["dies"]
    assert recs["plain"]["status"] == "ok" or "no worker" in recs["plain"]["error"], recs["plain"]


def test_a_batch_timeout_fails_the_unfinished_sessions(tmp_path, monkeypatch):
    from scanmap import batch

    monkeypatch.setattr(batch, "HEALTH_CHECK_S", 0.2)

    def work(source, out, progress):
        time.sleep(30 if Path(out).name == "slow" else 0)
        return {"files": {}}

    import cloudpickle

    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    jobs = [batch.Job(n, str(tmp_path), str(tmp_path / n)) for n in ("quick", "slow")]
    with batch.dask_client(None, workers=1) as client:
        summary = batch.run_batch(client, jobs, work, timeout_s=4.0)
    recs = {r["name"]: r for r in summary["sessions"]}
    assert recs["quick"]["status"] == "ok"
    assert recs["slow"]["status"] == "failed" and "batch's timeout of 4 s" in recs["slow"]["error"]
    assert summary["seconds"] < 20


# -------------------------------------------------------------------- paths given relative

def test_relative_paths_reach_the_tasks_absolute(sims, tmp_path, monkeypatch):
    """--calibration relative to the working directory, and a config file's paths relative to its own
    folder, are absolute in the config every task gets: a task run from another working directory
    (a remote worker's) still finds them."""
    from scanmap import batch

    base, cheap = sims
    cell = tmp_path / "cell"
    cell.mkdir()
    cal = {"T_base_vr": [[1, 0, 0, 0.5], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}
    (cell / "cal.json").write_text(json.dumps(cal))
    (cell / "cell.toml").write_text(cheap.read_text() + '\n[obstacles]\ncalibration = "cal.json"\n')
    sent = []

    @contextlib.contextmanager
    def no_cluster(*args):
        yield None

    def capture(client, jobs, work, **kw):
        sent.append((jobs, work))
        return {"sessions": [], "total": len(jobs), "ok": len(jobs), "failed": 0, "retried": 0, "seconds": 0.0,
                "workers": 1, "scheduler": "-"}

    monkeypatch.setattr(batch, "dask_client", no_cluster)
    monkeypatch.setattr(batch, "run_batch", capture)
    monkeypatch.chdir(tmp_path)
    sessions = [str(base / "cell31"), str(base / "cell32")]
    assert main(["reconstruct", *sessions, "-o", "out", "--config", "cell/cell.toml", "--quiet"]) == 0
    monkeypatch.chdir(cell)
    assert main(["reconstruct", *sessions, "-o", "out", "--config", str(cheap), "--calibration", "cal.json",
                 "--quiet"]) == 0
    for jobs, work in sent:
        cfg = work.keywords["cfg"]
        assert cfg.obstacles.calibration == str(cell / "cal.json")
        assert cfg.reconstruct.workers == 0          # each task: its worker's share of the cores (batch.thread_shares)
    # the task itself, from another working directory: the exports are in the robot base frame
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    jobs, work = sent[0]
    rec = batch.run_job(work, jobs[0])
    assert rec["status"] == "ok", rec["error"]
    rep = json.loads((Path(jobs[0].out) / "report.json").read_text())
    assert rep["obstacles"]["frame"] == "robot", rep["obstacles"]


# -------------------------------------------------------------------- s3:// on a real (moto) server

def test_a_batch_on_s3_against_a_moto_server(sims, tmp_path, monkeypatch, capsys):
    """Sessions and outputs at s3:// URLs, through s3fs, on moto's S3 server on loopback; the workers
    reach it the way a user points fsspec at an S3-compatible store: FSSPEC_S3_ENDPOINT_URL."""
    pytest.importorskip("moto.server")
    pytest.importorskip("s3fs")
    import fsspec.config

    base, cfg = sims
    port = _free_port()
    endpoint = f"http://127.0.0.1:{port}"
    server = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                              stdout=subprocess.DEVNULL, stderr=open(tmp_path / "moto.log", "w"))
    try:
        _wait_port(port, server, 60)
        for k, v in {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing",
                     "AWS_DEFAULT_REGION": "us-east-1", "FSSPEC_S3_ENDPOINT_URL": endpoint}.items():
            monkeypatch.setenv(k, v)                     # the workers: fsspec reads it when imported
        monkeypatch.setitem(fsspec.config.conf, "s3", {"endpoint_url": endpoint})   # this process
        fs = fsspec.filesystem("s3", skip_instance_cache=True)
        fs.mkdir("line")
        fs.put(str(base / "cell31" / "session") + "/", "line/cell31/session/", recursive=True)
        fs.put(str(base / "broken") + "/", "line/broken/", recursive=True)
        rc = main(["reconstruct", "s3://line/cell31/session", "s3://line/broken", "-o", "s3://line/out",
                   "--workers", "2", "--config", str(cfg), "--quiet"])
        assert rc == 1                                   # the broken session failed, the other did not
        fs.invalidate_cache()
        summary = json.loads(fs.cat("line/out/batch.json"))
        recs = {r["name"]: r for r in summary["sessions"]}
        assert recs["cell31"]["status"] == "ok", recs["cell31"]["error"]
        assert recs["broken"]["status"] == "failed" and "not valid JSON" in recs["broken"]["error"]
        assert recs["cell31"]["out"] == "s3://line/out/cell31"
        for name in ("map.ply", "camera_poses.txt", "obstacles.sdf", "report.json"):
            assert fs.isfile(f"line/out/cell31/{name}"), name
        rep = json.loads(fs.cat("line/out/cell31/report.json"))
        assert rep["map_points"] == recs["cell31"]["figures"]["map_points"] > 0
        assert 'href="cell31/report.json"' in fs.cat("line/out/index.html").decode()
    finally:
        server.terminate()
        try:
            server.wait(timeout=20)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait(timeout=10)
