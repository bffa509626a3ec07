"""What loss can a policy reach on the expert's labels? (docs/results/chapter6.md, "Why CPV underfits")

Replans from every demonstration state: if the label equals the fresh plan's first action on
90% + 10%/6 of steps, the expert is a function of (state, current skill) and 0.42 nats is the floor.
Also the floor of a policy that spreads its mass evenly over all optimal moves, and of one that
knows the remaining skills only as a multiset (what first and last frames show), order unknown.

    python docs/results/chapter6/probes/labels.py 800
"""

from __future__ import annotations

import sys
from collections import Counter

import numpy as np
from common import DATA, SKILLS, M
from compodsl_grid.dynamics import step_one

from compodsl.planner import Expert
from compodsl.sequences import progress


def first_move(s, skill) -> list[int]:  # type: ignore[no-untyped-def]
    ex = Expert(M, (skill,))
    return ex._plan(s, ex.rules[0])


def main(n: int) -> None:
    same = total = ambiguous = 0
    nll_fresh, nll_even, nll_multiset = [], [], []
    by_len: dict[int, list[float]] = {}
    for i in range(n):
        st, acts = DATA.demo(i)
        task = tuple(SKILLS[k] for k in DATA.task(i))
        done, start = 0, st.counts[0].copy()
        for t in range(len(acts)):
            s, a = st.take([t]), int(acts[t])
            plan = first_move(s, task[done])
            optimal = {plan[0]}
            if len(plan) > 1:  # other moves after which the fresh plan is one step shorter
                for b in range(4):
                    s2 = s.copy()
                    if step_one(M, s2, b) >= 0 or (s2.agent[0] == s.agent[0]).all():
                        continue
                    if len(first_move(s2, task[done])) == len(plan) - 1:
                        optimal.add(b)
            total += 1
            same += a == plan[0]
            ambiguous += len(optimal) > 1
            nll_fresh.append(-np.log(0.1 / 6 + (0.9 if a == plan[0] else 0.0)))
            nll_even.append(-np.log(0.1 / 6 + (0.9 / len(optimal) if a in optimal else 0.0)))
            remaining = Counter(sk.name for sk in task[done:])
            q = 0.1 / 6 + sum(0.9 * k / sum(remaining.values()) for name, k in remaining.items()
                              if (p := first_move(s, SKILLS[name])) and p[0] == a)
            nll_multiset.append(-np.log(q))
            by_len.setdefault(len(task), []).append(-np.log(q))
            done, start = progress(task, M.kinds, done, start, st.counts[t + 1])
            if done == len(task):
                break
    print(f"{n} pairs, {total} steps: label == fresh replan {same / total:.3f} (0.917 if memoryless); "
          f"states with several optimal moves {ambiguous / total:.3f}")
    print(f"floors (nats): knows the skill {np.mean(nll_fresh):.3f}; even over optimal moves {np.mean(nll_even):.3f}; "
          f"knows the remaining multiset only {np.mean(nll_multiset):.3f} "
          f"(by task length {({k: round(float(np.mean(v)), 3) for k, v in sorted(by_len.items())})})")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 800)
