"""The stack in one process: the three nodes composed in one executor (the bridge on its own
thread when its simulator computes out of process)."""

from __future__ import annotations

import dataclasses
import json
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from cea_app.stack.config import (
    SWITCH_INTERVAL_S,
    StackConfig,
    agent_params,
    bridge_params,
    bridges_params,
    issue_run_token,
    network_checkpoints,
    new_stream,
    stack_entities,
    trainer_params,
)
from cea_app.stack.progress import Progress
from node_common.runtime import freeze_startup_objects, make_executor


def run_in_process(
    cfg: StackConfig,
    agent_factory: Callable[..., Any] | None = None,
    progress: bool = True,
    ros_args: Sequence[str] = (),
) -> dict[str, Any]:
    """Run the nodes in one process and executor; returns the summary (also in summary.json).

    One entity: the bridge, the agent and the trainer. A network (``--signals all``): the network
    bridge and, per entity (signal), an agent node and a trainer of its own, each recording into
    ``RUN_DIR/<entity>``; the agents are independent learners (agent k seeded seed + k) or, with
    ``learners`` ``shared``, views of one learner (``cea_ros.core.shared``). ``--bridges N``: N
    bridges of the same task, each with an agent (a view of one shared learner) and a trainer
    (``RUN_DIR/b<k>``). With several entities the summary has each one's under ``entities``.
    ``agent_factory(space, seed) -> Agent`` replaces the algorithm named by ``cfg.algo``
    (baselines and tests use it). The summary's ``episodes_rows`` lists
    every finished episode (a network's: the first entity's, whose metrics are the net's).
    """
    import rclpy
    from rclpy.parameter import Parameter
    from rclpy.signals import SignalHandlerOptions

    from cea_ros.nodes.agent_config import shared_agent_factories
    from cea_ros.nodes.agent_node import AgentNode
    from cea_ros.nodes.trainer_node import TrainerNode
    from sim_bridge.network_node import NetworkBridgeNode
    from sim_bridge.node import BridgeNode

    run_dir = cfg.resolved_run_dir()
    entities = stack_entities(cfg, run_dir)
    many = len(entities) > 1 or cfg.is_network  # several entities: named apart, one summary over them
    sim_time = [Parameter("use_sim_time", Parameter.Type.BOOL, cfg.sim_time)]
    bar = Progress(cfg.steps, progress)
    # Our own signal handling: the loop stops between two callbacks (rclpy's handler would shut
    # the context down under a running callback, whose next publish then raises).
    stop: list[str] = []
    old = {
        s: signal.signal(s, lambda n, _f: stop.append(signal.Signals(n).name)) for s in (signal.SIGINT, signal.SIGTERM)
    }
    rclpy.init(
        args=["run_stack", "--ros-args", *ros_args] if ros_args else None,
        signal_handler_options=SignalHandlerOptions.NO,
    )  # Jazzy: init() is no context manager
    try:
        stream = new_stream()
        trainers, tokens = [], []
        live_files = list(network_checkpoints(Path(cfg.live_checkpoint)).values()) if cfg.live_network else []
        for k, (ns, folder) in enumerate(entities):
            folder.mkdir(parents=True, exist_ok=True)
            tokens.append(issue_run_token(folder))
            named = {"namespace": ns} if many else {}  # one agent and trainer per entity, apart by name
            t_params = {**trainer_params(cfg, folder, tokens[-1], stream), "ns": ns}
            if live_files:  # each signal's own checkpoint
                t_params["checkpoint_file"] = str(live_files[k])
            trainers.append(TrainerNode(t_params, parameter_overrides=sim_time, **named))
        trainer = trainers[0]
        b_params = bridge_params(cfg, trainer.session.next_episode, stream)
        bridges: list[Any] = []
        factories = [agent_factory] * len(entities)
        specs: dict[str, Any] = {}
        if cfg.is_network and not cfg.live_checkpoint:  # the bridges first: a shared learner is built for their specs
            bridges = [NetworkBridgeNode(config={**b_params, "ns": cfg.ns}, backend_options=cfg.backend)]
            specs = bridges[0].specs
        elif len(entities) > 1 and not cfg.live_checkpoint:  # --bridges N: the same task N times
            bridges = [
                BridgeNode(config=params, backend_options=cfg.backend, namespace=ns)
                for params, (ns, _) in zip(
                    bridges_params(cfg, b_params, entities, [t.session.next_episode for t in trainers]),
                    entities,
                    strict=True,
                )
            ]
            specs = {ns: b.spec for b, (ns, _) in zip(bridges, entities, strict=True)}
        elif live_files and agent_factory is None:  # a shared learner's checkpoints: rebuild it for them
            specs = checkpoint_specs(entities, live_files)
        overrides = [checkpoint_overrides(f) for f in live_files] or [cfg.overrides] * len(entities)
        if specs and agent_factory is None and (cfg.shared or (live_files and is_shared(live_files[0]))):
            shared = shared_agent_factories(cfg.algo, specs, overrides[0], cfg.seed)
            factories = [shared[ns] for ns, _ in entities]
        agents = []
        for k, ((ns, _), token) in enumerate(zip(entities, tokens, strict=True)):
            named = {"namespace": ns} if many else {}
            a_params = {**agent_params(cfg, token, stream), "ns": ns, "seed": cfg.seed + k}
            if live_files:  # the agent as its checkpoint was trained
                a_params["overrides"] = json.dumps(overrides[k])
            agents.append(AgentNode(factories[k], a_params, parameter_overrides=sim_time, **named))
        agent = agents[0]
        if cfg.live_checkpoint:
            summaries = run_live(cfg, trainers, agents, bar, stop, run_dir)
            return network_summary(run_dir, entities, summaries) if many else summaries[0]
        if not bridges:
            bridges = [BridgeNode(config=b_params, backend_options=cfg.backend)]
        ex = make_executor(cfg.executor)
        for n in (*trainers, *agents):
            ex.add_node(n)
        # A simulator in another process (SUMO): each bridge spins on a thread of its own, so that
        # while it waits for the simulator (the GIL is released then) the agent learns and the
        # trainer records on this one. An in-process simulator would only contend for the GIL
        # (measured: pendulum 1.39x slower threaded), so it shares this thread's executor.
        threaded = bool(getattr(bridges[0].backend, "steps_out_of_process", False))
        bridge_exs = [make_executor(cfg.executor) for _ in bridges] if threaded else [ex] * len(bridges)
        for b, bex in zip(bridges, bridge_exs, strict=True):
            bex.add_node(b)
        halt = threading.Event()
        bridge_errors: list[BaseException] = []

        def finished() -> bool:
            return all(b.finished for b in bridges)

        def steps() -> int:
            return sum(b.stepper.total_steps for b in bridges)

        def spin_bridge(b: Any, bex: Any) -> None:
            try:
                while not halt.is_set() and not b.finished:
                    bex.spin_once(timeout_sec=0.05)
            except BaseException as exc:  # re-raised on the main thread
                bridge_errors.append(exc)

        freeze_startup_objects()
        switch = sys.getswitchinterval()
        threads = [
            threading.Thread(target=spin_bridge, args=(b, bex), name=f"bridge-{k}", daemon=True)
            for k, (b, bex) in enumerate(zip(bridges, bridge_exs, strict=True))
        ]
        if threaded:
            sys.setswitchinterval(SWITCH_INTERVAL_S)
            for th in threads:
                th.start()
        try:
            while (
                not finished()
                and not any(b.role_failure for b in bridges)
                and not any(a.role_failure for a in agents)
                and not any(t.role_failure for t in trainers)
                and not stop
                and (all(th.is_alive() or b.finished for th, b in zip(threads, bridges, strict=True)) or not threaded)
            ):
                ex.spin_once(timeout_sec=0.05)
                bar.update(
                    steps(),
                    sum(b.stepper.episodes for b in bridges),
                    trainer.returns[-1] if trainer.returns else None,
                    progress_tail(trainer, agent),
                )
            halt.set()
            if threaded:
                for th in threads:
                    th.join()
            else:
                for b in bridges:
                    ex.remove_node(b)
            for b in bridges:
                b.halt()  # no more steps (the executor may still hold an action for it)
            if bridge_errors:
                raise bridge_errors[0]
            for b in bridges:
                b.finish_pending()  # a stop (signal) can come between an observation and its reward
            ran = {id(t): owner(bridges, k).stepper.total_steps for k, t in enumerate(trainers)}
            deadline = time.monotonic() + 2.0  # let the trainers read the last rewards
            while any(t.run_steps < ran[id(t)] for t in trainers) and time.monotonic() < deadline:
                ex.spin_once(timeout_sec=0.02)
            for b in bridges:
                if not b.finished:
                    b.stepper.stopped = True
                b.publish_stats()  # "finished" / "stopped": the trainers ask for their final checkpoints
            deadline = time.monotonic() + 60.0
            while not all(t.done for t in trainers) and time.monotonic() < deadline:
                ex.spin_once(timeout_sec=0.02)
        finally:
            interrupted = stop[0] if stop else ""
            bar.close()
            summaries = []
            for k, (t, a) in enumerate(zip(trainers, agents, strict=True)):
                b = owner(bridges, k)
                # The latest counters, in the same shape as the stats topic gives them.
                t.session.node_stats.update({n.get_name(): {x: str(v) for x, v in n.stats().items()} for n in (b, a)})
                summaries.append(
                    t.finalize(
                        {
                            "interrupted": interrupted,
                            "config": {**dataclasses.asdict(cfg), "run_dir": str(run_dir)},
                            "bridge": b.stats(),
                            "agent": a.stats(),
                            "episodes_rows": t.rows,
                        }
                    )
                )
            summary = network_summary(run_dir, entities, summaries, len(bridges) > 1) if many else summaries[0]
            halt.set()
            if threaded:
                for th, bex in zip(threads, bridge_exs, strict=True):
                    th.join()
                    bex.shutdown()
            sys.setswitchinterval(switch)
            ex.shutdown()
            for node in (*bridges, *agents, *trainers):
                node.destroy_node()
    finally:
        rclpy.try_shutdown()
        for sig, handler in old.items():
            signal.signal(sig, handler)
    return summary


