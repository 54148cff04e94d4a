"""The batch engine: a picklable function over named tasks on a Dask ``distributed`` cluster.

One file, over 400 lines, because submitting, collecting, writing atomically, resuming and the
fault handling all act on the one client and the one batch folder; a fifth of it is
documentation.

:func:`run_tasks` submits ``fn(*task.args)`` for every :class:`Task` to a
``distributed.Client`` and hands each result to ``on_result`` **in this process**, as it
arrives (the batch of missions writes its run folders there: no file system is shared with
the workers). Which cluster (:func:`open_client`):

* ``scheduler=None``, ``workers > 1``: a ``LocalCluster`` of ``workers`` single-threaded
  worker processes (``processes=True, threads_per_worker=1``) on 127.0.0.1, started for the
  batch and closed after it;
* ``scheduler=None``, ``workers == 1``: a ``LocalCluster`` with one worker *thread in this
  process* (``processes=False``). Same client, futures and result path; it saves a process
  start, the import of JAX and the loading of every compiled function per batch (a 2-run
  batch of the tests' small missions: in-process 1.6-2.1 s, the first in a process 3.7-7.0 s;
  through a one-process ``LocalCluster`` 6.2-23 s, ``docs/decisions.md``), and the worker
  shares this process's compiled functions, so notebooks and tests that run batch after
  batch compile once;
* ``scheduler="tcp://HOST:PORT"`` (or a scheduler file written by ``dask scheduler
  --scheduler-file``): a running cluster; its workers need jaxslam installed;
* ``scheduler=`` a ``distributed`` cluster object (a ``SLURMCluster``) or a ``Client``: used as
  it is; the caller closes it.

**One core per worker.** Every worker process of a batch gets the :class:`PinCores` plugin:
it claims ``nthreads`` cores of its host that no other worker of this user holds (one lock
file per core in ``$TMPDIR/jaxslam-cores-<uid>/`` or ``$JAXSLAM_CORE_LOCK_DIR``, ``flock``
held for the life of the process, so a dead worker's cores are free again) and pins all its
threads to them (``os.sched_setaffinity`` on every thread), so XLA, which sizes its thread pool
to the cores it may use, runs one thread per core instead of every worker's pool fighting over
every core. With fewer free cores than threads the worker runs unpinned;
``JAXSLAM_PIN_CORES=0`` in a worker's environment turns it off. Measured in
``docs/decisions.md`` (``benchmarks/batch_throughput.py --modes pin nopin``).

**One run per worker thread in flight.** The client submits no more tasks than the cluster
has worker threads (asked every second, so workers that join later get tasks) and submits the
next as one finishes. Dask would otherwise place every task on a worker at once: a task queued
behind a long mission waits there while another worker idles, and when that worker dies, every
task placed on it counts one death towards its ``allowed-failures``, innocent or not.

**Faults.**

* A worker that dies while running a task (killed, out of memory) loses the task to the
  scheduler, which runs it again on another worker (a ``LocalCluster``'s nanny restarts the
  dead one); the client sees one result per task, so each task's result is handed on exactly
  once. A task whose workers died ``distributed.scheduler.allowed-failures`` + 1 times (3 + 1
  by default) ends as a :class:`Failure` (``KilledWorker``).
* A task that raises is not retried (a mission is deterministic: it would raise again); it
  ends as a :class:`Failure` with its label (the run's seed) and traceback, and the other
  tasks go on. :func:`run_tasks` returns the failures beside the results.
* Ctrl-C (or any exception in this process, ``on_result``'s included) cancels every pending
  task, stops a running in-process task at its next Python line (an asynchronous exception
  in its thread), closes the cluster the batch started (its worker processes are killed) and
  re-raises. On a cluster the batch did not start, a task already running goes on to its end
  and its result is dropped (Dask cannot interrupt a running task).
* The parent killed outright (SIGKILL): a ``LocalCluster``'s workers watch a pipe from the
  process that spawned them and exit at once when it closes (``distributed.process``).
"""

from __future__ import annotations

import collections
import contextlib
import ctypes
import dataclasses
import logging
import math
import os
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from experiments.errors import UserError

