//! Sparse QP of the lower layer (paper §V, eqs. 5–14) and its Clarabel workspace.
//!
//! Decision vector, per predicted interval i = 0 … N−1, the block
//! z_i = [U_i (4) | X_i (4) | v_i (2) | p_i (2)]: the input increments U = [Δa_x, Δf_x, Δa_y, Δf_y],
//! the inputs after the increment X = [a_x, f_x, a_y, f_y] (held over the interval), the velocity
//! held over the interval and the position at its end; optionally followed by L1 slacks.
//! The LTV model (5)–(7) enters as equality rows:
//!
//! * X_i = X_{i−1} + U_i                       (input part of (5)),
//! * v_i = v_{i−1} + B_i U_i                   (eq. 4, B_i re-linearized at the predicted X_{i−1}),
//! * p_i = p_{i−1} + T_h v_i                   (eq. 3),
//!
//! with X_{−1}, v_{−1} = F^d(X_{−1}) and p_{−1} = p_0 the current state. Stacking them is exactly
//! the prediction (9); keeping them as constraints (instead of condensing) makes P block
//! diagonal and the KKT system banded, so a solve costs O(N) instead of the dense O(N³).
//!
//! Cost (12): Σ_i w_1 (p_x,i − p_s,x,i)² + w_2 (p_y,i − p_s,y,i)² + w_3 (n̄_i·v_i − V_d)² plus a small
//! Tikhonov term on U, where n̄_i = v̄_i/‖v̄_i‖ is the unit predicted velocity (first-order
//! expansion of ‖v‖ about v̄: ‖v‖ ≈ n̄·v). Inequalities: (13) on U, (14) on X, and one tangent
//! half-plane n·(p − c) ≥ r per obstacle and constraint point inside each interval (a convex
//! inner approximation of ρ ≥ r).
//!
//! The sparsity pattern depends only on (N, obstacle count, points per interval, soft or not),
//! so the solver is set up once and then updated in place with new values.
//!
//! The solver sits behind [`QpBackend`] (set up, update, solve, export) with its own
//! [`QpStatus`]; implementations live in `qp/` — [`clarabel::ClarabelBackend`] is the one used.
//! *Invariants:* nothing outside `qp/clarabel.rs` names a Clarabel type; a backend receives the
//! same CSC pattern at every update (structural zeros kept), and a solution with a non-finite
//! entry is reported as [`QpStatus::NumericalError`] whatever the backend said.

pub mod clarabel;

use super::MpcError;
use crate::geometry::path::Vec2;

/// b offset that makes an inactive clearance row non-binding [µm].
const INACTIVE_ROW_OFFSET_UM: f64 = 1e4;
/// Variables per predicted interval.
const BLOCK: usize = 12;
const OFF_U: usize = 0;
const OFF_X: usize = 4;
const OFF_V: usize = 8;
const OFF_P: usize = 10;

/// Outcome of a backend's solve (names as Clarabel's `SolverStatus`, so logged details read
/// the same whatever the backend).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum QpStatus {
    /// The solver has not run to an outcome.
    Unsolved,
    Solved,
    /// Solved to reduced accuracy.
    AlmostSolved,
    PrimalInfeasible,
    DualInfeasible,
    AlmostPrimalInfeasible,
    AlmostDualInfeasible,
    MaxIterations,
    MaxTime,
    NumericalError,
    InsufficientProgress,
    /// Stopped by a solver callback (none is installed by nanompc).
    CallbackTerminated,
}

impl QpStatus {
    /// Solved, to full or reduced accuracy.
    pub fn is_solved(self) -> bool {
        matches!(self, QpStatus::Solved | QpStatus::AlmostSolved)
    }
}

/// Solver settings common to every backend.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QpSettings {
    pub max_iter: u32,
    /// Absolute and relative gap and feasibility tolerance.
    pub tol: f64,
    pub iterative_refinement: bool,
}

/// A compressed-sparse-column matrix borrowed from the workspace.
#[derive(Debug, Clone, Copy)]
pub struct Csc<'a> {
    pub colptr: &'a [usize],
    pub rowval: &'a [usize],
    pub nzval: &'a [f64],
}

