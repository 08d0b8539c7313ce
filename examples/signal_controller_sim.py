#!/usr/bin/env python3
"""A stand-alone "real" signal controller that speaks the cea-ros topic contract (version 1).

    python examples/signal_controller_sim.py [--net F --route F] [--ns junction7] [--decisions N]
        [--realtime [--speed X] | --deadline-s 0.2] [--wait-peers S] [--ros-args -r OLD:=NEW ...]

A contract-conformance example: it imports nothing from this project (rclpy, standard messages,
numpy, sumo-rl only). SUMO runs free-running; without a valid action by the deadline the signal
keeps its own program. What it publishes, accepts and counts: examples/README.md.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, String

CONTRACT_VERSION = 1
"""The topic contract this controller speaks."""

METRIC_NAMES = ("mean_waiting_time", "mean_speed", "total_stopped")
"""Per-decision metrics carried by every reward message, in this order."""

HALTING_SPEED = 0.1
"""Speed (m/s) below which SUMO counts a vehicle as halting."""


def _qos(depth: int, latched: bool = False) -> QoSProfile:
    return QoSProfile(
        depth=depth,
        history=HistoryPolicy.KEEP_LAST,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


SPEC_QOS = _qos(1, latched=True)
OBS_QOS = _qos(100)
ACTION_QOS = _qos(100)
REWARD_QOS = _qos(10_000)
STATS_QOS = _qos(10)


# -------------------------------------------------------------------------------- the program


def _is_green(state: str) -> bool:
    """A green phase as sumo-rl counts it: no yellow, and not all red/stop."""
    return "y" not in state and state.count("r") + state.count("s") != len(state)


def read_signal_plan(net: str, ts_id: str) -> list[float]:
    """Seconds each green of ``ts_id``'s first static program holds the signal, in program order.

    A green's share is its own duration plus the durations of the non-green phases that follow
    it up to the next green (cyclically). Empty when the net has no program for ``ts_id``.
    """
    phases: list[tuple[str, float]] = []
    for _, elem in ET.iterparse(net, events=("end",)):
        if elem.tag == "tlLogic" and elem.get("id") == ts_id:
            phases = [(p.get("state", ""), float(p.get("duration", "0"))) for p in elem.findall("phase")]
            break
    greens = [i for i, (state, _) in enumerate(phases) if _is_green(state)]
    shares: list[float] = []
    for n, i in enumerate(greens):
        nxt = greens[(n + 1) % len(greens)]
        total, j = phases[i][1], (i + 1) % len(phases)
        while j != nxt:
            total += phases[j][1]
            j = (j + 1) % len(phases)
        shares.append(total)
    return shares


@dataclass
class FixedTimePlan:
    """The controller's own program: hold each green for its share, then go to the next one."""

    shares: list[float]
    """Seconds per green (see :func:`read_signal_plan`)."""

    def phase(self, current: int, elapsed_s: float) -> int:
        """The green the program shows now, given the current green and seconds since it was selected."""
        if not self.shares or current >= len(self.shares):
            return current
        return (current + 1) % len(self.shares) if elapsed_s >= self.shares[current] - 1e-9 else current


# -------------------------------------------------------------------------------- SUMO side


def _import_sumo_rl(use_libsumo: bool) -> Any:
    """Import sumo-rl with SUMO_HOME set (from the eclipse-sumo wheel when installed)."""
    try:
        import sumo  # the eclipse-sumo wheel

        os.environ["SUMO_HOME"] = str(sumo.SUMO_HOME)
    except ImportError:
        if not os.environ.get("SUMO_HOME"):
            msg = "signal_controller_sim: SUMO not found: pip install eclipse-sumo libsumo sumo-rl"
            raise SystemExit(msg) from None
    if use_libsumo:
        os.environ["LIBSUMO_AS_TRACI"] = "1"
    else:
        os.environ.pop("LIBSUMO_AS_TRACI", None)
    import sumo_rl

    return sumo_rl


