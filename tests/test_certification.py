"""Certified probabilities: simulator runs on chosen draws equal the streams' runs exactly."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mc_cases import two_cysts_case
from needle_py import Simulator
from needle_py.contract import draw_size
from needle_py.planning.planner import Plan
from needle_py.validation.montecarlo import MonteCarloRequest, chunks_of, run_chunk
from system_cases import STRAIGHT, PointRobot

# -- runs on chosen draws


@pytest.mark.parametrize("solver", ["condensed", "full"])
def test_runs_on_the_streams_normals_are_the_streams_runs(solver: str) -> None:
    scene, sim, plan, pc = two_cysts_case()
    request = MonteCarloRequest(sim, plan, pc, 8, seed=5, keep_trajectories=3, solver=solver)
    (chunk,) = chunks_of(request)
    T, n_z = plan.n_stages, pc.controller.model.H.shape[1]
    xi = sim.monte_carlo_normals(5, 0, 8, T, "persistent", pc.sensor)
    assert xi.shape == (8, Simulator.monte_carlo_draw_size(T, "persistent", pc.sensor))
    assert xi.shape[1] == 7 + T * (2 + n_z)
    streams = run_chunk(chunk).columns
    chosen = run_chunk(dataclasses.replace(chunk, normals=xi)).columns
    assert streams.keys() == chosen.keys()
    for key in streams:
        np.testing.assert_array_equal(chosen[key], streams[key], err_msg=key)
    assert 0 < streams["success"].sum() < 8  # the runs differ: the comparison has teeth


def test_runs_on_normals_refuse_rows_of_the_wrong_length() -> None:
    _, sim, plan, pc = two_cysts_case()
    (chunk,) = chunks_of(MonteCarloRequest(sim, plan, pc, 2, seed=0))
    with pytest.raises(ValueError, match="normals"):
        run_chunk(dataclasses.replace(chunk, normals=np.zeros((2, 5))))


def test_a_system_runs_on_its_default_draws_normals_as_on_its_streams() -> None:
    from needle_py.pipeline.workflow import assess_plan

    robot = PointRobot()
    plan = Plan.from_controls(robot, STRAIGHT)
    pc = assess_plan(robot, plan, sensor="position")[0]
    (chunk,) = chunks_of(MonteCarloRequest(robot, plan, pc, 20, seed=4, keep_trajectories=2))
    # The rows default_draw_run makes: PCG64 keyed by (seed, run), its first draw_size normals.
    d = draw_size(robot, plan.n_stages, "persistent", "position")
    xi = np.array(
        [
            np.random.Generator(np.random.PCG64(np.random.SeedSequence((4, run)))).standard_normal(d)
            for run in range(20)
        ]
    )
    streams = run_chunk(chunk).columns
    chosen = run_chunk(dataclasses.replace(chunk, normals=xi)).columns
    for key in streams:
        np.testing.assert_array_equal(chosen[key], streams[key], err_msg=key)
