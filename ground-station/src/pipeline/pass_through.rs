//! Pass-through filter: keeps the points whose coordinate on one axis lies in
//! `[min, max]` (PCL `PassThrough` semantics), dropping NaN/Inf points first.

use serde::{Deserialize, Serialize};

use super::PipelineError;

/// A coordinate axis of the cloud's frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Axis {
    X,
    Y,
    Z,
}

impl Axis {
    /// Index of the axis in an `[x, y, z]` point.
    pub fn index(self) -> usize {
        match self {
            Axis::X => 0,
            Axis::Y => 1,
            Axis::Z => 2,
        }
    }
}

impl std::str::FromStr for Axis {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "x" => Ok(Axis::X),
            "y" => Ok(Axis::Y),
            "z" => Ok(Axis::Z),
            _ => Err(format!("axis {s:?} is not x, y or z")),
        }
    }
}

/// Parameters of [`pass_through`].
///
/// Defaults suit a D435 on a rover in the rover frame (x forward, z up):
/// keep what lies 0.1–4 m ahead, the range where the D435's stereo depth is
/// accurate to a few centimetres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PassThroughParams {
    /// Axis whose coordinate is limited.
    pub axis: Axis,
    /// Smallest kept coordinate (m), inclusive. Must be finite and ≤ `max`.
    pub min: f32,
    /// Largest kept coordinate (m), inclusive. Must be finite.
    pub max: f32,
}

impl Default for PassThroughParams {
    fn default() -> Self {
        PassThroughParams { axis: Axis::X, min: 0.1, max: 4.0 }
    }
}

impl PassThroughParams {
    /// Checks that the limits are finite and ordered.
    pub fn validate(&self) -> Result<(), PipelineError> {
        if !self.min.is_finite() || !self.max.is_finite() {
            return Err(PipelineError::param("pass.min/max", format!("limits must be finite, got {}..{}", self.min, self.max)));
        }
        if self.min > self.max {
            return Err(PipelineError::param("pass.min/max", format!("min {} is greater than max {}", self.min, self.max)));
        }
        Ok(())
    }
}

/// Axis-aligned bounds of a set of points (PCL's `getMinMax3D`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bounds {
    pub min: [f32; 3],
    pub max: [f32; 3],
}

impl Bounds {
    /// Bounds of `points` (all finite); `None` when empty.
    pub fn of(points: &[[f32; 3]]) -> Option<Bounds> {
        let first = *points.first()?;
        let (mut lo, mut hi) = (first, first);
        for p in points {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        Some(Bounds { min: lo, max: hi })
    }
}

/// All three coordinates finite (non-short-circuiting `&`: no branches).
#[inline(always)]
pub(crate) fn finite(p: &[f32; 3]) -> bool {
    p[0].is_finite() & p[1].is_finite() & p[2].is_finite()
}

/// The pass-through test: all coordinates finite and `p[axis]` in `[lo, hi]` (PCL: inclusive).
#[inline(always)]
pub(crate) fn keep(p: &[f32; 3], axis: usize, lo: f32, hi: f32) -> bool {
    let v = p[axis];
    finite(p) & (v >= lo) & (v <= hi)
}

/// Writes into `out` (cleared first) the finite points of `points` whose
/// coordinate on `params.axis` is within `[min, max]`, in input order, and
/// returns their bounds (`None` when nothing is kept) so the voxel grid need
/// not scan them again.
pub fn pass_through(points: &[[f32; 3]], params: &PassThroughParams, out: &mut Vec<[f32; 3]>) -> Option<Bounds> {
    out.clear();
    out.reserve(points.len());
    let a = params.axis.index();
    let (lo_lim, hi_lim) = (params.min, params.max);
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for p in points {
        if keep(p, a, lo_lim, hi_lim) {
            out.push(*p);
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
    }
    (!out.is_empty()).then_some(Bounds { min: lo, max: hi })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_inclusive_range_and_drops_non_finite() {
        let pts = [[0.0, 0.0, 1.0], [0.0, 0.0, 2.0], [f32::NAN, 0.0, 1.5], [0.0, f32::INFINITY, 1.5], [5.0, -1.0, 1.5], [0.0, 0.0, 2.5]];
        let mut out = Vec::new();
        let b = pass_through(&pts, &PassThroughParams { axis: Axis::Z, min: 1.0, max: 2.0 }, &mut out).unwrap();
        assert_eq!(out, vec![[0.0, 0.0, 1.0], [0.0, 0.0, 2.0], [5.0, -1.0, 1.5]]);
        assert_eq!(b, Bounds { min: [0.0, -1.0, 1.0], max: [5.0, 0.0, 2.0] });
        assert!(pass_through(&pts[2..4], &PassThroughParams { axis: Axis::Z, min: 1.0, max: 2.0 }, &mut out).is_none());
    }

    #[test]
    fn rejects_reversed_and_nan_limits() {
        let e = PassThroughParams { axis: Axis::Z, min: 2.0, max: 1.0 }.validate().unwrap_err();
        assert!(e.to_string().contains("greater than max"), "{e}");
        assert!(PassThroughParams { axis: Axis::Z, min: f32::NAN, max: 1.0 }.validate().is_err());
    }
}
