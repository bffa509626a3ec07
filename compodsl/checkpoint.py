"""Checkpoints: one safetensors file per bank module plus a JSON manifest.

`save(bank, program, folder)` writes `folder/<family>.<value>.safetensors`
for each member (embeddings as `embedding.<name>.safetensors`) and
`folder/manifest.json` with the spec hash and, per module, its file, family,
DoV value, spec span and parameter shapes. `load(bank, folder)` checks names
and shapes before touching a weight and raises a `CheckpointError` naming the
module, the tensor and both shapes. Because every module is its own file,
modules of different runs recombine (`recombine`): e.g. the task module of
one run and the robot module of another give the policy of a world neither
trained. Nothing is unpickled: safetensors holds raw tensors only.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from safetensors.torch import load_file, save_file

from compodsl.errors import CompoError, Diagnostic, did_you_mean

if TYPE_CHECKING:
    from compodsl.lower.bank import BankModule, ModuleBank
    from compodsl.program import Program

FORMAT = "compodsl-checkpoint/1"
MANIFEST = "manifest.json"


class CheckpointError(CompoError):
    stage = "checkpoint"


def _members(bank: ModuleBank) -> dict[str, BankModule]:
    out: dict[str, BankModule] = {k: m for k, m in bank.members.items()}  # type: ignore[misc]
    for k, m in bank.embeddings.items():
        out[f"embedding:{k}"] = m  # type: ignore[assignment]
    return out


def file_name(key: str) -> str:
    """`task[red]` -> `task.red.safetensors`; `embedding:phi` -> `embedding.phi.safetensors`."""
    stem = key.replace("embedding:", "embedding.").replace("[", ".").replace("]", "")
    return stem + ".safetensors"


def save(bank: ModuleBank, program: Program, folder: str | Path) -> Path:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    modules: dict[str, Any] = {}
    for key, m in _members(bank).items():
        tensors = {k: v.detach().contiguous().cpu() for k, v in m.state_dict().items()}
        name = file_name(key)
        save_file(tensors, str(folder / name), metadata={"module": key, "spec_sha256": program.spec_sha256})
        modules[key] = {
            "file": name, "family": m.family, "dov": m.dov, "value": m.value,
            "span": str(m.span) if m.span else None,
            "shapes": {k: list(v.shape) for k, v in tensors.items()},
        }
    manifest = {"format": FORMAT, "spec": program.spec.file, "spec_sha256": program.spec_sha256,
                "modules": modules}
    (folder / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    return folder


def read_manifest(folder: str | Path) -> dict[str, Any]:
    path = Path(folder) / MANIFEST
    if not path.exists():
        raise CheckpointError(Diagnostic("E501", f"no checkpoint manifest at {path}", None,
                                         "point at a folder written by compodsl (it holds manifest.json)"))
    try:
        manifest: dict[str, Any] = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(Diagnostic("E502", f"{path} is not valid JSON: {e.msg} at line {e.lineno}", None,
                                         "the checkpoint is damaged; save it again")) from None
    if manifest.get("format") != FORMAT:
        raise CheckpointError(Diagnostic("E503", f"{path}: format `{manifest.get('format')}`, expected `{FORMAT}`",
                                         None, "save the checkpoint again with this compodsl"))
    return manifest


def load(bank: ModuleBank, folder: str | Path, modules: Iterable[str] | None = None) -> list[str]:
    """Load the named bank modules (default: every module of the bank) from one checkpoint folder."""
    members = _members(bank)
    keys = list(modules) if modules is not None else list(members)
    manifest = read_manifest(folder)
    problems: list[Diagnostic] = []
    plans: list[tuple[str, dict[str, Any]]] = []
    for key in keys:
        if key not in members:
            problems.append(Diagnostic("E504", f"this program has no module `{key}`", None,
                                       did_you_mean(key, members) or "its modules: " + ", ".join(list(members)[:12])))
            continue
        entry = manifest["modules"].get(key)
        if entry is None:
            problems.append(Diagnostic("E505", f"checkpoint {folder} has no module `{key}`", members[key].span,
                                       did_you_mean(key, manifest["modules"]) or
                                       "it holds: " + ", ".join(list(manifest["modules"])[:12])))
            continue
        want = {k: list(v.shape) for k, v in members[key].state_dict().items()}
        have = entry["shapes"]
        for name in sorted(set(want) | set(have)):
            if name not in have:
                problems.append(Diagnostic("E506", f"module `{key}`: checkpoint {folder} lacks tensor `{name}`",
                                           members[key].span, "the module's architecture changed since it was saved"))
            elif name not in want:
                problems.append(Diagnostic("E506", f"module `{key}`: checkpoint tensor `{name}` has no place in "
                                           "this program's module", members[key].span,
                                           "the module's architecture changed since it was saved"))
            elif want[name] != have[name]:
                problems.append(Diagnostic(
                    "E507", f"module `{key}` tensor `{name}`: checkpoint has shape {_shape(have[name])}, this "
                    f"program needs {_shape(want[name])}", members[key].span,
                    f"the checkpoint was saved from {entry.get('span') or 'another spec'}; check that module's "
                    "input and layer widths match"))
        plans.append((key, entry))
    if problems:
        raise CheckpointError(problems)
    for key, entry in plans:
        tensors = load_file(str(Path(folder) / entry["file"]))
        with torch.no_grad():
            members[key].load_state_dict(tensors, strict=True)
    return keys


def recombine(program: Program, sources: Mapping[str, str | Path], seed: int = 0) -> ModuleBank:
    """A fresh bank whose listed modules come from the given checkpoint folders
    (e.g. `{"task[black]": run_a, "robot[arm4]": run_b}`)."""
    bank = program.new_bank(seed)
    by_folder: dict[Path, list[str]] = {}
    for key, folder in sources.items():
        by_folder.setdefault(Path(folder), []).append(key)
    for folder, keys in by_folder.items():
        load(bank, folder, keys)
    return bank


def _shape(s: list[int]) -> str:
    return "x".join(map(str, s)) if s else "a scalar"
