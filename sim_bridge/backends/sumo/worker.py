"""The SUMO worker processes: the zygote that imports sumo-rl once and forks one worker per
episode, and the parent's handles to both. The zygote runs ``python -m sim_bridge.backends.sumo
--zygote FD libsumo|traci`` (``__main__.py``).

Kept by hand rather than multiprocessing's forkserver (tried, ``benchmarks/bench_forkserver.py``):
that server is one per interpreter, with the parent's environment, so libsumo or TraCI would be
fixed for every backend of a process; its workers also started 2x slower (docs/benchmarks.md)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import asdict
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from sim_bridge.backends.base import BackendError
from sim_bridge.backends.sumo.config import SumoConfig, resolve_sumo_home
from sim_bridge.backends.sumo.session import EpisodeSession


def _worker_main(conn: Connection, payload: dict[str, Any]) -> None:
    """Serve one episode over ``conn``; return on close, EOF or any error."""
    session: EpisodeSession | None = None
    try:
        try:
            session = EpisodeSession(SumoConfig(**payload["config"]), payload["tripinfo"])
        except BaseException as exc:  # report the load failure, then exit
            conn.send(("error", _one_line(exc)))
            return
        conn.send(("ready", None))
        while True:
            try:
                request = conn.recv()
            except EOFError:
                return
            if request[0] == "close":
                return
            try:
                if request[0] == "reset":
                    reply = session.reset(request[1], request[2] if len(request) > 2 else "")
                elif request[0] == "step":  # two replies: the observation first, then the metrics
                    conn.send(("ok", session.step(request[1])))
                    reply = session.step_metrics()
                elif request[0] == "rollouts":
                    acts, horizon, min_phase_s, continuation, cost, depth = request[1:7]
                    costs = session.rollout_costs(
                        list(acts), int(horizon), float(min_phase_s), continuation, cost, int(depth)
                    )
                    reply = {"costs": costs}
                elif request[0] == "outcomes":
                    reply = {"outcomes": session.outcomes(list(request[1]))}
                else:
                    raise ValueError(f"unknown request {request[0]!r}")
            except BaseException as exc:
                conn.send(("error", _one_line(exc)))
                return
            conn.send(("ok", reply))
    except (EOFError, BrokenPipeError, ConnectionResetError):
        return
    finally:
        if session is not None:
            try:
                session.close()
            except BaseException:
                pass


def zygote_main(fd: int, use_libsumo: bool) -> None:
    """Import sumo-rl once, then fork one fresh worker per request (never simulating itself).

    A forked child starts from a process in which no simulation ever ran, which is what makes
    episodes repeat (measured: identical to a new interpreter), at ~10 ms instead of ~0.7 s.
    """
    from multiprocessing.reduction import recv_handle

    resolve_sumo_home()
    if use_libsumo:
        os.environ["LIBSUMO_AS_TRACI"] = "1"
    else:
        os.environ.pop("LIBSUMO_AS_TRACI", None)
    import sumo_rl  # noqa: F401  (needs SUMO_HOME; decides libsumo/TraCI at import)

    control = Connection(fd)
    finished: dict[int, int] = {}

    def reap() -> None:
        while True:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                return
            if pid == 0:
                return
            finished[pid] = -os.WTERMSIG(status) if os.WIFSIGNALED(status) else os.WEXITSTATUS(status)

    control.send(("ready", os.getpid()))
    while True:
        reap()
        try:
            if not control.poll(1.0):
                continue
            request = control.recv()
        except (EOFError, OSError):
            return
        if request[0] == "fork":
            child_fd = recv_handle(control)
            pid = os.fork()
            if pid == 0:  # the worker
                code = 0
                try:
                    control.close()
                    log = os.open(request[1]["log"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
                    os.dup2(log, 1)
                    os.dup2(log, 2)
                    os.close(log)
                    _worker_main(Connection(child_fd), request[1])
                except BaseException:
                    code = 1
                finally:
                    os._exit(code)
            os.close(child_fd)
            control.send(("forked", pid))
        elif request[0] == "status":
            pid, deadline = int(request[1]), float(request[2])
            waited = 0.0
            while pid not in finished and waited < deadline:
                time.sleep(0.05)
                waited += 0.05
                reap()
            control.send(("status", finished.pop(pid, None)))
        elif request[0] == "close":
            return


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return f"{type(exc).__name__}: {text}"


# --------------------------------------------------------------------------------------------
# Parent side.


def _child_env(cfg: SumoConfig) -> dict[str, str]:
    env = dict(os.environ)  # keeps LD_LIBRARY_PATH and the rest (ROS2_NOTES: pass os.environ on)
    env["SUMO_HOME"] = resolve_sumo_home()
    root = str(Path(__file__).resolve().parents[3])  # the repository root (sim_bridge/backends/sumo/worker.py)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


class Zygote:
    """The process that imports sumo-rl once and forks the per-episode workers."""

    def __init__(self, cfg: SumoConfig, work_dir: Path) -> None:
        self.log_path = work_dir / "zygote.log"
        parent_sock, child_sock = socket.socketpair()
        with open(self.log_path, "wb") as log:
            self.proc = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "sim_bridge.backends.sumo",
                    "--zygote",
                    str(child_sock.fileno()),
                    "libsumo" if cfg.use_libsumo else "traci",
                ],
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                pass_fds=(child_sock.fileno(),),
                cwd=str(work_dir),
                env=_child_env(cfg),
            )
        child_sock.close()
        self.conn = Connection(parent_sock.detach())
        self.ready = False
        self.timeout_s = cfg.timeout_s

    def alive(self) -> bool:
        """True while the zygote runs."""
        return self.proc.poll() is None

    def _call(self, message: tuple[Any, ...], handle: int | None = None) -> Any:
        from multiprocessing.reduction import send_handle

        try:
            if not self.ready:
                if not self.conn.poll(self.timeout_s):
                    raise BackendError(f"the SUMO zygote did not start within {self.timeout_s:.0f} s")
                self.conn.recv()
                self.ready = True
            self.conn.send(message)
            if handle is not None:
                send_handle(self.conn, handle, self.proc.pid)
            if not self.conn.poll(self.timeout_s):
                raise BackendError(f"the SUMO zygote did not answer within {self.timeout_s:.0f} s")
            return self.conn.recv()[1]
        except (EOFError, OSError) as exc:
            tail = ""
            try:
                tail = " ".join(self.log_path.read_text(errors="replace").split()[-30:])
            except OSError:
                pass
            raise BackendError(f"the SUMO zygote died ({exc!r}): {tail}") from None

    def fork(self, payload: dict[str, Any]) -> tuple[int, Connection]:
        """A new worker process; returns its pid and the connection to it."""
        parent_sock, child_sock = socket.socketpair()
        try:
            pid = int(self._call(("fork", payload), child_sock.fileno()))
        finally:
            child_sock.close()
        return pid, Connection(parent_sock.detach())

    def status(self, pid: int, wait_s: float = 2.0) -> int | None:
        """Exit status of a finished worker (negative: killed by that signal); None if unknown."""
        try:
            return self._call(("status", pid, wait_s))
        except BackendError:
            return None

    def stop(self) -> None:
        """Ask the zygote to exit (kill it after 2 s)."""
        if self.proc.poll() is None:
            try:
                self.conn.send(("close",))
                self.proc.wait(timeout=2.0)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait(timeout=5.0)
        self.conn.close()


class Worker:
    """Handle on one worker process (one episode), forked by the zygote."""

    def __init__(self, cfg: SumoConfig, zygote: Zygote, work_dir: Path, index: int) -> None:
        self.index = index
        self.zygote = zygote
        self.log_path = work_dir / f"worker-{index}.log"
        self.tripinfo = work_dir / f"tripinfo-{index}.xml"
        self.pid, self.conn = zygote.fork(
            {"config": asdict(cfg), "tripinfo": str(self.tripinfo), "log": str(self.log_path)}
        )
        self.ready = False
        self.gone = False

    def _log_errors(self) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        errors = [ln.strip() for ln in lines if ln.strip().startswith("Error:")]
        return " ".join(errors[:2])

    def receive(self, timeout_s: float, doing: str) -> Any:
        """The payload of the worker's next reply; BackendError on any failure."""
        try:
            if not self.conn.poll(timeout_s):
                self.kill()
                raise BackendError(f"SUMO worker (pid {self.pid}) did not answer {doing} within {timeout_s:.0f} s")
            kind, payload = self.conn.recv()
        except (EOFError, OSError):
            self.gone = True
            code = self.zygote.status(self.pid)
            how = f"killed by signal {-code}" if code is not None and code < 0 else f"exit code {code}"
            detail = self._log_errors()
            raise BackendError(
                f"SUMO worker (pid {self.pid}) died {doing} ({how})" + (f": {detail}" if detail else "")
            ) from None
        if kind == "error":
            detail = self._log_errors()
            self.kill()
            extra = f" [{detail}]" if detail and detail not in payload else ""
            raise BackendError(f"SUMO failed {doing}: {payload}{extra}")
        return payload

    def wait_ready(self, timeout_s: float) -> None:
        """Block until the worker has loaded the net."""
        if not self.ready:
            self.receive(timeout_s, "while loading the scenario")
            self.ready = True

    def send(self, message: tuple[Any, ...], doing: str) -> None:
        """Send one request; BackendError when the worker is gone."""
        try:
            self.conn.send(message)
        except OSError as exc:
            self.gone = True
            raise BackendError(f"SUMO worker (pid {self.pid}) is gone {doing}: {exc}") from None

    def request(self, message: tuple[Any, ...], timeout_s: float, doing: str) -> Any:
        """Send one request and return the reply's payload; BackendError on any failure."""
        self.send(message, doing)
        return self.receive(timeout_s, doing)

    def kill(self) -> None:
        """Kill the process (it holds only one finished or broken episode)."""
        if not self.gone:
            try:
                os.kill(self.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            self.gone = True

    def stop(self) -> None:
        """Ask the worker to exit (kill it if it has not within 2 s); remove its files."""
        if not self.gone:
            try:
                self.conn.send(("close",))
                if self.conn.poll(2.0):  # EOF once it has exited
                    self.conn.recv()
            except (EOFError, OSError):
                pass
            else:
                self.kill()
            self.gone = True
        self.conn.close()
        for path in (self.log_path, self.tripinfo):
            try:
                path.unlink()
            except OSError:
                pass
