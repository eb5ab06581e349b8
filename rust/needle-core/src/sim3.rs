//! The coupled 3-D tissue–needle simulator (model §14): the step of model §4 with a tetrahedral
//! tissue, a tip frame in SO(3) and a curvature vector in the tip's normal plane. The counterpart
//! of `sim`; it solves for its increments with any [`TissueSolver<3>`].

use crate::error::{check_finite, invalid, CoreError, Result};
use crate::fem::Elasticity;
use crate::kernel3::Kernel3;
use crate::loads::Rhs;
use crate::loads3::LoadIncrement3;
use crate::needle3::{arc3, frame_deviation, is_rotation, tangent, Frame};
use crate::params::Parameters3;
use crate::scene::fnv;
use crate::solver::{FullSolver, TissueSolver};
use crate::state::Outcome;
use crate::state3::{Snapshot3, State3, StepInfo3};
use crate::surface::{Surface, Target3};
use crate::tet::{distance as dist, TetMesh, Vec3};
use crate::tissue3::{MaterialPoint3, Tissue3};
use std::sync::Arc;

/// Bounds of the implicit cut's correction factor, as in 2-D.
const MIN_CUT_FACTOR: f64 = 0.1;
const MAX_CUT_FACTOR: f64 = 2.0;

/// The 3-D needle's fixed properties.
#[derive(Debug, Clone, PartialEq)]
pub struct NeedleConfig3 {
    /// Entry point (material = world at rest), mm.
    pub entry: Vec3,
    /// The entry frame: third column the insertion direction, first the bevel direction.
    pub frame: Frame,
    /// κ_max, 1/mm.
    pub max_curvature: f64,
    /// [δ_min, δ_max], mm.
    pub insertion_min: f64,
    pub insertion_max: f64,
    /// r_c, radius of the tip's kernel, mm.
    pub kernel_radius: f64,
}

/// Everything the 3-D simulator takes besides its mesh and held dofs.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneConfig3 {
    pub needle: NeedleConfig3,
    pub nominal: Parameters3,
    /// Closed surfaces in material coordinates.
    pub obstacles: Vec<Surface>,
    pub target: Target3,
}

impl SceneConfig3 {
    /// Rejects what the simulator cannot run, naming the field.
    pub fn validate(&self) -> Result<()> {
        let nd = &self.needle;
        check_finite("needle.entry", &nd.entry)?;
        if !nd.frame.iter().all(|v| v.is_finite()) || !is_rotation(&nd.frame, 1e-9) {
            return Err(invalid(
                "needle.frame",
                "must be a rotation (orthonormal columns, determinant +1)",
            ));
        }
        let positive = |name: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(invalid(name, format!("must be finite and > 0, got {v}")))
            }
        };
        positive("needle.max_curvature", nd.max_curvature)?;
        positive("needle.insertion_min", nd.insertion_min)?;
        positive("needle.insertion_max", nd.insertion_max)?;
        positive("needle.kernel_radius", nd.kernel_radius)?;
        if nd.insertion_min > nd.insertion_max {
            return Err(invalid(
                "needle.insertion_min",
                format!(
                    "must be <= insertion_max ({}), got {}",
                    nd.insertion_max, nd.insertion_min
                ),
            ));
        }
        if let Target3::Sphere { center, radius } = &self.target {
            check_finite("target.center", center)?;
            positive("target.radius", *radius)?;
        }
        self.nominal.validate()
    }

    /// Words of everything a state depends on, for the simulator's fingerprint.
    fn fingerprint_words(&self) -> Vec<u64> {
        let nd = &self.needle;
        let mut w: Vec<u64> = nd
            .entry
            .iter()
            .chain(nd.frame.iter())
            .map(|x| x.to_bits())
            .collect();
        w.extend(
            [
                nd.max_curvature,
                nd.insertion_min,
                nd.insertion_max,
                nd.kernel_radius,
            ]
            .iter()
            .chain(&self.nominal.to_array())
            .map(|x| x.to_bits()),
        );
        let mut surface = |s: &Surface| {
            w.push(s.vertices().len() as u64);
            w.extend(s.vertices().iter().flatten().map(|x| x.to_bits()));
            w.extend(s.triangles().iter().flatten().map(|&i| i as u64));
        };
        self.obstacles.iter().for_each(&mut surface);
        match &self.target {
            Target3::Sphere { center, radius } => {
                w.extend(center.iter().chain([radius]).map(|x| x.to_bits()));
            }
            Target3::Surface(s) => surface(s),
        }
        w
    }
}

/// The tissue solver of one 3-D trajectory and the kernel its last step computed around its new
/// tip, which is the next step's old tip.
#[derive(Debug)]
pub struct Trajectory3<S> {
    solver: S,
    last_kernel: Option<(MaterialPoint3, Kernel3)>,
}

impl<S> Trajectory3<S> {
    pub fn new(solver: S) -> Self {
        Self {
            solver,
            last_kernel: None,
        }
    }

