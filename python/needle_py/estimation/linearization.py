"""Linearisation of the simulator around a plan (model §5), computed in Rust in parallel.

The linear model, in deviations x̄ = x − x*, ū = u − u* (stage t = 1 … T, stored at index t − 1):

    x̄_t = A_t x̄_{t−1} + B_t ū_{t−1} + V_t s̄_a + S_t s̄_p,      z̄_t = H_t x̄_t + H^s_t s̄_p + W n_t

with x = (tip x, tip y, heading Θ, inserted length L) in the tissue frame, u = (δ, c),
s_a = (e_δ, e_κ) drawn each stage, and s_p = (ln E, ν, ln μ_f, ln F_c) persistent. S_t comes from
whole-rollout sensitivities Φ_t = ∂x_t/∂s_p (S_t = Φ_t − A_t Φ_{t−1}), because a one-step
derivative cannot see how s_p shaped the deformation already present.

For the world sensor the same holds for the observation: the image of the tip depends on the
deformation the whole shaft made, so a deviation the dynamics produced changes z differently from
the same deviation of the tip alone (the one-step H). The linearisation therefore also carries the
whole-rollout responses Γ, Ω of x_t and z_t to every noise source, from which
:func:`needle_py.estimation.controller.world_observation` fits the observation model the noise produces.

Any other :class:`~needle_py.contract.System` (model §12) is linearised by the same scheme in
Python (:func:`finite_differences`): the same one-step differences, whole-rollout Φ, Ψ, and Γ, Ω
for the sensors the system lists in ``history_sensors``; the shapes are then the system's
(n_x, n_u, n_a = actuation parameters, n_p = persistent ones, n_z of the sensor).
"""

from __future__ import annotations

from concurrent.futures import Executor
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

import needle_py._core as _core

from .._util.choices import SENSORS, SOLVERS, Sensor, Solver, check_choice
from .._util.parallel import run_tasks
from .._util.sealed import Sealed
from ..contract import (
    check_system,
    checked_observation,
    checked_reduced,
    checked_step,
    history_sensors,
    observation_size,
)
from ..planning.planner import Plan
from ..tissue.simulator import DEFAULT_BAND_WIDTH, Simulator

#: Columns of S and H^s, rows of Φ's parameter axis: the persistent parameters, log where marked.
PERSISTENT_NAMES: tuple[str, ...] = tuple(_core.PERSISTENT_NAMES)
#: Columns of V: the per-stage actuation errors.
ACTUATION_NAMES: tuple[str, ...] = tuple(_core.ACTUATION_NAMES)


@dataclass(frozen=True)
class Linearization(Sealed):
    """The linear model of one plan.

    Attributes
    ----------
    A : (T, 4, 4)
    B : (T, 4, 2)
    V : (T, 4, 2)
        Response to (e_δ, e_κ) of the stage.
    S : (T, 4, 4)
        Response to s_p = (ln E, ν, ln μ_f, ln F_c).
    Phi : (T+1, 4, 4)
        Whole-rollout sensitivities ∂x_t/∂s_p; Phi[0] = 0.
    H : (T+1, n_z, 4)
        One-step observation Jacobians ∂h/∂x (n_z = 2 tissue sensor, exact; 4 world sensor, the
        tip moved alone: the design fits the world sensor's H to Gamma, Omega instead).
    Hs : (T+1, n_z, 4)
        Direct dependence of the observation on s_p, Ψ − H Φ with this H (zero for the tissue
        sensor).
    W : (n_z, n_z)
        Imaging noise input matrix (identity: the noise is per coordinate).
    sensor : {"tissue", "world"}
    x_nominal : (T+1, 4)
    u_nominal : (T, 2)
    Psi : (T+1, n_z, 4) or None
        Whole-rollout sensitivities ∂z_t/∂s_p.
    Gamma : (T+1, k, 4) or None
        World sensor: whole-rollout responses ∂x_t/∂w to the k = 4 + 2T noise sources w — the
        initial reduced state (4), then (e_δ, e_κ) of stage 1 … T; zero where a source acts after
        t. None for the tissue sensor, whose H is exact.
    Omega : (T+1, k, n_z) or None
        World sensor: ∂z_t/∂w from the same rollouts.
    """

    A: NDArray[np.float64]
    B: NDArray[np.float64]
    V: NDArray[np.float64]
    S: NDArray[np.float64]
    Phi: NDArray[np.float64]
    H: NDArray[np.float64]
    Hs: NDArray[np.float64]
    W: NDArray[np.float64]
    sensor: Sensor
    x_nominal: NDArray[np.float64]
    u_nominal: NDArray[np.float64]
    Psi: NDArray[np.float64] | None = None
    Gamma: NDArray[np.float64] | None = None
    Omega: NDArray[np.float64] | None = None

    @property
    def n_stages(self) -> int:
        return len(self.A)


