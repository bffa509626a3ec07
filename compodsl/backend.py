"""Backend protocol, capability matrix and plugin discovery (scene lowering's seam).

A backend plugin (entry-point group `compodsl.backends`) turns a
`compodsl.scene.Scene` into a running simulation. The core never imports a
simulator: it finds plugins by name, asks each what it supports
(`Capabilities`), and refuses a scene that uses something the chosen backend
cannot honour with a diagnostic naming the backend and the spec span
(`check_scene`), before anything is built.

A `Sim` is one compiled world: reset to an `InitialState`, step with a
control vector, read state (joint angles and velocities, site and body
positions, the fingertip Jacobian), render RGB and segmentation, and report
faults. Every array it returns uses the core's conventions (SI units, radians,
quaternions wxyz, element indices in segmentation).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from compodsl import ir
from compodsl.errors import BackendError, Diagnostic, did_you_mean
from compodsl.scene import Camera, InitialState, Scene

GROUP = "compodsl.backends"
DEFAULT_BACKEND = "mujoco"


@dataclass(frozen=True)
class Capabilities:
    """What a backend can honour. `elements` maps every element, robot and camera
    kind to None (supported) or the reason it is not; a kind missing from the
    map is unsupported too. `observations` and `costs` are the observation and
    cost kinds it can compute; `features` are named abilities."""

    elements: dict[str, str | None]
    observations: frozenset[str] = frozenset()
    features: frozenset[str] = frozenset()

    def supports(self, kind: str) -> bool:
        return kind in self.elements and self.elements[kind] is None

    def reason(self, kind: str) -> str:
        return self.elements.get(kind) or "no implementation of this kind"


@runtime_checkable
class Sim(Protocol):
    """One world compiled in one engine."""

    scene: Scene
    n_ctrl: int

    def reset(self, state: InitialState) -> None: ...
    def step(self, ctrl: Sequence[float] | np.ndarray) -> None:
        """Advance one control step (`Settings.substeps` physics steps) with
        the clipped controls: a list of floats from a single env (no numpy
        call in its hot path), an array row from a multi-world env."""
    def qpos(self) -> np.ndarray: ...
    def qvel(self) -> np.ndarray: ...
    def site_position(self, site: str) -> np.ndarray: ...
    def site_velocity(self, site: str) -> np.ndarray: ...
    def site_jacobian(self, site: str) -> np.ndarray:
        """3 x n_joints positional Jacobian of a site w.r.t. the robot's joints."""
    def element_position(self, element: str) -> np.ndarray: ...
    def element_orientation(self, element: str) -> np.ndarray:
        """The world orientation of the element's root body, a (w, x, y, z) unit quaternion."""
    def set_joint_positions(self, q: Sequence[float]) -> None:
        """Set the robot's joint angles (zero velocity) and update kinematics."""
    def render(self, camera: Camera) -> np.ndarray:
        """H x W x 3 uint8."""
    def segmentation(self, camera: Camera) -> np.ndarray:
        """H x W int32: 1 + index of the scene element seen at each pixel, 0 for none."""
    def faulted(self) -> str | None:
        """None, or why the last step produced a state that cannot be trusted."""
    def close(self) -> None: ...


class LiveState(Protocol):
    """Optional on a `Sim`: arrays it keeps current itself, so that an env reads
    state without a call per value. `live(kind, name)` returns an array that
    holds, after every `step` and `reset`, what `qpos()` (kind
    `joint_positions`), `qvel()` (`joint_velocities`), `site_position(name)`,
    `site_velocity(name)` or `element_position(name)` would return, or None
    where the sim has no such array."""

    def live(self, kind: str, name: str | None = None) -> np.ndarray | None: ...