    /// A trajectory whose first step starts from tip `tip` with its kernel already computed.
    pub(crate) fn starting_at(solver: S, tip: MaterialPoint3, kernel: Kernel3) -> Self {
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

    fn kernel_at(&mut self, tissue: &Tissue3, p: &MaterialPoint3) -> Kernel3 {
        match self.last_kernel.take() {
            Some((q, k)) if q == *p => k,
            _ => Kernel3::around(tissue, p),
        }
    }
}

impl<S: TissueSolver<3>> Trajectory3<S> {
    /// Whether the trajectory left its band and continued with full solves.
    pub fn fell_back(&self) -> bool {
        self.solver.fell_back()
    }
}

/// What the load increments of one stage share (as `sim::StageStart`).
struct StageStart3<'a> {
    el: &'a Elasticity<TetMesh>,
    s: &'a Parameters3,
    y: &'a State3,
    tip_kernel: &'a Kernel3,
    /// The actual curvature vector's frame coordinates, 1/mm.
    k: [f64; 2],
    cut_world: f64,
    shaft_length: f64,
}

/// The coupled 3-D simulator. Immutable after construction and `Sync`.
#[derive(Debug)]
pub struct Simulator3 {
    config: SceneConfig3,
    tissue: Tissue3,
    /// Where the tissue is, when not the mesh's extent ([`within`](Simulator3::within)).
    domain: Option<Tissue3>,
    id: u64,
}

/// The shaft's world length (`needle::stretched_length`) in 3-D.
fn stretched_length(shaft: &[MaterialPoint3], cuts: &[f64], world: &[Vec3]) -> f64 {
    let material: Vec<Vec3> = shaft.iter().map(|p| p.pos).collect();
    crate::needle::stretched_length(&material, cuts, world, |a, b| dist(*a, *b))
}

impl Simulator3 {
    /// The simulator of `config` on `mesh` held at `fixed_dofs` (node · 3 + component); unless
    /// `rigid`, sets up and factorises the stiffness for the nominal ν.
    pub fn new(config: SceneConfig3, mesh: TetMesh, fixed_dofs: Vec<usize>, rigid: bool) -> Result<Self> {
        config.validate()?;
        let mut fixed_dofs = fixed_dofs;
        fixed_dofs.sort_unstable();
        fixed_dofs.dedup();
        if let Some(&d) = fixed_dofs.last().filter(|&&d| d >= 3 * mesh.nodes.len()) {
            return Err(invalid(
                "fixed_dofs",
                format!("dof {d} is beyond the mesh's {} dofs", 3 * mesh.nodes.len()),
            ));
        }
        let mesh = Arc::new(mesh);
        let tissue = Tissue3::new(mesh.clone(), fixed_dofs, rigid, config.needle.kernel_radius)?;
        if let Some(el) = tissue.elasticity() {
            el.solve_free_in_place(config.nominal.common.poisson_ratio, &mut vec![0.0; el.n_free()])?;
        }
        if !tissue.material_point(config.needle.entry).inside() {
            return Err(invalid("needle.entry", "is not on the tissue mesh"));
        }
        let mut words: Vec<u64> = vec![
            3,
            rigid as u64,
            mesh.nodes.len() as u64,
            mesh.tetrahedra.len() as u64,
        ];
        words.extend(mesh.nodes.iter().flatten().map(|x| x.to_bits()));
        words.extend(mesh.tetrahedra.iter().flatten().map(|&v| v as u64));
        words.extend(tissue.fixed_dofs().iter().map(|&i| i as u64));
        words.extend(config.fingerprint_words());
        Ok(Self {
            id: fnv(words),
            config,
            tissue,
            domain: None,
        })
    }

    /// This simulator with the tissue's extent taken from `domain` rather than from its mesh: a
    /// tip outside `domain` has exited, and samples and regions are judged by it. A planner's
    /// coarsened tissue (model §9): the field is solved on the coarse mesh, which must cover the
    /// domain so that it can be read wherever the tip may be, and the tissue ends where the
    /// scene's does.
    pub fn within(mut self, domain: TetMesh) -> Result<Self> {
        let mut words = vec![self.id, domain.nodes.len() as u64, domain.tetrahedra.len() as u64];
        words.extend(domain.nodes.iter().flatten().map(|x| x.to_bits()));
        words.extend(domain.tetrahedra.iter().flatten().map(|&v| v as u64));
        let domain = Tissue3::new(
            Arc::new(domain),
            Vec::new(),
            true,
            self.config.needle.kernel_radius,
        )
        .map_err(|e| e.under("domain"))?;
        if !domain.material_point(self.config.needle.entry).inside() {
            return Err(invalid("domain", "does not hold the needle's entry"));
        }
        self.id = fnv(words);
        self.domain = Some(domain);
        Ok(self)
    }

    /// Whether material point `p` (located on the mesh) lies in the tissue: on the mesh, and in
    /// the domain if there is one.
    pub fn holds(&self, p: &MaterialPoint3) -> bool {
        p.inside()
            && self
                .domain
                .as_ref()
                .is_none_or(|d| d.material_point(p.pos).inside())
    }

    pub fn config(&self) -> &SceneConfig3 {
        &self.config
    }

    pub fn tissue(&self) -> &Tissue3 {
        &self.tissue
    }

