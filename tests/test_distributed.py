"""Monte Carlo and experiments on executors: a process pool, threads and a Dask cluster give the
local run's numbers bit for bit (runs are streams keyed by (seed, run index), chunks are tasks
seeded by what they are, results are combined in run order)."""

from __future__ import annotations

import functools
import json
import multiprocessing
import os
import pickle
import socket
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

import needle_py
from mc_cases import assert_same, colliding_scene, everything, gentle_plan
from needle_py import Scene, Simulator
from needle_py.apps.cli import main
from needle_py.apps.experiments import run_experiment
from needle_py.estimation.controller import design_controller
from needle_py.estimation.linearization import linearize
from needle_py.pipeline import EvaluationSettings
from needle_py.pipeline.workflow import evaluate_plans
from needle_py.tissue.simulator import restored_simulator
from needle_py.validation.montecarlo import MonteCarloRequest, monte_carlo, monte_carlo_many
from planned import first_candidates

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
    return {
        solver: everything(
            monte_carlo(sim, plan, pc, RUNS, SEED, keep_trajectories=KEEP, chunk=CHUNK, solver=solver)
        )
        for solver in ("condensed", "full")
    }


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
        # Worker processes rebuild the simulator and the band; full steps use neither band nor pickles.
        for name, executor, solver in (
            ("processes", processes, "condensed"),
            ("threads", threads, "condensed"),
            ("threads", threads, "full"),
        ):
            r = monte_carlo(
                sim,
                plan,
                pc,
                RUNS,
                SEED,
                keep_trajectories=KEEP,
                chunk=CHUNK,
                solver=solver,
                executor=executor,
            )
            assert_same(everything(r), local[solver], f"{name}, {solver}")


def test_many_requests_as_one_set_of_tasks_equal_each_run_alone(case, local) -> None:
    sim, plan, pc = case
    with ThreadPoolExecutor(2) as threads:
        both = monte_carlo_many(
            [
                MonteCarloRequest(sim, plan, pc, RUNS, SEED, keep_trajectories=KEEP, chunk=CHUNK, solver=s)
                for s in ("full", "condensed")
            ],
            threads,
        )
    assert_same(everything(both[0]), local["full"], "first request")
    assert_same(everything(both[1]), local["condensed"], "second request")


# -- on a Dask cluster (the distributed extra)


def numbers(data):
    """result.json without what is measured rather than computed (wall times)."""
    if isinstance(data, dict):
        return {
            k: numbers(v) for k, v in data.items() if not (k == "ms" or k.endswith("_ms") or k.endswith("_s"))
        }
    if isinstance(data, list):
        return [numbers(v) for v in data]
    return data


@pytest.fixture(scope="module")
def dask_cluster():
    """A local Dask cluster of 2 single-threaded worker processes, for the module."""
    pytest.importorskip("distributed")
    from needle_py._util.cluster import dask_executor

    with dask_executor(workers=2) as executor:
        yield executor


@pytest.fixture(scope="module")
def small_plans():
    _, sim, plans = first_candidates("small", 2)  # planned once per test run (tests/planned.py)
    return sim, plans


#: The accuracy experiment's Monte Carlos split as 1100 runs are at the default chunk of 1024 (two
#: chunks, the second short), at a size where equal numbers take seconds: a chunk of 25 over 40 runs.
EXPERIMENT_RUNS, EXPERIMENT_CHUNK = 40, 25


def test_an_experiment_on_dask_gives_the_local_numbers(dask_cluster, tmp_path, monkeypatch) -> None:
    """The accuracy experiment (2 plans of the small scene, 40 runs in chunks of 25: 2 chunks per
    Monte Carlo, 12 tasks) writes the same numbers locally and on 2 workers (equal numbers need few
    runs: a chunk seeded or combined wrongly differs in its first run)."""
    from needle_py.apps import experiments

    monkeypatch.setattr(
        experiments, "MonteCarloRequest", functools.partial(MonteCarloRequest, chunk=EXPERIMENT_CHUNK)
    )
    written = {}
    for name, executor in (("local", None), ("dask", dask_cluster)):
        run_experiment(
            "accuracy",
            tmp_path / name,
            seed=0,
            scene=Scene.builtin("small"),
            n_plans=2,
            runs=EXPERIMENT_RUNS,
            budget=20,
            executor=executor,
        )
        written[name] = numbers(json.loads((tmp_path / name / "result.json").read_text()))
    rows = written["local"]["rows"]
    assert len(rows) == 4 and rows[0]["mc_persistent"]["n_runs"] == EXPERIMENT_RUNS
    assert written["dask"] == written["local"]