/// minimize ½ zᵀPz + qᵀz subject to A z + s = b, s ∈ {0}^n_eq × ℝ₊^(m − n_eq); P is the upper
/// triangle, n variables, m rows (the equality rows first).
#[derive(Debug, Clone, Copy)]
pub struct SparseQp<'a> {
    pub n: usize,
    pub m: usize,
    pub n_eq: usize,
    pub p: Csc<'a>,
    pub q: &'a [f64],
    pub a: Csc<'a>,
    pub b: &'a [f64],
}

/// What a backend reports after a solve; the primal solution is in [`QpBackend::solution`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BackendSolve {
    pub status: QpStatus,
    pub iterations: u32,
}

/// A sparse convex QP solver that is set up once per sparsity pattern and then updated.
pub trait QpBackend: Send {
    /// Short name for logs and benchmarks.
    fn name(&self) -> &'static str;
    /// Builds the solver for this pattern and these values.
    fn setup(&mut self, qp: &SparseQp<'_>) -> Result<(), MpcError>;
    /// Replaces every value, same pattern as at `setup` (P, A: their `nzval`).
    fn update(&mut self, p_nz: &[f64], q: &[f64], a_nz: &[f64], b: &[f64]) -> Result<(), MpcError>;
    /// Solves the current data.
    fn solve(&mut self) -> Result<BackendSolve, MpcError>;
    /// Primal solution z of the last solve (n values; empty before the first).
    fn solution(&self) -> &[f64];
    /// Writes the current problem in the backend's own file format.
    fn export(&self, path: &std::path::Path) -> Result<(), MpcError> {
        Err(MpcError::Export(format!(
            "the {} backend cannot export {}",
            self.name(),
            path.display()
        )))
    }
}

/// Kind of each inequality row.
#[derive(Debug, Clone, Copy, PartialEq)]
enum RowKind {
    Equality,
    /// ±U ≤ bound (13).
    Increment,
    /// ±X ≤ bound (14).
    Bound,
    /// Clearance half-plane.
    Clearance,
    /// −σ ≤ 0.
    SlackNonneg,
}

/// Per-step linearization and references, filled by the controller before `assemble`.
#[derive(Debug, Clone)]
pub struct QpData {
    pub th_s: f64,
    pub p0_um: Vec2,
    /// v_init = F^d(a_prev, f_prev) per axis [µm/s].
    pub v_init_um_s: Vec2,
    /// [a_x, f_x, a_y, f_y] currently applied.
    pub prev_inputs: [f64; 4],
    /// B_j entries [∂F_x/∂a_x, ∂F_x/∂f_x, ∂F_y/∂a_y, ∂F_y/∂f_y] per step.
    pub b: Vec<[f64; 4]>,
    /// Unit predicted velocity n̄_i per step (speed linearization).
    pub speed_dir: Vec<Vec2>,
    /// Reference points p_s at steps 1..N.
    pub refs_um: Vec<Vec2>,
    /// Clearance rows, index (obstacle·N + step)·M + point: unit normal n, centre c, radius r,
    /// active flag.
    pub clear_n: Vec<Vec2>,
    pub clear_c: Vec<Vec2>,
    pub clear_r_um: Vec<f64>,
    pub clear_active: Vec<bool>,
    /// Bounds per input component c (0: a_x, 1: f_x, 2: a_y, 3: f_y).
    pub inc_max: [f64; 4],
    pub state_min: [f64; 4],
    pub state_max: [f64; 4],
    /// Weights: w_x, w_y, w_speed, r_a, r_f.
    pub w_pos: [f64; 2],
    pub w_speed: f64,
    pub r_amp: f64,
    pub r_freq: f64,
    pub desired_speed_um_s: f64,
    pub slack_penalty: f64,
}

impl QpData {
    pub fn new(n_steps: usize, n_obs: usize, m_pts: usize) -> QpData {
        let nc = n_obs * n_steps * m_pts;
        QpData {
            th_s: 1.0,
            p0_um: [0.0; 2],
            v_init_um_s: [0.0; 2],
            prev_inputs: [0.0; 4],
            b: vec![[0.0; 4]; n_steps],
            speed_dir: vec![[1.0, 0.0]; n_steps],
            refs_um: vec![[0.0; 2]; n_steps],
            clear_n: vec![[1.0, 0.0]; nc],
            clear_c: vec![[0.0; 2]; nc],
            clear_r_um: vec![0.0; nc],
            clear_active: vec![false; nc],
            inc_max: [1.0; 4],
            state_min: [0.0; 4],
            state_max: [1.0; 4],
            w_pos: [1.0; 2],
            w_speed: 1.0,
            r_amp: 1e-3,
            r_freq: 1e-4,
            desired_speed_um_s: 1.0,
            slack_penalty: 1e4,
        }
    }
}

/// Outcome of one solve.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SolveInfo {
    pub status: QpStatus,
    pub iterations: u32,
    /// Wall time of the data update + solve [µs].
    pub solve_us: f64,
}

