"""Splits: the episode sets the api can serve, with their house and episode counts (api/splits.py)."""

from __future__ import annotations

from fastapi import APIRouter, Request

from api.schemas import SplitOut
from api.splits import list_splits

router = APIRouter(tags=["splits"])


@router.get("/splits", response_model=list[SplitOut], summary="Splits a job may name",
            description="Every folder of DATA/episodes with episode files: generated splits and those built from your own houses "
            "(`feudalnav episodes --split NAME --houses DIR`), with episodes per cell, houses and named subsets.")
def get_splits(request: Request) -> list[SplitOut]:
    settings = request.app.state.settings
    return [SplitOut.model_validate(s) for s in list_splits(settings.episodes_dir, settings.houses_dir)]
