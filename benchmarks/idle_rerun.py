"""Rerun, on an idle machine, the timing-critical parts of speed_vs_error.py: the 1200-disk
frame fit and the pepe side-by-side (moderate and high loads). Writes
benchmarks/results/speed_vs_error_idle.json with the load average recorded."""
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import speed_vs_error as sve  # noqa: E402

t0 = time.time()
load0 = os.getloadavg()
big = sve.big_frame(1200, subsample=2, n_starts=1)
pepe = sve.pepe_block(24)
out = {"note": "rerun of benchmarks/speed_vs_error.py parts on the idle 2-core machine",
       "load_avg_start": load0, "load_avg_end": os.getloadavg(), "wall_s": time.time() - t0,
       "big_frame": big, "pepe": pepe}
p = Path(__file__).resolve().parent / "results" / "speed_vs_error_idle.json"
p.write_text(json.dumps(out, indent=2, default=float))
print(json.dumps(out, indent=1, default=float)[:3000])
