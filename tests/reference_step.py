"""An independent numpy/scipy implementation of the simulator step g(y, u, s) (model §4, steps 1–6).

It shares nothing with the Rust core but the mesh (nodes, triangles and Dirichlet nodes are read from a
:class:`needle_py.Simulator`, so both discretise the same problem) and the scene's numbers. Everything
else — stiffness assembly, Dirichlet elimination, factorisation, point location, the cutting kernel and
its quadrature, the averaged deformation gradient, the friction line load, the arc and the shaft's world
length — is written again here, vectorised with numpy, so that ``tests/test_reference_step.py`` can
cross-check the Rust step and ``benchmarks/step.py`` can use it as a fair baseline:

- K̂(ν) (unit Young's modulus, plane strain) is assembled once per ν with one batched einsum and a
  COO → CSC conversion, restricted to the free dofs and factorised once with SuperLU in symmetric mode
  (minimum degree on AᵀA + A, no pivoting: the matrix is SPD); the factor is cached by ν and every E
  reuses it (K = E K̂).
- Points are located with matplotlib's trapezoid map; the few it misses (outside, or on the boundary
  within round-off) go to a tolerant search like the Rust one: a k-d tree on the centroids (a triangle
  that contains p has its centroid within the largest centroid-to-vertex distance of p) and a batched
  barycentric test that keeps points up to 1e-9 outside a triangle.
- The 28 quadrature points of the kernel rule are precomputed for every triangle; a step touches only
  the triangles near the old and the new tip and the new segment's Gauss points.

Step 2 follows sim.rs, which refines model §4's cut length (world cut / |F̄τ|) by a fixed point on the
new segment's own stretch; ``exact_cut=False`` gives model §4's explicit cut literally.

Sticky flags (collided, exited, reached) are not reproduced: they do not feed back into the step.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from matplotlib.tri import TrapezoidMapTriFinder, Triangulation
from numpy.typing import NDArray
from scipy.spatial import cKDTree

FloatArray = NDArray[np.float64]

#: Barycentric tolerance of point location (points this far outside a triangle still belong to it).
LOCATE_TOL = 1e-9


def dunavant5() -> tuple[FloatArray, FloatArray]:
    """The 7-point degree-5 rule on the reference triangle: barycentric points (7, 3), weights summing to 1."""
    a1, b1, w1 = 0.059715871789770, 0.470142064105115, 0.132394152788506
    a2, b2, w2 = 0.797426985353087, 0.101286507323456, 0.125939180544827
    pts = [[1 / 3, 1 / 3, 1 / 3]]
    wts = [0.225]
    for a, b, w in ((a1, b1, w1), (a2, b2, w2)):
        pts += [[a, b, b], [b, a, b], [b, b, a]]
        wts += [w, w, w]
    return np.array(pts), np.array(wts)


def kernel_rule() -> tuple[FloatArray, FloatArray]:
    """Dunavant 5 on each of the four midpoint sub-triangles: barycentric points (28, 3), weights (28,), sum 1."""
    lam, w = dunavant5()
    v = np.eye(3)
    m01, m02, m12 = (v[0] + v[1]) / 2, (v[0] + v[2]) / 2, (v[1] + v[2]) / 2
    subs = [(v[0], m01, m02), (m01, v[1], m12), (m02, m12, v[2]), (m12, m02, m01)]
    pts = np.concatenate([lam @ np.array(s) for s in subs])
    return pts, np.tile(w / 4.0, 4)


GAUSS_2 = (np.array([0.5 - 0.5 / np.sqrt(3.0), 0.5 + 0.5 / np.sqrt(3.0)]), np.array([0.5, 0.5]))


def arc(p: FloatArray, theta: float, kappa: float, length: float) -> tuple[FloatArray, float]:
    """End point and heading of the circular arc of `length` and curvature `kappa` leaving `p` at `theta`.

    Closed form through the centre of curvature (a different formula from the Rust chord/sinc form), with a
    Taylor series for |κℓ| small, where the centre form cancels.
    """
    turn = kappa * length
    if abs(turn) < 1e-6:
        # Straight limit: x = ℓ cos θ − (κℓ²/2) sin θ …, exact to O((κℓ)^3 ℓ).
        t2 = turn * turn
        along = length * (1.0 - t2 / 6.0)
        across = length * (0.5 * turn - turn * t2 / 24.0)
        d = np.array([np.cos(theta), np.sin(theta)])
        n = np.array([-np.sin(theta), np.cos(theta)])
        return p + along * d + across * n, theta + turn
    r = 1.0 / kappa
    centre = p + r * np.array([-np.sin(theta), np.cos(theta)])
    end = centre + r * np.array([np.sin(theta + turn), -np.cos(theta + turn)])
    return end, theta + turn


@dataclass(frozen=True)
class ReferenceState:
    """y = (U, shaft, τ, L) of model §4 (flags left out).

    Attributes
    ----------
    U : (2n,)
        Nodal displacements x0, y0, x1, …, mm.
    shaft : (k+1, 2)
        Material points P_0 … P_k, mm.
    elements : (k+1,)
        Containing triangle of each shaft point, -1 outside the tissue.
    weights : (k+1, 3)
        Barycentric weights of each shaft point in its triangle.
    cuts : (k,)
        Material arc length of each cut (P_{i-1}, P_i), mm.
    heading : float
        Θ, material heading of the channel at the tip, rad.
    L : float
        Inserted length, mm.
    """

    U: FloatArray
    shaft: FloatArray
    elements: NDArray[np.int64]
    weights: FloatArray
    cuts: FloatArray
    heading: float
    L: float
    stage: int = 0
    exited: bool = field(default=False)


class ReferenceSimulator:
    """The step of model §4 in numpy/scipy, on the mesh of a Rust :class:`needle_py.Simulator`.

    Parameters
    ----------
    sim : needle_py.Simulator
        Source of the mesh (nodes, triangles, fixed nodes), the scene and the rigid flag.
    exact_cut : bool
        Step 2 as sim.rs does it since 78cfa4d: the material cut length estimated with the stretch
        |F̄τ| at the tip is refined by fixed-point iteration until the new segment's own world length
        under U_t (arc length × chord stretch, as in :meth:`world_length`) equals the world cut.
        False gives the model §4 text literally (cut = world cut / |F̄τ|).
    implicit_cut : bool
        The cut then scaled by :meth:`implicit_cut_factor`, as sim.rs does (the shaft's world length
        after the stage's own increment is L); False gives the explicit cut.
    """

    def __init__(self, sim, exact_cut: bool = True, implicit_cut: bool = True) -> None:
        self.exact_cut = bool(exact_cut)
        self.implicit_cut = bool(implicit_cut)
        scene = sim.scene
        nd = scene.needle
        self.rigid = bool(sim.rigid)
        self.nodes = np.ascontiguousarray(sim.nodes, dtype=float)
        self.triangles = np.ascontiguousarray(sim.triangles, dtype=np.int64)
        self.fixed_nodes = np.asarray(sim.fixed_nodes, dtype=np.int64)
        self.nominal = np.asarray(sim.nominal_parameters, dtype=float)
        self.entry = np.asarray(nd.entry, dtype=float)
        self.entry_heading = float(nd.heading)
        self.kappa_max = float(nd.max_curvature)
        self.delta_bounds = (float(nd.insertion_min), float(nd.insertion_max))
        self.rc = float(nd.kernel_radius)

        n, tri = len(self.nodes), self.triangles
        self.n = n
        v = self.nodes[tri]  # (m, 3, 2)
        self.vertices = v
        e1, e2 = v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]
        self.areas = 0.5 * (e1[:, 0] * e2[:, 1] - e2[:, 0] * e1[:, 1])
        if np.any(self.areas <= 0):
            raise ValueError("triangles: expected counter-clockwise triangles")
        self.centroids = v.mean(axis=1)
        # Shape-function gradients, constant per P1 triangle: dN[e, i] = (∂N_i/∂x, ∂N_i/∂y).
        j, k = [1, 2, 0], [2, 0, 1]
        self.dN = np.stack([(v[:, j, 1] - v[:, k, 1]), (v[:, k, 0] - v[:, j, 0])], axis=-1) / (
            2.0 * self.areas[:, None, None]
        )
        self.mean_edge = float(np.sqrt(2.0 * self.areas.mean()))
        self.quad_spacing = 0.5 * self.mean_edge
        self.max_reach = float(np.linalg.norm(v - self.centroids[:, None, :], axis=-1).max())
        self.tree = cKDTree(self.centroids)
        self.trifinder = TrapezoidMapTriFinder(
            Triangulation(self.nodes[:, 0], self.nodes[:, 1], self.triangles)
        )

        bary, w = kernel_rule()
        self.rule_bary, self.rule_w = bary, w
        self.rule_points = np.einsum("qi,eic->eqc", bary, v)  # (m, 28, 2)

        # Dofs and Dirichlet elimination.
        self.elem_dofs = np.stack([2 * tri, 2 * tri + 1], axis=-1).reshape(-1, 6)
        fixed = np.zeros(n, dtype=bool)
        fixed[self.fixed_nodes] = True
        self.free_dofs = np.flatnonzero(~np.repeat(fixed, 2))
        self._factors: dict[float, object] = {}
        if not self.rigid:
            self.factor(float(self.nominal[1]))

    # -- elasticity

    def stiffness(self, nu: float) -> sp.csc_matrix:
        """K̂(ν), (2n, 2n): plane-strain P1 stiffness for unit E, K_e = A Bᵀ D B, all triangles at once."""
        s = 1.0 / ((1.0 + nu) * (1.0 - 2.0 * nu))
        d = s * np.array([[1.0 - nu, nu, 0.0], [nu, 1.0 - nu, 0.0], [0.0, 0.0, 0.5 * (1.0 - 2.0 * nu)]])
        m = len(self.triangles)
        b = np.zeros((m, 3, 6))
        bx, by = self.dN[..., 0], self.dN[..., 1]
        b[:, 0, 0::2] = bx
        b[:, 1, 1::2] = by
        b[:, 2, 0::2] = by
        b[:, 2, 1::2] = bx
        ke = self.areas[:, None, None] * np.einsum("eki,kl,elj->eij", b, d, b, optimize=True)
        rows = np.repeat(self.elem_dofs, 6, axis=1).ravel()
        cols = np.tile(self.elem_dofs, (1, 6)).ravel()
        ndof = 2 * self.n
        return sp.coo_matrix((ke.ravel(), (rows, cols)), shape=(ndof, ndof)).tocsc()

    def reduced_stiffness(self, nu: float) -> sp.csc_matrix:
        """K̂(ν) with the fixed dofs eliminated, (n_free, n_free)."""
        k = self.stiffness(nu)
        f = self.free_dofs
        return k[f][:, f].tocsc()

    def factor(self, nu: float):
        """Cached sparse LU (SuperLU, symmetric mode) of the reduced K̂(ν)."""
        lu = self._factors.get(nu)
        if lu is None:
            lu = spla.splu(
                self.reduced_stiffness(nu),
                permc_spec="MMD_AT_PLUS_A",
                diag_pivot_thresh=0.0,
                options={"SymmetricMode": True},
            )
            self._factors[nu] = lu
        return lu

    # -- geometry

    def _barycentric(self, tri: NDArray[np.int64], p: FloatArray) -> FloatArray:
        a, b, c = (self.vertices[tri, i] for i in range(3))
        det = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
        l1 = ((p[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (p[:, 1] - a[:, 1])) / det
        l2 = ((b[:, 0] - a[:, 0]) * (p[:, 1] - a[:, 1]) - (p[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])) / det
        return np.stack([1.0 - l1 - l2, l1, l2], axis=1)

    def locate(self, points: FloatArray) -> tuple[NDArray[np.int64], FloatArray]:
        """Containing triangle (-1 outside) and barycentric weights (clamped, renormalised) of points (p, 2).

        The trapezoid map finds interior points; what it misses (outside, or on the boundary within
        round-off) goes to the tolerant search, which keeps points up to LOCATE_TOL outside a triangle.
        """
        points = np.atleast_2d(np.asarray(points, dtype=float))
        elements = self.trifinder(points[:, 0], points[:, 1]).astype(np.int64)
        found = elements >= 0
        weights = np.zeros((len(points), 3))
        if found.any():
            w = np.maximum(self._barycentric(elements[found], points[found]), 0.0)
            weights[found] = w / w.sum(axis=1, keepdims=True)
        if not found.all():
            miss = np.flatnonzero(~found)
            elements[miss], weights[miss] = self._locate_tolerant(points[miss])
        return elements, weights

    def _locate_tolerant(self, points: FloatArray) -> tuple[NDArray[np.int64], FloatArray]:
        cands = self.tree.query_ball_point(points, self.max_reach * (1.0 + 1e-9) + 1e-12)
        counts = np.fromiter((len(c) for c in cands), dtype=np.int64, count=len(points))
        owner = np.repeat(np.arange(len(points)), counts)
        tri = np.fromiter((t for c in cands for t in c), dtype=np.int64, count=int(counts.sum()))
        lam = self._barycentric(tri, points[owner])
        worst = lam.min(axis=1)
        ok = worst >= -LOCATE_TOL
        elements = np.full(len(points), -1, dtype=np.int64)
        weights = np.zeros((len(points), 3))
        if ok.any():
            # Per point, the candidate it is deepest inside.
            idx = np.flatnonzero(ok)
            order = idx[np.lexsort((-worst[idx], owner[idx]))]
            first = order[np.r_[True, owner[order][1:] != owner[order][:-1]]]
            w = np.maximum(lam[first], 0.0)
            elements[owner[first]] = tri[first]
            weights[owner[first]] = w / w.sum(axis=1, keepdims=True)
        return elements, weights

    def world(
        self, U: FloatArray, elements: NDArray[np.int64], weights: FloatArray, points: FloatArray
    ) -> FloatArray:
        """φ(P) = P + U(P) for located material points, (p, 2); U = 0 outside the tissue."""
        inside = elements >= 0
        u = U.reshape(-1, 2)[self.triangles[np.where(inside, elements, 0)]]  # (p, 3, 2)
        return points + np.where(inside[:, None], np.einsum("pk,pkc->pc", weights, u), 0.0)

    def world_length(self, y: ReferenceState) -> float:
        """World length of the shaft (model §4 step 2): Σ cut_i · |φ(P_i) − φ(P_{i-1})| / |P_i − P_{i-1}|."""
        if len(y.cuts) == 0:
            return 0.0
        w = self.world(y.U, y.elements, y.weights, y.shaft)
        chord = np.linalg.norm(np.diff(y.shaft, axis=0), axis=1)
        wchord = np.linalg.norm(np.diff(w, axis=0), axis=1)
        pos = chord > 0
        return float(np.sum(y.cuts[pos] * wchord[pos] / chord[pos]))

    # -- the kernel and what it averages or spreads

    def kernel(
        self, p: FloatArray, element: int, weights: FloatArray
    ) -> tuple[NDArray[np.int64], FloatArray, FloatArray]:
        """C² bump (1 − r²/r_c²)³ around material point p, integrated with the 28-point rule.

        Returns the triangles it meets, ∫_e k / ∫ k (t,) and ∫_e N_i k / ∫ k (t, 3).
        """
        near = np.asarray(self.tree.query_ball_point(p, self.rc + self.max_reach), dtype=np.int64)
        if len(near):
            d2 = np.sum((self.rule_points[near] - p) ** 2, axis=-1) / (self.rc * self.rc)
            q = np.clip(1.0 - d2, 0.0, None)
            k = self.rule_w * q**3 * self.areas[near, None]  # (t, 28)
            wt = k.sum(axis=1)
            keep = wt > 0
            near, k, wt = near[keep], k[keep], wt[keep]
            total = wt.sum()
        else:
            total = 0.0
        if total == 0.0:
            if element >= 0:
                return np.array([element]), np.ones(1), weights[None, :]
            return np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros((0, 3))
        return near, wt / total, (k @ self.rule_bary) / total

    def mean_gradient(self, U: FloatArray, kern) -> FloatArray:
        """F̄ = I + Σ_e w_e ∇U_e over a kernel, (2, 2)."""
        near, wt, _ = kern
        if self.rigid or len(near) == 0:
            return np.eye(2)
        ue = U.reshape(-1, 2)[self.triangles[near]]  # (t, 3, 2)
        g = np.einsum("eic,eid->ecd", ue, self.dN[near])
        return np.eye(2) + np.einsum("e,ecd->cd", wt, g)

    @staticmethod
    def world_heading(f: FloatArray, theta: float) -> float:
        """Direction of F̄τ, unwrapped next to θ."""
        tau = np.array([np.cos(theta), np.sin(theta)])
        ft = f @ tau
        return theta + float(np.arctan2(tau[0] * ft[1] - tau[1] * ft[0], tau @ ft))

    def tip_pose(self, y: ReferenceState) -> FloatArray:
        """World tip (φ(P_k), heading of F̄τ), (3,)."""
        k = len(y.shaft) - 1
        w = self.world(y.U, y.elements[k:], y.weights[k:], y.shaft[k:])[0]
        f = self.mean_gradient(y.U, self.kernel(y.shaft[k], int(y.elements[k]), y.weights[k]))
        return np.array([w[0], w[1], self.world_heading(f, y.heading)])

    # -- the step

    def material_cut(self, y: ReferenceState, kappa: float, cut_world: float, guess: float) -> float:
        """Material length c of the arc from the tip with c · |φ(q(c)) − φ(P_k)| / |q(c) − P_k| = cut_world.

        Fixed point c ← cut_world / stretch(c) from `guess`, at most 12 iterations, stopping at a
        relative change of 1e-14, at a zero chord or when the arc end leaves the tissue (then the last
        iterate is kept).
        """
        if self.rigid or cut_world == 0.0:
            return guess
        k = len(y.shaft) - 1
        tip = y.shaft[k]
        w_tip = self.world(y.U, y.elements[k:], y.weights[k:], y.shaft[k:])[0]
        cut = guess
        for _ in range(12):
            q, _ = arc(tip, y.heading, kappa, cut)
            chord = float(np.hypot(*(q - tip)))
            el, w = self.locate(q[None, :])
            if chord == 0.0 or el[0] < 0:
                break
            stretch = float(np.hypot(*(self.world(y.U, el, w, q[None, :])[0] - w_tip))) / chord
            nxt = cut_world / stretch
            done = abs(nxt - cut) <= 1e-14 * cut
            cut = nxt
            if done:
                break
        return cut

    def initial(self) -> ReferenceState:
        el, w = self.locate(self.entry[None, :])
        if el[0] < 0:
            raise ValueError("needle.entry: not on the tissue mesh")
        return ReferenceState(
            U=np.zeros(2 * self.n),
            shaft=self.entry[None, :].copy(),
            elements=el,
            weights=w,
            cuts=np.zeros(0),
            heading=self.entry_heading,
            L=0.0,
        )

    def step(self, y: ReferenceState, u, s=None) -> ReferenceState:
        """y_{t+1} = g[y_t, u, s] (model §4 steps 1–6).

        Parameters
        ----------
        y : ReferenceState
        u : (2,)
            (δ, c), clamped to [δ_min, δ_max] × [−1, 1].
        s : (6,) or None
            (E, ν, μ_f, F_c, e_δ, e_κ), actual values; None for nominal.
        """
        s = self.nominal if s is None else np.asarray(s, dtype=float)
        e_mod, nu, mu, fc, e_delta, e_kappa = (float(x) for x in s)
        delta = float(np.clip(u[0], *self.delta_bounds))
        c = float(np.clip(u[1], -1.0, 1.0))
        # 1. Actual actuation.
        delta *= 1.0 + e_delta
        kappa = c * self.kappa_max + e_kappa
        length = y.L + delta
        # 2. What the shaft does not take up is cut; material length ≈ world length / |F̄τ|, then (as sim.rs)
        #    refined until the new segment's own world length under U_t is the world cut.
        k = len(y.shaft) - 1
        tip, tip_el, tip_w = y.shaft[k], int(y.elements[k]), y.weights[k]
        # Rigid tissue: F̄ = I and no loads, so the kernel is not needed.
        kern_tip = None if self.rigid else self.kernel(tip, tip_el, tip_w)
        f_tip = np.eye(2) if self.rigid else self.mean_gradient(y.U, kern_tip)
        cut_world = max(length - self.world_length(y), 0.0)
        stretch = float(np.linalg.norm(f_tip @ np.array([np.cos(y.heading), np.sin(y.heading)])))
        cut = cut_world / stretch
        if self.exact_cut:
            cut = self.material_cut(y, kappa, cut_world, cut)
        if self.implicit_cut and not self.rigid and cut > 0.0:
            cut *= self.implicit_cut_factor(y, kappa, cut, cut_world, s)
        # 3. Material arc.
        p_new, heading = arc(tip, y.heading, kappa, cut)
        el_new, w_new = self.locate(p_new[None, :])
        nxt = ReferenceState(
            U=y.U,
            shaft=np.vstack([y.shaft, p_new]),
            elements=np.concatenate([y.elements, el_new]),
            weights=np.vstack([y.weights, w_new]),
            cuts=np.append(y.cuts, cut),
            heading=heading,
            L=length,
            stage=y.stage + 1,
            exited=y.exited or bool(el_new[0] < 0),
        )
        if self.rigid:
            return nxt
        # 5–6. ΔU = K⁻¹ Δf with K = E K̂(ν); the factor of K̂(ν) is cached.
        du = self.increment(y, p_new, el_new, w_new, heading, s)
        if du is None:
            return nxt
        U = y.U.copy()
        U[self.free_dofs] += du
        return ReferenceState(**{**nxt.__dict__, "U": U})

    def implicit_cut_factor(self, y: ReferenceState, kappa: float, cut: float, cut_world: float, s) -> float:
        """The factor on the explicit cut that makes the shaft's world length after the stage's own
        increment the inserted length, by one secant (as sim.rs ``implicit_cut_factor``): the world
        length gained is taken as linear in the cut between no cut (gain 0) and a probe of the explicit
        cut, whose increment is solved in full here; clamped to [0.1, 2]."""
        k = len(y.shaft) - 1
        p, heading = arc(y.shaft[k], y.heading, kappa, cut)
        el, w = self.locate(p[None, :])
        if el[0] < 0:
            return 1.0
        du = self.increment(y, p, el, w, heading, s)
        U = y.U.copy()
        if du is not None:
            U[self.free_dofs] += du
        probe = ReferenceState(
            U=U,
            shaft=np.vstack([y.shaft, p]),
            elements=np.concatenate([y.elements, el]),
            weights=np.vstack([y.weights, w]),
            cuts=np.append(y.cuts, cut),
            heading=heading,
            L=y.L,
        )
        gained = self.world_length(probe) - self.world_length(y)
        return float(np.clip(cut_world / gained, 0.1, 2.0)) if gained > 0.0 else 1.0

    def increment(
        self, y: ReferenceState, p_new: FloatArray, el_new, w_new, heading: float, s
    ) -> FloatArray | None:
        """ΔU on the free dofs of the stage from y's tip to ``p_new`` (model §4 steps 5–6), None if
        nothing loads: Δf = f(shaft_{t+1}, U_t) − f(shaft_t, U_t), the new segment's friction and the
        cutting force at the new tip minus the one at the old tip (none at the entry, before anything is
        inserted)."""
        e_mod, nu, mu, fc = (float(x) for x in s[:4])
        k = len(y.shaft) - 1
        tip, tip_el, tip_w = y.shaft[k], int(y.elements[k]), y.weights[k]
        kern_tip = self.kernel(tip, tip_el, tip_w)
        f_tip = self.mean_gradient(y.U, kern_tip)
        p_new = np.asarray(p_new, dtype=float)
        ndof = 2 * self.n
        dofs, vals = [], []
        # Friction: μ_f per unit world length along the world chord, 2-point Gauss on m equal sub-intervals.
        a_w = self.world(y.U, y.elements[k:], y.weights[k:], y.shaft[k:])[0]
        b_w = self.world(y.U, el_new, w_new, p_new[None, :])[0]
        chord = b_w - a_w
        if mu != 0.0 and np.hypot(*chord) != 0.0:
            m = max(int(np.ceil(np.hypot(*(p_new - tip)) / self.quad_spacing)), 1)
            x, gw = GAUSS_2
            sq = ((np.arange(m)[:, None] + x[None, :]) / m).ravel()
            fq = np.tile(gw, m) / m
            q = tip[None, :] + sq[:, None] * (p_new - tip)[None, :]
            qe, qw = self.locate(q)
            ins = qe >= 0
            # nodal share (q, 3) × force (q, 2)
            share = qw[ins][:, :, None] * (fq[ins, None] * mu * chord)[:, None, :]
            dofs.append(self.elem_dofs[qe[ins]].reshape(-1, 3, 2).ravel())
            vals.append(share.ravel())

        def cutting(p, el, w, theta, kern, f_bar, sign):
            if el < 0 or fc == 0.0:
                return
            hw = self.world_heading(f_bar, theta)
            force = fc * np.array([np.cos(hw), np.sin(hw)])
            near, _, nodal = kern
            dofs.append(self.elem_dofs[near].ravel())
            vals.append((sign * nodal[:, :, None] * force[None, None, :]).ravel())

        if int(el_new[0]) >= 0 and fc != 0.0:
            kern_new = self.kernel(p_new, int(el_new[0]), w_new[0])
            cutting(
                p_new, int(el_new[0]), w_new[0], heading, kern_new, self.mean_gradient(y.U, kern_new), 1.0
            )
        if k > 0:
            cutting(tip, tip_el, tip_w, y.heading, kern_tip, f_tip, -1.0)
        if not dofs:
            return None
        rhs = np.bincount(np.concatenate(dofs), weights=np.concatenate(vals), minlength=ndof) / e_mod
        return self.factor(nu).solve(rhs[self.free_dofs])

    def rollout(self, y: ReferenceState, controls, s=None) -> list[ReferenceState]:
        """States after each control, ``y`` first (T + 1)."""
        out = [y]
        for u in np.asarray(controls, dtype=float):
            out.append(self.step(out[-1], u, s))
        return out
