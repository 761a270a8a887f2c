//! The Clarabel implementation of [`QpBackend`](super::QpBackend): an interior-point solver
//! built once per sparsity pattern and updated in place (`update_P/q/A/b`) at every step.
//!
//! *Invariants:* this file is the only place in the crate that names Clarabel's types;
//! `clarabel::solver::SolverStatus` is mapped one to one onto [`QpStatus`] here (same variant
//! names, so logged details read the same). Presolve is off and structural zeros are kept, so
//! the pattern given to [`setup`](super::QpBackend::setup) stays valid for every update.

use ::clarabel::algebra::{CscMatrix, SparseFormatError};
use ::clarabel::solver::{
    DefaultSettings, DefaultSolver, IPSolver, MatrixProblemDataUpdate, NonnegativeConeT,
    SolverJSONReadWrite, SolverStatus, VectorProblemDataUpdate, ZeroConeT,
};

use super::{BackendSolve, QpBackend, QpSettings, QpStatus, SparseQp};
use crate::mpc::MpcError;

/// Clarabel's status as the backend-neutral status (one to one).
impl From<SolverStatus> for QpStatus {
    fn from(s: SolverStatus) -> QpStatus {
        match s {
            SolverStatus::Unsolved => QpStatus::Unsolved,
            SolverStatus::Solved => QpStatus::Solved,
            SolverStatus::PrimalInfeasible => QpStatus::PrimalInfeasible,
            SolverStatus::DualInfeasible => QpStatus::DualInfeasible,
            SolverStatus::AlmostSolved => QpStatus::AlmostSolved,
            SolverStatus::AlmostPrimalInfeasible => QpStatus::AlmostPrimalInfeasible,
            SolverStatus::AlmostDualInfeasible => QpStatus::AlmostDualInfeasible,
            SolverStatus::MaxIterations => QpStatus::MaxIterations,
            SolverStatus::MaxTime => QpStatus::MaxTime,
            SolverStatus::NumericalError => QpStatus::NumericalError,
            SolverStatus::InsufficientProgress => QpStatus::InsufficientProgress,
            SolverStatus::CallbackTerminated => QpStatus::CallbackTerminated,
        }
    }
}

/// Clarabel behind [`QpBackend`].
pub struct ClarabelBackend {
    settings: DefaultSettings<f64>,
    solver: Option<DefaultSolver<f64>>,
}

/// Borrowed values for `update_P/q/A/b`, whose data parameter must be `Sized` (so a plain
/// `[f64]` is refused): delegates to Clarabel's slice implementation, without a copy.
struct Values<'a>(&'a [f64]);

impl MatrixProblemDataUpdate<f64> for Values<'_> {
    fn update_matrix(
        &self,
        m: &mut CscMatrix<f64>,
        lscale: &[f64],
        rscale: &[f64],
        cscale: Option<f64>,
    ) -> Result<(), SparseFormatError> {
        self.0.update_matrix(m, lscale, rscale, cscale)
    }
}

impl VectorProblemDataUpdate<f64> for Values<'_> {
    fn update_vector(
        &self,
        v: &mut [f64],
        vscale: &[f64],
        cscale: Option<f64>,
    ) -> Result<(), SparseFormatError> {
        self.0.update_vector(v, vscale, cscale)
    }
}

fn solver_err(e: impl std::fmt::Display) -> MpcError {
    MpcError::Solver(e.to_string())
}

impl ClarabelBackend {
    pub fn new(s: &QpSettings) -> ClarabelBackend {
        let settings = DefaultSettings::<f64> {
            verbose: false,
            presolve_enable: false,
            input_sparse_dropzeros: false,
            max_iter: s.max_iter,
            tol_gap_abs: s.tol,
            tol_gap_rel: s.tol,
            tol_feas: s.tol,
            iterative_refinement_enable: s.iterative_refinement,
            ..DefaultSettings::default()
        };
        ClarabelBackend {
            settings,
            solver: None,
        }
    }

    fn solver_mut(&mut self) -> Result<&mut DefaultSolver<f64>, MpcError> {
        self.solver
            .as_mut()
            .ok_or_else(|| MpcError::Solver("update before setup".into()))
    }
}

