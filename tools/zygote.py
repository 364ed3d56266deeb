"""A per-worker zygote for the run's processes: multiprocessing's forkserver, started once with the
bus server, recorder, ECU and plant modules imported, forks each of them as a real separate OS
process instead of starting a fresh interpreter that imports them again (about half a CPU
second per run, a quarter of a lockstep run's CPU).

    zygote.install()                 # once per Dask worker (tools.engine.SolverPlugin)
    proc = zygote.popen([sys.executable, "-m", "ecu.cli", "run", ...], stdout=log, stderr=STDOUT)

`popen` takes subprocess.Popen's arguments and returns an object with its interface (poll, wait,
send_signal, terminate, kill, pid, returncode, args, stdout); a child runs `python -m MODULE ARGS`
as the interpreter would (runpy, sys.argv, the given environment, unbuffered stdio under
PYTHONUNBUFFERED, atexit), names itself hil-<role> (ps, psutil name) and reports its CPU seconds
at exit. Anything else (another executable, an unknown module, no zygote installed) goes to
subprocess.Popen unchanged, as do the real-time paths (ecu run / plant run from the CLI, the demo).
"""

from __future__ import annotations

import io
import multiprocessing
import os
import signal
import subprocess
import sys

# the modules the run's processes start with `python -m` (tools.session, dbc.busenv), and what they import
RUN_MODULES = ("dbc.loopback", "tools.record", "ecu.cli", "plant.cli", "tools.cli")
PRELOAD = (*RUN_MODULES, "ecu.controller", "ecu.runtime", "ecu.worker", "plant.process", "dbc.bus", "dbc.relay",
           "can_remote.server", "tools.zygote", "tools.zygote_warm")
ROLES = {"dbc.loopback": "bus", "tools.record": "recorder", "ecu.cli": "ecu", "plant.cli": "plant", "tools.cli": "tool"}
NAME_PREFIX = "hil-"         # /proc/PID/comm of a forked run process: hil-ecu, hil-plant, hil-recorder, hil-bus
START_ENV = {"OPENBLAS_NUM_THREADS": "1"}     # read once when numpy loads OpenBLAS: must hold in the zygote itself

OFF_ENV = "HIL_ZYGOTE"        # =0: no zygote, every run process a fresh interpreter (to compare; a workaround)

_active: Zygote | None = None
_live: set = set()           # forked processes not yet seen to end
PR_SET_PDEATHSIG = 1         # <sys/prctl.h>


class _Fd:
    """An open file descriptor handed to the forked child (multiprocessing passes it over the
    forkserver's socket, as it does for a Pipe's)."""

    def __init__(self, fd: int):
        self.fd = fd

    def __reduce__(self):
        from multiprocessing import reduction
        return _Fd._rebuild, (reduction.DupFd(self.fd),)

    @staticmethod
    def _rebuild(dupfd) -> int:
        return dupfd.detach()


class Zygote:
    """The forkserver of this process, with PRELOAD (and this process's main module) imported."""

    def __init__(self, preload=PRELOAD):
        from multiprocessing import forkserver
        self.ctx = multiprocessing.get_context("forkserver")
        self.ctx.set_forkserver_preload(list(preload))
        before = {k: os.environ.get(k) for k in START_ENV}
        os.environ.update(START_ENV)
        try:
            forkserver.ensure_running()
        finally:
            for key, value in before.items():
                if value is None:
                    os.environ.pop(key, None)
                else:
                    os.environ[key] = value

    def popen(self, args, stdin=None, stdout=None, stderr=None, text=False, env=None, **kw):
        module = _module_of(args)
        if module is None or kw:
            return subprocess.Popen(args, stdin=stdin, stdout=stdout, stderr=stderr, text=text, env=env, **kw)
        return ForkedProcess(self.ctx, list(args), module, stdin, stdout, stderr, text, env)


def _module_of(args) -> str | None:
    args = list(args)
    if len(args) >= 3 and args[0] == sys.executable and args[1] == "-m" and args[2] in RUN_MODULES:
        return args[2]
    return None


