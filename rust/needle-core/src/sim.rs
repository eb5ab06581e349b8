//! The coupled tissue–needle step y_{t+1} = g[y_t, u_t, s] of DESIGN §4.

use crate::collision::{Polygon, Target};
use crate::error::{check_finite, invalid, Result};
use crate::fem::{displacement_gradient, Elasticity};
use crate::mesh::{Mesh, Vec2};
use crate::needle::arc;
use std::sync::Arc;

/// Names of the uncertain parameters s = (s_p, s_a), in array order.
pub const PARAMETER_NAMES: [&str; 6] =
    ["youngs_modulus", "poisson_ratio", "friction", "cutting_force", "insertion_error", "curvature_error"];

/// Actual values of the uncertain parameters (not deviations).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Parameters {
    /// E, MPa.
    pub youngs_modulus: f64,
    /// ν, plane strain.
    pub poisson_ratio: f64,
    /// μ_f, friction force per unit shaft length, N/mm².
    pub friction: f64,
    /// F_c, tip cutting force, N/mm.
    pub cutting_force: f64,
    /// e_δ, relative insertion error of this stage.
    pub insertion_error: f64,
    /// e_κ, curvature error of this stage, 1/mm.
    pub curvature_error: f64,
}

impl Parameters {
    pub fn to_array(&self) -> [f64; 6] {
        [self.youngs_modulus, self.poisson_ratio, self.friction, self.cutting_force, self.insertion_error, self.curvature_error]
    }

    pub fn from_slice(s: &[f64]) -> Result<Self> {
        if s.len() != 6 {
            return Err(invalid("s", format!("expected {} parameters {:?}, got {}", 6, PARAMETER_NAMES, s.len())));
        }
        let p = Self {
            youngs_modulus: s[0],
            poisson_ratio: s[1],
            friction: s[2],
            cutting_force: s[3],
            insertion_error: s[4],
            curvature_error: s[5],
        };
        p.validate()?;
        Ok(p)
    }

    pub fn validate(&self) -> Result<()> {
        let a = self.to_array();
        for (name, v) in PARAMETER_NAMES.iter().zip(a) {
            if !v.is_finite() {
                return Err(invalid(format!("s.{name}"), format!("must be finite, got {v}")));
            }
        }
        let check = |ok: bool, name: &str, what: &str, v: f64| if ok { Ok(()) } else { Err(invalid(format!("s.{name}"), format!("{what}, got {v}"))) };
        check(self.youngs_modulus > 0.0, "youngs_modulus", "must be > 0", self.youngs_modulus)?;
        check(self.poisson_ratio > -1.0 && self.poisson_ratio < 0.5, "poisson_ratio", "must be in (-1, 0.5)", self.poisson_ratio)?;
        check(self.friction >= 0.0, "friction", "must be >= 0", self.friction)?;
        check(self.cutting_force >= 0.0, "cutting_force", "must be >= 0", self.cutting_force)?;
        check(self.insertion_error > -1.0, "insertion_error", "must be > -1", self.insertion_error)
    }
}

/// The needle's fixed properties.
#[derive(Debug, Clone, PartialEq)]
pub struct NeedleConfig {
    /// Entry point on the tissue boundary (reference = world at rest), mm.
    pub entry: Vec2,
    /// Entry heading, rad from +x.
    pub heading: f64,
    /// κ_max, 1/mm.
    pub max_curvature: f64,
    /// [δ_min, δ_max], insertion length per stage, mm.
    pub insertion_min: f64,
    pub insertion_max: f64,
    /// r_c, radius of the kernel that spreads the cutting force and averages F, mm.
    pub kernel_radius: f64,
}

/// Everything the simulator needs of a scene (validated on the Python side, checked again here).
#[derive(Debug, Clone, PartialEq)]
pub struct SceneConfig {
    pub tissue: Vec<Vec2>,
    pub element_size: f64,
    /// Indices i of tissue edges (vertex i → i+1) whose nodes are fixed.
    pub fixed_edges: Vec<usize>,
    pub needle: NeedleConfig,
    pub nominal: Parameters,
    pub obstacles: Vec<Polygon>,
    pub target: Target,
}

/// A point of the tissue in reference (material) coordinates with its element and barycentric
/// weights, so that φ(P) = P + U(P) is one interpolation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MaterialPoint {
    pub pos: Vec2,
    /// Containing triangle, `u32::MAX` outside the tissue.
    pub element: u32,
    pub weights: [f64; 3],
}

impl MaterialPoint {
    pub fn inside(&self) -> bool {
        self.element != u32::MAX
    }
}

