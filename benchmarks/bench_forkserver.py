"""Trial (issue 10): multiprocessing's forkserver, preloading sumo-rl, against the SUMO backend's
zygote for the per-episode workers: time from asking for a worker to a loaded net, and whether an
episode repeats (the same seed and actions give the same observations and metrics).

    python benchmarks/bench_forkserver.py --workers 6

Prints JSON; a launcher's first worker includes the launcher's own start. Both launchers fork the
same worker function (``_worker_main``) from a process that imported sumo-rl once and never
simulated.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import tempfile
import time
from dataclasses import asdict
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from cea_app.cli import OneLineParser
from sim_bridge.backends.sumo.config import SumoConfig, resolve_sumo_home, scenario_config
from sim_bridge.backends.sumo.worker import Worker, Zygote, _worker_main


def _forkserver_child(conn: Connection, payload: dict[str, Any]) -> None:
    log = os.open(payload["log"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    os.dup2(log, 1)
    os.dup2(log, 2)
    os.close(log)
    _worker_main(conn, payload)


def _episode(send: Any, recv: Any, steps: int) -> str:
    """Reset with seed 7, then ``steps`` decisions alternating the two phases: the observations and
    metrics, as text (two runs repeat when their texts are equal)."""
    send(("reset", 7))
    out = [repr(recv()["obs"].tolist())]
    for k in range(steps):
        send(("step", (k // 4) % 2))
        out.append(repr(recv()))  # the observation, then the metrics
        out.append(repr(recv()))
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    """Run the trial; print its figures."""
    p = OneLineParser(prog="bench_forkserver.py", description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--workers", type=int, default=6, help="workers per launcher (default 6)")
    p.add_argument("--steps", type=int, default=40, help="decisions of each worker's episode (default 40)")
    args = p.parse_args(argv)
    if args.workers < 1:
        p.error("--workers must be >= 1")
    resolve_sumo_home()
    before = os.environ.get("LIBSUMO_AS_TRACI")
    os.environ["LIBSUMO_AS_TRACI"] = "1"  # the forkserver inherits the parent's environment
    try:
        result = _trial(args.workers, args.steps)
    finally:
        if before is None:
            os.environ.pop("LIBSUMO_AS_TRACI", None)
        else:
            os.environ["LIBSUMO_AS_TRACI"] = before
    print(json.dumps(result))
    return 0


def _trial(workers: int, steps: int) -> dict[str, Any]:
    """The figures of one trial (see the module's docstring); every process it starts is stopped."""
    with tempfile.TemporaryDirectory(prefix="forkserver-trial-") as tmp:
        work = Path(tmp)
        cfg = scenario_config(seconds=200)
        zygote_ms, zygote_obs = _zygote_workers(cfg, work, workers, steps)
        fs_ms, fs_obs = _forkserver_workers(cfg, work, workers, steps)
    return {
        "cpu": next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")), "?"),
        "load": round(os.getloadavg()[0], 2),
        "zygote_worker_ms": [round(x) for x in zygote_ms],
        "forkserver_worker_ms": [round(x) for x in fs_ms],
        "zygote_episodes_repeat": len(set(zygote_obs)) == 1,
        "forkserver_episodes_repeat": len(set(fs_obs)) == 1,
        "zygote_equals_forkserver": zygote_obs[0] == fs_obs[0],
    }


def _zygote_workers(cfg: SumoConfig, work: Path, workers: int, steps: int) -> tuple[list[float], list[str]]:
    ms, episodes = [], []
    zygote = Zygote(cfg, work)
    try:
        for i in range(workers):
            t = time.perf_counter()
            worker = Worker(cfg, zygote, work, i)
            try:
                worker.wait_ready(60.0)
                ms.append((time.perf_counter() - t) * 1e3)
                episodes.append(
                    _episode(
                        lambda m, w=worker: w.send(m, "stepping"), lambda w=worker: w.receive(60.0, "stepping"), steps
                    )
                )
            finally:
                worker.stop()
    finally:
        zygote.stop()
    return ms, episodes


def _forkserver_workers(cfg: SumoConfig, work: Path, workers: int, steps: int) -> tuple[list[float], list[str]]:
    """The forkserver (started here, with ``LIBSUMO_AS_TRACI`` set) outlives the call, as
    multiprocessing's server does: it ends with this process."""
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(["__main__", "sumo_rl"])
    ms, episodes = [], []
    for i in range(workers):
        ours, theirs = ctx.Pipe()
        payload = {"config": asdict(cfg), "tripinfo": str(work / f"fs-{i}.xml"), "log": str(work / f"fs-{i}.log")}
        t = time.perf_counter()
        proc = ctx.Process(target=_forkserver_child, args=(theirs, payload))
        proc.start()
        theirs.close()
        try:
            if not ours.poll(60.0) or ours.recv()[0] != "ready":
                raise RuntimeError(f"forkserver worker {i} did not load its net within 60 s")
            ms.append((time.perf_counter() - t) * 1e3)
            episodes.append(_episode(ours.send, lambda c=ours: c.recv()[1], steps))
            ours.send(("close",))
            proc.join(5.0)
        finally:
            if proc.is_alive():
                proc.terminate()
                proc.join(5.0)
            ours.close()
    return ms, episodes


if __name__ == "__main__":
    raise SystemExit(main())
