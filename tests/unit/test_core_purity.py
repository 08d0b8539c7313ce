"""cea_ros.core must not import rclpy (nor msgs_py / sim_bridge): it is the pure algorithm."""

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
        "bad = sorted(k for k in sys.modules if k.split('.')[0] in ('rclpy', 'msgs_py', 'sim_bridge', 'std_msgs'))\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", f"cea_ros.core pulled in: {out.stdout.strip()}"
