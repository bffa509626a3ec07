"""Synthetic specs for benchmarks and tests: large, valid, generated text.

`universe_text(n)` is a 3-DoV universe (robots x reach tasks x objects) with
n values per DoV, so n**3 worlds, 3n bank modules and three disjoint held-out
boxes of n worlds each (`r1/t2/*`, `r0/*/o3`, `*/t1/o1`). The compiler must
handle n = 1,000 (10^9 worlds) at a cost that follows the modules.
"""

from __future__ import annotations


def universe_text(n: int) -> str:
    robots = "\n".join(f"robot r{i} = planar_arm(links = [{', '.join(['0.3'] * (2 + i % 4))}])" for i in range(n))
    blocks = "\n".join(f"element b{i} = block(size = 0.1, place = fixed({i % 7 * 0.1}, 0.2, 0))" for i in range(n))
    return f"""compodsl 1
{robots}
{blocks}
scene s {{ b0 }}
observation o {{
  intrinsic qpos = joint_positions()
  intrinsic qvel = joint_velocities()
  extrinsic ee = fingertip_position()
  extrinsic goal = target_position()
}}
dov robot {{ {' '.join(f'r{i}' for i in range(n))} }}
dov task {{ {' '.join(f't{i} = reach(target = b{i})' for i in range(n))} }}
dov obj {{ {' '.join(f'o{i} = b{i}' for i in range(n))} }}
universe big = robot * task * obj {{
  scene = s
  observe = o
  holdout r1/t2/*, r0/*/o3, */t1/o1
}}
module obj[obj](obs.goal) -> f {{ dense 16 -> relu -> dense 8 }}
module task[task](f, obs.ee) -> z {{ concat obs.ee -> dense 32 -> relu -> bottleneck 8 dropout = 0.2 }}
module robot[robot](z, obs.intrinsic) -> action {{ concat obs.intrinsic -> dense 32 -> relu -> dense 32 -> action }}
"""
