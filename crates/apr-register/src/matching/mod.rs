//! Correspondences in feature space, from any `N × D` `f32` descriptor matrix (FPFH's 33,
//! learned 16–128), and the point sampling of the reference evaluations.
//!
//! * [`nearest_features`]: for each query row, its nearest reference row (squared L2; see
//!   below for the exact rule).
//! * [`match_features`]: source → target nearest neighbours, optionally **mutual** (kept only
//!   where the target's nearest source is the same point, Open3D's `mutual_filter`).
//! * [`sample_uniform`], [`sample_weighted`]: the 5000 random points of FCGF_APR
//!   `test_fcgf.py` and the overlap·saliency sampling of Predator's `lib/tester.py`
//!   (docs/REFERENCES.md: the FCGF baselines' test, Predator's KITTI test), in [`sampling`].
//!
//! The nearest-neighbour search itself (blocked brute force in register tiles, the same
//! answer on every CPU) is [`kernels`].

mod kernels;
mod sampling;

use crate::error::{Error, Result};

use kernels::brute_force;
pub use sampling::{sample_uniform, sample_weighted};

/// A row-major `N × D` descriptor matrix (owned).
#[derive(Debug, Clone, PartialEq)]
pub struct Features {
    data: Vec<f32>,
    dim: usize,
}

/// A borrowed row-major `N × D` descriptor matrix, validated (finite, `len % dim == 0`).
#[derive(Debug, Clone, Copy)]
pub struct FeatureView<'a> {
    data: &'a [f32],
    dim: usize,
}

fn validate(name: &'static str, data: &[f32], dim: usize) -> Result<()> {
    if dim == 0 {
        return Err(Error::invalid(
            "dim",
            0,
            "feature dimension must be at least 1",
        ));
    }
    if !data.len().is_multiple_of(dim) {
        return Err(Error::BadFeatureShape {
            name,
            len: data.len(),
            dim,
        });
    }
    if let Some(i) = data.iter().position(|v| !v.is_finite()) {
        return Err(Error::NonFinite {
            name,
            index: i / dim,
        });
    }
    Ok(())
}

impl Features {
    /// Wraps row-major values (`len = N · dim`). Errors on a zero dimension, a length that is
    /// not a multiple of `dim`, or a non-finite value.
    pub fn new(data: Vec<f32>, dim: usize) -> Result<Self> {
        validate("features", &data, dim)?;
        Ok(Features { data, dim })
    }

    /// Number of rows (points).
    pub fn len(&self) -> usize {
        self.data.len() / self.dim
    }

    /// Whether there are no rows.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// Descriptor dimension D.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Row `i`.
    pub fn row(&self, i: usize) -> &[f32] {
        &self.data[i * self.dim..(i + 1) * self.dim]
    }

    /// All rows in order.
    pub fn rows(&self) -> std::slice::ChunksExact<'_, f32> {
        self.data.chunks_exact(self.dim)
    }

    /// The values, row-major.
    pub fn as_slice(&self) -> &[f32] {
        &self.data
    }

    /// The rows at `indices`, in that order.
    ///
    /// # Panics
    /// If an index is out of range (indices come from the same point set).
    pub fn select(&self, indices: &[usize]) -> Features {
        let mut data = Vec::with_capacity(indices.len() * self.dim);
        for &i in indices {
            data.extend_from_slice(self.row(i));
        }
        Features {
            data,
            dim: self.dim,
        }
    }

    /// A borrowed view.
    pub fn view(&self) -> FeatureView<'_> {
        FeatureView {
            data: &self.data,
            dim: self.dim,
        }
    }
}

impl<'a> FeatureView<'a> {
    /// Validates and wraps row-major values, e.g. a network's output copied to the host.
    pub fn new(data: &'a [f32], dim: usize) -> Result<Self> {
        validate("features", data, dim)?;
        Ok(FeatureView { data, dim })
    }

    /// Number of rows.
    pub fn len(&self) -> usize {
        self.data.len() / self.dim
    }

    /// Whether there are no rows.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// Descriptor dimension D.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Row `i`.
    pub fn row(&self, i: usize) -> &'a [f32] {
        &self.data[i * self.dim..(i + 1) * self.dim]
    }
}

impl<'a> From<&'a Features> for FeatureView<'a> {
    fn from(f: &'a Features) -> Self {
        f.view()
    }
}

/// A putative point correspondence: `source` index ↔ `target` index.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Correspondence {
    /// Index into the source points.
    pub source: u32,
    /// Index into the target points.
    pub target: u32,
}

/// The nearest reference row of one query row.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FeatureNeighbor {
    /// Index of the reference row.
    pub index: u32,
    /// Squared L2 distance in feature space.
    pub distance_sq: f32,
}

