"""Plans chosen to collide often, and everything a Monte Carlo returns as plain arrays (shared by
tests/test_montecarlo.py and the subprocesses it starts at other thread counts).

The colliding scenes: the default tissue and uncertainty, the gentle plan below (curvature commands
|c| <= 0.3, well inside the planner's 20% control headroom, where the final spread matches LQG-MP's),
the target disc centred at the plan's nominal end, and one or two small discs ("cysts") whose edge
passes ``gap`` mm from the nominal tip path (the a-priori lateral std along it is ~0.3 mm), below the
path at x = 40 and/or above it at x = 56.6. Success 30-70%, most failures collisions.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from needle_py import Scene, Simulator
from needle_py.estimation.probability import LinearGaussianLoop, ProbabilityResult, success_probability_linear
from needle_py.planning.planner import Plan
from needle_py.tissue.scene import Obstacle
from needle_py.validation.montecarlo import MonteCarloResult, monte_carlo

GENTLE = np.c_[np.full(34, 2.0), np.r_[[-0.3] * 10, [0.0] * 4, [0.3] * 20]]
# Nominal tip of GENTLE in the default tissue at stages 20 and 28, and at the end (tissue frame, mm).
BELOW_AT = (40.09, 37.37)
ABOVE_AT = (56.58, 37.42)
END = (68.88, 38.34)
CYST_RADIUS = 2.5
#: Two solvers (or the core and the System path) agree on a run to round-off, what "equal to the full
#: solver" means (issue 12): final states within 1e-9 mm and 1e-11 rad.
POSITION_TOL, HEADING_TOL = 1e-9, 1e-11


def disc(cx: float, cy: float, r: float, n: int = 16) -> np.ndarray:
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.c_[cx + r * np.cos(a), cy + r * np.sin(a)]


def colliding_scene(sides: str = "both", gap: float = 0.2) -> Scene:
    """``sides``: "below", "above" or "both" cysts ``gap`` mm from the gentle plan's path."""
    cysts = []
    if sides in ("below", "both"):
        cysts.append(Obstacle("cyst_below", disc(BELOW_AT[0], BELOW_AT[1] - gap - CYST_RADIUS, CYST_RADIUS)))
    if sides in ("above", "both"):
        cysts.append(Obstacle("cyst_above", disc(ABOVE_AT[0], ABOVE_AT[1] + gap + CYST_RADIUS, CYST_RADIUS)))
    return Scene.default().with_changes(obstacles=tuple(cysts), target={"center": list(END), "radius": 2.0})


def gentle_plan(sim: Simulator) -> Plan:
    return Plan.from_controls(sim, GENTLE)


@functools.lru_cache(maxsize=None)
def two_cysts_case() -> tuple[Scene, Simulator, Plan, Any]:
    """The two-cyst scene, its gentle plan and the persistent-model controller: runs collide, reach
    and miss, so outcomes differ run to run (closed loop; more collisions in open loop)."""
    from needle_py.estimation.controller import design_controller
    from needle_py.estimation.linearization import linearize

    scene = colliding_scene("both")
    sim = Simulator(scene)
    plan = gentle_plan(sim)
    return scene, sim, plan, design_controller(linearize(sim, plan), scene, "persistent")


def everything(r: MonteCarloResult) -> dict[str, Any]:
    """Every field of a Monte-Carlo result, as arrays (the counts dict by key)."""
    out: dict[str, Any] = {}
    for name in MonteCarloResult.__dataclass_fields__:
        value = getattr(r, name)
        if isinstance(value, dict):
            for k, v in value.items():
                out[f"{name}.{k}"] = np.asarray(v)
        else:
            out[name] = np.asarray(value)
    return out


def core_runs(
    sim: Simulator, plan: Plan, pc: Any, seed: int, first: int, n: int, keep: int, mode: str = "persistent"
) -> dict[str, np.ndarray]:
    """The core's per-run arrays (outcome flags, first collision's obstacle and stage, final deviation,
    trajectories) for runs first … first + n − 1: what monte_carlo aggregates."""
    c, m = pc.controller, pc.controller.model
    z_nominal = np.array([sim.observe(y, pc.sensor) for y in plan.states])
    gains = [np.ascontiguousarray(a, dtype=np.float64) for a in (c.L, c.K, m.A, m.B, m.H)]
    raw = sim._core.monte_carlo(
        plan.states[0],
        np.ascontiguousarray(plan.reduced),
        z_nominal,
        np.ascontiguousarray(plan.controls),
        *gains,
        mode=mode,
        sensor=pc.sensor,
        seed=seed,
        first_run=first,
        n_runs=n,
        keep_trajectories=keep,
    )
    return {
        k: np.asarray(getattr(raw, k))
        for k in (
            "success",
            "collided",
            "exited",
            "in_target",
            "collision_obstacle",
            "collision_stage",
            "final_deviation",
            "trajectories",
        )
    }