impl SolveInfo {
    pub fn is_solved(&self) -> bool {
        self.status.is_solved()
    }
}

/// The LTV-MPC QP with a reusable solver backend.
pub struct LtvQp {
    n_steps: usize,
    n_obs: usize,
    m_pts: usize,
    soft: bool,
    nu: usize,
    nz: usize,
    m: usize,
    n_eq: usize,
    kinds: Vec<RowKind>,
    /// Position in `a_nz` of the t-th emitted triplet.
    a_slot: Vec<usize>,
    a_trip_val: Vec<f64>,
    a_colptr: Vec<usize>,
    a_rowval: Vec<usize>,
    a_nz: Vec<f64>,
    p_slot: Vec<usize>,
    p_trip_val: Vec<f64>,
    p_colptr: Vec<usize>,
    p_rowval: Vec<usize>,
    p_nz: Vec<f64>,
    q: Vec<f64>,
    b: Vec<f64>,
    solution: Vec<f64>,
    inputs: Vec<f64>,
    z_buf: Vec<f64>,
    r_buf: Vec<f64>,
    /// Copy of the dynamics data of the last assembly (to expand candidate inputs).
    last: Dyn,
    backend: Box<dyn QpBackend>,
    /// The backend has been set up with the pattern (then only updated).
    set_up: bool,
}

#[derive(Debug, Clone, Default)]
struct Dyn {
    th_s: f64,
    p0: Vec2,
    v_init: Vec2,
    prev: [f64; 4],
    b: Vec<[f64; 4]>,
}

/// Emits the triplets of A (row, col, value) and b in a fixed order; used both to build the
/// pattern (values ignored) and to refill the values.
struct Emit<'a> {
    rows: usize,
    trip: &'a mut dyn FnMut(usize, usize, f64),
    b: &'a mut dyn FnMut(usize, f64, RowKind),
}

impl Emit<'_> {
    fn row(&mut self, rhs: f64, kind: RowKind) -> usize {
        let r = self.rows;
        (self.b)(r, rhs, kind);
        self.rows += 1;
        r
    }
}

