"""Where a batch runs, from the command line: a local cluster, a running scheduler, or Slurm.

``jaxslam mc`` and ``jaxslam sweep`` take (:func:`add_cluster_options`):

* nothing: a local cluster of ``--workers`` single-threaded processes, started and stopped
  with the command (:func:`experiments.batch.engine.open_client`);
* ``--scheduler tcp://HOST:PORT`` (or the JSON file of ``dask scheduler --scheduler-file``): a
  running Dask cluster (``docs/batches.md`` says how to start one);
* ``--cluster slurm``: a ``dask_jobqueue.SLURMCluster`` started for the command: ``--slurm-jobs``
  jobs, each ``--slurm-cores`` single-threaded workers (``processes = cores``) with
  ``--slurm-memory`` and ``--slurm-walltime`` in partition ``--slurm-queue``; any other
  keyword of ``SLURMCluster`` as ``--cluster-option KEY=VALUE`` (the value read as YAML:
  ``account=lab``, ``job_extra_directives=["--qos=long"]``, ``interface=ib0``). Options not
  given come from dask-jobqueue's own configuration (``~/.config/dask/jobqueue.yaml``). The
  scheduler runs in the command's process, so it must be reachable from the compute nodes
  (run the command on the login node, or give ``interface``); the jobs are cancelled when the
  command ends. dask-jobqueue is the optional extra ``pip install 'jaxslam[slurm]'``.
"""

from __future__ import annotations

import contextlib
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator

import yaml

from experiments.errors import UserError

__all__ = ["JobWatch", "add_cluster_options", "batch_scheduler", "parse_cluster_options",
           "slurm_alive", "slurm_cluster"]

_SLURM_FLAGS = ("slurm_queue", "slurm_cores", "slurm_memory", "slurm_walltime", "slurm_jobs")


def add_cluster_options(p) -> None:
    """``--scheduler``, ``--cluster`` and the Slurm job options (see the module docstring)."""
    g = p.add_argument_group("where the runs go (default: a local cluster of --workers "
                             "processes)")
    g.add_argument("--scheduler", metavar="ADDRESS",
                   help="a running Dask scheduler, tcp://HOST:PORT or its scheduler file "
                        "(its workers run the missions; --workers is not used)")
    g.add_argument("--cluster", choices=("local", "slurm"), default="local",
                   help="local: --workers processes on this machine (default); slurm: Slurm "
                        "jobs through dask-jobqueue (the 'slurm' extra)")
    g.add_argument("--slurm-queue", metavar="PARTITION", help="Slurm partition of the jobs")
    g.add_argument("--slurm-cores", type=int, metavar="N",
                   help="cores per job, one single-threaded worker each (default: "
                        "dask-jobqueue's configuration, else 1)")
    g.add_argument("--slurm-memory", metavar="SIZE",
                   help="memory per job, e.g. 8GB (default: dask-jobqueue's configuration)")
    g.add_argument("--slurm-walltime", metavar="HH:MM:SS",
                   help="time limit of each job (default: dask-jobqueue's, 00:30:00)")
    g.add_argument("--slurm-jobs", type=int, default=None, metavar="N",
                   help="jobs to submit (default 1)")
    g.add_argument("--cluster-option", action="append", default=[], metavar="KEY=VALUE",
                   help="any other SLURMCluster keyword, the value read as YAML "
                        "(repeatable), e.g. account=lab or interface=ib0")


def parse_cluster_options(items) -> dict:
    """``["KEY=VALUE", ...]`` as keywords, each value read as YAML (raises :class:`UserError`)."""
    out = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep or not key.isidentifier():
            raise UserError(f"--cluster-option {item!r}: expected KEY=VALUE")
        try:
            out[key] = yaml.safe_load(value) if value.strip() else ""
        except yaml.YAMLError as exc:
            raise UserError(f"--cluster-option {item!r}: the value is not YAML ({exc})") from None
    return out


def slurm_cluster(queue=None, cores=None, memory=None, walltime=None, options=None):
    """A ``dask_jobqueue.SLURMCluster`` of single-threaded workers (no job submitted yet:
    ``cluster.scale(jobs=n)`` submits them).

    Raises:
        UserError: dask-jobqueue missing, bad numbers, or options dask-jobqueue refuses.
    """
    try:
        import dask
        from dask_jobqueue import SLURMCluster
    except ImportError:
        raise UserError("--cluster slurm needs dask-jobqueue: pip install 'jaxslam[slurm]' "
                        "(or pip install dask-jobqueue)") from None
    if cores is None:
        cores = dask.config.get("jobqueue.slurm.cores", None) or 1
    if cores < 1:
        raise UserError(f"--slurm-cores must be >= 1, got {cores}")
    kw = dict(options or {})
    kw.update(cores=cores, processes=cores)  # one single-threaded worker per core
    for k, v in (("queue", queue), ("memory", memory), ("walltime", walltime)):
        if v is not None:
            kw[k] = v
    try:
        return SLURMCluster(**kw)
    except (TypeError, ValueError) as exc:
        raise UserError(f"--cluster slurm: {' '.join(str(exc).split())}") from None


