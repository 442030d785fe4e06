"""What the kernels' cold compilation costs, per compiled function: numba's event API
(``numba.core.event``, kind ``numba:compile``) around a cold ``teletune precompile`` in one
process, with numba's cache pointed at an empty temporary directory.

Prints the ten costliest compilations by their own time (a function's compile time less the
compilations it triggered inside it) and by their inclusive time, and the total. Run it on a
quiet machine; it takes minutes::

    .venv/bin/python benchmarks/compile_cost.py [--top 10] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

CHILD = r"""
import json, sys, time
import numba.core.event as ev
events = []

class L(ev.Listener):
    def on_start(self, e):
        events.append((time.perf_counter(), "start", e.data))
    def on_end(self, e):
        events.append((time.perf_counter(), "end", e.data))

ev.register("numba:compile", L())
t0 = time.perf_counter()
from teletune.precompile import precompile
precompile(jobs=1)
total = time.perf_counter() - t0
stack, own, incl, count = [], {}, {}, {}
for t, kind, data in events:
    disp = data.get("dispatcher")
    name = f"{disp.py_func.__module__}.{disp.py_func.__qualname__}" if disp is not None else "?"
    if kind == "start":
        stack.append([name, t, 0.0])
    else:
        n, t_start, children = stack.pop()
        d = t - t_start
        incl[n] = incl.get(n, 0.0) + d
        own[n] = own.get(n, 0.0) + d - children
        count[n] = count.get(n, 0) + 1
        if stack:
            stack[-1][2] += d
print(json.dumps({"total_s": total, "own": own, "inclusive": incl, "count": count}))
"""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--top", type=int, default=10)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, TELETUNE_CACHE_DIR=cache)
        t0 = time.perf_counter()
        p = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, env=env)
        wall = time.perf_counter() - t0
    if p.returncode != 0:
        print(p.stderr[-4000:], file=sys.stderr)
        return 1
    res = json.loads(p.stdout.strip().splitlines()[-1])
    res["wall_s"] = wall
    if args.json:
        print(json.dumps(res))
        return 0
    own, incl, count = res["own"], res["inclusive"], res["count"]
    print(f"cold compilation of every built-in scenario's kernels, one process: {res['total_s']:.1f} s "
          f"({sum(own.values()):.1f} s inside numba's compiler, {len(own)} functions)")
    print(f"\n{'own [s]':>8} {'incl [s]':>9} {'signatures':>10}  function")
    for name in sorted(own, key=lambda n: -own[n])[: args.top]:
        print(f"{own[name]:8.1f} {incl[name]:9.1f} {count[name]:10d}  {name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
