//! The full simulator state y (model §4), what a user reads of it, and its binary codec.

use crate::error::{invalid, CoreError, Result};
use crate::mesh::{Mesh, Vec2};
use crate::scene::fnv_bytes;
use std::sync::Arc;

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
    /// `p` located in `mesh` (outside the tissue: no element).
    pub fn locate(mesh: &Mesh, p: Vec2) -> Self {
        match mesh.locate(p) {
            Some((t, w)) => MaterialPoint {
                pos: p,
                element: t as u32,
                weights: w,
            },
            None => MaterialPoint {
                pos: p,
                element: u32::MAX,
                weights: [0.0; 3],
            },
        }
    }

    pub fn inside(&self) -> bool {
        self.element != u32::MAX
    }
}

/// Full simulator state y (model §4). Cheap to clone: the displacement field is shared.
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
    /// Set on a planner's state whose field is exact only on a growing band (model §11): the core
    /// steps it only on that band and rebuilds the full field (one solve) for anything else.
    pub partial: Option<Arc<Partial>>,
}

/// How a planner's state on a growing band ([`crate::growing::GrowingBand`]) holds its field:
/// `displacements` is exact on the band dofs `exact`, and U = base + K̂(ν)⁻¹ load everywhere.
#[derive(Debug, Clone, PartialEq)]
pub struct Partial {
    /// The growing band the state was made on.
    pub band: u64,
    pub poisson_ratio: f64,
    /// Band indices exact in the state's `displacements` once `pending` is added there, sorted:
    /// the dofs near its parent's tip and those its shaft's points read.
    pub exact: Arc<Vec<u32>>,
    /// The last step's load increment (band index, value) whose ΔU on `exact` is not yet in
    /// `displacements`: a child is brought up to date only when it is expanded.
    pub pending: Vec<(u32, f64)>,
    /// A field exact everywhere that the trajectory started from.
    pub base: Arc<Vec<f64>>,
    /// The cumulative load since `base` over the free dofs (scaled by 1/E), as (free dof, value)
    /// sorted by dof.
    pub load: Vec<(u32, f64)>,
}

impl Partial {
    /// The cumulative load over all `n_free` free dofs (the full field is base + K̂⁻¹ of it).
    pub fn dense_load(&self, n_free: usize) -> Vec<f64> {
        let mut load = vec![0.0; n_free];
        for &(j, v) in &self.load {
            load[j as usize] = v;
        }
        load
    }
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

/// How a state stands against the task (model §7). The one success rule of the project: planner,
/// refinement and Monte Carlo all read it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Outcome {
    /// Some cut entered an obstacle.
    pub collided: bool,
    /// (obstacle, stage) of the first collision.
    pub collision: Option<(usize, usize)>,
    /// Some cut left the tissue.
    pub exited: bool,
    /// The tip lies in the target now.
    pub in_target: bool,
    /// The tip ended some stage in the target (sticky).
    pub reached: bool,
}

impl Outcome {
    /// Success: no collision, never out of the tissue, the final tip in the target.
    pub fn success(&self) -> bool {
        self.in_target && !self.collided && !self.exited
    }
}

/// A state with what a user reads of it, computed once when it is made: the step that made it,
/// the world pose of the shaft and tip, and its outcome. This is what the bindings hand out and
/// what pickles.
#[derive(Debug, Clone, PartialEq)]
pub struct Snapshot {
    pub state: State,
    /// The control the step that made this state applied, or None (an initial or perturbed state).
    pub step: Option<StepInfo>,
    /// Mesh nodes (the displacement field's size even in rigid mode, where U is not stored).
    pub n_nodes: usize,
    /// World tip pose (φ(P_tip), heading of F̄τ).
    pub tip_pose: [f64; 3],
    /// φ(P_0) … φ(P_k).
    pub shaft_world: Vec<Vec2>,
    pub outcome: Outcome,
}

/// Leading bytes of an encoded snapshot, and the codec version after them.
const MAGIC: &[u8; 8] = b"needle\0s";
const VERSION: u64 = 2;
/// Words before the variable-length parts: version, sim id, stage, heading, L, flags, collision
/// obstacle and stage, n_nodes, |U|, shaft points, control δ, c, tip pose (3).
const HEADER_WORDS: usize = 16;