class Intersection:
    """One signalised intersection in SUMO, stepped one decision at a time through sumo-rl."""

    def __init__(self, args: argparse.Namespace) -> None:
        sumo_rl = _import_sumo_rl(not args.traci)
        self.args = args
        self.env = sumo_rl.SumoEnvironment(
            net_file=args.net,
            route_file=args.route,
            begin_time=args.begin,
            num_seconds=args.seconds,
            delta_time=args.delta_time,
            yellow_time=args.yellow,
            min_green=args.min_green,
            single_agent=True,
            reward_fn="diff-waiting-time",
            add_system_info=False,
            add_per_agent_info=False,
            sumo_warnings=False,
            additional_sumo_cmd="--no-step-log true",
        )
        if len(self.env.ts_ids) != 1:
            raise SystemExit(
                f"signal_controller_sim: {args.net} has {len(self.env.ts_ids)} traffic lights; this controller runs one"
            )
        self.ts_id: str = self.env.ts_ids[0]
        self.plan = FixedTimePlan(read_signal_plan(args.net, self.ts_id))
        self.obs = np.zeros(0)

    @property
    def ts(self) -> Any:
        """sumo-rl's TrafficSignal of the intersection."""
        return self.env.traffic_signals[self.ts_id]

    def reset(self, seed: int) -> np.ndarray:
        """Start an episode; return the first observation."""
        obs, _ = self.env.reset(seed=int(seed))
        if len(self.plan.shares) != self.ts.num_green_phases:
            self.plan = FixedTimePlan([])  # program and sumo-rl disagree on the greens: hold the phase
        self.obs = np.asarray(obs, dtype=np.float64)
        return self.obs

    @property
    def num_actions(self) -> int:
        """Number of green phases (the discrete action space)."""
        return int(self.ts.num_green_phases)

    def labels(self) -> list[str]:
        """One label per observation component (sumo-rl's default observation)."""
        lanes = list(self.ts.lanes)
        return (
            [f"phase:{k}" for k in range(self.num_actions)]
            + ["min_green"]
            + [f"density:{lane}" for lane in lanes]
            + [f"queue:{lane}" for lane in lanes]
        )

    def program_phase(self) -> int:
        """The green the controller's own program would select now."""
        return self.plan.phase(int(self.ts.green_phase), float(self.ts.time_since_last_phase_change))

    def sim_time(self) -> float:
        """Simulated seconds since the episode began."""
        return float(self.env.sim_step) - self.args.begin

    def step(self, phase: int) -> tuple[np.ndarray, float, bool, dict[str, float]]:
        """Run one decision with green ``phase``: (observation, reward, truncated, metrics)."""
        obs, reward, _terminated, truncated, _ = self.env.step(int(phase))
        self.obs = np.asarray(obs, dtype=np.float64)
        return self.obs, float(reward), bool(truncated), self.metrics()

    def metrics(self) -> dict[str, float]:
        """Network-wide measures at the decision instant."""
        vehicle = self.env.sumo.vehicle
        ids = vehicle.getIDList()
        speeds = [vehicle.getSpeed(v) for v in ids]
        waits = [vehicle.getAccumulatedWaitingTime(v) for v in ids]
        return {
            "mean_waiting_time": float(np.mean(waits)) if waits else 0.0,
            "mean_speed": float(np.mean(speeds)) if speeds else 0.0,
            "total_stopped": float(sum(1 for s in speeds if s < HALTING_SPEED)),
        }

    def close(self) -> None:
        """Stop SUMO."""
        try:
            self.env.close()
        except Exception:  # already closed / SUMO gone
            pass


# -------------------------------------------------------------------------------- ROS side


def _pack(parts: list[tuple[str, list[float]]]) -> Float64MultiArray:
    """A Float64MultiArray with a labelled dim per part (readers ignore the labels)."""
    msg = Float64MultiArray()
    data: list[float] = []
    for label, values in parts:
        dim = MultiArrayDimension()
        dim.label, dim.size, dim.stride = label, len(values), len(values)
        msg.layout.dim.append(dim)
        data.extend(float(v) for v in values)
    msg.layout.data_offset = 0
    msg.data = data
    return msg


@dataclass
class Counters:
    """What the controller counts (also the exit JSON)."""

    decisions: int = 0
    applied: int = 0
    fallbacks: int = 0
    dropped: int = 0
    dropped_by_kind: dict[str, int] = field(default_factory=dict)
    episodes: int = 0

    def drop(self, kind: str) -> None:
        """Count one dropped action message."""
        self.dropped += 1
        self.dropped_by_kind[kind] = self.dropped_by_kind.get(kind, 0) + 1


