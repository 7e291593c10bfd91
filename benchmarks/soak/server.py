"""The server under test: `geact serve` as a child process, watched and attacked from outside:
its children's pids, replacements for killed workers, memory, and the SIGTERM shutdown check.

Not the launcher's `services.launcher.Stack` (which runs inside `geact serve` and supervises the
children): the harness drives the real `geact serve` process, so its signal handling, exit code
and process tree are what the shutdown check measures. It runs in a session of its own (so nothing
of it can outlive the harness) and writes its children's pids to a state file; a killed worker is
replaced by running the same command line again, as a child of the harness (`--keep-going`: the
launcher does not restart workers).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

from geact_server.tyro_cli import to_argv
from services.launcher import ServeSettings, free_port
from services.pdeathsig import with_pdeathsig

ROOT = Path(__file__).resolve().parents[2]


def alive(pid: int) -> bool:
    """Running, and not a zombie (an unreaped exit status is not a leftover process)."""
    try:
        os.kill(pid, 0)
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (ProcessLookupError, PermissionError, OSError):
        return False


def rss_mb(pid: int) -> tuple[float, float] | None:
    """(resident MB, of which private MB): resident counts the Zenoh shared-memory pool's pages
    (128 MiB per process) and shared libraries too; the private part is what a leak grows."""
    import psutil

    try:
        m = psutil.Process(pid).memory_info()
    except (psutil.NoSuchProcess, psutil.AccessDenied):
        return None
    if m.rss == 0:  # exiting (or a zombie): no reading
        return None
    return round(m.rss / 2**20, 1), round((m.rss - getattr(m, "shared", 0)) / 2**20, 1)


def shm_mb(pid: int) -> float | None:
    """Resident MB of the process's /dev/shm mappings: the Zenoh shared-memory pools it has read
    from (its own and every sender's, a dead sender's included: docs/serving.md, "Soak and chaos").
    Reads /proc/PID/smaps, a few ms, so only at the warm-up and final readings."""
    import psutil

    try:
        maps = psutil.Process(pid).memory_maps(grouped=True)
    except (psutil.NoSuchProcess, psutil.AccessDenied):
        return None
    return round(sum(m.rss for m in maps if m.path.startswith("/dev/shm/")) / 2**20, 1)


def tree(pid: int) -> list[int]:
    """pid's descendants (children, grandchildren...)."""
    import psutil

    try:
        return [p.pid for p in psutil.Process(pid).children(recursive=True)]
    except psutil.NoSuchProcess:
        return []