fn emit_constraints(
    n: usize,
    n_obs: usize,
    m_pts: usize,
    soft: bool,
    d: Option<&QpData>,
    e: &mut Emit,
) {
    let nu = BLOCK * n;
    let col = |i: usize, off: usize| BLOCK * i + off;
    let th = d.map_or(1.0, |d| d.th_s);
    let bj = |i: usize| d.map_or([1.0; 4], |d| d.b[i]);
    // Equalities (ZeroCone): dynamics of X, v, p.
    for i in 0..n {
        for c in 0..4 {
            let rhs = if i == 0 {
                d.map_or(0.0, |d| d.prev_inputs[c])
            } else {
                0.0
            };
            let r = e.row(rhs, RowKind::Equality);
            (e.trip)(r, col(i, OFF_X + c), 1.0);
            if i > 0 {
                (e.trip)(r, col(i - 1, OFF_X + c), -1.0);
            }
            (e.trip)(r, col(i, OFF_U + c), -1.0);
        }
        for h in 0..2 {
            let rhs = if i == 0 {
                d.map_or(0.0, |d| d.v_init_um_s[h])
            } else {
                0.0
            };
            let r = e.row(rhs, RowKind::Equality);
            (e.trip)(r, col(i, OFF_V + h), 1.0);
            if i > 0 {
                (e.trip)(r, col(i - 1, OFF_V + h), -1.0);
            }
            let b = bj(i);
            (e.trip)(r, col(i, OFF_U + 2 * h), -b[2 * h]);
            (e.trip)(r, col(i, OFF_U + 2 * h + 1), -b[2 * h + 1]);
        }
        for h in 0..2 {
            let rhs = if i == 0 {
                d.map_or(0.0, |d| d.p0_um[h])
            } else {
                0.0
            };
            let r = e.row(rhs, RowKind::Equality);
            (e.trip)(r, col(i, OFF_P + h), 1.0);
            if i > 0 {
                (e.trip)(r, col(i - 1, OFF_P + h), -1.0);
            }
            (e.trip)(r, col(i, OFF_V + h), -th);
        }
    }
    // Inequalities (Nonnegative cone). Slacks of steps ≥ 1 in the soft variant.
    let mut slack = 0usize;
    for i in 0..n {
        for c in 0..4 {
            let lim = d.map_or(1.0, |d| d.inc_max[c]);
            for sgn in [1.0, -1.0] {
                let r = e.row(lim, RowKind::Increment);
                (e.trip)(r, col(i, OFF_U + c), sgn);
                if soft && i >= 1 {
                    (e.trip)(r, nu + slack, -1.0);
                    slack += 1;
                }
            }
            let (lo, hi) = d.map_or((0.0, 1.0), |d| (d.state_min[c], d.state_max[c]));
            for (sgn, rhs) in [(1.0, hi), (-1.0, -lo)] {
                let r = e.row(rhs, RowKind::Bound);
                (e.trip)(r, col(i, OFF_X + c), sgn);
                if soft && i >= 1 {
                    (e.trip)(r, nu + slack, -1.0);
                    slack += 1;
                }
            }
        }
    }
    // Clearance: −n·(p_{i−1} + θ T_h v_i) ≤ −n·c − r  (p_{−1} = p_0 goes to the right side).
    for o in 0..n_obs {
        for i in 0..n {
            for t in 0..m_pts {
                let k = (o * n + i) * m_pts + t;
                let theta = (t + 1) as f64 / m_pts as f64;
                let (nv, rhs) = match d {
                    Some(d) => {
                        let nv = d.clear_n[k];
                        let c = d.clear_c[k];
                        let mut rhs = -(nv[0] * c[0] + nv[1] * c[1]) - d.clear_r_um[k];
                        if i == 0 {
                            rhs += nv[0] * d.p0_um[0] + nv[1] * d.p0_um[1];
                        }
                        if !d.clear_active[k] {
                            rhs += INACTIVE_ROW_OFFSET_UM;
                        }
                        (nv, rhs)
                    }
                    None => ([1.0, 1.0], 0.0),
                };
                let r = e.row(rhs, RowKind::Clearance);
                if i > 0 {
                    for h in 0..2 {
                        (e.trip)(r, col(i - 1, OFF_P + h), -nv[h]);
                    }
                }
                for h in 0..2 {
                    (e.trip)(r, col(i, OFF_V + h), -nv[h] * theta * th);
                }
            }
        }
    }
    for s in 0..slack {
        let r = e.row(0.0, RowKind::SlackNonneg);
        (e.trip)(r, nu + s, -1.0);
    }
}

