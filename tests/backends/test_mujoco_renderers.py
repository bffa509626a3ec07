"""MuJoCo sims compiled from one MjSpec share a renderer, and it draws each of them as a
renderer of its own would: the models differ only in the `body_pos` that `reset` writes,
and a renderer reads every position from the MjData it is given."""

from __future__ import annotations

import numpy as np
import pytest
from backend_cases import REACH_COLORS, load

pytest.importorskip("compodsl_mujoco")

import mujoco  # noqa: E402

from compodsl.envs import make_env  # noqa: E402

VISUAL = "specs/modular/visual_manipulation.compo"  # a free block, static targets, a peg hole


def _own_render(sim: object, camera: object, segmentation: bool) -> np.ndarray:
    """What a renderer built on this sim's own model draws."""
    r = mujoco.Renderer(sim.model, camera.height, camera.width)  # type: ignore[attr-defined]
    try:
        if segmentation:
            r.enable_segmentation_rendering()
        r.update_scene(sim.data, camera=sim._camera(camera))  # type: ignore[attr-defined]
        return r.render().copy()
    finally:
        r.close()


@pytest.mark.parametrize(("spec_file", "world"), [(REACH_COLORS, "arm3/red"), (VISUAL, "arm3/push")])
def test_one_worlds_envs_share_a_renderer_that_draws_each_as_its_own_would(spec_file: str, world: str) -> None:
    spec = load(spec_file)
    envs = [make_env(spec, world, "mujoco") for _ in range(2)]
    try:
        for seed, env in enumerate(envs):
            env.reset(seed=seed)
            for _ in range(3):
                env.step(env.action_space.high * 0.5)
        a, b = (env.unwrapped.sim for env in envs)
        camera = a.scene.cameras[0]
        assert a.content == b.content
        assert a._renderer(camera, False) is b._renderer(camera, False)
        images = [sim.render(camera).copy() for sim in (a, b)]
        assert not np.array_equal(images[0], images[1])  # the two layouts differ on screen
        for sim, image in zip((a, b), images, strict=True):
            assert np.array_equal(image, _own_render(sim, camera, False))
            assert np.array_equal(sim.segmentation(camera), _segmentation(sim, camera))
    finally:
        for env in envs:
            env.close()


def _segmentation(sim: object, camera: object) -> np.ndarray:
    seg = _own_render(sim, camera, True)
    ids = seg[:, :, 0]
    geom = (seg[:, :, 1] == mujoco.mjtObj.mjOBJ_GEOM) & (ids >= 0)
    lut = sim.seg_lut  # type: ignore[attr-defined]
    return np.where(geom, lut[np.clip(ids, 0, len(lut) - 1)], 0).astype(np.int32)


def test_other_worlds_do_not_share() -> None:
    spec = load(REACH_COLORS)
    red, green = (make_env(spec, w, "mujoco").unwrapped.sim for w in ("arm3/red", "arm3/green"))
    camera = red.scene.cameras[0]
    assert red.content != green.content
    assert red._renderer(camera, False) is not green._renderer(camera, False)
