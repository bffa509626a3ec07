"""Task kinds: what a world asks the robot to do (values of a task DoV)."""

from __future__ import annotations

from compodsl.registry import Params, register
from compodsl.vocabulary.types import Decl, Positive


@register("task", "reach", positional=("target",))
class Reach(Params):
    """Bring the fingertip to `target` (§3.4.3)."""

    target: Decl("element")
    tolerance: Positive = 0.1
