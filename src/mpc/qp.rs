//! Condensed QP of the lower layer (paper §V, eqs. 9–14) and its Clarabel workspace.
//!
//! Decision vector z = [U_k … U_{k+N−1}] (4N values, U = [Δa_x, Δf_x, Δa_y, Δf_y]), optionally
//! followed by L1 slack variables. The predictions (9) are written in condensed form:
//!
//! * velocity held over interval i: v_i = v_init + Σ_{j ≤ i} B_j U_j   (eq. 4, B_j re-linearized
//!   at the predicted state X_{k+j}),
//! * position at time (i + θ)·T_h: p = p_0 + (i + θ) T_h v_init + Σ_{j ≤ i} T_h (i − j + θ) B_j U_j
//!   (eq. 3).
//!
//! Cost (12): Σ_m w_1 (p_x,m − p_s,x,m)² + w_2 (p_y,m − p_s,y,m)² + w_3 (n̄_i·v_i − V_d)² plus a small
//! Tikhonov term on U, where n̄_i = v̄_i/‖v̄_i‖ is the unit predicted velocity (first-order
//! expansion of ‖v‖ about v̄: ‖v‖ ≈ n̄·v). Constraints: (13) increment bounds, (14) amplitude and
//! frequency bounds on the cumulative sums, and one tangent half-plane n·(p − c) ≥ r per
//! obstacle and constraint point (convex inner approximation of ρ ≥ r).
//!
//! The sparsity pattern depends only on (N, obstacle count, points per interval, soft or not),
//! so the Clarabel solver is built once and then updated in place with `update_P/q/A/b`
//! (presolve disabled, structural zeros kept).

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSolver, IPSolver, NonnegativeConeT, SolverJSONReadWrite, SolverStatus,
};

use super::MpcError;
use crate::geometry::path::{dot, Vec2};

/// b offset that makes an inactive clearance row non-binding [µm].
const INACTIVE_ROW_OFFSET_UM: f64 = 1e4;

/// Kind of each constraint row (used to build the fixed sparsity pattern).
#[derive(Debug, Clone, Copy, PartialEq)]
enum RowKind {
    /// ±U_col ≤ bound (13).
    Increment { col: usize },
    /// ± Σ_{j≤step} U_{4j+c} ≤ bound (14).
    Bound { step: usize, c: usize },
    /// Clearance half-plane on the position inside interval `step`.
    Clearance { step: usize },
    /// −σ_s ≤ 0.
    SlackNonneg { slack: usize },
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

/// Outcome of one Clarabel solve.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SolveInfo {
    pub status: SolverStatus,
    pub iterations: u32,
    /// Wall time of assembly + solve [µs].
    pub solve_us: f64,
}

impl SolveInfo {
    pub fn is_solved(&self) -> bool {
        matches!(
            self.status,
            SolverStatus::Solved | SolverStatus::AlmostSolved
        )
    }
}

/// A condensed LTV-MPC QP with a reusable Clarabel solver.
pub struct LtvQp {
    n_steps: usize,
    n_obs: usize,
    m_pts: usize,
    soft: bool,
    nu: usize,
    nz: usize,
    m: usize,
    rows: Vec<RowKind>,
    /// Slack column (offset from nu) of each soft row.
    row_slack: Vec<Option<usize>>,
    a_pattern: Vec<(usize, usize)>,
    a_colptr: Vec<usize>,
    a_rowval: Vec<usize>,
    p_colptr: Vec<usize>,
    p_rowval: Vec<usize>,
    a_dense: Vec<f64>,
    p_dense: Vec<f64>,
    a_nz: Vec<f64>,
    p_nz: Vec<f64>,
    q: Vec<f64>,
    b: Vec<f64>,
    row_buf: Vec<(usize, f64)>,
    solution: Vec<f64>,
    settings: DefaultSettings<f64>,
    solver: Option<DefaultSolver<f64>>,
}