def test_the_pipeline_validation_on_dask_equals_the_local_one(dask_cluster, small_plans, monkeypatch) -> None:
    """As 1500 runs at the default chunk of 1024, two chunks per Monte Carlo (the chosen plan's 50
    kept trajectories across both), at a size where equal numbers take seconds: 60 runs, chunks of 35."""
    from needle_py.pipeline import workflow

    monkeypatch.setattr(workflow, "MonteCarloRequest", functools.partial(MonteCarloRequest, chunk=35))
    sim, plans = small_plans
    local = evaluate_plans(sim, plans, EvaluationSettings(mc_runs=60, seed=3))
    remote = evaluate_plans(sim, plans, EvaluationSettings(mc_runs=60, seed=3), executor=dask_cluster)
    assert local.candidates[local.chosen].validation.n_runs == 60
    assert remote.chosen == local.chosen
    for a, b in zip(local.candidates, remote.candidates, strict=True):
        assert_same(everything(b.validation), everything(a.validation), f"candidate {a.index}")


class _KillOnce:
    """An executor that runs each task through a wrapper killing its worker process the first time
    the chunk of ``first_run`` runs (a marker file says it happened)."""

    def __init__(self, inner, marker, first_run: int) -> None:
        self.inner, self.marker, self.first_run = inner, str(marker), first_run

    def submit(self, fn, task):
        marker, first_run = self.marker, self.first_run

        def killing(chunk):  # pickled by value: the workers cannot import this test module
            import os as _os

            if chunk.first_run == first_run and not _os.path.exists(marker):
                open(marker, "w").close()
                _os._exit(1)
            return fn(chunk)

        return self.inner.submit(killing, task)

    def shutdown(self, wait: bool = True) -> None:
        pass


def test_a_worker_killed_mid_run_is_replaced_and_the_result_is_unchanged(
    dask_cluster, case, local, tmp_path
) -> None:
    sim, plan, pc = case
    marker = tmp_path / "killed"
    r = monte_carlo(
        sim,
        plan,
        pc,
        RUNS,
        SEED,
        keep_trajectories=KEEP,
        chunk=CHUNK,
        executor=_KillOnce(dask_cluster, marker, first_run=2 * CHUNK),
    )
    assert marker.exists()  # a worker process did die with the third chunk in hand
    assert_same(everything(r), local["condensed"], "after a worker was killed")


def test_an_unreachable_scheduler_fails_fast_naming_it(tmp_path, capsys, monkeypatch) -> None:
    from needle_py._util import cluster as _cluster
    from needle_py._util.cluster import dask_executor

    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        address = f"tcp://127.0.0.1:{s.getsockname()[1]}"
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match=rf"^scheduler: cannot reach {address} \("):
        with dask_executor(scheduler=address, timeout=1.0):
            pass
    assert time.perf_counter() - t0 < 1.0 + 3
    monkeypatch.setattr(_cluster, "CONNECT_TIMEOUT_S", 1.0)
    out = tmp_path / "never"
    assert main(["experiment", "accuracy", "--scheduler", address, "--out", str(out), "--runs", "10"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"--scheduler: cannot reach {address}" in err[0]
    assert not out.exists()


@pytest.mark.parametrize(
    "argv, option",
    [
        (["--scheduler", "localhost"], "--scheduler"),
        (["--scheduler", "tcp://h:1", "--workers", "2"], "--scheduler"),
        (["--workers", "0"], "--workers"),
    ],
)
def test_bad_cluster_options_exit_2_naming_the_option(argv, option, tmp_path, capsys) -> None:
    out = tmp_path / "never"
    assert main(["run", "small", "--out", str(out), *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"needle-plan: error: {option}:")
    assert not out.exists()


def test_the_command_line_on_local_workers_writes_the_local_numbers(tmp_path) -> None:
    """``needle-plan experiment selection --workers 2`` in a fresh process (outside the source tree,
    importing the package under test: its workers must find it) writes the result.json of the run
    without workers (this process's ``main``). The numbers are equal or not from the first run on,
    so 40 runs per Monte Carlo say it (the chunks' seeding and order across workers: the tests
    above, two chunks per Monte Carlo)."""
    here = str(Path(needle_py.__file__).resolve().parent.parent)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [here, os.environ.get("PYTHONPATH")]))}
    args = ["experiment", "selection", "small", "--n-plans", "2", "--runs", "40", "--budget", "20"]
    assert main([*args, "--out", str(tmp_path / "local")]) == 0
    cli = [
        sys.executable,
        "-m",
        "needle_py.apps.cli",
        *args,
        "--out",
        str(tmp_path / "dask"),
        "--workers",
        "2",
    ]
    p = subprocess.run(cli, env=env, cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    written = {
        name: numbers(json.loads((tmp_path / name / "result.json").read_text())) for name in ("local", "dask")
    }
    assert written["local"]["records"]["shortest"]["validation"]["n_runs"] == 40
    assert written["dask"] == written["local"]