/// Triplets of the upper triangle of P and q, in a fixed order.
fn emit_cost(
    n: usize,
    nu: usize,
    nz: usize,
    d: Option<&QpData>,
    trip: &mut dyn FnMut(usize, usize, f64),
    q: &mut dyn FnMut(usize, f64),
) {
    let col = |i: usize, off: usize| BLOCK * i + off;
    for i in 0..n {
        for c in 0..4 {
            let r = d.map_or(1.0, |d| if c % 2 == 0 { d.r_amp } else { d.r_freq });
            trip(col(i, OFF_U + c), col(i, OFF_U + c), 2.0 * r);
        }
        // Speed residual n̄·v − V_d (eq. 12, w_3, linearized ‖v‖).
        let (nd, ws, vd) = d.map_or(([1.0, 1.0], 1.0, 1.0), |d| {
            (d.speed_dir[i], d.w_speed, d.desired_speed_um_s)
        });
        let (v0, v1) = (col(i, OFF_V), col(i, OFF_V + 1));
        trip(v0, v0, 2.0 * ws * nd[0] * nd[0]);
        trip(v0, v1, 2.0 * ws * nd[0] * nd[1]);
        trip(v1, v1, 2.0 * ws * nd[1] * nd[1]);
        q(v0, -2.0 * ws * vd * nd[0]);
        q(v1, -2.0 * ws * vd * nd[1]);
        // Position residual p_i − p_s,i (eq. 12, w_1, w_2).
        for h in 0..2 {
            let (w, rf) = d.map_or((1.0, 0.0), |d| (d.w_pos[h], d.refs_um[i][h]));
            let pc = col(i, OFF_P + h);
            trip(pc, pc, 2.0 * w);
            q(pc, -2.0 * w * rf);
        }
    }
    let mu = d.map_or(1.0, |d| d.slack_penalty);
    for c in nu..nz {
        q(c, mu);
    }
}

/// Builds a CSC pattern from triplet coordinates; returns (colptr, rowval, slot per triplet).
fn csc_pattern(ncols: usize, coords: &[(usize, usize)]) -> (Vec<usize>, Vec<usize>, Vec<usize>) {
    let mut order: Vec<usize> = (0..coords.len()).collect();
    order.sort_by_key(|&t| (coords[t].1, coords[t].0));
    let mut colptr = vec![0usize; ncols + 1];
    let mut rowval = Vec::with_capacity(coords.len());
    let mut slot = vec![0usize; coords.len()];
    let mut last: Option<(usize, usize)> = None;
    for &t in &order {
        let (r, c) = coords[t];
        if last != Some((r, c)) {
            rowval.push(r);
            colptr[c + 1] += 1;
            last = Some((r, c));
        }
        slot[t] = rowval.len() - 1;
    }
    for c in 0..ncols {
        colptr[c + 1] += colptr[c];
    }
    (colptr, rowval, slot)
}

impl LtvQp {
    /// Allocates the workspace with the Clarabel backend. `soft` adds one L1 slack per
    /// (13)/(14) row of steps ≥ 1.
    pub fn new(
        n_steps: usize,
        n_obs: usize,
        m_pts: usize,
        soft: bool,
        max_iter: u32,
        tol: f64,
        iterative_refinement: bool,
    ) -> LtvQp {
        let settings = QpSettings {
            max_iter,
            tol,
            iterative_refinement,
        };
        let backend = Box::new(clarabel::ClarabelBackend::new(&settings));
        LtvQp::with_backend(n_steps, n_obs, m_pts, soft, backend)
    }

