"""The choices the pipeline offers by name, and the one validator for them.

The compiled core validates the sensor and noise-mode names again; tests/test_architecture.py checks
that both sides name the sensors alike.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal, TypeVar, cast

#: Imaging model (model §4): the tip registered to the anatomy, or raw image coordinates.
Sensor = Literal["tissue", "world"]
SENSORS: tuple[Sensor, ...] = ("tissue", "world")
#: The needle's sensor when none is named: world-frame imaging, what an image gives without tracking
#: anatomical landmarks (README, "Which sensor").
DEFAULT_SENSOR: Sensor = "world"

#: How the persistent parameters are modelled (model §6) or drawn by Monte Carlo (§8): once per
#: insertion, or anew every stage (the published model).
NoiseModel = Literal["persistent", "per_stage"]
NOISE_MODELS: tuple[NoiseModel, ...] = ("persistent", "per_stage")

#: How work along one plan solves the tissue (model §11): condensed on a band around the plan
#: (exact there, full steps for a run that leaves it), or one full sparse solve per step.
Solver = Literal["condensed", "full"]
SOLVERS: tuple[Solver, ...] = ("condensed", "full")

#: Probability-of-success estimators (model §7).
Method = Literal["truncated", "boole", "lqgmp"]
METHODS: tuple[Method, ...] = ("truncated", "boole", "lqgmp")

#: How a plan is executed, estimated (model §6, §7) and validated (§8): LQG feedback on the
#: controller's estimate, or the nominal controls alone.
Loop = Literal["closed", "open"]
LOOPS: tuple[Loop, ...] = ("closed", "open")


Choice = TypeVar("Choice", bound=str)


def check_choice(field: str, value: object, allowed: Sequence[Choice]) -> Choice:
    """``value`` if it is one of ``allowed`` (typed as the choices are, e.g. :data:`Sensor`), else a
    ``ValueError`` naming ``field``."""
    if isinstance(value, str) and value in allowed:
        return cast(Choice, value)
    names = " or ".join(repr(a) for a in allowed) if len(allowed) <= 2 else f"one of {tuple(allowed)}"
    raise ValueError(f"{field}: expected {names}, got {value!r}")
