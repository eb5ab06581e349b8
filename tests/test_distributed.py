"""Monte Carlo and experiments on executors: a process pool, threads and a Dask cluster give the
local run's numbers bit for bit (runs are streams keyed by (seed, run index), chunks are tasks
seeded by what they are, results are combined in run order)."""

from __future__ import annotations

import multiprocessing
import pickle
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor

import numpy as np
import pytest

from mc_cases import assert_same, colliding_scene, everything, gentle_plan

from needle_py import Simulator
from needle_py.design import design_controller
from needle_py.linearization import linearize
from needle_py.montecarlo import MonteCarloRequest, monte_carlo, monte_carlo_many
from needle_py.simulator import restored_simulator

#: Chunks of 7 over 40 runs: 6 tasks, the last one short; 3 trajectories kept from the first chunk.
RUNS, CHUNK, KEEP, SEED = 40, 7, 3, 5


@pytest.fixture(scope="module")
def case():
    """The two-cyst scene (outcomes split between success and collisions with either cyst), its
    gentle plan and persistent controller."""
    scene = colliding_scene("both")
    sim = Simulator(scene)
    plan = gentle_plan(sim)
    return sim, plan, design_controller(linearize(sim, plan), scene, "persistent")


@pytest.fixture(scope="module")
def local(case):
    sim, plan, pc = case
    return {solver: everything(monte_carlo(sim, plan, pc, RUNS, SEED, keep_trajectories=KEEP, chunk=CHUNK, solver=solver))
            for solver in ("condensed", "full")}


def test_a_pickled_simulator_is_rebuilt_once_per_process_and_accepts_the_states(case) -> None:
    sim, plan, _ = case
    restored = pickle.loads(pickle.dumps(sim))
    assert restored is not sim and restored is pickle.loads(pickle.dumps(sim))
    assert restored.scene == sim.scene and not restored.rigid
    # States carry their simulator's fingerprint; the rebuilt one steps them exactly as the original.
    assert restored.step(plan.states[3], plan.controls[3]) == sim.step(plan.states[3], plan.controls[3])
    mesh = (sim.nodes, sim.triangles)
    given = Simulator(sim.scene, mesh=mesh)
    again = pickle.loads(pickle.dumps(given))
    assert again is restored_simulator(sim.scene, False, mesh)
    np.testing.assert_array_equal(again.triangles, given.triangles)


def test_chunks_on_a_process_pool_and_threads_equal_the_local_run(case, local) -> None:
    sim, plan, pc = case
    assert local["condensed"]["counts.collided"] > 0 and local["condensed"]["counts.success"] > 0
    spawn = multiprocessing.get_context("spawn")  # forking a process whose rayon pool runs would hang
    with ProcessPoolExecutor(2, mp_context=spawn) as processes, ThreadPoolExecutor(3) as threads:
        for name, executor in (("processes", processes), ("threads", threads)):
            for solver in ("condensed", "full"):
                r = monte_carlo(sim, plan, pc, RUNS, SEED, keep_trajectories=KEEP, chunk=CHUNK, solver=solver,
                                executor=executor)
                assert_same(everything(r), local[solver], f"{name}, {solver}")


def test_many_requests_as_one_set_of_tasks_equal_each_run_alone(case, local) -> None:
    sim, plan, pc = case
    with ThreadPoolExecutor(2) as threads:
        both = monte_carlo_many([MonteCarloRequest(sim, plan, pc, RUNS, SEED, keep_trajectories=KEEP, chunk=CHUNK, solver=s)
                                 for s in ("full", "condensed")], threads)
    assert_same(everything(both[0]), local["full"], "first request")
    assert_same(everything(both[1]), local["condensed"], "second request")