impl LtvQp {
    /// Allocates the workspace. `soft` adds one L1 slack per (13)/(14) row of steps ≥ 1.
    pub fn new(
        n_steps: usize,
        n_obs: usize,
        m_pts: usize,
        soft: bool,
        max_iter: u32,
        tol: f64,
    ) -> LtvQp {
        let nu = 4 * n_steps;
        let mut rows = Vec::new();
        let mut row_slack = Vec::new();
        let mut ns = 0usize;
        let mut push_soft =
            |rows: &mut Vec<RowKind>, row_slack: &mut Vec<Option<usize>>, k, step: usize| {
                rows.push(k);
                if soft && step >= 1 {
                    row_slack.push(Some(ns));
                    ns += 1;
                } else {
                    row_slack.push(None);
                }
            };
        for col in 0..nu {
            for _ in 0..2 {
                push_soft(
                    &mut rows,
                    &mut row_slack,
                    RowKind::Increment { col },
                    col / 4,
                );
            }
        }
        for step in 0..n_steps {
            for c in 0..4 {
                for _ in 0..2 {
                    push_soft(&mut rows, &mut row_slack, RowKind::Bound { step, c }, step);
                }
            }
        }
        for _o in 0..n_obs {
            for step in 0..n_steps {
                for _t in 0..m_pts {
                    rows.push(RowKind::Clearance { step });
                    row_slack.push(None);
                }
            }
        }
        for slack in 0..ns {
            rows.push(RowKind::SlackNonneg { slack });
            row_slack.push(None);
        }
        let nz = nu + ns;
        let m = rows.len();
        // Structural pattern of A, column-major.
        let structural = |r: usize, col: usize| -> bool {
            if col >= nu {
                let s = col - nu;
                return row_slack[r] == Some(s) || rows[r] == RowKind::SlackNonneg { slack: s };
            }
            match rows[r] {
                RowKind::Increment { col: c } => c == col,
                RowKind::Bound { step, c } => col % 4 == c && col / 4 <= step,
                RowKind::Clearance { step } => col / 4 <= step,
                RowKind::SlackNonneg { .. } => false,
            }
        };
        let mut a_pattern = Vec::new();
        let mut a_colptr = vec![0usize];
        let mut a_rowval = Vec::new();
        for col in 0..nz {
            for r in 0..m {
                if structural(r, col) {
                    a_pattern.push((r, col));
                    a_rowval.push(r);
                }
            }
            a_colptr.push(a_rowval.len());
        }
        let mut p_colptr = vec![0usize];
        let mut p_rowval = Vec::new();
        for col in 0..nz {
            if col < nu {
                p_rowval.extend(0..=col);
            }
            p_colptr.push(p_rowval.len());
        }
        let mut settings = DefaultSettings::<f64>::default();
        settings.verbose = false;
        settings.presolve_enable = false;
        settings.input_sparse_dropzeros = false;
        settings.max_iter = max_iter;
        settings.tol_gap_abs = tol;
        settings.tol_gap_rel = tol;
        settings.tol_feas = tol;
        let a_nnz = a_pattern.len();
        let p_nnz = p_rowval.len();
        LtvQp {
            n_steps,
            n_obs,
            m_pts,
            soft,
            nu,
            nz,
            m,
            rows,
            row_slack,
            a_pattern,
            a_colptr,
            a_rowval,
            p_colptr,
            p_rowval,
            a_dense: vec![0.0; m * nz],
            p_dense: vec![0.0; nu * nu],
            a_nz: vec![0.0; a_nnz],
            p_nz: vec![0.0; p_nnz],
            q: vec![0.0; nz],
            b: vec![0.0; m],
            row_buf: Vec::with_capacity(nu),
            solution: vec![0.0; nz],
            settings,
            solver: None,
        }
    }

