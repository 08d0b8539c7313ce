"""Build the optional AMX nearest-neighbour kernel: ``cea_ros/core/_native/nn_amx.c`` -> ``libnn_amx.so``.

    python scripts/build_native.py          # `make install` runs it

Needs a C compiler with AMX intrinsics (gcc >= 11 or clang >= 12). Without it, or on a CPU
without AMX, nothing breaks: the augmenter's search uses torch (``nn_backend="auto"``). Exit 0
when built, 1 (with the reason on one line) when not.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOURCE = ROOT / "cea_ros" / "core" / "_native" / "nn_amx.c"
TARGET = SOURCE.with_name("libnn_amx.so")
FLAGS = ["-O3", "-std=c11", "-fPIC", "-shared", "-Wall"]
"""No -m flags: the AVX-512/AMX functions carry their own target attribute (see nn_amx.c)."""


def main() -> int:
    cc = os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc") or shutil.which("clang")
    if cc is None:
        print("build_native: no C compiler found (install gcc); the torch search will be used", file=sys.stderr)
        return 1
    tmp = TARGET.with_suffix(".so.tmp")
    cmd = [cc, *FLAGS, "-o", str(tmp), str(SOURCE)]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        first = (res.stderr.strip().splitlines() or ["(no message)"])[0]
        print(f"build_native: {cc} failed ({first}); the torch search will be used", file=sys.stderr)
        return 1
    tmp.replace(TARGET)  # atomic: a running process never loads a half-written library
    print(f"build_native: built {TARGET.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
