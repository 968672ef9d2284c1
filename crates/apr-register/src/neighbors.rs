//! Fixed-radius neighbour lists for normals and FPFH: Open3D's `KDTreeSearchParamHybrid`
//! (at most `max_nn` nearest points within `radius`) over a uniform grid.
//!
//! Every query of a descriptor pass uses the same radius, so a hash grid with cells of one
//! radius finds all candidates in the 27 cells around the query (cells farther than the radius
//! from the query are skipped); when more than `max_nn` qualify, the `max_nn` nearest by
//! (distance, index) are kept. The *set* equals [`apr_cloud::KdTree::hybrid`]'s up to exactly
//! equal distances; the order is the grid's, not sorted, because normals and FPFH are sums over
//! the set (Open3D's "skip the first neighbour" is "skip the query point" here).
//! A k-d tree must run a k-nearest query with k = `max_nn` (100 for FPFH) per point; the grid
//! is several times faster at these radii (measured in `benches/register.rs`, docs/PERFORMANCE.md).
//!
//! Lists are computed once per pass and stored flat (CSR), in parallel over fixed chunks of
//! queries and concatenated in query order, so they do not depend on the thread count.

use rustc_hash::FxHashMap as HashMap;

use rayon::prelude::*;

/// Neighbour lists in compressed-row form: neighbours of point `i` are
/// `indices[offsets[i]..offsets[i + 1]]`, in a fixed (grid) order, the point itself included.
#[derive(Debug, Clone, Default)]
pub(crate) struct NeighborLists {
    pub offsets: Vec<usize>,
    pub indices: Vec<u32>,
    pub distance_sq: Vec<f32>,
}

impl NeighborLists {
    /// Neighbour indices and squared distances \[m²\] of point `i`.
    #[inline]
    pub fn of(&self, i: usize) -> (&[u32], &[f32]) {
        let r = self.offsets[i]..self.offsets[i + 1];
        (&self.indices[r.clone()], &self.distance_sq[r])
    }
}

/// `floor(v)` as an integer without a libm call (baseline x86-64 has no `roundps`).
#[inline]
pub(crate) fn floor_i32(v: f32) -> i32 {
    let t = v as i32;
    if (t as f32) > v { t - 1 } else { t }
}

#[inline]
fn cell_of(p: &[f32; 3], inv: f32) -> [i32; 3] {
    [
        floor_i32(p[0] * inv),
        floor_i32(p[1] * inv),
        floor_i32(p[2] * inv),
    ]
}

/// Queries per parallel work item.
const CHUNK: usize = 512;

/// Hybrid search of every point of `points` against `points`. `radius` must be positive and
/// the points finite (checked by the callers).
pub(crate) fn hybrid_self(points: &[[f32; 3]], radius: f32, max_nn: usize) -> NeighborLists {
    let inv = 1.0 / radius;
    let r2 = radius * radius;
    // Sort points by cell so each cell is a contiguous range.
    let cells: Vec<[i32; 3]> = points.iter().map(|p| cell_of(p, inv)).collect();
    let mut order: Vec<u32> = (0..points.len() as u32).collect();
    order.sort_unstable_by_key(|&i| (cells[i as usize], i));
    let mut ranges: HashMap<[i32; 3], (u32, u32)> = HashMap::default();
    let mut start = 0usize;
    while start < order.len() {
        let c = cells[order[start] as usize];
        let mut end = start + 1;
        while end < order.len() && cells[order[end] as usize] == c {
            end += 1;
        }
        ranges.insert(c, (start as u32, end as u32));
        start = end;
    }
    let sorted: Vec<[f32; 3]> = order.iter().map(|&i| points[i as usize]).collect();

    let chunks: Vec<(Vec<u32>, Vec<u32>, Vec<f32>)> = (0..points.len().div_ceil(CHUNK))
        .into_par_iter()
        .map(|c| {
            let lo = c * CHUNK;
            let hi = (lo + CHUNK).min(points.len());
            let mut counts = Vec::with_capacity(hi - lo);
            let mut idx = Vec::with_capacity((hi - lo) * max_nn.min(64));
            let mut dst = Vec::with_capacity((hi - lo) * max_nn.min(64));
            let mut cand: Vec<(f32, u32)> = Vec::with_capacity(256);
            for q in &points[lo..hi] {
                cand.clear();
                let cq = cell_of(q, inv);
                // Distance from the query to the lower / upper face of its cell, per axis.
                let lo_gap: [f32; 3] = std::array::from_fn(|a| q[a] - cq[a] as f32 * radius);
                let hi_gap: [f32; 3] = std::array::from_fn(|a| (cq[a] + 1) as f32 * radius - q[a]);
                let gap = |a: usize, d: i32| match d {
                    -1 => lo_gap[a] * lo_gap[a],
                    1 => hi_gap[a] * hi_gap[a],
                    _ => 0.0,
                };
                for dx in -1..=1 {
                    for dy in -1..=1 {
                        for dz in -1..=1 {
                            // Skip cells whose nearest point is beyond the radius.
                            if gap(0, dx) + gap(1, dy) + gap(2, dz) > r2 * 1.001 {
                                continue;
                            }
                            let key = [cq[0] + dx, cq[1] + dy, cq[2] + dz];
                            if let Some(&(s, e)) = ranges.get(&key) {
                                for k in s as usize..e as usize {
                                    let p = &sorted[k];
                                    let d = [p[0] - q[0], p[1] - q[1], p[2] - q[2]];
                                    let d2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
                                    if d2 <= r2 {
                                        cand.push((d2, order[k]));
                                    }
                                }
                            }
                        }
                    }
                }
                let by = |a: &(f32, u32), b: &(f32, u32)| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1));
                if cand.len() > max_nn {
                    if max_nn == 0 {
                        cand.clear();
                    } else {
                        cand.select_nth_unstable_by(max_nn - 1, by);
                        cand.truncate(max_nn);
                    }
                }
                counts.push(cand.len() as u32);
                for &(d2, i) in &cand {
                    idx.push(i);
                    dst.push(d2);
                }
            }
            (counts, idx, dst)
        })
        .collect();

    let total: usize = chunks.iter().map(|c| c.1.len()).sum();
    let mut out = NeighborLists {
        offsets: Vec::with_capacity(points.len() + 1),
        indices: Vec::with_capacity(total),
        distance_sq: Vec::with_capacity(total),
    };
    out.offsets.push(0);
    for (counts, idx, dst) in chunks {
        for c in counts {
            let last = *out.offsets.last().unwrap_or(&0);
            out.offsets.push(last + c as usize);
        }
        out.indices.extend_from_slice(&idx);
        out.distance_sq.extend_from_slice(&dst);
    }
    out
}

