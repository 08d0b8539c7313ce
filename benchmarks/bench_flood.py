"""Flood benchmark: malformed messages at rising rates into a running stack (issue 13 F).

    python benchmarks/bench_flood.py --rates 0,1000,3000,10000 --steps 3000 --out runs/flood
    python benchmarks/bench_flood.py --modes processes --rates 10000 --steps 3000 --out runs/flood -- --algo rdqn

For every mode (``composed``: the one-process stack; ``processes``: a process per node) and every
rate, it starts ``run_stack.py --env fake`` (arguments after ``--`` go to it; the random stand-in
agent unless they say otherwise) in its own ROS domain, waits until it hears the bridge's spec, and then, from
this process, publishes malformed messages at the rate until the run ends, tagged with the run's
stream (read off its spec, as anyone on the domain can): in turn an observation
holding NaN (the agent's ``dropped_malformed``), an action for an episode that does not exist (the
bridge's ``dropped_ahead``) and a reward too short to decode (the agent's and the trainer's
``dropped_malformed``). Each line reports the rate reached, the messages the stack counted as
dropped, the bridge's fallbacks and re-sends, its wait for each action (observation out -> action
taken, p50/p99 over the last 1000 decisions), the agent's act latency p99, decisions per second,
and whether the trainer recorded every step. Target (the issue): no fallback at 10 000 messages/s.
Exit 1 when a run failed or recorded nothing.
"""

from __future__ import annotations

import array
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from cea_app.cli import OneLineParser
from msgs_py.spec import EnvSpec

ROOT = Path(__file__).resolve().parents[1]
MODES = ("composed", "processes")


def cpu_model() -> str:
    """The CPU's model name and whether it has AMX (from /proc/cpuinfo)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return os.uname().machine
    name = next((ln.split(":", 1)[1].strip() for ln in text.splitlines() if ln.startswith("model name")), "?")
    return f"{name}, {os.cpu_count()} cores, {'AMX' if 'amx_tile' in text else 'no AMX'}"


def parse_rates(text: str) -> list[int]:
    """``0,1000,10000`` -> ints >= 0 (ValueError, naming the bad one, otherwise)."""
    rates = []
    for part in text.split(","):
        if not part.strip().isdigit():
            raise ValueError(f"--rates takes comma-separated whole numbers of messages per second, got {part!r}")
        rates.append(int(part))
    return rates


class Flooder:
    """A separate ROS participant that publishes malformed messages into namespace ``fake``."""

    def __init__(self, domain: int) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from std_msgs.msg import Float64MultiArray, String

        from msgs_py.codecs import decode_stats
        from msgs_py.topics import HOT_QOS, REWARD_QOS, SPEC_READER_QOS, STATS_QOS, Topics

        t = Topics.of("fake")
        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.node = rclpy.create_node("flooder", context=self.ctx)
        self.stats: dict[str, dict[str, str]] = {}
        self.node.create_subscription(DiagnosticArray, t.stats, lambda m: self.stats.update(decode_stats(m)), STATS_QOS)
        self.spec: EnvSpec | None = None  # latched: heard as soon as the bridge is discovered
        self.node.create_subscription(String, t.spec, self._on_spec, SPEC_READER_QOS)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)

        def msg(values: list[float]) -> Float64MultiArray:
            m = Float64MultiArray()
            m.data = array.array("d", values)
            return m

        pubs = [
            self.node.create_publisher(Float64MultiArray, t.observation, HOT_QOS),
            self.node.create_publisher(Float64MultiArray, t.action, HOT_QOS),
            self.node.create_publisher(Float64MultiArray, t.reward, REWARD_QOS),
        ]
        self._pubs = pubs
        self._msgs = [msg([0, 0, 0, 0, float("nan"), 0, 0, 0]), msg([999_999, 0, 1]), msg([0, 0])]
        self._out = list(zip(pubs, self._msgs))
        self.sent = 0

    def _on_spec(self, msg: Any) -> None:
        from msgs_py.codecs import decode_spec
        from msgs_py.errors import ContractError

        try:
            self.spec = decode_spec(msg)
        except ContractError:
            pass

    def copy_stream(self) -> str:
        """Tag the flood with the run's stream, read off its spec (as anyone on the domain can),
        so that it reaches the decoders instead of the stream check."""
        from msgs_py.codecs import tag_stream

        stream = self.spec.stream if self.spec else ""
        self._out = list(zip(self._pubs, [tag_stream(m, stream) for m in self._msgs]))
        return stream

    def spin(self, seconds: float) -> None:
        """Hear the stats for about ``seconds``."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.ex.spin_once(timeout_sec=0.01)

    def flood(self, rate: int, until: Any) -> float:
        """Publish at ``rate`` messages per second until ``until()``; returns the seconds flooded."""
        t0 = time.monotonic()
        last_spin = t0
        while not until():
            now = time.monotonic()
            due = int(rate * (now - t0)) - self.sent
            for _ in range(min(due, 2000)):
                pub, m = self._out[self.sent % 3]
                pub.publish(m)
                self.sent += 1
            if now - last_spin > 0.2:
                self.ex.spin_once(timeout_sec=0)
                last_spin = now
            if due <= 0:
                time.sleep(0.0005)
        return time.monotonic() - t0

    def close(self) -> None:
        """Leave the domain."""
        self.ex.shutdown()
        self.node.destroy_node()
        self.ctx.try_shutdown()


