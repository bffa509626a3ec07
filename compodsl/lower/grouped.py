"""Grouped multi-world execution: each bank module runs once per step.

A training batch holds samples of many worlds (`{world: {field: tensor}}`;
worlds differ in observation widths, e.g. joint counts, so each world's
samples stay one block). For each family in DAG order, the inputs of every
world are routed to the member that serves it and each member runs once on
all of its samples. Outputs and gradients equal the per-world loop
(`WorldPolicy` per world): the same ops on the same rows, only batched.

Two ways to run a family's members (`strategy`):

- `gather`: per member, its worlds' inputs are concatenated (gathered), the
  member runs, its output is split (scattered) back to the worlds; a member
  reading images runs its convolutions once per world's block instead
  (compute-bound, and on these CPUs faster on one world's block than on a
  concatenation) and the layers after them once on its gathered rows;
- `batch`: all members at once (`compodsl.lower.batched`), one call per layer
  over weights stacked for the step and inputs padded to (members, rows,
  width); only for families of linear layers and activations;
- `auto`: `batch` where a family allows it and it should pay (small batches,
  little padding: `BatchedFamily.pays`), `gather` elsewhere.

`auto` is the default. Batching pays when the members' weights live as padded
stacks in the optimiser's buffer: build it with
`FlatParameters(params, blocks=policy.parameter_blocks())`, as the runtime
does. Without the blocks, batching stacks the weights every step and measured
level with `gather` (docs/compiler.md, bench/multiworld.py).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from compodsl.lower.bank import BankModule, ModuleBank
from compodsl.lower.batched import BatchedFamily
from compodsl.lower.flat import ParameterBlock
from compodsl.lower.policy import InputPlan, gather_input, input_plans
from compodsl.worlds import World

if TYPE_CHECKING:
    from compodsl.program import Program

Strategy = Literal["gather", "batch", "auto"]


@dataclass(frozen=True)
class _Rows:
    """Where each world's samples sit in a batched family's (members x R) rows."""

    per_member: int  # R: rows of the busiest member; the others are padded to it
    counts: tuple[int, ...]  # real rows per member
    start: dict[int, int]  # world index -> its first row
    real: Tensor | None  # the real rows of the flattened (members x R) layout in order; None: no padding


class GroupedPolicy(nn.Module):
    def __init__(self, program: Program, worlds: Sequence[World], bank: ModuleBank,
                 strategy: Strategy = "auto") -> None:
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
        self.batched: dict[str, BatchedFamily | None] = {
            n: None if strategy == "gather" else BatchedFamily.build([m for m, _ in g]) for n, g in self.groups.items()}
        # families reading images run their convolutions world by world: compute-bound, and on
        # these CPUs faster on one world's block than on several concatenated (docs/compiler.md)
        self.per_world = {n: any(any(m.spatial_in) for m, _ in g) for n, g in self.groups.items()}
        self._rows: dict[tuple[str, tuple[int, ...]], _Rows] = {}
        self._routes: dict[tuple[str, str, tuple[int, ...]], Tensor] = {}
        self._placement_cache: dict[tuple[Any, ...], list[tuple[str, int, int, Tensor, list[int]]]] = {}
        self._stacking_cache: dict[tuple[Any, ...], list[int | Tensor] | None] = {}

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
        groups, _ = self._run(batch, padded_root=False)
        return groups

    def squared_error(self, batch: dict[str, dict[str, Tensor]], targets: dict[str, Tensor]) -> Tensor:
        """The sum, over every sample of every world, of its squared action error
        (summed over the action's dimensions): behavioural cloning's loss before
        its mean. Where the root family runs batched, the error is taken on its
        padded output at once (the real rows in one gather; padded action columns
        are zero in the output and in the targets), not member by member: about
        20 fewer autograd nodes a step for reach_positions (docs/compiler.md)."""
        def rows_of(names: list[str]) -> Tensor:
            return targets[names[0]] if len(names) == 1 else torch.cat([targets[w] for w in names])

        groups, padded = self._run(batch, padded_root=True)
        if padded is None:
            sums = [F.mse_loss(y.float(), rows_of(names), reduction="sum") for names, _, y in groups]
            return sums[0] if len(sums) == 1 else torch.stack(sums).sum()
        y, rows = padded
        width = y.shape[-1]
        parts = []  # the targets in the output's row order: member by member, its worlds in order
        for _, idx in self.groups[self.root]:
            t = rows_of([self.names[i] for i in idx])
            parts.append(t if t.shape[1] == width else F.pad(t, (0, width - t.shape[1])))
        flat = y.reshape(-1, width)
        if rows.real is not None:
            flat = flat.index_select(0, rows.real)
        return F.mse_loss(flat.float(), torch.cat(parts), reduction="sum")

    def _run(self, batch: dict[str, dict[str, Tensor]], padded_root: bool
             ) -> tuple[list[tuple[list[str], list[int], Tensor]], tuple[Tensor, _Rows] | None]:
        """Every family in DAG order; the root's outputs per member, or (with
        `padded_root`, where the root runs batched) as its padded (M, R, A) output."""
        obs = [batch[n] for n in self.names]
        bsz = tuple(next(iter(o.values())).shape[0] for o in obs)  # every field of a world has its batch size
        outs: list[dict[str, Tensor]] = [{} for _ in self.worlds]  # per world: family -> output rows
        flat: dict[str, Tensor] = {}  # batched family -> its (members x R, width) output
        result: list[tuple[list[str], list[int], Tensor]] = []
        for fam in self.order:
            groups = self.groups[fam]
            bf = self.batched[fam]
            rows = self._layout(fam, bsz) if bf is not None else None
            if bf is not None and rows is not None and (self.strategy == "batch" or bf.pays(rows.counts)):
                m, r = len(groups), rows.per_member
                ins = [self._batched_input(fam, j, p, rows, bsz, obs, outs, flat).view(m, r, -1)
                       for j, p in enumerate(self.plans[fam])]
                y = bf(ins, rows.counts)
                if fam == self.root and padded_root:
                    return [], (y, rows)
                if fam == self.root:
                    for k, (_, idx) in enumerate(groups):
                        result.append(([self.names[i] for i in idx], [bsz[i] for i in idx],
                                       y[k, :rows.counts[k], :bf.out[k]]))
                else:
                    flat[fam] = y.reshape(m * r, -1)
                continue
            self._world_views(fam, flat, bsz, outs)
            for member, idx in groups:
                sizes = [bsz[i] for i in idx]
                if self.per_world[fam]:  # its images a world's block at a time, no copies of them
                    out = member.forward_blocks([[gather_input(p, obs[i], outs[i], self.table, self.bank.embeddings)
                                                  for p in self.plans[fam]] for i in idx])
                else:
                    out = member([self._gather(p, idx, obs, outs) for p in self.plans[fam]])
                if fam == self.root:
                    result.append(([self.names[i] for i in idx], sizes, out))
                    continue
                parts = (out,) if len(idx) == 1 else torch.split(out, sizes, dim=0)
                for i, part in zip(idx, parts, strict=True):
                    outs[i][fam] = part
        return result, None

    def parameter_blocks(self) -> list[ParameterBlock]:
        """Where batched families want their members' weights homed as padded stacks:
        pass to `FlatParameters(..., blocks=...)` (`compodsl.lower.flat`)."""
        return [b for bf in self.batched.values() if bf is not None for b in bf.blocks()]

    # -- gather/scatter
    def _gather(self, p: InputPlan, idx: list[int], obs: list[dict[str, Tensor]],
                outs: list[dict[str, Tensor]]) -> Tensor:
        """One input of a member for all the worlds it serves, as one tensor."""
        if len(idx) == 1:
            return gather_input(p, obs[idx[0]], outs[idx[0]], self.table, self.bank.embeddings)
        if p.kind == "side" and len(p.fields) > 1:
            # concatenate each field across worlds, then the fields: 2 copies instead of one per world
            return torch.cat([torch.cat([obs[i][f] for i in idx], dim=0) for f in p.fields], dim=-1)
        return torch.cat([gather_input(p, obs[i], outs[i], self.table, self.bank.embeddings) for i in idx], dim=0)

    # -- batched
    def _world_views(self, fam: str, flat: dict[str, Tensor], bsz: tuple[int, ...],
                     outs: list[dict[str, Tensor]]) -> None:
        """Per-world rows of the batched outputs that family `fam` reads world by world
        (made only when a family runs by gather/scatter: batched consumers route rows)."""
        for producer, yf in flat.items():
            if producer in outs[0] or not any(p.kind in ("module", "expr") for p in self.plans[fam]):
                continue
            bf = self.batched[producer]
            assert bf is not None
            rows = self._layout(producer, bsz)
            for k, (_, idx) in enumerate(self.groups[producer]):
                for i in idx:
                    outs[i][producer] = yf[rows.start[i]:rows.start[i] + bsz[i], :bf.out[k]]

    def _layout(self, fam: str, bsz: tuple[int, ...]) -> _Rows:
        key = (fam, bsz)
        if key not in self._rows:
            counts, start = [], {}
            for _, idx in self.groups[fam]:
                counts.append(sum(bsz[i] for i in idx))
            r = max(counts)
            for k, (_, idx) in enumerate(self.groups[fam]):
                at = k * r
                for i in idx:
                    start[i] = at
                    at += bsz[i]
            real = (torch.cat([torch.arange(at, at + c) for at, c in zip(range(0, len(counts) * r, r), counts, strict=True)])
                    if any(c != r for c in counts) else None)
            self._rows[key] = _Rows(r, tuple(counts), start, real)
        return self._rows[key]

    def _placements(self, fam: str, j: int, fields: tuple[str, ...], rows: _Rows, bsz: tuple[int, ...],
                    obs: list[dict[str, Tensor]]) -> list[tuple[str, int, int, Tensor, list[int]]]:
        """(field, first column, width, destination rows, worlds) for laying out
        observation input j of a batched family; cached per batch shape (a world's
        field widths are fixed by its robot and scene)."""
        key = (fam, j, bsz)
        if key not in self._placement_cache:
            col = dict.fromkeys(rows.start, 0)
            plan = []
            for f in fields:
                same: dict[tuple[int, int], list[int]] = {}
                for i in sorted(rows.start, key=rows.start.__getitem__):
                    same.setdefault((col[i], obs[i][f].shape[1]), []).append(i)
                for (c, w), worlds in same.items():
                    dest = torch.cat([torch.arange(rows.start[i], rows.start[i] + bsz[i]) for i in worlds])
                    plan.append((f, c, w, dest, worlds))
                    for i in worlds:
                        col[i] = c + w
            self._placement_cache[key] = plan
        return self._placement_cache[key]

    def _stacking(self, fam: str, j: int, fields: tuple[str, ...], rows: _Rows, bsz: tuple[int, ...],
                  obs: list[dict[str, Tensor]], width: int) -> list[int | Tensor] | None:
        """Input j of a batched family as a concatenation in row order (world indices,
        and zero blocks where a member's rows are padded), or None where a world's
        field is narrower than the input or the input joins several fields; cached
        per batch shape."""
        key = (fam, j, bsz, obs[0][fields[0]].dtype)
        if key not in self._stacking_cache:
            plan: list[int | Tensor] | None = None
            if len(fields) == 1 and all(obs[i][fields[0]].shape[1] == width for i in rows.start):
                like = obs[0][fields[0]]
                plan = []
                for k, (_, idx) in enumerate(self.groups[fam]):
                    plan += idx
                    if rows.counts[k] < rows.per_member:
                        plan.append(like.new_zeros(rows.per_member - rows.counts[k], width))
            self._stacking_cache[key] = plan
        return self._stacking_cache[key]

    def _route(self, fam: str, producer: str, bsz: tuple[int, ...]) -> Tensor:
        """Row indices from the producer's batched output to this family's rows:
        `index[r]` is the producer row that row r of this family reads (padding rows
        read row 0; their results are never read, so their gradient is zero). One
        `index_select`, whose backward (a scatter-add) measured 2% of a
        reach_positions step faster than a hand-written gather backward."""
        key = (fam, producer, bsz)
        if key not in self._routes:
            mine, theirs = self._layout(fam, bsz), self._layout(producer, bsz)
            index = torch.zeros(len(self.groups[fam]) * mine.per_member, dtype=torch.long)
            for i, at in mine.start.items():
                index[at:at + bsz[i]] = torch.arange(theirs.start[i], theirs.start[i] + bsz[i])
            self._routes[key] = index
        return self._routes[key]

    def _batched_input(self, fam: str, j: int, p: InputPlan, rows: _Rows, bsz: tuple[int, ...],
                       obs: list[dict[str, Tensor]], outs: list[dict[str, Tensor]],
                       flat: dict[str, Tensor]) -> Tensor:
        """Input j of a batched family as (members x R, padded width)."""
        bf = self.batched[fam]
        assert bf is not None
        width = bf.in_max[j]
        groups = self.groups[fam]
        total = len(groups) * rows.per_member
        if p.kind == "module" and p.name in flat:  # from a batched family: rows routed in one gather
            x = flat[p.name].index_select(0, self._route(fam, p.name, bsz))
            return x if x.shape[1] == width else x[:, :width]
        self._world_views(fam, flat, bsz, outs)
        fields = p.fields if p.kind == "side" else (p.name,)
        if p.kind in ("field", "side") and not any(obs[i][f].requires_grad for i in rows.start for f in fields):
            # observations carry no gradient. A field as wide as the input in every world is
            # one concatenation in row order, with constant zero blocks for the padded rows;
            # otherwise, per field, the worlds whose columns start at the same offset with
            # the same width are concatenated and placed in one index_copy_
            stacked = self._stacking(fam, j, fields, rows, bsz, obs, width)
            if stacked is not None:
                return torch.cat([obs[x][fields[0]] if isinstance(x, int) else x for x in stacked])
            buf = obs[0][fields[0]].new_zeros(total, width)
            for f, col, w, rows_of, worlds in self._placements(fam, j, fields, rows, bsz, obs):
                src = obs[worlds[0]][f] if len(worlds) == 1 else torch.cat([obs[i][f] for i in worlds])
                buf[:, col:col + w].index_copy_(0, rows_of, src)
            return buf
        # anything that carries a gradient: a differentiable concatenation with zero padding
        parts: list[Tensor] = []
        for k, (_, idx) in enumerate(groups):
            for i in idx:
                t = gather_input(p, obs[i], outs[i], self.table, self.bank.embeddings)
                parts.append(t if t.shape[1] == width else F.pad(t, (0, width - t.shape[1])))
            pad = rows.per_member - rows.counts[k]
            if pad:
                parts.append(parts[-1].new_zeros(pad, width))
        return torch.cat(parts, dim=0)