impl QpBackend for ClarabelBackend {
    fn name(&self) -> &'static str {
        "clarabel"
    }

    fn setup(&mut self, qp: &SparseQp<'_>) -> Result<(), MpcError> {
        let p = CscMatrix::new(
            qp.n,
            qp.n,
            qp.p.colptr.to_vec(),
            qp.p.rowval.to_vec(),
            qp.p.nzval.to_vec(),
        );
        let a = CscMatrix::new(
            qp.m,
            qp.n,
            qp.a.colptr.to_vec(),
            qp.a.rowval.to_vec(),
            qp.a.nzval.to_vec(),
        );
        let cones = [ZeroConeT(qp.n_eq), NonnegativeConeT(qp.m - qp.n_eq)];
        let s = DefaultSolver::new(&p, qp.q, &a, qp.b, &cones, self.settings.clone())
            .map_err(solver_err)?;
        self.solver = Some(s);
        Ok(())
    }

    fn update(&mut self, p_nz: &[f64], q: &[f64], a_nz: &[f64], b: &[f64]) -> Result<(), MpcError> {
        let s = self.solver_mut()?;
        s.update_P(&Values(p_nz)).map_err(solver_err)?;
        s.update_q(&Values(q)).map_err(solver_err)?;
        s.update_A(&Values(a_nz)).map_err(solver_err)?;
        s.update_b(&Values(b)).map_err(solver_err)
    }

    fn solve(&mut self) -> Result<BackendSolve, MpcError> {
        let s = self.solver_mut()?;
        s.solve();
        Ok(BackendSolve {
            status: s.solution.status.into(),
            iterations: s.solution.iterations,
        })
    }

    fn solution(&self) -> &[f64] {
        self.solver.as_ref().map_or(&[], |s| &s.solution.x)
    }

    /// Clarabel's JSON (`save_to_file`), loadable with `DefaultSolver::load_from_file` or
    /// Clarabel's Python/Julia readers.
    fn export(&self, path: &std::path::Path) -> Result<(), MpcError> {
        let s = self
            .solver
            .as_ref()
            .ok_or_else(|| MpcError::Export("no QP has been solved yet".into()))?;
        // Atomic (temporary, fsync, rename): a killed run leaves no half file.
        crate::store::parquet::write_file_atomic(path, |f| s.save_to_file(f))
            .map_err(|e| MpcError::Export(e.to_string()))
    }
}

/// Loads a QP exported by [`ClarabelBackend::export`] with Clarabel's own reader and solves it
/// with default settings: (status, solution). For checking exported files.
pub fn solve_exported(path: &std::path::Path) -> Result<(QpStatus, Vec<f64>), MpcError> {
    let mut file = std::fs::File::open(path).map_err(|e| MpcError::Export(e.to_string()))?;
    let mut s = DefaultSolver::<f64>::load_from_file(&mut file, None).map_err(solver_err)?;
    s.solve();
    Ok((s.solution.status.into(), s.solution.x.clone()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mpc::qp::Csc;

    /// min ½ z² − z s.t. z ≥ lo  (A = [−1], b = [−lo], one nonnegative row).
    fn scalar(lo: f64) -> (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>) {
        (vec![1.0], vec![-1.0], vec![-1.0], vec![-lo])
    }

    fn problem<'a>(p: &'a [f64], q: &'a [f64], a: &'a [f64], b: &'a [f64]) -> SparseQp<'a> {
        const COLPTR: [usize; 2] = [0, 1];
        const ROWVAL: [usize; 1] = [0];
        SparseQp {
            n: 1,
            m: 1,
            n_eq: 0,
            p: Csc {
                colptr: &COLPTR,
                rowval: &ROWVAL,
                nzval: p,
            },
            q,
            a: Csc {
                colptr: &COLPTR,
                rowval: &ROWVAL,
                nzval: a,
            },
            b,
        }
    }

    #[test]
    fn statuses_map_one_to_one_with_the_same_names() {
        use SolverStatus as S;
        let all = [
            S::Unsolved,
            S::Solved,
            S::PrimalInfeasible,
            S::DualInfeasible,
            S::AlmostSolved,
            S::AlmostPrimalInfeasible,
            S::AlmostDualInfeasible,
            S::MaxIterations,
            S::MaxTime,
            S::NumericalError,
            S::InsufficientProgress,
            S::CallbackTerminated,
        ];
        for s in all {
            // Details in the step tables print the status with `{:?}`: unchanged by the mapping.
            assert_eq!(format!("{s:?}"), format!("{:?}", QpStatus::from(s)));
        }
    }

    #[test]
    fn set_up_update_and_solve_through_the_trait() {
        let settings = QpSettings {
            max_iter: 50,
            tol: 1e-9,
            iterative_refinement: false,
        };
        let mut be: Box<dyn QpBackend> = Box::new(ClarabelBackend::new(&settings));
        assert!(be.update(&[1.0], &[-1.0], &[-1.0], &[0.0]).is_err());
        // Unconstrained optimum z = 1 is feasible for z ≥ 0.
        let (p, q, a, b) = scalar(0.0);
        be.setup(&problem(&p, &q, &a, &b)).unwrap();
        let r = be.solve().unwrap();
        assert_eq!(r.status, QpStatus::Solved);
        assert!((be.solution()[0] - 1.0).abs() < 1e-6);
        // z ≥ 3: the bound is active.
        let (p, q, a, b) = scalar(3.0);
        be.update(&p, &q, &a, &b).unwrap();
        be.solve().unwrap();
        assert!((be.solution()[0] - 3.0).abs() < 1e-6);
        // z ≥ 3 and −z ≥ 0 (A = [−1; 1]) is infeasible.
        let mut be = ClarabelBackend::new(&settings);
        let infeasible = SparseQp {
            m: 2,
            a: Csc {
                colptr: &[0, 2],
                rowval: &[0, 1],
                nzval: &[-1.0, 1.0],
            },
            b: &[-3.0, 0.0],
            ..problem(&p, &q, &a, &b)
        };
        be.setup(&infeasible).unwrap();
        let r = be.solve().unwrap();
        assert_eq!(r.status, QpStatus::PrimalInfeasible);
        assert!(!r.status.is_solved());
    }
}