__all__ = [
    "CONNECT_TIMEOUT_S",
    "Failure",
    "Interrupted",
    "Outcome",
    "PinCores",
    "Rejected",
    "Session",
    "Task",
    "claim_cores",
    "open_client",
    "run_tasks",
    "scratch_dir",
]

CONNECT_TIMEOUT_S = 10.0
"""How long to try to reach a ``--scheduler`` before giving up."""

POLL_S = 0.05
"""How often the client looks for finished tasks."""

SLOTS_REFRESH_S = 1.0
"""How often the client asks the scheduler how many worker threads there are."""

PIN_ENV = "JAXSLAM_PIN_CORES"
LOCK_DIR_ENV = "JAXSLAM_CORE_LOCK_DIR"


@dataclasses.dataclass(frozen=True)
class Task:
    """One task of a batch: a distinct name, the function's arguments and a label for reports."""

    name: str
    args: tuple = ()
    label: str = ""


@dataclasses.dataclass(frozen=True)
class Failure:
    """A task that ended without a result."""

    name: str
    label: str
    error: str
    traceback: str = ""

    def line(self) -> str:
        """``name (label): error`` on one line."""
        who = f"{self.name} ({self.label})" if self.label else self.name
        return f"{who}: {self.error}"


@dataclasses.dataclass
class Outcome:
    """What a batch gave: ``{name: on_result's value}`` and the failures, in completion order."""

    results: dict[str, Any]
    failures: list[Failure]


class Rejected(Exception):
    """Raised by ``on_result`` for a result it cannot use: the task becomes a :class:`Failure`."""


class Interrupted(Exception):
    """Raised inside an in-process task to stop it when the batch is interrupted."""


# --------------------------------------------------------------------------- worker side

_running_lock = threading.Lock()
_running_threads: set[int] = set()


def _call(fn: Callable, args: tuple):
    """Run ``fn(*args)`` on a worker, known to the interrupt of an in-process batch."""
    ident = threading.get_ident()
    with _running_lock:
        _running_threads.add(ident)
    try:
        return fn(*args)
    finally:
        with _running_lock:
            _running_threads.discard(ident)


def _stop_running_threads() -> int:
    """Raise :class:`Interrupted` in every thread of this process running a task."""
    n = 0
    with _running_lock:
        for ident in _running_threads:
            n += ctypes.pythonapi.PyThreadState_SetAsyncExc(ctypes.c_ulong(ident),
                                                             ctypes.py_object(Interrupted))
    return n


def _stop_in_process_tasks(deadline_s: float = 10.0) -> None:
    """Stop the tasks running in this process's worker threads (the batch is interrupted).

    Repeated until none runs: a worker thread may pick up a task the scheduler had already
    sent it before the cancellation arrived.
    """
    t_end = time.monotonic() + deadline_s
    while time.monotonic() < t_end:
        with _running_lock:
            if not _running_threads:
                return
        _stop_running_threads()
        time.sleep(0.05)


@contextlib.contextmanager
def scratch_dir(prefix: str = "jaxslam-") -> Iterator[Path]:
    """A temporary folder on the worker, removed afterwards.

    Inside a Dask worker it lies in the worker's own local directory, which Dask purges when
    a dead worker's space is found stale; elsewhere in the system's temporary folder.
    """
    base = None
    try:
        from distributed import get_worker

        base = get_worker().local_directory
    except (ImportError, ValueError):  # not in a worker
        base = None
    with tempfile.TemporaryDirectory(prefix=prefix, dir=base) as d:
        yield Path(d)


