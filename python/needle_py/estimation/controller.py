"""The LQG controller of a plan and its a-priori distributions (model §6), from the plan's
linearisation and the scene's uncertainty model.

This is where the needle meets the generic linear-system modules :mod:`needle_py.estimation.lqg` and
:mod:`needle_py.estimation.lqgmp`: it builds Cov(s_p), Cov(s_a), the imaging noise and P_0 from the scene,
joins them to the linearisation (:func:`uncertain_linearization`), and from that the per-stage or
persistent (augmented) linear model, the tissue-frame cost, and the gains. The probability of
success of a :class:`PlanController` is :func:`needle_py.estimation.constraints.plan_success_probability`.

Given a :class:`~needle_py.contract.System` instead of a scene, the covariances are the system's
(:func:`system_covariances`: its :class:`~needle_py.contract.ParameterModel` and
:class:`~needle_py.contract.Noise`) and the default cost its ``tracking_cost``.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from .._util.choices import LOOPS, NOISE_MODELS, Loop, NoiseModel, check_choice
from .._util.sealed import Sealed
from ..contract import check_system, observation_size
from ..tissue.scene import Scene
from .linearization import Linearization
from .lqg import LqgController, design_lqg, tissue_cost
from .lqgmp import (
    APriori,
    ClosedLoop,
    UncertainLinearization,
    apriori_of,
    closed_loop,
    per_stage_model,
    persistent_model,
)


def plan_id(controls: NDArray[np.float64], reduced: NDArray[np.float64]) -> str:
    """A short fingerprint of a plan's nominal controls and states."""
    h = hashlib.sha256(np.ascontiguousarray(controls, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(reduced, dtype=np.float64).tobytes())
    return h.hexdigest()[:16]


@dataclass(frozen=True)
class Covariances(Sealed):
    """The scene's uncertainty as covariances (model §3), in the linear model's variables.

    sp : (4, 4), of s_p = (ln E, ν, ln μ_f, ln F_c); sa : (2, 2), of (e_δ, e_κ);
    imaging : (n_z, n_z); P0 : (4, 4), of the initial reduced state (L is known exactly).
    """

    sp: NDArray[np.float64]
    sa: NDArray[np.float64]
    imaging: NDArray[np.float64]
    P0: NDArray[np.float64]


def covariances(scene: Scene, n_z: int = 2) -> Covariances:
    u = scene.uncertainty
    return Covariances(
        sp=np.diag(
            [
                u.log_sigma_youngs_modulus,
                u.sigma_poisson_ratio,
                u.log_sigma_friction,
                u.log_sigma_cutting_force,
            ]
        )
        ** 2,
        sa=np.diag([u.sigma_insertion, u.sigma_curvature]) ** 2,
        imaging=u.imaging_noise**2 * np.eye(n_z),
        P0=np.diag([u.initial_position, u.initial_position, u.initial_heading, 0.0]) ** 2,
    )


def system_covariances(system: Any, sensor: str) -> Covariances:
    """A system's uncertainty as :class:`Covariances`: Cov θ_p, Cov θ_a from its parameter model,
    ``P0`` and the imaging noise of ``sensor`` from its noise."""
    check_system(system)
    n_z = observation_size(system, sensor)
    pm, noise = system.parameter_model, system.noise
    imaging = np.asarray(noise.imaging[sensor], dtype=np.float64)
    if imaging.shape != (n_z, n_z):
        raise ValueError(
            f"system.noise.imaging[{sensor!r}]: expected shape ({n_z}, {n_z}), got {imaging.shape}"
        )
    return Covariances(
        sp=np.asarray(pm.cov_persistent, dtype=np.float64),
        sa=np.asarray(pm.cov_actuation, dtype=np.float64),
        imaging=imaging,
        P0=np.asarray(noise.P0, dtype=np.float64),
    )


def _covariances_of(lin: Linearization, uncertainty: Any) -> Covariances:
    if isinstance(uncertainty, Scene):
        return covariances(uncertainty, lin.H.shape[1])
    return system_covariances(uncertainty, lin.sensor)


@dataclass(frozen=True)
class WorldObservation(Sealed):
    """The world sensor's observation model fitted to whole-rollout responses (see
    :func:`world_observation`).

    H : (T+1, n_z, 4); Hs : (T+1, n_z, 4); residual : (T+1, n_z, n_z), the covariance of the part of
    z̄_t that neither x̄_t nor s̄_p explains (zero at t = 0).
    """

    H: NDArray[np.float64]
    Hs: NDArray[np.float64]
    residual: NDArray[np.float64]


def world_observation(lin: Linearization, cov: Covariances) -> WorldObservation:
    """H_t, H^s_t of the world sensor as the dynamics produce them (model §5, in the spirit of S_t).

    φ(P_tip) depends on the deformation the whole shaft made, which x does not carry, so the
    one-step H (the tip moved alone) mispredicts how z moves with a deviation the noise produced:
    the shaft moved with it since the stage the noise acted. With Γ_t, Ω_t the whole-rollout
    responses of x_t, z_t to the noise sources w (initial state ~ P_0, each stage's s_a ~ Cov s_a)
    and C = Cov(w), the best linear predictor of z̄_t from x̄_t given s̄_p is

        H_t = H¹_t + (Ω_tᵀ C Γ_t − H¹_t Γ_tᵀ C Γ_t) (Γ_tᵀ C Γ_t)⁺,   H^s_t = Ψ_t − H_t Φ_t,

    (the one-step H¹ kept in directions the noise does not excite), and what it leaves,
    (Ω_t − Γ_t H_tᵀ)ᵀ C (Ω_t − Γ_t H_tᵀ), joins the imaging noise. What stays unmodelled: H
    depends on s_p (the heading column scales with F_c/E), which a linear model cannot carry.
    """
    if lin.Gamma is None or lin.Omega is None or lin.Psi is None:
        raise ValueError("lin: has no whole-rollout noise responses (linearise with sensor='world')")
    T = lin.n_stages
    C = scipy.linalg.block_diag(cov.P0, *([cov.sa] * T))
    if lin.Gamma.shape[1] != C.shape[0]:
        raise ValueError(f"lin.Gamma: expected {C.shape[0]} noise sources, got {lin.Gamma.shape[1]}")
    H = lin.H.copy()
    residual = np.zeros((T + 1, H.shape[1], H.shape[1]))
    for t in range(1, T + 1):
        G, Om = lin.Gamma[t], lin.Omega[t]
        Cxx, Czx = G.T @ C @ G, Om.T @ C @ G
        H[t] = lin.H[t] + (Czx - lin.H[t] @ Cxx) @ np.linalg.pinv(Cxx, rcond=1e-10, hermitian=True)
        E = Om - G @ H[t].T
        R = E.T @ C @ E
        residual[t] = 0.5 * (R + R.T)
    Hs = lin.Psi - H @ lin.Phi
    return WorldObservation(H=H, Hs=Hs, residual=residual)


def uncertain_linearization(lin: Linearization, scene: Scene | Any) -> UncertainLinearization:
    """``lin`` with the covariances of ``scene`` (:func:`covariances`) or of a system
    (:func:`system_covariances`), the input of both noise models.

    With whole-rollout noise responses (the needle's world sensor, a system's history sensor), H
    and H^s are those fitted to them (:func:`world_observation`) and what they leave unexplained
    joins the imaging noise; otherwise H^s = Ψ − HΦ where it is not zero (the Rust core leaves it
    zero for the tissue sensor, whose observation is x's).
    """
    cov = _covariances_of(lin, scene)
    H, Hs, imaging = lin.H, None, cov.imaging
    if lin.Gamma is not None:
        obs = world_observation(lin, cov)
        H, Hs, imaging = obs.H, obs.Hs, cov.imaging + obs.residual
    elif np.any(lin.Hs):
        Hs = lin.Hs
    return UncertainLinearization(
        A=lin.A,
        B=lin.B,
        S=lin.S,
        V=lin.V,
        H=H,
        Hs=Hs,
        W=lin.W,
        cov_sp=cov.sp,
        cov_sa=cov.sa,
        cov_imaging=imaging,
        P0=cov.P0,
    )


@dataclass(frozen=True)
class PlanController(Sealed):
    """A plan's LQG controller (which holds the linear model it was designed on).

    Attributes
    ----------
    controller : LqgController
        Its model has n = 4 (per-stage) or 8 (persistent: x augmented with s_p).
    noise_model : {"persistent", "per_stage"}
    sensor : {"tissue", "world"}
    plan_id : str
        :func:`plan_id` of the plan it was designed for.
    x_nominal : (T+1, 4)
        The plan's nominal reduced states (the constraints are built around them).
    """

    controller: LqgController
    noise_model: NoiseModel
    sensor: str
    plan_id: str
    x_nominal: NDArray[np.float64] = field(repr=False)

    @property
    def n_stages(self) -> int:
        return len(self.controller.L)

    def apriori(self) -> APriori:
        """A-priori distributions of (x̄, x̂) along the plan (LQG-MP)."""
        return apriori_of(self.controller)

    def closed_loop(
        self, loop: Loop = "closed"
    ) -> tuple[ClosedLoop, NDArray[np.float64], NDArray[np.float64]]:
        """The joint (x̄, x̂) dynamics with their noise covariance Q_t = blockdiag(M_t, N_t) and
        R_0 = diag(P_0, 0) (model §6), as the estimators take them: (loop, Q (T, q+r, q+r),
        R0 (2n, 2n)).

        ``loop="open"``: the same LQG-MP dynamics with zero gains, L = K = 0, the plan executed
        without feedback (as :func:`~needle_py.validation.montecarlo.monte_carlo` ``loop="open"`` runs it):
        F_t = blockdiag(A_t, A_t), so x̄_t = A_t x̄_{t−1} + V_t m_t from x̄_0 ~ N(0, P_0) and the
        estimate stays 0, unused.
        """
        check_choice("loop", loop, LOOPS)
        c, m = self.controller, self.controller.model
        L, K = (c.L, c.K) if loop == "closed" else (np.zeros_like(c.L), np.zeros_like(c.K))
        joint = closed_loop(m.A, m.B, m.V, m.H, m.W, L, K)
        # The model's M (T, q, q) and N (T+1, r, r) are per stage (check_linear_model).
        T, n, q, r = m.stages, m.n, m.M.shape[-1], m.N.shape[-1]
        Q = np.zeros((T, q + r, q + r))
        Q[:, :q, :q] = m.M
        Q[:, q:, q:] = m.N[1:]
        R0 = np.zeros((2 * n, 2 * n))
        R0[:n, :n] = m.P0
        return joint, Q, R0


def design_controller(
    lin: Linearization,
    scene: Scene | Any,
    noise_model: NoiseModel = "persistent",
    cost: tuple[Any, Any] | None = None,
) -> PlanController:
    """LQR + Kalman gains for the plan ``lin`` was made from, on the chosen noise model.

    ``scene`` is the needle's scene, or a :class:`~needle_py.contract.System` whose parameter model
    and noise give the covariances. ``cost`` is (C, D) on the (possibly augmented) state; default
    :func:`needle_py.estimation.lqg.tissue_cost` for a scene (the tip's deviation in the tissue frame, L and
    the parameters unweighted), the system's ``tracking_cost`` for a system (the augmented
    parameters unweighted).
    """
    check_choice("noise_model", noise_model, NOISE_MODELS)
    build = persistent_model if noise_model == "persistent" else per_stage_model
    model = build(uncertain_linearization(lin, scene))
    n_x = lin.A.shape[1]
    if cost is not None:
        C, D = cost
    elif isinstance(scene, Scene):
        C, D = tissue_cost(n_x=4, n_p=model.n - 4)
    else:
        C_x, D = scene.tracking_cost()
        C = np.zeros((model.n, model.n))
        C[:n_x, :n_x] = C_x
    pid = plan_id(lin.u_nominal, lin.x_nominal)
    return PlanController(design_lqg(model, C, D, plan_id=pid), noise_model, lin.sensor, pid, lin.x_nominal)
