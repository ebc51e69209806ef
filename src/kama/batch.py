"""Many inputs through a single-input pipeline: resumable, on a local process pool or on Ray.

The engine knows nothing about fitting: a `Runner` (registered per input kind with
`register_runner`) runs one item, or a group of items, into an output folder, and the engine
finds the items, decides which still need running, spreads them over workers and records each
outcome in `OUT_DIR/manifest.jsonl` as soon as it is known.

Items: `discover(inputs, kind)` reads a folder (its files, not its sub-folders), a glob
(`data/**/*.json`), a manifest (a .txt/.lst/.list file with one path per line, or a .csv whose
header starts with `path`; further CSV columns are per-item options of the single-input
command, e.g. `path,focal`), or a single file. Relative paths in a manifest are relative to the
manifest's folder. Each item gets a key, its output sub-folder's name: the path relative to the
inputs' common folder without the extension, `/` written as `__` (the extension is kept where
two inputs would otherwise share a key).

The record (one JSON object a line, appended with a flush and an fsync, so a crash loses at
most the line being written): item, input, kind, status ("ok" or "failed"), output (the item's
folder, relative to OUT_DIR), seconds (in the worker), timings (the runner's own, if any),
group (how many items ran in the same call), error and error_type ("input": the input was
unusable, "bug": an unexpected exception, "crash": the worker process died), worker
(host:pid), finished (UTC), input_size, input_mtime_ns, options. A later run reads the last
record of each item: an ok item whose folder still has its manifest.json, whose input file has
the same size and modification time and that ran with the same options is skipped; a failed one
is retried only with `retry_failed`.

Isolation: an exception fails its item only. A worker process that dies (a crash in native
code, the OOM killer) takes the items it was running with it: they are queued again, a group
split into single items, and an item fails (error_type "crash") the second time a worker dies
under it. At most one task per worker is in flight, so the suspects are known.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import csv
import dataclasses
import datetime
import glob
import io
import json
import logging
import multiprocessing
import os
import pathlib
import socket
import sys
import time
import traceback
from typing import Callable, Iterable

import torch

from kama.errors import InputError

log = logging.getLogger(__name__)

MANIFEST_LOG = "manifest.jsonl"
KEYPOINT_EXTENSIONS = (".json", ".npz", ".npy", ".csv")
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
VIDEO_EXTENSIONS = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg")
KIND_EXTENSIONS = {"keypoints": KEYPOINT_EXTENSIONS, "image": IMAGE_EXTENSIONS, "video": VIDEO_EXTENSIONS}
KINDS = tuple(KIND_EXTENSIONS)
LIST_EXTENSIONS = (".txt", ".lst", ".list")
CRASHES_TO_FAIL = 2  # a worker died under an item this many times: the item is failed
INPUT_ERRORS = (ValueError, OSError)  # the item's input was unusable (InputError is a ValueError)


@dataclasses.dataclass(frozen=True)
class Item:
    """One input of a batch. key: its output sub-folder's name; options: per-item command-line
    options of the single-input command (("--focal", "1000"), ...), from a CSV manifest."""

    key: str
    path: str
    options: tuple[tuple[str, str], ...] = ()


@dataclasses.dataclass(frozen=True)
class Runner:
    """How one kind of input is processed.

    run_one(item, out_dir, options) -> dict: runs the item into `out_dir` (a folder the runner
        creates, written as a whole); returns its timings (may be empty); raises on failure.
    setup(options): once per worker process, before any item (load the body model, ...).
    group_key(item, options) -> (key, weight) or None: items with equal keys may run together
        through run_group, up to `max_group_weight` in all (weight: e.g. frames).
    run_group(items, out_dirs, options) -> list of dict (timings) or Exception, one per item.
    check(options): validates the pass-through options before anything runs (raises InputError).
    options: the single-input command's options given to every item (a list of strings).
    """

    kind: str
    run_one: Callable
    setup: Callable | None = None
    group_key: Callable | None = None
    run_group: Callable | None = None
    check: Callable | None = None
    max_group_weight: int = 64


_RUNNERS: dict[str, Runner] = {}
_UNAVAILABLE: dict[str, str] = {}  # kind -> why this install cannot run it


def register_runner(runner: Runner) -> None:
    """Make `runner` the one for its kind (a later registration replaces an earlier one)."""
    if not isinstance(runner, Runner):
        raise TypeError(f"expected a kama.batch.Runner, got {type(runner).__name__}")
    _RUNNERS[runner.kind] = runner


def get_runner(kind: str) -> Runner:
    if kind in _RUNNERS:
        return _RUNNERS[kind]
    if kind in _UNAVAILABLE:
        raise InputError(_UNAVAILABLE[kind])
    raise InputError(f"unknown input kind {kind!r}; known: {', '.join(KINDS)}")


# ---------------------------------------------------------------------------------------------
# finding the items


def discover(inputs: str, kind: str | None = None, exclude: str | os.PathLike | None = None) -> tuple[list[Item], str]:
    """The items `inputs` names and their kind (`kind`, or the one their extensions imply);
    files inside `exclude` (the batch's output folder) are left out.

    Raises InputError for nothing found, a manifest naming no file, mixed kinds without `kind`.
    """
    if kind is not None and kind not in KINDS:
        raise InputError(f"unknown input kind {kind!r}; known: {', '.join(KINDS)}")
    path = pathlib.Path(inputs)
    rows: list[tuple[str, tuple]] = []
    if path.is_dir():
        wanted = KIND_EXTENSIONS[kind] if kind else sum(KIND_EXTENSIONS.values(), ())
        for p in sorted(path.iterdir()):
            if p.name.startswith(".") or not p.is_file() or p.suffix.lower() not in wanted:
                continue
            rows.append((str(p), ()))
        where = f"folder {path}"
    elif path.is_file() and _is_manifest(path):
        rows = _read_manifest(path)
        where = f"manifest {path}"
    elif path.exists():
        rows = [(str(path), ())]
        where = str(path)
    elif glob.has_magic(inputs):
        rows = [(p, ()) for p in sorted(glob.glob(inputs, recursive=True)) if pathlib.Path(p).is_file()]
        where = f"pattern {inputs!r}"
    else:
        raise InputError(f"{inputs}: no such file or folder (give a folder, a glob pattern or a manifest)")
    if exclude is not None:  # the batch's own outputs (a pattern such as data/**/*.json may reach them)
        skip = pathlib.Path(exclude).resolve()
        rows = [r for r in rows if not pathlib.Path(r[0]).resolve().is_relative_to(skip)]
    if not rows:
        kinds = f"{kind} " if kind else ""
        raise InputError(f"{where}: no {kinds}input files found")
    kind = kind or _infer_kind([p for p, _ in rows], where)
    return _with_keys(rows), kind


def _is_manifest(path: pathlib.Path) -> bool:
    suffix = path.suffix.lower()
    if suffix in LIST_EXTENSIONS:
        return True
    if suffix != ".csv":
        return False
    try:
        with open(path, encoding="utf-8", newline="") as f:
            header = next(csv.reader(f), [])
    except (OSError, UnicodeDecodeError, csv.Error):
        return False
    return bool(header) and header[0].strip().lower() == "path"


def _read_manifest(path: pathlib.Path) -> list[tuple[str, tuple]]:
    base = path.parent
    rows = []
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise InputError(f"{path}: a manifest must be UTF-8 text") from None
    if path.suffix.lower() != ".csv":
        for line in text.splitlines():
            line = line.strip()
            if line and not line.startswith("#"):
                rows.append((str(base / line), ()))
        return rows
    reader = csv.reader(io.StringIO(text))
    header = [h.strip() for h in next(reader)]
    columns = header[1:]
    for c in columns:
        if not c or not c.replace("_", "").replace("-", "").isalnum():
            raise InputError(f"{path}: bad column name {c!r} (columns after 'path' name options of the command, "
                             "e.g. focal)")
    for n, row in enumerate(reader, start=2):
        if not row or not "".join(row).strip() or row[0].lstrip().startswith("#"):
            continue
        if len(row) > len(header):
            raise InputError(f"{path}, line {n}: {len(row)} fields, the header has {len(header)}")
        options = tuple((f"--{c.replace('_', '-')}", v.strip()) for c, v in zip(columns, row[1:]) if v.strip())
        rows.append((str(base / row[0].strip()), options))
    return rows


def _infer_kind(paths: list[str], where: str) -> str:
    counts = {k: 0 for k in KINDS}
    unknown = []
    for p in paths:
        ext = pathlib.Path(p).suffix.lower()
        k = next((k for k, exts in KIND_EXTENSIONS.items() if ext in exts), None)
        if k is None:
            unknown.append(p)
        else:
            counts[k] += 1
    found = {k: n for k, n in counts.items() if n}
    if len(found) == 1 and not unknown:
        return next(iter(found))
    if unknown and not found:
        raise InputError(f"{where}: cannot tell the input kind of {unknown[0]} from its extension; pass --kind")
    what = ", ".join(f"{n} {k}" for k, n in found.items()) + (f", {len(unknown)} unknown" if unknown else "")
    raise InputError(f"{where} mixes input kinds ({what}); pass --kind keypoints, image or video")


def _with_keys(rows: list[tuple[str, tuple]]) -> list[Item]:
    paths = [os.path.abspath(p) for p, _ in rows]
    root = os.path.commonpath([os.path.dirname(p) for p in paths])
    rel = [os.path.relpath(p, root) for p in paths]
    stems = [_key(os.path.splitext(r)[0]) for r in rel]
    taken: dict[str, int] = {}
    for s in stems:
        taken[s] = taken.get(s, 0) + 1
    items, seen = [], set()
    for (p, options), r, s in zip(rows, rel, stems):
        key = s if taken[s] == 1 else _key(r.replace(".", "_"))
        if key in seen:
            continue  # the same file listed twice
        seen.add(key)
        items.append(Item(key=key, path=p, options=options))
    return items


def _key(text: str) -> str:
    key = text.replace(os.sep, "__").replace("/", "__")
    key = "".join(c if c.isalnum() or c in "-_.=+" else "_" for c in key).lstrip(".")
    return key or "item"


# ---------------------------------------------------------------------------------------------
# the manifest log


def read_log(out_dir: str | os.PathLike) -> dict[str, dict]:
    """The last record of each item in OUT_DIR/manifest.jsonl (lines that do not parse, such as
    one cut short by a crash, are ignored)."""
    path = pathlib.Path(out_dir) / MANIFEST_LOG
    last: dict[str, dict] = {}
    if not path.exists():
        return last
    with open(path, encoding="utf-8", errors="replace") as f:
        for line in f:
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(rec, dict) and isinstance(rec.get("item"), str):
                last[rec["item"]] = rec
    return last


class ManifestLog:
    """Appends one JSON line per finished item: line-buffered, flushed and fsynced each time."""

    def __init__(self, path: pathlib.Path):
        path.parent.mkdir(parents=True, exist_ok=True)
        torn = path.exists() and path.stat().st_size > 0 and not _ends_with_newline(path)
        self._f = open(path, "a", buffering=1, encoding="utf-8")
        if torn:  # a previous run died mid-line: start ours on a fresh line
            self._f.write("\n")

    def write(self, record: dict) -> None:
        self._f.write(json.dumps(record, allow_nan=False, default=str) + "\n")
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        self._f.close()


def _ends_with_newline(path: pathlib.Path) -> bool:
    with open(path, "rb") as f:
        f.seek(-1, os.SEEK_END)
        return f.read(1) == b"\n"


def _input_stamp(path: str) -> tuple[int | None, int | None]:
    try:
        st = os.stat(path)
    except OSError:
        return None, None
    return st.st_size, st.st_mtime_ns


def _is_done(rec: dict, item: Item, out_dir: pathlib.Path, options: list[str]) -> bool:
    size, mtime = _input_stamp(item.path)
    return (rec.get("status") == "ok" and (out_dir / item.key / "manifest.json").is_file()
            and rec.get("input_size") == size and rec.get("input_mtime_ns") == mtime
            and rec.get("options") == _options_record(item, options))


def _options_record(item: Item, options: list[str]) -> list[str]:
    return list(options) + [x for pair in item.options for x in pair]


# ---------------------------------------------------------------------------------------------
# running one task (a group of items) in a worker


def _init_worker(runner: Runner, options: list[str]) -> None:
    """Per worker process: one torch thread (the workers are the parallelism), the runner's
    warm-up (the body model, loaded once and cached for every item)."""
    torch.set_num_threads(1)
    with contextlib.suppress(RuntimeError):  # already set, or parallel work has started
        torch.set_num_interop_threads(1)
    if runner.setup is not None:
        try:
            runner.setup(list(options))
        except Exception:  # noqa: BLE001 - each item then meets (and records) the same error
            log.debug("worker set-up failed", exc_info=True)


def _execute(runner: Runner, items: list[Item], dirs: list[str], options: list[str]) -> list[dict]:
    """Run a task and return one outcome per item; never raises for an item's failure."""
    worker = f"{socket.gethostname()}:{os.getpid()}"
    if len(items) > 1 and runner.run_group is not None:
        t0 = time.perf_counter()
        try:
            with _quiet():
                results = runner.run_group(items, [pathlib.Path(d) for d in dirs], list(options))
        except Exception:  # the group as a whole failed: run its items one by one
            log.debug("group of %d failed, running its items singly", len(items), exc_info=True)
        else:
            seconds = (time.perf_counter() - t0) / len(items)
            return [_outcome(r, seconds, len(items), worker) for r in results]
    out = []
    for item, d in zip(items, dirs):
        t0 = time.perf_counter()
        try:
            with _quiet():
                result = runner.run_one(item, pathlib.Path(d), list(options))
        except Exception as exc:  # noqa: BLE001 - an item's failure is recorded, not raised
            result = exc
        out.append(_outcome(result, time.perf_counter() - t0, 1, worker))
    return out


@contextlib.contextmanager
def _quiet():
    """The single-input commands print a report per item: keep it out of the batch's output."""
    with contextlib.redirect_stdout(io.StringIO()):
        yield


def _outcome(result, seconds: float, group: int, worker: str) -> dict:
    rec = {"seconds": round(seconds, 4), "group": group, "worker": worker}
    if isinstance(result, BaseException):
        rec["status"] = "failed"
        rec["error"] = " ".join(str(result).split()) or type(result).__name__
        if isinstance(result, INPUT_ERRORS):
            rec["error_type"] = "input"
        else:
            rec["error_type"] = "bug"
            rec["error"] = f"{type(result).__name__}: {rec['error']}"
            rec["traceback"] = "".join(traceback.format_exception(type(result), result, result.__traceback__))[-4000:]
    else:
        rec["status"] = "ok"
        rec["timings"] = dict(result or {})
    return rec


# ---------------------------------------------------------------------------------------------
# backends: at most one task in flight per worker


class _WorkerDied(Exception):
    pass


class _InProcess:
    """workers=0: the items run in this process, one after the other (no isolation)."""

    slots = 1

    def __init__(self, runner, options):
        self._threads = torch.get_num_threads()  # a worker's setting, given back to this process at the end
        _init_worker(runner, options)
        self._done = []

    def submit(self, tid, runner, items, dirs, options):
        self._done.append((tid, _execute(runner, items, dirs, options)))

    def wait(self):
        return [self._done.pop(0)]

    def close(self):
        torch.set_num_threads(self._threads)


class _LocalPool:
    """A spawn-context process pool (fork would copy torch's threads and locks)."""

    def __init__(self, runner, options, workers: int):
        self.slots = workers
        self._args = (runner, options)
        self._futures: dict = {}
        self._pool = self._new()

    def _new(self):
        return cf.ProcessPoolExecutor(max_workers=self.slots, mp_context=multiprocessing.get_context("spawn"),
                                      initializer=_init_worker, initargs=self._args)

    def submit(self, tid, runner, items, dirs, options):
        self._futures[self._pool.submit(_execute, runner, items, dirs, options)] = tid

    def wait(self):
        done, _ = cf.wait(list(self._futures), return_when=cf.FIRST_COMPLETED)
        out = []
        broken = False
        for fut in done:
            tid = self._futures.pop(fut)
            try:
                out.append((tid, fut.result()))
            except cf.process.BrokenProcessPool:
                broken = True
                out.append((tid, _WorkerDied("the worker process died while running it")))
        if broken:  # every task in flight is lost with the pool; start a new one
            for fut, tid in list(self._futures.items()):
                out.append((tid, _WorkerDied("the worker process died while running it (or a task beside it)")))
            self._futures.clear()
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = self._new()
        return out

    def close(self):
        self._pool.shutdown(wait=True, cancel_futures=True)


class _RayWorker:
    """A Ray actor: one body model per actor, loaded when it starts."""

    def __init__(self, runner, options):
        _init_worker(runner, options)

    def run(self, runner, items, dirs, options):
        return _execute(runner, items, dirs, options)


class _RayPool:
    """Ray actors, one per CPU of the cluster (or `workers`); the item folders must be on a file
    system that every node and the driver share."""

    def __init__(self, runner, options, workers: int | None, address: str):
        self.ray = ray = _import_ray()
        self._started = False
        if not ray.is_initialized():
            self._started = True
            quiet = {"include_dashboard": False, "logging_level": logging.WARNING, "log_to_driver": False}
            if address in ("auto", "local"):
                try:
                    if address == "local":
                        raise ConnectionError
                    ray.init(address="auto", logging_level=logging.WARNING, log_to_driver=False)
                except ConnectionError:  # no running cluster: start one on this machine
                    ray.init(num_cpus=workers or os.cpu_count(), **quiet)
            else:
                ray.init(address=address, logging_level=logging.WARNING, log_to_driver=False)
        cpus = int(ray.cluster_resources().get("CPU", 1))
        self.slots = max(1, min(workers, cpus) if workers else cpus)
        self._args = (runner, options)
        self._actor_class = ray.remote(num_cpus=1)(_RayWorker)
        self._idle = [self._actor_class.remote(*self._args) for _ in range(self.slots)]
        self._refs: dict = {}

    def submit(self, tid, runner, items, dirs, options):
        actor = self._idle.pop()
        self._refs[actor.run.remote(runner, items, dirs, options)] = (tid, actor)

    def wait(self):
        ray = self.ray
        done, _ = ray.wait(list(self._refs), num_returns=1)
        out = []
        for ref in done:
            tid, actor = self._refs.pop(ref)
            try:
                out.append((tid, ray.get(ref)))
                self._idle.append(actor)
            except (ray.exceptions.RayActorError, ray.exceptions.WorkerCrashedError) as exc:
                out.append((tid, _WorkerDied(f"the Ray worker died while running it ({type(exc).__name__})")))
                with contextlib.suppress(Exception):
                    ray.kill(actor)
                self._idle.append(self._actor_class.remote(*self._args))
        return out

    def close(self):
        for actor in self._idle:
            with contextlib.suppress(Exception):
                self.ray.kill(actor)
        if self._started:
            self.ray.shutdown()


def _import_ray():
    try:
        import ray
    except ImportError:
        raise InputError("--ray needs Ray, which is not installed: pip install 'kama-mesh[ray]' "
                         "(or pip install ray==2.60.0)") from None
    return ray


# ---------------------------------------------------------------------------------------------
# the run


@dataclasses.dataclass
class BatchSummary:
    """What a run did. ok/failed: items finished this run; skipped: done before (ok);
    previously_failed: failed before and not retried; records: this run's records."""

    total: int
    ok: int = 0
    failed: int = 0
    skipped: int = 0
    previously_failed: int = 0
    seconds: float = 0.0
    records: list = dataclasses.field(default_factory=list)

    @property
    def all_ok(self) -> bool:
        return self.failed == 0 and self.previously_failed == 0


def run_batch(
    items: list[Item],
    out_dir: str | os.PathLike,
    runner: Runner,
    options: Iterable[str] = (),
    workers: int | None = None,
    ray: str | None = None,
    retry_failed: bool = False,
    group: bool = True,
    progress: bool | None = None,
) -> BatchSummary:
    """Run every item not yet done into OUT_DIR/<item.key>/, recording each in manifest.jsonl.

    Args:
        items: from `discover`. runner: from `get_runner`. options: the single-input command's
            options for every item.
        workers: processes (None: the machine's cores; 0: in this process), or Ray actors
            (None: one per CPU of the cluster).
        ray: None (local processes), "auto" (the running Ray cluster, else a local one),
            "local" (a new local Ray instance) or a Ray cluster address.
        retry_failed: run the items whose last record is "failed" again.
        group: let the runner run small items together (`Runner.group_key`).
        progress: a tqdm bar (None: when stderr is a terminal).
    """
    options = list(options)
    out = pathlib.Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"output path {out} exists and is not a folder")
    bad = [it.key for it in items if it.key == MANIFEST_LOG]
    if bad:
        raise InputError(f"an input would write into {out / bad[0]}, the batch's own log; rename it")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 0):
        raise InputError(f"workers must be an int >= 0, got {workers!r}")
    t_start = time.perf_counter()
    summary = BatchSummary(total=len(items))
    previous = read_log(out)
    todo = []
    for it in items:
        rec = previous.get(it.key)
        if rec is not None and _is_done(rec, it, out, options):
            summary.skipped += 1
        elif rec is not None and rec.get("status") == "failed" and not retry_failed:
            summary.previously_failed += 1
        else:
            todo.append(it)
    if not todo:
        summary.seconds = time.perf_counter() - t_start
        return summary
    out.mkdir(parents=True, exist_ok=True)
    logbook = ManifestLog(out / MANIFEST_LOG)
    n_cpu = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if ray is not None:
        backend = _RayPool(runner, options, workers or None, ray)
    elif workers == 0:
        backend = _InProcess(runner, options)
    else:
        backend = _LocalPool(runner, options, min(workers or n_cpu, len(todo)))
    tasks = _tasks(todo, runner, options, group, backend.slots)
    bar = _bar(len(todo), progress)
    crashes: dict[str, int] = {}
    queue = list(range(len(tasks)))
    running: dict[int, float] = {}
    try:
        while queue or running:
            while queue and len(running) < backend.slots:
                tid = queue.pop(0)
                task = tasks[tid]
                backend.submit(tid, runner, task, [str(out / it.key) for it in task], options)
                running[tid] = time.perf_counter()
            for tid, result in backend.wait():
                round_trip = time.perf_counter() - running.pop(tid)
                task = tasks[tid]
                if isinstance(result, _WorkerDied):
                    for it in task:
                        crashes[it.key] = crashes.get(it.key, 0) + 1
                    again = [it for it in task if crashes[it.key] < CRASHES_TO_FAIL]
                    for it in again:  # retried one by one
                        tasks.append([it])
                        queue.append(len(tasks) - 1)
                    result = [{"status": "failed", "error": f"{result} (twice)", "error_type": "crash",
                               "seconds": round(round_trip, 4), "group": len(task), "worker": None}
                              if crashes[it.key] >= CRASHES_TO_FAIL else None for it in task]
                for it, rec in zip(task, result):
                    if rec is None:
                        continue
                    rec = _record(it, rec, runner.kind, options, round_trip / len(task))
                    logbook.write(rec)
                    summary.records.append(rec)
                    if rec["status"] == "ok":
                        summary.ok += 1
                    else:
                        summary.failed += 1
                        if bar is not None:
                            bar.write(f"failed: {it.path}: {rec['error']}")
                    if bar is not None:
                        bar.update(1)
                        bar.set_postfix(failed=summary.failed, refresh=False)
    finally:
        if bar is not None:
            bar.close()
        backend.close()
        logbook.close()
    summary.seconds = time.perf_counter() - t_start
    return summary


