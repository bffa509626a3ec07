"""`Program.make_env(world, "grid")` hands off to the grid backend's own envs."""

from pathlib import Path

from gymnasium.utils.env_checker import check_env

import compodsl

SPEC = Path(__file__).resolve().parents[2] / "specs" / "cpv" / "crafting.compo"


def test_program_make_env_on_the_grid_backend() -> None:
    program = compodsl.compile(compodsl.load(SPEC))
    world = next(iter(program.worlds))
    env = program.make_env(world, "grid")
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    check_env(env, skip_render_check=True)
