"""Grouped multi-world execution: each bank member runs once per step.

A training batch holds samples of many worlds (`{world: {field: tensor}}`;
worlds differ in observation widths, e.g. joint counts, so each world's
samples stay one block). For each family in DAG order and each member, the
inputs of every world using that member are gathered (concatenated), the
member runs once, and its output is scattered (split) back to the worlds.
Outputs and gradients equal the per-world loop (`WorldPolicy` per world):
the same ops on the same rows, only batched.

`strategy="stack"` additionally runs all members of a family whose
structure is identical as one vmapped call over stacked parameters
(`torch.func.functional_call` + `vmap`, inputs padded to the largest member
batch). docs/compiler.md records what bench/multiworld.py measured for both
and why `gather` is the default.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Literal

import torch
from torch import Tensor, nn
from torch.func import functional_call, vmap

from compodsl.lower.bank import BankModule, ModuleBank
from compodsl.lower.policy import InputPlan, gather_input, input_plans
from compodsl.worlds import World

if TYPE_CHECKING:
    from compodsl.program import Program

Strategy = Literal["gather", "stack"]


class GroupedPolicy(nn.Module):
    def __init__(self, program: Program, worlds: Sequence[World], bank: ModuleBank,
                 strategy: Strategy = "gather") -> None:
        super().__init__()
        c = program.compilation
        graph = c.need_graph()
        self.table = c.need_shapes()
        self.worlds = list(worlds)
        self.names = [w.name for w in self.worlds]
        self.order = graph.order
        self.root = graph.root
        self.strategy = strategy
        self.bank = bank
        outputs = {fs.family.decl.output: n for n, fs in self.table.families.items()}
        self.plans: dict[str, tuple[InputPlan, ...]] = {n: input_plans(self.table, n, outputs) for n in self.order}
        # family -> [(member, indices of the worlds it serves)], in bank order
        self.groups: dict[str, list[tuple[BankModule, list[int]]]] = {}
        for n in self.order:
            by_member: dict[str, tuple[BankModule, list[int]]] = {}
            for i, w in enumerate(self.worlds):
                m = bank.member(n, graph.member_value(n, w))
                by_member.setdefault(m.name, (m, []))[1].append(i)
            self.groups[n] = list(by_member.values())
        self.stackable = {n: strategy == "stack" and _identical([m for m, _ in g]) for n, g in self.groups.items()}

    def forward(self, batch: dict[str, dict[str, Tensor]]) -> dict[str, Tensor]:
        """Each world's actions (B_w, A_w), as the per-world loop returns them."""
        out: dict[str, Tensor] = {}
        for names, sizes, y in self.forward_groups(batch):
            parts = (y,) if len(names) == 1 else torch.split(y, sizes, dim=0)
            out.update(zip(names, parts, strict=True))
        return {n: out[n] for n in self.names}

    def forward_groups(self, batch: dict[str, dict[str, Tensor]]) -> list[tuple[list[str], list[int], Tensor]]:
        """The root family's outputs before the final scatter: per root member,
        the worlds it served, their sample counts and one concatenated tensor
        (a loss can be computed on it directly, without splitting)."""
        obs = [batch[n] for n in self.names]
        bsz = [next(iter(o.values())).shape[0] for o in obs]  # every field of a world has its batch size
        outs: list[dict[str, Tensor]] = [{} for _ in self.worlds]
        result: list[tuple[list[str], list[int], Tensor]] = []
        for fam in self.order:
            plans = self.plans[fam]
            gathered = []
            for member, idx in self.groups[fam]:
                sizes = [bsz[i] for i in idx]
                ins = [self._gather(p, idx, obs, outs) for p in plans]
                gathered.append((member, idx, sizes, ins))
            if self.stackable[fam] and len(gathered) > 1:
                results = _run_stacked([g[0] for g in gathered], [g[3] for g in gathered])
            else:
                results = [member(ins) for member, _, _, ins in gathered]
            for (_, idx, sizes, _), y in zip(gathered, results, strict=True):
                if fam == self.root:
                    result.append(([self.names[i] for i in idx], sizes, y))
                    continue
                parts = (y,) if len(idx) == 1 else torch.split(y, sizes, dim=0)
                for i, part in zip(idx, parts, strict=True):
                    outs[i][fam] = part
        return result

    def _per_world(self, p: InputPlan, idx: list[int], obs: list[dict[str, Tensor]],
                   outs: list[dict[str, Tensor]]) -> list[Tensor]:
        return [gather_input(p, obs[i], outs[i], self.table, self.bank.embeddings) for i in idx]

    def _gather(self, p: InputPlan, idx: list[int], obs: list[dict[str, Tensor]],
                outs: list[dict[str, Tensor]]) -> Tensor:
        """One input of a member for all the worlds it serves, as one tensor."""
        if len(idx) == 1:
            return gather_input(p, obs[idx[0]], outs[idx[0]], self.table, self.bank.embeddings)
        if p.kind == "side" and len(p.fields) > 1:
            # concatenate each field across worlds, then the fields: 2 copies instead of one per world
            return torch.cat([torch.cat([obs[i][f] for i in idx], dim=0) for f in p.fields], dim=-1)
        return torch.cat(self._per_world(p, idx, obs, outs), dim=0)


def _identical(members: list[BankModule]) -> bool:
    if len(members) < 2:
        return False
    first = members[0]
    shapes = [(k, tuple(v.shape)) for k, v in first.named_parameters()]
    return all(m.input_shapes == first.input_shapes and
               [(k, tuple(v.shape)) for k, v in m.named_parameters()] == shapes for m in members[1:])


def _run_stacked(members: list[BankModule], inputs: list[list[Tensor]]) -> list[Tensor]:
    """All members in one vmapped call over stacked weights (differentiable stack)."""
    base = members[0]
    names = [k for k, _ in base.named_parameters()]
    params = {k: torch.stack([dict(m.named_parameters())[k] for m in members]) for k in names}
    buffers = {k: torch.stack([dict(m.named_buffers())[k] for m in members]) for k, _ in base.named_buffers()}
    sizes = [ins[0].shape[0] for ins in inputs]
    n = max(sizes)
    padded = []
    for j in range(len(inputs[0])):
        cols = []
        for ins, s in zip(inputs, sizes, strict=False):
            x = ins[j]
            if s < n:
                x = torch.cat([x, x.new_zeros((n - s,) + tuple(x.shape[1:]))], dim=0)
            cols.append(x)
        padded.append(torch.stack(cols))

    def call(p: dict[str, Tensor], b: dict[str, Tensor], *xs: Tensor) -> Tensor:
        return functional_call(base, (p, b), (list(xs),))  # type: ignore[no-any-return]

    y = vmap(call, randomness="different")(params, buffers, *padded)
    return [y[i, :s] for i, s in enumerate(sizes)]
