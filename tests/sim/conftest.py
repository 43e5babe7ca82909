"""Shared small world for the simulator's tests: a 300 m route and its town (session-wide, so the
town is built once for every test file)."""

from __future__ import annotations

import pytest

from da4ad.sim.route import RouteConfig, build_route
from da4ad.sim.town.build import build_town
from da4ad.sim.town.config import TownConfig

SMALL = TownConfig(texture_size=64, radius_m=80.0)


@pytest.fixture(scope="session")
def route():
    return build_route(RouteConfig(length_m=300.0), 3)


@pytest.fixture(scope="session")
def town(route):
    return build_town(route, SMALL, 3)
