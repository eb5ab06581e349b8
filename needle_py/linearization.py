"""Linearisation of the simulator around a plan (DESIGN §5), computed in Rust in parallel.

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
:func:`needle_py.design.world_observation` fits the observation model the noise produces.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import _core
from ._choices import SENSORS, SOLVERS, Sensor, Solver, check_choice
from .planning import Plan
from .simulator import DEFAULT_BAND_WIDTH, Simulator

#: Columns of S and H^s, rows of Φ's parameter axis: the persistent parameters, log where marked.
PERSISTENT_NAMES: tuple[str, ...] = tuple(_core.PERSISTENT_NAMES)
#: Columns of V: the per-stage actuation errors.
ACTUATION_NAMES: tuple[str, ...] = tuple(_core.ACTUATION_NAMES)


@dataclass(frozen=True)
class Linearization:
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
    sim: Simulator, plan: Plan, sensor: Sensor = "tissue", solver: Solver = "full",
    band_width: float = DEFAULT_BAND_WIDTH,
    band: Any = None,
) -> Linearization:
    """Linearise ``sim`` around ``plan`` by central finite differences (DESIGN §5).

    Costs (2·4 + 2·2 + 2·2) steps per stage plus 2·4 whole rollouts, in parallel, GIL released;
    the world sensor adds 2·4 rollouts and, per stage t, 2·2 rollouts from y*_{t−1} (about
    2 T (T + 1) more steps).

    ``solver="condensed"`` steps the tissue on ``band`` (:meth:`Simulator.condensed_band`; by default
    the band of ``band_width`` mm around this plan's shaft): a refinement keeps the band of the plan
    it started from across its iterations. Perturbed rollouts that leave it fall back exactly.
    """
    check_choice("sensor", sensor, SENSORS)
    check_choice("solver", solver, SOLVERS)
    if len(plan.states) != plan.n_stages + 1:
        raise ValueError("plan: needs its T+1 stored states (load plans with load_plans to re-simulate them)")
    if solver == "full":
        band = None
    elif band is None:
        band = sim.condensed_band(plan.states[-1].shaft_material(), band_width)
    elif not isinstance(band, _core.Band):
        raise ValueError(f"band: expected a condensed band of this simulator, got {type(band).__name__}")
    core = sim._core.linearize(plan.states, np.ascontiguousarray(plan.controls, dtype=np.float64), sensor, band)
    n_z = core.H.shape[1]
    return Linearization(
        A=core.A, B=core.B, V=core.V, S=core.S, Phi=core.Phi, H=core.H, Hs=core.Hs, W=np.eye(n_z),
        sensor=sensor, x_nominal=np.asarray(plan.reduced, dtype=np.float64),
        u_nominal=np.asarray(plan.controls, dtype=np.float64), Psi=core.Psi, Gamma=core.Gamma, Omega=core.Omega,
    )
