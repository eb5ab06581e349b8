"""The end-to-end pipeline and its CLI: a whole run on the small scene, every output file and every
documented field of result.json, the ranking check, and user errors (exit 2, nothing half-written)."""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from needle_py import Scene, Simulator
from needle_py.apps.cli import main
from needle_py.certification import CertificationSettings, certify
from needle_py.estimation.constraints import plan_success_probability
from needle_py.estimation.controller import plan_id
from needle_py.output.report import FIGURES, save_pipeline_result
from needle_py.pipeline import EvaluationSettings, PipelineSettings
from needle_py.pipeline.results import CANDIDATE_FIELDS, RESULT_FIELDS
from needle_py.pipeline.workflow import choose, evaluate_plans, plan_under_uncertainty
from needle_py.planning.planner import Plan
from stats import ACCURACY_CLAIMS, assert_rate_agrees, per_plan_allowance


@pytest.fixture(scope="module")
def small() -> Scene:
    return Scene.builtin("small")


@pytest.fixture(scope="module")
def small_sim(small: Scene) -> Simulator:
    return Simulator(small)


@pytest.fixture(scope="module")
def result(small, small_sim):
    return plan_under_uncertainty(
        small,
        PipelineSettings(n_candidates=4, time_budget_s=30, seed=0, mc_runs=200, validate_top=2),
        simulator=small_sim,
    )


def test_pipeline_chooses_the_highest_estimate_and_validates_the_top_candidates(result, small) -> None:
    assert len(result.candidates) == 4
    best = result.best
    assert best.probability == max(c.probability for c in result.candidates)
    validated = [c for c in result.candidates if c.validation is not None]
    assert len(validated) == 2 and best in validated
    assert best.validation.n_runs == 200 and len(best.validation.trajectories) == 50
    # Each candidate's estimate and baselines are its own controller's, recomputed here from the
    # estimator itself (a plan mixed up with another's controller, or an estimate of the wrong
    # method, fails).
    sensor = result.settings["sensor"]
    for c in result.candidates:
        assert c.controller.plan_id == plan_id(c.plan.controls, c.plan.reduced)
        assert c.controller.n_stages == c.plan.n_stages and c.controller.sensor == sensor
        assert c.probability == plan_success_probability(c.controller, small).probability
        assert c.baselines == {
            m: plan_success_probability(c.controller, small, m).probability for m in ("boole", "lqgmp")
        }
        assert c.estimate.time_s > 0
    # The validated candidates' estimates agree with their 200 runs within the documented per-plan
    # error of the sensor's estimate (stats.ACCURACY_CLAIMS; 10 points for the default world sensor)
    # plus 3.29 se (2-3 points each): 17-20 points. Detectable with 90% power: an estimate 20-23
    # points off (one for another plan, or the success rate taken for the collision rate).
    for c in validated:
        v = c.validation
        assert sum(v.counts.values()) == v.n_runs and v.counts["success"] == int(v.success.sum())
        allowance = per_plan_allowance(ACCURACY_CLAIMS[(sensor, "persistent")])
        assert_rate_agrees(
            c.probability, v.counts["success"], v.n_runs, allowance, what=f"candidate {c.index}"
        )
    # The stages run one after another, so the total is at least the sum of their times.
    stages = ("planning", "linearisation", "design", "estimation", "baselines", "certification", "validation")
    assert set(result.timings) == {*stages, "total"}
    assert result.timings["total"] >= sum(result.timings[k] for k in stages) - 1e-6
    print("timings:", {k: round(v, 2) for k, v in result.timings.items()})
    print(
        "estimate vs Monte Carlo:", [(round(c.probability, 3), c.validation.success_rate) for c in validated]
    )


def test_ranking_flags_a_mis_ranked_choice(result) -> None:
    consistent, message = result.ranking()
    assert isinstance(consistent, bool) and message
    # Make the chosen one validate far below another: the check must say the estimate mis-ranked them.
    from dataclasses import replace

    from needle_py.validation.montecarlo import MonteCarloResult

    def fake(rate: float, lo: float, hi: float) -> MonteCarloResult:
        return replace(result.best.validation, success_rate=rate, interval=(lo, hi))

    cands = list(result.candidates)
    other = next(i for i, c in enumerate(cands) if c is not result.best and c.validation is not None)
    cands[result.chosen] = replace(cands[result.chosen], validation=fake(0.2, 0.15, 0.25))
    cands[other] = replace(cands[other], validation=fake(0.8, 0.75, 0.85))
    bad = replace(result, candidates=cands)
    consistent, message = bad.ranking()
    assert not consistent and "mis-ranked" in message