def claim_cores(n: int, lock_dir=None) -> tuple[set[int] | None, list[int]]:
    """Claim ``n`` cores of this host that no other process holds, and pin every thread to them.

    Returns:
        ``(cores, fds)``: the cores (None when not pinned: no ``sched_setaffinity`` or
        ``fcntl``, fewer free cores than ``n``) and the lock files' descriptors, which must
        stay open for as long as the cores are held.
    """
    if n < 1 or not hasattr(os, "sched_setaffinity"):
        return None, []
    try:
        import fcntl
    except ImportError:
        return None, []
    folder = Path(lock_dir or os.environ.get(LOCK_DIR_ENV) or
                  Path(tempfile.gettempdir()) / f"jaxslam-cores-{os.getuid()}")
    folder.mkdir(parents=True, exist_ok=True)
    got: list[tuple[int, int]] = []
    for cpu in sorted(os.sched_getaffinity(0)):
        fd = os.open(folder / f"cpu{cpu}.lock", os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue
        got.append((cpu, fd))
        if len(got) == n:
            break
    fds = [fd for _, fd in got]
    if len(got) < n:
        for fd in fds:
            os.close(fd)
        return None, []
    cores = {cpu for cpu, _ in got}
    for tid in os.listdir("/proc/self/task") if os.path.isdir("/proc/self/task") else [0]:
        try:
            os.sched_setaffinity(int(tid), cores)
        except OSError:  # a thread that just ended, or a refused affinity
            pass
    os.sched_setaffinity(0, cores)
    return cores, fds


try:
    from distributed import WorkerPlugin as _WorkerPlugin
except ImportError:  # pragma: no cover - distributed is a dependency
    _WorkerPlugin = object


class PinCores(_WorkerPlugin):
    """Worker plugin: pin the worker process to ``nthreads`` cores of its own (:func:`claim_cores`)."""

    idempotent = True
    name = "jaxslam-pin-cores"

    def __init__(self, lock_dir=None):
        self.lock_dir = None if lock_dir is None else str(lock_dir)
        self.cores: set[int] | None = None
        self._fds: list[int] = []

    def setup(self, worker) -> None:
        if os.environ.get(PIN_ENV, "1").strip() == "0":
            return
        self.cores, self._fds = claim_cores(int(worker.state.nthreads), self.lock_dir)

    def teardown(self, worker) -> None:
        for fd in self._fds:
            os.close(fd)
        self._fds = []


# --------------------------------------------------------------------------- client side

@dataclasses.dataclass
class Session:
    """An open client and what kind of cluster is behind it."""

    client: Any
    kind: str  # "in-process", "local" (processes started here) or "external"
    n_workers: int


def _check_address(address: str) -> None:
    from distributed.comm import get_address_host_port

    try:
        host, port = get_address_host_port(address)
    except (ValueError, TypeError) as exc:
        raise UserError(f"--scheduler {address!r}: not an address like tcp://HOST:PORT "
                        f"({exc})") from None
    if not host or not port:
        raise UserError(f"--scheduler {address!r}: not an address like tcp://HOST:PORT")


def _connect(scheduler: str):
    from distributed import Client

    kw = {}
    if os.path.isfile(scheduler):  # a scheduler file (dask scheduler --scheduler-file)
        kw["scheduler_file"] = scheduler
        where = f"the scheduler of {scheduler}"
    else:
        _check_address(scheduler)
        kw["address"] = scheduler
        where = f"a Dask scheduler at {scheduler}"
    try:
        return Client(timeout=CONNECT_TIMEOUT_S, set_as_default=False, **kw)
    except (OSError, TimeoutError, ValueError) as exc:
        msg = " ".join(str(exc).split()) or type(exc).__name__
        raise UserError(f"cannot reach {where} within {CONNECT_TIMEOUT_S:g} s ({msg})") from None


@contextlib.contextmanager
def open_client(workers: int = 1, scheduler=None, pin_cores: bool = True) -> Iterator[Session]:
    """A client for a batch (the module docstring says which cluster); closed afterwards.

    Raises:
        UserError: ``workers < 1``, a bad or unreachable ``scheduler``.
    """
    from distributed import Client, LocalCluster
    from distributed.deploy import Cluster

    cluster = None
    own_client = True
    if scheduler is None:
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise UserError(f"workers must be an integer >= 1, got {workers!r}")
        # No dashboard, and the scheduler's bare HTTP server on a free local port: on its
        # default port (8787) a second batch on the same machine warned "Port 8787 is already
        # in use" (an error under the tests' warning filter).
        common = dict(n_workers=workers, threads_per_worker=1, dashboard_address=None,
                      scheduler_kwargs=dict(dashboard=False, dashboard_address="127.0.0.1:0"),
                      silence_logs=logging.CRITICAL)  # failures are reported here
        if workers == 1:
            cluster = LocalCluster(processes=False, **common)
            kind = "in-process"
        else:
            cluster = LocalCluster(processes=True, host="127.0.0.1", **common)
            kind = "local"
        client = Client(cluster, set_as_default=False)
    elif isinstance(scheduler, Client):
        client, kind, own_client = scheduler, "external", False
    elif isinstance(scheduler, Cluster):
        client, kind = Client(scheduler, set_as_default=False), "external"
    elif isinstance(scheduler, (str, os.PathLike)):
        client, kind = _connect(os.fspath(scheduler)), "external"
    else:
        raise TypeError(f"scheduler must be None, an address, a Cluster or a Client, "
                        f"got {type(scheduler).__name__}")
    try:
        if pin_cores and kind != "in-process":
            client.register_plugin(PinCores(), name=PinCores.name)
        n = len(client.scheduler_info(n_workers=-1).get("workers", {}))
        yield Session(client=client, kind=kind, n_workers=n)
    finally:
        if own_client:
            client.close()
        if cluster is not None:
            cluster.close()


# --------------------------------------------------------------------------- progress

def _fmt_s(s: float) -> str:
    s = round(s)
    if s >= 3600:
        return f"{s // 3600} h {s % 3600 // 60:02d} min"
    if s >= 60:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s} s"


