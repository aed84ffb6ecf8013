//! What `eval` counts per world and method, and the scores derived from the counts.

use serde::Serialize;

/// Precision, recall and F1 from true/false positive and false negative counts.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Prf {
    pub tp: u64,
    pub fp: u64,
    #[serde(rename = "fn")]
    pub fn_: u64,
}

impl Prf {
    pub fn add(&mut self, truth: bool, predicted: bool) {
        match (truth, predicted) {
            (true, true) => self.tp += 1,
            (false, true) => self.fp += 1,
            (true, false) => self.fn_ += 1,
            (false, false) => {}
        }
    }
    /// Precision (1 when nothing was predicted: no false claims).
    pub fn precision(&self) -> f64 {
        if self.tp + self.fp == 0 { 1.0 } else { self.tp as f64 / (self.tp + self.fp) as f64 }
    }
    /// Recall (1 when there was nothing to find).
    pub fn recall(&self) -> f64 {
        if self.tp + self.fn_ == 0 { 1.0 } else { self.tp as f64 / (self.tp + self.fn_) as f64 }
    }
    pub fn f1(&self) -> f64 {
        let (p, r) = (self.precision(), self.recall());
        if p + r == 0.0 { 0.0 } else { 2.0 * p * r / (p + r) }
    }
    pub fn merge(&mut self, o: &Prf) {
        self.tp += o.tp;
        self.fp += o.fp;
        self.fn_ += o.fn_;
    }
}

/// One hole of the world (a ditch, a drop-off) and when a method first saw it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct HazardScore {
    /// Index in the world's `ground.holes`.
    pub hole: usize,
    /// Footprint-to-edge distance at the first frame with the hole seen below the ground (m).
    pub first_detected_m: Option<f32>,
    /// How far the rover needs to stop from its top speed (m).
    pub stopping_distance_m: f32,
    /// Seen while the rover was still at least its stopping distance away.
    pub in_time: bool,
}

/// Everything counted for one world and one method.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Scores {
    pub method: String,
    pub frames: usize,
    /// Points scored (those the pipeline kept after its pass-through).
    pub points: u64,
    /// Point level: is this point ground?
    pub ground: Prf,
    /// Point level: is this point part of an obstacle the planner acts on?
    pub obstacle: Prf,
    /// Obstacles at least 10 cm tall seen within 3 m (in at least `cluster.min_size`
    /// voxels), per frame: seen, and found.
    pub obstacles_visible: u64,
    pub obstacles_found: u64,
    /// Obstacles reported within 3 m (clusters in the planner's height band), and
    /// those mostly made of real obstacle points.
    pub clusters_reported: u64,
    pub clusters_true: u64,
    /// Frames with an obstacle the planner would act on in the rover's corridor that is not there.
    pub false_obstacle_frames: u64,
    pub hazards: Vec<HazardScore>,
    /// Pipeline time per frame, median (ms).
    pub ms_per_frame: f64,
    pub tracking: super::TrackingScores,
}

impl Scores {
    pub fn obstacle_recall(&self) -> f64 {
        if self.obstacles_visible == 0 { 1.0 } else { self.obstacles_found as f64 / self.obstacles_visible as f64 }
    }
    pub fn obstacle_precision(&self) -> f64 {
        if self.clusters_reported == 0 { 1.0 } else { self.clusters_true as f64 / self.clusters_reported as f64 }
    }
    pub fn false_obstacle_rate(&self) -> f64 {
        if self.frames == 0 { 0.0 } else { self.false_obstacle_frames as f64 / self.frames as f64 }
    }

    /// The summary as JSON (counts and the scores derived from them).
    pub fn to_json(&self) -> serde_json::Value {
        let prf = |p: &Prf| serde_json::json!({"precision": p.precision(), "recall": p.recall(), "f1": p.f1(), "tp": p.tp, "fp": p.fp, "fn": p.fn_});
        serde_json::json!({
            "method": self.method,
            "frames": self.frames,
            "points": self.points,
            "ground": prf(&self.ground),
            "obstacle_points": prf(&self.obstacle),
            "obstacle_recall": self.obstacle_recall(),
            "obstacles_visible": self.obstacles_visible,
            "obstacles_found": self.obstacles_found,
            "obstacle_precision": self.obstacle_precision(),
            "clusters_reported": self.clusters_reported,
            "clusters_true": self.clusters_true,
            "false_obstacle_frames": self.false_obstacle_frames,
            "false_obstacle_frame_rate": self.false_obstacle_rate(),
            "hazards": self.hazards,
            "ms_per_frame": self.ms_per_frame,
            "tracking": {
                "velocity_error_mean_mps": self.tracking.velocity_error_mean_mps,
                "velocity_error_p95_mps": self.tracking.velocity_error_p95_mps,
                "velocity_samples": self.tracking.velocity_samples,
                "label_accuracy": self.tracking.label_accuracy(),
                "labels_scored": self.tracking.labels_scored,
                "labels_correct": self.tracking.labels_correct,
                "moving_labels_scored": self.tracking.moving_labels_scored,
                "moving_labels_correct": self.tracking.moving_labels_correct,
                "id_switches": self.tracking.id_switches,
                "false_tracks": self.tracking.false_tracks,
                "false_tracks_per_min": self.tracking.false_tracks_per_min,
                "ms_per_frame": self.tracking.ms_per_frame,
            },
        })
    }
}

/// Median of `v` (0 for none).
pub fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prf_counts_and_edge_cases() {
        let mut p = Prf::default();
        assert_eq!((p.precision(), p.recall()), (1.0, 1.0));
        for (t, q) in [(true, true), (true, true), (true, false), (false, true), (false, false)] {
            p.add(t, q);
        }
        assert_eq!((p.tp, p.fp, p.fn_), (2, 1, 1));
        assert!((p.precision() - 2.0 / 3.0).abs() < 1e-12 && (p.recall() - 2.0 / 3.0).abs() < 1e-12);
        assert!((p.f1() - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(median(&mut [3.0, 1.0, 2.0, 10.0]), 2.5);
    }
}
