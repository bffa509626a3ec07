"""Compile cost against universe size (issue 3): cost follows modules, not worlds.

Generates 3-DoV universes (robots x tasks x objects) with 10, 100 and 1,000
values per DoV — 10^3, 10^6 and 10^9 worlds, 30, 300 and 3,000 bank modules —
loads each (parse and resolve, reported separately) and times the compiler
passes on it (no torch instantiation). Per-module cost = pass time / bank
modules. Prints one JSON line: `scaling` = per-module cost at 1,000 values
over that at 10 (goal <= 2; a per-world compiler would be ~10^4 here), and
`ratio` = its inverse (> 1 means the per-module cost shrank).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import compodsl
from compodsl import passes
from compodsl.synthetic import universe_text


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=5, help="compiles per size (the fastest is kept)")
    args = ap.parse_args()
    rows = []
    for n in (10, 100, 1000):
        text = universe_text(n)
        t = time.perf_counter()
        spec = compodsl.parse(text, f"universe_{n}.compo")
        load_s = time.perf_counter() - t
        best = float("inf")
        per_pass: dict[str, float] = {}
        for _ in range(args.repeats if n < 1000 else max(2, args.repeats // 2)):
            c = passes.Compilation(spec)
            times = {}
            t0 = time.perf_counter()
            for name, fn, _ in passes.PASSES:
                t = time.perf_counter()
                c = fn(c)
                times[name] = time.perf_counter() - t
            total = time.perf_counter() - t0
            if total < best:
                best, per_pass = total, times
        assert c.coverage is not None
        modules = c.coverage.module_count
        rows.append({"values_per_dov": n, "worlds": c.need_worlds().size, "modules": modules,
                     "compile_ms": round(best * 1e3, 3), "per_module_us": round(best / modules * 1e6, 3),
                     "load_ms": round(load_s * 1e3, 1),
                     "passes_ms": {k: round(v * 1e3, 3) for k, v in per_pass.items()}})
        print(json.dumps(rows[-1]), flush=True)
    scaling = rows[-1]["per_module_us"] / rows[0]["per_module_us"]
    print(json.dumps({
        "bench": "compile_scale", "ratio": round(1 / scaling, 3), "scaling": round(scaling, 3), "goal_scaling": 2.0,
        "baseline": "compiler passes on a 3-DoV universe with 10 values per DoV (10^3 worlds), per bank module",
        "candidate": "the same passes with 1,000 values per DoV (10^9 worlds), per bank module",
        "load_avg": round(os.getloadavg()[0], 2), "rows": rows,
    }))


if __name__ == "__main__":
    main()
