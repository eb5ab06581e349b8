"""The settings objects of the entry points (issue 25): one frozen dataclass per stage, each default
defined once, checked on construction with a ValueError naming the field; and the one integer check
(``_util.arrays.integer``) the package's integer arguments go through."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from needle_py import (
    EvaluationSettings,
    PipelineSettings,
    PlannerSettings,
    RefinementSettings,
    SystemPipelineSettings,
    SystemPlannerSettings,
)
from needle_py._util.arrays import integer
from needle_py.pipeline.settings import foreign_field


@pytest.mark.parametrize("value", [True, np.bool_(False), 1.5, 2.0, float("nan"), "3", None])
def test_integer_rejects_what_is_not_an_integer(value) -> None:
    with pytest.raises(ValueError, match="^n_plans: must be an integer"):
        integer("n_plans", value)


def test_integer_accepts_python_and_numpy_integers_within_bounds() -> None:
    assert integer("k", np.int64(3), minimum=1) == 3 and type(integer("k", np.int32(3))) is int
    assert integer("k", 5, minimum=0, maximum=5) == 5
    with pytest.raises(ValueError, match=r"^k: must be an integer >= 1, got 0$"):
        integer("k", 0, minimum=1)
    with pytest.raises(ValueError, match=r"^k: must be an integer in \[0, 4\], got 5$"):
        integer("k", 5, minimum=0, maximum=4)


@pytest.mark.parametrize(
    "cls, kwargs, field",
    [
        (PipelineSettings, {"n_candidates": 0}, "n_candidates"),
        (PipelineSettings, {"time_budget_s": 0.0}, "time_budget_s"),
        (PipelineSettings, {"seed": -1}, "seed"),
        (PipelineSettings, {"sensor": "ultrasound"}, "sensor"),
        (PipelineSettings, {"solver": "sparse"}, "solver"),
        (PipelineSettings, {"rigid_planning": "yes"}, "rigid_planning"),
        (PipelineSettings, {"aim_inside": 1}, "aim_inside"),
        (PipelineSettings, {"refinement": {"max_iterations": 2}}, "refinement"),
        (PipelineSettings, {"planner": SystemPlannerSettings()}, "planner"),
        (PipelineSettings, {"mc_mode": "weekly"}, "mc_mode"),
        (PipelineSettings, {"progress": None}, "progress"),
        (SystemPipelineSettings, {"validate_top": 0}, "validate_top"),
        (SystemPipelineSettings, {"planner": PlannerSettings(1, 1.0)}, "planner"),
        (EvaluationSettings, {"mc_runs": -1}, "mc_runs"),
        (EvaluationSettings, {"validate_top": 1.0}, "validate_top"),
        (EvaluationSettings, {"solver": "sparse"}, "solver"),
        (RefinementSettings, {"shrink": 1.0}, "shrink"),
        (RefinementSettings, {"max_iterations": True}, "max_iterations"),
        (PlannerSettings, {"n_plans": 1, "time_budget_s": 1.0, "n_controls": 0}, "n_controls"),
        (PlannerSettings, {"n_plans": 1, "time_budget_s": 1.0, "max_stages": 0}, "max_stages"),
    ],
)
def test_a_bad_setting_names_its_field(cls, kwargs, field) -> None:
    with pytest.raises(ValueError, match=f"^{field}:"):
        cls(**kwargs)


def test_settings_are_frozen_and_keyword_only() -> None:
    settings = PipelineSettings()
    with pytest.raises(dataclasses.FrozenInstanceError):
        settings.seed = 1  # type: ignore[misc]
    with pytest.raises(TypeError):
        PipelineSettings(20)  # type: ignore[misc]


def test_the_pipeline_planner_takes_the_pipelines_own_fields() -> None:
    """n_candidates, time_budget_s, aim_inside and progress have one home; the planner is resolved
    from them, its other options kept."""
    given = PlannerSettings(99, 1.0, goal_bias=0.3, aim_inside=False)
    s = PipelineSettings(n_candidates=4, time_budget_s=7.0, progress=True, planner=given)
    assert s.planner == dataclasses.replace(
        given, n_plans=4, time_budget_s=7.0, aim_inside=True, progress=True
    )
    assert dataclasses.replace(s, n_candidates=5).planner.n_plans == 5
    assert PipelineSettings().planner == PlannerSettings(20, 60.0)
    system = SystemPipelineSettings(n_candidates=3, planner=SystemPlannerSettings(n_plans=9, max_stages=4))
    assert system.planner == SystemPlannerSettings(n_plans=3, max_stages=4, time_budget_s=60.0)


def test_the_wrong_settings_name_their_first_foreign_field() -> None:
    assert foreign_field(PipelineSettings(rigid_planning=True), SystemPipelineSettings) == "rigid_planning"
    assert foreign_field(PipelineSettings(aim_inside=False), SystemPipelineSettings) == "aim_inside"
    assert foreign_field(PipelineSettings(), SystemPipelineSettings) == "settings"
    planner = SystemPlannerSettings(max_iterations=10)
    assert foreign_field(SystemPipelineSettings(planner=planner), PipelineSettings) == "planner"


def test_settings_serialise_as_json() -> None:
    s = PipelineSettings(refinement=RefinementSettings(solver_settings={"max_iter": 3}))
    data = json.loads(json.dumps(dataclasses.asdict(s)))
    assert data["planner"]["n_plans"] == 20 and data["refinement"]["solver_settings"] == {"max_iter": 3}


def test_no_wall_budget_needs_an_iteration_budget_and_recorded_settings_rebuild() -> None:
    """time_budget_s=None (no wall-clock limit) only with max_iterations; a run's recorded settings
    (asdict plus ``refined``) rebuild equal settings, a key that is no field named."""
    with pytest.raises(ValueError, match="^time_budget_s: None .* needs max_iterations$"):
        PlannerSettings(2, None)
    with pytest.raises(ValueError, match="^time_budget_s: None"):
        PipelineSettings(time_budget_s=None)
    s = PipelineSettings(
        time_budget_s=None,
        planner=PlannerSettings(1, None, max_iterations=50, n_controls=3),
        refinement=RefinementSettings(max_iterations=2),
    )
    assert s.planner is not None and s.planner.time_budget_s is None and s.planner.max_iterations == 50
    record = json.loads(json.dumps({**dataclasses.asdict(s), "refined": True}))  # as result.json holds it
    assert PipelineSettings.from_record(record) == s
    with pytest.raises(ValueError, match=r"^settings\.planner\.bogus: not a setting of PlannerSettings$"):
        PipelineSettings.from_record({**record, "planner": {**record["planner"], "bogus": 1}})
    with pytest.raises(ValueError, match=r"^settings\.planner\.n_plans: missing$"):
        PipelineSettings.from_record({"planner": {"time_budget_s": 1.0}})
