"""`compodsl.compile(spec) -> Program`: worlds without materialising them, and envs."""

from __future__ import annotations

import compodsl


def test_program_worlds_and_splits() -> None:
    p = compodsl.compile("specs/modular/reach_colors.compo")
    assert len(p.worlds) == 12 and p.worlds[-1].name == "arm4/black"
    assert [w.name for w in p.holdout_worlds()] == ["arm4/black"]
    assert p.split("arm3/black") == "train" and p.module_count() == 7
    assert p.spec_sha256 == compodsl.compile(compodsl.load("specs/modular/reach_colors.compo")).spec_sha256


def test_make_env_is_the_backends_env_of_that_world() -> None:
    p = compodsl.compile("specs/modular/reach_positions.compo")
    env = p.make_env("arm4/black", "mujoco")
    try:
        obs, _ = env.reset(seed=0)
        # the env's observation dict is exactly what the compiled policy reads
        assert {k: tuple(v.shape) for k, v in obs.items()} == p.policy("arm4/black").obs_shapes()
        assert env.action_space.shape == (4,)
    finally:
        env.close()