def install(preload=PRELOAD) -> str:
    """Start this process's zygote (once); returns a one-line note. A daemonic process (a Dask worker
    under a nanny with distributed.worker.daemon true) may not have multiprocessing children: its
    runs start fresh interpreters, and the note says so."""
    global _active
    if _active is not None:
        return "run processes forked from this worker's zygote"
    if os.environ.get(OFF_ENV) == "0":
        return f"run processes start fresh interpreters ({OFF_ENV}=0)"
    if multiprocessing.current_process().daemon:
        return ("run processes start fresh interpreters: this worker is daemonic "
                "(set DASK_DISTRIBUTED__WORKER__DAEMON=False for its zygote)")
    _active = Zygote(preload)
    probe = _RunProcess(target=_noop)            # returns once the zygote has imported PRELOAD: the first run
    probe.start()                                # does not pay for it
    probe.join()
    return "run processes forked from this worker's zygote"


def _noop() -> None:
    pass


def uninstall(grace_s: float = 3.0) -> None:
    """No more forking here; the processes forked so far that still run get SIGTERM (their normal
    stop), then SIGKILL after grace_s (a worker closing: Ctrl-C of its campaign)."""
    global _active
    _active = None
    running = [p for p in list(_live) if p.poll() is None]
    for proc in running:
        proc.terminate()
    for proc in running:
        try:
            proc.wait(grace_s)
        except subprocess.TimeoutExpired:
            proc.kill()


def active() -> Zygote | None:
    return _active


def popen(args, **kw):
    """subprocess.Popen's call: forked from the zygote when one is installed and args is a run module."""
    return (_active.popen if _active is not None else subprocess.Popen)(args, **kw)


def _popen_class():
    from multiprocessing import forkserver, popen_forkserver, reduction, spawn, util
    from multiprocessing.context import set_spawning_popen

    class NoMainPopen(popen_forkserver.Popen):
        """multiprocessing's forkserver Popen, less one step: the child does not run this process's
        main module again (a Dask worker's, a script's); it needs only tools.zygote, preloaded."""

        def _launch(self, process_obj):
            prep_data = spawn.get_preparation_data(process_obj._name)
            prep_data.pop("init_main_from_path", None)
            prep_data.pop("init_main_from_name", None)
            buf = io.BytesIO()
            set_spawning_popen(self)
            try:
                reduction.dump(prep_data, buf)
                reduction.dump(process_obj, buf)
            finally:
                set_spawning_popen(None)
            self.sentinel, w = forkserver.connect_to_new_process(self._fds)
            _parent_w = os.dup(w)
            self.finalizer = util.Finalize(self, util.close_fds, (_parent_w, self.sentinel))
            with open(w, "wb", closefd=True) as f:
                f.write(buf.getbuffer())
            self.pid = forkserver.read_signed(self.sentinel)

    return NoMainPopen


class _RunProcess(multiprocessing.get_context("forkserver").Process):
    @staticmethod
    def _Popen(process_obj):
        return _popen_class()(process_obj)


