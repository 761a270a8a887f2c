//! The geometry tables of the trial experiments (`docs/scripting.md`, "Trials"): `paths` (the
//! sampled reference of each experiment, [`Path`]) and `obstacles` (its obstacles,
//! [`Obstacle`]) — each table's name and columns defined once, with the function that builds its
//! frame; the trial writer and the report use these definitions.

use super::{Obstacle, Path};
use crate::store::{ColumnDef, TableDef};
use polars::prelude::*;

/// Column definitions of the geometry tables.
pub mod col {
    use crate::store::ColumnDef;
    pub use crate::store::EXPERIMENT;

    pub const S_UM: ColumnDef = ColumnDef::f64("s_um");
    pub const X_UM: ColumnDef = ColumnDef::f64("x_um");
    pub const Y_UM: ColumnDef = ColumnDef::f64("y_um");
    pub const CX_UM: ColumnDef = ColumnDef::f64("cx_um");
    pub const CY_UM: ColumnDef = ColumnDef::f64("cy_um");
    pub const R_C_UM: ColumnDef = ColumnDef::f64("r_c_um");
    pub const R_S_UM: ColumnDef = ColumnDef::f64("r_s_um");
}

use col::*;

/// `paths`: the reference of each experiment at its arclength samples.
pub const PATHS_TABLE: TableDef = TableDef {
    name: "paths",
    columns: &[EXPERIMENT, S_UM, X_UM, Y_UM],
};

/// `obstacles`: the obstacles of each experiment (centre, r_c, r_s).
pub const OBSTACLES_TABLE: TableDef = TableDef {
    name: "obstacles",
    columns: &[EXPERIMENT, CX_UM, CY_UM, R_C_UM, R_S_UM],
};

/// The `paths` rows of experiment `exp`: `path`'s samples, `s_um` = index × sample step.
pub fn paths_frame(exp: &str, path: &Path) -> PolarsResult<DataFrame> {
    let pts = path.samples_um();
    let step = path.step_um();
    let f = |c: ColumnDef, g: &dyn Fn(usize) -> f64| {
        c.column((0..pts.len()).map(g).collect::<Vec<_>>())
    };
    PATHS_TABLE.frame(vec![
        EXPERIMENT.column(vec![exp; pts.len()]),
        f(S_UM, &|i| i as f64 * step),
        f(X_UM, &|i| pts[i][0]),
        f(Y_UM, &|i| pts[i][1]),
    ])
}

/// The `obstacles` rows of experiment `exp`.
pub fn obstacles_frame(exp: &str, obstacles: &[Obstacle]) -> PolarsResult<DataFrame> {
    let f = |c: ColumnDef, g: fn(&Obstacle) -> f64| {
        c.column(obstacles.iter().map(g).collect::<Vec<_>>())
    };
    OBSTACLES_TABLE.frame(vec![
        EXPERIMENT.column(vec![exp; obstacles.len()]),
        f(CX_UM, |o| o.center_um()[0]),
        f(CY_UM, |o| o.center_um()[1]),
        f(R_C_UM, |o| o.r_c_um()),
        f(R_S_UM, |o| o.r_s_um()),
    ])
}