/// Full simulator state y (DESIGN §4). Cheap to clone: the displacement field is shared.
#[derive(Debug, Clone, PartialEq)]
pub struct State {
    /// Fingerprint of the simulator that made it.
    pub sim_id: u64,
    /// U, nodal displacements (x0, y0, x1, …), mm; empty in rigid mode (U ≡ 0).
    pub displacements: Arc<Vec<f64>>,
    /// Shaft P_0 … P_k in material coordinates; P_0 is the entry point, one point per stage.
    pub shaft: Vec<MaterialPoint>,
    /// Material arc length of each cut (P_{i-1}, P_i), i = 1 … k, mm.
    pub cuts: Vec<f64>,
    /// Θ, heading of the channel's tangent τ at the tip in the material frame (unwrapped), rad.
    pub heading: f64,
    /// L, inserted length, mm.
    pub inserted_length: f64,
    pub stage: usize,
    /// Sticky flags; the simulation never stops on them.
    pub collided: bool,
    /// First obstacle hit and the stage whose cut hit it.
    pub collision: Option<(usize, usize)>,
    pub exited: bool,
    pub reached: bool,
}

impl State {
    pub fn tip(&self) -> &MaterialPoint {
        self.shaft.last().expect("a state always has its entry point")
    }

    /// Approximate heap bytes: what a stored state costs.
    pub fn nbytes(&self) -> usize {
        std::mem::size_of::<Self>()
            + self.displacements.len() * std::mem::size_of::<f64>()
            + self.shaft.len() * (std::mem::size_of::<MaterialPoint>() + std::mem::size_of::<f64>())
    }
}

/// What a step did besides the new state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepInfo {
    /// The control actually applied (δ, c) after clamping.
    pub control: [f64; 2],
    pub clamped: bool,
}

/// The coupled simulator. Immutable after construction and `Sync`: callers may step many states
/// in parallel.
#[derive(Debug)]
pub struct Simulator {
    config: SceneConfig,
    mesh: Arc<Mesh>,
    /// `None` in rigid mode.
    elasticity: Option<Elasticity>,
    fixed_nodes: Vec<usize>,
    id: u64,
    target_center: MaterialPoint,
    /// Quadrature spacing for line loads along the shaft, mm.
    quad_spacing: f64,
    /// Largest centroid-to-vertex distance: how far a triangle can reach beyond its centroid.
    max_circumradius: f64,
}

/// FNV-1a over 64-bit words, for the simulator fingerprint.
fn fnv(words: impl IntoIterator<Item = u64>) -> u64 {
    let mut h: u64 = 0xcbf29ce484222325;
    for w in words {
        for b in w.to_le_bytes() {
            h ^= b as u64;
            h = h.wrapping_mul(0x100000001b3);
        }
    }
    h
}

fn sub(a: Vec2, b: Vec2) -> Vec2 {
    [a[0] - b[0], a[1] - b[1]]
}

fn norm(a: Vec2) -> f64 {
    a[0].hypot(a[1])
}

fn bump(r2_over_rc2: f64) -> f64 {
    // C² compact bump (1 − r²/r_c²)³: loads and averages vary smoothly as the tip moves.
    let q = 1.0 - r2_over_rc2;
    if q > 0.0 { q * q * q } else { 0.0 }
}

/// One triangle's share of the cutting kernel.
#[derive(Debug, Clone, Copy)]
struct KernelEntry {
    element: usize,
    /// ∫_e k / ∫ k.
    weight: f64,
    /// ∫_e N_i k / ∫ k for the triangle's three nodes.
    nodal: [f64; 3],
}

/// Barycentric points and weights (summing to 1) of the 7-point degree-5 Dunavant rule applied
/// on the four midpoint sub-triangles: 28 points.
static KERNEL_RULE: std::sync::LazyLock<Vec<([f64; 3], f64)>> = std::sync::LazyLock::new(|| {
    let (a1, b1, w1) = (0.059_715_871_789_770, 0.470_142_064_105_115, 0.132_394_152_788_506);
    let (a2, b2, w2) = (0.797_426_985_353_087, 0.101_286_507_323_456, 0.125_939_180_544_827);
    let mut base = vec![([1.0 / 3.0; 3], 0.225)];
    for (a, b, w) in [(a1, b1, w1), (a2, b2, w2)] {
        base.extend([([a, b, b], w), ([b, a, b], w), ([b, b, a], w)]);
    }
    let m = |x: [f64; 3], y: [f64; 3]| [(x[0] + y[0]) / 2.0, (x[1] + y[1]) / 2.0, (x[2] + y[2]) / 2.0];
    let (v0, v1, v2) = ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]);
    let subs = [[v0, m(v0, v1), m(v0, v2)], [m(v0, v1), v1, m(v1, v2)], [m(v0, v2), m(v1, v2), v2], [m(v1, v2), m(v0, v2), m(v0, v1)]];
    let mut rule = Vec::with_capacity(28);
    for sub in subs {
        for &(l, w) in &base {
            let b = [0, 1, 2].map(|i| l[0] * sub[0][i] + l[1] * sub[1][i] + l[2] * sub[2][i]);
            rule.push((b, w / 4.0));
        }
    }
    rule
});