/// The lists of a smaller search (`radius ≤` the lists' radius, `max_nn ≤` theirs) derived
/// from larger ones: the `max_nn` nearest by (distance, index) among the neighbours within
/// `radius`. The sets equal a fresh [`hybrid_self`] with these parameters, because the larger
/// lists hold the nearest points of every query.
pub(crate) fn restrict(lists: &NeighborLists, radius: f32, max_nn: usize) -> NeighborLists {
    let r2 = radius * radius;
    let n = lists.offsets.len().saturating_sub(1);
    let per: Vec<Vec<(f32, u32)>> = (0..n)
        .into_par_iter()
        .with_min_len(CHUNK)
        .map(|i| {
            let (idx, d2) = lists.of(i);
            let mut v: Vec<(f32, u32)> = d2
                .iter()
                .zip(idx)
                .filter(|(d, _)| **d <= r2)
                .map(|(d, j)| (*d, *j))
                .collect();
            if v.len() > max_nn {
                let by = |a: &(f32, u32), b: &(f32, u32)| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1));
                v.select_nth_unstable_by(max_nn - 1, by);
                v.truncate(max_nn);
            }
            v
        })
        .collect();
    let mut out = NeighborLists::default();
    out.offsets.push(0);
    for v in per {
        for (d, j) in v {
            out.indices.push(j);
            out.distance_sq.push(d);
        }
        out.offsets.push(out.indices.len());
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use apr_cloud::KdTree;
    use rand::{RngExt, SeedableRng};

    pub(super) fn dist(a: &[f32; 3], b: &[f32; 3]) -> f32 {
        apr_cloud::dist_sq(a, b)
    }

    #[test]
    fn floor_matches_std() {
        for v in [-2.5f32, -2.0, -0.1, 0.0, 0.3, 1.0, 7.9, -1e-9] {
            assert_eq!(floor_i32(v), v.floor() as i32, "{v}");
        }
    }

    #[test]
    fn grid_hybrid_equals_kd_tree_hybrid() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let pts: Vec<[f32; 3]> = (0..4000)
            .map(|_| {
                [
                    rng.random_range(-10.0..10.0),
                    rng.random_range(-10.0..10.0),
                    rng.random_range(-1.0..1.0),
                ]
            })
            .collect();
        let tree = KdTree::new(&pts).unwrap();
        for (radius, max_nn) in [(0.6f32, 30usize), (1.5, 100), (0.3, 5)] {
            let lists = hybrid_self(&pts, radius, max_nn);
            for i in (0..pts.len()).step_by(7) {
                let (idx, d2) = lists.of(i);
                let want = tree.hybrid(&pts[i], radius, max_nn);
                assert_eq!(idx.len(), want.len(), "point {i} r {radius}");
                let mut got: Vec<(u32, f32)> =
                    idx.iter().copied().zip(d2.iter().copied()).collect();
                got.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
                for (g, w) in got.iter().zip(&want) {
                    assert_eq!(g.1, w.distance_sq);
                    assert_eq!(
                        crate::neighbors::tests::dist(&pts[g.0 as usize], &pts[i]),
                        w.distance_sq
                    );
                }
                assert!(idx.contains(&(i as u32)));
            }
        }
        // Restricting the large lists gives the small ones (as sets).
        let big = hybrid_self(&pts, 1.5, 100);
        let small = hybrid_self(&pts, 0.6, 30);
        let derived = restrict(&big, 0.6, 30);
        for i in 0..pts.len() {
            let mut a = derived.of(i).0.to_vec();
            let mut b = small.of(i).0.to_vec();
            a.sort_unstable();
            b.sort_unstable();
            assert_eq!(a, b, "point {i}");
        }
    }
}
