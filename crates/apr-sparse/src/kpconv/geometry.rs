//! Neighbour lists and the influence of every kernel point on every neighbour, computed once
//! per layer from the coordinates (nothing here depends on features or weights).

use std::sync::Arc;

use rayon::prelude::*;

use crate::{Error, Result};

/// Radius neighbourhoods as Predator's data loader hands them to KPConv: row `i` lists the
/// support points near query `i`, closest first, padded with the *shadow* index
/// `num_supports` (a point at infinity with zero features) up to `width` columns.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Neighbors {
    num_supports: usize,
    width: usize,
    indices: Vec<u32>,
}

impl Neighbors {
    /// Lists of `width` columns, row-major; each entry is a support index `< num_supports` or
    /// the shadow index `num_supports`.
    pub fn new(num_supports: usize, width: usize, indices: Vec<u32>) -> Result<Neighbors> {
        if num_supports >= u32::MAX as usize {
            return Err(Error::invalid(
                "num_supports",
                num_supports,
                "must be below u32::MAX (the shadow index)",
            ));
        }
        if width == 0 && !indices.is_empty() {
            return Err(Error::invalid("width", 0, "rows need at least one column"));
        }
        if width > 0 && !indices.len().is_multiple_of(width) {
            return Err(Error::invalid(
                "neighbour indices",
                indices.len(),
                "length must be a multiple of the width",
            ));
        }
        if let Some(&bad) = indices.iter().find(|&&j| j as usize > num_supports) {
            return Err(Error::invalid(
                "neighbour index",
                bad,
                "must be a support index or the shadow index (num_supports)",
            ));
        }
        Ok(Neighbors {
            num_supports,
            width,
            indices,
        })
    }

    /// Lists from variable-length rows, padded with the shadow index to the longest row (or
    /// truncated to `limit` columns when given: the rows are closest first, so truncation
    /// keeps the nearest, as Predator's `neighborhood_limits` do).
    pub fn from_rows(
        num_supports: usize,
        rows: &[Vec<u32>],
        limit: Option<usize>,
    ) -> Result<Neighbors> {
        let longest = rows.iter().map(Vec::len).max().unwrap_or(0);
        let width = limit.map_or(longest, |l| l.min(longest)).max(1);
        let shadow = num_supports as u32;
        let mut indices = Vec::with_capacity(rows.len() * width);
        for r in rows {
            let n = r.len().min(width);
            indices.extend_from_slice(&r[..n]);
            indices.extend(std::iter::repeat_n(shadow, width - n));
        }
        Neighbors::new(num_supports, width, indices)
    }

    /// Number of query rows.
    pub fn num_queries(&self) -> usize {
        self.indices.len().checked_div(self.width).unwrap_or(0)
    }

    /// Number of support points (also the shadow index).
    pub fn num_supports(&self) -> usize {
        self.num_supports
    }

    /// Columns per row.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Row `i`, shadow entries included.
    pub fn row(&self, i: usize) -> &[u32] {
        &self.indices[i * self.width..(i + 1) * self.width]
    }

    /// All rows, row-major.
    pub fn indices(&self) -> &[u32] {
        &self.indices
    }

    /// Number of real (non-shadow) neighbours of row `i`.
    pub fn count(&self, i: usize) -> usize {
        self.row(i)
            .iter()
            .filter(|&&j| (j as usize) < self.num_supports)
            .count()
    }
}

/// Sparse rows of `(other index, kernel point, influence)` entries.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Influence {
    pub(crate) ptr: Vec<usize>,
    pub(crate) other: Vec<u32>,
    pub(crate) kernel: Vec<u16>,
    pub(crate) weight: Vec<f32>,
}

impl Influence {
    pub(crate) fn num_rows(&self) -> usize {
        self.ptr.len() - 1
    }

    /// The same entries grouped by `other` (`num_other` rows), each row in the order of the
    /// original rows (a stable counting sort, so sums over it run in a fixed order).
    fn transposed(&self, num_other: usize) -> Influence {
        let mut counts = vec![0usize; num_other + 1];
        for &o in &self.other {
            counts[o as usize + 1] += 1;
        }
        for i in 0..num_other {
            counts[i + 1] += counts[i];
        }
        let ptr = counts.clone();
        let n = self.other.len();
        let (mut other, mut kernel, mut weight) = (vec![0u32; n], vec![0u16; n], vec![0f32; n]);
        let mut next = counts;
        for row in 0..self.num_rows() {
            for e in self.ptr[row]..self.ptr[row + 1] {
                let o = self.other[e] as usize;
                let at = next[o];
                next[o] += 1;
                other[at] = row as u32;
                kernel[at] = self.kernel[e];
                weight[at] = self.weight[e];
            }
        }
        Influence {
            ptr,
            other,
            kernel,
            weight,
        }
    }
}

/// The fixed part of one KPConv application: for every query, the influence
/// `h_kj = max(0, 1 − ‖(s_j − q) − k_k‖ / σ)` of each kernel point `k_k` on each real
/// neighbour `s_j` (KPConv's linear influence, σ the kernel point extent), kept where it is
/// positive, by query and by support, and the neighbour lists (for the normalisation by the
/// number of neighbours with positive features).
#[derive(Debug, Clone, PartialEq)]
pub struct KpGeometry {
    pub(crate) num_kernel_points: usize,
    pub(crate) by_query: Influence,
    pub(crate) by_support: Influence,
    /// Shared with the pyramid (and the pooling) rather than copied per KPConv.
    pub(crate) neighbors: Arc<Neighbors>,
}

