"""Cost of one evaluation of the passive-decomposition law: Chapter 7 (two Omnis) and
Chapter 8 (Omni 2-DOF master, planar RRR slave with the null-space torque).

Baseline: the same law in plain NumPy (``PassiveDecompositionLaw.reference_compute``), timed in
the same run on the same states. Compiled: ``compute`` (the numba kernel of
``controllers.teleop_kernel`` plus its Python wrapper) and the bare kernel call. The realtime loop's
budget is 1 ms for law, plant and telemetry together. Run: .venv/bin/python benchmarks/teleop_law.py
"""

from __future__ import annotations

import time

import numpy as np

from controllers import teleop_kernel as _teleop
from controllers.passive_decomposition import PassiveDecompositionLaw
from robots import get_robot
from robots.pair import PairRobot


def per_call_us(fn, states, repeats: int = 5) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for s in states:
            fn(*s)
        best = min(best, (time.perf_counter() - t0) / len(states))
    return best * 1e6


def main() -> None:
    rng = np.random.default_rng(0)
    print("passive-decomposition law, one evaluation (best of 5 passes over 2000 seeded states)")
    print(f"{'case':<34} {'NumPy':>10} {'compute()':>10} {'kernel':>10} {'speed-up':>9}")
    for label, m, s in (("Ch7: omni -> omni", "omni", "omni"), ("Ch8: omni_2d -> planar_rrr", "omni_2d", "planar_rrr")):
        pair = PairRobot(get_robot(m), get_robot(s))
        law = PassiveDecompositionLaw(pair)
        lo, hi = pair.limits.q_min + 0.1, pair.limits.q_max - 0.1
        states = [(0.0, rng.uniform(lo, hi), rng.normal(size=pair.n), rng.normal(size=(1, pair.n)) * 1e-3, np.zeros(0))
                  for _ in range(2000)]
        law.compute(*states[0])  # compile / load from cache
        ref_us = per_call_us(law.reference_compute, states[:400])
        comp_us = per_call_us(law.compute, states)
        P1, P2, i1, i2 = pair.master.P, pair.slave.P, pair.master.model_id, pair.slave.model_id
        kstates = [(i1, P1, i2, P2, q, qd, r[0].copy(), law._Amap, law._xoff, law._G, law._cfg, law._sub, law._lim2)
                   for _, q, qd, r, _ in states]
        kern_us = per_call_us(_teleop.pd_eval, kstates)
        print(f"{label:<34} {ref_us:8.1f}us {comp_us:8.1f}us {kern_us:8.1f}us {ref_us / comp_us:8.1f}x")


if __name__ == "__main__":
    main()