def owner(bridges: list[Any], k: int) -> Any:
    """The bridge of entity ``k``: a network's one bridge, or the k-th of ``--bridges N``."""
    return bridges[k] if len(bridges) > 1 else bridges[0]


def network_summary(
    run_dir: Path, entities: list[tuple[str, Path]], summaries: list[dict[str, Any]], separate: bool = False
) -> dict[str, Any]:
    """A run of several entities' summary (written to ``run_dir/summary.json``): the first entity's
    counts and rows (a network's episode metrics are the net's; with ``separate`` bridges the
    steps and episodes are their sums), the mean of the entities' mean returns, each entity's
    summary under ``entities`` (without its rows)."""
    from cea_ros.recording import write_json_atomic

    first = summaries[0]
    means = [s["mean_return"] for s in summaries if s.get("mean_return") is not None]
    totals = {k: sum(int(s.get(k, 0)) for s in summaries) for k in ("steps", "episodes", "run_steps")}
    out = {
        **{k: v for k, v in first.items() if k != "mean_return"},
        **(totals if separate else {}),
        "mean_return": sum(means) / len(means) if means else None,
        "network": [ns for ns, _ in entities],
        "entities": {
            ns: {k: v for k, v in s.items() if k != "episodes_rows"} | {"run_dir": str(folder)}
            for (ns, folder), s in zip(entities, summaries, strict=True)
        },
        "run_dir": str(run_dir),
    }
    write_json_atomic(run_dir / "summary.json", {k: v for k, v in out.items() if k != "episodes_rows"})
    return out