class ForkedProcess:
    """subprocess.Popen's interface over a process the zygote forked. `cpu_s`: its CPU seconds
    (user + system, its own children's included) as it reported them at exit; None if it was killed."""

    def __init__(self, ctx, args, module, stdin, stdout, stderr, text, env):
        self.args = args
        self.returncode = None
        self.cpu_s = None
        self.stdout = None
        opened, give = [], []

        def target(spec, default):
            if spec is None:
                return default
            if spec == subprocess.DEVNULL:
                fd = os.open(os.devnull, os.O_RDWR)
                opened.append(fd)
                return fd
            if spec == subprocess.PIPE:
                r, w = os.pipe()
                self.stdout = open(r, "r" if text else "rb", closefd=True)
                opened.append(w)
                return w
            return spec if isinstance(spec, int) else spec.fileno()

        in_fd = target(stdin if stdin is not None else subprocess.DEVNULL, 0)
        out_fd = target(stdout, 1)
        err_fd = out_fd if stderr == subprocess.STDOUT else target(stderr, 2)
        give = (_Fd(in_fd), _Fd(out_fd), _Fd(err_fd))
        self._report, writer = ctx.Pipe(duplex=False)
        self._proc = _RunProcess(target=_child, args=(module, args[3:], dict(os.environ if env is None else env), give, writer),
                                 name=NAME_PREFIX + ROLES[module], daemon=False)
        try:
            self._proc.start()
        finally:
            writer.close()
            for fd in opened:
                os.close(fd)
        self.pid = self._proc.pid
        _live.add(self)

    def poll(self):
        if self.returncode is None and self._proc.exitcode is not None:
            self._finish(self._proc.exitcode)
        return self.returncode

    def wait(self, timeout=None):
        if self.returncode is None:
            self._proc.join(timeout)
            if self._proc.exitcode is None:
                raise subprocess.TimeoutExpired(self.args, timeout)
            self._finish(self._proc.exitcode)
        return self.returncode

    def _finish(self, code: int) -> None:
        try:
            if self._report.poll():
                self.cpu_s = float(self._report.recv())
        except (EOFError, OSError):
            pass
        self._report.close()
        self.returncode = code
        _live.discard(self)

    def send_signal(self, sig) -> None:
        if self.poll() is None:
            try:
                os.kill(self.pid, sig)
            except ProcessLookupError:
                pass

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


def _cpu_self_s() -> float:
    import resource
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _child(module: str, argv: list, env: dict, fds, report) -> None:
    """In the forked child: become `python -m module argv` with this environment and stdio. It ends
    with its worker: SIGTERM once the zygote is gone, which it is as soon as the worker dies, since
    the child lets go of the zygote's keep-alive pipe (only the worker holds it then)."""
    import atexit
    import ctypes
    import runpy
    import threading
    import traceback
    from multiprocessing import forkserver
    zygote_pid = os.getppid()
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    if os.getppid() != zygote_pid:               # the zygote went between fork and prctl
        os.kill(os.getpid(), signal.SIGTERM)
    alive_fd = getattr(forkserver._forkserver, "_forkserver_alive_fd", None)
    if alive_fd is not None:
        try:
            os.close(alive_fd)
        except OSError:
            pass
        forkserver._forkserver._forkserver_alive_fd = None
    for target, fd in enumerate(fds):
        if fd != target:
            os.dup2(fd, target)
    for fd in set(fds):
        if fd > 2:
            os.close(fd)
    os.environ.clear()
    os.environ.update(env)
    unbuffered = bool(env.get("PYTHONUNBUFFERED"))
    sys.stdin = sys.__stdin__ = open(0, closefd=False)
    sys.stdout = sys.__stdout__ = io.TextIOWrapper(open(1, "wb", buffering=0 if unbuffered else -1, closefd=False),
                                                   write_through=unbuffered)
    sys.stderr = sys.__stderr__ = io.TextIOWrapper(open(2, "wb", buffering=0, closefd=False), write_through=True,
                                                   line_buffering=True, errors="backslashreplace")
    try:
        with open("/proc/self/comm", "w") as f:
            f.write((NAME_PREFIX + ROLES[module])[:15])
    except OSError:
        pass
    sys.argv = [module, *argv]
    sys.modules.pop(module, None)    # as under `python -m`: the module runs as __main__ only (and runpy does not warn)
    code, interrupted = 0, False
    try:
        runpy.run_module(module, run_name="__main__", alter_sys=True)
    except SystemExit as exc:
        code = exc.code
    except KeyboardInterrupt:
        traceback.print_exc()
        interrupted = True
    except BaseException:
        sys.excepthook(*sys.exc_info())
        code = 1
    if code is None:
        code = 0
    elif not isinstance(code, int):
        print(code, file=sys.stderr)
        code = 1
    threading._shutdown()           # what the interpreter does at exit: wait for non-daemon threads,
    atexit._run_exitfuncs()         # then the atexit handlers (multiprocessing's child would skip them)
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    try:
        report.send(_cpu_self_s())
        report.close()
    except OSError:
        pass
    if interrupted:                 # as the interpreter ends on an uncaught KeyboardInterrupt: by SIGINT
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        os.kill(os.getpid(), signal.SIGINT)
    os._exit(code & 0xFF)