const GAUSS_2: [(f64, f64); 2] = [(0.211_324_865_405_187_1, 0.5), (0.788_675_134_594_812_9, 0.5)];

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
        check_finite("tissue.polygon", &config.tissue.iter().flatten().copied().collect::<Vec<_>>())?;
        config.nominal.validate()?;
        let nd = &config.needle;
        check_finite("needle", &[nd.entry[0], nd.entry[1], nd.heading, nd.max_curvature, nd.insertion_min, nd.insertion_max, nd.kernel_radius])?;
        if !(nd.max_curvature > 0.0) {
            return Err(invalid("needle.max_curvature", "must be > 0"));
        }
        if !(nd.insertion_min > 0.0 && nd.insertion_min <= nd.insertion_max) {
            return Err(invalid("needle.insertion_min", "must be > 0 and <= needle.insertion_max"));
        }
        if !(nd.kernel_radius > 0.0) {
            return Err(invalid("needle.kernel_radius", "must be > 0"));
        }
        let mesh = Arc::new(match mesh {
            Some(m) => m,
            None => Mesh::from_polygon(&config.tissue, config.element_size).map_err(|e| e.under("tissue"))?,
        });
        let n = config.tissue.len();
        let size = mesh.nodes.iter().fold(0.0f64, |m, p| m.max(p[0].abs()).max(p[1].abs())).max(1.0);
        let mut fixed_nodes = Vec::new();
        for &e in &config.fixed_edges {
            if e >= n {
                return Err(invalid("tissue.fixed_edges", format!("edge {e} does not exist ({n} edges)")));
            }
            fixed_nodes.extend(mesh.nodes_on_segment(config.tissue[e], config.tissue[(e + 1) % n], 1e-9 * size));
        }
        fixed_nodes.sort_unstable();
        fixed_nodes.dedup();
        let elasticity = if rigid { None } else { Some(Elasticity::new(mesh.clone(), &fixed_nodes)?) };
        if let Some(el) = &elasticity {
            // Factorise the nominal ν now so the first step is not the slow one.
            el.solve_free_in_place(config.nominal.poisson_ratio, &mut vec![0.0; el.n_free()])?;
        }
        let locate = |p: Vec2| match mesh.locate(p) {
            Some((t, w)) => MaterialPoint { pos: p, element: t as u32, weights: w },
            None => MaterialPoint { pos: p, element: u32::MAX, weights: [0.0; 3] },
        };
        if !locate(nd.entry).inside() {
            return Err(invalid("needle.entry", "is not on the tissue mesh"));
        }
        let target_center = locate(config.target.center());
        let mut words: Vec<u64> = vec![rigid as u64, mesh.nodes.len() as u64, mesh.triangles.len() as u64];
        words.extend(mesh.nodes.iter().flat_map(|p| [p[0].to_bits(), p[1].to_bits()]));
        words.extend(fixed_nodes.iter().map(|&i| i as u64));
        words.extend(config.nominal.to_array().map(f64::to_bits));
        words.extend([nd.entry[0], nd.entry[1], nd.heading, nd.max_curvature, nd.insertion_min, nd.insertion_max, nd.kernel_radius].map(f64::to_bits));
        for o in &config.obstacles {
            words.extend(o.vertices().iter().flat_map(|p| [p[0].to_bits(), p[1].to_bits()]));
        }
        words.extend(config.target.center().map(f64::to_bits));
        let id = fnv(words);
        let quad_spacing = 0.5 * mesh.mean_edge();
        let max_circumradius = mesh
            .triangles
            .iter()
            .zip(&mesh.centroids)
            .flat_map(|(tri, c)| tri.map(|v| norm(sub(mesh.nodes[v], *c))))
            .fold(0.0, f64::max);
        Ok(Self { config, mesh, elasticity, fixed_nodes, id, target_center, quad_spacing, max_circumradius })
    }

    pub fn config(&self) -> &SceneConfig {
        &self.config
    }

    pub fn mesh(&self) -> &Arc<Mesh> {
        &self.mesh
    }

    pub fn fixed_nodes(&self) -> &[usize] {
        &self.fixed_nodes
    }

    pub fn is_rigid(&self) -> bool {
        self.elasticity.is_none()
    }

    pub fn id(&self) -> u64 {
        self.id
    }

    pub fn elasticity(&self) -> Option<&Elasticity> {
        self.elasticity.as_ref()
    }

    /// Locates a material point.
    pub fn material_point(&self, p: Vec2) -> MaterialPoint {
        match self.mesh.locate(p) {
            Some((t, w)) => MaterialPoint { pos: p, element: t as u32, weights: w },
            None => MaterialPoint { pos: p, element: u32::MAX, weights: [0.0; 3] },
        }
    }

    /// The state before insertion: needle tip at the entry, no deformation.
    pub fn initial_state(&self) -> State {
        let entry = self.material_point(self.config.needle.entry);
        State {
            sim_id: self.id,
            displacements: Arc::new(if self.is_rigid() { Vec::new() } else { vec![0.0; 2 * self.mesh.nodes.len()] }),
            shaft: vec![entry],
            cuts: Vec::new(),
            heading: self.config.needle.heading,
            inserted_length: 0.0,
            stage: 0,
            collided: false,
            collision: None,
            exited: false,
            reached: self.config.target.contains(entry.pos),
        }
    }

    /// Rejects a state made by another simulator (another mesh, scene or mode).
    pub fn check_state(&self, y: &State) -> Result<()> {
        if y.sim_id != self.id {
            return Err(invalid("state", "was made by a different simulator (scene, mesh or rigid mode differ)"));
        }
        Ok(())
    }

    /// U(P) at a material point (zero in rigid mode). Outside the tissue U is extended by its value
    /// at the nearest point of the boundary: a tip that starts a little outside the entry must
    /// see the same dragged tissue as one a little inside (with U = 0 outside, the first cut's
    /// world length included the tissue's whole translation and the needle stalled a stage).
    pub fn displacement_at(&self, u: &[f64], p: &MaterialPoint) -> Vec2 {
        if u.is_empty() {
            return [0.0, 0.0];
        }
        let (element, weights) = if p.inside() { (p.element as usize, p.weights) } else { self.mesh.nearest(p.pos) };
        let tri = self.mesh.triangles[element];
        let mut d = [0.0, 0.0];
        for k in 0..3 {
            d[0] += weights[k] * u[2 * tri[k]];
            d[1] += weights[k] * u[2 * tri[k] + 1];
        }
        d
    }

    /// φ(P) = P + U(P), the world position of a material point.
    pub fn world(&self, u: &[f64], p: &MaterialPoint) -> Vec2 {
        let d = self.displacement_at(u, p);
        [p.pos[0] + d[0], p.pos[1] + d[1]]
    }

    /// World length of the shaft φ(P_0) … φ(P_k) under the state's U (DESIGN §4 step 2): each
    /// cut's material arc length times the stretch of its chord. The needle outside the tissue is
    /// not counted: a tissue translated along the shaft leaves the next cut unchanged, a
    /// stretched one shortens it.
    pub fn needle_world_length(&self, y: &State) -> f64 {
        let u = &y.displacements[..];
        let mut len = 0.0;
        let mut prev = self.world(u, &y.shaft[0]);
        for (i, p) in y.shaft[1..].iter().enumerate() {
            let w = self.world(u, p);
            let chord = norm(sub(p.pos, y.shaft[i].pos));
            if chord > 0.0 {
                len += y.cuts[i] * norm(sub(w, prev)) / chord;
            }
            prev = w;
        }
        len
    }

    /// The cutting kernel around `p`: for each triangle it meets, ∫_e k and ∫_e N_i k over the
    /// triangle, normalised by ∫ k (C² bump of radius r_c, integrated with a 28-point rule per
    /// triangle so the kernel's load and averages hardly depend on the mesh).
    fn kernel(&self, p: &MaterialPoint, near: &mut Vec<usize>, out: &mut Vec<KernelEntry>) {
        out.clear();
        let rc = self.config.needle.kernel_radius;
        self.mesh.triangles_near(p.pos, rc + self.max_circumradius, near);
        let mut total = 0.0;
        for &t in near.iter() {
            let v = self.mesh.triangles[t].map(|i| self.mesh.nodes[i]);
            let mut e = KernelEntry { element: t, weight: 0.0, nodal: [0.0; 3] };
            for &(b, w) in KERNEL_RULE.iter() {
                let x = [b[0] * v[0][0] + b[1] * v[1][0] + b[2] * v[2][0], b[0] * v[0][1] + b[1] * v[1][1] + b[2] * v[2][1]];
                let k = w * bump(((x[0] - p.pos[0]).powi(2) + (x[1] - p.pos[1]).powi(2)) / (rc * rc));
                e.weight += k;
                for i in 0..3 {
                    e.nodal[i] += k * b[i];
                }
            }
            e.weight *= self.mesh.areas[t];
            e.nodal.iter_mut().for_each(|x| *x *= self.mesh.areas[t]);
            if e.weight > 0.0 {
                total += e.weight;
                out.push(e);
            }
        }
        if total == 0.0 {
            if p.inside() {
                out.push(KernelEntry { element: p.element as usize, weight: 1.0, nodal: p.weights });
            }
            return;
        }
        for e in out.iter_mut() {
            e.weight /= total;
            e.nodal.iter_mut().for_each(|x| *x /= total);
        }
    }

    /// F̄, the deformation gradient I + ∇U averaged over the kernel around `p`.
    pub fn mean_deformation_gradient(&self, u: &[f64], p: &MaterialPoint) -> [[f64; 2]; 2] {
        let mut f = [[1.0, 0.0], [0.0, 1.0]];
        if u.is_empty() {
            return f;
        }
        let (mut near, mut ws) = (Vec::new(), Vec::new());
        self.kernel(p, &mut near, &mut ws);
        for e in &ws {
            let g = displacement_gradient(&self.mesh, e.element, u);
            for r in 0..2 {
                for c in 0..2 {
                    f[r][c] += e.weight * g[r][c];
                }
            }
        }
        f
    }

    /// World heading of the channel at material point `p` with material heading `theta`: the
    /// direction of F̄τ, unwrapped next to `theta`.
    pub fn world_heading(&self, u: &[f64], p: &MaterialPoint, theta: f64) -> f64 {
        let f = self.mean_deformation_gradient(u, p);
        let tau = [theta.cos(), theta.sin()];
        let ft = [f[0][0] * tau[0] + f[0][1] * tau[1], f[1][0] * tau[0] + f[1][1] * tau[1]];
        theta + (tau[0] * ft[1] - tau[1] * ft[0]).atan2(tau[0] * ft[0] + tau[1] * ft[1])
    }

    /// Adds a point force (N/mm) at a material point to the free-dof load vector (scaled by 1/E).
    fn add_point_load(&self, rhs: &mut [f64], free: &[usize], p: &MaterialPoint, force: Vec2, scale: f64) {
        if !p.inside() {
            return;
        }
        let tri = self.mesh.triangles[p.element as usize];
        for k in 0..3 {
            for c in 0..2 {
                let i = free[2 * tri[k] + c];
                if i != usize::MAX {
                    rhs[i] += scale * p.weights[k] * force[c];
                }
            }
        }
    }

    /// Adds the cutting force F_c along the world heading at tip `p`, spread over the kernel as
    /// a consistent body load (nodal shares ∫ N_i k / ∫ k).
    fn add_cutting_load(&self, rhs: &mut [f64], free: &[usize], u: &[f64], p: &MaterialPoint, theta: f64, fc: f64, scale: f64) {
        if !p.inside() || fc == 0.0 {
            return;
        }
        let hw = self.world_heading(u, p, theta);
        let force = [fc * hw.cos(), fc * hw.sin()];
        let (mut near, mut ws) = (Vec::new(), Vec::new());
        self.kernel(p, &mut near, &mut ws);
        for e in &ws {
            for (k, &v) in self.mesh.triangles[e.element].iter().enumerate() {
                for c in 0..2 {
                    let i = free[2 * v + c];
                    if i != usize::MAX {
                        rhs[i] += scale * e.nodal[k] * force[c];
                    }
                }
            }
        }
    }

    /// Adds the friction of shaft segment (a, b): μ_f per unit world length along the segment's
    /// world direction, a line load integrated with 2-point Gauss rules on sub-intervals.
    fn add_friction_load(&self, rhs: &mut [f64], free: &[usize], u: &[f64], a: &MaterialPoint, b: &MaterialPoint, mu: f64, scale: f64) {
        let chord = sub(self.world(u, b), self.world(u, a));
        if mu == 0.0 || norm(chord) == 0.0 {
            return;
        }
        let total = [mu * chord[0], mu * chord[1]];
        let m = ((norm(sub(b.pos, a.pos)) / self.quad_spacing).ceil() as usize).max(1);
        for j in 0..m {
            for (x, w) in GAUSS_2 {
                let s = (j as f64 + x) / m as f64;
                let q = self.material_point([a.pos[0] + s * (b.pos[0] - a.pos[0]), a.pos[1] + s * (b.pos[1] - a.pos[1])]);
                let f = w / m as f64;
                self.add_point_load(rhs, free, &q, [f * total[0], f * total[1]], scale);
            }
        }
    }

    /// Material length of the arc from `tip` (heading `theta`, curvature `kappa`) whose world
    /// length under `u` (chord stretch times arc length, as in `needle_world_length`) is
    /// `cut_world`, by fixed-point iteration from `guess`.
    fn material_cut(&self, u: &[f64], tip: &MaterialPoint, theta: f64, kappa: f64, cut_world: f64, guess: f64) -> f64 {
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

    /// U + K̂(ν)⁻¹ rhs, with `rhs` the load increment over the free dofs already scaled by 1/E.
    fn add_increment(el: &Elasticity, u: &[f64], mut rhs: Vec<f64>, nu: f64) -> Result<Vec<f64>> {
        el.solve_free_in_place(nu, &mut rhs)?;
        let mut new_u = u.to_vec();
        for (g, &i) in el.free_index().iter().enumerate() {
            if i != usize::MAX {
                new_u[g] += rhs[i];
            }
        }
        Ok(new_u)
    }

    /// Clamps a control to its bounds: δ ∈ [δ_min, δ_max], c ∈ [−1, 1].
    pub fn clamp_control(&self, u: [f64; 2]) -> ([f64; 2], bool) {
        let nd = &self.config.needle;
        let c = [u[0].clamp(nd.insertion_min, nd.insertion_max), u[1].clamp(-1.0, 1.0)];
        (c, c != u)
    }

    /// One stage y_{t+1} = g[y_t, u_t, s] (DESIGN §4, steps 1–6); controls are clamped to their
    /// bounds.
    pub fn step(&self, y: &State, u: [f64; 2], s: &Parameters) -> Result<(State, StepInfo)> {
        self.step_with(y, u, s, true)
    }

    /// The step without clamping: finite differences need the model on both sides of a bound.
    pub fn step_unclamped(&self, y: &State, u: [f64; 2], s: &Parameters) -> Result<(State, StepInfo)> {
        self.step_with(y, u, s, false)
    }

    fn step_with(&self, y: &State, u: [f64; 2], s: &Parameters, clamp: bool) -> Result<(State, StepInfo)> {
        self.check_state(y)?;
        check_finite("u", &u)?;
        s.validate()?;
        let (u, clamped) = if clamp { self.clamp_control(u) } else { (u, false) };
        if !(u[0] > 0.0) {
            return Err(invalid("u", format!("insertion length must be > 0, got {}", u[0])));
        }
        let nd = &self.config.needle;
        // 1. Actual actuation.
        let delta = u[0] * (1.0 + s.insertion_error);
        let kappa = u[1] * nd.max_curvature + s.curvature_error;
        let length = y.inserted_length + delta;
        // 2. Inextensible needle: what the shaft does not already take up is cut. Its material
        //    length is first estimated with the stretch |F̄τ| at the tip (DESIGN §4), then refined
        //    until the new segment's own world length under U_t is exactly that: the kernel average
        //    mixes the stretched tissue behind the tip with the compressed tissue ahead, and the
        //    estimate alone left an error of ~5% of δ per stage that made the response less smooth
        //    and less linear in the parameters.
        let disp = &y.displacements[..];
        let tip = *y.tip();
        let cut_world = (length - self.needle_world_length(y)).max(0.0);
        let f = self.mean_deformation_gradient(disp, &tip);
        let tau = [y.heading.cos(), y.heading.sin()];
        let stretch = norm([f[0][0] * tau[0] + f[0][1] * tau[1], f[1][0] * tau[0] + f[1][1] * tau[1]]);
        let cut = self.material_cut(disp, &tip, y.heading, kappa, cut_world, cut_world / stretch);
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
        };
        next.shaft.extend_from_slice(&y.shaft);
        next.shaft.push(new_tip);
        next.cuts.extend_from_slice(&y.cuts);
        next.cuts.push(cut);
        if let Some(i) = self.config.obstacles.iter().position(|o| o.intersects_segment(tip.pos, p_new)) {
            next.collided = true;
            next.collision.get_or_insert((i, y.stage));
        }
        // 5–6. Incremental solve: only the new segment's friction and the moved cutting force
        //      differ between f(shaft_{t+1}, U_t) and f(shaft_t, U_t).
        if let Some(el) = &self.elasticity {
            let free = el.free_index();
            let mut rhs = vec![0.0; el.n_free()];
            let scale = 1.0 / s.youngs_modulus;
            self.add_friction_load(&mut rhs, free, disp, &tip, &new_tip, s.friction, scale);
            self.add_cutting_load(&mut rhs, free, disp, &new_tip, heading, s.cutting_force, scale);
            if y.shaft.len() > 1 {
                // The tip at the entry surface (nothing inserted yet) carries no cutting load.
                self.add_cutting_load(&mut rhs, free, disp, &tip, y.heading, s.cutting_force, -scale);
            }
            next.displacements = Arc::new(Self::add_increment(el, disp, rhs, s.poisson_ratio)?);
        }
        Ok((next, StepInfo { control: u, clamped }))
    }

    /// Runs a control sequence; returns the states after each stage (not the start state).
    pub fn rollout(&self, y: &State, controls: &[[f64; 2]], s: &Parameters) -> Result<(Vec<State>, Vec<StepInfo>)> {
        let mut states = Vec::with_capacity(controls.len());
        let mut infos = Vec::with_capacity(controls.len());
        let mut cur = y.clone();
        for &u in controls {
            let (next, info) = self.step(&cur, u, s)?;
            states.push(next.clone());
            infos.push(info);
            cur = next;
        }
        Ok((states, infos))
    }

    /// Static displacements (2n) of the tissue under nodal forces (2n, N/mm) with the cached
    /// factorisation: one pre-factored sparse solve, the floor a step is measured against.
    pub fn static_displacements(&self, forces: &[f64], s: &Parameters) -> Result<Vec<f64>> {
        match &self.elasticity {
            Some(el) => el.solve(s.youngs_modulus, s.poisson_ratio, forces),
            None => Err(invalid("simulator", "rigid mode has no elasticity")),
        }
    }

    /// Batched expansion for planners: one step from `y` for each candidate control, in
    /// parallel (rayon). Each candidate is computed exactly as `step` would, so the result does
    /// not depend on the thread count.
    pub fn expand(&self, y: &State, controls: &[[f64; 2]], s: &Parameters) -> Result<Vec<(State, StepInfo)>> {
        use rayon::prelude::*;
        controls.par_iter().map(|&u| self.step(y, u, s)).collect()
    }

    /// The state `y` with its reduced state replaced by `x` = (P_tip, Θ, L), the perturbations of
    /// DESIGN §5: the tip's material point moves, Θ turns τ, L changes L.
    ///
    /// What the next cut sees is the slack W − L between the shaft's world length and L. A real
    /// step leaves no slack in rigid tissue (W = L after each cut) and only the deformation
    /// increment's in deforming tissue, so a perturbation keeps the slack as it was: moving the
    /// tip re-scales the last cut so W is unchanged, and a change of L lengthens the last cut by
    /// as much in the world. Perturbations then stay of the kind the dynamics produce, and the
    /// product of one-step Jacobians follows the simulator (putting the tangential part of a tip
    /// move into the slack instead is not preserved by the dynamics, because the tangent turns by
    /// κℓ every stage: Π A then drifts by ~50% over 17 stages).
    pub fn with_reduced(&self, y: &State, x: [f64; 4]) -> Result<State> {
        self.with_reduced_at(y, x, &self.config.nominal)
    }

    /// [`with_reduced`](Self::with_reduced) in tissue with parameters `s`. In deforming tissue the
    /// displacement field follows the tip: the loads of the moved tip replace the old ones (the
    /// incremental solve of a step), so the tip does not sit off the dent its own cutting force
    /// makes, a state no step produces.
    pub fn with_reduced_at(&self, y: &State, x: [f64; 4], s: &Parameters) -> Result<State> {
        self.check_state(y)?;
        check_finite("x", &x)?;
        s.validate()?;
        let mut z = y.clone();
        let k = z.shaft.len() - 1;
        let moved = self.material_point([x[0], x[1]]);
        let slack = self.needle_world_length(y) - y.inserted_length;
        if let (Some(el), true) = (&self.elasticity, k > 0) {
            let free = el.free_index();
            let u = &y.displacements[..];
            let mut rhs = vec![0.0; el.n_free()];
            let scale = 1.0 / s.youngs_modulus;
            let prev = y.shaft[k - 1];
            self.add_friction_load(&mut rhs, free, u, &prev, &moved, s.friction, scale);
            self.add_friction_load(&mut rhs, free, u, &prev, &y.shaft[k], s.friction, -scale);
            self.add_cutting_load(&mut rhs, free, u, &moved, x[2], s.cutting_force, scale);
            self.add_cutting_load(&mut rhs, free, u, &y.shaft[k], y.heading, s.cutting_force, -scale);
            z.displacements = Arc::new(Self::add_increment(el, u, rhs, s.poisson_ratio)?);
        }
        z.shaft[k] = moved;
        z.heading = x[2];
        z.inserted_length = x[3];
        if k > 0 {
            // Re-scale the last cut so the slack W − L is what it was.
            let u = &z.displacements[..];
            let prev = z.shaft[k - 1];
            let chord = norm(sub(moved.pos, prev.pos));
            let others = self.needle_world_length(&z) - if chord > 0.0 { z.cuts[k - 1] * norm(sub(self.world(u, &moved), self.world(u, &prev))) / chord } else { 0.0 };
            let stretch = if chord > 0.0 { norm(sub(self.world(u, &moved), self.world(u, &prev))) / chord } else { 1.0 };
            z.cuts[k - 1] = (x[3] + slack - others) / stretch;
        }
        Ok(z)
    }

    /// Reduced state x = (P_tip, Θ, L) in the tissue frame (DESIGN §4).
    pub fn reduced(&self, y: &State) -> [f64; 4] {
        let p = y.tip().pos;
        [p[0], p[1], y.heading, y.inserted_length]
    }

    /// World tip pose (φ(P_tip), heading of F̄τ).
    pub fn tip_pose(&self, y: &State) -> [f64; 3] {
        let tip = y.tip();
        let w = self.world(&y.displacements, tip);
        [w[0], w[1], self.world_heading(&y.displacements, tip, y.heading)]
    }

    /// Noise-free observation: tissue sensor (P_tip, 2 values) or world sensor (φ(P_tip) and
    /// φ(target centre), 4 values).
    pub fn observe(&self, y: &State, world: bool) -> Vec<f64> {
        let tip = y.tip();
        if !world {
            return tip.pos.to_vec();
        }
        let a = self.world(&y.displacements, tip);
        let b = self.world(&y.displacements, &self.target_center);
        vec![a[0], a[1], b[0], b[1]]
    }

    /// World positions of all nodes.
    pub fn deformed_nodes(&self, y: &State) -> Vec<Vec2> {
        let u = &y.displacements;
        self.mesh
            .nodes
            .iter()
            .enumerate()
            .map(|(i, p)| if u.is_empty() { *p } else { [p[0] + u[2 * i], p[1] + u[2 * i + 1]] })
            .collect()
    }
}