fn check_pair(source: &FeatureView<'_>, target: &FeatureView<'_>) -> Result<()> {
    if source.dim != target.dim {
        return Err(Error::FeatureDimMismatch {
            source_dim: source.dim,
            target_dim: target.dim,
        });
    }
    if source.is_empty() {
        return Err(Error::TooFew {
            name: "source features",
            got: 0,
            need: 1,
        });
    }
    if target.is_empty() {
        return Err(Error::TooFew {
            name: "target features",
            got: 0,
            need: 1,
        });
    }
    if source.len() > u32::MAX as usize || target.len() > u32::MAX as usize {
        return Err(Error::invalid(
            "features",
            source.len().max(target.len()),
            "more than u32::MAX rows",
        ));
    }
    Ok(())
}

/// For each `query` row, its exact nearest `reference` row (see the module docs).
pub fn nearest_features(
    query: FeatureView<'_>,
    reference: FeatureView<'_>,
) -> Result<Vec<FeatureNeighbor>> {
    check_pair(&query, &reference)?;
    Ok(brute_force(query, reference, false).0)
}

/// Source → target nearest neighbours in feature space: one correspondence per source row
/// (Open3D's `corres_ij`), or with `mutual` only those whose target row has the same source
/// row as its own nearest neighbour. Sorted by source index.
pub fn match_features(
    source: FeatureView<'_>,
    target: FeatureView<'_>,
    mutual: bool,
) -> Result<Vec<Correspondence>> {
    check_pair(&source, &target)?;
    let (rows, cols) = brute_force(source, target, mutual);
    Ok(rows
        .iter()
        .enumerate()
        .filter(|(i, n)| !mutual || cols[n.index as usize].index as usize == *i)
        .map(|(i, n)| Correspondence {
            source: i as u32,
            target: n.index,
        })
        .collect())
}

/// Both directions of the nearest-neighbour search: `(source → target, target → source)`,
/// from one pass over the distance matrix.
pub fn nearest_features_both(
    source: FeatureView<'_>,
    target: FeatureView<'_>,
) -> Result<(Vec<FeatureNeighbor>, Vec<FeatureNeighbor>)> {
    check_pair(&source, &target)?;
    Ok(brute_force(source, target, true))
}

#[cfg(test)]
mod tests {
    use super::kernels::tests::{brute, fpfh_like};
    use super::*;

    #[test]
    fn mutual_filter_keeps_only_mutual_pairs() {
        let dim = 33;
        let a = fpfh_like(400, dim, 1);
        let b = fpfh_like(500, dim, 2);
        let va = FeatureView::new(&a, dim).unwrap();
        let vb = FeatureView::new(&b, dim).unwrap();
        let all = match_features(va, vb, false).unwrap();
        assert_eq!(all.len(), 400);
        let mutual = match_features(va, vb, true).unwrap();
        let fwd = brute(&a, &b, dim);
        let back = brute(&b, &a, dim);
        let want: Vec<Correspondence> = (0..400)
            .filter(|&i| back[fwd[i].0 as usize].0 == i as u32)
            .map(|i| Correspondence {
                source: i as u32,
                target: fwd[i].0,
            })
            .collect();
        assert_eq!(mutual, want);
        assert!(!mutual.is_empty() && mutual.len() < 400);
    }

    #[test]
    fn identical_rows_tie_to_the_lower_index() {
        let dim = 4;
        let b = vec![1.0, 2.0, 3.0, 4.0, 1.0, 2.0, 3.0, 4.0, 0.0, 0.0, 0.0, 0.0];
        let a = vec![1.0, 2.0, 3.0, 4.1];
        let got = nearest_features(
            FeatureView::new(&a, dim).unwrap(),
            FeatureView::new(&b, dim).unwrap(),
        )
        .unwrap();
        assert_eq!(got[0].index, 0);
    }

    #[test]
    fn invalid_features_are_errors() {
        assert!(matches!(
            Features::new(vec![0.0; 10], 3),
            Err(Error::BadFeatureShape {
                len: 10,
                dim: 3,
                ..
            })
        ));
        assert!(matches!(
            Features::new(vec![0.0; 10], 0),
            Err(Error::InvalidParameter { .. })
        ));
        assert!(matches!(
            Features::new(vec![0.0, f32::NAN, 0.0, 0.0], 2),
            Err(Error::NonFinite { index: 0, .. })
        ));
        let a = Features::new(vec![0.0; 6], 3).unwrap();
        let b = Features::new(vec![0.0; 6], 2).unwrap();
        assert!(matches!(
            match_features(a.view(), b.view(), true),
            Err(Error::FeatureDimMismatch { .. })
        ));
        let e = Features::new(vec![], 3).unwrap();
        assert!(matches!(
            nearest_features(a.view(), e.view()),
            Err(Error::TooFew { .. })
        ));
    }
}
