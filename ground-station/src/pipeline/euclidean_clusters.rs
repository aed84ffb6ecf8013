//! Euclidean cluster extraction (PCL `EuclideanClusterExtraction` semantics):
//! connected components of the graph "distance < tolerance", kept when their
//! size is within `[min_size, max_size]`, largest first, each cluster's
//! indices ascending.

use serde::{Deserialize, Serialize};

use super::voxel_grid::radix_sort_bits;
use super::PipelineError;

/// How neighbours within the tolerance are found. Both give the same partition.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum NeighbourSearch {
    /// Hash grid with cells of one tolerance, union-find over neighbouring cells (fastest).
    Grid,
    /// kd-tree radius search with PCL's breadth-first expansion from each seed in index order.
    KdTree,
}

/// Parameters of [`euclidean_clusters`].
///
/// Defaults suit a rover's voxelised (5 cm) D435 cloud: points within 10 cm
/// belong together; 10 points is ~250 cm² of surface, so smaller blobs are
/// speckle; no practical upper bound (a wall is one big obstacle).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ClusterParams {
    /// Neighbour distance (m): points closer than this are connected. Must be > 0 and finite.
    pub tolerance: f32,
    /// Smallest reported cluster (points). Must be ≥ 1 and ≤ `max_size`.
    pub min_size: usize,
    /// Largest cluster reported in `clusters`; larger ones go to `oversized`, never dropped.
    pub max_size: usize,
    /// Neighbour search structure.
    pub search: NeighbourSearch,
}

impl Default for ClusterParams {
    fn default() -> Self {
        ClusterParams { tolerance: 0.1, min_size: 10, max_size: 1_000_000, search: NeighbourSearch::Grid }
    }
}

impl ClusterParams {
    /// Checks the tolerance and the size range.
    pub fn validate(&self) -> Result<(), PipelineError> {
        if !(self.tolerance.is_finite() && self.tolerance > 0.0) {
            return Err(PipelineError::param("cluster.tolerance", format!("must be > 0 and finite, got {}", self.tolerance)));
        }
        if self.min_size == 0 {
            return Err(PipelineError::param("cluster.min_size", "must be at least 1, got 0".into()));
        }
        if self.min_size > self.max_size {
            return Err(PipelineError::param(
                "cluster.min_size/max_size",
                format!("min {} is greater than max {}", self.min_size, self.max_size),
            ));
        }
        Ok(())
    }
}

/// Result of [`euclidean_clusters`]: point indices into the input.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Clusters {
    /// Clusters of `min_size..=max_size` points, largest first (ties: lowest first index first).
    pub clusters: Vec<Vec<u32>>,
    /// Clusters above `max_size` (PCL drops these silently; a rover must not), largest first.
    pub oversized: Vec<Vec<u32>>,
}

/// Reusable buffers of the clustering.
#[derive(Debug, Default)]
pub struct ClusterScratch {
    keys: Vec<u64>,
    tmp: Vec<u64>,
    cell_keys: Vec<u64>,
    cell_start: Vec<u32>,
    parent: Vec<u32>,
    label: Vec<u32>,
}

/// Groups `points` (finite) into Euclidean clusters.
pub fn euclidean_clusters(
    points: &[[f32; 3]],
    params: &ClusterParams,
    scratch: &mut ClusterScratch,
) -> Result<Clusters, PipelineError> {
    params.validate()?;
    euclidean_clusters_validated(points, params, scratch)
}

/// [`euclidean_clusters`] with `params` already validated (the pipeline checks them once).
pub(crate) fn euclidean_clusters_validated(
    points: &[[f32; 3]],
    params: &ClusterParams,
    scratch: &mut ClusterScratch,
) -> Result<Clusters, PipelineError> {
    if points.len() >= u32::MAX as usize {
        return Err(PipelineError::TooManyPoints(points.len()));
    }
    if points.is_empty() {
        return Ok(Clusters::default());
    }
    // FLANN's radius search (PCL's kd-tree) keeps squared distances strictly
    // below (double)tol² rounded to float.
    let r2 = (params.tolerance as f64 * params.tolerance as f64) as f32;
    let labels = match params.search {
        NeighbourSearch::Grid => match grid_components(points, params.tolerance, r2, scratch) {
            Some(()) => &scratch.label,
            // A grid too large for 64-bit cell keys (points km apart at mm tolerance): the tree has no such limit.
            None => {
                kdtree_components(points, r2, &mut scratch.label);
                &scratch.label
            }
        },
        NeighbourSearch::KdTree => {
            kdtree_components(points, r2, &mut scratch.label);
            &scratch.label
        }
    };
    Ok(collect(labels, params))
}