const STATE_FORMAT: u64 = 1;

impl State {
    /// Little-endian binary encoding (for pickling); `from_bytes` reads it back exactly.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut w: Vec<u64> = vec![STATE_FORMAT, self.sim_id, self.stage as u64, self.heading.to_bits(), self.inserted_length.to_bits()];
        let flags = self.collided as u64 | (self.exited as u64) << 1 | (self.reached as u64) << 2 | (self.collision.is_some() as u64) << 3;
        let (ci, cs) = self.collision.unwrap_or((0, 0));
        w.extend([flags, ci as u64, cs as u64, self.displacements.len() as u64, self.shaft.len() as u64]);
        w.extend(self.displacements.iter().map(|x| x.to_bits()));
        for p in &self.shaft {
            w.extend([p.pos[0].to_bits(), p.pos[1].to_bits(), p.element as u64]);
            w.extend(p.weights.map(f64::to_bits));
        }
        w.extend(self.cuts.iter().map(|x| x.to_bits()));
        w.iter().flat_map(|x| x.to_le_bytes()).collect()
    }

    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        let bad = || invalid("state", "not an encoded needle state");
        if bytes.len() % 8 != 0 {
            return Err(bad());
        }
        let w: Vec<u64> = bytes.chunks_exact(8).map(|c| u64::from_le_bytes(c.try_into().unwrap())).collect();
        if w.len() < 10 || w[0] != STATE_FORMAT {
            return Err(bad());
        }
        let (nu, ns) = (w[8] as usize, w[9] as usize);
        if ns == 0 || w.len() != 10 + nu + 6 * ns + (ns - 1) {
            return Err(bad());
        }
        let f = |x: u64| f64::from_bits(x);
        let mut shaft = Vec::with_capacity(ns);
        for i in 0..ns {
            let b = &w[10 + nu + 6 * i..10 + nu + 6 * i + 6];
            shaft.push(MaterialPoint { pos: [f(b[0]), f(b[1])], element: b[2] as u32, weights: [f(b[3]), f(b[4]), f(b[5])] });
        }
        Ok(State {
            sim_id: w[1],
            displacements: Arc::new(w[10..10 + nu].iter().map(|&x| f(x)).collect()),
            shaft,
            cuts: w[10 + nu + 6 * ns..].iter().map(|&x| f(x)).collect(),
            heading: f(w[3]),
            inserted_length: f(w[4]),
            stage: w[2] as usize,
            collided: w[5] & 1 != 0,
            exited: w[5] & 2 != 0,
            reached: w[5] & 4 != 0,
            collision: if w[5] & 8 != 0 { Some((w[6] as usize, w[7] as usize)) } else { None },
        })
    }
}