    pub fn n_inputs(&self) -> usize {
        self.nu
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

    /// Accumulates w·rowᵀrow into P (upper part kept in full dense form) and 2w·c·row into q.
    fn add_residual(&mut self, w: f64, constant: f64) {
        if w == 0.0 {
            return;
        }
        let nu = self.nu;
        for &(ci, vi) in &self.row_buf {
            self.q[ci] += 2.0 * w * constant * vi;
            for &(cj, vj) in &self.row_buf {
                self.p_dense[ci * nu + cj] += 2.0 * w * vi * vj;
            }
        }
    }

    /// Fills P, q, A, b from `d` (allocation-free).
    pub fn assemble(&mut self, d: &QpData) {
        let (n, nu, nz) = (self.n_steps, self.nu, self.nz);
        let th = d.th_s;
        self.p_dense.iter_mut().for_each(|v| *v = 0.0);
        self.q.iter_mut().for_each(|v| *v = 0.0);
        // Position residuals at steps m = 1..N (eq. 12, w_1, w_2).
        for m in 1..=n {
            for h in 0..2 {
                self.row_buf.clear();
                for j in 0..m {
                    for c in [2 * h, 2 * h + 1] {
                        self.row_buf
                            .push((4 * j + c, th * (m - j) as f64 * d.b[j][c]));
                    }
                }
                let constant = d.p0_um[h] + m as f64 * th * d.v_init_um_s[h] - d.refs_um[m - 1][h];
                self.add_residual(d.w_pos[h], constant);
            }
        }
        // Speed residuals n̄_i·v_i − V_d for intervals i = 0..N−1 (eq. 12, w_3, linearized).
        for i in 0..n {
            self.row_buf.clear();
            let nd = d.speed_dir[i];
            for j in 0..=i {
                for c in 0..4 {
                    self.row_buf.push((4 * j + c, nd[c / 2] * d.b[j][c]));
                }
            }
            let constant = dot(nd, d.v_init_um_s) - d.desired_speed_um_s;
            self.add_residual(d.w_speed, constant);
        }
        for col in 0..nu {
            let r = if col % 2 == 0 { d.r_amp } else { d.r_freq };
            self.p_dense[col * nu + col] += 2.0 * r;
        }
        for col in nu..nz {
            self.q[col] = d.slack_penalty;
        }
        // Constraints.
        self.a_dense.iter_mut().for_each(|v| *v = 0.0);
        let mut clear_idx = 0usize;
        let mut r = 0usize;
        while r < self.m {
            match self.rows[r] {
                RowKind::Increment { col } => {
                    // Rows come in pairs: +U ≤ max, −U ≤ max (13).
                    let c = col % 4;
                    self.a_dense[r * nz + col] = 1.0;
                    self.b[r] = d.inc_max[c];
                    self.a_dense[(r + 1) * nz + col] = -1.0;
                    self.b[r + 1] = d.inc_max[c];
                    r += 2;
                }
                RowKind::Bound { step, c } => {
                    // prev + Σ U ≤ max ; −(prev + Σ U) ≤ −min (14).
                    for j in 0..=step {
                        self.a_dense[r * nz + 4 * j + c] = 1.0;
                        self.a_dense[(r + 1) * nz + 4 * j + c] = -1.0;
                    }
                    self.b[r] = d.state_max[c] - d.prev_inputs[c];
                    self.b[r + 1] = d.prev_inputs[c] - d.state_min[c];
                    r += 2;
                }
                RowKind::Clearance { step } => {
                    let k = clear_idx;
                    clear_idx += 1;
                    let t = k % self.m_pts;
                    let theta = (t + 1) as f64 / self.m_pts as f64;
                    let nv = d.clear_n[k];
                    let cen = d.clear_c[k];
                    // −n·(Σ coef U) ≤ n·(p_const − c) − r.
                    for j in 0..=step {
                        let w = th * ((step - j) as f64 + theta);
                        for c in 0..4 {
                            self.a_dense[r * nz + 4 * j + c] = -nv[c / 2] * w * d.b[j][c];
                        }
                    }
                    let tt = (step as f64 + theta) * th;
                    let pc = [
                        d.p0_um[0] + tt * d.v_init_um_s[0],
                        d.p0_um[1] + tt * d.v_init_um_s[1],
                    ];
                    let mut rhs =
                        nv[0] * (pc[0] - cen[0]) + nv[1] * (pc[1] - cen[1]) - d.clear_r_um[k];
                    if !d.clear_active[k] {
                        rhs += INACTIVE_ROW_OFFSET_UM;
                    }
                    self.b[r] = rhs;
                    r += 1;
                }
                RowKind::SlackNonneg { slack } => {
                    self.a_dense[r * nz + nu + slack] = -1.0;
                    self.b[r] = 0.0;
                    r += 1;
                }
            }
        }
        for (row, s) in self.row_slack.iter().enumerate() {
            if let Some(s) = s {
                self.a_dense[row * nz + nu + s] = -1.0;
            }
        }
        // Scatter into the CSC value arrays.
        for (k, &(row, col)) in self.a_pattern.iter().enumerate() {
            self.a_nz[k] = self.a_dense[row * nz + col];
        }
        let mut k = 0;
        for col in 0..nu {
            for row in 0..=col {
                self.p_nz[k] = self.p_dense[row * nu + col];
                k += 1;
            }
        }
    }

    /// Solves the assembled problem, building the solver on first use and updating it in place
    /// afterwards. On success the solution is in [`LtvQp::solution`].
    pub fn solve(&mut self) -> Result<SolveInfo, MpcError> {
        let t0 = std::time::Instant::now();
        match self.solver.as_mut() {
            Some(s) => {
                s.update_P(&self.p_nz)
                    .map_err(|e| MpcError::Solver(e.to_string()))?;
                s.update_q(&self.q)
                    .map_err(|e| MpcError::Solver(e.to_string()))?;
                s.update_A(&self.a_nz)
                    .map_err(|e| MpcError::Solver(e.to_string()))?;
                s.update_b(&self.b)
                    .map_err(|e| MpcError::Solver(e.to_string()))?;
            }
            None => {
                let p = CscMatrix::new(
                    self.nz,
                    self.nz,
                    self.p_colptr.clone(),
                    self.p_rowval.clone(),
                    self.p_nz.clone(),
                );
                let a = CscMatrix::new(
                    self.m,
                    self.nz,
                    self.a_colptr.clone(),
                    self.a_rowval.clone(),
                    self.a_nz.clone(),
                );
                let cones = [NonnegativeConeT(self.m)];
                let s = DefaultSolver::new(&p, &self.q, &a, &self.b, &cones, self.settings.clone())
                    .map_err(|e| MpcError::Solver(e.to_string()))?;
                self.solver = Some(s);
            }
        }
        let s = self.solver.as_mut().expect("solver built above");
        s.solve();
        let status = s.solution.status;
        let finite = s.solution.x.iter().all(|v| v.is_finite());
        self.solution.copy_from_slice(&s.solution.x);
        let status = if finite {
            status
        } else {
            SolverStatus::NumericalError
        };
        Ok(SolveInfo {
            status,
            iterations: s.solution.iterations,
            solve_us: t0.elapsed().as_secs_f64() * 1e6,
        })
    }

    /// The last solution z (inputs first, then slacks).
    pub fn solution(&self) -> &[f64] {
        &self.solution
    }

    /// Largest violation max_r (A z − b)_r of the assembled constraints for inputs `u`
    /// (slacks taken as zero) [row units].
    pub fn max_violation(&self, u: &[f64]) -> f64 {
        let nz = self.nz;
        let mut worst = f64::NEG_INFINITY;
        for r in 0..self.m {
            if matches!(self.rows[r], RowKind::SlackNonneg { .. }) {
                continue;
            }
            let row = &self.a_dense[r * nz..r * nz + self.nu];
            let lhs: f64 = row.iter().zip(u).map(|(a, x)| a * x).sum();
            worst = worst.max(lhs - self.b[r]);
        }
        worst
    }

    /// Largest clearance-row violation for the last solution [µm].
    pub fn max_clearance_violation(&self, u: &[f64]) -> f64 {
        let nz = self.nz;
        let mut worst = f64::NEG_INFINITY;
        for r in 0..self.m {
            if !matches!(self.rows[r], RowKind::Clearance { .. }) {
                continue;
            }
            let row = &self.a_dense[r * nz..r * nz + self.nu];
            let lhs: f64 = row.iter().zip(u).map(|(a, x)| a * x).sum();
            worst = worst.max(lhs - self.b[r]);
        }
        worst
    }

    /// Writes the last solved QP as Clarabel JSON (`save_to_file`); loadable with
    /// `DefaultSolver::load_from_file` or Clarabel's Python/Julia readers.
    pub fn save_json(&self, path: &std::path::Path) -> Result<(), MpcError> {
        let s = self
            .solver
            .as_ref()
            .ok_or_else(|| MpcError::Export("no QP has been solved yet".into()))?;
        let mut f = std::fs::File::create(path)
            .map_err(|e| MpcError::Export(format!("{}: {e}", path.display())))?;
        s.save_to_file(&mut f)
            .map_err(|e| MpcError::Export(format!("{}: {e}", path.display())))
    }

    /// Number of clearance rows per obstacle (N·M).
    pub fn clearance_rows_per_obstacle(&self) -> usize {
        self.n_steps * self.m_pts
    }
    pub fn n_obstacles(&self) -> usize {
        self.n_obs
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
        let mut qp = LtvQp::new(n, 0, 1, false, 100, 1e-8);
        let d = data(n);
        qp.assemble(&d);
        let info = qp.solve().unwrap();
        assert!(info.is_solved(), "{info:?}");
        let u = qp.solution().to_vec();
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
        let speed = dot(d.speed_dir[n - 1], v);
        assert!((speed - 3.0).abs() < 1e-3, "{speed}");
        // Reuse with data update gives the same answer.
        qp.assemble(&d);
        qp.solve().unwrap();
        for (a, b) in u.iter().zip(qp.solution()) {
            assert!((a - b).abs() < 1e-6);
        }
        assert!(qp.max_violation(&u) < TOL);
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
        let mut qp = LtvQp::new(n, 1, 2, false, 100, 1e-8);
        qp.assemble(&d);
        let info = qp.solve().unwrap();
        assert!(info.is_solved(), "{info:?}");
        let u = qp.solution().to_vec();
        let mut p = 0.0;
        let mut v = d.v_init_um_s[0];
        for j in 0..n {
            v += d.b[j][0] * u[4 * j] + d.b[j][1] * u[4 * j + 1];
            p += d.th_s * v;
            assert!(p <= 10.0 + TOL, "step {j}: {p}");
        }
        assert!(qp.max_clearance_violation(&u) < TOL);
    }

    #[test]
    fn soft_problem_has_slacks_and_json_export_round_trips() {
        let n = 4;
        let mut qp = LtvQp::new(n, 0, 1, true, 100, 1e-8);
        assert_eq!(qp.n_variables(), 4 * n + 16 * (n - 1));
        let d = data(n);
        qp.assemble(&d);
        assert!(qp.solve().unwrap().is_solved());
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("qp.json");
        qp.save_json(&f).unwrap();
        let mut file = std::fs::File::open(&f).unwrap();
        let mut s2 = DefaultSolver::<f64>::load_from_file(&mut file, None).unwrap();
        s2.solve();
        assert!(matches!(s2.solution.status, SolverStatus::Solved));
        for (a, b) in s2.solution.x.iter().zip(qp.solution()) {
            assert!((a - b).abs() < 1e-5);
        }
    }
}