def run_case(n_runs: int, seed: int, keep: int, chunk: int, mode: str = "persistent") -> MonteCarloResult:
    """The two-cyst case's Monte Carlo (tissue sensor, persistent controller)."""
    from needle_py.estimation.controller import design_controller
    from needle_py.estimation.linearization import linearize

    scene = colliding_scene("both")
    sim = Simulator(scene)
    plan = gentle_plan(sim)
    pc = design_controller(linearize(sim, plan), scene, "persistent")
    return monte_carlo(sim, plan, pc, n_runs, seed, mode=mode, keep_trajectories=keep, chunk=chunk)


def assert_same_runs(a: MonteCarloResult, b: MonteCarloResult) -> None:
    """Two Monte Carlos of the same runs (another solver, another path): the same outcomes run by
    run, final deviations and kept trajectories to round-off."""
    np.testing.assert_array_equal(a.success, b.success)
    assert a.counts == b.counts
    np.testing.assert_array_equal(a.collisions, b.collisions)
    dev = np.abs(a.final_deviation - b.final_deviation)
    assert dev[:, [0, 1, 3]].max() <= POSITION_TOL and dev[:, 2].max() <= HEADING_TOL
    np.testing.assert_allclose(a.trajectories, b.trajectories, rtol=0, atol=POSITION_TOL)


def assert_same(a: dict[str, Any], b: dict[str, Any], what: str) -> None:
    assert a.keys() == b.keys(), what
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=f"{what}: {k}")


def _segments_hit_convex(a: np.ndarray, b: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Exact: does each segment a_i → b_i meet the closed convex polygon (Cyrus–Beck clipping)?"""
    poly = np.asarray(polygon, dtype=float)
    area = 0.5 * np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1])
    d = b - a
    t0, t1 = np.zeros(len(a)), np.ones(len(a))
    ok = np.ones(len(a), dtype=bool)
    for v, w in zip(poly, np.roll(poly, -1, axis=0), strict=True):
        e = w - v
        normal = np.array([e[1], -e[0]]) * (1.0 if area > 0 else -1.0)  # outward
        num = normal @ v - a @ normal  # inside: normal·(a + t d) <= normal·v
        den = d @ normal
        parallel = den == 0
        ok &= ~(parallel & (num < 0))
        with np.errstate(divide="ignore", invalid="ignore"):
            r = num / den
        t1 = np.where(~parallel & (den > 0), np.minimum(t1, r), t1)
        t0 = np.where(~parallel & (den < 0), np.maximum(t0, r), t0)
    return ok & (t0 <= t1)


def linear_loop_rate(pc: Any, scene: Scene, plan: Plan, n: int, seed: int) -> tuple[float, float]:
    """Success rate of the controller's own linear closed loop (model §6: y_t = F_t y_{t−1} + G_t w_t,
    y_0 ~ N(0, R_0)) sampled n times, with the scene's true (convex) obstacle polygons tested against
    each straight cut between stage tips, the tissue rectangle and the target: what the truncated
    estimate approximates without sampling. Returns (rate, standard error)."""
    loop, Q, R0 = pc.closed_loop()
    F, G = np.asarray(loop.F), np.asarray(loop.G)
    rng = np.random.default_rng(seed)

    def sqrt_psd(c: np.ndarray) -> np.ndarray:
        w, v = np.linalg.eigh(0.5 * (c + c.T))
        return v * np.sqrt(np.clip(w, 0.0, None))

    y = rng.standard_normal((n, R0.shape[0])) @ sqrt_psd(R0).T
    lo, hi = np.min(scene.tissue.polygon, axis=0), np.max(scene.tissue.polygon, axis=0)
    ok = np.ones(n, dtype=bool)
    prev = plan.reduced[0, :2] + y[:, :2]
    boxes = [(np.min(o.polygon, axis=0), np.max(o.polygon, axis=0), o.polygon) for o in scene.obstacles]
    for t in range(1, plan.n_stages + 1):
        w = rng.standard_normal((n, Q.shape[-1])) @ sqrt_psd(Q[t - 1]).T
        y = y @ F[t - 1].T + w @ G[t - 1].T
        p = plan.reduced[t, :2] + y[:, :2]
        for box_lo, box_hi, polygon in boxes:
            # Only a cut whose bounding box meets the obstacle's can meet it (exact, and most are far).
            near = np.flatnonzero(
                ok & (np.minimum(prev, p) <= box_hi).all(axis=1) & (np.maximum(prev, p) >= box_lo).all(axis=1)
            )
            ok[near] &= ~_segments_hit_convex(prev[near], p[near], polygon)
        ok &= ((p > lo) & (p < hi)).all(axis=1)
        prev = p
    ok &= scene.target.contains(prev)
    rate = float(ok.mean())
    return rate, float(np.sqrt(max(rate * (1 - rate), 1.0 / n) / n))


def estimate_from_arrays(
    F: Any, G: Any, Q: Any, R0: Any, constraints: Any, y0: Any = None, n_x: Any = None, **options: Any
) -> ProbabilityResult:
    """The generic estimator called with the loop's arrays as keywords (the fuzz and bad-input cases
    draw them one by one)."""
    return success_probability_linear(LinearGaussianLoop(F, G, Q, R0, y0, n_x), constraints, **options)
