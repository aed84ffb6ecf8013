//! Obstacle summaries: one per cluster.

use serde::{Deserialize, Serialize};

/// One detected obstacle (a Euclidean cluster), in the frame of the input cloud.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Obstacle {
    pub centroid: [f32; 3],
    /// Axis-aligned bounding box.
    pub min: [f32; 3],
    pub max: [f32; 3],
    pub points: usize,
    /// Distance from the sensor origin to the nearest point of the cluster (m).
    pub nearest_m: f32,
}
