"""`make bench`: every benchmark in bench/, one after another, each printing its own side-by-side table."""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

BENCHES = ["bench_engine.py", "bench_sim.py", "bench_ulap.py", "bench_train.py", "bench_eval.py", "bench_remote.py",
           "bench_proxy.py", "bench_cluster.py"]


def main() -> int:
    here = Path(__file__).resolve().parent
    failed = []
    for name in BENCHES:
        path = here / name
        if not path.is_file():
            continue
        print(f"\n## {name}\n", flush=True)
        t0 = time.time()
        rc = subprocess.call([sys.executable, str(path)])
        print(f"({name}: {time.time() - t0:.0f} s, exit {rc})", flush=True)
        if rc:
            failed.append(name)
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