def progress_tail(trainer: Any, agent: Any) -> str:
    """The progress bar's tail: a traffic metric of the last episode and the CEA pool."""
    out = ""
    delay = trainer.last_row.get("trip_delay")
    if isinstance(delay, float):
        out += f"  delay {delay:.1f} s"
    losses = agent.session.last_losses
    if "n_real" in losses:
        out += f"  pool {int(losses['n_real'])} real / {int(losses.get('n_cf', 0))} cf"
    return out


def checkpoint_specs(entities: list[tuple[str, Path]], files: list[Path]) -> dict[str, Any]:
    """Each entity's spec as its checkpoint recorded it, by the entity's namespace now; in the
    order of a shared learner's entities where the checkpoints are one's (its identity inputs)."""
    from cea_ros.core.checkpoint import Envelope
    from msgs_py.spec import EnvSpec

    envelopes = [Envelope.unpack(f.read_bytes()) for f in files]
    specs = {ns: EnvSpec.from_json(e.spec_json) for (ns, _), e in zip(entities, envelopes, strict=True)}
    record = envelopes[0].agent.get("shared")
    if not record:
        return specs
    now = {ns.rstrip("/").rsplit("/", 1)[-1]: ns for ns in specs}
    return {now[old.rstrip("/").rsplit("/", 1)[-1]]: specs[now[old.rstrip("/").rsplit("/", 1)[-1]]]
            for old in record["entities"]}  # fmt: skip


