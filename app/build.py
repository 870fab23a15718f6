"""python -m app.build: compile the C kernels beside their sources, and load them (`load_kernel`).

- app/kinematics/_ikc.c: the single-pose IK (ik.solve);
- app/planning/_plan353c.c: the 3-5-3 joint scale, TCP peak and swarm fitness (poly353, pso);
- app/control/_rtcore.c: the real-time core of the setpoint stream (app.control.rtcore), a plain shared
  library loaded through ctypes: its thread never touches Python.

Uses the system C compiler ($CC, else the one Python was built with, else cc or gcc) and Python's own
headers; no setuptools. Without a compiler it says so and exits 1: the pure Python paths then run. Each
kernel carries its source's SHA-256, and its module leaves a build of another version of it unused.
"""

from __future__ import annotations

import ctypes
import hashlib
import importlib
import os
import shlex
import shutil
import subprocess
import sys
import sysconfig
from dataclasses import dataclass
from pathlib import Path
from typing import Any

_APP = Path(__file__).resolve().parent


@dataclass(frozen=True)
class Kernel:
    source: Path
    digest_macro: str  # the C macro that receives the source's SHA-256
    flags: tuple[str, ...] = ()  # after FLAGS
    library: bool = False  # a plain shared library for ctypes, not an extension module
    digest_symbol: str = ""  # a library's function that returns the digest it was built with

    @property
    def module(self) -> str:
        """The extension module's import name (app.kinematics._ikc)."""
        return ".".join(self.source.relative_to(_APP.parent).with_suffix("").parts)

    @property
    def name(self) -> str:
        return self.source.stem

    def target(self) -> Path:
        suffix = ".so" if self.library else sysconfig.get_config_var("EXT_SUFFIX")
        return self.source.with_name(self.name + suffix)


KERNELS = (
    Kernel(_APP / "kinematics" / "_ikc.c", "IKC_SOURCE_SHA256"),
    # -O3: the planning kernel's loops over joints and samples unrolled (no change to any result).
    Kernel(_APP / "planning" / "_plan353c.c", "PLAN353C_SOURCE_SHA256", ("-O3",)),
    Kernel(_APP / "control" / "_rtcore.c", "RTCORE_SOURCE_SHA256", ("-pthread", "-Wall", "-Wextra"), library=True,
           digest_symbol="rt_source_sha256"),
)
IKC, PLAN353C, RTCORE = KERNELS
SOURCE = KERNELS[0].source  # the IK kernel's, as before there were two
# -ffp-contract=off: no fused multiply-add, which would round a·b + c once where Python rounds twice.
FLAGS = ["-O2", "-shared", "-fPIC", "-ffp-contract=off"]


def target() -> Path:
    return KERNELS[0].target()


def load_kernel(kernel: Kernel) -> tuple[Any, str | None]:
    """(the built kernel, None), or (None, why not in words): not built, not loadable, or built from another
    version of its source than the one beside it (a build not redone after a change), so the Python path runs.
    An extension module is imported; a library is opened with ctypes."""
    digest = hashlib.sha256(kernel.source.read_bytes()).hexdigest() if kernel.source.exists() else None
    redo = "(python -m app.build)"
    if kernel.library:
        target = kernel.target()
        if not target.exists():
            return None, f"{target.name} is not built {redo}"
        try:
            lib = ctypes.CDLL(str(target))
        except OSError as e:
            return None, f"{target.name} does not load: {e}"
        fn = getattr(lib, kernel.digest_symbol)
        fn.restype = ctypes.c_char_p
        if digest is not None and fn().decode() != digest:
            return None, f"{target.name} was built from another version of {kernel.source.name} {redo}"
        return lib, None
    try:
        mod = importlib.import_module(kernel.module)
    except ImportError:
        return None, f"{kernel.module} is not built {redo}"
    if digest is not None and getattr(mod, "SOURCE_SHA256", None) != digest:
        return None, f"{kernel.module} was built from another version of {kernel.source.name} {redo}"
    return mod, None


def find_compiler() -> list[str] | None:
    """The compiler command (with any flags it carries, as sysconfig's "gcc -pthread"), or None."""
    candidates = [os.environ.get("CC", ""), sysconfig.get_config_var("CC") or "", "cc", "gcc"]
    for cand in candidates:
        parts = shlex.split(cand)
        if parts and shutil.which(parts[0]):
            return parts
    return None


def build(cc: list[str], kernel: Kernel) -> bool:
    out = kernel.target()
    # Build beside the target and rename: a process that has the old module loaded keeps its mapping.
    # (The temporary name matches the target's .so pattern, and no import looks for it.)
    tmp = out.with_name(f"{kernel.name}.building-{os.getpid()}.so")
    # The source's digest goes into the module: its Python side leaves a build of another version unused.
    digest = hashlib.sha256(kernel.source.read_bytes()).hexdigest()
    cmd = [*cc, *FLAGS, *kernel.flags, f'-D{kernel.digest_macro}="{digest}"']
    if sys.platform == "darwin":
        cmd += ["-undefined", "dynamic_lookup"]
    if not kernel.library:
        cmd.append(f"-I{sysconfig.get_paths()['include']}")
    cmd += [str(kernel.source), "-o", str(tmp), "-lm"]
    print(shlex.join(cmd))
    done = subprocess.run(cmd)
    if done.returncode != 0:
        tmp.unlink(missing_ok=True)
        print(f"app.build: the compiler failed on {kernel.source.name} (exit {done.returncode})",
              file=sys.stderr)
        return False
    os.replace(tmp, out)
    print(f"app.build: built {out}")
    return True


def main() -> int:
    cc = find_compiler()
    if cc is None:
        print("app.build: no C compiler found ($CC, sysconfig CC, cc, gcc); "
              "ik.solve and the 3-5-3 planning stay pure Python, the setpoint stream the Python loop", file=sys.stderr)
        return 1
    ok = [build(cc, k) for k in KERNELS]  # every kernel, even after one fails
    return 0 if all(ok) else 1


if __name__ == "__main__":
    raise SystemExit(main())