impl Snapshot {
    /// Little-endian encoding with a magic, a version and an FNV-1a checksum over everything: a
    /// corrupted or truncated encoding is rejected, never decoded into another state.
    pub fn encode(&self) -> Vec<u8> {
        debug_assert!(
            self.state.partial.is_none(),
            "a partial state's field is not all there to encode"
        );
        let y = &self.state;
        let flags = y.collided as u64
            | (y.exited as u64) << 1
            | (y.reached as u64) << 2
            | (y.collision.is_some() as u64) << 3
            | (self.step.is_some() as u64) << 4
            | (self.step.is_some_and(|s| s.clamped) as u64) << 5
            | (self.outcome.in_target as u64) << 6;
        let (ci, cs) = y.collision.unwrap_or((0, 0));
        let control = self.step.map_or([0.0; 2], |s| s.control);
        let mut w: Vec<u64> = vec![
            VERSION,
            y.sim_id,
            y.stage as u64,
            y.heading.to_bits(),
            y.inserted_length.to_bits(),
            flags,
            ci as u64,
            cs as u64,
        ];
        w.extend([
            self.n_nodes as u64,
            y.displacements.len() as u64,
            y.shaft.len() as u64,
            control[0].to_bits(),
            control[1].to_bits(),
        ]);
        w.extend(self.tip_pose.map(f64::to_bits));
        debug_assert_eq!(w.len(), HEADER_WORDS);
        w.extend(y.displacements.iter().map(|x| x.to_bits()));
        for p in &y.shaft {
            w.extend([p.pos[0].to_bits(), p.pos[1].to_bits(), p.element as u64]);
            w.extend(p.weights.map(f64::to_bits));
        }
        w.extend(y.cuts.iter().map(|x| x.to_bits()));
        w.extend(
            self.shaft_world
                .iter()
                .flat_map(|p| [p[0].to_bits(), p[1].to_bits()]),
        );
        seal(MAGIC, &w)
    }

    /// Reads what [`encode`](Self::encode) wrote. Every length is checked against the data before
    /// anything is allocated, and the state's own invariants are checked after.
    pub fn decode(bytes: &[u8]) -> Result<Self> {
        let bad = |why: &str| invalid("state", format!("not a valid encoded needle state ({why})"));
        let w = unseal(bytes, MAGIC, HEADER_WORDS, VERSION, bad)?;
        let f = f64::from_bits;
        let (n_nodes, n_u, n_s) = (w[8], w[9], w[10]);
        // 6 words per shaft point, one cut per point after the first, 2 world coordinates each.
        // Per shaft point 6 words, a cut (none for the first) and 2 world coordinates.
        let expected = (n_s.checked_mul(9))
            .and_then(|s| s.checked_add(n_u))
            .and_then(|s| s.checked_add(HEADER_WORDS as u64 - 1));
        if n_s == 0 || expected != Some(w.len() as u64) {
            return Err(bad("lengths do not match the data"));
        }
        let (n_u, n_s) = (n_u as usize, n_s as usize);
        let flags = w[5];
        if flags >> 7 != 0 {
            return Err(bad("unknown flags"));
        }
        let mut at = HEADER_WORDS;
        let displacements: Vec<f64> = w[at..at + n_u].iter().map(|&x| f(x)).collect();
        at += n_u;
        let mut shaft = Vec::with_capacity(n_s);
        for b in w[at..at + 6 * n_s].chunks_exact(6) {
            let element = u32::try_from(b[2]).map_err(|_| bad("element index out of range"))?;
            shaft.push(MaterialPoint {
                pos: [f(b[0]), f(b[1])],
                element,
                weights: [f(b[3]), f(b[4]), f(b[5])],
            });
        }
        at += 6 * n_s;
        let cuts: Vec<f64> = w[at..at + n_s - 1].iter().map(|&x| f(x)).collect();
        at += n_s - 1;
        let shaft_world: Vec<Vec2> = w[at..].chunks_exact(2).map(|c| [f(c[0]), f(c[1])]).collect();
        let step = (flags & 16 != 0).then(|| StepInfo {
            control: [f(w[11]), f(w[12])],
            clamped: flags & 32 != 0,
        });
        let state = State {
            sim_id: w[1],
            displacements: Arc::new(displacements),
            shaft,
            cuts,
            heading: f(w[3]),
            inserted_length: f(w[4]),
            stage: usize::try_from(w[2]).map_err(|_| bad("stage out of range"))?,
            collided: flags & 1 != 0,
            exited: flags & 2 != 0,
            reached: flags & 4 != 0,
            collision: (flags & 8 != 0).then_some((w[6] as usize, w[7] as usize)),
            partial: None,
        };
        let n_nodes = usize::try_from(n_nodes).map_err(|_| bad("node count out of range"))?;
        if !(n_u == 0 || n_u == 2 * n_nodes) {
            return Err(bad("displacement field does not match the node count"));
        }
        state.check_invariants()?;
        let outcome = Outcome {
            collided: state.collided,
            collision: state.collision,
            exited: state.exited,
            in_target: flags & 64 != 0,
            reached: state.reached,
        };
        Ok(Self {
            state,
            step,
            n_nodes,
            tip_pose: [f(w[13]), f(w[14]), f(w[15])],
            shaft_world,
            outcome,
        })
    }
}

