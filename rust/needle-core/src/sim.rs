//! The coupled tissue–needle simulator and its step y_{t+1} = g[y_t, u_t, s] (model §4). The step
//! reads the tissue (`tissue`, `kernel`), applies the loads (`loads`) and solves for the increment
//! with whichever [`TissueSolver`] its trajectory carries; perturbations of the reduced state are in
//! `perturbation`, what is read of a state in `observation`.

use crate::error::{check_finite, invalid, CoreError, Result};
use crate::fem::Elasticity;
use crate::kernel::Kernel;
use crate::loads::{LoadIncrement, Rhs};
use crate::mesh::{norm, sub, Mesh, Vec2};
use crate::needle::arc;
use crate::params::Parameters;
use crate::scene::{fnv, SceneConfig};
use crate::solver::{FullSolver, TissueSolver};
use crate::state::{MaterialPoint, Snapshot, State, StepInfo};
use crate::tissue::Tissue;
use std::sync::Arc;

/// Bounds of the implicit cut's correction factor: a gain g per unit cut scales the cut by 1/(1+g);
/// the bounds only keep a degenerate probe (g ≤ −1/2 or g ≥ 9) from stopping or doubling a cut.
const MIN_CUT_FACTOR: f64 = 0.1;
const MAX_CUT_FACTOR: f64 = 2.0;

/// The coupled simulator. Immutable after construction and `Sync`: callers may step many states
/// in parallel.
#[derive(Debug)]
pub struct Simulator {
    pub(crate) config: SceneConfig,
    pub(crate) tissue: Tissue,
    id: u64,
    pub(crate) target_center: MaterialPoint,
}

/// The tissue solver of one trajectory and the kernel its last step computed around its new tip,
/// which is the next step's old tip (one kernel per step, not two).
#[derive(Debug)]
pub struct Trajectory<S> {
    solver: S,
    last_kernel: Option<(MaterialPoint, Kernel)>,
}

impl<S> Trajectory<S> {
    pub fn new(solver: S) -> Self {
        Self {
            solver,
            last_kernel: None,
        }
    }

    /// A trajectory whose first step starts from tip `tip` with its kernel already computed.
    pub(crate) fn starting_at(solver: S, tip: MaterialPoint, kernel: Kernel) -> Self {
        Self {
            solver,
            last_kernel: Some((tip, kernel)),
        }
    }

    pub fn solver(&self) -> &S {
        &self.solver
    }

    pub(crate) fn solver_mut(&mut self) -> &mut S {
        &mut self.solver
    }

    /// The kernel around `p`, reused when `p` was the previous step's new tip.
    fn kernel_at(&mut self, tissue: &Tissue, p: &MaterialPoint) -> Kernel {
        match self.last_kernel.take() {
            Some((q, k)) if q == *p => k,
            _ => Kernel::around(tissue, p),
        }
    }
}

impl<S: TissueSolver> Trajectory<S> {
    /// Whether the trajectory left its band and continued with full solves.
    pub fn fell_back(&self) -> bool {
        self.solver.fell_back()
    }
}

/// What the load increments of one stage share: its start `y`, its parameters `s`, the actual
/// curvature κ (1/mm), the old tip's kernel and the world lengths of model §4 step 2 (mm).
struct StageStart<'a> {
    el: &'a Elasticity,
    s: &'a Parameters,
    y: &'a State,
    tip_kernel: &'a Kernel,
    kappa: f64,
    /// The world length the new cut must take up.
    cut_world: f64,
    /// The shaft's world length under U_t.
    shaft_length: f64,
}

impl Simulator {
    /// Meshes the tissue, finds the fixed nodes and, unless `rigid`, sets up and factorises the
    /// stiffness for the nominal ν.
    pub fn new(config: SceneConfig, rigid: bool) -> Result<Self> {
        Self::with_mesh(config, None, rigid)
    }

