"""cea_ros.core must not import rclpy (nor msgs_py / node_common / sim_bridge): it is the pure
algorithm; and the packages import each other only as the layout's rule says."""

import pkgutil
import subprocess
import sys

import cea_ros.core


def test_importing_every_core_module_imports_no_rclpy() -> None:
    mods = [m.name for m in pkgutil.walk_packages(cea_ros.core.__path__, "cea_ros.core.")]
    assert "cea_ros.core.agent" in mods and "cea_ros.core.buffers.base" in mods
    code = (
        "import importlib, sys\n"
        f"for m in {mods!r}: importlib.import_module(m)\n"
        "banned = ('rclpy', 'msgs_py', 'node_common', 'sim_bridge', 'std_msgs')\n"
        "bad = sorted(k for k in sys.modules if k.split('.')[0] in banned)\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", f"cea_ros.core pulled in: {out.stdout.strip()}"


ALLOWED = {
    "msgs_py": set(),
    "node_common": {"msgs_py"},
    "sim_bridge": {"msgs_py", "node_common"},
    "cea_ros": {"msgs_py", "node_common"},
}
"""Which of the project's packages each package may import (the layout's import rule)."""


def test_the_import_rule_between_the_packages() -> None:
    import ast
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    bad = []
    for pkg, allowed in ALLOWED.items():
        for path in (root / pkg).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
                if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                    names = [node.module]
                for name in names:
                    top = name.split(".")[0]
                    if top in ALLOWED and top != pkg and top not in allowed:
                        bad.append(f"{path.relative_to(root)} imports {name}")
    assert not bad, bad


def test_the_bridge_step_protocol_imports_no_rclpy() -> None:
    code = (
        "import sys, sim_bridge.stepper\n"
        "print(','.join(sorted(k for k in sys.modules if k.split('.')[0] == 'rclpy')))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", f"sim_bridge.stepper pulled in: {out.stdout.strip()}"
