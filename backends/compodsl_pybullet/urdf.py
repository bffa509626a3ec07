"""URDF generation: one file per scene element, from the core's primitives.

Each element's body tree becomes one URDF robot. A root body on a hinge or
slide joint (an arm, a drawer) hangs from a massless `base` link that is
loaded with a fixed base; a root on a planar joint hangs from it through a
massless link between its x and y slides (a URDF joint has one axis); a free
root is the URDF's floating base; a jointless root is a static link. Tools
mounted on an element's body (a peg on the fingertip) are welded into that
element's URDF with fixed joints.

Normalisations made here, explicitly: quaternions (the core's wxyz) become
URDF roll-pitch-yaw; inertia is written in full and loaded with
`URDF_USE_INERTIA_FROM_FILE` (Bullet would otherwise recompute it from the
collision shapes); massless links get an explicit zero inertial (Bullet
gives a link without one a mass of 1 kg); a site is a massless link on a
fixed joint. A capsule or cylinder is drawn as an OBJ mesh with true normals
(`meshes.py`: TinyRenderer shades its own round primitives wrongly) and
collides as the primitive.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from xml.sax.saxutils import quoteattr

from compodsl.scene import Body, Geom, Scene, SceneElement, quat_to_rpy

from .meshes import visual_mesh


@dataclass
class UrdfLinks:
    """What the loader needs to know about a generated URDF."""

    text: str
    # link name (body or site name) -> link index in PyBullet (-1: the base)
    links: dict[str, int] = field(default_factory=dict)
    joints: dict[str, int] = field(default_factory=dict)  # joint name -> joint index
    fixed_base: bool = True
    # link index -> element name that owns it (a mounted tool is its own element)
    owner: dict[int, str] = field(default_factory=dict)
    # file name -> OBJ text of the visual meshes the URDF names (`meshes.py`), to be
    # written beside it
    meshes: dict[str, str] = field(default_factory=dict)


def _f(v: float) -> str:
    return repr(float(v)) if v != 0 else "0"


def _origin(pos: tuple[float, ...], quat: tuple[float, float, float, float] | None = None) -> str:
    rpy = quat_to_rpy(quat) if quat is not None else (0.0, 0.0, 0.0)
    return f'<origin xyz="{" ".join(_f(x) for x in pos)}" rpy="{" ".join(_f(x) for x in rpy)}"/>'


def _geometry(g: Geom) -> str:
    if g.shape == "box":
        return f'<box size="{" ".join(_f(2 * h) for h in g.size)}"/>'
    if g.shape == "sphere":
        return f'<sphere radius="{_f(g.size[0])}"/>'
    return f'<{g.shape} radius="{_f(g.size[0])}" length="{_f(2 * g.size[1])}"/>'


ZERO_INERTIAL = ('<inertial><mass value="0"/>'
                 '<inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial>')


def _link(name: str, body: Body | None, meshes: dict[str, str]) -> str:
    """A link's URDF; the visual meshes it names are added to `meshes`."""
    parts = [f"<link name={quoteattr(name)}>"]
    if body is not None and body.inertial is not None:
        i = body.inertial
        parts.append(f'<inertial>{_origin(i.com)}<mass value="{_f(i.mass)}"/>'
                     f'<inertia ixx="{_f(i.diag[0])}" ixy="0" ixz="0" iyy="{_f(i.diag[1])}" iyz="0" '
                     f'izz="{_f(i.diag[2])}"/></inertial>')
    else:
        parts.append(ZERO_INERTIAL)
    for g in body.geoms if body is not None else ():
        rgba = " ".join(_f(c) for c in g.rgba)
        mesh = visual_mesh(g)
        if mesh is not None:
            meshes[mesh[0]] = mesh[1]
        shape = _geometry(g) if mesh is None else f"<mesh filename={quoteattr(mesh[0])}/>"
        parts.append(f"<visual name={quoteattr(g.name)}>{_origin(g.pos, g.quat)}<geometry>{shape}</geometry>"
                     f'<material name={quoteattr(g.name + "/material")}><color rgba="{rgba}"/></material></visual>')
        if g.collision != "none":
            parts.append(f"<collision name={quoteattr(g.name)}>{_origin(g.pos, g.quat)}"
                         f"<geometry>{_geometry(g)}</geometry></collision>")
    parts.append("</link>")
    return "".join(parts)