def _record(it: Item, outcome: dict, kind: str, options: list[str], round_trip: float) -> dict:
    size, mtime = _input_stamp(it.path)
    rec = {"item": it.key, "input": it.path, "kind": kind, "status": outcome["status"], "output": it.key}
    rec.update({k: v for k, v in outcome.items() if k != "status"})
    rec["round_trip_seconds"] = round(round_trip, 4)
    rec.update(finished=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
               input_size=size, input_mtime_ns=mtime, options=_options_record(it, options))
    return rec


def _tasks(todo: list[Item], runner: Runner, options: list[str], group: bool, slots: int) -> list[list[Item]]:
    """Single items, and groups of small items the runner can run together; a group holds at
    most `max_group_weight` weight and about a quarter of the items per worker, so that the
    workers stay evenly loaded to the end."""
    if not group or runner.group_key is None or runner.run_group is None or len(todo) < 2:
        return [[it] for it in todo]
    per_task = max(1, len(todo) // (4 * max(1, slots)))
    tasks, open_groups = [], {}
    for it in todo:
        try:
            gk = runner.group_key(it, list(options))
        except Exception:  # noqa: BLE001 - a file that cannot be read runs alone and fails there
            gk = None
        if gk is None or per_task == 1:
            tasks.append([it])
            continue
        key, weight = gk
        if weight > runner.max_group_weight:
            tasks.append([it])
            continue
        g = open_groups.get(key)
        if g is None or g[1] + weight > runner.max_group_weight or len(g[0]) >= per_task:
            g = open_groups[key] = ([], 0)
            tasks.append(g[0])
        g[0].append(it)
        open_groups[key] = (g[0], g[1] + weight)
    return tasks


def _bar(total: int, progress: bool | None):
    if progress is None:
        progress = sys.stderr.isatty()
    if not progress:
        return None
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        return None
    return tqdm(total=total, unit="item", desc="batch", dynamic_ncols=True)


__all__ = ["BatchSummary", "Item", "KINDS", "MANIFEST_LOG", "Runner", "discover", "get_runner", "read_log",
           "register_runner", "run_batch"]