def checkpoint_overrides(file: Path) -> dict[str, Any]:
    """The agent's configuration a checkpoint was trained with, as overrides (its STA from the checkpoint)."""
    from cea_ros.core.checkpoint import Envelope

    agent = Envelope.unpack(file.read_bytes()).agent
    out = {k: v for k, v in agent["config"].items() if k != "per"}
    if agent.get("augmenter") is not None:
        out["cea"] = {**agent["augmenter"]["config"], "sta_file": ""}
    return out


def is_shared(file: Path) -> bool:
    """Whether a checkpoint is a shared learner's (``cea_ros.core.shared``)."""
    from cea_ros.core.checkpoint import Envelope

    return bool(Envelope.unpack(file.read_bytes()).agent.get("shared"))


def run_live(
    cfg: StackConfig, trainers: list[Any], agents: list[Any], bar: Progress, stop: list[str], run_dir: Path
) -> list[dict[str, Any]]:
    """Agents + trainers only, on topics someone else (a real controller) publishes; each pair's summary."""
    ex = make_executor(cfg.executor)
    for n in (*trainers, *agents):
        ex.add_node(n)
    trainer = trainers[0]
    last_note = time.monotonic()
    try:
        while not stop and (cfg.steps == 0 or trainer.steps < cfg.steps):
            ex.spin_once(timeout_sec=0.05)
            bar.update(trainer.steps, trainer.episodes, trainer.returns[-1] if trainer.returns else None)
            waiting = [f"{a.get_namespace()}: {a.stats()['state']}" for a in agents if a.stats()["state"] != "running"]
            if waiting and time.monotonic() - last_note > 5.0:
                last_note = time.monotonic()  # say why nothing happens (a wrong remap, say)
                print(f"cea-train: agent {'; '.join(waiting)}", file=sys.stderr, flush=True)
    finally:
        bar.close()
        summaries = []
        for t, a in zip(trainers, agents, strict=True):
            t.session.node_stats.update({"agent": {k: str(v) for k, v in a.stats().items()}})
            summaries.append(
                t.finalize(
                    {
                        "interrupted": stop[0] if stop else "",
                        "live": True,
                        "config": {**dataclasses.asdict(cfg), "run_dir": str(run_dir)},
                        "agent": a.stats(),
                        "episodes_rows": t.rows,
                    }
                )
            )
        ex.shutdown()
        for n in (*agents, *trainers):
            n.destroy_node()
    return summaries