    /// Allocates the workspace on the given (not yet set up) backend.
    pub fn with_backend(
        n_steps: usize,
        n_obs: usize,
        m_pts: usize,
        soft: bool,
        backend: Box<dyn QpBackend>,
    ) -> LtvQp {
        let nu = BLOCK * n_steps;
        let mut coords: Vec<(usize, usize)> = Vec::new();
        let mut kinds: Vec<RowKind> = Vec::new();
        let mut max_col = nu;
        {
            let mut trip = |r: usize, c: usize, _v: f64| {
                coords.push((r, c));
                max_col = max_col.max(c + 1);
            };
            let mut bf = |_r: usize, _v: f64, k: RowKind| kinds.push(k);
            let mut e = Emit {
                rows: 0,
                trip: &mut trip,
                b: &mut bf,
            };
            emit_constraints(n_steps, n_obs, m_pts, soft, None, &mut e);
        }
        let nz = max_col;
        let m = kinds.len();
        let n_eq = kinds.iter().filter(|k| **k == RowKind::Equality).count();
        let (a_colptr, a_rowval, a_slot) = csc_pattern(nz, &coords);
        let mut pcoords: Vec<(usize, usize)> = Vec::new();
        emit_cost(
            n_steps,
            nu,
            nz,
            None,
            &mut |r, c, _| pcoords.push((r, c)),
            &mut |_, _| {},
        );
        let (p_colptr, p_rowval, p_slot) = csc_pattern(nz, &pcoords);
        let a_nnz = a_rowval.len();
        let p_nnz = p_rowval.len();
        LtvQp {
            n_steps,
            n_obs,
            m_pts,
            soft,
            nu,
            nz,
            m,
            n_eq,
            kinds,
            a_trip_val: vec![0.0; coords.len()],
            a_slot,
            a_colptr,
            a_rowval,
            a_nz: vec![0.0; a_nnz],
            p_trip_val: vec![0.0; pcoords.len()],
            p_slot,
            p_colptr,
            p_rowval,
            p_nz: vec![0.0; p_nnz],
            q: vec![0.0; nz],
            b: vec![0.0; m],
            solution: vec![0.0; nz],
            inputs: vec![0.0; 4 * n_steps],
            z_buf: vec![0.0; nz],
            r_buf: vec![0.0; m],
            last: Dyn {
                b: vec![[0.0; 4]; n_steps],
                ..Dyn::default()
            },
            backend,
            set_up: false,
        }
    }

    pub fn n_variables(&self) -> usize {
        self.nz
    }
    pub fn n_constraints(&self) -> usize {
        self.m
    }
    pub fn is_soft(&self) -> bool {
        self.soft
    }

    /// Fills P, q, A, b from `d` (allocation-free).
    pub fn assemble(&mut self, d: &QpData) {
        let (n, nu, nz) = (self.n_steps, self.nu, self.nz);
        {
            let tv = &mut self.a_trip_val;
            let bv = &mut self.b;
            let mut t = 0usize;
            let mut trip = |_r: usize, _c: usize, v: f64| {
                tv[t] = v;
                t += 1;
            };
            let mut bf = |r: usize, v: f64, _k: RowKind| bv[r] = v;
            let mut e = Emit {
                rows: 0,
                trip: &mut trip,
                b: &mut bf,
            };
            emit_constraints(n, self.n_obs, self.m_pts, self.soft, Some(d), &mut e);
        }
        self.a_nz.iter_mut().for_each(|v| *v = 0.0);
        for (t, &s) in self.a_slot.iter().enumerate() {
            self.a_nz[s] += self.a_trip_val[t];
        }
        {
            let tv = &mut self.p_trip_val;
            let qv = &mut self.q;
            qv.iter_mut().for_each(|v| *v = 0.0);
            let mut t = 0usize;
            emit_cost(
                n,
                nu,
                nz,
                Some(d),
                &mut |_, _, v| {
                    tv[t] = v;
                    t += 1;
                },
                &mut |c, v| qv[c] += v,
            );
        }
        self.p_nz.iter_mut().for_each(|v| *v = 0.0);
        for (t, &s) in self.p_slot.iter().enumerate() {
            self.p_nz[s] += self.p_trip_val[t];
        }
        self.last.th_s = d.th_s;
        self.last.p0 = d.p0_um;
        self.last.v_init = d.v_init_um_s;
        self.last.prev = d.prev_inputs;
        self.last.b.copy_from_slice(&d.b);
    }

