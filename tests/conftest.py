"""Shared fixtures: planner maps from real ProcTHOR houses and from the house-like generator."""
import os

# Two host devices, so the sharded batching strategy is exercised; must precede importing jax.
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

from eval.planner_maps import PlannerMap, planner_map  # noqa: E402

SHARED = Path(__file__).resolve().parents[2] / "shared"
PROCTHOR = SHARED / "scenes" / "procthor"


def procthor_available() -> bool:
    return (PROCTHOR / "asset-database.json").exists()


@pytest.fixture(scope="session")
def procthor_floorplans():
    """Rasterised ProcTHOR dev houses, 480x480 at 5 cm (a few, to keep the suite quick)."""
    if not procthor_available():
        pytest.skip(f"ProcTHOR houses not found under {PROCTHOR}")
    from eval.floorplans import load_asset_db, load_houses, rasterize_house

    db = load_asset_db(PROCTHOR / "asset-database.json")
    out = []
    for name in ("house_0", "house_7", "house_13"):
        (house_name, house), = load_houses(PROCTHOR / "dev" / f"{name}.json")
        out.append(rasterize_house(house, db, cell_size=0.05, shape=(480, 480), name=house_name))
    return out


@pytest.fixture(scope="session")
def house_maps(procthor_floorplans) -> list[PlannerMap]:
    """Mid-episode planner maps on real houses: seen within 4 m of the agent, the rest unknown."""
    return [planner_map(fp, seen_radius=4.0, seed=i) for i, fp in enumerate(procthor_floorplans)]


@pytest.fixture(scope="session")
def synthetic_maps() -> list[PlannerMap]:
    from eval.floorplans import house_like_map

    return [planner_map(house_like_map(seed), seen_radius=5.0, seed=seed) for seed in (1, 2)]
