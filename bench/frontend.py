"""Front-end cost against lark's bare parse of the same text (issue 2).

Generates a spec library of N lines (elements, lets, scenes, observations,
costs, dovs, universes, archs, modules, constraints, skills, tasks, train and
evaluate blocks, comments — every construct), then times, in one run:

- baseline: lark's bare LALR parse of the text into a parse tree (same grammar,
  same lexer), no AST, no resolution;
- candidate: the full front end — parse with the inline AST builder, resolve
  every name, validate every kind call against its schema, build the IR.

Prints one JSON line; `ratio` = bare-parse time / front-end time (goal >= 1/1.5),
and `scaling` = front-end time per line at 10,000 lines over that at 1,000
(goal <= 1.3).
"""

from __future__ import annotations

import argparse
import gc
import json
import time
from collections.abc import Callable

from compodsl.parser import bare_lark_parser, lark_parser, parse_source
from compodsl.resolve import resolve_source

COLORS = ["red", "green", "yellow", "black", "white", "blue"]


def chunk(i: int) -> str:
    """One self-contained group of declarations, about 50 lines."""
    c = COLORS[i % len(COLORS)]
    return f"""
# ---- group {i} -------------------------------------------------------------
let c{i} = rgba({(i % 10) / 10}, 0.5, {(i % 7) / 7:.3f}, 1)
let span{i} = -{i % 5 + 1} * 0.25 + 2
robot arm{i}a = planar_arm(links = [0.4, 0.4, 0.4], torque_limit = 2.0)
robot arm{i}b = planar_arm(links = [0.3, 0.3, 0.3, 0.3], torque_limit = 2.0, color = c{i})
element ground{i} = floor(size = [4, 4])
element blk{i}a = block(size = 0.2, color = c{i}, place = uniform(x = [-1, 1], y = [-1, 1]))
element blk{i}b = block(size = 0.15, color = rgba(1, 0, 0, 1), place = uniform(x = [-1, 1], y = [-0.5, 1]))
camera cam{i} = camera(width = 80, height = 64, position = [0, 0, 3.5], look_at = [0, 0, 0])
scene sc{i} {{
  ground{i} blk{i}a blk{i}b cam{i}
  gravity = 0
  timestep = 0.01
}}
observation ob{i} {{
  intrinsic qpos = joint_positions()
  intrinsic qvel = joint_velocities()
  extrinsic ee = fingertip_position()
  extrinsic image = image(cam{i})  # the {c} camera
}}
cost co{i} {{
  extrinsic distance = 1.0 * distance(fingertip_position(), target_position())
  intrinsic effort = 0.1 * torque_squared()
}}
dov rob{i} {{ arm{i}a arm{i}b }}
dov tsk{i} {{
  a = reach(target = blk{i}a)
  b = reach(target = blk{i}b, tolerance = 0.05)
}}
universe u{i} = rob{i} * tsk{i} {{
  scene = sc{i}
  observe = [ob{i}]
  cost = co{i}
  horizon = 100
  holdout arm{i}b/b
}}
arch net{i}(image, ee) {{
  conv 10 3x3 -> relu -> conv 20 3x3 -> relu -> spatial_softmax
  -> concat ee -> dense 80 -> relu -> bottleneck 12 dropout = 0.2
}}
module t{i}[tsk{i}](obs.image, obs.ee) -> z{i} = net{i}
module r{i}[rob{i}](z{i}, obs.intrinsic) -> action {{
  concat obs.intrinsic -> dense 80 -> relu -> dense 80 -> relu -> action
}}
train tr{i} {{
  expert = reach_osc(gain = 8.0)
  method = supervised(dagger = 2, noise = 0.1)
  optimizer = adam(lr = 0.001, weight_decay = 0.005)
  batch = 25
  budget quick {{ demos = 2 epochs = 5 }}
}}
evaluate ev{i} {{
  metric = final_distance(last = 5)
  baselines = [random, wrong(tsk{i}.a)]
}}
"""


def library(lines: int) -> str:
    parts = ["compodsl 1\n"]
    n, i = 1, 0
    while n < lines:
        c = chunk(i)
        parts.append(c)
        n += c.count("\n")
        i += 1
    return "".join(parts)


def best(fn: Callable[[], object], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        gc.collect()
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def frontend(text: str) -> object:
    return resolve_source(parse_source(text, "bench.compo"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--lines", type=int, default=10_000)
    ap.add_argument("--small", type=int, default=1_000)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    big, small = library(args.lines), library(args.small)
    bare, full = bare_lark_parser(), lark_parser()  # build both parsers outside the timings
    assert full is not None
    frontend(small)  # warm caches (registry import, pydantic schemas)
    n_big, n_small = big.count("\n") + 1, small.count("\n") + 1
    t_bare = best(lambda: bare.parse(big), args.repeat)
    t_front = best(lambda: frontend(big), args.repeat)
    t_front_small = best(lambda: frontend(small), args.repeat * 3)
    per_big, per_small = t_front / n_big, t_front_small / n_small
    print(f"lines: {n_big}   bare parse: {t_bare:.3f} s   front end: {t_front:.3f} s   "
          f"({t_front / t_bare:.2f}x the bare parse)")
    print(f"per line: {per_small * 1e6:.1f} us at {n_small} lines, {per_big * 1e6:.1f} us at {n_big} lines "
          f"({per_big / per_small:.2f}x)")
    print(json.dumps({
        "bench": "frontend",
        "ratio": round(t_bare / t_front, 3),
        "baseline": "lark bare LALR parse to a parse tree (same grammar and lexer)",
        "candidate": "parse + AST + resolve + IR (compodsl.parser + compodsl.resolve)",
        "lines": n_big,
        "bare_s": round(t_bare, 4),
        "frontend_s": round(t_front, 4),
        "frontend_cost_vs_bare": round(t_front / t_bare, 3),
        "goal_cost_vs_bare": 1.5,
        "scaling_per_line_10k_over_1k": round(per_big / per_small, 3),
        "goal_scaling": 1.3,
        "timing": f"best of {args.repeat} repeats",
    }))


if __name__ == "__main__":
    main()