    /// Solves the assembled problem, setting the backend up on first use and updating it in
    /// place afterwards. On success the increments are in [`LtvQp::inputs`].
    pub fn solve(&mut self) -> Result<SolveInfo, MpcError> {
        let t0 = std::time::Instant::now();
        if self.set_up {
            self.backend
                .update(&self.p_nz, &self.q, &self.a_nz, &self.b)?;
        } else {
            self.backend.setup(&SparseQp {
                n: self.nz,
                m: self.m,
                n_eq: self.n_eq,
                p: Csc {
                    colptr: &self.p_colptr,
                    rowval: &self.p_rowval,
                    nzval: &self.p_nz,
                },
                q: &self.q,
                a: Csc {
                    colptr: &self.a_colptr,
                    rowval: &self.a_rowval,
                    nzval: &self.a_nz,
                },
                b: &self.b,
            })?;
            self.set_up = true;
        }
        let out = self.backend.solve()?;
        let x = self.backend.solution();
        if x.len() != self.nz {
            return Err(MpcError::Solver(format!(
                "{} returned {} values for {} variables",
                self.backend.name(),
                x.len(),
                self.nz
            )));
        }
        let finite = x.iter().all(|v| v.is_finite());
        self.solution.copy_from_slice(x);
        for i in 0..self.n_steps {
            for c in 0..4 {
                self.inputs[4 * i + c] = self.solution[BLOCK * i + OFF_U + c];
            }
        }
        let status = if finite {
            out.status
        } else {
            QpStatus::NumericalError
        };
        Ok(SolveInfo {
            status,
            iterations: out.iterations,
            solve_us: t0.elapsed().as_secs_f64() * 1e6,
        })
    }

    /// The increments U of the last solution, [U_0 … U_{N−1}] (4N values).
    pub fn inputs(&self) -> &[f64] {
        &self.inputs
    }

    /// Largest violation of the assembled inequality rows by the inputs `u` (the states follow
    /// from the model; slacks zero): (all rows, clearance rows only) [row units: V, Hz, µm].
    pub fn violation(&mut self, u: Option<&[f64]>) -> (f64, f64) {
        let n = self.n_steps;
        let z = &mut self.z_buf;
        z.iter_mut().for_each(|v| *v = 0.0);
        let l = &self.last;
        let (mut x, mut v, mut p) = (l.prev, l.v_init, l.p0);
        for i in 0..n {
            let ui: [f64; 4] = match u {
                Some(u) => [u[4 * i], u[4 * i + 1], u[4 * i + 2], u[4 * i + 3]],
                None => [
                    self.inputs[4 * i],
                    self.inputs[4 * i + 1],
                    self.inputs[4 * i + 2],
                    self.inputs[4 * i + 3],
                ],
            };
            for c in 0..4 {
                x[c] += ui[c];
                z[BLOCK * i + OFF_U + c] = ui[c];
                z[BLOCK * i + OFF_X + c] = x[c];
            }
            for h in 0..2 {
                v[h] += l.b[i][2 * h] * ui[2 * h] + l.b[i][2 * h + 1] * ui[2 * h + 1];
                p[h] += l.th_s * v[h];
                z[BLOCK * i + OFF_V + h] = v[h];
                z[BLOCK * i + OFF_P + h] = p[h];
            }
        }
        let r = &mut self.r_buf;
        r.iter_mut().for_each(|v| *v = 0.0);
        for col in 0..self.nz {
            let zc = z[col];
            if zc == 0.0 {
                continue;
            }
            for k in self.a_colptr[col]..self.a_colptr[col + 1] {
                r[self.a_rowval[k]] += self.a_nz[k] * zc;
            }
        }
        let (mut all, mut clear) = (f64::NEG_INFINITY, f64::NEG_INFINITY);
        for row in self.n_eq..self.m {
            let viol = r[row] - self.b[row];
            match self.kinds[row] {
                RowKind::SlackNonneg | RowKind::Equality => {}
                RowKind::Clearance => {
                    clear = clear.max(viol);
                    all = all.max(viol);
                }
                _ => all = all.max(viol),
            }
        }
        (all, clear)
    }