    /// Like [`new`](Self::new) with a given mesh of the tissue instead of meshing its polygon
    /// (an imported mesh, or a mirror-symmetric one for symmetry checks). Fixed nodes are still
    /// those on the fixed edges of the tissue polygon.
    pub fn with_mesh(config: SceneConfig, mesh: Option<Mesh>, rigid: bool) -> Result<Self> {
        config.validate()?;
        let nd = &config.needle;
        let mesh = Arc::new(match mesh {
            Some(m) => m,
            None => Mesh::from_polygon(&config.tissue, config.element_size).map_err(|e| e.under("tissue"))?,
        });
        let n = config.tissue.len();
        let size = mesh
            .nodes
            .iter()
            .fold(0.0f64, |m, p| m.max(p[0].abs()).max(p[1].abs()))
            .max(1.0);
        let mut fixed_nodes = Vec::new();
        for &e in &config.fixed_edges {
            fixed_nodes.extend(mesh.nodes_on_segment(
                config.tissue[e],
                config.tissue[(e + 1) % n],
                1e-9 * size,
            ));
        }
        fixed_nodes.sort_unstable();
        fixed_nodes.dedup();
        let tissue = Tissue::new(mesh.clone(), fixed_nodes, rigid, nd.kernel_radius)?;
        if let Some(el) = tissue.elasticity() {
            // Factorise the nominal ν now so the first step is not the slow one.
            el.solve_free_in_place(config.nominal.poisson_ratio, &mut vec![0.0; el.n_free()])?;
        }
        if !MaterialPoint::locate(&mesh, nd.entry).inside() {
            return Err(invalid("needle.entry", "is not on the tissue mesh"));
        }
        let target_center = MaterialPoint::locate(&mesh, config.target.center());
        // The fingerprint covers the whole scene, the mesh and the mode: a state is accepted only
        // by the simulator that made it.
        let mut words: Vec<u64> = vec![rigid as u64, mesh.nodes.len() as u64, mesh.triangles.len() as u64];
        words.extend(mesh.nodes.iter().flat_map(|p| [p[0].to_bits(), p[1].to_bits()]));
        words.extend(mesh.triangles.iter().flat_map(|t| t.map(|v| v as u64)));
        words.extend(tissue.fixed_nodes().iter().map(|&i| i as u64));
        words.extend(config.fingerprint_words());
        let id = fnv(words);
        Ok(Self {
            config,
            tissue,
            id,
            target_center,
        })
    }

    pub fn config(&self) -> &SceneConfig {
        &self.config
    }

    pub fn tissue(&self) -> &Tissue {
        &self.tissue
    }

    pub fn mesh(&self) -> &Arc<Mesh> {
        self.tissue.mesh()
    }

    pub fn fixed_nodes(&self) -> &[usize] {
        self.tissue.fixed_nodes()
    }

    pub fn is_rigid(&self) -> bool {
        self.tissue.is_rigid()
    }

    pub fn id(&self) -> u64 {
        self.id
    }

    pub fn elasticity(&self) -> Option<&Elasticity> {
        self.tissue.elasticity()
    }

    /// Locates a material point.
    pub fn material_point(&self, p: Vec2) -> MaterialPoint {
        self.tissue.material_point(p)
    }

    /// The state before insertion: needle tip at the entry, no deformation.
    pub fn initial_state(&self) -> State {
        let entry = self.material_point(self.config.needle.entry);
        State {
            sim_id: self.id,
            displacements: Arc::new(vec![0.0; self.tissue.n_dofs()]),
            shaft: vec![entry],
            cuts: Vec::new(),
            heading: self.config.needle.heading,
            inserted_length: 0.0,
            stage: 0,
            collided: false,
            collision: None,
            exited: false,
            reached: self.config.target.contains(entry.pos),
            partial: None,
        }
    }

    /// Rejects a state made by another simulator (another mesh, scene or mode), and a planner's
    /// partial state (whose field must be rebuilt first, [`exact_state`](Self::exact_state)).
    pub fn check_state(&self, y: &State) -> Result<()> {
        self.check_fits(y)?;
        if y.partial.is_some() {
            return Err(invalid(
                "state",
                "is a planner's partial state: rebuild its field first (Simulator::exact_state)",
            ));
        }
        Ok(())
    }