def linearize(
    sim: Simulator | Any,
    plan: Plan,
    sensor: Sensor | str = "tissue",
    solver: Solver | None = None,
    band_width: float = DEFAULT_BAND_WIDTH,
    executor: Executor | None = None,
    band: Any = None,
) -> Linearization:
    """Linearise ``sim`` around ``plan`` by central finite differences (model §5).

    A :class:`~needle_py.tissue.simulator.Simulator` is linearised in Rust: (2·4 + 2·2 + 2·2) steps per
    stage plus 2·4 whole rollouts, in parallel, GIL released; the world sensor adds 2·4 rollouts
    and, per stage t, 2·2 rollouts from y*_{t−1} (about 2 T (T + 1) more steps). Any other
    :class:`~needle_py.contract.System` goes through its own ``linearize(plan, sensor)`` if it has one
    (the contract's optional member: the 3-D needle's runs in the core) or :func:`finite_differences`
    (``solver``, ``band_width`` and ``band`` are the 2-D needle's and do not apply), its tasks on
    ``executor`` if given.

    ``solver="condensed"`` steps the needle's tissue on ``band`` (:meth:`Simulator.condensed_band`; by
    default the band of ``band_width`` mm around this plan's shaft): a refinement keeps the band of
    the plan it started from across its iterations. Perturbed rollouts that leave it fall back exactly.
    By default (None) condensed, for both sensors: measured on the default scene with the band's set-up
    (``benchmarks/estimate.py``), 0.27 s against 1.06 s per plan for the world sensor (its
    whole-rollout sensitivities are ~2 T² steps), 0.22 s against 0.34 s for the tissue sensor (the
    implicit cut's probe is a second solve per full step; with the explicit cut the tissue sensor's
    set-up cost more than its ~16 T steps saved, and it linearised full).
    """
    if not isinstance(sim, Simulator):
        own = getattr(sim, "linearize", None)
        if own is None:
            return finite_differences(sim, plan, sensor, executor)
        check_system(sim)
        if not isinstance(plan, Plan):
            raise ValueError(f"plan: expected a Plan, got {type(plan).__name__}")
        if not callable(own):
            raise ValueError("system.linearize: expected a method linearize(plan, sensor)")
        lin = own(plan, sensor)
        if not isinstance(lin, Linearization):
            raise ValueError(f"system.linearize: expected a Linearization, got {type(lin).__name__}")
        _check_shapes(lin, sim, plan, sensor)
        return lin
    solver = "condensed" if solver is None else solver
    check_choice("solver", solver, SOLVERS)
    if len(plan.states) != plan.n_stages + 1:
        raise ValueError("plan: needs its T+1 stored states (load plans with load_plans to re-simulate them)")
    if solver == "full":
        band = None
    elif band is None:
        band = sim.condensed_band(plan.states[-1].shaft_material(), band_width)
    sensor = check_choice("sensor", sensor, SENSORS)  # as sim.linearize would, typed for Linearization
    return from_core(sim.linearize(plan.states, plan.controls, sensor, band), plan)