def test_same_seed_same_result(small, small_sim, result) -> None:
    again = plan_under_uncertainty(
        small,
        PipelineSettings(n_candidates=4, time_budget_s=30, seed=0, mc_runs=200, validate_top=2),
        simulator=small_sim,
    )
    assert [c.probability for c in again.candidates] == [c.probability for c in result.candidates]
    assert [c.validation.success_rate if c.validation else None for c in again.candidates] == [
        c.validation.success_rate if c.validation else None for c in result.candidates
    ]


def test_evaluate_given_plans_validates_all_by_default(small_sim) -> None:
    plan = Plan.from_controls(small_sim, np.c_[np.full(13, 2.6), np.r_[[0.6] * 6, [-0.2] * 7]])
    r = evaluate_plans(small_sim, [plan], EvaluationSettings(mc_runs=100, seed=3))
    assert r.chosen == 0 and r.candidates[0].validation.n_runs == 100
    assert r.planning.status == "found"


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"n_candidates": 0}, "n_candidates"),
        ({"mc_runs": -1}, "mc_runs"),
        ({"noise_model": "weekly"}, "noise_model"),
        ({"sensor": "ultrasound"}, "sensor"),
        ({"mc_runs": 10, "validate_top": 0}, "validate_top"),
    ],
)
def test_bad_pipeline_arguments_name_the_field(small, kwargs, field) -> None:
    with pytest.raises(ValueError, match=field):
        plan_under_uncertainty(small, PipelineSettings(**{"n_candidates": 2, "time_budget_s": 5, **kwargs}))


def test_saved_result_has_every_file_and_documented_field(result, tmp_path) -> None:
    files = save_pipeline_result(result, tmp_path)
    names = {p.name for p in tmp_path.iterdir()}
    assert {"report.md", "result.json", "plans.npz", *FIGURES.values()} <= names
    assert not [n for n in names if n.startswith(".")]  # no temporaries left
    for fig in FIGURES.values():
        assert mpimg.imread(tmp_path / fig).ndim == 3
    data = json.loads((tmp_path / "result.json").read_text())
    assert set(RESULT_FIELDS) <= set(data)
    assert data["chosen"] == result.chosen and len(data["candidates"]) == len(result.candidates)
    for c in data["candidates"]:
        assert set(CANDIDATE_FIELDS) <= set(c)
        assert np.shape(c["controls"]) == (c["stages"], 2)
    chosen = data["candidates"][data["chosen"]]
    assert set(chosen["validation"]) == {
        "success_rate",
        "interval",
        "n_runs",
        "counts",
        "mode",
        "seed",
        "solver",
        "fallbacks",
        "band",
    }
    assert chosen["validation"]["solver"] == "condensed" and chosen["validation"]["band"]["dofs"] > 0
    assert data["ranking"]["message"] and isinstance(data["ranking"]["consistent"], bool)
    report = (tmp_path / "report.md").read_text()
    assert "(chosen)" in report and "## Timings" in report
    assert "Largest tissue displacement at its end:" in report and "beyond it" not in report
    for fig in FIGURES.values():
        assert f"({fig})" in report
    assert files["report"].name == "report.md"


def test_cli_run_small_scene_end_to_end_in_under_a_minute(tmp_path, capsys) -> None:
    out = tmp_path / "run"
    t0 = time.perf_counter()
    code = main(
        [
            "run",
            "small",
            "--n-plans",
            "3",
            "--budget",
            "20",
            "--runs",
            "200",
            "--top",
            "2",
            "--out",
            str(out),
            "--seed",
            "1",
            "--jobs",
            "2",
        ]
    )
    elapsed = time.perf_counter() - t0
    assert code == 0
    text = capsys.readouterr().out
    assert "chosen plan #" in text and "report:" in text
    data = json.loads((out / "result.json").read_text())
    assert set(RESULT_FIELDS) <= set(data) and data["settings"]["seed"] == 1
    assert all(set(CANDIDATE_FIELDS) <= set(c) for c in data["candidates"])
    assert {"report.md", "result.json", "plans.npz", *FIGURES.values()} <= {p.name for p in out.iterdir()}
    print(f"needle-plan run small: {elapsed:.1f} s")
    assert elapsed < 60

    # The plans file it wrote can be evaluated again.
    assert (
        main(
            [
                "evaluate",
                str(out / "plans.npz"),
                "small",
                "--runs",
                "50",
                "--out",
                str(tmp_path / "ev"),
            ]
        )
        == 0
    )
    again = json.loads((tmp_path / "ev" / "result.json").read_text())
    assert [c["estimate"] for c in again["candidates"]] == pytest.approx(
        [c["estimate"] for c in data["candidates"]]
    )