class _Progress:
    """Runs done, failed and the estimated time left: a tqdm bar on a terminal, else lines."""

    def __init__(self, total: int, initial: int, desc: str, enabled: bool, stream=None):
        self.total, self.initial, self.desc = total, initial, desc
        self.done = self.failed = 0
        self.t0 = time.monotonic()
        self.stream = stream if stream is not None else sys.stderr
        self.bar = None
        self.lines = False
        if not enabled:
            return
        if getattr(self.stream, "isatty", lambda: False)():
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, desc=desc, unit="run", smoothing=0,
                            file=self.stream, dynamic_ncols=True)
            self._postfix()
        else:
            self.lines = True
            if initial:
                self._line(f"{initial} of {total} already finished")

    def _postfix(self) -> None:
        if self.bar is not None:
            post = dict(failed=self.failed)
            if self.initial:
                post["skipped"] = self.initial
            self.bar.set_postfix(post, refresh=True)

    def eta_s(self) -> float | None:
        n = self.done + self.failed
        left = self.total - self.initial - n
        if n == 0:
            return None
        return (time.monotonic() - self.t0) / n * left

    def _line(self, text: str) -> None:
        print(f"{self.desc}: {text}", file=self.stream, flush=True)

    def _status(self) -> str:
        eta = self.eta_s()
        n = self.initial + self.done + self.failed
        left = "" if eta is None else f", about {_fmt_s(eta)} left"
        return (f"{n}/{self.total} ({self.failed} failed), "
                f"{_fmt_s(time.monotonic() - self.t0)}{left}")

    def ok(self, name: str) -> None:
        self.done += 1
        if self.bar is not None:
            self.bar.update(1)
        elif self.lines:
            self._line(f"{name} done; {self._status()}")

    def fail(self, failure: Failure) -> None:
        self.failed += 1
        if self.bar is not None:
            self.bar.write(f"{self.desc}: FAILED {failure.line()}", file=self.stream)
            self.bar.update(1)
            self._postfix()
        elif self.lines:
            self._line(f"FAILED {failure.line()}; {self._status()}")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


# --------------------------------------------------------------------------- the batch

def _failure(task: Task, fut) -> Failure:
    from distributed.scheduler import KilledWorker

    if fut.status == "cancelled":
        return Failure(task.name, task.label, "cancelled (the scheduler dropped it)")
    exc = fut.exception()
    if isinstance(exc, KilledWorker):
        n = exc.args[2] + 1 if len(exc.args) > 2 else "several"
        return Failure(task.name, task.label,
                       f"KilledWorker: {n} workers died while running it (see their logs)")
    import traceback as tb_mod

    tb = fut.traceback()
    text = "".join(tb_mod.format_exception(type(exc), exc, tb)) if tb is not None else ""
    msg = " ".join(str(exc).split())
    return Failure(task.name, task.label, f"{type(exc).__name__}: {msg}" if msg else
                   type(exc).__name__, text)