impl KpGeometry {
    /// The influences of `kernel_points` (relative to the query, \[m\]) with extent `extent`
    /// \[m\] on the `neighbors` of `queries` among `supports`. Computed in `f32` in the
    /// reference's order: the offset `s_j − q`, minus `k_k`, squared and summed over x, y, z,
    /// square-rooted.
    pub fn new(
        queries: &[[f32; 3]],
        supports: &[[f32; 3]],
        neighbors: &Arc<Neighbors>,
        kernel_points: &[[f32; 3]],
        extent: f32,
    ) -> Result<KpGeometry> {
        if neighbors.num_queries() != queries.len() {
            return Err(Error::invalid(
                "neighbour rows",
                neighbors.num_queries(),
                "must equal the number of query points",
            ));
        }
        if neighbors.num_supports() != supports.len() {
            return Err(Error::invalid(
                "neighbour shadow index",
                neighbors.num_supports(),
                "must equal the number of support points",
            ));
        }
        if kernel_points.is_empty() || kernel_points.len() > usize::from(u16::MAX) {
            return Err(Error::invalid(
                "kernel points",
                kernel_points.len(),
                "need between 1 and 65535",
            ));
        }
        if !(extent.is_finite() && extent > 0.0) {
            return Err(Error::invalid(
                "extent",
                extent,
                "must be a positive finite length [m]",
            ));
        }
        for (what, pts) in [
            ("query point", queries),
            ("support point", supports),
            ("kernel point", kernel_points),
        ] {
            if let Some(i) = pts.iter().position(|p| p.iter().any(|c| !c.is_finite())) {
                return Err(Error::invalid(what, i, "has a non-finite coordinate"));
            }
        }
        let extent_sq = extent * extent * (1.0 + 1e-5);
        let rows: Vec<Vec<(u32, u16, f32)>> = (0..queries.len())
            .into_par_iter()
            .with_min_len(64)
            .map(|i| {
                let q = queries[i];
                let mut out = Vec::new();
                for &j in neighbors.row(i) {
                    let Some(s) = supports.get(j as usize) else {
                        continue;
                    };
                    let d = [s[0] - q[0], s[1] - q[1], s[2] - q[2]];
                    for (k, kp) in kernel_points.iter().enumerate() {
                        let e = [d[0] - kp[0], d[1] - kp[1], d[2] - kp[2]];
                        let sq = e[0] * e[0] + e[1] * e[1] + e[2] * e[2];
                        // Past (1 + 10⁻⁵)·σ² the square root exceeds σ whatever the rounding,
                        // so w < 0: skipping those changes nothing and saves most square roots.
                        if sq > extent_sq {
                            continue;
                        }
                        let w = 1.0 - sq.sqrt() / extent;
                        if w > 0.0 {
                            out.push((j, k as u16, w));
                        }
                    }
                }
                out
            })
            .collect();
        let mut ptr = Vec::with_capacity(rows.len() + 1);
        ptr.push(0);
        let total: usize = rows.iter().map(Vec::len).sum();
        let (mut other, mut kernel, mut weight) = (
            Vec::with_capacity(total),
            Vec::with_capacity(total),
            Vec::with_capacity(total),
        );
        for r in rows {
            for (j, k, w) in r {
                other.push(j);
                kernel.push(k);
                weight.push(w);
            }
            ptr.push(other.len());
        }
        let by_query = Influence {
            ptr,
            other,
            kernel,
            weight,
        };
        let by_support = by_query.transposed(supports.len());
        Ok(KpGeometry {
            num_kernel_points: kernel_points.len(),
            by_query,
            by_support,
            neighbors: Arc::clone(neighbors),
        })
    }

    /// Number of query (output) points.
    pub fn num_queries(&self) -> usize {
        self.neighbors.num_queries()
    }

    /// Number of support (input) points.
    pub fn num_supports(&self) -> usize {
        self.neighbors.num_supports()
    }

    /// Number of kernel points.
    pub fn num_kernel_points(&self) -> usize {
        self.num_kernel_points
    }

    /// Number of positive (neighbour, kernel point) influences.
    pub fn num_influences(&self) -> usize {
        self.by_query.other.len()
    }

    /// The neighbour lists the geometry was built from.
    pub fn neighbors(&self) -> &Neighbors {
        &self.neighbors
    }

    /// For each query, `1 / max(1, n)` with `n` its real neighbours whose features sum to more
    /// than zero (KPConv's normalisation; shadow neighbours have zero features and never
    /// count). `positive[j]` says whether support `j`'s features sum to more than zero.
    pub(crate) fn inverse_counts(&self, positive: &[bool]) -> Vec<f64> {
        (0..self.num_queries())
            .map(|i| {
                let n = self
                    .neighbors
                    .row(i)
                    .iter()
                    .filter(|&&j| positive.get(j as usize).copied().unwrap_or(false))
                    .count();
                1.0 / n.max(1) as f64
            })
            .collect()
    }
}