@pytest.mark.parametrize(
    "args, message",
    [
        (["run", "missing.toml"], "scene file not found"),
        (["run", "nosuchscene"], "no built-in scene"),
        (["evaluate", "nope.npz"], "plans file not found"),
        (["experiment", "nosuch"], "unknown experiment"),
        (["demo", "--n-plans", "0"], "--n-plans"),
        (["demo", "--jobs", "0"], "--jobs"),
    ],
)
def test_cli_user_errors_exit_2_with_one_line(args, message, tmp_path, capsys, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err and err.startswith("needle-plan: error:")


def test_cli_malformed_and_invalid_scenes_exit_2_and_write_nothing(tmp_path, capsys) -> None:
    broken = tmp_path / "broken.toml"
    broken.write_text("[tissue\n")
    invalid = tmp_path / "invalid.toml"
    invalid.write_text("[tissue]\npoisson_ratio = 0.7\n")
    for scene_file in (broken, invalid):
        out = tmp_path / f"out-{scene_file.stem}"
        assert main(["run", str(scene_file), "--out", str(out)]) == 2
        assert scene_file.name in capsys.readouterr().err
        assert not out.exists()  # the directory it created is removed again


def _denied_directory(tmp_path: Path) -> Path:
    """A directory in which this process may not create anything: a read-only one for a normal
    user; for root (as CI runs), who may write anywhere chmod allows, sysfs, where mkdir is refused
    to everyone (EPERM)."""
    if os.geteuid() != 0:
        locked = tmp_path / "locked"
        locked.mkdir()
        locked.chmod(0o500)
        return locked
    return Path("/sys")


def test_cli_unwritable_output_directory_exits_2_before_any_work(tmp_path, capsys) -> None:
    denied = _denied_directory(tmp_path)
    try:
        with pytest.raises(PermissionError):  # the location really refuses, for this user
            (denied / "needle-probe").mkdir()
        t0 = time.perf_counter()
        assert main(["run", "small", "--out", str(denied / "needle-out")]) == 2
        assert main(["run", "small", "--out", str(denied / "needle-out" / "sub")]) == 2
        assert time.perf_counter() - t0 < 5
        err = capsys.readouterr().err
        assert err.count(str(denied / "needle-out")) == 2 and (
            "Permission denied" in err or "not permitted" in err
        ), err
        assert not (denied / "needle-out").exists()
    finally:
        if denied != Path("/sys"):
            denied.chmod(0o700)


def test_cli_output_path_under_a_file_exits_2_before_any_work(tmp_path, capsys) -> None:
    blocker = tmp_path / "afile"
    blocker.write_text("not a directory")
    t0 = time.perf_counter()
    assert main(["run", "small", "--out", str(blocker / "sub")]) == 2
    assert main(["demo", "--out", str(blocker)]) == 2
    assert time.perf_counter() - t0 < 5
    err = capsys.readouterr().err
    assert err.count("cannot create output directory") == 2 and "afile" in err
    assert blocker.read_text() == "not a directory"


def test_a_rigid_plan_rebased_into_deforming_tissue_keeps_its_predicted_path(scene, sim) -> None:
    from needle_py.pipeline.workflow import rebase

    rigid = Simulator(scene, rigid=True)
    plan = Plan.from_controls(rigid, np.c_[np.full(20, 2.0), np.r_[[-0.6] * 8, [0.6] * 12]])
    moved = rebase(plan, sim)
    assert np.abs(np.array([sim.reduced(s) for s in moved.states]) - plan.reduced).max() < 1e-12
    assert np.abs(np.array([sim.observe(s) for s in moved.states]) - plan.reduced[:, :2]).max() < 1e-12
    # The deforming tissue does not follow the rigid prediction: executed open loop it ends elsewhere.
    executed = sim.reduced(sim.rollout(sim.initial_state(), plan.controls)[-1])
    assert np.hypot(*(executed[:2] - plan.reduced[-1, :2])) > 0.1


def test_cli_run_with_refinement(tmp_path, capsys) -> None:
    out = tmp_path / "refined"
    assert (
        main(
            [
                "run",
                "small",
                "--refine",
                "--n-plans",
                "2",
                "--budget",
                "20",
                "--runs",
                "50",
                "--top",
                "1",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    data = json.loads((out / "result.json").read_text())
    assert data["settings"]["refined"] is True
    plain = plan_under_uncertainty(
        Scene.builtin("small"),
        PipelineSettings(n_candidates=2, time_budget_s=20, seed=0, mc_runs=0, validate_top=0),
    )
    # Refinement only accepts steps that raise the estimate.
    # Same seed, same tree: the wall-clock budget may stop one planning earlier, leaving a prefix.
    for refined, original in zip(data["candidates"], plain.candidates, strict=False):
        assert refined["estimate"] >= original.probability - 1e-12


# -- certificates (issue 30): the pipeline's stage, the choice by the certified lower bound, result.json

#: A loose, cheap certificate: ±6 points, batches of 100, at most 400 runs.
CHEAP_CERTIFICATE = CertificationSettings(
    half_width=0.06, batch_size=100, max_runs=400, linear_samples=5000, min_failures=2
)


@pytest.fixture(scope="module")
def certified(small, small_sim):
    return plan_under_uncertainty(
        small,
        PipelineSettings(
            n_candidates=3,
            time_budget_s=30,
            seed=0,
            mc_runs=0,
            certify=CHEAP_CERTIFICATE,
            certify_top=2,
            choose_by="certified_lower",
        ),
        simulator=small_sim,
    )


def test_the_certificate_in_result_json_is_certify_called_directly(certified, small_sim, tmp_path) -> None:
    save_pipeline_result(certified, tmp_path, figures=False)
    data = json.loads((tmp_path / "result.json").read_text())
    recorded = [c for c in data["candidates"] if c["certificate"] is not None]
    by_estimate = sorted(certified.candidates, key=lambda c: -c.probability)
    assert [c["index"] for c in recorded] == sorted(c.index for c in by_estimate[:2])
    entry = data["candidates"][data["chosen"]]
    c = certified.best
    # The run's seed 0 seeds the Monte Carlo, and the certificate, with seed + 1.
    direct = certify(small_sim, c.plan, c.controller, dataclasses.replace(CHEAP_CERTIFICATE, seed=1))
    cert = entry["certificate"]
    assert cert["estimate"] == direct.estimate and cert["interval"] == list(direct.interval)
    assert cert["runs"] == direct.runs and cert["ended"] == direct.ended
    assert cert["variance_reduction"] == direct.variance_reduction
    assert cert["effective_sample_size"] == direct.effective_sample_size
    assert cert["method"] == "importance_control_variate" and cert["settings"]["seed"] == 1
    assert cert["statement"] == direct.statement()
    assert data["settings"]["choose_by"] == "certified_lower" and data["settings"]["certify"]["seed"] == 1
    # --config repeats the certificate: the recorded settings read back to the same.
    assert (
        PipelineSettings.from_record(data["settings"]).certify
        == certified.candidates[recorded[0]["index"]].certificate.settings
    )
    report = (tmp_path / "report.md").read_text()
    best = certified.best.certificate
    assert f"Certified: {best.statement()}" in report and f"{best.runs} simulator runs" in report
    assert ("requested half-width ±0.06 reached" in report) == (best.ended == "reached")
    assert "Chosen by the highest certified lower bound among the 2 certified candidates" in report
    assert "4. The 2 best-estimated candidates certified by simulator runs" in report


def test_choose_by_certified_lower_picks_the_highest_lower_bound(certified) -> None:
    certs = [c for c in certified.candidates if c.certificate is not None]
    assert certified.chosen == max(certs, key=lambda c: c.certificate.lower).index
    # The estimate's favourite given the lowest bound: the lower-bound rule must leave it.
    top, other = sorted(certs, key=lambda c: -c.probability)
    low = dataclasses.replace(top.certificate, interval=(other.certificate.lower - 0.1, 1.0))
    candidates = list(certified.candidates)
    candidates[top.index] = dataclasses.replace(top, certificate=low)
    assert choose(candidates, "certified_lower") == other.index
    assert choose(candidates, "estimate") == top.index


def test_summary_shows_the_chosen_plans_certificate(certified, capsys) -> None:
    from needle_py.apps.cli import _summary

    _summary(certified)
    out = capsys.readouterr().out
    cert = certified.best.certificate
    assert f"certified: {cert.statement()}, interval [{cert.interval[0]:.3f}" in out
    assert "chosen by the highest certified lower bound" in out


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"certify_top": 0}, "certify_top"),
        ({"choose_by": "luck"}, "choose_by"),
        ({"choose_by": "certified_lower"}, "certify"),
        (
            {"choose_by": "certified_lower", "certify": CertificationSettings(), "certify_top": 1},
            "certify_top",
        ),
        ({"certify": 0.01}, "certify"),
        ({"certify": CertificationSettings(half_width=0)}, "half_width"),
        ({"certify": CertificationSettings(max_runs=50)}, "max_runs"),
    ],
)
def test_bad_certification_options_name_the_field(kwargs, field) -> None:
    with pytest.raises(ValueError, match=f"^{field}:"):
        PipelineSettings(**kwargs)
    with pytest.raises(ValueError, match=f"^{field}:"):
        EvaluationSettings(**kwargs)