    /// Rejects a state made by another simulator; a partial state passes (what only reads the
    /// shaft, the flags or the reduced state may take it as it is).
    pub fn check_fits(&self, y: &State) -> Result<()> {
        if y.sim_id != self.id {
            return Err(invalid(
                "state",
                "was made by a different simulator (scene, mesh or rigid mode differ)",
            ));
        }
        // A decoded state passed its checksum; its indices are still checked before they are used.
        let n_tri = self.mesh().triangles.len();
        if y.displacements.len() != self.tissue.n_dofs()
            || y.shaft.iter().any(|p| p.inside() && p.element as usize >= n_tri)
        {
            return Err(invalid("state", "does not fit this simulator's mesh"));
        }
        if y.collision.is_some_and(|(o, _)| o >= self.config.obstacles.len()) {
            return Err(invalid("state", "names an obstacle this scene does not have"));
        }
        Ok(())
    }

    /// `y` with its field exact everywhere: a planner's partial state rebuilt with one solve,
    /// U = base + K̂(ν)⁻¹ load (model §11); any other state as it is.
    pub fn exact_state<'a>(&self, y: &'a State) -> Result<std::borrow::Cow<'a, State>> {
        self.check_fits(y)?;
        let Some(p) = &y.partial else {
            return Ok(std::borrow::Cow::Borrowed(y));
        };
        let el = self
            .elasticity()
            .ok_or_else(|| invalid("state", "a partial state of rigid tissue"))?;
        let mut full = y.clone();
        full.displacements =
            Arc::new(el.add_solution(p.poisson_ratio, p.dense_load(el.n_free()), &p.base)?);
        full.partial = None;
        Ok(std::borrow::Cow::Owned(full))
    }

    /// U(P) at a material point, mm ([`Tissue::displacement_at`]).
    pub fn displacement_at(&self, u: &[f64], p: &MaterialPoint) -> Vec2 {
        self.tissue.displacement_at(u, p)
    }

    /// φ(P) = P + U(P), the world position of a material point, mm.
    pub fn world(&self, u: &[f64], p: &MaterialPoint) -> Vec2 {
        self.tissue.world(u, p)
    }

    /// F̄, the deformation gradient I + ∇U averaged over the kernel around `p`.
    pub fn mean_deformation_gradient(&self, u: &[f64], p: &MaterialPoint) -> [[f64; 2]; 2] {
        if u.is_empty() {
            return [[1.0, 0.0], [0.0, 1.0]];
        }
        Kernel::around(&self.tissue, p).mean_deformation_gradient(&self.tissue, u)
    }

    /// World heading of the channel at material point `p` with material heading `theta` (rad):
    /// the direction of F̄τ, unwrapped next to `theta`.
    pub fn world_heading(&self, u: &[f64], p: &MaterialPoint, theta: f64) -> f64 {
        Kernel::around(&self.tissue, p).world_heading(&self.tissue, u, theta)
    }

    /// World length of the shaft φ(P_0) … φ(P_k) under the state's U (model §4 step 2): each
    /// cut's material arc length times the stretch of its chord. The needle outside the tissue is
    /// not counted: a tissue translated along the shaft leaves the next cut unchanged, a
    /// stretched one shortens it.
    pub fn needle_world_length(&self, y: &State) -> f64 {
        let u = &y.displacements[..];
        let world: Vec<Vec2> = y.shaft.iter().map(|p| self.world(u, p)).collect();
        stretched_length(&y.shaft, &y.cuts, &world)
    }

    /// The load increment of a stage from `tip` to `new_tip` (model §4 steps 5–6): only the new
    /// segment's friction and the moved cutting force differ between f(shaft_{t+1}, U_t) and
    /// f(shaft_t, U_t).
    fn stage_load(
        &self,
        st: &StageStart<'_>,
        u: &[f64],
        new_tip: &MaterialPoint,
        new_kernel: &Kernel,
        heading: f64,
    ) -> Rhs {
        let (s, y) = (st.s, st.y);
        let tip = y.tip();
        let mut load = LoadIncrement::new(&self.tissue, st.el, u, s.youngs_modulus);
        load.friction(tip, new_tip, s.friction, 1.0);
        load.cutting(new_tip, new_kernel, heading, s.cutting_force, 1.0);
        if y.shaft.len() > 1 {
            // The tip at the entry surface (nothing inserted yet) carries no cutting load.
            load.cutting(tip, st.tip_kernel, y.heading, s.cutting_force, -1.0);
        }
        load.into_rhs()
    }

    /// The implicit cut's correction (model §4 step 2 as built): the factor that scales the
    /// explicit material cut `cut` so that the shaft's world length *after* the stage's own
    /// increment is the inserted length. The increment of a cut of length `cut` is probed (its Δu
    /// read only where the shaft is), and the world length gained is taken as linear in the cut
    /// between 0 (no cut, no increment: the shaft keeps `shaft_length`) and the probe: one secant
    /// step, exact where the tissue responds linearly; what remains the next stage takes up.
    /// Computed from the field before the increment alone (the explicit cut), a shaft-stretch gain
    /// g per unit cut makes the next cut δ − g·(this cut): the cuts alternate and, for g ≥ 1
    /// (soft tissue near a free edge), the needle stalls every other stage.
    fn implicit_cut_factor(
        &self,
        st: &StageStart<'_>,
        u: &[f64],
        cut: f64,
        tissue: &impl TissueSolver,
    ) -> Result<f64> {
        let y = st.y;
        let (p, heading) = arc(y.tip().pos, y.heading, st.kappa, cut);
        let probe_tip = self.material_point(p);
        if !probe_tip.inside() {
            // The needle leaves the tissue: exited, and nothing beyond the boundary to load.
            return Ok(1.0);
        }
        let probe_kernel = Kernel::around(&self.tissue, &probe_tip);
        let rhs = self.stage_load(st, u, &probe_tip, &probe_kernel, heading);
        let mut shaft = Vec::with_capacity(y.shaft.len() + 1);
        shaft.extend_from_slice(&y.shaft);
        shaft.push(probe_tip);
        let reads: Vec<_> = shaft.iter().map(|p| self.tissue.reads_at(p)).collect();
        let dofs: Vec<usize> = reads
            .iter()
            .flat_map(|(nodes, _)| nodes.iter().flat_map(|&n| [2 * n, 2 * n + 1]))
            .collect();
        let du = tissue.probe(&rhs, st.s.poisson_ratio, &dofs)?;
        let world: Vec<Vec2> = shaft
            .iter()
            .zip(&reads)
            .enumerate()
            .map(|(i, (p, (nodes, w)))| {
                let mut q = p.pos;
                for k in 0..3 {
                    q[0] += w[k] * (u[2 * nodes[k]] + du[6 * i + 2 * k]);
                    q[1] += w[k] * (u[2 * nodes[k] + 1] + du[6 * i + 2 * k + 1]);
                }
                q
            })
            .collect();
        let mut cuts = y.cuts.clone();
        cuts.push(cut);
        let gained = stretched_length(&shaft, &cuts, &world) - st.shaft_length;
        Ok(if gained > 0.0 {
            (st.cut_world / gained).clamp(MIN_CUT_FACTOR, MAX_CUT_FACTOR)
        } else {
            1.0
        })
    }

    /// Material length of the arc from `tip` (heading `theta`, curvature `kappa`) whose world
    /// length under `u` (chord stretch times arc length, as in `needle_world_length`) is
    /// `cut_world`, by fixed-point iteration from `guess`.
    pub(crate) fn material_cut(
        &self,
        u: &[f64],
        tip: &MaterialPoint,
        theta: f64,
        kappa: f64,
        cut_world: f64,
        guess: f64,
    ) -> f64 {
        if u.is_empty() || cut_world == 0.0 {
            return guess;
        }
        let w_tip = self.world(u, tip);
        let mut cut = guess;
        for _ in 0..12 {
            let (q, _) = arc(tip.pos, theta, kappa, cut);
            let chord = norm(sub(q, tip.pos));
            let q = self.material_point(q);
            if chord == 0.0 || !q.inside() {
                break;
            }
            let world_len = cut * norm(sub(self.world(u, &q), w_tip)) / chord;
            let next = cut * cut_world / world_len;
            let done = (next - cut).abs() <= 1e-14 * cut;
            cut = next;
            if done {
                break;
            }
        }
        cut
    }

    /// Clamps a control to its bounds: δ ∈ [δ_min, δ_max], c ∈ [−1, 1].
    pub fn clamp_control(&self, u: [f64; 2]) -> ([f64; 2], bool) {
        let nd = &self.config.needle;
        let c = [
            u[0].clamp(nd.insertion_min, nd.insertion_max),
            u[1].clamp(-1.0, 1.0),
        ];
        (c, c != u)
    }

    /// One stage y_{t+1} = g[y_t, u_t, s] (model §4, steps 1–6); controls are clamped to their
    /// bounds.
    pub fn step(&self, y: &State, u: [f64; 2], s: &Parameters) -> Result<(State, StepInfo)> {
        self.step_in(y, u, s, &mut self.full_trajectory())
    }

    /// A trajectory of full solves.
    pub fn full_trajectory(&self) -> Trajectory<FullSolver<'_>> {
        Trajectory::new(FullSolver::new(&self.tissue))
    }

    /// [`step`](Self::step) with the displacement increment solved by the trajectory's solver
    /// (full, or condensed on a band: model §11).
    pub fn step_in<S: TissueSolver>(
        &self,
        y: &State,
        u: [f64; 2],
        s: &Parameters,
        tissue: &mut Trajectory<S>,
    ) -> Result<(State, StepInfo)> {
        self.step_with(y, u, s, true, tissue)
    }

    /// The step without clamping: finite differences need the model on both sides of a bound.
    pub fn step_unclamped(&self, y: &State, u: [f64; 2], s: &Parameters) -> Result<(State, StepInfo)> {
        self.step_unclamped_in(y, u, s, &mut self.full_trajectory())
    }

    /// [`step_unclamped`](Self::step_unclamped) solved by the trajectory's solver.
    pub fn step_unclamped_in<S: TissueSolver>(
        &self,
        y: &State,
        u: [f64; 2],
        s: &Parameters,
        tissue: &mut Trajectory<S>,
    ) -> Result<(State, StepInfo)> {
        self.step_with(y, u, s, false, tissue)
    }

    fn step_with<S: TissueSolver>(
        &self,
        y: &State,
        u: [f64; 2],
        s: &Parameters,
        clamp: bool,
        tissue: &mut Trajectory<S>,
    ) -> Result<(State, StepInfo)> {
        self.check_state(y)?;
        check_finite("u", &u)?;
        s.validate()?;
        let (u, clamped) = if clamp { self.clamp_control(u) } else { (u, false) };
        // `u` is finite (checked above).
        if u[0] <= 0.0 {
            return Err(invalid(
                "u",
                format!("insertion length must be > 0, got {}", u[0]),
            ));
        }
        let nd = &self.config.needle;
        // 1. Actual actuation.
        let delta = u[0] * (1.0 + s.insertion_error);
        let kappa = u[1] * nd.max_curvature + s.curvature_error;
        let length = y.inserted_length + delta;
        // 2. Inextensible needle: what the shaft does not already take up is cut. Its material
        //    length is first estimated with the stretch |F̄τ| at the tip (model §4), then refined
        //    until the new segment's own world length under U_t is exactly that: the kernel average
        //    mixes the stretched tissue behind the tip with the compressed tissue ahead, and the
        //    estimate alone left an error of ~5% of δ per stage that made the response less smooth
        //    and less linear in the parameters.
        let disp = &y.displacements[..];
        let tip = *y.tip();
        let shaft_length = self.needle_world_length(y);
        let cut_world = (length - shaft_length).max(0.0);
        // The old tip's kernel serves its F̄ here and the removal of its cutting load below.
        let tip_kernel = tissue.kernel_at(&self.tissue, &tip);
        let f = tip_kernel.mean_deformation_gradient(&self.tissue, disp);
        let tau = [y.heading.cos(), y.heading.sin()];
        let stretch = norm([
            f[0][0] * tau[0] + f[0][1] * tau[1],
            f[1][0] * tau[0] + f[1][1] * tau[1],
        ]);
        let mut cut = self.material_cut(disp, &tip, y.heading, kappa, cut_world, cut_world / stretch);
        // The full field, once a condensed trajectory has left its band.
        let mut rebuilt: Option<Vec<f64>> = None;
        let start = self.tissue.elasticity().map(|el| StageStart {
            el,
            s,
            y,
            tip_kernel: &tip_kernel,
            kappa,
            cut_world,
            shaft_length,
        });
        if let Some(st) = start.as_ref().filter(|_| cut > 0.0) {
            let (probe, _) = arc(tip.pos, y.heading, kappa, cut);
            rebuilt = tissue.solver.field_for(probe, s.poisson_ratio)?;
            let u = rebuilt.as_deref().unwrap_or(disp);
            cut *= self.implicit_cut_factor(st, u, cut, &tissue.solver)?;
        }
        // 3. The bevel cuts a circular arc relative to the tissue.
        let (p_new, heading) = arc(tip.pos, y.heading, kappa, cut);
        let new_tip = self.material_point(p_new);
        // 4. Flags, sticky.
        let mut next = State {
            sim_id: self.id,
            displacements: y.displacements.clone(),
            shaft: Vec::with_capacity(y.shaft.len() + 1),
            cuts: Vec::with_capacity(y.cuts.len() + 1),
            heading,
            inserted_length: length,
            stage: y.stage + 1,
            collided: y.collided,
            collision: y.collision,
            exited: y.exited || !new_tip.inside(),
            reached: y.reached || self.config.target.contains(p_new),
            partial: None,
        };
        next.shaft.extend_from_slice(&y.shaft);
        next.shaft.push(new_tip);
        next.cuts.extend_from_slice(&y.cuts);
        next.cuts.push(cut);
        if let Some(i) = self
            .config
            .obstacles
            .iter()
            .position(|o| o.intersects_segment(tip.pos, p_new))
        {
            next.collided = true;
            next.collision.get_or_insert((i, y.stage));
        }
        // 5–6. Incremental solve.
        if let Some(st) = &start {
            // A condensed field is exact only near the plan: a tip outside the band needs the full one.
            if let Some(u) = tissue.solver.field_for(p_new, s.poisson_ratio)? {
                rebuilt = Some(u);
            }
            let u = rebuilt.as_deref().unwrap_or(disp);
            let new_kernel = Kernel::around(&self.tissue, &new_tip);
            let rhs = self.stage_load(st, u, &new_tip, &new_kernel, heading);
            match tissue.solver.apply(u, rhs, s.poisson_ratio)? {
                Some(u) => next.displacements = Arc::new(u),
                // Pending on a growing band; a field rebuilt on the way is the child's.
                None => debug_assert!(rebuilt.is_none()),
            }
            tissue.last_kernel = Some((new_tip, new_kernel));
        }
        check_step_finite(&next)?;
        Ok((next, StepInfo { control: u, clamped }))
    }

    /// Runs a control sequence with parameters `s` (one for every stage, or one per stage);
    /// returns the T + 1 states x_0 … x_T, the start first, and the T steps' infos.
    pub fn rollout(
        &self,
        y: &State,
        controls: &[[f64; 2]],
        s: &[Parameters],
    ) -> Result<(Vec<State>, Vec<StepInfo>)> {
        if !(s.len() == 1 || s.len() == controls.len()) {
            return Err(invalid(
                "s",
                format!("expected 1 or {} parameter rows, got {}", controls.len(), s.len()),
            ));
        }
        let mut states = Vec::with_capacity(controls.len() + 1);
        let mut infos = Vec::with_capacity(controls.len());
        states.push(y.clone());
        for (t, &u) in controls.iter().enumerate() {
            let (next, info) = self.step(&states[t], u, &s[if s.len() == 1 { 0 } else { t }])?;
            states.push(next);
            infos.push(info);
        }
        Ok((states, infos))
    }

    /// The T + 1 reduced states, the start's first, of a rollout whose steps solve the tissue with
    /// `tissue` (condensed on a band, model §11), and whether it fell back to full steps. Only
    /// reduced states leave: a condensed field is exact on the band alone.
    pub fn reduced_rollout_in<S: TissueSolver>(
        &self,
        y: &State,
        controls: &[[f64; 2]],
        s: &[Parameters],
        tissue: &mut Trajectory<S>,
    ) -> Result<Vec<[f64; 4]>> {
        if !(s.len() == 1 || s.len() == controls.len()) {
            return Err(invalid(
                "s",
                format!("expected 1 or {} parameter rows, got {}", controls.len(), s.len()),
            ));
        }
        let mut out = Vec::with_capacity(controls.len() + 1);
        out.push(self.reduced(y));
        let mut cur = y.clone();
        for (t, &u) in controls.iter().enumerate() {
            cur = self
                .step_in(&cur, u, &s[if s.len() == 1 { 0 } else { t }], tissue)?
                .0;
            out.push(self.reduced(&cur));
        }
        Ok(out)
    }

    /// [`rollout`](Self::rollout) as snapshots, what a user reads.
    pub fn rollout_snapshots(
        &self,
        y: &State,
        controls: &[[f64; 2]],
        s: &[Parameters],
    ) -> Result<Vec<Snapshot>> {
        let (states, infos) = self.rollout(y, controls, s)?;
        let steps = std::iter::once(None).chain(infos.into_iter().map(Some));
        Ok(states
            .into_iter()
            .zip(steps)
            .map(|(y, info)| self.snapshot(y, info))
            .collect())
    }

    /// Static displacements (2n) of the tissue under nodal forces (2n, N/mm) with the cached
    /// factorisation: one pre-factored sparse solve, the floor a step is measured against.
    pub fn static_displacements(&self, forces: &[f64], s: &Parameters) -> Result<Vec<f64>> {
        match self.elasticity() {
            Some(el) => el.solve(s.youngs_modulus, s.poisson_ratio, forces),
            None => Err(invalid("simulator", "rigid mode has no elasticity")),
        }
    }

    /// Batched expansion for planners: one step from `y` for each candidate control, in
    /// parallel (rayon). Each candidate is computed exactly as `step` would, so the result does
    /// not depend on the thread count.
    pub fn expand(&self, y: &State, controls: &[[f64; 2]], s: &Parameters) -> Result<Vec<Snapshot>> {
        self.snapshots(self.expand_states(y, controls, s)?)
    }

    /// What a user reads of each child.
    pub(crate) fn snapshots(&self, children: Vec<(State, StepInfo)>) -> Result<Vec<Snapshot>> {
        Ok(children
            .into_iter()
            .map(|(y, info)| self.snapshot(y, Some(info)))
            .collect())
    }

    /// The children of [`expand`](Self::expand), without what a user reads of them.
    pub fn expand_states(
        &self,
        y: &State,
        controls: &[[f64; 2]],
        s: &Parameters,
    ) -> Result<Vec<(State, StepInfo)>> {
        use rayon::prelude::*;
        self.check_state(y)?;
        controls.par_iter().map(|&u| self.step(y, u, s)).collect()
    }
}

/// The shaft's world length (`needle::stretched_length`) in 2-D.
fn stretched_length(shaft: &[MaterialPoint], cuts: &[f64], world: &[Vec2]) -> f64 {
    let material: Vec<Vec2> = shaft.iter().map(|p| p.pos).collect();
    crate::needle::stretched_length(&material, cuts, world, |a, b| norm(sub(*a, *b)))
}

/// A step whose result is not finite (a parameter or control that overflows the model, e.g. an E
/// so small that the loads over E overflow) is a numerical failure, never a state.
fn check_step_finite(y: &State) -> Result<()> {
    let tip = y.tip();
    let finite = y.heading.is_finite()
        && y.inserted_length.is_finite()
        && tip.pos.iter().all(|v| v.is_finite())
        && y.cuts.last().is_none_or(|c| c.is_finite())
        && y.displacements.iter().all(|v| v.is_finite());
    if finite {
        Ok(())
    } else {
        Err(CoreError::Numerical(format!(
            "step {}: the new state is not finite (the parameters or control overflow the model)",
            y.stage
        )))
    }
}