class Spawner:
    """Starts processes from one thread that lives as long as the stack: PR_SET_PDEATHSIG fires
    when the *thread* that forked the child ends, so a replacement started from the chaos thread
    would be SIGTERMed the moment that thread returned."""

    def __init__(self) -> None:
        import queue

        self._q: queue.Queue = queue.Queue()
        self._thread = threading.Thread(target=self._run, name="spawner", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            job = self._q.get()
            if job is None:
                return
            fn, fut = job
            try:
                fut.set_result(fn())
            except BaseException as e:
                fut.set_exception(e)

    def call(self, fn):
        from concurrent.futures import Future

        fut: Future = Future()
        self._q.put((fn, fut))
        return fut.result()

    def close(self) -> None:
        self._q.put(None)


@dataclass
class Proc:
    """One process of the stack; `name` is the launcher's (svp-0), a replacement gets #2, #3..."""

    name: str
    kind: str  # gateway | grounding | svp | idm | launcher
    pid: int
    args: list[str]
    popen: subprocess.Popen | None = None  # set for the launcher and for replacements
    rss_start: float | None = None
    rss_warm: float | None = None
    rss_end: float | None = None
    rss_peak: float | None = None
    private_start: float | None = None
    private_warm: float | None = None
    private_end: float | None = None
    shm_warm: float | None = None  # resident MB of Zenoh SHM pools (shm_mb), at warm-up and at the end
    shm_end: float | None = None
    ready_at: float | None = None  # monotonic: replacement printed "ready" (its token is declared)
    worker_id: str | None = None  # a replacement's, from that line
    killed_at: float | None = None

    def sample_rss(self, warm: bool = False, final: bool = False) -> None:
        """`warm`: also the reading after warm-up, the base of the growth figure (the first
        minutes fill allocator arenas, caches and queues; growth after that is what leaks).
        `warm` and `final` readings also count the SHM pools' pages (shm_mb)."""
        got = rss_mb(self.pid)
        if got is None:
            return
        v, private = got
        if self.rss_start is None:
            self.rss_start, self.private_start = v, private
        if warm and self.rss_warm is None:
            self.rss_warm, self.private_warm, self.shm_warm = v, private, shm_mb(self.pid)
        if final:
            self.shm_end = shm_mb(self.pid)
        self.rss_peak = v if self.rss_peak is None else max(self.rss_peak, v)
        self.rss_end, self.private_end = v, private


# The soak's default for `geact serve --ready-timeout` (180 s): every worker imports torch while the
# harness renders the robots' observations on the same cores.
READY_TIMEOUT_S = 600.0


@dataclass
class ServerUnderTest:
    serve: ServeSettings  # what it serves; its ports, state file and --keep-going are the harness's (start)
    log_dir: str | None = None  # the children's stdout/stderr; default: a temporary folder
    http_port: int = field(default_factory=free_port)
    zenoh_port: int = field(default_factory=free_port)
    procs: list[Proc] = field(default_factory=list)
    launcher: Proc | None = None
    log_folder: str = ""
    rss_frozen: bool = False
    _spawner: Spawner = field(default_factory=Spawner)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.http_port}"

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.zenoh_port}"

    def _log(self, name: str):
        return open(Path(self.log_folder) / f"{name}.log", "ab")

    def start(self) -> None:
        import tempfile

        self.log_folder = self.log_dir or tempfile.mkdtemp(prefix="geact-soak-")
        Path(self.log_folder).mkdir(parents=True, exist_ok=True)
        self.state_file = Path(self.log_folder) / "state.json"
        # `geact serve` with the caller's settings on this harness's loopback ports, written as its flags.
        serve = replace(self.serve, http_host="127.0.0.1", http_port=self.http_port, zenoh_listen=self.endpoint,
                        state_file=str(self.state_file),
                        keep_going=True)  # the chaos thread kills workers and replaces them itself
        cmd = [sys.executable, "-m", "services.cli", "serve", *to_argv(serve)]
        out = self._log("launcher")
        p = subprocess.Popen(cmd, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
        self.launcher = Proc("launcher", "launcher", p.pid, cmd, popen=p)

    def wait_ready(self, stop: threading.Event | None = None) -> None:
        import httpx

        deadline = time.monotonic() + self.serve.ready_timeout_s + 10
        while time.monotonic() < deadline and not (stop and stop.is_set()):
            if self.launcher.popen.poll() is not None:
                raise RuntimeError(f"geact serve exited with {self.launcher.popen.returncode} before it was "
                                   f"ready; see {self.log_folder}/launcher.log")
            try:
                if httpx.get(f"{self.url}/readyz", timeout=1.0).status_code == 200 and self.state_file.exists():
                    break
            except httpx.HTTPError:
                pass
            time.sleep(0.25)
        else:
            raise RuntimeError(f"the stack was not ready within {self.serve.ready_timeout_s} s; see {self.log_folder}")
        state = json.loads(self.state_file.read_text())
        for c in state["children"]:
            kind = "gateway" if c["name"] == "gateway" else c["name"].rsplit("-", 1)[0]
            self.procs.append(Proc(c["name"], kind, c["pid"], c["args"]))

    # -- chaos -------------------------------------------------------------------------------

    def workers(self) -> list[Proc]:
        with self._lock:
            return [p for p in self.procs if p.kind not in ("gateway", "launcher") and p.killed_at is None
                    and alive(p.pid)]

    def kill(self, proc: Proc) -> None:
        proc.sample_rss()
        os.kill(proc.pid, signal.SIGKILL)
        proc.killed_at = time.monotonic()
        if proc.popen is not None:
            proc.popen.wait(10)

    def respawn(self, dead: Proc) -> Proc:
        """The same command line again; `ready_at` is set when it prints that it serves."""
        base = dead.name.split("#", 1)[0]
        n = 1 + sum(1 for p in self.procs if p.name.split("#", 1)[0] == base)
        name = f"{base}#{n}"
        err = self._log(name)
        # Tied to the harness by an exec shim: a preexec_fn here (many threads: robots, monitor, Zenoh)
        # could deadlock the forked child on a lock another thread held at fork time.
        p = self._spawner.call(lambda: subprocess.Popen(
            with_pdeathsig(dead.args), cwd=ROOT, stdout=subprocess.PIPE, stderr=err))
        proc = Proc(name, dead.kind, p.pid, list(dead.args), popen=p)
        with self._lock:
            self.procs.append(proc)
        threading.Thread(target=self._watch_ready, args=(proc,), daemon=True, name=f"ready-{name}").start()
        return proc

    def _watch_ready(self, proc: Proc) -> None:
        with self._log(proc.name) as log:
            for line in proc.popen.stdout:
                if proc.ready_at is None and line.startswith(b"geact worker ") and b" ready: " in line:
                    proc.ready_at = time.monotonic()
                    proc.worker_id = line.split()[2].decode()
                log.write(line)
                log.flush()

    def sample_rss(self, final: bool = False, warm: bool = False) -> None:
        """Every live process's memory; `final`: the last reading (the shutdown that follows
        would only show processes tearing down); `warm`: the reading after warm-up."""
        with self._lock:
            if self.rss_frozen:
                return
            for p in self.procs:
                # A replacement's start is read once it serves, not while it still imports torch.
                if p.killed_at is None and (p.popen is None or p.ready_at is not None):
                    p.sample_rss(warm=warm, final=final)
            self.rss_frozen = final

    # -- shutdown ----------------------------------------------------------------------------

    def sigterm(self, grace_s: float = 5.0) -> dict:
        """SIGTERM `geact serve` and watch its tree go: each child's exit time after the SIGTERM the
        launcher sent it (the gateway first, the workers once it is gone; the state file says when),
        the launcher's exit code, and every process of the tree still alive after (orphans)."""
        launcher = self.launcher
        watched = {p.pid: p.name for p in self.procs if p.popen is None and p.killed_at is None}
        for pid in tree(launcher.pid):
            watched.setdefault(pid, f"pid{pid}")
        t0 = time.time()
        os.kill(launcher.pid, signal.SIGTERM)
        exited: dict[str, float] = {}  # name -> time.time() it was gone
        while time.time() - t0 < 2 * grace_s + 10 and (len(exited) < len(watched) or launcher.popen.poll() is None):
            for pid, name in watched.items():
                if name not in exited and not alive(pid):
                    exited[name] = time.time()
            time.sleep(0.02)
        rc = launcher.popen.poll()
        try:
            signalled = json.loads(self.state_file.read_text()).get("sigterm_at", {})
        except (OSError, ValueError):
            signalled = {}
        own = {n: round(t - signalled.get(n, t0), 2) for n, t in exited.items()}
        return {"grace_s": grace_s, "launcher_rc": rc,
                "launcher_exit_s": round(time.time() - t0, 2) if rc is not None else None,
                "children_exit_s": {n: round(t - t0, 2) for n, t in sorted(exited.items(), key=lambda x: x[1])},
                "children_own_sigterm_to_exit_s": own,
                "late": sorted(n for n, v in own.items() if v > grace_s),
                "orphans": sorted(name for pid, name in watched.items() if alive(pid)),
                "sigterm_at": time.monotonic() - (time.time() - t0)}

    def stop_replacements(self, grace_s: float = 5.0) -> dict[str, float]:
        reps = [p for p in self.procs if p.popen is not None and p.kind != "launcher" and p.popen.poll() is None]
        t0 = time.monotonic()
        for p in reps:
            p.popen.send_signal(signal.SIGTERM)
        out = {}
        for p in reps:
            try:
                p.popen.wait(max(0.1, grace_s - (time.monotonic() - t0)))
            except subprocess.TimeoutExpired:
                p.popen.kill()
                p.popen.wait(5)
            out[p.name] = round(time.monotonic() - t0, 2)
        return out

    def stop(self) -> None:
        """The benchmarks' shutdown: SIGTERM and watch the tree go (sigterm), SIGKILL what is left
        if that fails."""
        try:
            self.sigterm()
        except Exception:
            self.kill_everything()

    def kill_everything(self) -> None:
        """Last resort (finally): SIGKILL whatever of the stack is left."""
        self._spawner.close()
        if self.launcher is not None:
            try:
                os.killpg(self.launcher.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
            self.launcher.popen.wait(10)
        for p in self.procs:
            if alive(p.pid):
                try:
                    os.kill(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            if p.popen is not None and p.popen.poll() is None:
                p.popen.wait(10)