class SignalController:
    """The ROS face of the intersection: spec, observation, action, reward and stats."""

    def __init__(self, args: argparse.Namespace, sim: Intersection, context: Any) -> None:
        self.args = args
        self.sim = sim
        self.node = Node("signal_controller", namespace=args.ns, context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.count = Counters()
        self.state = "starting"
        self.episode = 0
        self.step_id = 0
        self.waiting_for: tuple[int, int] | None = None
        self.chosen: int | None = None
        self.stop_reason = ""
        self._last_stats = 0.0
        self._stats_readers = 0
        self._spec_pub = self.node.create_publisher(String, args.spec_topic, SPEC_QOS)
        self._obs_pub = self.node.create_publisher(Float64MultiArray, args.observation_topic, OBS_QOS)
        self._rew_pub = self.node.create_publisher(Float64MultiArray, args.reward_topic, REWARD_QOS)
        self._stats_pub = self.node.create_publisher(DiagnosticArray, args.stats_topic, STATS_QOS)
        self._action_sub = self.node.create_subscription(
            Float64MultiArray, args.action_topic, self._on_action, ACTION_QOS
        )

    # ------------------------------------------------------------ contract messages

    def spec_json(self) -> str:
        """The spec of the intersection (contract version 1)."""
        n = self.sim.num_actions
        labels = self.sim.labels()
        a = self.args
        return json.dumps(
            {
                "contract_version": CONTRACT_VERSION,
                "env": "sumo",
                "observation": {"size": len(labels), "labels": labels, "action_determined": list(range(n))},
                "action": {"kind": "discrete", "n": n},
                "reward_name": "diff-waiting-time",
                "metric_names": list(METRIC_NAMES),
                "episode_metrics": [],
                "decision_period_s": float(a.delta_time),
                "extra": {
                    "namespace": self.node.get_namespace(),
                    "ts_id": self.sim.ts_id,
                    "controller": "signal_controller_sim (stand-alone; fixed-time program fallback)",
                    "net": a.net,
                    "route": a.route,
                    "begin_s": a.begin,
                    "seconds": a.seconds,
                    "yellow_s": a.yellow,
                    "min_green_s": a.min_green,
                    "program_shares_s": list(self.sim.plan.shares),
                    "fallback": "the controller's own fixed-time program (each green for its share of the cycle)",
                    # Span of discounted returns of diff-waiting-time on such an intersection: a hint
                    # to value-distribution agents (their return support), not part of the contract.
                    "value_range": [float(a.value_range[0]), float(a.value_range[1])],
                },
            },
            sort_keys=True,
        )

    def publish_spec(self) -> None:
        """Latch the spec."""
        self._spec_pub.publish(String(data=self.spec_json()))

    def publish_observation(self, final: bool) -> None:
        """Observation ``(episode, step)`` of the current state."""
        header = [float(self.episode), float(self.step_id), self.sim.sim_time(), 1.0 if final else 0.0]
        self._obs_pub.publish(
            _pack([("header:episode,step,sim_time,final", header), ("observation", list(self.sim.obs))])
        )

    def publish_reward(
        self, reward: float, truncated: bool, fallback: bool, executed: int, metrics: dict[str, float]
    ) -> None:
        """Reward of decision ``(episode, step)`` with the action actually executed."""
        header = [
            float(self.episode),
            float(self.step_id),
            reward,
            0.0,
            1.0 if truncated else 0.0,
            1.0 if fallback else 0.0,
            self.sim.sim_time(),
        ]
        self._rew_pub.publish(
            _pack(
                [
                    ("header:episode,step,reward,terminated,truncated,fallback,sim_time", header),
                    ("action", [float(executed)]),
                    ("metrics:" + ",".join(METRIC_NAMES), [metrics[m] for m in METRIC_NAMES]),
                ]
            )
        )

    def publish_stats(self) -> None:
        """One ``controller`` status with the counters."""
        c = self.count
        values = {
            "state": self.state,
            "decisions": c.decisions,
            "applied": c.applied,
            "fallbacks": c.fallbacks,
            "dropped": c.dropped,
            "episode": self.episode,
            "step": self.step_id,
            "sim_time": f"{self.sim.sim_time():.1f}",
            **{f"dropped_{k}": v for k, v in sorted(c.dropped_by_kind.items())},
        }
        status = DiagnosticStatus()
        status.level = DiagnosticStatus.OK
        status.name = "controller"
        status.message = self.state
        status.hardware_id = self.node.get_namespace()
        status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        msg = DiagnosticArray()
        msg.header.stamp = self.node.get_clock().now().to_msg()
        msg.status = [status]
        self._stats_pub.publish(msg)
        self._last_stats = time.monotonic()

    # ------------------------------------------------------------ actions

    def _on_action(self, msg: Float64MultiArray) -> None:
        data = list(msg.data)
        if len(data) != 3 or msg.layout.data_offset != 0:
            self.count.drop("malformed")
            return
        if not all(math.isfinite(v) for v in data):
            self.count.drop("non_finite")
            return
        e, t, a = data
        if e < 0 or t < 0 or e != int(e) or t != int(t):
            self.count.drop("bad_id")
            return
        if a != int(a) or not 0 <= a < self.sim.num_actions:
            self.count.drop("out_of_range")
            return
        key = (int(e), int(t))
        if self.waiting_for is None or key != self.waiting_for:
            ref = self.waiting_for or (self.episode, self.step_id)
            self.count.drop("ahead" if key > ref else ("duplicate" if key == ref else "stale"))
            return
        self.chosen = int(a)  # the newest valid answer wins

    def tick(self, timeout_s: float) -> None:
        """Serve ROS callbacks for up to ``timeout_s``; publish stats when one second has passed or
        a new reader joined (the stats topic keeps nothing for late joiners)."""
        self.executor.spin_once(timeout_sec=max(0.0, timeout_s))
        readers = self._stats_pub.get_subscription_count()
        if time.monotonic() - self._last_stats >= 1.0 or readers > self._stats_readers:
            self.publish_stats()
        self._stats_readers = readers

    def wait_for_action(self, until: float, first_wins: bool) -> int | None:
        """Wait until the wall-clock ``until`` (or the first valid action) for this decision's action."""
        self.waiting_for, self.chosen = (self.episode, self.step_id), None
        while not self.stop_reason:
            left = until - time.monotonic()
            if left <= 0 or (first_wins and self.chosen is not None):
                break
            self.tick(min(left, 0.05))
        self.tick(0.0)  # anything already delivered
        chosen, self.waiting_for = self.chosen, None
        return chosen

    def wait_for_peers(self, timeout_s: float) -> None:
        """Before the first decision: wait up to ``timeout_s`` for a reader of the observation and
        reward topics and a writer on the action topic (0: start at once, as a real signal does)."""
        if timeout_s <= 0:
            return
        self.state = "waiting for peers"
        until = time.monotonic() + timeout_s
        while not self.stop_reason and time.monotonic() < until:
            if (
                self._obs_pub.get_subscription_count() > 0
                and self._rew_pub.get_subscription_count() > 0
                and self.node.count_publishers(self._action_sub.topic_name) > 0
            ):
                return
            self.tick(0.05)

    # ------------------------------------------------------------ main loop

    def run(self) -> None:
        """Decide until ``--decisions`` are done or a stop is requested."""
        a = self.args
        self.sim.reset(a.seed)
        self.publish_spec()
        self.publish_stats()
        self.wait_for_peers(a.wait_peers)
        self.state = "running"
        period = a.delta_time / a.speed
        grid = time.monotonic()
        k = 0
        while not self.stop_reason:
            if a.decisions and self.count.decisions >= a.decisions:
                self.stop_reason = "decisions"
                break
            self.publish_observation(final=False)
            k += 1
            until = grid + k * period if a.realtime else time.monotonic() + a.deadline_s
            chosen = self.wait_for_action(until, first_wins=not a.realtime)
            if self.stop_reason:
                break
            fallback = chosen is None
            executed = self.sim.program_phase() if chosen is None else chosen
            _, reward, truncated, metrics = self.sim.step(executed)
            self.count.decisions += 1
            self.count.fallbacks += int(fallback)
            self.count.applied += int(not fallback)
            self.publish_reward(reward, truncated, fallback, executed, metrics)
            self.step_id += 1
            if truncated:
                self.publish_observation(final=True)
                self.count.episodes += 1
                self.episode += 1
                self.step_id = 0
                self.sim.reset(a.seed + self.episode)
        self.state = "finished" if self.stop_reason == "decisions" else "stopped"
        self.publish_stats()
        self.tick(0.0)

    def summary(self) -> dict[str, Any]:
        """The exit JSON."""
        c = self.count
        return {
            "ns": self.node.get_namespace(),
            "decisions": c.decisions,
            "applied": c.applied,
            "fallbacks": c.fallbacks,
            "dropped": c.dropped,
            "dropped_by_kind": c.dropped_by_kind,
            "episodes_finished": c.episodes,
            "episode": self.episode,
            "step": self.step_id,
            "sim_time": round(self.sim.sim_time(), 1),
            "stopped_by": self.stop_reason or "error",
        }

    def close(self) -> None:
        """Release the ROS entities."""
        self.executor.remove_node(self.node)
        self.node.destroy_node()
        self.executor.shutdown(timeout_sec=0.5)


# -------------------------------------------------------------------------------- entry point


def build_parser() -> argparse.ArgumentParser:
    """The command line."""
    p = argparse.ArgumentParser(
        prog="signal_controller_sim.py",
        description="A stand-alone SUMO signal controller speaking the cea-ros contract.",
    )
    p.add_argument("--net", required=True, help="SUMO network (.net.xml) with one traffic light")
    p.add_argument("--route", required=True, help="SUMO route file(s) (.rou.xml, comma-separated)")
    p.add_argument("--begin", type=int, default=1000, help="simulated second episodes start at (default 1000)")
    p.add_argument("--seconds", type=int, default=2000, help="simulated seconds per episode (default 2000)")
    p.add_argument("--delta-time", type=int, default=5, help="simulated seconds per decision (default 5)")
    p.add_argument("--yellow", type=int, default=2, help="yellow seconds on a change (default 2)")
    p.add_argument("--min-green", type=int, default=5, help="min green seconds (default 5)")
    p.add_argument("--seed", type=int, default=0, help="SUMO seed of the first episode (default 0)")
    p.add_argument("--ns", default="junction7", help="namespace of the controller's topics (default junction7)")
    p.add_argument("--decisions", type=int, default=0, help="stop after N decisions (default 0: run until stopped)")
    p.add_argument("--realtime", action="store_true", help="pace decisions by wall time (delta_time / speed)")
    p.add_argument("--speed", type=float, default=1.0, help="with --realtime: simulated seconds per wall second")
    p.add_argument(
        "--deadline-s",
        type=float,
        default=0.2,
        help="without --realtime: wall seconds to wait for an action per decision (default 0.2)",
    )
    p.add_argument(
        "--wait-peers",
        type=float,
        default=0.0,
        help="wait up to S wall seconds for an agent (obs/reward readers, action writer) before starting",
    )
    p.add_argument(
        "--value-range",
        type=float,
        nargs=2,
        default=(-100.0, 100.0),
        metavar=("LO", "HI"),
        help="span of discounted returns announced in spec.extra (default -100 100)",
    )
    p.add_argument("--traci", action="store_true", help="run SUMO over TraCI instead of libsumo")
    for name in ("spec", "observation", "reward", "action", "stats"):
        p.add_argument(f"--{name}-topic", default=name, help=f"topic name, relative to --ns (default {name})")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the controller; 0 after ``--decisions``, 130 / 143 on SIGINT / SIGTERM, 2 on bad input."""
    full = list(sys.argv if argv is None else [sys.argv[0], *argv])
    parser = build_parser()
    args = parser.parse_args(remove_ros_args(full)[1:])
    if args.delta_time <= args.yellow or args.speed <= 0 or args.deadline_s < 0 or args.decisions < 0:
        parser.error("need delta-time > yellow, speed > 0, deadline-s >= 0, decisions >= 0")
    for name in ("net", "route"):
        for path in getattr(args, name).split(","):
            if not os.path.isfile(path.strip()):
                parser.error(f"--{name} {path!r} is not a file")

    context = rclpy.Context()
    rclpy.init(args=full, context=context, signal_handler_options=SignalHandlerOptions.NO)
    controller: SignalController | None = None
    sim: Intersection | None = None
    stopped_by = {"value": ""}

    def on_signal(signum: int, _frame: Any) -> None:
        stopped_by["value"] = signal.Signals(signum).name
        if controller is not None:
            controller.stop_reason = controller.stop_reason or stopped_by["value"]

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    code = 1
    try:
        sim = Intersection(args)
        try:
            controller = SignalController(args, sim, context)
        except Exception as exc:  # e.g. an invalid namespace or topic name
            print(f"signal_controller_sim: error: {' '.join(str(exc).split())}", file=sys.stderr)
            return 2
        if stopped_by["value"]:
            controller.stop_reason = stopped_by["value"]
        try:
            controller.run()
        finally:
            print(json.dumps(controller.summary()), flush=True)
        reason = controller.stop_reason
        code = {"SIGINT": 130, "SIGTERM": 143}.get(reason, 0)
    finally:
        if controller is not None:
            controller.close()
        if sim is not None:
            sim.close()
        rclpy.try_shutdown(context=context)
    return code


if __name__ == "__main__":
    raise SystemExit(main())
