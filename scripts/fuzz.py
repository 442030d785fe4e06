"""`make fuzz`: schemathesis against a `teletune serve` of its own, with random seeds, longer
than the suite's fixed-seed runs (tests/test_api.py). Prints each round's seed and result;
exits 1 if any round found a 5xx (its output says which request)."""

from __future__ import annotations

import argparse
import random
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tests.test_api import Server, fuzz


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--examples", type=int, default=200, help="test cases per operation and phase")
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    failed = 0
    with tempfile.TemporaryDirectory() as tmp:
        s = Server(Path(tmp) / "data", "--no-dashboard")
        try:
            for r in range(args.rounds):
                seed = random.SystemRandom().randrange(2**31)
                out = fuzz(s.url, Path(tmp), seed, args.examples)
                ok = out.returncode == 0
                failed += not ok
                print(f"round {r + 1}/{args.rounds}: seed {seed}: {'no 5xx' if ok else 'FAILED'}", flush=True)
                if not ok:
                    print(out.stdout[-6000:], out.stderr[-2000:])
                s.client.post("/api/estop")
        finally:
            s.stop()
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
