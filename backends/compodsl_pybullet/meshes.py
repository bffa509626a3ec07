"""Visual meshes for the round shapes TinyRenderer shades wrongly.

TinyRenderer draws its own capsule and cylinder primitives with normals that
tilt along the axis: a white arm link under its default light fades from 234
grey levels to the ambient term (153) over half its length, and lit from
straight above still from 242 to 156, where MuJoCo draws it one shade end to
end (session 21, `docs/backends.md`, *round visuals*). A policy's
image module then sees a dark dashed line where the other engine draws a
faint one. So the URDF's visual of each capsule and cylinder is an OBJ mesh
with true per-vertex normals, of the same size and placement; the collision
shape stays the primitive, so the physics is unchanged.

`visual_mesh(geom)` returns the file name and OBJ text; the names are
content-derived, so one file serves every link of the same size. The meshes
are coarse, 8 sides and 2 rings per hemisphere: TinyRenderer's cost grows with
triangles, and at 16 sides and 4 rings reach_colors' 80 x 64 frames rendered
15% slower than with Bullet's primitives, at 8 and 2 1.5% slower
(`docs/results/chapter3/probes/render_cost.py`, session 21), with the arm
drawn alike (216 grey levels against 218).
"""

from __future__ import annotations

import hashlib
import math

from compodsl.scene import Geom

SEGMENTS = 8  # sides around the axis
RINGS = 2  # per hemisphere, pole to equator


def _obj(rows: list[tuple[float, float, float]], segments: int) -> str:
    """Rings of `segments` vertices, each row (radius, z, normal's z part), joined by quads.
    A row's normal is (r_n cos t, r_n sin t, n_z) with r_n = sqrt(1 - n_z^2)."""
    verts, norms = [], []
    for radius, z, nz in rows:
        rn = math.sqrt(max(0.0, 1.0 - nz * nz))
        for k in range(segments):
            t = 2 * math.pi * k / segments
            c, s = math.cos(t), math.sin(t)
            verts.append(f"v {radius * c:.6g} {radius * s:.6g} {z:.6g}")
            norms.append(f"vn {rn * c:.6g} {rn * s:.6g} {nz:.6g}")
    faces = []
    for r in range(len(rows) - 1):
        if rows[r][:2] == rows[r + 1][:2]:
            continue  # the same ring twice: a crease (new normals), not a face
        for k in range(segments):
            a, b = r * segments + k + 1, r * segments + (k + 1) % segments + 1
            c, d = a + segments, b + segments
            faces.append(f"f {a}//{a} {b}//{b} {d}//{d}")
            faces.append(f"f {a}//{a} {d}//{d} {c}//{c}")
    return "\n".join(verts + norms + faces) + "\n"


def capsule_obj(radius: float, half: float) -> str:
    """A capsule along z: hemispheres of `radius` on a cylinder from -half to +half."""
    steps = [math.pi / 2 * i / RINGS for i in range(RINGS + 1)]
    hemispheres = ((-half, [phi - math.pi / 2 for phi in steps]), (half, steps))  # latitudes, bottom pole to top
    return _obj([(radius * math.cos(phi), centre + radius * math.sin(phi), math.sin(phi))
                 for centre, latitudes in hemispheres for phi in latitudes], SEGMENTS)


def cylinder_obj(radius: float, half: float) -> str:
    """A closed cylinder along z from -half to +half: flat caps, each rim a crease."""
    rows = [(0.0, -half, -1.0), (radius, -half, -1.0), (radius, -half, 0.0),
            (radius, half, 0.0), (radius, half, 1.0), (0.0, half, 1.0)]
    return _obj(rows, SEGMENTS)


def visual_mesh(g: Geom) -> tuple[str, str] | None:
    """(file name, OBJ text) of the mesh drawn for a capsule or cylinder geom; None for other shapes."""
    if g.shape == "capsule":
        text = capsule_obj(g.size[0], g.size[1])
    elif g.shape == "cylinder":
        text = cylinder_obj(g.size[0], g.size[1])
    else:
        return None
    return f"{g.shape}-{hashlib.sha256(text.encode()).hexdigest()[:12]}.obj", text
