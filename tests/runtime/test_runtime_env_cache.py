"""A process's env cache (runtime.collect.env_of): envs are reused across jobs,
other worlds' envs are closed past the cap, and a job's own envs never are."""

from __future__ import annotations

from pathlib import Path

import pytest

from compodsl.runtime import collect
from compodsl.runtime.collect import Setup, env_of

TINY = str(Path(__file__).parent / "tiny_reach.compo")
SETUP = Setup(TINY, None, "mujoco")


@pytest.fixture(autouse=True)
def small_cache(monkeypatch: pytest.MonkeyPatch) -> None:
    collect.close_envs()
    monkeypatch.setattr(collect, "MAX_ENVS", 3)
    yield
    collect.close_envs()


def test_envs_are_reused_and_other_worlds_closed_past_the_cap() -> None:
    a0, a1 = env_of(SETUP, "arm2/red", 0), env_of(SETUP, "arm2/red", 1)
    assert env_of(SETUP, "arm2/red", 0) is a0
    b0, b1 = env_of(SETUP, "arm2/blue", 0), env_of(SETUP, "arm2/blue", 1)
    assert len(collect._ENVS) == 3  # the least recently used arm2/red env went first
    assert env_of(SETUP, "arm2/blue", 0) is b0 and env_of(SETUP, "arm2/blue", 1) is b1
    assert env_of(SETUP, "arm2/red", 0) is a0  # still kept: it was used after a1
    assert env_of(SETUP, "arm2/red", 1) is not a1  # closed and built again


def test_one_worlds_lockstep_envs_may_exceed_the_cap() -> None:
    envs = [env_of(SETUP, "arm3/red", i) for i in range(5)]
    assert len({id(e) for e in envs}) == 5
    for e in envs:  # all still open: every one steps
        e.reset(seed=0)
        e.step(e.action_space.sample())
    env_of(SETUP, "arm2/red", 0)
    assert len(collect._ENVS) == 3
