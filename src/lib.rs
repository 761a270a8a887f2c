//! nanompc: MPC with obstacle avoidance for stick-slip actuated AFM probes inside a SEM.
// Lints the code keeps on purpose: a negated comparison (`!(x > 0.0)`) rejects NaN with the
// range it checks; index loops over small fixed arrays mirror the equations' indices.
#![allow(clippy::neg_cmp_op_on_partial_ord, clippy::needless_range_loop)]

pub mod axis;
pub mod campaign;
pub mod characterize;
pub mod device;
pub mod feedback;
pub mod geometry;
pub mod instrument;
pub mod interrupt;
pub mod live;
pub mod mpc;
pub mod plant;
pub mod report;
pub mod script;
pub mod serve;
pub mod slurm;
pub mod store;
pub mod velocity_map;
pub mod vision;
