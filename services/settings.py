"""Settings shared by every process kind (environment variables FEUDALNAV_*, or a .env file).

Each process kind extends CommonSettings with its own fields; argument parsing happens only at the
entry points, which pass explicit overrides into these classes.
"""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


def default_data_dir() -> Path:
    """`data/` beside the source checkout when run from one, else the user's data folder."""
    checkout = Path(__file__).resolve().parents[1]
    if (checkout / "pyproject.toml").is_file():
        return checkout / "data"
    return Path.home() / ".local" / "share" / "feudalnav"


class CommonSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="FEUDALNAV_", env_file=".env", extra="ignore")

    data_dir: Path = Field(default_factory=default_data_dir, description="houses, episodes, results, database")
    log_level: str = Field(default="INFO")

    @property
    def houses_dir(self) -> Path:
        return self.data_dir / "houses"

    @property
    def episodes_dir(self) -> Path:
        return self.data_dir / "episodes"

    @property
    def runs_dir(self) -> Path:
        return self.data_dir / "runs"
