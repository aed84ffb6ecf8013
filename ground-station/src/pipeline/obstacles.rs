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

impl Obstacle {
    /// Summarises the points of one cluster (`indices` into `cloud`, non-empty).
    /// The sensor sits at the origin of the cloud's frame.
    pub fn from_cluster(cloud: &[[f32; 3]], indices: &[u32]) -> Obstacle {
        let mut sum = [0f64; 3];
        let mut min = [f32::INFINITY; 3];
        let mut max = [f32::NEG_INFINITY; 3];
        let mut nearest2 = f32::INFINITY;
        for &i in indices {
            let p = cloud[i as usize];
            for k in 0..3 {
                sum[k] += p[k] as f64;
                min[k] = min[k].min(p[k]);
                max[k] = max[k].max(p[k]);
            }
            nearest2 = nearest2.min(p[0] * p[0] + p[1] * p[1] + p[2] * p[2]);
        }
        let n = indices.len().max(1) as f64;
        Obstacle {
            centroid: [(sum[0] / n) as f32, (sum[1] / n) as f32, (sum[2] / n) as f32],
            min,
            max,
            points: indices.len(),
            nearest_m: nearest2.sqrt(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn summary_of_a_cluster() {
        let cloud = [[9.0, 9.0, 9.0], [1.0, 0.0, 2.0], [3.0, 0.0, 4.0]];
        let o = Obstacle::from_cluster(&cloud, &[1, 2]);
        assert_eq!(o.centroid, [2.0, 0.0, 3.0]);
        assert_eq!((o.min, o.max), ([1.0, 0.0, 2.0], [3.0, 0.0, 4.0]));
        assert_eq!(o.points, 2);
        assert!((o.nearest_m - 5f32.sqrt()).abs() < 1e-6);
    }
}
