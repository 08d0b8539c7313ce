"""What every SUMO backend shares: its work folder and the worker processes of its episodes.

One episode runs in one worker forked from a zygote (``worker``); the next episode's worker is
started while the current one runs (``prestart``). :class:`SumoBackend` (one signal) and
:class:`SumoNetworkBackend` (every signal of a net) are built on :class:`SumoProcesses`.
"""

from __future__ import annotations

import json
import shutil
import tempfile
import weakref
from pathlib import Path
from typing import Any

from sim_bridge.backends.base import BackendError
from sim_bridge.backends.sumo.config import SumoConfig, resolve_sumo_home
from sim_bridge.backends.sumo.scenario import check_scenario_files
from sim_bridge.backends.sumo.worker import Worker, Zygote


class SumoProcesses:
    """The work folder, the zygote and the current and spare workers of a SUMO backend."""

    steps_out_of_process = True
    """SUMO runs in a worker process: waiting for it releases the GIL (run_stack gives the bridge
    its own thread then)."""

    def __init__(self, config: SumoConfig) -> None:
        resolve_sumo_home()
        self.config = config
        self.lights = check_scenario_files(config)
        """The ids of the traffic lights the backend controls."""
        self._own_work_dir = not config.work_dir
        if config.work_dir:
            Path(config.work_dir).mkdir(parents=True, exist_ok=True)
        self._work_dir = Path(config.work_dir or tempfile.mkdtemp(prefix="cea-sumo-"))
        if self._own_work_dir:  # removed even if close() is never called
            weakref.finalize(self, shutil.rmtree, str(self._work_dir), True)
        self._next_index = 0
        self._zygote: Zygote | None = None
        self._current: Worker | None = None
        self._spare: Worker | None = None
        self._done = True

    @property
    def worker_pid(self) -> int | None:
        """Process id of the worker running the current episode (diagnostics, fault tests)."""
        return self._current.pid if self._current is not None else None

    def _spawn(self) -> Worker:
        if self._zygote is None or not self._zygote.alive():
            if self._zygote is not None:
                self._zygote.stop()
            self._zygote = Zygote(self.config, self._work_dir)
        worker = Worker(self.config, self._zygote, self._work_dir, self._next_index)
        self._next_index += 1
        return worker

    def _probe(self) -> dict[str, Any]:
        """Load the scenario once in a throw-away worker (catches what only SUMO can check); its reset reply."""
        worker = self._spawn()
        try:
            worker.wait_ready(self.config.timeout_s)
            reply = worker.request(("reset", 0), self.config.timeout_s, "loading the scenario")
        except BackendError as exc:
            raise ValueError(
                f"SUMO cannot load net {self.config.net!r} with route {self.config.route!r}: "
                f"{str(exc).split(': ', 1)[-1]}"
            ) from None
        finally:
            worker.stop()
        return dict(reply)

    def _new_episode(self, seed: int) -> dict[str, Any]:
        """Start an episode in a fresh worker (the spare where there is one), SUMO seeded with
        ``seed``; the worker's reset reply."""
        if self._current is not None:
            self._current.stop()
            self._current = None
        spare, self._spare = self._spare, None
        try:
            reply = self._start(spare, seed) if spare is not None else None
        except BackendError:  # the spare died while waiting (e.g. killed): use a new worker
            reply = None
        if reply is None:
            reply = self._start(self._spawn(), seed)
        if self.config.prestart:
            self._spare = self._spawn()
        self._done = False
        return reply

    def _episode_route(self, seed: int) -> str:
        """With ``route_per_episode``: write this episode's demand (seeded ``seed``); else ''."""
        if not self.config.route_per_episode:
            return ""
        from sim_bridge.scenarios.intersection import IntersectionConfig, write_routes

        scenario = IntersectionConfig(**{**json.loads(self.config.route_per_episode), "seed": int(seed)})
        return str(write_routes(scenario, self._work_dir / f"route-{self._next_index}-{int(seed)}.rou.xml"))

    def _start(self, worker: Worker, seed: int) -> dict[str, Any]:
        self._current = worker
        for old in self._work_dir.glob("route-*.rou.xml"):  # the previous episodes' demand
            old.unlink(missing_ok=True)
        route = self._episode_route(seed)
        try:
            worker.wait_ready(self.config.timeout_s)
            return worker.request(("reset", int(seed), route), self.config.timeout_s, "while resetting")
        except BackendError:
            worker.stop()
            self._current = None
            raise

    def _receive_worker(self, doing: str) -> Any:
        if self._current is None:
            raise BackendError(f"the SUMO worker is gone {doing}")
        try:
            return self._current.receive(self.config.timeout_s, doing)
        except BackendError:
            self._lose_worker()
            raise

    def _lose_worker(self) -> None:
        self._done = True
        if self._current is not None:
            self._current.stop()
            self._current = None

    def _end_worker(self) -> None:
        """The episode is over: stop its worker."""
        if self._current is not None:
            self._current.stop()
            self._current = None

    def close(self) -> None:
        """Stop the workers and remove the temporary work folder. Safe to call twice."""
        for worker in (self._current, self._spare):
            if worker is not None:
                worker.stop()
        self._current = self._spare = None
        if self._zygote is not None:
            self._zygote.stop()
            self._zygote = None
        if self._own_work_dir and self._work_dir.exists():
            shutil.rmtree(self._work_dir, ignore_errors=True)