def one_run(
    mode: str, rate: int, steps: int, out: Path, domain: int, extra: list[str], max_s: float = 300.0
) -> dict[str, Any]:
    """Run the stack once under a flood of ``rate``; the figures of the run."""
    run_dir = out / mode / f"rate-{rate}"
    cmd = [sys.executable, "-m", "cea_app.train", "--env", "fake", "--steps", str(steps)]
    cmd += ["--run-dir", str(run_dir), "--no-progress", *(["--processes"] if mode == "processes" else [])]
    cmd += extra if "--algo" in extra else ["--algo", "random", *extra]
    env = {**os.environ, "ROS_DOMAIN_ID": str(domain)}
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    flooder = Flooder(domain)
    run_dir.mkdir(parents=True, exist_ok=True)
    log = (run_dir / "stack.log").open("wb")  # the stack's log, for a run that went wrong
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT, env=env)
    try:
        deadline = time.monotonic() + 120
        while proc.poll() is None and flooder.spec is None and time.monotonic() < deadline:
            flooder.spin(0.05)
        flooder.copy_stream()
        end = time.monotonic() + max_s
        flooded = flooder.flood(rate, lambda: proc.poll() is not None or time.monotonic() > end) if rate else 0.0
        try:
            proc.wait(timeout=max(end - time.monotonic(), 0) + 60)
        except subprocess.TimeoutExpired:
            proc.kill()
            return {"mode": mode, "rate": rate, "error": f"the run did not end within {max_s:.0f} s (hung?)"}
    finally:
        if proc.poll() is None:
            proc.kill()
        flooder.close()
        log.close()
    err = (run_dir / "stack.log").read_text(errors="replace")
    try:
        summary = json.loads((run_dir / "summary.json").read_text())
    except (OSError, ValueError):
        tail = err.strip().splitlines()[-1:] or ["(no stderr)"]
        return {"mode": mode, "rate": rate, "error": f"run_stack exited {proc.returncode}: {tail[0]}"}
    bridge = summary.get("node_stats", {}).get("bridge", {})
    agent = summary.get("node_stats", {}).get("agent", {})

    def num(d: dict[str, str], key: str) -> float:
        try:
            return float(d.get(key, "nan"))
        except ValueError:
            return float("nan")

    run_s = num(bridge, "run_s")
    dropped = sum(num(d, k) for d in (bridge, agent) for k in d if k.startswith("dropped_"))
    dropped += sum(summary.get("trainer_drops", {}).values())
    return {
        "mode": mode,
        "rate": rate,
        "rate_reached": round(flooder.sent / flooded) if flooded else 0,
        "sent": flooder.sent,
        "dropped_counted": int(dropped),
        "steps": summary.get("steps", 0),
        "recorded_all": summary.get("steps", 0) >= steps and proc.returncode == 0,
        "exit": proc.returncode,
        "why": next((ln for ln in reversed(err.splitlines()) if ln.startswith("run_stack")), "")
        if proc.returncode
        else "",
        "fallbacks": int(num(bridge, "fallbacks")),
        "resends": int(num(bridge, "resends")),
        "action_wait_ms_p50": num(bridge, "action_wait_ms_p50"),
        "action_wait_ms_p99": num(bridge, "action_wait_ms_p99"),
        "act_latency_ms_p99": num(agent, "act_latency_ms_p99"),
        "decisions_per_s": round(num(bridge, "steps") / run_s, 1) if run_s > 0 else float("nan"),
    }


def main(argv: list[str] | None = None) -> int:
    """Run every (mode, rate) and print one line each (``--json``: JSON lines)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1 :] if "--" in argv else []
    own = argv[: argv.index("--")] if "--" in argv else argv
    p = OneLineParser(prog="bench_flood.py", description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--rates", default="0,1000,3000,10000", help="messages per second, comma-separated")
    p.add_argument("--modes", default=",".join(MODES), help=f"comma-separated; valid: {', '.join(MODES)}")
    p.add_argument("--steps", type=int, default=3000, help="decisions per run")
    p.add_argument("--out", required=True, help="folder for the runs")
    p.add_argument("--domain", type=int, default=70, help="ROS_DOMAIN_ID of the first run (one per run)")
    p.add_argument("--max-s", type=float, default=300.0, help="longest flood of one run; then it is stopped")
    p.add_argument("--json", action="store_true", help="JSON lines instead of a table")
    args = p.parse_args(own)
    try:
        rates = parse_rates(args.rates)
    except ValueError as exc:
        p.error(str(exc))
    modes = [m for m in args.modes.split(",") if m]
    bad = [m for m in modes if m not in MODES]
    if bad or not modes:
        p.error(f"--modes {args.modes!r}: valid: {', '.join(MODES)}")
    if args.steps < 1:
        p.error("--steps must be >= 1")
    print(f"# {cpu_model()}; fake env, {args.steps} decisions per run", flush=True)
    failed = 0
    for i, (mode, rate) in enumerate((m, r) for m in modes for r in rates):
        res = one_run(mode, rate, args.steps, Path(args.out), args.domain + i, extra, args.max_s)
        failed += int("error" in res or not res["steps"])
        if args.json or "error" in res:
            print(json.dumps(res), flush=True)
            continue
        print(
            f"{mode:9s} rate {rate:6d}/s reached {res['rate_reached']:6d}/s  dropped {res['dropped_counted']:7d}  "
            f"fallbacks {res['fallbacks']:3d}  resends {res['resends']:3d}  action wait p50/p99 "
            f"{res['action_wait_ms_p50']:.2f}/{res['action_wait_ms_p99']:.2f} ms  act p99 "
            f"{res['act_latency_ms_p99']:.2f} ms  {res['decisions_per_s']:.0f} decisions/s  "
            f"recorded all: {res['recorded_all']}",
            flush=True,
        )
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
