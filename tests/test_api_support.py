"""Helpers shared by the api, scheduler and database tests: tiny episode splits, settings, a fake clock.

(No tests here; the name keeps it among the api's test files.)
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Any

from api.scheduler import RESULT_FIELDS, Scheduler
from api.settings import ApiSettings
from services.db import make_engine, session_factory, upgrade_to_head
from services.db.models import Base
from services.episodes import Episode, episode_file_name, write_episode_file
from services.metrics import CURVATURES, DIFFICULTIES
from services.nav_types import Pose

TOKEN = "test-token-0123456789"


def make_episode(scene: str, index: int, curvature: str, difficulty: str) -> Episode:
    length = {"easy": 2.0, "medium": 4.0, "hard": 7.0}[difficulty] + 0.1 * index
    return Episode(
        scene_id=scene,
        episode_id=f"{curvature[0]}{difficulty[0]}{index}",
        start=Pose(0.0, 0.0, 0.0),
        goal=Pose(length, 0.0, math.pi / 2),
        length_shortest=length,
        curvature=curvature,
        difficulty=difficulty,
        geodesic_distance=length,
        euclidean_distance=length,
        seed=index,
    )


def make_split(
    episodes_dir: Path,
    split: str = "test",
    per_cell: int = 2,
    cells: Iterable[tuple[str, str]] | None = None,
    scenes: Sequence[str] = ("sceneA", "sceneB"),
    subsets: dict[str, list[str]] | None = None,
) -> list[Episode]:
    """Write one episode file per cell; episodes alternate between scenes. Returns them in file order."""
    written: list[Episode] = []
    for curvature, difficulty in cells or [(c, d) for c in CURVATURES for d in DIFFICULTIES]:
        episodes = [make_episode(scenes[i % len(scenes)], i, curvature, difficulty) for i in range(per_cell)]
        write_episode_file(episodes_dir / split / episode_file_name(curvature, difficulty), episodes)
        written.extend(episodes)
    for name, keys in (subsets or {}).items():
        path = episodes_dir / split / "subsets" / f"{name}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(keys))
    return written


def metrics(success: float = 1.0, spl: float = 0.8, num_steps: int = 20, **over: Any) -> dict[str, Any]:
    values: dict[str, Any] = dict(
        success=success,
        spl=spl,
        soft_spl=0.7,
        distance_to_goal=0.5,
        euclidean_to_goal=0.4,
        num_steps=num_steps,
        collisions=1,
        path_length=3.0,
        length_shortest=2.4,
        stopped=True,
        reach=1.0,
        min_euclidean_to_goal=0.4,
    )
    values.update(over)
    assert set(values) == set(RESULT_FIELDS)
    return values


@dataclass
class FakeClock:
    now: datetime = field(default_factory=lambda: datetime(2026, 1, 1, tzinfo=timezone.utc))

    def __call__(self) -> datetime:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += timedelta(seconds=seconds)


def api_settings(data_dir: Path, **over: Any) -> ApiSettings:
    values: dict[str, Any] = dict(
        data_dir=data_dir,
        database_url=f"sqlite:///{data_dir / 'feudalnav.sqlite'}",
        api_token=TOKEN,
        lease_timeout_s=60.0,
        max_attempts=3,
        lease_check_interval_s=3600.0,
    )
    values.update(over)
    return ApiSettings(**values)


def make_scheduler(settings: ApiSettings, clock: FakeClock | None = None, migrate: bool = True) -> Scheduler:
    engine = make_engine(settings.resolved_database_url)
    if migrate:
        upgrade_to_head(engine)
    else:
        Base.metadata.create_all(engine)
    return Scheduler(session_factory(engine), settings, clock=clock or FakeClock())
