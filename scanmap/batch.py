"""Batches of sessions on a Dask distributed cluster: one task per session, locally or on a scheduler.

The engine is generic: it runs ``work(source, out, progress) -> dict`` (the CLI composes the
reconstruction into it) for every :class:`Job`, on a ``distributed.Client`` that is either connected
to a scheduler (``tcp://HOST:8786``) or to a ``LocalCluster`` of processes with one thread each, so
there is one code path for one machine and for many. :func:`run_job` is the task itself and is also
what a single session runs in-process, without a cluster.

Sessions and outputs are plain paths on a filesystem the workers share, or fsspec URLs
(``file://``, ``s3://``, ... with the filesystem's package installed on the workers): a remote
session is copied to a temporary folder on the worker, and its outputs written there and uploaded.

Failures: a session that fails is a record with its error (the batch goes on); an exception that
escapes a task (an upload that failed) is retried once (Dask ``retries``); a worker that dies while
running a task has it rescheduled once (``distributed.scheduler.allowed-failures = 1`` on the local
cluster) and the record counts its attempts. Library code: nothing here prints; the caller gets
``on_progress`` and ``on_done`` callbacks.
"""
from __future__ import annotations

import contextlib
import html
import json
import logging
import os
import posixpath
import shutil
import tempfile
import time
import traceback
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

from scanmap.errors import ScanmapError
from scanmap.threads import set_share

Progress = Callable[[str, int, int], None]
Work = Callable[[str, str, Progress], dict]

EXTRA = "cluster"                       # pip install scanmap[cluster]
PROGRESS_INTERVAL_S = 0.5               # a worker sends a session's stage progress at most this often
CONNECT_TIMEOUT_S = 30.0
WORKER_WAIT_S = 120.0                   # a scheduler with no worker joining by then is an error, not a hang
WORKER_LOST_S = 120.0                   # a batch whose scheduler has had no worker this long gives up
HEALTH_CHECK_S = 5.0                    # the batch checks its cluster's health when no task finished this long


@dataclass(frozen=True)
class Job:
    """One session of a batch: ``name`` is unique in the batch (its sub-folder and its key)."""
    name: str
    source: str                         # session folder: absolute path or fsspec URL
    out: str                            # its output folder: absolute path or fsspec URL


# ------------------------------------------------------------------------------------------- storage

def is_url(location: str) -> bool:
    """True for an fsspec URL (``proto://...`` or chained ``a::b://...``), False for a plain path."""
    return "://" in location or "::" in location


def _fs(url: str):
    """(filesystem, path, is_local) of an fsspec URL."""
    try:
        import fsspec
        from fsspec.implementations.local import LocalFileSystem
    except ImportError as exc:
        raise ScanmapError(f"URL {url} needs fsspec: pip install scanmap[{EXTRA}]") from exc
    try:
        fs, path = fsspec.core.url_to_fs(url)
    except (ImportError, ValueError) as exc:   # an unknown protocol, or its package missing
        raise ScanmapError(f"cannot open {url}: {exc}") from exc
    return fs, path, isinstance(fs, LocalFileSystem)


def join(location: str, name: str) -> str:
    """``location/name`` for a path or a URL."""
    return location.rstrip("/") + "/" + name if is_url(location) else str(Path(location) / name)


def session_name(location: str) -> str:
    """A session's name from its location: its folder, or the folder above a ``session`` folder."""
    parts = [p for p in (location.split("://", 1)[-1] if is_url(location) else str(Path(location).resolve()))
             .replace("\\", "/").split("/") if p]
    if len(parts) >= 2 and parts[-1] == "session":
        return parts[-2]
    return parts[-1] if parts else "session"


def location(path_or_url: str) -> str:
    """A URL as it is, a path made absolute (the workers have another working directory)."""
    return path_or_url if is_url(path_or_url) else str(Path(path_or_url).resolve())


def plan_jobs(sources: list[str], out: str) -> list[Job]:
    """One job per session; a single session writes into ``out`` itself, several into ``out/NAME``
    (names made unique with ``-2``, ``-3``)."""
    sources, out = [location(s) for s in sources], location(out)
    if len(sources) == 1:
        return [Job(session_name(sources[0]), sources[0], out)]
    jobs, names = [], set()
    for s in sources:
        base = name = session_name(s)
        k = 1
        while name in names:
            k += 1
            name = f"{base}-{k}"
        names.add(name)
        jobs.append(Job(name, s, join(out, name)))
    return jobs