    /// Writes the last solved QP in the backend's format (Clarabel: its JSON, atomically;
    /// loadable with [`clarabel::solve_exported`] or Clarabel's Python/Julia readers).
    pub fn save_json(&self, path: &std::path::Path) -> Result<(), MpcError> {
        if !self.set_up {
            return Err(MpcError::Export("no QP has been solved yet".into()));
        }
        self.backend.export(path)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Solver tolerance on equalities checked below.
    const TOL: f64 = 1e-5;

    fn data(n: usize) -> QpData {
        let mut d = QpData::new(n, 0, 1);
        d.th_s = 2.0;
        d.b = vec![[0.1, 0.5, 0.1, 0.5]; n];
        d.inc_max = [1.0, 5.0, 1.0, 5.0];
        d.state_min = [35.0, 5.0, 35.0, 5.0];
        d.state_max = [80.0, 20.0, 80.0, 20.0];
        d.prev_inputs = [40.0, 10.0, 40.0, 10.0];
        d.v_init_um_s = [1.0, 1.0];
        d.speed_dir = vec![[std::f64::consts::FRAC_1_SQRT_2; 2]; n];
        d.w_pos = [0.0, 0.0];
        d.w_speed = 30.0;
        d.desired_speed_um_s = 3.0;
        d
    }

    #[test]
    fn speed_only_problem_reaches_desired_speed_within_increment_limits() {
        let n = 5;
        let mut qp = LtvQp::new(n, 0, 1, false, 100, 1e-8, false);
        let d = data(n);
        qp.assemble(&d);
        let info = qp.solve().unwrap();
        assert!(info.is_solved(), "{info:?}");
        let u = qp.inputs().to_vec();
        for (c, v) in u.iter().enumerate() {
            let lim = d.inc_max[c % 4];
            assert!(v.abs() <= lim + TOL, "U[{c}] = {v}");
        }
        // After enough steps the linear speed n̄·v reaches V_d = 3 µm/s.
        let mut v = d.v_init_um_s;
        for j in 0..n {
            v[0] += d.b[j][0] * u[4 * j] + d.b[j][1] * u[4 * j + 1];
            v[1] += d.b[j][2] * u[4 * j + 2] + d.b[j][3] * u[4 * j + 3];
        }
        let speed = d.speed_dir[n - 1][0] * v[0] + d.speed_dir[n - 1][1] * v[1];
        assert!((speed - 3.0).abs() < 1e-3, "{speed}");
        // Reuse with data update gives the same answer.
        qp.assemble(&d);
        qp.solve().unwrap();
        for (a, b) in u.iter().zip(qp.inputs()) {
            assert!((a - b).abs() < 1e-6);
        }
        assert!(qp.violation(Some(&u)).0 < TOL);
    }

    #[test]
    fn clearance_half_plane_is_respected() {
        // Moving along +x towards a wall-like half-plane x ≤ 10 (n = −x, centre at x = 12,
        // r = 2): positions must stay left of x = 10.
        let n = 6;
        let base = data(n);
        let mut d = QpData {
            clear_n: vec![[-1.0, 0.0]; n * 2],
            clear_c: vec![[12.0, 0.0]; n * 2],
            clear_r_um: vec![2.0; n * 2],
            clear_active: vec![true; n * 2],
            ..base
        };
        d.v_init_um_s = [0.5, 0.0];
        d.speed_dir = vec![[1.0, 0.0]; n];
        d.b = vec![[0.1, 0.5, 0.0, 0.0]; n];
        let mut qp = LtvQp::new(n, 1, 2, false, 100, 1e-8, false);
        qp.assemble(&d);
        let info = qp.solve().unwrap();
        assert!(info.is_solved(), "{info:?}");
        let u = qp.inputs().to_vec();
        let mut p = 0.0;
        let mut v = d.v_init_um_s[0];
        for j in 0..n {
            v += d.b[j][0] * u[4 * j] + d.b[j][1] * u[4 * j + 1];
            p += d.th_s * v;
            assert!(p <= 10.0 + TOL, "step {j}: {p}");
        }
        assert!(qp.violation(None).1 < TOL);
    }

    #[test]
    fn soft_problem_has_slacks_and_json_export_round_trips() {
        let n = 4;
        let mut qp = LtvQp::new(n, 0, 1, true, 100, 1e-8, false);
        assert_eq!(qp.n_variables(), 12 * n + 16 * (n - 1));
        let d = data(n);
        qp.assemble(&d);
        assert!(qp.solve().unwrap().is_solved());
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("qp.json");
        qp.save_json(&f).unwrap();
        let (status, x) = clarabel::solve_exported(&f).unwrap();
        assert_eq!(status, QpStatus::Solved);
        for (a, b) in x.iter().zip(&qp.solution) {
            assert!((a - b).abs() < 1e-5);
        }
    }
}