class JointArrays:
    """The padded (worlds, width) joint arrays a backend's batch stepper fills in place
    (rows as wide as the widest robot, padding left zero), shared with the env.

    `write` takes every world's joint angles then every world's joint
    velocities as one flat sequence, the order a batch gathers them in. When
    the two arrays are views of one buffer (the multi-world env lays them out
    so, and so does this class when the env gives neither) that is one
    indexed assignment for both, else one per array."""

    def __init__(self, q: np.ndarray, qd: np.ndarray, joint_counts: Sequence[int]) -> None:
        self.q, self.qd, self.width = q, qd, q.shape[1]
        cells = np.concatenate([j * self.width + np.arange(n) for j, n in enumerate(joint_counts)]).astype(np.intp)
        base = q.base
        if base is not None and base is qd.base and base.flags.c_contiguous and base.dtype == q.dtype == qd.dtype:
            flat = base.reshape(-1)
            self._targets = [(flat, np.concatenate([_cells_in(base, a, cells) for a in (q, qd)]), slice(None))]
        else:
            n = len(cells)
            self._targets = [(q.reshape(-1), cells, slice(0, n)), (qd.reshape(-1), cells, slice(n, 2 * n))]
        self.joined = len(self._targets) == 1

    def write(self, values: Any) -> None:
        """values: the worlds' joint angles, then their joint velocities, flat (a list or an array)."""
        if self.joined:
            flat, where, _ = self._targets[0]
            flat[where] = values
            return
        for flat, where, part in self._targets:
            flat[where] = values[part]