    pub fn id(&self) -> u64 {
        self.id
    }

    pub fn is_rigid(&self) -> bool {
        self.tissue.is_rigid()
    }

    pub fn material_point(&self, p: Vec3) -> MaterialPoint3 {
        self.tissue.material_point(p)
    }

    /// The state before insertion: the tip at the entry in the entry frame, no deformation.
    pub fn initial_state(&self) -> State3 {
        let entry = self.material_point(self.config.needle.entry);
        State3 {
            sim_id: self.id,
            displacements: Arc::new(vec![0.0; self.tissue.n_dofs()]),
            shaft: vec![entry],
            cuts: Vec::new(),
            frame: self.config.needle.frame,
            inserted_length: 0.0,
            stage: 0,
            collided: false,
            collision: None,
            exited: false,
            reached: self.config.target.contains(entry.pos),
            partial: None,
        }
    }

    /// Rejects a state made by another simulator, or one whose indices do not fit this one, and
    /// a planner's partial state (whose field must be rebuilt first, [`exact_state`](Self::exact_state)).
    pub fn check_state(&self, y: &State3) -> Result<()> {
        self.check_fits(y)?;
        if y.partial.is_some() {
            return Err(invalid(
                "state",
                "is a planner's partial state: rebuild its field first (Simulator3::exact_state)",
            ));
        }
        Ok(())
    }