/// `magic` ‖ `words` (little-endian) ‖ an FNV-1a checksum over both: a corrupted or truncated
/// encoding is rejected, never decoded into another state.
pub(crate) fn seal(magic: &[u8; 8], words: &[u64]) -> Vec<u8> {
    let mut bytes = magic.to_vec();
    bytes.extend(words.iter().flat_map(|x| x.to_le_bytes()));
    let sum = fnv_bytes(bytes.iter().copied());
    bytes.extend(sum.to_le_bytes());
    bytes
}

/// The words of what [`seal`] wrote, once its magic, length, checksum and version (the first
/// word) are checked; `bad` makes the error.
pub(crate) fn unseal(
    bytes: &[u8],
    magic: &[u8; 8],
    header_words: usize,
    version: u64,
    bad: impl Fn(&str) -> CoreError,
) -> Result<Vec<u64>> {
    if bytes.len() < magic.len() + 8 * (header_words + 1)
        || &bytes[..magic.len()] != magic
        || !bytes.len().is_multiple_of(8)
    {
        return Err(bad("wrong length or magic"));
    }
    let (body, sum) = bytes.split_at(bytes.len() - 8);
    if fnv_bytes(body.iter().copied()) != u64::from_le_bytes(sum.try_into().expect("8 bytes")) {
        return Err(bad("checksum mismatch: the data is corrupted"));
    }
    let w: Vec<u64> = body[magic.len()..]
        .chunks_exact(8)
        .map(|c| u64::from_le_bytes(c.try_into().expect("8 bytes")))
        .collect();
    if w[0] != version {
        return Err(bad(&format!("codec version {} is not {version}", w[0])));
    }
    Ok(w)
}

impl State {
    /// What every state satisfies whatever made it: one cut per stage, finite numbers. Checked
    /// on decoding; the simulator checks the indices against its mesh on first use.
    pub fn check_invariants(&self) -> Result<()> {
        let bad = |why: &str| Err(invalid("state", format!("inconsistent state ({why})")));
        if self.shaft.is_empty() || self.cuts.len() + 1 != self.shaft.len() || self.stage != self.cuts.len() {
            return bad("shaft, cuts and stage do not agree");
        }
        let finite = |v: f64| v.is_finite();
        if !(finite(self.heading) && finite(self.inserted_length)) {
            return bad("heading or inserted length not finite");
        }
        if !self.displacements.iter().all(|&v| finite(v)) || !self.cuts.iter().all(|&v| finite(v)) {
            return bad("non-finite displacement or cut");
        }
        if !self
            .shaft
            .iter()
            .all(|p| p.pos.iter().chain(&p.weights).all(|&v| finite(v)))
        {
            return bad("non-finite shaft point");
        }
        if self.collided != self.collision.is_some() {
            return bad("collision flag without its record");
        }
        Ok(())
    }
}
