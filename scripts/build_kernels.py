"""Build the package's compiled kernels ahead of time (see mi_normalmap/_aot.py).

Usage: python scripts/build_kernels.py [--jobs N] [--check] [MODULE ...]

Each kernel module is compiled in a process of its own (N at once, default 2); a module whose
extension is already built from its current source is skipped. ``--check`` only reports.
A failed build is reported and leaves that module on Numba's JIT (exit code 1).
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor

from mi_normalmap import _aot


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("modules", nargs="*", default=list(_aot.KERNEL_MODULES))
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--check", action="store_true", help="report, build nothing")
    ap.add_argument("--force", action="store_true", help="rebuild modules already built")
    args = ap.parse_args()
    todo = [m for m in args.modules if args.force or not _aot.extension_path(m).is_file()]
    if not todo and not args.check:
        print(f"mi-normalmap setup: {len(args.modules)} kernel modules built ahead of time, "
              f"up to date ({_aot.build_dir()})")
        return 0
    for m in args.modules:
        print(f"  {m}: {'to build' if m in todo else 'built'} ({_aot.extension_path(m).name})")
    if args.check:
        return 1 if todo else 0

    def one(m):
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-c",
                            f"from mi_normalmap import _aot; print(_aot.build({m!r}))"],
                           capture_output=True, text=True)
        return m, r, time.perf_counter() - t0

    failed = 0
    print(f"mi-normalmap setup: building {len(todo)} kernel modules ahead of time "
          f"(numba.pycc, a C compiler; about a minute)")
    with ThreadPoolExecutor(max(1, args.jobs)) as pool:
        for m, r, dt in pool.map(one, todo):
            if r.returncode == 0:
                print(f"  built {m} in {dt:.1f} s")
            else:
                failed += 1
                print(f"  FAILED {m} ({dt:.1f} s): Numba's JIT will be used\n{r.stderr[-3000:]}",
                      file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