@contextlib.contextmanager
def _local_input(source: str) -> Iterator[str]:
    """A local folder holding the session at ``source`` (downloaded to a temporary folder if remote)."""
    if not is_url(source):
        yield source
        return
    fs, path, local = _fs(source)
    if local:
        yield path
        return
    if not fs.isdir(path):
        raise ScanmapError(f"{source} does not exist or is not a folder")
    tmp = tempfile.mkdtemp(prefix="scanmap-in-")
    # keep the folder's name (and its parent's, for NAME/session): the session is named after it
    parts = path.rstrip("/").split("/")
    local = os.path.join(tmp, *parts[-2 if parts[-1] == "session" and len(parts) > 1 else -1:])
    try:
        os.makedirs(local)
        fs.get(path.rstrip("/") + "/", local + "/", recursive=True)
        yield local
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


@contextlib.contextmanager
def _local_output(out: str) -> Iterator[tuple[str, Callable[[], None]]]:
    """(local folder to write into, upload()) for the output location ``out``."""
    if not is_url(out):
        yield out, lambda: None
        return
    fs, path, local = _fs(out)
    if local:
        yield path, lambda: None
        return
    tmp = tempfile.mkdtemp(prefix="scanmap-out-")
    try:
        def upload() -> None:
            fs.makedirs(path, exist_ok=True)
            fs.put(tmp.rstrip("/") + "/", path.rstrip("/") + "/", recursive=True)
        yield tmp, upload
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def session_bytes(source: str) -> int:
    """Bytes of a session's files: the cost estimate that orders a batch (0 if it cannot be read)."""
    try:
        if not is_url(source):
            return sum(f.stat().st_size for f in Path(source).rglob("*") if f.is_file())
        fs, path, _ = _fs(source)
        return int(fs.du(path))
    except (OSError, ValueError, ScanmapError):
        return 0


def largest_first(jobs: list[Job]) -> list[Job]:
    """The jobs in submission order: largest session first (a long one started last would leave the
    other workers idle at the end of the batch); equal sizes keep their order."""
    size = {job.name: session_bytes(job.source) for job in jobs}
    return sorted(jobs, key=lambda job: -size[job.name])


def write_text(location: str, text: str) -> None:
    """Write a small text file to a path or an fsspec URL."""
    if not is_url(location):
        Path(location).parent.mkdir(parents=True, exist_ok=True)
        Path(location).write_text(text, encoding="utf-8")
        return
    fs, path, _ = _fs(location)
    fs.makedirs(posixpath.dirname(path), exist_ok=True)
    with fs.open(path, "w", encoding="utf-8") as f:
        f.write(text)


# ------------------------------------------------------------------------------------------- one task