def from_core(core: _core.Linearization, plan: Plan) -> Linearization:
    """The core's linearisation of ``plan`` (2-D or 3-D) as a :class:`Linearization`."""
    n_z = core.H.shape[1]
    return Linearization(
        A=core.A,
        B=core.B,
        V=core.V,
        S=core.S,
        Phi=core.Phi,
        H=core.H,
        Hs=core.Hs,
        W=np.eye(n_z),
        sensor=core.sensor,  # type: ignore[arg-type]
        x_nominal=np.asarray(plan.reduced, dtype=np.float64),
        u_nominal=np.asarray(plan.controls, dtype=np.float64),
        Psi=core.Psi,
        Gamma=core.Gamma,
        Omega=core.Omega,
    )


# -- the same scheme in Python, for any system (model §5, §12) ---------------------------------


def _difference(plus: NDArray[np.float64], minus: NDArray[np.float64], width: float) -> NDArray[np.float64]:
    return (plus - minus) / width


def _stage_jacobians(task: tuple[Any, Any, NDArray[np.float64]]) -> tuple[NDArray[np.float64], ...]:
    """A_t, B_t, V_t by one-step central differences from y*_{t−1} (a task: it pickles)."""
    system, y, u = task
    pm, steps = system.parameter_model, system.fd_steps
    s0 = np.asarray(pm.nominal, dtype=np.float64)
    x = checked_reduced(system, y)
    n_x, n_u, n_p = x.size, u.size, pm.n_persistent
    A, B, V = np.zeros((n_x, n_x)), np.zeros((n_x, n_u)), np.zeros((n_x, pm.n_actuation))

    def after(y0: Any, u0: NDArray[np.float64], s: NDArray[np.float64]) -> NDArray[np.float64]:
        return checked_step(system, y0, u0, s)[1]

    for j, h in enumerate(np.asarray(steps.x, dtype=np.float64)):
        xp, xm = x.copy(), x.copy()
        xp[j] += h
        xm[j] -= h
        A[:, j] = _difference(
            after(system.with_reduced(y, xp), u, s0), after(system.with_reduced(y, xm), u, s0), 2.0 * h
        )
    for j, h in enumerate(np.asarray(steps.u, dtype=np.float64)):
        up, um = u.copy(), u.copy()
        up[j] += h
        um[j] -= h
        B[:, j] = _difference(after(y, up, s0), after(y, um, s0), 2.0 * h)
    for j in range(pm.n_actuation):
        h = float(pm.fd_steps[n_p + j])
        V[:, j] = _difference(
            after(y, u, pm.shifted(s0, n_p + j, h)), after(y, u, pm.shifted(s0, n_p + j, -h)), 2.0 * h
        )
    return A, B, V


def _observation_jacobian(task: tuple[Any, Any, str, int]) -> NDArray[np.float64]:
    """H_t = ∂h/∂x by central differences of the observation of the perturbed state."""
    system, y, sensor, n_z = task
    x = checked_reduced(system, y)
    H = np.zeros((n_z, x.size))
    for j, h in enumerate(np.asarray(system.fd_steps.x, dtype=np.float64)):
        xp, xm = x.copy(), x.copy()
        xp[j] += h
        xm[j] -= h
        H[:, j] = _difference(
            checked_observation(system, system.with_reduced(y, xp), sensor, n_z),
            checked_observation(system, system.with_reduced(y, xm), sensor, n_z),
            2.0 * h,
        )
    return H


def _track(
    task: tuple[Any, Any, NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], str, int],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """x_t, z_t of a rollout of ``controls`` from y with parameters ``first`` in its first stage
    and ``rest`` after it: (k+1, n_x), (k+1, n_z)."""
    system, y, controls, first, rest, sensor, n_z = task
    xs, zs = [checked_reduced(system, y)], [checked_observation(system, y, sensor, n_z)]
    for t, u in enumerate(controls):
        y, x = checked_step(system, y, u, first if t == 0 else rest)
        xs.append(x)
        zs.append(checked_observation(system, y, sensor, n_z))
    return np.array(xs), np.array(zs)


