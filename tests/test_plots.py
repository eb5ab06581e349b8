"""Figures: each writes a PNG that reads back, rejects bad shapes naming the argument, and leaves no
file (nor a temporary) behind when drawing or writing fails."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from matplotlib.figure import Figure
from matplotlib.image import imread

from needle_py import Simulator
from needle_py.estimation.controller import design_controller
from needle_py.estimation.linearization import linearize
from needle_py.output import plots
from needle_py.planning.planner import Plan
from needle_py.validation.montecarlo import monte_carlo

CONTROLS = np.c_[np.full(34, 2.0), np.r_[[-0.6] * 8, [0.0] * 4, [0.6] * 22]]


@pytest.fixture(scope="module")
def plan(sim) -> Plan:
    return Plan.from_controls(sim, CONTROLS)


@pytest.fixture(scope="module")
def controller(sim, scene, plan):
    return design_controller(linearize(sim, plan), scene, "persistent")


@pytest.fixture(scope="module")
def tip_covs(controller) -> np.ndarray:
    return controller.apriori().cov[:, :2, :2]


@pytest.fixture(scope="module")
def trajectories(sim, plan, controller) -> np.ndarray:
    return monte_carlo(sim, plan, controller, 20, seed=1, keep_trajectories=10).trajectories


@pytest.fixture(scope="module")
def candidates(sim, plan) -> list[np.ndarray]:
    """Tip paths of 8 plans that bend by different amounts either way, the default plan first."""
    paths = [plan.path]
    for scale in (0.4, 0.8, 1.2):
        for sign in (1, -1):
            paths.append(Plan.from_controls(sim, np.c_[CONTROLS[:, 0], sign * scale * CONTROLS[:, 1]]).path)
    paths.append(Plan.from_controls(sim, CONTROLS[:20]).path)  # a shorter one
    return paths


def assert_png(path: Path, expected: Path, min_size: int = 300) -> None:
    assert path == expected
    image = imread(path)
    assert image.ndim == 3 and image.shape[2] in (3, 4)
    assert min(image.shape[:2]) >= min_size
    assert image[..., :3].std() > 0.05  # something was drawn
    assert not [p for p in path.parent.iterdir() if p.name.startswith(".")]  # no temporary left


def assert_nothing_written(folder: Path) -> None:
    assert list(folder.iterdir()) == []


def estimates(n: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(3)
    p = rng.uniform(0, 1, n)
    return {"truncated": p, "boole": np.clip(p - 0.1, 0, 1), "lqgmp": np.clip(p + 0.05, 0, 1)}


# --- each figure writes a readable PNG --------------------------------------------------------------


def test_deformed_figure_reads_back(sim, plan, tmp_path) -> None:
    out = tmp_path / "deformed.png"
    assert_png(plots.save_deformed_figure(out, sim, plan.states[-1]), out)


def test_candidates_figure_reads_back(sim, candidates, tmp_path) -> None:
    out = tmp_path / "candidates.png"
    probabilities = np.linspace(0, 1, len(candidates))
    written = plots.save_candidates_figure(str(out), sim, candidates, probabilities, chosen=0, title="t")
    assert_png(written, out)


def test_candidates_figure_takes_reduced_states_and_a_polygon_target(scene, plan, tmp_path) -> None:
    square = [[64.0, 39.0], [68.0, 39.0], [68.0, 43.0], [64.0, 43.0]]
    sim = Simulator(scene.with_changes(target={"polygon": square}))
    out = tmp_path / "c.png"
    assert_png(plots.save_candidates_figure(out, sim, [plan.reduced], [0.5]), out)


def test_uncertainty_figure_reads_back(sim, plan, tip_covs, trajectories, tmp_path) -> None:
    out = tmp_path / "uncertainty.png"
    assert trajectories.shape == (10, plan.n_stages + 1, 4)
    assert_png(plots.save_uncertainty_figure(out, sim, plan.path, tip_covs, trajectories), out)
    two_columns = tmp_path / "u2.png"
    assert_png(
        plots.save_uncertainty_figure(
            two_columns, sim, plan.reduced, tip_covs, trajectories[:, :, :2], k_sigma=3
        ),
        two_columns,
    )


def test_uncertainty_figure_survives_zero_and_singular_covariances(sim, plan, tip_covs, tmp_path) -> None:
    covs = tip_covs.copy()
    covs[0] = 0.0
    covs[1] = [[0.2, 0.0], [0.0, 0.0]]  # a line, not an ellipse
    covs[2] = [[1.0, 1.0], [1.0, 1.0]]  # singular, rotated
    covs[3] = [[0.1, 0.0], [0.0, -1e-18]]  # rounding made it a hair indefinite
    out = tmp_path / "u.png"
    assert_png(plots.save_uncertainty_figure(out, sim, plan.path, covs), out)
    zeros = tmp_path / "z.png"
    assert_png(plots.save_uncertainty_figure(zeros, sim, plan.path, np.zeros_like(tip_covs)), zeros)


def test_estimate_vs_mc_figure_takes_one_or_several_methods(tmp_path) -> None:
    n = 20
    rates = np.linspace(0, 1, n)
    intervals = np.c_[np.clip(rates - 0.15, 0, 1), np.clip(rates + 0.15, 0, 1)]
    several = tmp_path / "several.png"
    assert_png(plots.save_estimate_vs_mc_figure(several, rates, intervals, estimates(n), chosen=4), several)
    one = tmp_path / "one.png"
    assert_png(plots.save_estimate_vs_mc_figure(one, rates, intervals, list(estimates(n)["truncated"])), one)


def test_series_figure_with_bands_and_log_axis(tmp_path) -> None:
    x = np.array([10, 20, 50, 100, 200])
    y = np.array([0.5, 0.6, 0.62, 0.63, 0.63])
    series = {"estimate": y, "Monte Carlo": (y - 0.02, y - 0.1, y + 0.06)}
    out = tmp_path / "series.png"
    assert_png(
        plots.save_series_figure(out, x, series, "runs", "probability", title="sweep", logx=True),
        out,
        min_size=200,
    )


def test_figures_leave_no_pyplot_figure_open(sim, plan, tmp_path) -> None:
    import matplotlib.pyplot as plt

    before = plt.get_fignums()
    plots.save_series_figure(tmp_path / "s.png", [1, 2], {"a": [1, 2]}, "x (mm)", "y (mm)")
    plots.save_simulation_figure(tmp_path / "sim.png", sim, plan.states[-1])
    assert plt.get_fignums() == before


# --- the geometry of the ellipses, against hand-worked values ---------------------------------------


def test_ellipse_axes_of_known_covariances() -> None:
    c, s = np.cos(np.pi / 6), np.sin(np.pi / 6)
    rotation = np.array([[c, -s], [s, c]])
    covs = np.array(
        [
            np.diag([4.0, 1.0]),  # major axis along x: 2 * k * 2 by 2 * k * 1
            rotation @ np.diag([9.0, 0.25]) @ rotation.T,  # major axis at 30 degrees
            np.zeros((2, 2)),
            [[0.0, 0.0], [0.0, 1.0]],  # a segment along y
        ]
    )
    widths, heights, angles = plots._ellipse_axes(covs, 2.0)
    np.testing.assert_allclose(widths, [8.0, 12.0, 0.0, 4.0], atol=1e-12)
    np.testing.assert_allclose(heights, [4.0, 2.0, 0.0, 0.0], atol=1e-12)
    # An ellipse's direction is defined up to 180 degrees.
    np.testing.assert_allclose(np.mod(angles[[0, 1, 3]], 180.0), [0.0, 30.0, 90.0], atol=1e-9)


# --- bad inputs name the argument -------------------------------------------------------------------


def test_bad_inputs_of_the_candidates_figure(sim, candidates, tmp_path) -> None:
    out = tmp_path / "c.png"
    p = np.full(len(candidates), 0.5)
    cases = [
        ((candidates, p[:-1]), {}, "probabilities"),
        ((candidates, p + 1.0), {}, r"probabilities\[0\]"),
        (([], []), {}, "paths"),
        (([np.zeros((5, 3))], [0.5]), {}, r"paths\[0\]"),
        (([np.zeros((0, 2))], [0.5]), {}, r"paths\[0\]"),
        ((candidates[0], [0.5]), {}, "paths"),  # one bare path, not a list of them
        ((candidates, p), {"chosen": len(candidates)}, "chosen"),
        ((candidates, p), {"chosen": 1.0}, "chosen"),
    ]
    for args, kwargs, name in cases:
        with pytest.raises(ValueError, match=f"^{name}"):
            plots.save_candidates_figure(out, sim, *args, **kwargs)
    assert_nothing_written(tmp_path)


def test_bad_inputs_of_the_uncertainty_figure(sim, plan, tip_covs, trajectories, tmp_path) -> None:
    out = tmp_path / "u.png"
    asymmetric = tip_covs.copy()
    asymmetric[5, 0, 1] += 1.0
    nan = tip_covs.copy()
    nan[3, 1, 1] = np.nan
    cases = [
        ((plan.path[:, :1], tip_covs), {}, "path_nominal"),
        ((plan.path, tip_covs[:-1]), {}, "tip_covs"),
        ((plan.path, tip_covs[:, :1]), {}, "tip_covs"),
        ((plan.path, asymmetric), {}, "tip_covs"),
        ((plan.path, nan), {}, "tip_covs"),
        ((plan.path, tip_covs, trajectories[:, :-1]), {}, "trajectories"),
        ((plan.path, tip_covs, trajectories[:, :, :3]), {}, "trajectories"),
        ((plan.path, tip_covs, trajectories[0]), {}, "trajectories"),
        ((plan.path, tip_covs), {"k_sigma": 0.0}, "k_sigma"),
        ((plan.path, tip_covs), {"k_sigma": "2"}, "k_sigma"),
    ]
    for args, kwargs, name in cases:
        with pytest.raises(ValueError, match=f"^{name}"):
            plots.save_uncertainty_figure(out, sim, *args, **kwargs)
    assert_nothing_written(tmp_path)


def test_bad_inputs_of_the_estimate_vs_mc_figure(tmp_path) -> None:
    out = tmp_path / "e.png"
    n = 6
    rates = np.linspace(0, 1, n)
    intervals = np.c_[rates * 0.9, np.minimum(rates * 1.1, 1)]
    est = estimates(n)
    cases = [
        ((rates, intervals[:-1], est), {}, "intervals"),
        ((rates, intervals[:, ::-1] + [0.0, -0.01], est), {}, "intervals"),
        ((rates[:, None], intervals, est), {}, "mc_rates"),
        ((rates * 2, intervals, est), {}, r"mc_rates\[\d\]"),
        ((rates, intervals, {"truncated": est["truncated"][:-1]}), {}, r"estimates\['truncated'\]"),
        ((rates, intervals, est["boole"][:-1]), {}, "estimates"),
        ((rates, intervals, {}), {}, "estimates"),
        ((rates, intervals, est), {"chosen": -1}, "chosen"),
    ]
    for args, kwargs, name in cases:
        with pytest.raises(ValueError, match=f"^{name}"):
            plots.save_estimate_vs_mc_figure(out, *args, **kwargs)
    assert_nothing_written(tmp_path)


def test_bad_inputs_of_the_series_figure(tmp_path) -> None:
    out = tmp_path / "s.png"
    x = [1.0, 2.0, 3.0]
    cases = [
        ((x, {"a": [1.0, 2.0]}), {}, r"series\['a'\]"),
        ((x, {"a": ([1.0, 2.0, 3.0], [0.0] * 3)}), {}, r"series\['a'\]"),
        ((x, {"a": ([1.0, 2.0, 3.0], [0.0] * 3, [1.0] * 2)}), {}, r"series\['a'\]\[2\]"),
        ((x, {}), {}, "series"),
        (([[1.0, 2.0]], {"a": [1.0, 2.0]}), {}, "x"),
        (([0.0, 1.0, 2.0], {"a": x}), {"logx": True}, "x"),
    ]
    for args, kwargs, name in cases:
        with pytest.raises(ValueError, match=f"^{name}"):
            plots.save_series_figure(out, *args, "x (mm)", "y", **kwargs)
    assert_nothing_written(tmp_path)


def test_a_state_of_another_simulator_is_rejected(scene, sim, plan, tmp_path) -> None:
    coarse = Simulator(scene.replace_tissue(element_size=4.0))
    with pytest.raises(ValueError, match="^state"):
        plots.save_deformed_figure(tmp_path / "d.png", coarse, plan.states[-1])
    with pytest.raises(ValueError, match="^state"):
        plots.save_deformed_figure(tmp_path / "d.png", sim, plan)
    assert_nothing_written(tmp_path)


# --- a failure while drawing or writing leaves nothing behind, and an old file as it was ------------


def _calls(sim, plan, tip_covs, trajectories, candidates):
    n = len(candidates)
    rates = np.linspace(0, 1, n)
    intervals = np.c_[rates, rates]
    return {
        "deformed": lambda out: plots.save_deformed_figure(out, sim, plan.states[-1]),
        "candidates": lambda out: plots.save_candidates_figure(out, sim, candidates, rates, chosen=1),
        "uncertainty": lambda out: plots.save_uncertainty_figure(out, sim, plan.path, tip_covs, trajectories),
        "estimate_vs_mc": lambda out: plots.save_estimate_vs_mc_figure(out, rates, intervals, rates),
        "series": lambda out: plots.save_series_figure(out, rates, {"a": rates}, "x", "y"),
        "simulation": lambda out: plots.save_simulation_figure(out, sim, plan.states[-1]),
    }


FIGURES = ["deformed", "candidates", "uncertainty", "estimate_vs_mc", "series", "simulation"]


@pytest.mark.parametrize("name", FIGURES)
def test_a_failure_half_way_through_writing_leaves_no_file(
    name, sim, plan, tip_covs, trajectories, candidates, tmp_path, monkeypatch
) -> None:
    def broken_savefig(self, fname, **kwargs):
        Path(fname).write_bytes(b"\x89PNG\r\n\x1a\n half a picture")
        raise OSError("disk full")

    monkeypatch.setattr(Figure, "savefig", broken_savefig)
    call = _calls(sim, plan, tip_covs, trajectories, candidates)[name]
    with pytest.raises(OSError, match="disk full"):
        call(tmp_path / "figure.png")
    assert_nothing_written(tmp_path)
    old = tmp_path / "old.png"
    old.write_bytes(b"the previous figure")
    with pytest.raises(OSError, match="disk full"):
        call(old)
    assert old.read_bytes() == b"the previous figure"
    assert [p.name for p in tmp_path.iterdir()] == ["old.png"]


def test_a_failure_while_drawing_writes_nothing(sim, candidates, tmp_path, monkeypatch) -> None:
    def broken(*args, **kwargs):
        raise RuntimeError("drawing failed")

    monkeypatch.setattr(plots, "draw_scene", broken)
    with pytest.raises(RuntimeError, match="drawing failed"):
        plots.save_candidates_figure(tmp_path / "c.png", sim, candidates, np.full(len(candidates), 0.5))
    assert_nothing_written(tmp_path)


def test_estimate_vs_mc_names_the_methods_as_the_report_and_says_when_all_sit_at_one(
    tmp_path, monkeypatch
) -> None:
    drawn: list = []
    real = plots._save

    def keep(fig, path):
        drawn.append(
            (
                [t.get_text() for t in fig.axes[0].get_legend().get_texts()],
                [t.get_text() for t in fig.axes[0].texts],
            )
        )
        return real(fig, path)

    monkeypatch.setattr(plots, "_save", keep)
    ones = np.ones(3)
    methods = {"truncated": ones, "boole": ones, "lqgmp": ones}
    plots.save_estimate_vs_mc_figure(tmp_path / "a.png", ones, np.c_[ones * 0.98, ones], methods)
    plots.save_estimate_vs_mc_figure(tmp_path / "b.png", ones * 0.5, np.c_[ones * 0.4, ones * 0.6], methods)
    (legend, note), (_, none) = drawn
    assert any(t.startswith("Boole (") for t in legend) and any(t.startswith("LQG-MP (") for t in legend)
    assert not any(t.startswith(("boole", "lqgmp")) for t in legend)
    assert note and "every one of the 3 validated plans sits at (1, 1)" in note[0] and none == []


# --- what the figures show: their artists, not their pixels ----------------------------------------


def _snapshot(fig: Figure) -> list[dict]:
    """Per axes of ``fig``: its texts (annotations too) with their drawing order, its lines, its
    collections, axis labels and legend entries, read before the figure is cleared."""
    out = []
    for ax in fig.axes:
        legend = ax.get_legend()
        out.append(
            {
                "texts": [(t.get_text(), t.get_zorder()) for t in ax.texts],
                "arrows": [t for t in ax.texts if getattr(t, "arrow_patch", None) is not None],
                "lines": [(ln.get_label(), ln.get_marker(), ln.get_zorder()) for ln in ax.lines],
                "collections": list(ax.collections),
                "xlabel": ax.get_xlabel(),
                "ylabel": ax.get_ylabel(),
                "legend": [] if legend is None else [t.get_text() for t in legend.get_texts()],
            }
        )
    return out


@pytest.fixture
def drawn(monkeypatch) -> list[list[dict]]:
    """The :func:`_snapshot` of every figure saved in the test, in order."""
    figures: list[list[dict]] = []
    real = plots._save

    def keep(fig, path):
        figures.append(_snapshot(fig))
        return real(fig, path)

    monkeypatch.setattr(plots, "_save", keep)
    return figures


def _names_above_the_paths(ax: dict, scene) -> None:
    names = {text: z for text, z in ax["texts"]}
    drawn_under = max(z for label, _, z in ax["lines"])
    for obstacle in scene.obstacles:
        assert obstacle.name in names, (obstacle.name, names)
        assert names[obstacle.name] > drawn_under, (obstacle.name, names[obstacle.name], drawn_under)


def test_obstacle_names_lie_above_the_paths(
    sim, scene, candidates, plan, tip_covs, trajectories, drawn, tmp_path
):
    plots.save_candidates_figure(tmp_path / "c.png", sim, candidates, np.linspace(0, 1, len(candidates)), 0)
    plots.save_uncertainty_figure(tmp_path / "u.png", sim, plan.path, tip_covs, trajectories)
    (candidates_ax, _colorbar), (overview, _zoom, _side) = drawn
    _names_above_the_paths(candidates_ax, scene)
    _names_above_the_paths(overview, scene)
    assert max(z for _, z in overview["texts"]) > max(c.get_zorder() for c in overview["collections"])


def test_a_2d_two_sigma_ellipse_holds_86_percent(sim, plan, tip_covs, drawn, tmp_path) -> None:
    """The mass is the chi-squared law with 2 degrees of freedom (scipy) at k², and the figure says it:
    on the overview, in its legend and a note, and in the zoom's title; the ellipses' edges are opaque,
    so that the overview's few-pixel ellipses show."""
    from matplotlib.collections import EllipseCollection
    from scipy.stats import chi2

    for k in (1.0, 2.0, 3.0):
        assert plots.gaussian_ellipse_mass(k) == pytest.approx(chi2.cdf(k**2, 2), rel=1e-12)
    assert (
        plots.gaussian_ellipse_mass(2.0) == pytest.approx(1 - np.exp(-2.0))
        and round(plots.gaussian_ellipse_mass(2.0), 4) == 0.8647
    )
    plots.save_uncertainty_figure(tmp_path / "u.png", sim, plan.path, tip_covs)
    ((overview, zoom, _side),) = drawn
    assert any("2σ tip ellipses" in t and "86% of the mass" in t for t in overview["legend"])
    assert any("2σ ellipse of a 2-D Gaussian holds" in t and "86.5%" in t for t, _ in overview["texts"])
    ellipses = [c for c in overview["collections"] if isinstance(c, EllipseCollection)]
    assert len(ellipses) == 1 and np.all(ellipses[0].get_edgecolor()[:, 3] == 1.0)
    assert np.all(ellipses[0].get_facecolor()[:, 3] < 0.5)  # the path and runs show through