/// Labels points by component: label = index of the component's first point (its PCL seed).
fn grid_components(points: &[[f32; 3]], tol: f32, r2: f32, s: &mut ClusterScratch) -> Option<()> {
    let n = points.len();
    let mut lo = points[0];
    let mut hi = points[0];
    for p in points {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    // Cells a hair larger than the tolerance so that rounding can never put
    // two connected points two cells apart.
    let inv = 1.0 / (tol as f64 * (1.0 + 1e-6));
    let dims: Vec<u64> = (0..3).map(|k| (((hi[k] as f64 - lo[k] as f64) * inv).floor() as u64).saturating_add(1)).collect();
    let cells = dims[0].checked_mul(dims[1])?.checked_mul(dims[2])?;
    let idx_bits = 64 - ((n as u64).max(2) - 1).leading_zeros();
    let key_bits = 64 - (cells.max(2) - 1).leading_zeros();
    if key_bits + idx_bits > 64 {
        return None;
    }
    let (dx, dxy) = (dims[0], dims[0] * dims[1]);
    let cell_of = |p: &[f32; 3]| -> [u64; 3] {
        // p ≥ lo, so truncation is floor (and needs no libm call).
        let c = |k: usize| (((p[k] as f64 - lo[k] as f64) * inv) as u64).min(dims[k] - 1);
        [c(0), c(1), c(2)]
    };
    s.keys.clear();
    s.keys.extend(points.iter().enumerate().map(|(i, p)| {
        let c = cell_of(p);
        ((c[0] + c[1] * dx + c[2] * dxy) << idx_bits) | i as u64
    }));
    radix_sort_bits(&mut s.keys, &mut s.tmp, idx_bits, key_bits);
    let mask = (1u64 << idx_bits) - 1;
    // Cells: sorted unique keys and the start of each one's run in `keys`.
    s.cell_keys.clear();
    s.cell_start.clear();
    for (j, &k) in s.keys.iter().enumerate() {
        let key = k >> idx_bits;
        if s.cell_keys.last() != Some(&key) {
            s.cell_keys.push(key);
            s.cell_start.push(j as u32);
        }
    }
    s.cell_start.push(n as u32);
    // Sorted positions → points, copied contiguous per cell for cache-friendly pair tests.
    let order: Vec<u32> = s.keys.iter().map(|&k| (k & mask) as u32).collect();
    let sorted: Vec<[f32; 3]> = order.iter().map(|&i| points[i as usize]).collect();
    s.parent.clear();
    s.parent.extend(0..n as u32); // over sorted positions
    let parent = &mut s.parent;
    // Each cell is paired with itself and its 13 neighbours of larger key: the
    // next cell of its x-row, and the three cells (i-1..i+1) of four rows
    // (dj, dk) ahead. Those rows' keys grow with the cell's key, so one cursor
    // per row walks the sorted cells once instead of a search per neighbour.
    const ROWS: [(i64, i64); 4] = [(1, 0), (-1, 1), (0, 1), (1, 1)];
    let mut cursor = [0usize; 4];
    let ncell = s.cell_keys.len();
    let keys = &s.cell_keys;
    let start = &s.cell_start;
    let range = |c: usize| start[c] as usize..start[c + 1] as usize;
    // Pass 1: pairs within each cell.
    for a in 0..ncell {
        let ra = range(a);
        for p in ra.clone() {
            for q in p + 1..ra.end {
                if d2(&sorted[p], &sorted[q]) < r2 {
                    union(parent, p as u32, q as u32);
                }
            }
        }
    }
    // A cell whose points already share one component stays so (unions only
    // merge): joining two such cells needs one close pair, not all of them.
    let mut uniform: Vec<bool> = (0..ncell)
        .map(|a| {
            let r = find(parent, start[a]);
            range(a).all(|p| find(parent, p as u32) == r)
        })
        .collect();
    // Unions the close pairs between cells a and b; with `first_only`, just the first.
    let join = |parent: &mut Vec<u32>, a: usize, b: usize, first_only: bool| {
        for p in range(a) {
            let pp = sorted[p];
            for q in range(b) {
                if d2(&pp, &sorted[q]) < r2 {
                    union(parent, p as u32, q as u32);
                    if first_only {
                        return;
                    }
                }
            }
        }
    };
    let pair = |parent: &mut Vec<u32>, uniform: &mut Vec<bool>, a: usize, b: usize| {
        if uniform[a] && uniform[b] {
            if find(parent, start[a]) != find(parent, start[b]) {
                join(parent, a, b, true);
            }
            return;
        }
        join(parent, a, b, false);
        for c in [a, b] {
            if !uniform[c] {
                let r = find(parent, start[c]);
                uniform[c] = range(c).all(|p| find(parent, p as u32) == r);
            }
        }
    };
    // Pass 2: pairs between neighbouring cells.
    for a in 0..ncell {
        let key = keys[a];
        let (ci, cj, ck) = ((key % dx) as i64, ((key / dx) % dims[1]) as i64, (key / dxy) as i64);
        if a + 1 < ncell && keys[a + 1] == key + 1 && ci + 1 < dims[0] as i64 {
            pair(parent, &mut uniform, a, a + 1);
        }
        for (r, &(dj, dk)) in ROWS.iter().enumerate() {
            let (nj, nk) = (cj + dj, ck + dk);
            if nj < 0 || nj >= dims[1] as i64 || nk >= dims[2] as i64 {
                continue;
            }
            let base = key as i64 + dj * dx as i64 + dk * dxy as i64;
            let lo = (base - (ci > 0) as i64) as u64;
            let hi = (base + (ci + 1 < dims[0] as i64) as i64) as u64;
            while cursor[r] < ncell && keys[cursor[r]] < lo {
                cursor[r] += 1;
            }
            let mut b = cursor[r];
            while b < ncell && keys[b] <= hi {
                pair(parent, &mut uniform, a, b);
                b += 1;
            }
        }
    }
    // Label each original point with the smallest original index in its component.
    let mut root_min = vec![u32::MAX; n];
    for (pos, &orig) in order.iter().enumerate() {
        let r = find(parent, pos as u32) as usize;
        root_min[r] = root_min[r].min(orig);
    }
    s.label.clear();
    s.label.resize(n, 0);
    for (pos, &orig) in order.iter().enumerate() {
        let r = find(parent, pos as u32) as usize;
        s.label[orig as usize] = root_min[r];
    }
    Some(())
}

#[inline]
fn d2(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    let (x, y, z) = (a[0] - b[0], a[1] - b[1], a[2] - b[2]);
    x * x + y * y + z * z
}

fn find(parent: &mut [u32], mut x: u32) -> u32 {
    while parent[x as usize] != x {
        let g = parent[parent[x as usize] as usize];
        parent[x as usize] = g; // path halving
        x = g;
    }
    x
}

fn union(parent: &mut [u32], a: u32, b: u32) {
    let (ra, rb) = (find(parent, a), find(parent, b));
    if ra != rb {
        let (lo, hi) = if ra < rb { (ra, rb) } else { (rb, ra) };
        parent[hi as usize] = lo;
    }
}

/// PCL's algorithm verbatim: seeds in index order, breadth-first radius searches.
fn kdtree_components(points: &[[f32; 3]], r2: f32, label: &mut Vec<u32>) {
    use kiddo::immutable::float::kdtree::ImmutableKdTree;
    let tree: ImmutableKdTree<f32, u32, 3, 32> = ImmutableKdTree::new_from_slice(points);
    let n = points.len();
    label.clear();
    label.resize(n, u32::MAX);
    let mut queue: Vec<u32> = Vec::new();
    for seed in 0..n {
        if label[seed] != u32::MAX {
            continue;
        }
        queue.clear();
        queue.push(seed as u32);
        label[seed] = seed as u32;
        let mut head = 0;
        while head < queue.len() {
            let p = points[queue[head] as usize];
            for nb in tree.within_unsorted::<kiddo::SquaredEuclidean>(&p, r2) {
                let j = nb.item as usize;
                if nb.distance < r2 && label[j] == u32::MAX {
                    label[j] = seed as u32;
                    queue.push(j as u32);
                }
            }
            head += 1;
        }
    }
}

/// Turns per-point component labels into PCL-ordered clusters.
fn collect(label: &[u32], params: &ClusterParams) -> Clusters {
    let n = label.len();
    let mut size = vec![0u32; n];
    for &l in label {
        size[l as usize] += 1;
    }
    // Components in seed order; indices pushed in index order come out ascending.
    let mut slot = vec![u32::MAX; n];
    let mut groups: Vec<Vec<u32>> = Vec::new();
    for (i, &l) in label.iter().enumerate() {
        let l = l as usize;
        let sz = size[l] as usize;
        if sz < params.min_size {
            continue;
        }
        if slot[l] == u32::MAX {
            slot[l] = groups.len() as u32;
            groups.push(Vec::with_capacity(sz));
        }
        groups[slot[l] as usize].push(i as u32);
    }
    // Stable: equal sizes keep seed order.
    groups.sort_by_key(|g| std::cmp::Reverse(g.len()));
    let split = groups.partition_point(|g| g.len() > params.max_size);
    let clusters = groups.split_off(split);
    Clusters { clusters, oversized: groups }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn blob(c: [f32; 3], n: usize, step: f32) -> Vec<[f32; 3]> {
        (0..n).map(|i| [c[0] + i as f32 * step, c[1], c[2]]).collect()
    }

    #[test]
    fn components_sizes_order_and_oversized() {
        // Interleave three chains (gap 1 cm, tolerance 2 cm) 1 m apart, plus a lone point.
        let a = blob([0.0, 0.0, 0.0], 30, 0.01);
        let b = blob([1.0, 0.0, 0.0], 12, 0.01);
        let c = blob([0.0, 1.0, 0.0], 5, 0.01);
        let mut pts = Vec::new();
        for i in 0..30 {
            for chain in [&a, &b, &c] {
                if let Some(p) = chain.get(i) {
                    pts.push(*p);
                }
            }
        }
        pts.push([5.0, 5.0, 5.0]);
        for search in [NeighbourSearch::Grid, NeighbourSearch::KdTree] {
            let p = ClusterParams { tolerance: 0.02, min_size: 5, max_size: 20, search };
            let got = euclidean_clusters(&pts, &p, &mut ClusterScratch::default()).unwrap();
            let sizes: Vec<usize> = got.clusters.iter().map(|c| c.len()).collect();
            assert_eq!(sizes, vec![12, 5], "{search:?}");
            assert_eq!(got.oversized.len(), 1);
            assert_eq!(got.oversized[0].len(), 30);
            assert!(got.clusters.iter().chain(&got.oversized).all(|c| c.windows(2).all(|w| w[0] < w[1])));
            assert!(got.clusters[0].iter().all(|&i| pts[i as usize][0] >= 1.0));
        }
    }

    #[test]
    fn distance_equal_to_tolerance_does_not_connect() {
        let pts = [[0.0, 0.0, 0.0], [0.5, 0.0, 0.0]];
        let p = ClusterParams { tolerance: 0.5, min_size: 1, max_size: 10, search: NeighbourSearch::Grid };
        assert_eq!(euclidean_clusters(&pts, &p, &mut ClusterScratch::default()).unwrap().clusters.len(), 2);
    }

    #[test]
    fn bad_params() {
        let e = ClusterParams { tolerance: 0.0, ..Default::default() }.validate().unwrap_err();
        assert!(e.to_string().contains("tolerance"), "{e}");
        let e = ClusterParams { min_size: 10, max_size: 5, ..Default::default() }.validate().unwrap_err();
        assert!(e.to_string().contains("greater than max"), "{e}");
    }
}