def finite_differences(
    system: Any, plan: Plan, sensor: str, executor: Executor | None = None
) -> Linearization:
    """Linearise any :class:`~needle_py.contract.System` around ``plan`` by the scheme of model §5,
    in Python.

    One-step central differences from the stored states give A_t (x perturbed by
    ``with_reduced``), B_t and V_t (the actuation parameters' coordinates); whole rollouts in
    each persistent coordinate give Φ_t = ∂x_t/∂θ_p and Ψ_t = ∂z_t/∂θ_p, S_t = Φ_t − A_t Φ_{t−1}
    and H^s_t = Ψ_t − H_t Φ_t. For a sensor in the system's ``history_sensors`` also Γ_t, Ω_t:
    rollouts perturbed in each noise source (the initial x from y*_0, stage k's actuation from
    y*_{k−1}); a perturbation of the initial x that ``with_reduced`` refuses (ValueError) is
    differenced one-sidedly. Steps: the system's ``fd_steps`` and ``parameter_model.fd_steps``
    (:meth:`~needle_py.contract.ParameterModel.fd_half_widths` near a bound). Cost as the Rust
    path's: (2 n_x + 2 n_u + 2 n_a) steps per stage plus 2 n_p rollouts, and 2 n_x H columns per
    state. Steps go through ``system.step``, which clamps the controls: plans should keep their
    controls further than the u steps from the bounds (the planners' control margin does).
    """
    check_system(system)
    if not isinstance(plan, Plan):
        raise ValueError(f"plan: expected a Plan, got {type(plan).__name__}")
    n_z = observation_size(system, sensor)
    T = plan.n_stages
    if T < 1:
        raise ValueError("plan: has no stages")
    if len(plan.states) != T + 1:
        raise ValueError("plan: needs its T+1 stored states")
    n_u = len(system.control_names)
    controls = np.asarray(plan.controls, dtype=np.float64)
    if controls.shape != (T, n_u):
        raise ValueError(f"plan.controls: expected shape ({T}, {n_u}), got {controls.shape}")
    pm = system.parameter_model
    s0 = np.asarray(pm.nominal, dtype=np.float64)
    n_p = pm.n_persistent
    stages = run_tasks(_stage_jacobians, [(system, plan.states[t], controls[t]) for t in range(T)], executor)
    A = np.array([j[0] for j in stages])
    B = np.array([j[1] for j in stages])
    V = np.array([j[2] for j in stages])
    H = np.array(run_tasks(_observation_jacobian, [(system, y, sensor, n_z) for y in plan.states], executor))
    sides = [pm.fd_half_widths(j) for j in range(n_p)]
    shifted = [
        pm.shifted(s0, j, sign * h) for j, (hp, hm) in enumerate(sides) for sign, h in ((1, hp), (-1, hm))
    ]
    tracks = run_tasks(
        _track, [(system, plan.states[0], controls, s, s, sensor, n_z) for s in shifted], executor
    )
    n_x = A.shape[1]
    Phi, Psi = np.zeros((T + 1, n_x, n_p)), np.zeros((T + 1, n_z, n_p))
    for j, (hp, hm) in enumerate(sides):
        (xp, zp), (xm, zm) = tracks[2 * j], tracks[2 * j + 1]
        Phi[:, :, j] = _difference(xp, xm, hp + hm)
        Psi[:, :, j] = _difference(zp, zm, hp + hm)
    S = Phi[1:] - A @ Phi[:-1]
    Hs = Psi - H @ Phi
    Gamma = Omega = None
    if sensor in history_sensors(system):
        Gamma, Omega = _noise_responses(system, plan, controls, sensor, n_z, executor)
    lin = Linearization(
        A=A,
        B=B,
        V=V,
        S=S,
        Phi=Phi,
        H=H,
        Hs=Hs,
        W=np.eye(n_z),
        sensor=sensor,  # type: ignore[arg-type]
        x_nominal=np.asarray(plan.reduced, dtype=np.float64),
        u_nominal=controls,
        Psi=Psi,
        Gamma=Gamma,
        Omega=Omega,
    )
    _check_finite(lin, "linearize")
    return lin


