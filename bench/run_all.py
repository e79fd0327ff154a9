"""Run every benchmark script in bench/ in turn (``make bench``).

Each script prints its own table; this runner only sequences them and reports
which failed. Long ones (the 10^6-frame fuzz, full experiment suites) take
minutes: run a single script directly to iterate.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main() -> int:
    scripts = sorted(p for p in HERE.glob("*.py") if p.name != "run_all.py")
    failed = []
    for p in scripts:
        print(f"\n=== {p.name} ===", flush=True)
        t0 = time.perf_counter()
        rc = subprocess.call([sys.executable, str(p)], cwd=HERE.parent)
        print(f"--- {p.name}: exit {rc}, {time.perf_counter() - t0:.1f} s", flush=True)
        if rc:
            failed.append(p.name)
    print("\nfailed: " + (", ".join(failed) if failed else "none"))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
