"""The campaign engine on Dask distributed: a LocalCluster on this machine (one worker process
per core, one run at a time each) or an existing scheduler (`dask scheduler` + `dask worker`,
dask-jobqueue, dask-kubernetes). Each task is one run (tools.runspec.run_spec).

A worker builds the solvers it lacks through the build cache when it joins (SolverPlugin) and
says so once; it then starts its zygote (tools.zygote), from which each run's processes are forked
with their modules already imported. Forking needs a non-daemonic worker: the LocalCluster's are
(distributed.worker.daemon false); a `dask worker` under a nanny needs
DASK_DISTRIBUTED__WORKER__DAEMON=False for it, else its runs start fresh interpreters, as it says.
A worker that dies loses only its run: the scheduler starts it again elsewhere,
once (allowed-failures = 1 on the LocalCluster; set DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES=1
where the scheduler is started by hand), and the row says `attempts: 2`.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
import time

import dask
from distributed import Client, LocalCluster, WorkerPlugin, as_completed
from tqdm import tqdm

ALLOWED_FAILURES = 1           # a run whose worker dies is started once more, then reported failed
CONNECT_TIMEOUT_S = 30
FIFO_OFF_ENV = "HIL_RUN_FIFO"    # =0: the LocalCluster workers stay under SCHED_OTHER (to compare)


class SolverPlugin(WorkerPlugin):
    """Builds (or finds in the cache) the campaign's solvers on each worker as it joins; on
    teardown stops what the worker's runs still have running (a cancelled campaign)."""

    def __init__(self, controllers, fifo: bool = False):
        self.controllers = tuple(controllers)
        self.fifo = fifo                 # the LocalCluster's workers: SCHED_FIFO (dbc.realtime.RT_PRIORITY_CAMPAIGN_RUN)
        self.name = "hil-solvers-" + "-".join(self.controllers)
        self.note = ""

    def setup(self, worker):
        from ecu import codegen
        t0 = time.monotonic()
        built = [c for c in self.controllers if not codegen.artifact_dir(c).joinpath(f"lib{codegen.LIB_NAME}.so").exists()]
        for controller in self.controllers:
            codegen.build(controller, progress=False)
        from tools import zygote
        self.note = (f"worker {worker.address}: built {', '.join(built)} in {time.monotonic() - t0:.0f} s" if built
                     else f"worker {worker.address}: solvers {', '.join(self.controllers)} from the build cache")
        if self.fifo:                    # before the zygote starts: it and the runs it forks inherit the policy
            self.note += "; " + worker_priority()
        self.note += "; " + zygote.install()
        worker.hil_solver_note = self.note

    def teardown(self, worker):
        import psutil

        from tools import zygote
        zygote.uninstall()
        for child in psutil.Process().children(recursive=True):
            try:   # runs' processes (forked ones are named hil-*), not Dask's own
                if child.name().startswith(zygote.NAME_PREFIX) or "distributed" not in " ".join(child.cmdline() or ()):
                    child.terminate()
            except psutil.Error:
                pass


def worker_priority() -> str:
    """This worker's threads (and what it starts from now on) at SCHED_FIFO RT_PRIORITY_CAMPAIGN_RUN where
    permitted (dbc/realtime.py says why); HIL_RUN_FIFO=0 leaves them under SCHED_OTHER. Returns a note."""
    from dbc.realtime import RT_PRIORITY_CAMPAIGN_RUN, set_fifo
    if os.environ.get(FIFO_OFF_ENV) == "0":
        return f"SCHED_OTHER ({FIFO_OFF_ENV}=0)"
    return set_fifo(RT_PRIORITY_CAMPAIGN_RUN)


def _note(dask_worker):
    return getattr(dask_worker, "hil_solver_note", "")


class Engine:
    """`with Engine(workers=2) as eng:` or `Engine(scheduler="tcp://host:8786")`."""

    def __init__(self, workers: int | None = None, scheduler: str | None = None, controllers=()):
        self.workers_wanted = workers
        self.scheduler = scheduler
        self.controllers = tuple(controllers)
        self.cluster = None
        self.client = None

    def __enter__(self):
        if self.scheduler:
            self.client = Client(self.scheduler, timeout=CONNECT_TIMEOUT_S)
        else:
            n = self.workers_wanted or os.cpu_count() or 1
            # non-daemonic workers may fork their runs from a zygote; the nanny reads this whenever it
            # (re)starts one, so it holds while the engine runs
            self._daemon_config = dask.config.set({"distributed.worker.daemon": False})
            with dask.config.set({"distributed.scheduler.allowed-failures": ALLOWED_FAILURES}):
                self.cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                                            dashboard_address="127.0.0.1:0", silence_logs=logging.ERROR)
            self.client = Client(self.cluster)
        if self.controllers:
            self.client.register_plugin(SolverPlugin(self.controllers, fifo=self.cluster is not None))
            for note in self.client.run(_note).values():
                if note:
                    print(note, file=sys.stderr)
        return self

    def __exit__(self, *exc):
        try:
            self.client.close()
        finally:
            if self.cluster is not None:
                self.cluster.close()
                self._daemon_config.__exit__(None, None, None)
        return False

    @property
    def n_workers(self) -> int:
        return len(self.client.scheduler_info()["workers"])

    def run(self, fn, jobs, on_result, desc="runs"):
        """Submit fn(*args) for each (key, args) in jobs; call on_result(key, result_or_exc) as each
        finishes, with a progress bar and ETA. Ctrl-C cancels what is left and re-raises."""
        futures = {}
        for key, args in jobs:
            futures[self.client.submit(fn, *args, key=f"hil-{key}-{time.monotonic_ns()}", pure=False)] = key
        # Ctrl-C is remembered as well as raised: should the KeyboardInterrupt land in library code
        # that swallows it (a C call, a cleanup handler), the loop still stops at the next result
        interrupted = threading.Event()
        previous = signal.getsignal(signal.SIGINT) if threading.current_thread() is threading.main_thread() else None

        def on_sigint(signum, frame):
            interrupted.set()
            raise KeyboardInterrupt

        if previous is not None:
            signal.signal(signal.SIGINT, on_sigint)
        try:
            with tqdm(total=len(futures), desc=desc, unit="run", file=sys.stderr, smoothing=0.1) as bar:
                for future in as_completed(futures):
                    key = futures[future]
                    try:
                        value = future.result()
                    except Exception as exc:     # KilledWorker after the retry, or a task error
                        value = exc
                    on_result(key, value)
                    bar.update()
                    if interrupted.is_set():
                        raise KeyboardInterrupt
            if interrupted.is_set():
                raise KeyboardInterrupt
        except KeyboardInterrupt:
            self.client.cancel(list(futures))
            raise
        finally:
            if previous is not None:
                signal.signal(signal.SIGINT, previous)

    def submit(self, fn, *args):
        return self.client.submit(fn, *args, pure=False)