def slurm_alive(job_ids: list[str]) -> set[str] | None:
    """The ids among ``job_ids`` that Slurm still holds (pending, running, or finishing), by
    ``squeue``; None when ``squeue`` cannot say (not found, failed, timed out)."""
    try:
        out = subprocess.run(["squeue", "-h", "-o", "%i", "-j", ",".join(job_ids)],
                             capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return None
    if out.returncode != 0:
        # squeue exits 1 with "Invalid job id specified" when none of them is known any more
        return set() if "Invalid job id" in out.stderr else None
    return {line.strip() for line in out.stdout.splitlines() if line.strip()}


class JobWatch:
    """Keeps a dask-jobqueue cluster at ``jobs`` jobs: a job that ended before the batch
    (cancelled, pre-empted, its node lost, its walltime out) is replaced by a new one.

    dask-jobqueue does not notice a job that ends on its own: the cluster still counts it,
    so neither ``scale`` nor ``adapt`` submits another, and a batch whose jobs have all gone
    waits for workers for ever (seen with a real Slurm: ``scancel`` of the one job). Every
    ``interval`` seconds this asks Slurm (``alive``: :func:`slurm_alive`) which of the
    cluster's jobs it still holds, drops the others from the cluster's plan and scales back to
    ``jobs``; the runs the lost workers held are rescheduled by Dask, as for any lost worker.
    """

    def __init__(self, cluster, jobs: int, interval: float = 10.0,
                 alive: Callable[[list[str]], set[str] | None] = slurm_alive):
        self.cluster, self.jobs, self.interval, self.alive = cluster, jobs, interval, alive
        self.replaced: list[str] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def check(self) -> list[str]:
        """One look: the names of the jobs found gone (their replacement is submitted on the
        cluster's event loop)."""
        started = list(self.cluster.workers.items())  # a copy: the loop thread may change it
        ids = {name: getattr(job, "job_id", None) for name, job in started}
        known = [j for j in ids.values() if j]
        if not known:
            return []
        alive = self.alive(known)
        if alive is None:
            return []
        gone = [name for name, j in ids.items() if j and j not in alive]
        if gone:
            self.replaced.extend(gone)
            print(f"slurm: job(s) {', '.join(ids[n] for n in gone)} ended before the batch; "
                  f"submitting {len(gone)} more", file=sys.stderr)
            self.cluster.loop.add_callback(self._replace, gone)
        return gone

    def _replace(self, gone: list[str]) -> None:  # on the cluster's event loop
        # Out of the plan and out of the started jobs both: the plan's next entry may reuse
        # the name, and a name still among the started jobs is not started again.
        for name in gone:
            self.cluster.worker_spec.pop(name, None)
            self.cluster.workers.pop(name, None)
        self.cluster.scale(jobs=self.jobs)

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            try:
                self.check()
            except Exception as exc:  # a watch that fails must not stop the batch
                print(f"slurm: job watch: {exc}", file=sys.stderr)

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="slurm-job-watch", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)


@contextlib.contextmanager
def batch_scheduler(args) -> Iterator:
    """The ``scheduler`` argument of :func:`experiments.batch.montecarlo.run_batch` for parsed
    options: None (a local cluster), an address, or a Slurm cluster closed afterwards.

    Raises:
        UserError: conflicting or bad options.
    """
    if args.workers < 1:
        raise UserError(f"--workers must be >= 1, got {args.workers}")
    slurm_given = [f"--{f.replace('_', '-')}" for f in _SLURM_FLAGS
                   if getattr(args, f, None) is not None]
    if args.cluster != "slurm" and (slurm_given or args.cluster_option):
        given = slurm_given + (["--cluster-option"] if args.cluster_option else [])
        raise UserError(f"{', '.join(given)} need --cluster slurm")
    if args.scheduler is not None and args.cluster == "slurm":
        raise UserError("give either --scheduler or --cluster slurm, not both")
    if args.workers != 1 and (args.scheduler is not None or args.cluster == "slurm"):
        raise UserError("--workers is for the local cluster; the workers of --scheduler or "
                        "--cluster slurm are the cluster's")
    if args.cluster == "slurm":
        jobs = 1 if args.slurm_jobs is None else args.slurm_jobs
        if jobs < 1:
            raise UserError(f"--slurm-jobs must be >= 1, got {jobs}")
        if args.slurm_cores is not None and args.slurm_cores < 1:
            raise UserError(f"--slurm-cores must be >= 1, got {args.slurm_cores}")
        options = parse_cluster_options(args.cluster_option)
        cluster = slurm_cluster(args.slurm_queue, args.slurm_cores, args.slurm_memory,
                                args.slurm_walltime, options)
        watch = JobWatch(cluster, jobs)
        try:
            cluster.scale(jobs=jobs)
            watch.start()
            yield cluster
        finally:
            watch.stop()
            cluster.close()
    else:
        yield args.scheduler
