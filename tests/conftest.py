"""Fixtures shared by the test modules: the default scene and its simulator, built once."""

from __future__ import annotations

import pytest

from needle_py import Scene, Simulator


@pytest.fixture(scope="session")
def scene() -> Scene:
    return Scene.default()


@pytest.fixture(scope="session")
def sim(scene: Scene) -> Simulator:
    return Simulator(scene)