def run_tasks(fn: Callable, tasks: Sequence[Task], on_result: Callable | None = None, *,
              workers: int = 1, scheduler=None, progress: bool = True, desc: str = "runs",
              initial: int = 0, pin_cores: bool = True) -> Outcome:
    """Run ``fn(*task.args)`` for every task on a Dask cluster; collect what ``on_result`` keeps.

    Args:
        fn: a picklable function (importable where the workers run, or picklable by value).
        tasks: distinct names.
        on_result: ``on_result(task, value) -> kept``, called in this process as each task
            finishes (default: keep the value). :class:`Rejected` from it makes the task a
            failure; any other exception stops the batch.
        workers: worker processes of the local cluster (1: one worker thread in this
            process); ignored with ``scheduler``.
        scheduler: None (a local cluster), an address ``tcp://HOST:PORT``, a scheduler file,
            a ``distributed`` cluster object or a ``Client``.
        progress: report runs done, failed and the time left on stderr.
        desc: the progress label.
        initial: runs of the batch finished before (counted in the progress total).
        pin_cores: give each worker process its own cores (:class:`PinCores`).

    Returns:
        :class:`Outcome`: the kept values by task name and the failures.

    Raises:
        UserError: bad ``workers`` or ``scheduler``; duplicate task names.
        KeyboardInterrupt: and any exception of ``on_result``, after the batch is stopped.
    """
    names = [t.name for t in tasks]
    if len(set(names)) != len(names):
        raise UserError("task names must be distinct")
    if scheduler is None and (isinstance(workers, bool) or not isinstance(workers, int)
                              or workers < 1):
        raise UserError(f"workers must be an integer >= 1, got {workers!r}")
    outcome = Outcome({}, [])
    if not tasks:
        return outcome
    if scheduler is None:
        workers = min(workers, len(tasks))
    prog = _Progress(len(tasks) + initial, initial, desc, progress)
    try:
        with open_client(workers, scheduler, pin_cores) as session:
            client = session.client
            if session.kind == "external" and session.n_workers == 0 and progress:
                print(f"{desc}: the scheduler has no workers yet; the runs wait for them",
                      file=sys.stderr, flush=True)
            token = uuid.uuid4().hex[:8]
            queue = collections.deque(tasks)
            running: dict = {}  # future -> task, in submission order
            slots, slots_at = 1, -math.inf
            try:
                while queue or running:
                    now = time.monotonic()
                    if queue and now - slots_at > SLOTS_REFRESH_S:
                        slots = max(1, sum(client.nthreads().values()))
                        slots_at = now
                    while queue and len(running) < slots:
                        t = queue.popleft()
                        fut = client.submit(_call, fn, t.args, key=f"{t.name}-{token}",
                                            pure=False, retries=0)
                        running[fut] = t
                    done = [f for f in running if f.done()]
                    if not done:
                        time.sleep(POLL_S)
                        continue
                    for fut in done:
                        t = running.pop(fut)
                        failure = None
                        if fut.status == "finished":
                            value = fut.result()
                            fut.release()
                            try:
                                outcome.results[t.name] = value if on_result is None else \
                                    on_result(t, value)
                            except Rejected as exc:
                                failure = Failure(t.name, t.label, f"rejected: {exc}")
                            del value
                        else:
                            failure = _failure(t, fut)
                            fut.release()
                        if failure is None:
                            prog.ok(t.name)
                        else:
                            outcome.failures.append(failure)
                            prog.fail(failure)
            except BaseException:
                if running and client.status == "running":
                    with contextlib.suppress(Exception):
                        client.cancel(list(running), force=True)
                if session.kind == "in-process":
                    _stop_in_process_tasks()
                raise
    finally:
        prog.close()
    return outcome