def test_scene_png_names_obstacles_and_target_and_marks_the_entry(sim, scene, plan, drawn, tmp_path):
    state = plan.states[-1]
    plots.save_deformed_figure(tmp_path / "scene.png", sim, state)
    ((ax, _colorbar),) = drawn
    texts = [t for t, _ in ax["texts"]]
    assert {o.name for o in scene.obstacles} | {"target"} <= set(texts), texts
    assert ("entry", "o", 5) in ax["lines"] and "entry" in ax["legend"]
    # Two arrows: the initial heading from the (moved) entry, the tip's heading.
    entry = sim.world_points(state, np.asarray(scene.needle.entry)[None])[0]
    tails = [np.asarray(a.xyann, float) for a in ax["arrows"]]  # an arrow runs from xytext to xy
    directions = [np.asarray(a.xy, float) - tail for a, tail in zip(ax["arrows"], tails, strict=True)]
    assert len(ax["arrows"]) == 2
    heading = np.array([np.cos(scene.needle.heading), np.sin(scene.needle.heading)])
    assert any(
        np.allclose(t, entry) and np.allclose(d / np.hypot(*d), heading)
        for t, d in zip(tails, directions, strict=True)
    ), (tails, directions)


@pytest.mark.parametrize(
    "axes, xlabel, ylabel",
    [
        (("x", "y"), "R (mm", "A (mm"),
        (("x", "z"), "R (mm", "S (mm"),
        (("y", "z"), "A (mm", "S (mm"),
        (None, "x (mm, tissue frame)", "y (mm, tissue frame)"),
    ],
)
def test_a_label_figure_names_the_scanner_axes_it_shows(axes, xlabel, ylabel, drawn, tmp_path) -> None:
    from needle_py import Scene

    scene = Scene.builtin("small")
    labels = np.zeros((50, 40), dtype=np.int64)
    plots.save_labels_figure(tmp_path / "l.png", labels, (1.0, 1.0), (0.0, 0.0), scene, axes=axes)
    ((ax, _bar),) = drawn
    assert ax["xlabel"].startswith(xlabel) and ax["ylabel"].startswith(ylabel), (ax["xlabel"], ax["ylabel"])
    assert axes is None or "tissue frame" not in ax["xlabel"] + ax["ylabel"]


def test_a_label_figure_refuses_axes_that_are_not_ras(tmp_path) -> None:
    from needle_py import Scene

    for bad in (("x",), ("x", "x"), ("i", "j")):
        with pytest.raises(ValueError, match="axes: expected two of"):
            plots.save_labels_figure(
                tmp_path / "l.png", np.zeros((5, 4), int), (1, 1), (0, 0), Scene.builtin("small"), axes=bad
            )
    assert_nothing_written(tmp_path)
