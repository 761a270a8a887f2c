//! nanompc: MPC with obstacle avoidance for stick-slip actuated AFM probes inside a SEM.

pub mod axis;
pub mod plant;
pub mod vision;