def test_a_system_run_certifies_its_best_estimated_plan() -> None:
    """certify is a stage of a System's pipeline: the settings seed it by seed + 1, and
    evaluate_plans certifies the best-estimated candidate exactly as certify() on it does."""
    from needle_py.certification import certify
    from needle_py.pipeline import SystemPipelineSettings
    from system_cases import STRAIGHT, PointRobot

    asked = CertificationSettings(half_width=0.05, linear_samples=5000)
    assert SystemPipelineSettings(certify=asked, seed=6).certify.seed == 7
    robot = PointRobot()
    settings = EvaluationSettings(mc_runs=0, seed=4, certify=asked)
    (c,) = evaluate_plans(robot, [Plan.from_controls(robot, STRAIGHT)], settings).candidates
    assert c.certificate is not None and c.certificate.settings.seed == 4
    direct = certify(robot, c.plan, c.controller, settings.certify)
    assert (c.certificate.estimate, c.certificate.runs) == (direct.estimate, direct.runs)
    assert c.certificate.ended == "reached" and c.certificate.half_width <= 0.05


def test_a_system_run_refuses_certify_where_its_runs_cannot_take_chosen_draws(monkeypatch) -> None:
    """A System with its own draw_run and no normals map: certify is a ValueError naming it, before
    evaluate_plans assesses (linearises) a plan."""
    from needle_py.pipeline import workflow
    from system_cases import STRAIGHT, PointRobot

    class OwnDraws(PointRobot):
        def draw_run(self, seed, run, n_stages, mode, sensor):  # type: ignore[no-untyped-def]
            raise AssertionError("not called")

    def no_work(*args, **kwargs):  # type: ignore[no-untyped-def]
        raise AssertionError("assessed a plan before refusing certify")

    monkeypatch.setattr(workflow, "assess_plan", no_work)
    robot = OwnDraws()
    with pytest.raises(ValueError, match="^certify: this System's runs cannot be driven by chosen"):
        evaluate_plans(
            robot, [Plan.from_controls(robot, STRAIGHT)], EvaluationSettings(certify=CertificationSettings())
        )