    /// `y` with its field exact everywhere: a planner's partial state rebuilt with one solve,
    /// U = base + K̂(ν)⁻¹ load (model §11); any other state as it is.
    pub fn exact_state<'a>(&self, y: &'a State3) -> Result<std::borrow::Cow<'a, State3>> {
        self.check_fits(y)?;
        let Some(p) = &y.partial else {
            return Ok(std::borrow::Cow::Borrowed(y));
        };
        let el = self
            .tissue
            .elasticity()
            .ok_or_else(|| invalid("state", "a partial state of rigid tissue"))?;
        let mut full = y.clone();
        full.displacements =
            Arc::new(el.add_solution(p.poisson_ratio, p.dense_load(el.n_free()), &p.base)?);
        full.partial = None;
        Ok(std::borrow::Cow::Owned(full))
    }

    /// Rejects a state made by another simulator, or one whose indices do not fit this one; a
    /// partial state passes (what only reads the shaft, the flags or the reduced state may take it).
    pub fn check_fits(&self, y: &State3) -> Result<()> {
        if y.sim_id != self.id {
            return Err(invalid(
                "state",
                "was made by a different simulator (scene, mesh or rigid mode differ)",
            ));
        }
        let n_tet = self.tissue.mesh().tetrahedra.len();
        if y.displacements.len() != self.tissue.n_dofs()
            || y.shaft.iter().any(|p| p.inside() && p.element as usize >= n_tet)
        {
            return Err(invalid("state", "does not fit this simulator's mesh"));
        }
        if y.collision.is_some_and(|(o, _)| o >= self.config.obstacles.len()) {
            return Err(invalid("state", "names an obstacle this scene does not have"));
        }
        Ok(())
    }

    /// φ(P), mm.
    pub fn world(&self, u: &[f64], p: &MaterialPoint3) -> Vec3 {
        self.tissue.world(u, p)
    }

    /// World length of the shaft under the state's U (as in 2-D, model §4 step 2).
    pub fn needle_world_length(&self, y: &State3) -> f64 {
        let u = &y.displacements[..];
        let world: Vec<Vec3> = y.shaft.iter().map(|p| self.world(u, p)).collect();
        stretched_length(&y.shaft, &y.cuts, &world)
    }

    /// Clamps a control (δ, c1, c2): δ ∈ [δ_min, δ_max] and |c| ≤ 1 (c scaled onto the unit
    /// disc, keeping its direction).
    pub fn clamp_control(&self, u: [f64; 3]) -> ([f64; 3], bool) {
        let nd = &self.config.needle;
        let norm = u[1].hypot(u[2]);
        let scale = if norm > 1.0 { 1.0 / norm } else { 1.0 };
        let c = [
            u[0].clamp(nd.insertion_min, nd.insertion_max),
            u[1] * scale,
            u[2] * scale,
        ];
        (c, c != u)
    }

    /// A trajectory of full solves.
    pub fn full_trajectory(&self) -> Trajectory3<FullSolver<'_, TetMesh>> {
        Trajectory3::new(FullSolver::of(self.tissue.elasticity()))
    }

    /// One stage y_{t+1} = g[y_t, u_t, s]; the control is clamped to its bounds.
    pub fn step(&self, y: &State3, u: [f64; 3], s: &Parameters3) -> Result<(State3, StepInfo3)> {
        self.step_with(y, u, s, true, &mut self.full_trajectory())
    }

    /// The step without clamping: finite differences need the model on both sides of a bound.
    pub fn step_unclamped(&self, y: &State3, u: [f64; 3], s: &Parameters3) -> Result<(State3, StepInfo3)> {
        self.step_with(y, u, s, false, &mut self.full_trajectory())
    }

    /// [`step_unclamped`](Self::step_unclamped) solved by the trajectory's solver.
    pub fn step_unclamped_in<S: TissueSolver<3>>(
        &self,
        y: &State3,
        u: [f64; 3],
        s: &Parameters3,
        tissue: &mut Trajectory3<S>,
    ) -> Result<(State3, StepInfo3)> {
        self.step_with(y, u, s, false, tissue)
    }

    /// [`step`](Self::step) solved by the trajectory's solver.
    pub fn step_in<S: TissueSolver<3>>(
        &self,
        y: &State3,
        u: [f64; 3],
        s: &Parameters3,
        tissue: &mut Trajectory3<S>,
    ) -> Result<(State3, StepInfo3)> {
        self.step_with(y, u, s, true, tissue)
    }

    fn stage_load(
        &self,
        st: &StageStart3<'_>,
        u: &[f64],
        new_tip: &MaterialPoint3,
        new_kernel: &Kernel3,
        new_frame: &Frame,
    ) -> Rhs {
        let (s, y) = (&st.s.common, st.y);
        let tip = y.tip();
        let mut load = LoadIncrement3::new(&self.tissue, st.el, u, s.youngs_modulus);
        load.friction(tip, new_tip, s.friction, 1.0);
        load.cutting(
            new_tip,
            new_kernel,
            &new_frame.column(2).into_owned(),
            s.cutting_force,
            1.0,
        );
        if y.shaft.len() > 1 {
            load.cutting(
                tip,
                st.tip_kernel,
                &y.frame.column(2).into_owned(),
                s.cutting_force,
                -1.0,
            );
        }
        load.into_rhs()
    }

    /// The implicit cut's correction, as `Simulator::implicit_cut_factor` in 2-D: the secant
    /// factor that makes the shaft's world length after the stage's own increment the inserted
    /// length.
    fn implicit_cut_factor(
        &self,
        st: &StageStart3<'_>,
        u: &[f64],
        cut: f64,
        tissue: &impl TissueSolver<3>,
    ) -> Result<f64> {
        let y = st.y;
        let (p, frame) = arc3(y.tip().pos, &y.frame, st.k, cut);
        let probe_tip = self.material_point(p);
        if !probe_tip.inside() {
            return Ok(1.0);
        }
        let probe_kernel = Kernel3::around(&self.tissue, &probe_tip);
        let rhs = self.stage_load(st, u, &probe_tip, &probe_kernel, &frame);
        let mut shaft = Vec::with_capacity(y.shaft.len() + 1);
        shaft.extend_from_slice(&y.shaft);
        shaft.push(probe_tip);
        let reads: Vec<_> = shaft.iter().map(|p| self.tissue.reads_at(p)).collect();
        let dofs: Vec<usize> = reads
            .iter()
            .flat_map(|(nodes, _)| nodes.iter().flat_map(|&n| [3 * n, 3 * n + 1, 3 * n + 2]))
            .collect();
        let du = tissue.probe(&rhs, st.s.common.poisson_ratio, &dofs)?;
        let world: Vec<Vec3> = shaft
            .iter()
            .zip(&reads)
            .enumerate()
            .map(|(i, (p, (nodes, w)))| {
                let mut q = p.pos;
                for k in 0..4 {
                    for c in 0..3 {
                        q[c] += w[k] * (u[3 * nodes[k] + c] + du[12 * i + 3 * k + c]);
                    }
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

    /// Material length of the arc from `tip` whose world length under `u` is `cut_world`, by
    /// fixed-point iteration from `guess` (as `Simulator::material_cut`).
    fn material_cut(
        &self,
        u: &[f64],
        tip: &MaterialPoint3,
        frame: &Frame,
        k: [f64; 2],
        cut_world: f64,
        guess: f64,
    ) -> f64 {
        if u.is_empty() || cut_world == 0.0 {
            return guess;
        }
        let w_tip = self.world(u, tip);
        let mut cut = guess;
        for _ in 0..12 {
            let (q, _) = arc3(tip.pos, frame, k, cut);
            let chord = dist(q, tip.pos);
            let q = self.material_point(q);
            if chord == 0.0 || !q.inside() {
                break;
            }
            let world_len = cut * dist(self.world(u, &q), w_tip) / chord;
            let next = cut * cut_world / world_len;
            let done = (next - cut).abs() <= 1e-14 * cut;
            cut = next;
            if done {
                break;
            }
        }
        cut
    }

    fn step_with<S: TissueSolver<3>>(
        &self,
        y: &State3,
        u: [f64; 3],
        s: &Parameters3,
        clamp: bool,
        tissue: &mut Trajectory3<S>,
    ) -> Result<(State3, StepInfo3)> {
        self.check_state(y)?;
        check_finite("u", &u)?;
        s.validate()?;
        let (u, clamped) = if clamp { self.clamp_control(u) } else { (u, false) };
        if u[0] <= 0.0 {
            return Err(invalid(
                "u",
                format!("insertion length must be > 0, got {}", u[0]),
            ));
        }
        let nd = &self.config.needle;
        // 1. Actual actuation: the curvature vector's frame coordinates with their errors.
        let delta = u[0] * (1.0 + s.common.insertion_error);
        let e = s.curvature_error();
        let k = [u[1] * nd.max_curvature + e[0], u[2] * nd.max_curvature + e[1]];
        let length = y.inserted_length + delta;
        // 2. Inextensible needle: the world length the shaft does not take up is cut (as in 2-D).
        let disp = &y.displacements[..];
        let tip = *y.tip();
        let shaft_length = self.needle_world_length(y);
        let cut_world = (length - shaft_length).max(0.0);
        let tip_kernel = tissue.kernel_at(&self.tissue, &tip);
        let tau = y.frame.column(2).into_owned();
        let stretch = (tip_kernel.mean_deformation_gradient(&self.tissue, disp) * tau).norm();
        let mut cut = self.material_cut(disp, &tip, &y.frame, k, cut_world, cut_world / stretch);
        let mut rebuilt: Option<Vec<f64>> = None;
        let start = self.tissue.elasticity().map(|el| StageStart3 {
            el,
            s,
            y,
            tip_kernel: &tip_kernel,
            k,
            cut_world,
            shaft_length,
        });
        if let Some(st) = start.as_ref().filter(|_| cut > 0.0) {
            let (probe, _) = arc3(tip.pos, &y.frame, k, cut);
            rebuilt = tissue.solver.field_for(probe, s.common.poisson_ratio)?;
            let u = rebuilt.as_deref().unwrap_or(disp);
            cut *= self.implicit_cut_factor(st, u, cut, &tissue.solver)?;
        }
        // 3. The bevel cuts a circular arc relative to the tissue; the frame is transported.
        let (p_new, frame) = arc3(tip.pos, &y.frame, k, cut);
        let new_tip = self.material_point(p_new);
        // 4. Flags, sticky.
        let mut next = State3 {
            sim_id: self.id,
            displacements: y.displacements.clone(),
            shaft: Vec::with_capacity(y.shaft.len() + 1),
            cuts: Vec::with_capacity(y.cuts.len() + 1),
            frame,
            inserted_length: length,
            stage: y.stage + 1,
            collided: y.collided,
            collision: y.collision,
            exited: y.exited || !self.holds(&new_tip),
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
            if let Some(u) = tissue.solver.field_for(p_new, s.common.poisson_ratio)? {
                rebuilt = Some(u);
            }
            let u = rebuilt.as_deref().unwrap_or(disp);
            let new_kernel = Kernel3::around(&self.tissue, &new_tip);
            let rhs = self.stage_load(st, u, &new_tip, &new_kernel, &frame);
            if let Some(u) = tissue.solver.apply(u, rhs, s.common.poisson_ratio)? {
                next.displacements = Arc::new(u);
            }
            tissue.last_kernel = Some((new_tip, new_kernel));
        }
        check_step_finite(&next)?;
        Ok((next, StepInfo3 { control: u, clamped }))
    }

    /// Runs a control sequence with parameters `s` (one row, or one per stage); returns the T + 1
    /// states, the start first, and the T steps' infos.
    pub fn rollout(
        &self,
        y: &State3,
        controls: &[[f64; 3]],
        s: &[Parameters3],
    ) -> Result<(Vec<State3>, Vec<StepInfo3>)> {
        self.rollout_in(y, controls, s, &mut self.full_trajectory())
    }

    /// [`rollout`](Self::rollout) solved by the trajectory's solver (a condensed band's, say).
    pub fn rollout_in<S: TissueSolver<3>>(
        &self,
        y: &State3,
        controls: &[[f64; 3]],
        s: &[Parameters3],
        traj: &mut Trajectory3<S>,
    ) -> Result<(Vec<State3>, Vec<StepInfo3>)> {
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
            let (next, info) = self.step_in(&states[t], u, &s[if s.len() == 1 { 0 } else { t }], traj)?;
            states.push(next);
            infos.push(info);
        }
        Ok((states, infos))
    }

    /// The children of `y` under each control (a planner's expansion), stepped in parallel with
    /// full solves (each sequential, so the children do not depend on the thread count).
    pub fn expand_states(
        &self,
        y: &State3,
        controls: &[[f64; 3]],
        s: &Parameters3,
    ) -> Result<Vec<(State3, StepInfo3)>> {
        use rayon::prelude::*;
        self.check_state(y)?;
        controls.par_iter().map(|&u| self.step(y, u, s)).collect()
    }

    /// Static displacements (3n) under nodal forces (3n, N) with the cached factorisation: one
    /// pre-factored sparse solve, the floor a step is measured against.
    pub fn static_displacements(&self, forces: &[f64], s: &Parameters3) -> Result<Vec<f64>> {
        match self.tissue.elasticity() {
            Some(el) => el.solve(s.common.youngs_modulus, s.common.poisson_ratio, forces),
            None => Err(invalid("simulator", "rigid mode has no elasticity")),
        }
    }

    /// How a state stands against the task (the one success rule, as in 2-D).
    pub fn outcome(&self, y: &State3) -> Outcome {
        Outcome {
            collided: y.collided,
            collision: y.collision,
            exited: y.exited,
            in_target: self.config.target.contains(y.tip().pos),
            reached: y.reached,
        }
    }

    /// Which regions hold material point `p`: the tissue (a tip outside it has exited), each
    /// obstacle in scene order, the target (the queries the step's flags use).
    pub fn regions_at(&self, p: Vec3) -> (bool, Vec<bool>, bool) {
        (
            self.holds(&self.material_point(p)),
            self.config.obstacles.iter().map(|o| o.contains(p)).collect(),
            self.config.target.contains(p),
        )
    }

    /// The world direction of the channel at the tip, F̄τ / |F̄τ|.
    pub fn direction_world(&self, y: &State3) -> Vec3 {
        let tau = y.frame.column(2).into_owned();
        let d = Kernel3::around(&self.tissue, y.tip()).world_direction(&self.tissue, &y.displacements, &tau);
        [d.x, d.y, d.z]
    }

    /// The reduced state x = (P_tip, ξ, L) against a nominal frame (model §14): ξ the rotation
    /// vector with R = R* exp([ξ]×).
    pub fn reduced(&self, y: &State3, nominal: &Frame) -> [f64; 7] {
        let p = y.tip().pos;
        let xi = frame_deviation(nominal, &y.frame);
        [p[0], p[1], p[2], xi[0], xi[1], xi[2], y.inserted_length]
    }

    /// The state with what a user reads of it.
    pub fn snapshot(&self, y: State3, step: Option<StepInfo3>) -> Snapshot3 {
        let u = &y.displacements;
        Snapshot3 {
            n_nodes: self.tissue.mesh().nodes.len(),
            tip_world: self.world(u, y.tip()),
            direction_world: self.direction_world(&y),
            shaft_world: y.shaft.iter().map(|p| self.world(u, p)).collect(),
            outcome: self.outcome(&y),
            step,
            state: y,
        }
    }

    /// The material tangent at the tip (τ = R e3).
    pub fn tangent(&self, y: &State3) -> Vec3 {
        tangent(&y.frame)
    }
}

fn check_step_finite(y: &State3) -> Result<()> {
    let tip = y.tip();
    let finite = y.frame.iter().all(|v| v.is_finite())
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

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::needle3::{frame_from, v3};
    use crate::params::Parameters;
    use crate::tissue3::tests::block;
    use nalgebra::Vector3;

    pub(crate) fn nominal() -> Parameters3 {
        Parameters3 {
            common: Parameters {
                youngs_modulus: 0.05,
                poisson_ratio: 0.45,
                friction: 0.01,
                cutting_force: 0.2,
                insertion_error: 0.0,
                curvature_error: 0.0,
            },
            curvature_error_2: 0.0,
        }
    }

    /// A 60 × 40 × 40 mm block entered at the middle of its x = 0 face along +x.
    fn simulator(rigid: bool, h: f64) -> Simulator3 {
        simulator_with(rigid, h, vec![])
    }

    /// [`simulator`] with obstacles.
    pub(crate) fn simulator_with(rigid: bool, h: f64, obstacles: Vec<Surface>) -> Simulator3 {
        let mesh = block([60.0, 40.0, 40.0], h);
        // Held on its far face x = 60.
        let fixed: Vec<usize> = mesh
            .nodes
            .iter()
            .enumerate()
            .filter(|(_, p)| p[0] == 60.0)
            .flat_map(|(i, _)| [3 * i, 3 * i + 1, 3 * i + 2])
            .collect();
        let config = SceneConfig3 {
            needle: NeedleConfig3 {
                entry: [0.0, 20.0, 20.0],
                frame: frame_from([1.0, 0.0, 0.0], [0.0, 1.0, 0.0]).unwrap(),
                max_curvature: 1.0 / 60.0,
                insertion_min: 0.1,
                insertion_max: 10.0,
                kernel_radius: 3.0,
            },
            nominal: nominal(),
            obstacles,
            target: Target3::Sphere {
                center: [45.0, 20.0, 20.0],
                radius: 4.0,
            },
        };
        Simulator3::new(config, mesh, fixed, rigid).unwrap()
    }

    #[test]
    fn in_rigid_tissue_a_constant_curvature_vector_draws_its_circle() {
        let sim = simulator(true, 10.0);
        let c = [0.6, -0.5];
        let y0 = sim.initial_state();
        let (states, _) = sim.rollout(&y0, &[[4.0, c[0], c[1]]; 10], &[nominal()]).unwrap();
        let r0 = sim.config().needle.frame;
        let kv = (r0.column(0) * c[0] + r0.column(1) * c[1]) * sim.config().needle.max_curvature;
        let centre = v3(sim.config().needle.entry) + kv / kv.norm_squared();
        let normal = r0.column(2).cross(&kv);
        for y in &states {
            let p = v3(y.tip().pos);
            assert!(((p - centre).norm() - 1.0 / kv.norm()).abs() < 1e-9);
            assert!((p - v3(sim.config().needle.entry)).dot(&normal).abs() < 1e-9);
        }
        assert!((states[10].inserted_length - 40.0).abs() < 1e-12);
    }

    #[test]
    fn in_rigid_tissue_a_rotating_curvature_vector_draws_webster_s_helix() {
        // Curvature κ whose direction turns at ω rad/mm in the transported frame: curvature κ and
        // torsion ω, a helix about the Darboux vector ω T + κ B of radius κ / (κ² + ω²).
        let sim = simulator(true, 10.0);
        let (kappa, omega) = (sim.config().needle.max_curvature, 0.03);
        let radius = kappa / (kappa * kappa + omega * omega);
        let r0 = sim.config().needle.frame;
        let (t0, n0) = (r0.column(2).into_owned(), r0.column(0).into_owned());
        let axis = (t0 * omega + t0.cross(&n0) * kappa).normalize();
        let on_axis = v3(sim.config().needle.entry) + n0 * radius;
        let distance = |p: Vector3<f64>| {
            let d = p - on_axis;
            (d - axis * axis.dot(&d)).norm()
        };
        let worst = |delta: f64| {
            let n = (50.0 / delta).round() as usize;
            let controls: Vec<[f64; 3]> = (0..n)
                .map(|i| {
                    let phi = omega * delta * (i as f64 + 0.5);
                    [delta, phi.cos(), phi.sin()]
                })
                .collect();
            let (states, _) = sim
                .rollout(&sim.initial_state(), &controls, &[nominal()])
                .unwrap();
            // The discrete curve is exactly a screw orbit: in the frame spun by φ_i each stage is
            // the same rigid motion.
            let spun = |i: usize| {
                let phi = omega * delta * i as f64;
                let f = states[i].frame;
                nalgebra::Matrix3::from_columns(&[
                    f.column(0) * phi.cos() + f.column(1) * phi.sin(),
                    f.column(1) * phi.cos() - f.column(0) * phi.sin(),
                    f.column(2).into_owned(),
                ])
            };
            let step = |i: usize| {
                let g = spun(i);
                (
                    g.transpose() * (v3(states[i + 1].tip().pos) - v3(states[i].tip().pos)),
                    g.transpose() * spun(i + 1),
                )
            };
            let (d0, r1) = step(0);
            for i in 1..n {
                let (d, r) = step(i);
                assert!((d - d0).norm() < 1e-9 && (r - r1).abs().max() < 1e-9, "stage {i}");
            }
            states
                .iter()
                .map(|y| (distance(v3(y.tip().pos)) - radius).abs())
                .fold(0.0, f64::max)
        };
        let (coarse, fine) = (worst(1.0), worst(0.5));
        // The stage-midpoint directions converge at second order to the continuous helix.
        assert!(fine < 0.05 * radius, "{fine} of {radius}");
        let order = (coarse / fine).log2();
        assert!(order > 1.8, "observed order {order} ({coarse} → {fine})");
    }

    #[test]
    fn a_condensed_rollout_equals_the_full_one_on_its_band_run_by_run() {
        use crate::condensed::{Band, CondensedSolver};
        let sim = simulator(false, 5.0);
        let plan = [[5.0, 0.5, 0.3]; 6];
        let y0 = sim.initial_state();
        let (nominal_states, _) = sim.rollout(&y0, &plan, &[nominal()]).unwrap();
        let path: Vec<Vec3> = nominal_states[6].shaft.iter().map(|p| p.pos).collect();
        let nu = nominal().common.poisson_ratio;
        let band = Band::new(&sim, &path, &[], 3.0, nu).unwrap();
        assert!(band.len() < 3 * sim.tissue().mesh().nodes.len());
        // Runs with other parameters and controls than the plan's, as a Monte Carlo makes them.
        for (i, (scale, k)) in [(1.0, 0.0), (1.2, 3e-4), (0.8, -4e-4)].into_iter().enumerate() {
            let mut s = nominal();
            s.common.youngs_modulus *= scale;
            s.common.friction *= 2.0 - scale;
            s.common.curvature_error = k;
            s.curvature_error_2 = -k;
            let controls: Vec<[f64; 3]> = plan
                .iter()
                .map(|u| [u[0] * (1.0 + 0.01 * i as f64), u[1] * 0.97, u[2] * 1.02])
                .collect();
            let (full, _) = sim.rollout(&y0, &controls, &[s]).unwrap();
            let mut traj =
                Trajectory3::new(CondensedSolver::new(Some(&band), &sim, y0.displacements.clone()).unwrap());
            let (cond, _) = sim.rollout_in(&y0, &controls, &[s], &mut traj).unwrap();
            assert!(!traj.fell_back(), "run {i} left its band");
            let (a, b) = (&full[6], &cond[6]);
            let scale = a.displacements.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            assert!(scale > 0.1, "the tissue moved {scale} mm");
            for &g in band.dofs() {
                assert!(
                    (a.displacements[g] - b.displacements[g]).abs() <= 1e-12 * scale,
                    "run {i} dof {g}"
                );
            }
            for (p, q) in a.shaft.iter().zip(&b.shaft) {
                assert!(dist(p.pos, q.pos) < 1e-10, "run {i}");
            }
            assert!((a.frame - b.frame).abs().max() < 1e-10);
            assert_eq!(
                (a.collided, a.exited, a.reached),
                (b.collided, b.exited, b.reached)
            );
        }
        // A run that strays beyond the margin rebuilds its field once and ends as the full run.
        let stray = [[5.0, -1.0, 0.0]; 6];
        let (full, _) = sim.rollout(&y0, &stray, &[nominal()]).unwrap();
        let mut traj =
            Trajectory3::new(CondensedSolver::new(Some(&band), &sim, y0.displacements.clone()).unwrap());
        let (cond, _) = sim.rollout_in(&y0, &stray, &[nominal()], &mut traj).unwrap();
        assert!(traj.fell_back());
        let scale = full[6].displacements.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        for (a, b) in full[6].displacements.iter().zip(cond[6].displacements.iter()) {
            assert!((a - b).abs() <= 1e-12 * scale);
        }
        // A band of another simulator (another mesh) is refused; states and bands carry its
        // fingerprint, so an identical one is the same simulator.
        let other = simulator(false, 6.0);
        assert!(CondensedSolver::new(Some(&band), &other, y0.displacements.clone()).is_err());
    }

    #[test]
    fn an_elastic_step_keeps_the_needle_inextensible_and_drags_the_tissue() {
        let sim = simulator(false, 4.0);
        let y0 = sim.initial_state();
        let (states, _) = sim.rollout(&y0, &[[5.0, 0.5, 0.3]; 6], &[nominal()]).unwrap();
        let y = &states[6];
        // The secant cut leaves a small residual that the next stage takes up.
        let len = sim.needle_world_length(y);
        assert!(
            (len - 30.0).abs() < 0.05 * 5.0,
            "world length {len} for 30 inserted"
        );
        let tip = sim.world(&y.displacements, y.tip());
        assert!(tip.iter().all(|x| x.is_finite()));
        let moved = y.displacements.iter().fold(0.0f64, |m, &v| m.max(v.abs()));
        assert!(moved > 1e-3, "the tissue moved {moved}");
        // The held face did not move.
        for &d in sim.tissue().fixed_dofs() {
            assert_eq!(y.displacements[d], 0.0);
        }
        // Same inputs, same bits.
        let (again, _) = sim.rollout(&y0, &[[5.0, 0.5, 0.3]; 6], &[nominal()]).unwrap();
        assert_eq!(again[6], *y);
    }

    #[test]
    fn snapshots_round_trip_bit_for_bit_and_corruption_is_refused() {
        let sim = simulator(false, 6.0);
        let (states, infos) = sim
            .rollout(&sim.initial_state(), &[[5.0, 0.2, -0.4]; 3], &[nominal()])
            .unwrap();
        let snap = sim.snapshot(states[3].clone(), Some(infos[2]));
        let bytes = snap.encode();
        let back = Snapshot3::decode(&bytes).unwrap();
        assert_eq!(back, snap);
        sim.check_state(&back.state).unwrap();
        for i in [0, 9, 100, bytes.len() / 2, bytes.len() - 1] {
            let mut bad = bytes.clone();
            bad[i] ^= 1;
            assert!(Snapshot3::decode(&bad).is_err(), "byte {i}");
        }
        assert!(Snapshot3::decode(&bytes[..bytes.len() - 8]).is_err());
        let other = simulator(true, 6.0);
        assert!(other.check_state(&back.state).is_err());
    }

    #[test]
    fn bad_input_names_its_field() {
        let sim = simulator(true, 10.0);
        let field = |e: CoreError| match e {
            CoreError::InvalidInput { field, .. } => field,
            other => panic!("{other:?}"),
        };
        let y = sim.initial_state();
        assert_eq!(
            field(sim.step(&y, [f64::NAN, 0.0, 0.0], &nominal()).unwrap_err()),
            "u"
        );
        assert_eq!(
            field(sim.step_unclamped(&y, [-1.0, 0.0, 0.0], &nominal()).unwrap_err()),
            "u"
        );
        let mut s = nominal();
        s.curvature_error_2 = f64::INFINITY;
        assert_eq!(
            field(sim.step(&y, [1.0, 0.0, 0.0], &s).unwrap_err()),
            "s.curvature_error_2"
        );
        let mut config = sim.config().clone();
        config.needle.frame[(0, 0)] = 2.0;
        assert_eq!(
            field(Simulator3::new(config, block([10.0; 3], 5.0), vec![], true).unwrap_err()),
            "needle.frame"
        );
        let mut config = sim.config().clone();
        config.needle.entry = [-5.0, 20.0, 20.0];
        assert_eq!(
            field(
                Simulator3::new(config.clone(), block([60.0, 40.0, 40.0], 10.0), vec![], true).unwrap_err()
            ),
            "needle.entry"
        );
        config.needle.entry = [0.0, 20.0, 20.0];
        assert_eq!(
            field(Simulator3::new(config, block([60.0, 40.0, 40.0], 10.0), vec![1 << 40], true).unwrap_err()),
            "fixed_dofs"
        );
        let (c, clamped) = sim.clamp_control([20.0, 3.0, 4.0]);
        assert!(clamped && c[0] == 10.0 && (c[1] - 0.6).abs() < 1e-15 && (c[2] - 0.8).abs() < 1e-15);
    }
}
