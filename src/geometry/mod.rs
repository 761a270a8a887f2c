//! Geometry of the control plane [µm]: reference paths with projection and Frenet frames
//! ([`path`]) and disc obstacles with the paper's derived avoidance elements ([`obstacle`]).

pub mod obstacle;
pub mod path;
pub mod tables;

pub use obstacle::{Obstacle, ObstacleFrame};
pub use path::{FrenetFrame, Path, PathSpec, Projection, Vec2};

/// Invalid path or obstacle parameters.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GeometryError {
    #[error("{field} = {value} is out of range: allowed {allowed}")]
    OutOfRange {
        field: &'static str,
        value: f64,
        allowed: String,
    },
    #[error("a path needs at least 2 points, got {0}")]
    TooFewPoints(usize),
    #[error("degenerate path: {0}")]
    Degenerate(String),
}
