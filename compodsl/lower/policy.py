"""A world's policy: its module DAG, composed of bank members by identity.

`WorldPolicy(program, world, bank)` holds the bank members the world uses
(the same objects as in the bank and in every other world using them) and
runs them in DAG order. Input: a dict of observation fields (`image` as
(B, H, W, 3), `qpos` as (B, n), ...), output: the action (B, action_size).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from compodsl import ir
from compodsl.lower.arith import evaluate
from compodsl.lower.bank import BankModule, ModuleBank
from compodsl.passes.build_dags import OBS_ROOTS
from compodsl.passes.infer_shapes import ShapeTable
from compodsl.worlds import World

if TYPE_CHECKING:
    from compodsl.program import Program


@dataclass(frozen=True)
class InputPlan:
    """How to get one module input: an observation path, a family's output, or an expression."""

    kind: str  # "field" | "side" | "module" | "expr"
    name: str  # field name, side, producing family
    fields: tuple[str, ...] = ()  # for "side": the fields concatenated
    expr: ir.Value | None = None


def input_plans(table: ShapeTable, family: str, outputs: dict[str, str]) -> tuple[InputPlan, ...]:
    """The inputs of a family, in the order its pipeline names them."""
    fs = table.families[family]
    plans = []
    for path in fs.input_paths:
        head, _, rest = path.partition(".")
        if head in OBS_ROOTS and rest in ("intrinsic", "extrinsic"):
            fields = tuple(f.name for f in table.fields.values() if f.side == rest)
            plans.append(InputPlan("side", rest, fields))
        elif head in OBS_ROOTS and rest and " " not in path:
            name = next((a for a in rest.split(".") if a in table.fields), rest.split(".")[0])
            plans.append(InputPlan("field", name))
        elif path in outputs:
            plans.append(InputPlan("module", outputs[path]))
        elif path.endswith(".proposals"):  # an attention's proposals, given under its name
            plans.append(InputPlan("field", path[: -len(".proposals")]))
        else:
            decl = next(v for v in fs.family.decl.inputs if _text(v) == path)
            plans.append(InputPlan("expr", path, expr=decl))
    return tuple(plans)


def _text(v: ir.Value) -> str:
    from compodsl.passes.build_dags import expr_text

    return expr_text(v)


def read_obs(obs: dict[str, Tensor], table: ShapeTable) -> Callable[[ir.Ref], Tensor]:
    def read(ref: ir.Ref) -> Tensor:
        for a in ref.attrs:
            if a in obs:
                return obs[a]
        if ref.attrs and ref.attrs[0] in ("intrinsic", "extrinsic"):
            return torch.cat([obs[f.name] for f in table.fields.values() if f.side == ref.attrs[0]], dim=-1)
        images = [f.name for f in table.fields.values() if len(f.fact.shapes[0]) == 3]
        return obs[images[0]]

    return read


def gather_input(p: InputPlan, obs: dict[str, Tensor], outputs: dict[str, Tensor], table: ShapeTable,
                 embeddings: nn.ModuleDict) -> Tensor:
    if p.kind == "field":
        return obs[p.name]
    if p.kind == "side":
        return obs[p.fields[0]] if len(p.fields) == 1 else torch.cat([obs[f] for f in p.fields], dim=-1)
    if p.kind == "module":
        return outputs[p.name]
    assert p.expr is not None
    return evaluate(p.expr, read_obs(obs, table), embeddings)


class WorldPolicy(nn.Module):
    """The policy network of one world."""

    def __init__(self, program: Program, world: World, bank: ModuleBank) -> None:
        super().__init__()
        c = program.compilation
        graph = c.need_graph()
        self.table = c.need_shapes()
        self.world = world
        self.order = graph.order
        self.root = graph.root
        outputs = {fs.family.decl.output: n for n, fs in self.table.families.items()}
        self.parts = nn.ModuleDict({n: bank.member(n, graph.member_value(n, world)) for n in self.order})
        self.embeddings = bank.embeddings
        self.plans = {n: input_plans(self.table, n, outputs) for n in self.order}

    def part(self, family: str) -> BankModule:
        return self.parts[family]  # type: ignore[return-value]

    def forward(self, obs: dict[str, Tensor]) -> Tensor:
        outputs: dict[str, Tensor] = {}
        for n in self.order:
            ins = [gather_input(p, obs, outputs, self.table, self.embeddings) for p in self.plans[n]]
            outputs[n] = self.parts[n](ins)
        return outputs[self.root]

    def obs_shapes(self) -> dict[str, tuple[int, ...]]:
        """The observation fields this world's policy reads, with their shapes."""
        out = {}
        rd = self.table.robot_dov
        for f in self.table.fields.values():
            i = 0
            if f.fact.dov is not None and rd is not None:
                i = list(self.table.robots).index(self.world.value(rd))
            out[f.name] = f.fact.at(i)
        return out

    def extra_repr(self) -> str:
        return f"world {self.world.name}"