def _cells_in(base: np.ndarray, view: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """Flat positions in `base` of a 2-D view's cells given as row * width + column."""
    size = base.itemsize
    start = (view.__array_interface__["data"][0] - base.__array_interface__["data"][0]) // size
    rows, cols = np.divmod(cells, view.shape[1])
    return start + rows * (view.strides[0] // size) + cols * (view.strides[1] // size)


def joint_arrays(outputs: dict[str, np.ndarray], joint_counts: Sequence[int], owner: str) -> JointArrays:
    """The batch's joint arrays: the env's `outputs` where it gives them (checked to be
    writable in place), zeros otherwise (one buffer for both when it gives neither)."""
    for a in outputs.values():
        if not a.flags.c_contiguous:
            raise ValueError(f"a {owner} writes C-contiguous arrays in place")
    width = max([*joint_counts, *(outputs[key].shape[1] for key in ("joint_positions", "joint_velocities")
                                  if key in outputs)])
    k = len(joint_counts)
    spare = np.zeros((2, k, width))
    return JointArrays(outputs.get("joint_positions", spare[0]), outputs.get("joint_velocities", spare[1]), joint_counts)


@runtime_checkable
class Backend(Protocol):
    name: str
    capabilities: Capabilities

    def build(self, scene: Scene) -> Sim: ...
    def export(self, scene: Scene, out: Path) -> list[Path]:
        """Write the scene's engine files (MJCF / URDF) into `out`; return them."""


@dataclass
class _Plugins:
    loaded: dict[str, Backend] = field(default_factory=dict)


_PLUGINS = _Plugins()


CRAFTING_KINDS = ("grid_world", "grid_object", "grid_agent")


def scene_elements(refused: dict[str, str]) -> dict[str, str | None]:
    """The element support of a backend that builds `compodsl.scene`'s neutral
    primitives: every kind the core lowers (None: supported), the crafting
    kinds (simulated by the `grid` backend), then the backend's own refusals."""
    from compodsl.scene import LOWERINGS

    out: dict[str, str | None] = dict.fromkeys(LOWERINGS)
    out.update(dict.fromkeys(CRAFTING_KINDS, "a crafting-world element, simulated by the `grid` backend"))
    out.update(refused)
    return out


def available() -> list[str]:
    """Names of the installed backend plugins (without importing them)."""
    return sorted({ep.name for ep in entry_points(group=GROUP)})


def get_backend(name: str | None = None) -> Backend:
    """The plugin registered under `name`, loaded once. A plugin that is missing
    or fails to import is a diagnostic saying which and why, not a traceback."""
    name = name or DEFAULT_BACKEND
    if name in _PLUGINS.loaded:
        return _PLUGINS.loaded[name]
    eps = {ep.name: ep for ep in entry_points(group=GROUP)}
    if name not in eps:
        names = sorted(eps)
        raise BackendError(Diagnostic("E410", f"no backend `{name}` is installed", None,
                                      did_you_mean(name, names) or "installed backends: " + (", ".join(names) or "none")))
    try:
        obj = eps[name].load()
        backend = obj() if isinstance(obj, type) else obj
    except Exception as e:  # noqa: BLE001 - any failure of third-party plugin code becomes a diagnostic
        raise BackendError(Diagnostic(
            "E411", f"backend `{name}` ({eps[name].value}) failed to load: {type(e).__name__}: {e}", None,
            f"check that the simulator package the `{name}` plugin needs is installed and importable",
        )) from None
    if not isinstance(backend, Backend):
        raise BackendError(Diagnostic("E411", f"backend `{name}` ({eps[name].value}) does not implement the "
                                      "backend protocol (name, capabilities, build, export)", None))
    _PLUGINS.loaded[name] = backend
    return backend


def check_scene(scene: Scene, backend: Backend) -> list[Diagnostic]:
    """Every element, observation and cost the backend cannot honour, at its span."""
    from compodsl.envs import COSTS, OBSERVATIONS, cost_kinds

    caps = backend.capabilities
    out: list[Diagnostic] = []
    for e in scene.elements:
        if e.unsupported is not None and caps.supports(e.kind):
            out.append(Diagnostic("E420", f"`{e.name}` ({e.kind}) cannot be built: {e.unsupported}", e.span))
        if not caps.supports(e.kind):
            out.append(Diagnostic(
                "E420", f"backend `{backend.name}` does not support `{e.kind}` (element `{e.name}`): "
                f"{caps.reason(e.kind)}", e.span,
                _other_backends(e.kind, backend.name) or f"remove `{e.name}` from the scene of world `{scene.world}`",
            ))
    for f in scene.observations:
        if f.kind not in OBSERVATIONS:
            out.append(Diagnostic("E421", f"observation `{f.kind}` (field `{f.name}`) has no implementation",
                                  f.span, "implemented: " + ", ".join(sorted(OBSERVATIONS))))
        elif f.kind not in caps.observations:
            out.append(Diagnostic("E421", f"backend `{backend.name}` cannot observe `{f.kind}` (field `{f.name}`)",
                                  f.span, _other_backends(f.kind, backend.name, observation=True)))
    for t in scene.costs:
        for kind, span in cost_kinds(t.expr):
            if kind not in COSTS and kind not in OBSERVATIONS:
                out.append(Diagnostic("E422", f"cost term `{t.name}` uses `{kind}`, which has no implementation",
                                      span or t.span, "implemented: " + ", ".join(sorted(COSTS))))
    return out


def _other_backends(kind: str, current: str, observation: bool = False) -> str | None:
    ok = []
    for n in available():
        if n == current:
            continue
        try:
            caps = get_backend(n).capabilities
        except BackendError:
            continue
        if (kind in caps.observations) if observation else caps.supports(kind):
            ok.append(n)
    return f"use `--backend {ok[0]}`, which supports it" if ok else None


def build(scene: Scene, backend: str | Backend | None = None) -> Sim:
    """Check the scene against the backend's capabilities, then build it."""
    b = get_backend(backend) if backend is None or isinstance(backend, str) else backend
    diags = check_scene(scene, b)
    if diags:
        raise BackendError(diags)
    return b.build(scene)


def check_worlds(spec: ir.Spec, backend: str | Backend | None = None, universe: str | None = None) -> list[Diagnostic]:
    """Every diagnostic the backend raises for any world of a universe, each once
    (an unsupported element shared by many worlds is one error at its line)."""
    from compodsl.errors import CompoError
    from compodsl.scene import find_universe, lower
    from compodsl.worlds import WorldSpace

    b = get_backend(backend) if backend is None or isinstance(backend, str) else backend
    space = WorldSpace(spec, find_universe(spec, universe))
    out: list[Diagnostic] = []
    seen: set[tuple[str, str, object]] = set()
    for w in space:
        try:
            diags = check_scene(lower(spec, w, space.universe.name), b)
        except CompoError as e:
            diags = e.diagnostics
        for d in diags:
            key = (d.code, d.message.replace(f"`{w.name}`", "`<world>`"), d.span)
            if key not in seen:
                seen.add(key)
                out.append(d)
    return out