def _check_finite(lin: Linearization, where: str) -> None:
    for name in ("A", "B", "V", "S", "Phi", "H", "Hs", "Psi", "Gamma", "Omega"):
        value = getattr(lin, name)
        if value is not None and not np.all(np.isfinite(value)):
            raise ValueError(
                f"{where}: {name} is not finite (system.step or system.observe returned a non-smooth response)"
            )


def _check_shapes(lin: Linearization, system: Any, plan: Plan, sensor: str) -> None:
    """A System's own linearisation of ``plan`` has the shapes of the system and the sensor, finite."""
    if lin.sensor != sensor:
        raise ValueError(f"system.linearize: linearised for sensor {lin.sensor!r}, asked for {sensor!r}")
    pm = system.parameter_model
    T, n_x, n_u = plan.n_stages, len(system.state_names), len(system.control_names)
    n_z, n_p, n_a = observation_size(system, sensor), pm.n_persistent, pm.n_actuation
    for name, shape in (
        ("A", (T, n_x, n_x)),
        ("B", (T, n_x, n_u)),
        ("V", (T, n_x, n_a)),
        ("S", (T, n_x, n_p)),
        ("Phi", (T + 1, n_x, n_p)),
        ("H", (T + 1, n_z, n_x)),
        ("Hs", (T + 1, n_z, n_p)),
    ):
        got = np.shape(getattr(lin, name))
        if got != shape:
            raise ValueError(f"system.linearize: {name} has shape {got}, expected {shape}")
    _check_finite(lin, "system.linearize")


def _noise_responses(
    system: Any, plan: Plan, controls: NDArray[np.float64], sensor: str, n_z: int, executor: Executor | None
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Γ_t = ∂x_t/∂w, Ω_t = ∂z_t/∂w (T+1, k, ·) for the k = n_x + n_a T noise sources w: the
    initial reduced state, then the actuation errors of stage 1 … T (zero before a source acts)."""
    pm = system.parameter_model
    s0 = np.asarray(pm.nominal, dtype=np.float64)
    n_p, n_a = pm.n_persistent, pm.n_actuation
    T = len(controls)
    y0 = plan.states[0]
    x0 = checked_reduced(system, y0)
    n_x = x0.size
    hx = np.asarray(system.fd_steps.x, dtype=np.float64)
    tasks, widths, firsts = [], [], []
    for src in range(n_x):
        h = float(hx[src])
        moved = []
        for eps in (h, -h):
            x = x0.copy()
            x[src] += eps
            try:
                moved.append((eps, system.with_reduced(y0, x)))
            except ValueError:  # a start the system refuses: difference one-sidedly into it
                moved.append((0.0, y0))
        (hp, yp), (hm, ym) = moved
        if hp == hm:
            raise ValueError(
                f"system.with_reduced: refuses the initial state moved either way in {system.state_names[src]}"
            )
        widths.append(hp - hm)
        firsts.append(0)
        tasks += [(system, yp, controls, s0, s0, sensor, n_z), (system, ym, controls, s0, s0, sensor, n_z)]
    for k in range(T):
        for j in range(n_a):
            h = float(pm.fd_steps[n_p + j])
            widths.append(2.0 * h)
            firsts.append(k)
            tasks += [
                (system, plan.states[k], controls[k:], pm.shifted(s0, n_p + j, e), s0, sensor, n_z)
                for e in (h, -h)
            ]
    tracks = run_tasks(_track, tasks, executor)
    n_src = n_x + n_a * T
    Gamma, Omega = np.zeros((T + 1, n_src, n_x)), np.zeros((T + 1, n_src, n_z))
    for src in range(n_src):
        (xp, zp), (xm, zm) = tracks[2 * src], tracks[2 * src + 1]
        first = firsts[src]
        # A stage's actuation error acts on the states after it, not on the one it starts from.
        skip = int(src >= n_x)
        Gamma[first + skip :, src] = _difference(xp[skip:], xm[skip:], widths[src])
        Omega[first + skip :, src] = _difference(zp[skip:], zm[skip:], widths[src])
    return Gamma, Omega