def test_a_run_that_found_nothing_says_so_plainly(result) -> None:
    """No plan: ranking() is not (True, ...), the report says nothing was validated and why, and has
    no empty candidates table under a "validated by N runs" line."""
    from dataclasses import replace

    from needle_py.output.report import report_markdown

    planning = replace(result.planning, plans=[], status="no_plan", message="no plan found within the budget")
    empty = replace(result, candidates=[], chosen=None, planning=planning)
    assert empty.best is None and empty.validated == []
    assert empty.ranking() == (False, "no plan was validated: no plan found within the budget")
    text = report_markdown(empty, {})
    assert "3. **No plan was validated**: no plan found within the budget." in text
    assert "validated by" not in text and "| # |" not in text
    one = replace(
        result, candidates=[c if c is result.best else replace(c, validation=None) for c in result.candidates]
    )
    assert "3. The 1 best-estimated candidate validated by 200 closed-loop" in report_markdown(one, {})


def test_the_validation_line_names_a_plan_the_lower_bound_chose(result) -> None:
    """When ``choose_by="certified_lower"`` chose a plan the estimate ranks low, it is validated
    first: step 3 says so instead of calling the validated plans "the best-estimated"."""
    from dataclasses import replace

    from needle_py.output.report import report_markdown

    by_estimate = sorted(result.candidates, key=lambda c: -c.probability)
    top, low = by_estimate[0], by_estimate[-1]
    assert len(by_estimate) >= 3 and top.validation is not None
    candidates = list(result.candidates)
    for c in result.candidates:
        keep = c.index in (top.index, low.index)
        candidates[c.index] = replace(c, validation=top.validation if keep else None)
    lowered = replace(
        result,
        candidates=candidates,
        chosen=low.index,
        settings={**result.settings, "choose_by": "certified_lower"},
    )
    text = report_markdown(lowered, {})
    assert (
        f"3. The chosen candidate (#{low.index}, by its certified lower bound) and the 1 best-estimated "
        "other validated by 200 closed-loop" in text
    )
    assert "best-estimated candidates validated" not in text