class _Warnings(logging.Handler):
    """Collects the ``scanmap`` logger's warnings of one task (a worker has no terminal to show them)."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


def _on_worker(topic: str, name: str) -> tuple[str | None, Progress | None]:
    """On a Dask worker: announce the task's start (attempts are counted from these events) and return
    (worker address, a progress callback sending ``(name, stage, i, n)`` events to the client at most
    every PROGRESS_INTERVAL_S, and at each stage's start and end). (None, None) outside a worker."""
    try:
        from distributed import get_worker

        worker = get_worker()
    except (ImportError, ValueError):
        return None, None
    worker.log_event(topic, {"kind": "start", "name": name, "worker": worker.address})
    last = {"stage": "", "t": 0.0}

    def progress(stage: str, i: int, n: int) -> None:
        now = time.monotonic()
        if stage != last["stage"] or i >= n or now - last["t"] >= PROGRESS_INTERVAL_S:
            last.update(stage=stage, t=now)
            worker.log_event(topic, {"kind": "stage", "name": name, "stage": stage, "i": int(i), "n": int(n)})
    return worker.address, progress


def run_job(work: Work, job: Job, progress: Progress | None = None, topic: str | None = None,
            threads: dict[str, int] | None = None) -> dict:
    """Run ``work`` on one job and return its record (status, seconds, figures, error, warnings...).

    An error of the session itself (a ScanmapError, or a bug: its traceback is kept) is a "failed"
    record, not an exception: it would fail again on any worker. An upload of the outputs that fails
    raises, so that Dask retries the task. ``topic``: the batch's event topic, when run as a Dask task;
    ``threads``: the threads a task may use on each worker (by address; 1 on a worker not listed).
    """
    worker_address = None
    if topic is not None:
        worker_address, worker_progress = _on_worker(topic, job.name)
        progress = worker_progress or progress
    if threads is not None:
        set_share(threads.get(worker_address or "", 1))
    record = {"name": job.name, "source": job.source, "out": job.out, "status": "failed", "seconds": 0.0,
              "figures": {}, "files": {}, "error": None, "traceback": None, "warnings": [],
              "worker": worker_address or f"local pid {os.getpid()}", "attempts": 1}
    logger = logging.getLogger("scanmap")
    caught = _Warnings()
    logger.addHandler(caught)
    t0 = time.perf_counter()
    try:
        with _local_output(job.out) as (out_dir, upload):
            try:
                with _local_input(job.source) as src_dir:
                    result = dict(work(src_dir, out_dir, progress or (lambda stage, i, n: None)))
                record["files"] = result.pop("files", {})
                record["figures"] = result
                record["status"] = "ok"
            except ScanmapError as exc:
                record["error"] = str(exc)
            except Exception as exc:  # a bug in one session must not stop the others; the message names it
                record["error"] = f"{type(exc).__name__}: {exc}"
                record["traceback"] = traceback.format_exc()
            upload()
    finally:
        logger.removeHandler(caught)
    record["seconds"] = time.perf_counter() - t0
    record["warnings"] = caught.messages
    return record


# ------------------------------------------------------------------------------------------- the batch

def _distributed():
    try:
        import distributed
    except ImportError as exc:
        raise ScanmapError(f"batches run on Dask: pip install scanmap[{EXTRA}] ({exc})") from exc
    return distributed


@contextlib.contextmanager
def dask_client(scheduler: str | None = None, workers: int = 2, memory_limit: str | None = None):
    """A ``distributed.Client``: connected to ``scheduler`` if given, else to a new LocalCluster of
    ``workers`` processes with one thread each and ``memory_limit`` each (default: the machine's
    memory shared out). The local scheduler reschedules a task once if its worker dies."""
    distributed = _distributed()
    import dask
    from dask.utils import parse_bytes

    if scheduler:
        try:
            client = distributed.Client(scheduler, timeout=CONNECT_TIMEOUT_S)
        except (OSError, TimeoutError, ValueError) as exc:
            raise ScanmapError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from exc
        with client:
            try:
                client.wait_for_workers(1, timeout=WORKER_WAIT_S)
            except TimeoutError as exc:
                raise ScanmapError(f"no Dask worker joined the scheduler at {scheduler} within "
                                   f"{WORKER_WAIT_S:.0f} s (start one with `dask worker {scheduler}`)") from exc
            yield client
        return
    if workers < 1:
        raise ScanmapError(f"--workers must be at least 1, got {workers}")
    if memory_limit is not None:
        try:
            if parse_bytes(memory_limit) <= 0:
                raise ValueError("not positive")
        except (ValueError, TypeError) as exc:
            raise ScanmapError(f"bad worker memory limit {memory_limit!r} (e.g. 4GB): {exc}") from exc
    # The worker's statistical profiler (a thread taking the GIL every 10 ms) and glibc's trimming of
    # freed memory at 64 KiB (every big numpy temporary goes back to the OS: the clouds stage ran 2x
    # slower) are off: tasks here are few and long.
    with dask.config.set({"distributed.scheduler.allowed-failures": 1,
                          "distributed.worker.profile.enabled": False,
                          "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}):
        cluster = distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                           memory_limit=memory_limit or "auto", dashboard_address=None,
                                           silence_logs=logging.ERROR)
    with cluster, distributed.Client(cluster) as client:
        yield client


def thread_shares(client) -> dict[str, int]:
    """Threads per task on each worker (by address): its machine's cores shared out among the worker
    threads on that machine, since each of them runs a session. Workers that join later get 1."""
    cores = client.run(os.cpu_count, on_error="ignore")
    workers = client.scheduler_info(n_workers=-1)["workers"]
    per_host: dict[str, int] = {}
    for w in workers.values():
        per_host[w["host"]] = per_host.get(w["host"], 0) + max(1, w["nthreads"])
    return {addr: max(1, (cores.get(addr) or 1) // per_host[w["host"]]) for addr, w in workers.items()}


def _failed_task(job: Job, exc: BaseException) -> dict:
    killed = type(exc).__name__ == "KilledWorker"
    error = (f"the worker running it died twice ({exc})" if killed else f"{type(exc).__name__}: {exc}")
    return {"name": job.name, "source": job.source, "out": job.out, "status": "failed", "seconds": 0.0,
            "figures": {}, "files": {}, "error": error, "traceback": None, "warnings": [], "worker": None,
            "attempts": 2 if killed else 1}


def _unfinished(job: Job, error: str) -> dict:
    """The record of a session the batch gave up on (no worker left, or past the batch's timeout)."""
    rec = _failed_task(job, RuntimeError(error))
    rec["error"] = error
    return rec


class _Health:
    """Whether a batch should stop waiting: past its ``timeout_s``, or its scheduler without any worker
    for ``worker_lost_s`` (every worker gone: a local cluster whose nannies died, a remote one whose
    machines went away). Checked only when no task finished for HEALTH_CHECK_S, one scheduler round
    trip each time. ``verdict()`` is None while the batch should go on, else why it stops."""

    def __init__(self, client, t0: float, timeout_s: float | None, worker_lost_s: float):
        self.client, self.t0, self.timeout_s, self.worker_lost_s = client, t0, timeout_s, worker_lost_s
        self.no_worker_since: float | None = None

    def verdict(self) -> str | None:
        now = time.perf_counter()
        if self.timeout_s is not None and now - self.t0 >= self.timeout_s:
            return f"not finished within the batch's timeout of {self.timeout_s:.0f} s"
        if self.client.nthreads():
            self.no_worker_since = None
        elif self.no_worker_since is None:
            self.no_worker_since = now
        elif now - self.no_worker_since >= self.worker_lost_s:
            return (f"not finished: the Dask scheduler {self.client.scheduler.address} has had no worker for "
                    f"{now - self.no_worker_since:.0f} s (all workers gone)")
        return None


def run_batch(client, jobs: list[Job], work: Work, on_progress: Callable[[str, str, int, int], None] | None = None,
              on_done: Callable[[dict], None] | None = None, *, timeout_s: float | None = None,
              worker_lost_s: float = WORKER_LOST_S) -> dict:
    """Run every job on ``client`` (one task each, retried once) and return the batch summary:
    ``{"sessions": [record, ...] in job order, "ok", "failed", "retried", "seconds", "workers", "scheduler"}``.
    ``on_progress(name, stage, i, n)`` reports the stages of running sessions, ``on_done(record)`` each
    finished one. The batch does not wait forever: sessions not finished after ``timeout_s`` (None: no
    limit), or once the scheduler has had no worker for ``worker_lost_s``, are failed records."""
    distributed = _distributed()
    topic = f"scanmap-batch-{uuid.uuid4().hex[:12]}"

    def handler(event) -> None:
        msg = event[1]
        if msg.get("kind") == "stage" and on_progress is not None:
            on_progress(msg["name"], msg["stage"], msg["i"], msg["n"])

    t0 = time.perf_counter()
    client.subscribe_topic(topic, handler)
    try:
        threads = thread_shares(client)
        records = _gather(client, distributed, jobs, work, (topic, threads), on_done,
                          _Health(client, t0, timeout_s, worker_lost_s))
        # a worker's events travel on the same stream before its result: the scheduler has them all now
        counted: dict[str, int] = {}
        for _, msg in client.get_events(topic):
            if msg.get("kind") == "start":
                counted[msg["name"]] = counted.get(msg["name"], 0) + 1
    finally:
        client.unsubscribe_topic(topic)
    sessions = []
    for job in jobs:
        rec = records[job.name]
        rec["attempts"] = max(rec["attempts"], counted.get(job.name, 1))
        sessions.append(rec)
    return {"format": "scanmap-batch", "version": 1, "sessions": sessions,
            "total": len(sessions), "ok": sum(r["status"] == "ok" for r in sessions),
            "failed": sum(r["status"] != "ok" for r in sessions),
            "retried": sum(r["attempts"] > 1 for r in sessions),
            "seconds": time.perf_counter() - t0, "workers": len(client.nthreads()),
            "scheduler": client.scheduler.address}


def _gather(client, distributed, jobs: list[Job], work: Work, task_args: tuple, on_done, health: _Health) -> dict:
    """Submit the jobs, largest first and at most one per worker thread at a time, and collect their
    records by name. ``task_args``: (event topic, thread shares) for :func:`run_job`."""
    pending, in_flight, records = largest_first(jobs), {}, {}

    def finish(job: Job, rec: dict) -> None:
        records[job.name] = rec
        if on_done is not None:
            on_done(rec)

    def top_up() -> None:
        # no more tasks out than worker threads: a task waiting on a worker behind one that kills
        # it would have that death counted against it too (and die "twice" without ever running)
        while pending and len(in_flight) < max(1, sum(client.nthreads().values())):
            job = pending.pop(0)
            fut = client.submit(run_job, work, job, None, *task_args, key=f"scanmap-session-{uuid.uuid4().hex}",
                                retries=1, pure=False)
            in_flight[fut] = job

    top_up()
    while in_flight:
        try:
            finished, _ = distributed.wait(list(in_flight), timeout=HEALTH_CHECK_S, return_when="FIRST_COMPLETED")
        except TimeoutError:
            finished = set()
        if not finished:
            why = health.verdict()
            if why is not None:
                for fut, job in list(in_flight.items()) + [(None, j) for j in pending]:
                    if fut is not None:
                        fut.cancel()
                    finish(job, _unfinished(job, why))
                break
            continue
        for fut in [f for f in in_flight if f in finished]:
            job = in_flight.pop(fut)
            try:
                rec = fut.result()
            except Exception as exc:  # KilledWorker, an unpicklable result, a failed upload twice
                rec = _failed_task(job, exc)
            # a result the client still holds is recomputed if its worker dies later: let it go
            fut.release()
            finish(job, rec)
        top_up()
    return records


# ------------------------------------------------------------------------------------------- outputs

def _rel(out: str, target: str) -> str:
    """``target`` relative to ``out`` for links in the index (both paths or both URLs)."""
    if is_url(out) or is_url(target):
        return target[len(out.rstrip("/")) + 1:] if target.startswith(out.rstrip("/") + "/") else target
    return os.path.relpath(target, out)


def index_html(summary: dict, out: str) -> str:
    """The batch's index page: one row per session, linking its report (or showing its error)."""
    rows = []
    for r in summary["sessions"]:
        rel = _rel(out, r["out"])
        page = "report.html" if "report" in r["files"] else "report.json" if "report_json" in r["files"] else None
        name = html.escape(r["name"])
        link = f'<a href="{html.escape(rel)}/{page}">{name}</a>' if page else name
        f = r["figures"]
        figures = (f"{f.get('used', '?')}/{f.get('frames', '?')} frames, {f.get('map_points', '?')} map points, "
                   f"{f.get('boxes', '?')} boxes" if r["status"] == "ok" else html.escape(r["error"] or ""))
        retry = "" if r["attempts"] <= 1 else f" (retried: {r['attempts']} attempts)"
        rows.append(f'<tr class="{r["status"]}"><td>{link}</td><td>{r["status"]}{retry}</td>'
                    f'<td>{r["seconds"]:.1f} s</td><td>{figures}</td></tr>')
    head = (f"{summary['ok']} of {summary['total']} sessions reconstructed, {summary['failed']} failed, "
            f"{summary['retried']} retried, in {summary['seconds']:.1f} s on {summary['workers']} workers")
    return ("<!doctype html>\n<html><head><meta charset=\"utf-8\"><title>scanmap batch</title>\n"
            "<style>body{font-family:sans-serif;margin:2em}table{border-collapse:collapse}"
            "td,th{border:1px solid #ccc;padding:.3em .6em;text-align:left}tr.failed{background:#fdd}</style>"
            f"</head><body>\n<h1>scanmap batch</h1>\n<p>{html.escape(head)}</p>\n<table>\n"
            "<tr><th>session</th><th>status</th><th>time</th><th>result</th></tr>\n"
            + "\n".join(rows) + "\n</table>\n</body></html>\n")


def write_summary(summary: dict, out: str) -> dict[str, str]:
    """``out/batch.json`` and ``out/index.html``; returns their locations."""
    paths = {"batch": join(out, "batch.json"), "index": join(out, "index.html")}
    write_text(paths["batch"], json.dumps(summary, indent=1, default=float) + "\n")
    write_text(paths["index"], index_html(summary, out))
    return paths
