"""Shared by the Chapter 3 probes: reading a finished `compodsl run` (eval_worlds, fit_worlds), and the
scratch project a probe writes a derived spec into (push_state, ppo_std)."""

from __future__ import annotations

import json
import shutil
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import compodsl
from compodsl.runtime.collect import Setup
from compodsl.runtime.plan import RunPlan, make_plan

ROOT = Path(__file__).resolve().parents[4]


def scratch_spec(out: Path, name: str, text: str, probe: str) -> Path:
    """`text` as OUT/project/modular/NAME.compo, in a project with a copy of `specs/lib` (so that its
    `../lib` imports resolve as the shipped spec's do); returns the spec's path."""
    project = out / "project"
    shutil.rmtree(project, ignore_errors=True)
    shutil.copytree(ROOT / "specs" / "lib", project / "lib")
    (project / "compodsl.toml").write_text(f"# scratch project of probes/{probe}\n")
    (project / "modular").mkdir()
    spec = project / "modular" / f"{name}.compo"
    spec.write_text(text)
    return spec


def text_edits(args: list[str]) -> list[tuple[str, str]]:
    """`--set OLD=>NEW` arguments as (old, new) pairs."""
    edits = []
    for edit in args:
        old, sep, new = edit.partition("=>")
        if not sep:
            raise SystemExit(f"--set {edit!r}: write OLD=>NEW")
        edits.append((old, new))
    return edits


def apply_edits(text: str, edits: list[tuple[str, str]]) -> str:
    """Each (old, new) replaced in a derived spec's text; an `old` the text lacks stops the probe, since
    the spec it derives from has changed."""
    for old, new in edits:
        if old not in text:
            raise SystemExit(f"the spec no longer contains {old!r}: update this probe")
        text = text.replace(old, new)
    return text


@dataclass(frozen=True)
class FinishedRun:
    identity: dict[str, Any]  # spec, backend, seed, budget, as `state.json` records them
    program: Any
    plan: RunPlan
    setup: Setup
    final: Path  # the last round's final checkpoint, the one `compodsl run` evaluates


def finished_run(spec: str, run: Path) -> FinishedRun:
    identity = json.loads((run / "state.json").read_text())["identity"]
    program = compodsl.compile(spec)
    plan = make_plan(program, identity["budget"])
    return FinishedRun(identity, program, plan, Setup(spec, program.universe.name, identity["backend"]),
                       run / "train" / f"round{plan.rounds - 1}" / "final")


def world_rig(r: FinishedRun, world: str) -> tuple[Any, Any, Any]:
    """A world's env on the run's backend, its expert on that env's simulator, and the run's final
    composed policy for it (`policy_of` gives it in eval mode): what a probe that drives the world needs."""
    from compodsl.runtime.collect import policy_of
    from compodsl.runtime.experts import build_expert

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = r.program.make_env(world, r.identity["backend"])
    choice = r.plan.expert_for(r.program, r.program.world(world))
    expert = build_expert(choice.kind, choice.params, env.scene, env.sim)
    return env, expert, policy_of(r.setup, world, str(r.final))
