"""The runner process's pool of house environments (sim_worker/world/env.py, EnvPool): a thread has its env to itself
until it gives it back, the next episode of that house reuses it on any thread, and the pool keeps no more than
its share, closing the least recently used idle ones (and never hands out a closed one). A house env builds its
renderer at its first observation, never for an agent that takes no images."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest
from hypothesis import given, settings, strategies as st

from services.nav_types import Pose
from sim_worker.world.env import EnvPool, HouseEnv


class FakeEnv:
    def __init__(self, key: tuple[int | None, int | None, str]) -> None:
        self.key, self.closed = key, False

    def close(self) -> None:
        assert not self.closed, "closed twice"
        self.closed = True


def fake_pool(slots: int = 1, per_slot: int = 2) -> tuple[EnvPool, list[FakeEnv]]:
    built: list[FakeEnv] = []

    def build(width: int | None, height: int | None, scene_id: str) -> FakeEnv:
        built.append(FakeEnv((width, height, scene_id)))
        return built[-1]

    return EnvPool(build, slots=slots, per_slot=per_slot), built  # type: ignore[arg-type]


def test_an_env_given_back_is_taken_again_by_the_next_episode_of_its_house() -> None:
    pool, built = fake_pool(slots=2)
    a = pool.take(None, None, "h1")
    b = pool.take(None, None, "h1")  # a second thread on the same house while the first has it: another env
    assert a is not b and len(built) == 2 and pool.sizes() == (2, 0)
    pool.give_back(a)
    assert pool.take(None, None, "h1") is a and len(built) == 2  # reused, not built
    assert pool.take(64, 48, "h1") is not a and len(built) == 3  # another camera size is another env
    with pytest.raises(ValueError, match="not taken from the pool"):
        pool.give_back(FakeEnv((None, None, "h1")))  # type: ignore[arg-type]
    pool.give_back(a)
    with pytest.raises(ValueError, match="given back twice"):
        pool.give_back(a)


def test_the_pool_keeps_its_share_and_closes_the_least_recently_used() -> None:
    pool, built = fake_pool(slots=1, per_slot=2)
    for scene in ("h1", "h2"):
        pool.give_back(pool.take(None, None, scene))
    assert pool.sizes() == (0, 2) and not any(e.closed for e in built)
    pool.give_back(pool.take(None, None, "h3"))  # a third house: the least recently used (h1) goes
    assert [e.closed for e in built] == [True, False, False] and pool.sizes() == (0, 2)
    assert pool.take(None, None, "h2") is built[1]
    pool.slots = 2  # the governor added a slot: room for four
    for scene in ("h4", "h5"):
        pool.give_back(pool.take(None, None, scene))
    pool.give_back(built[1])
    assert pool.sizes() == (0, 4) and sum(e.closed for e in built) == 1
    pool.close()
    assert all(e.closed for e in built) and pool.sizes() == (0, 0)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.booleans(), st.sampled_from(["h1", "h2", "h3"]), st.integers(0, 5)), max_size=40),
       st.integers(1, 3))
def test_no_env_is_held_twice_handed_out_closed_or_kept_beyond_the_share(ops: list[tuple[bool, str, int]], slots: int) -> None:
    pool, built = fake_pool(slots=slots)
    held: list[FakeEnv] = []
    for take, scene, pick in ops:
        if take and len(held) < slots:  # at most one env per slot in use
            env = pool.take(None, None, scene)
            assert not env.closed and env not in held and env.key == (None, None, scene)
            held.append(env)
        elif held:
            pool.give_back(held.pop(pick % len(held)))  # type: ignore[arg-type]
            in_use, idle = pool.sizes()
            assert in_use == len(held) and in_use + idle <= 2 * slots
    assert sum(not e.closed for e in built) == sum(pool.sizes())


def test_threads_share_real_house_envs(tmp_path: Path) -> None:
    from sim_worker.episodes.splits import make_custom_split

    episodes = make_custom_split(tmp_path, "pool", houses=1, per_cell=1, name_prefix="pool", first_seed=7)
    pool = EnvPool.of_houses(tmp_path / "houses", slots=2)
    start: Pose = episodes[0].start
    seen: list[HouseEnv] = []

    def episode() -> None:
        env = pool.take(None, None, episodes[0].scene_id)
        env.reset(start)
        assert env.observe().rgb.shape[2] == 3
        seen.append(env)
        pool.give_back(env)

    for _ in range(3):  # one thread after another: every episode finds the env the first one built
        t = threading.Thread(target=episode)
        t.start()
        t.join()
    assert pool.built == 1 and len({id(e) for e in seen}) == 1
    pool.close()


def test_the_renderer_is_built_at_the_first_observation_only(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """An episode of an agent that takes no images (random) loads no renderer: no texture is written to a fresh
    cache; a FeudalNav-like first observation builds it; a bad camera is still refused when the env is made."""
    from sim_worker.episodes.splits import make_custom_split
    from sim_worker.evaluation.loop import run_episode
    from sim_worker.house.schema import load_house
    from services.agent_registry import make_agent
    from sim_worker.world.env import house_file

    episodes = make_custom_split(tmp_path, "lazy", houses=1, per_cell=1, name_prefix="lazy", first_seed=7)
    textures = tmp_path / "textures"
    monkeypatch.setenv("FEUDALNAV_TEXTURE_CACHE", str(textures))
    house = load_house(house_file(tmp_path / "houses", episodes[0].scene_id))
    with HouseEnv(house, width=32, height=24) as env:
        run = run_episode(env, episodes[0], make_agent("random", {}), seed=1, max_steps=20)
        assert run.metrics.num_steps >= 1 and not textures.exists()  # stepped, never rendered
        env.reset(episodes[0].start)
        assert env.observe().rgb.shape == (24, 32, 3) and any(textures.iterdir())
    with pytest.raises(RuntimeError, match="closed"):
        env.observe()
    with pytest.raises(ValueError, match="resolution"):
        HouseEnv(house, width=4000, height=24)
    with pytest.raises(ValueError, match="renderer"):
        HouseEnv(house, renderer="opengl")