def _joint(name: str, kind: str, parent: str, child: str, body: Body,
           axis: tuple[float, float, float] | None = None) -> str:
    j = body.joint
    parts = [f"<joint name={quoteattr(name)} type={quoteattr(kind)}>",
             f"<parent link={quoteattr(parent)}/><child link={quoteattr(child)}/>", _origin(body.pos, body.quat)]
    if j is not None and kind != "fixed":
        parts.append(f'<axis xyz="{" ".join(_f(x) for x in (axis or j.axis))}"/>')
        lo, hi = j.range if j.range is not None else (0.0, -1.0)  # lower > upper: unlimited in Bullet
        parts.append(f'<limit lower="{_f(lo)}" upper="{_f(hi)}" effort="0" velocity="0"/>')
        parts.append(f'<dynamics damping="{_f(j.damping)}" friction="0"/>')
    parts.append("</joint>")
    return "".join(parts)


def element_urdf(scene: Scene, el: SceneElement) -> UrdfLinks:
    """The URDF of one element (with the tools mounted on it)."""
    assert el.body is not None
    root = el.body
    mounted = [e for e in scene.elements if e.parent is not None and e.body is not None
               and any(b.name == e.parent for b in root.walk())]
    out = UrdfLinks("")
    links: list[str] = []
    joints: list[str] = []
    index = 0  # PyBullet numbers links in the order their joints appear

    def add_children(body: Body, owner: str) -> None:
        nonlocal index
        for s in body.sites:
            links.append(_link(s.name, None, out.meshes))
            joints.append(_joint(s.name + "/weld", "fixed", body.name, s.name,
                                 Body(s.name, s.pos)))
            out.links[s.name] = index
            out.owner[index] = owner
            index += 1
        children = list(body.children) + [m.body for m in mounted if m.parent == body.name and m.body is not None]
        for c in children:
            who = next((m.name for m in mounted if m.body is c), owner)
            kind = "fixed" if c.joint is None else ("revolute" if c.joint.type == "hinge" else "prismatic")
            if kind == "revolute" and c.joint is not None and c.joint.range is None:
                kind = "continuous"
            jname = c.joint.name if c.joint is not None else c.name + "/weld"
            links.append(_link(c.name, c, out.meshes))
            joints.append(_joint(jname, kind, body.name, c.name, c))
            out.links[c.name] = index
            out.joints[jname] = index
            out.owner[index] = who
            index += 1
            add_children(c, who)

    if root.joint is not None and root.joint.type in ("hinge", "slide", "planar"):
        base = el.path + "/base"
        links.append(_link(base, None, out.meshes))
        out.links[base] = -1
        out.owner[-1] = el.name
        parent, axis, jname, quat = base, None, root.joint.name, root.quat
        if root.joint.type == "planar":  # base -x slide-> massless link -y slide-> the root body; the first slide takes the root's turn
            between, jx = root.name + "/x", root.joint.name + "/x"
            links.append(_link(between, None, out.meshes))
            joints.append(_joint(jx, "prismatic", base, between, Body(between, quat=root.quat, joint=root.joint),
                                 (1.0, 0.0, 0.0)))
            out.links[between], out.joints[jx], out.owner[index] = index, index, el.name
            index += 1
            parent, axis, jname, quat = between, (0.0, 1.0, 0.0), root.joint.name + "/y", (1.0, 0.0, 0.0, 0.0)
        # the root body hangs from its parent at the origin: the loader places the base at the root's position
        shifted = Body(root.name, (0.0, 0.0, 0.0), quat, root.joint, root.geoms, root.sites, root.children,
                       root.inertial)
        kind = "revolute" if root.joint.type == "hinge" else "prismatic"
        if kind == "revolute" and root.joint.range is None:
            kind = "continuous"
        links.append(_link(root.name, root, out.meshes))
        joints.append(_joint(jname, kind, parent, root.name, shifted, axis))
        out.links[root.name] = index
        out.joints[jname] = index
        out.owner[index] = el.name
        index += 1
        add_children(root, el.name)
        out.fixed_base = True
    else:
        links.append(_link(root.name, root, out.meshes))
        out.links[root.name] = -1
        out.owner[-1] = el.name
        add_children(root, el.name)
        out.fixed_base = root.joint is None
    out.text = (f'<?xml version="1.0"?>\n<robot name={quoteattr(el.path)}>\n' + "\n".join(links) + "\n"
                + "\n".join(joints) + "\n</robot>\n")
    return out
