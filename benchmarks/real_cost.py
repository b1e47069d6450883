"""The cost of the real-image model (issue 19's "<= 2x the point-load fit"): Step09 frames
solved with every optional term off and with the ``photograph`` preset, alternating, in one
process. The first pass compiles; the second, warm, is the figure reported (a user's second
and later frames). Per frame and setting: solve time (s), fit correlation, the terms kept and
each term's own time. Writes ``benchmarks/results/real_cost.json``.

    python benchmarks/real_cost.py [--frames 1 2 3 4] [--passes 2]
"""
from __future__ import annotations

import argparse
import os
import sys

from photojax.files import write_json_atomic
from real_model import REAL, ROOT, SETTINGS, TERMS  # the Step09 settings of the quality benchmark
from real_model import S9 as CFG


def solve(path, label):
    from photojax.pipeline.frame import solve_image

    s = solve_image(path, {**CFG, "solver": SETTINGS[label]}).summary
    return {"solve_s": s["timings_s"]["solve"], "fit_correlation": s["fit_correlation"], "model_terms": s["model_terms"],
            "term_s": {t: (s.get(t) or {}).get("time_s") for t in TERMS}}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", nargs="*", type=int, default=[1, 2, 3, 4])
    p.add_argument("--passes", type=int, default=2)
    a = p.parse_args(argv)
    paths = {f: REAL / "step09" / f"Step09-000{f}.tif" for f in a.frames}
    if not all(q.exists() for q in paths.values()):
        print("../shared/data/real/step09 absent: nothing measured")
        return 0
    out = {"machine": f"{os.cpu_count()} CPU cores, load average {os.getloadavg()[0]:.2f} at the start",
           "passes": []}
    for k in range(a.passes):
        rows = {}
        for f, path in paths.items():
            rows[f] = {label: solve(path, label) for label in SETTINGS}
            rows[f]["ratio"] = rows[f]["photograph"]["solve_s"] / rows[f]["point"]["solve_s"]
            print(f"pass {k + 1} frame {f}: point {rows[f]['point']['solve_s']:.1f} s, photograph "
                  f"{rows[f]['photograph']['solve_s']:.1f} s ({rows[f]['ratio']:.2f}x), terms "
                  f"{rows[f]['photograph']['term_s']}", flush=True)
        out["passes"].append(rows)
    out["load_average_end"] = os.getloadavg()[0]
    path = ROOT / "benchmarks" / "results" / "real_cost.json"
    write_json_atomic(path, out)
    print("wrote", path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
