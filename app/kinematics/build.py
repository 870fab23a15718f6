"""python -m app.kinematics.build: compile the C IK kernel (_ikc.c) into an extension module beside it.

Uses the system C compiler ($CC, else the one Python was built with, else cc or gcc) and Python's own
headers; no setuptools. Without a compiler it says so and exits 1: ik.solve then stays pure Python.
"""

from __future__ import annotations

import hashlib
import os
import shlex
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

SOURCE = Path(__file__).with_name("_ikc.c")
# -ffp-contract=off: no fused multiply-add, which would round a·b + c once where Python rounds twice.
FLAGS = ["-O2", "-shared", "-fPIC", "-ffp-contract=off"]


def target() -> Path:
    return SOURCE.with_name("_ikc" + sysconfig.get_config_var("EXT_SUFFIX"))


def find_compiler() -> list[str] | None:
    """The compiler command (with any flags it carries, as sysconfig's "gcc -pthread"), or None."""
    candidates = [os.environ.get("CC", ""), sysconfig.get_config_var("CC") or "", "cc", "gcc"]
    for cand in candidates:
        parts = shlex.split(cand)
        if parts and shutil.which(parts[0]):
            return parts
    return None


def main() -> int:
    cc = find_compiler()
    if cc is None:
        print("app.kinematics.build: no C compiler found ($CC, sysconfig CC, cc, gcc); "
              "ik.solve stays pure Python", file=sys.stderr)
        return 1
    out = target()
    # Build beside the target and rename: a process that has the old module loaded keeps its mapping.
    # (The temporary name matches the .gitignore pattern _ikc*.so, and no import looks for it.)
    tmp = out.with_name(f"_ikc.building-{os.getpid()}.so")
    # The source's digest goes into the module: ik.py leaves a build of another version unused.
    digest = hashlib.sha256(SOURCE.read_bytes()).hexdigest()
    cmd = [*cc, *FLAGS, f'-DIKC_SOURCE_SHA256="{digest}"']
    if sys.platform == "darwin":
        cmd += ["-undefined", "dynamic_lookup"]
    cmd += [f"-I{sysconfig.get_paths()['include']}", str(SOURCE), "-o", str(tmp), "-lm"]
    print(shlex.join(cmd))
    done = subprocess.run(cmd)
    if done.returncode != 0:
        tmp.unlink(missing_ok=True)
        print(f"app.kinematics.build: the compiler failed (exit {done.returncode})", file=sys.stderr)
        return 1
    os.replace(tmp, out)
    print(f"app.kinematics.build: built {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
