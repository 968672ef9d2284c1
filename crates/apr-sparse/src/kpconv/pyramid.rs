//! The multi-resolution input of KPFCNN, as Predator's `datasets/dataloader.py::
//! collate_fn_descriptor` builds it for one pair (docs/REFERENCES.md, the Predator rows).
//!
//! For layer `l = 0, 1, …` with radius `r_l = dl₀ · conv_radius · 2^l` (0.3 m · 4.25 · 2^l on
//! KITTI: 1.275, 2.55, 5.1, 10.2 m):
//! * `neighbors[l]`: the radius-`r_l` neighbours of the layer's points among themselves, within
//!   the same cloud, closest first, padded with the shadow index and cut to the layer's
//!   neighbour limit;
//! * below the last layer, the next layer's points are a grid subsampling of these with cell
//!   `dl_{l+1} = 2 r_l / conv_radius` (the barycentre of each occupied cell, per cloud), and
//!   `pools[l]` (next-layer points among these, radius `r_l`) and `upsamples[l]` (these among
//!   the next layer's, radius `2 r_l`) link the two.
//!
//! Grid subsampling follows the reference's C++ `grid_subsampling`: the grid is anchored at
//! `floor(min / dl) · dl` of the cloud, a point's cell is `floor((p − origin) / dl)`, and the
//! barycentre is summed in `f32` in input order. The reference emits cells in hash-map order;
//! here they come in order of their first point, so the result depends on the input alone.
//! Neighbour search is exact ([`apr_cloud::KdTree`]) with the reference's strict `d² < r²`.
//!
//! [`NeighborCalibration`] is Predator's `calibrate_neighbors`: histograms of the neighbour
//! counts of every layer over training pairs, the limit of a layer being the count below which
//! `keep_ratio` (0.8) of its points fall.

use std::sync::Arc;

use apr_cloud::KdTree;
use rayon::prelude::*;
use rustc_hash::FxHashMap;

use super::geometry::Neighbors;
use crate::{Error, Result};

/// The pyramid's settings (Predator's KITTI values by default).
#[derive(Debug, Clone, PartialEq)]
pub struct PyramidConfig {
    /// Grid of the layer-0 points \[m\] (`first_subsampling_dl`; the caller voxelizes).
    pub first_subsampling: f32,
    /// Convolution radius in units of the layer's grid \[1\] (`conv_radius`).
    pub conv_radius: f32,
    /// Number of layers \[1\] (`num_layers`).
    pub num_layers: usize,
}

impl Default for PyramidConfig {
    fn default() -> Self {
        PyramidConfig {
            first_subsampling: 0.3,
            conv_radius: 4.25,
            num_layers: 4,
        }
    }
}

impl PyramidConfig {
    /// The neighbourhood radius of layer `l` \[m\].
    pub fn radius(&self, l: usize) -> f32 {
        self.first_subsampling * self.conv_radius * (1u32 << l) as f32
    }

    fn validate(&self) -> Result<()> {
        if !(self.first_subsampling.is_finite() && self.first_subsampling > 0.0) {
            return Err(Error::invalid(
                "first_subsampling",
                self.first_subsampling,
                "must be a positive finite length [m]",
            ));
        }
        if !(self.conv_radius.is_finite() && self.conv_radius > 0.0) {
            return Err(Error::invalid(
                "conv_radius",
                self.conv_radius,
                "must be positive and finite",
            ));
        }
        if self.num_layers == 0 || self.num_layers > 16 {
            return Err(Error::invalid(
                "num_layers",
                self.num_layers,
                "must be between 1 and 16",
            ));
        }
        Ok(())
    }
}

/// One resolution of the pyramid.
#[derive(Debug, Clone, PartialEq)]
pub struct PyramidLayer {
    /// The points of every cloud, stacked in cloud order.
    pub points: Vec<[f32; 3]>,
    /// Points per cloud.
    pub lengths: Vec<usize>,
    /// Neighbourhood radius `r_l` \[m\].
    pub radius: f32,
    /// Radius-`r_l` neighbours among this layer's points.
    pub neighbors: Arc<Neighbors>,
    /// For the next layer's points, their radius-`r_l` neighbours among these (`None` on the
    /// last layer).
    pub pools: Option<Arc<Neighbors>>,
    /// For these points, their radius-`2 r_l` neighbours among the next layer's (`None` on
    /// the last layer).
    pub upsamples: Option<Arc<Neighbors>>,
}

/// The input pyramid of a batch of clouds (Predator: the source and the target of a pair).
#[derive(Debug, Clone, PartialEq)]
pub struct Pyramid {
    /// Layers from the finest.
    pub layers: Vec<PyramidLayer>,
}

/// The barycentres of the occupied cells of a grid of `dl` \[m\] (see the module docs).
pub fn grid_subsample(points: &[[f32; 3]], dl: f32) -> Result<Vec<[f32; 3]>> {
    if !(dl.is_finite() && dl > 0.0) {
        return Err(Error::invalid(
            "subsampling grid",
            dl,
            "must be a positive finite length [m]",
        ));
    }
    if let Some(i) = points.iter().position(|p| p.iter().any(|c| !c.is_finite())) {
        return Err(Error::invalid("point", i, "has a non-finite coordinate"));
    }
    let Some(first) = points.first() else {
        return Ok(Vec::new());
    };
    let mut lo = *first;
    for p in points {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
        }
    }
    let origin = lo.map(|m| (m * (1.0 / dl)).floor() * dl);
    let mut cells: FxHashMap<[i64; 3], usize> = FxHashMap::default();
    let mut sums: Vec<([f32; 3], u32)> = Vec::new();
    for p in points {
        let key = [0, 1, 2].map(|a| ((p[a] - origin[a]) / dl).floor() as i64);
        let slot = *cells.entry(key).or_insert_with(|| {
            sums.push(([0.0; 3], 0));
            sums.len() - 1
        });
        let (s, n) = &mut sums[slot];
        for a in 0..3 {
            s[a] += p[a];
        }
        *n += 1;
    }
    Ok(sums
        .into_iter()
        .map(|(s, n)| {
            let f = 1.0 / n as f32;
            s.map(|v| v * f)
        })
        .collect())
}

fn offsets(lengths: &[usize]) -> Vec<usize> {
    let mut o = Vec::with_capacity(lengths.len() + 1);
    o.push(0);
    for l in lengths {
        o.push(o.last().copied().unwrap_or(0) + l);
    }
    o
}

/// Stacked clouds with one k-d tree per cloud, built once and searched as often as a layer
/// needs (its own neighbours, the pooling from it, the upsampling onto it).
struct Indexed<'a> {
    points: &'a [[f32; 3]],
    offsets: Vec<usize>,
    trees: Vec<Option<KdTree>>,
}

impl<'a> Indexed<'a> {
    fn new(points: &'a [[f32; 3]], lengths: &[usize]) -> Result<Indexed<'a>> {
        let offsets = offsets(lengths);
        if offsets.last() != Some(&points.len()) {
            return Err(Error::invalid(
                "batch lengths",
                format!("{lengths:?}"),
                "must add up to the number of points",
            ));
        }
        let trees = offsets
            .windows(2)
            .map(|w| {
                let cloud = &points[w[0]..w[1]];
                (!cloud.is_empty())
                    .then(|| KdTree::new(cloud))
                    .transpose()
                    .map_err(|e| Error::invalid("support points", e, "cannot be indexed"))
            })
            .collect::<Result<_>>()?;
        Ok(Indexed {
            points,
            offsets,
            trees,
        })
    }

    /// For each point of `queries` (stacked as `query_offsets`, cloud for cloud with these),
    /// the points of the same cloud strictly within `radius`, closest first.
    fn within(
        &self,
        queries: &[[f32; 3]],
        query_offsets: &[usize],
        radius: f32,
        limit: Option<usize>,
    ) -> Result<Neighbors> {
        if query_offsets.len() != self.offsets.len() {
            return Err(Error::invalid(
                "batch lengths",
                format!("{} vs {}", query_offsets.len() - 1, self.offsets.len() - 1),
                "queries and supports must come in the same number of clouds",
            ));
        }
        let r2 = radius * radius;
        let mut rows: Vec<Vec<u32>> = Vec::with_capacity(queries.len());
        for (b, tree) in self.trees.iter().enumerate() {
            let qs = &queries[query_offsets[b]..query_offsets[b + 1]];
            let Some(tree) = tree else {
                rows.extend(std::iter::repeat_n(Vec::new(), qs.len()));
                continue;
            };
            let first = self.offsets[b];
            rows.par_extend(tree.within_batch(qs, radius).into_par_iter().map(|v| {
                v.into_iter()
                    .filter(|n| n.distance_sq < r2)
                    .map(|n| (first + n.index as usize) as u32)
                    .collect::<Vec<u32>>()
            }));
        }
        Neighbors::from_rows(self.points.len(), &rows, limit)
    }
}

/// For each query, its supports within `radius` (strictly) in the same cloud, closest first
/// (ties by index), as stacked indices; cut to `limit` columns when given.
pub fn batch_neighbors(
    queries: &[[f32; 3]],
    query_lengths: &[usize],
    supports: &[[f32; 3]],
    support_lengths: &[usize],
    radius: f32,
    limit: Option<usize>,
) -> Result<Neighbors> {
    let qo = offsets(query_lengths);
    if qo.last() != Some(&queries.len()) {
        return Err(Error::invalid(
            "batch lengths",
            format!("{query_lengths:?}"),
            "must add up to the number of query points",
        ));
    }
    Indexed::new(supports, support_lengths)?.within(queries, &qo, radius, limit)
}

/// Builds the pyramid of `clouds` (their layer-0 points, already on the first grid), cutting
/// layer `l`'s neighbour lists to `limits[l]` when given.
pub fn build_pyramid(
    clouds: &[&[[f32; 3]]],
    config: &PyramidConfig,
    limits: Option<&[usize]>,
) -> Result<Pyramid> {
    config.validate()?;
    if let Some(l) = limits
        && l.len() != config.num_layers
    {
        return Err(Error::invalid(
            "neighbour limits",
            l.len(),
            "need one limit per layer",
        ));
    }
    if let Some(b) = clouds.iter().position(|c| c.is_empty()) {
        return Err(Error::invalid("cloud", b, "has no points"));
    }
    // The points of every layer: each the grid subsampling of the one before, cloud by cloud.
    let mut levels: Vec<(Vec<[f32; 3]>, Vec<usize>)> = vec![(
        clouds.iter().flat_map(|c| c.iter().copied()).collect(),
        clouds.iter().map(|c| c.len()).collect(),
    )];
    for l in 0..config.num_layers - 1 {
        let dl = 2.0 * config.radius(l) / config.conv_radius;
        let (points, lengths) = &levels[l];
        let o = offsets(lengths);
        let (mut next_points, mut next_lengths) = (Vec::new(), Vec::with_capacity(lengths.len()));
        for w in o.windows(2) {
            let sub = grid_subsample(&points[w[0]..w[1]], dl)?;
            next_lengths.push(sub.len());
            next_points.extend(sub);
        }
        levels.push((next_points, next_lengths));
    }
    // One set of trees per layer serves its neighbours, the pooling from it and the
    // upsampling onto it.
    let indexed: Vec<Indexed<'_>> = levels
        .iter()
        .map(|(p, n)| Indexed::new(p, n))
        .collect::<Result<_>>()?;
    let mut links = Vec::with_capacity(config.num_layers);
    for l in 0..config.num_layers {
        let r = config.radius(l);
        let limit = limits.map(|v| v[l]);
        let here = &indexed[l];
        let neighbors = here.within(here.points, &here.offsets, r, limit)?;
        let (pools, upsamples) = match indexed.get(l + 1) {
            Some(next) => (
                Some(Arc::new(here.within(
                    next.points,
                    &next.offsets,
                    r,
                    limit,
                )?)),
                Some(Arc::new(next.within(
                    here.points,
                    &here.offsets,
                    2.0 * r,
                    limit,
                )?)),
            ),
            None => (None, None),
        };
        links.push((r, Arc::new(neighbors), pools, upsamples));
    }
    drop(indexed);
    Ok(Pyramid {
        layers: levels
            .into_iter()
            .zip(links)
            .map(
                |((points, lengths), (radius, neighbors, pools, upsamples))| PyramidLayer {
                    points,
                    lengths,
                    radius,
                    neighbors,
                    pools,
                    upsamples,
                },
            )
            .collect(),
    })
}

/// Predator's neighbour-limit calibration (`calibrate_neighbors`).
#[derive(Debug, Clone, PartialEq)]
pub struct NeighborCalibration {
    hist: Vec<Vec<u64>>,
}

impl NeighborCalibration {
    /// Histogram size of the reference: `ceil(4/3 · π · (deform_radius + 1)³)` (905 for
    /// `deform_radius` = 5).
    pub fn histogram_size(deform_radius: f32) -> usize {
        (4.0 / 3.0 * std::f64::consts::PI * (f64::from(deform_radius) + 1.0).powi(3)).ceil()
            as usize
    }

    /// Empty histograms of `size` bins for `num_layers` layers. Build the pyramids it is fed
    /// with limits of `size` on every layer, as the reference does.
    pub fn new(num_layers: usize, size: usize) -> NeighborCalibration {
        NeighborCalibration {
            hist: vec![vec![0; size]; num_layers],
        }
    }

    /// Adds the neighbour counts of every point of every layer of `pyramid`; counts of the
    /// histogram size or more are dropped (`np.bincount(…)[:hist_n]`).
    pub fn add(&mut self, pyramid: &Pyramid) -> Result<()> {
        if pyramid.layers.len() != self.hist.len() {
            return Err(Error::invalid(
                "pyramid layers",
                pyramid.layers.len(),
                "differ from the calibration's",
            ));
        }
        for (h, layer) in self.hist.iter_mut().zip(&pyramid.layers) {
            let size = h.len();
            for i in 0..layer.neighbors.num_queries() {
                let n = layer.neighbors.count(i);
                if n < size {
                    h[n] += 1;
                }
            }
        }
        Ok(())
    }

    /// The fewest points counted in any layer (the reference stops once this exceeds 2000).
    pub fn min_samples(&self) -> u64 {
        self.hist
            .iter()
            .map(|h| h.iter().sum::<u64>())
            .min()
            .unwrap_or(0)
    }

    /// Per layer, the number of histogram bins whose cumulative count stays below
    /// `keep_ratio` of the layer's total (`np.sum(cumsum < keep_ratio · cumsum[-1], 0)`).
    pub fn limits(&self, keep_ratio: f64) -> Vec<usize> {
        self.hist
            .iter()
            .map(|h| {
                let total: u64 = h.iter().sum();
                let bound = keep_ratio * total as f64;
                let mut c = 0u64;
                h.iter()
                    .filter(|&&v| {
                        c += v;
                        (c as f64) < bound
                    })
                    .count()
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_subsampling_takes_cell_barycentres_on_the_anchored_grid() {
        // dl = 1: origin floor(min) = (−1, 0, 0). Cells: (0.2, 0.2, 0.2) and (0.6, 0.4, 0.2)
        // share cell (1, 0, 0); (−0.5, 0.1, 0.1) is cell (0, 0, 0); (1.5, 0, 0) is (2, 0, 0).
        let p = [
            [0.2f32, 0.2, 0.2],
            [-0.5, 0.1, 0.1],
            [0.6, 0.4, 0.2],
            [1.5, 0.0, 0.0],
        ];
        let s = grid_subsample(&p, 1.0).unwrap();
        assert_eq!(s.len(), 3);
        let close = |a: [f32; 3], b: [f32; 3]| (0..3).all(|i| (a[i] - b[i]).abs() < 1e-6);
        assert!(close(s[0], [0.4, 0.3, 0.2]), "{:?}", s[0]);
        assert!(close(s[1], [-0.5, 0.1, 0.1]));
        assert!(close(s[2], [1.5, 0.0, 0.0]));
        // The anchor: with a minimum of 0.6 and dl = 0.5 the origin is 0.5, so 0.6 and 0.95
        // share a cell while 1.05 does not.
        let s =
            grid_subsample(&[[0.6, 0.0, 0.0], [0.95, 0.0, 0.0], [1.05, 0.0, 0.0]], 0.5).unwrap();
        assert_eq!(s.len(), 2);
        assert!(grid_subsample(&p, 0.0).is_err());
        assert!(grid_subsample(&[[f32::NAN, 0.0, 0.0]], 1.0).is_err());
        assert!(grid_subsample(&[], 1.0).unwrap().is_empty());
    }

    #[test]
    fn neighbours_stay_in_their_cloud_closest_first_strictly_inside() {
        // Two clouds of the same three points; radius exactly 1 excludes the point at 1.
        let a = [[0.0f32, 0.0, 0.0], [0.5, 0.0, 0.0], [1.0, 0.0, 0.0]];
        let pts: Vec<[f32; 3]> = a.iter().chain(a.iter()).copied().collect();
        let n = batch_neighbors(&pts, &[3, 3], &pts, &[3, 3], 1.0, None).unwrap();
        assert_eq!(n.num_supports(), 6);
        assert_eq!(n.width(), 3);
        assert_eq!(n.row(0), &[0, 1, 6]);
        assert_eq!(n.row(1), &[1, 0, 2]);
        assert_eq!(n.row(3), &[3, 4, 6]);
        assert_eq!(n.row(4), &[4, 3, 5]);
        // Cut to two columns: the nearest stay.
        let n = batch_neighbors(&pts, &[3, 3], &pts, &[3, 3], 1.0, Some(2)).unwrap();
        assert_eq!(n.row(4), &[4, 3]);
        assert!(batch_neighbors(&pts, &[3, 2], &pts, &[3, 3], 1.0, None).is_err());
    }

    #[test]
    fn the_pyramid_has_the_reference_radii_and_links() {
        // A 12 m × 12 m × 2 m block of points on a 0.3 m grid, as two clouds.
        let mut a = Vec::new();
        for i in 0..40i32 {
            for j in 0..40i32 {
                for k in 0..7i32 {
                    // A quarter cell off the grid lines, so no point lies on a cell boundary.
                    let c = |n: i32| (n as f32 + 0.25) * 0.3;
                    a.push([c(i), c(j), c(k)]);
                }
            }
        }
        let b: Vec<[f32; 3]> = a.iter().map(|p| [p[0] + 100.0, p[1], p[2]]).collect();
        let cfg = PyramidConfig::default();
        let p = build_pyramid(&[&a, &b], &cfg, None).unwrap();
        assert_eq!(p.layers.len(), 4);
        let radii: Vec<f32> = p.layers.iter().map(|l| l.radius).collect();
        for (r, want) in radii.iter().zip([1.275, 2.55, 5.1, 10.2]) {
            assert!((r - want).abs() < 1e-5);
        }
        for (l, layer) in p.layers.iter().enumerate() {
            assert_eq!(layer.points.len(), layer.lengths.iter().sum::<usize>());
            // No neighbour crosses clouds (they are 100 m apart).
            let n0 = layer.lengths[0];
            for i in 0..layer.points.len() {
                for &j in layer.neighbors.row(i) {
                    if (j as usize) < layer.points.len() {
                        assert_eq!((i < n0), ((j as usize) < n0));
                    }
                }
            }
            assert_eq!(layer.pools.is_some(), l < 3);
            if let (Some(pools), Some(ups)) = (&layer.pools, &layer.upsamples) {
                let next = &p.layers[l + 1];
                assert!(next.points.len() < layer.points.len());
                assert_eq!(pools.num_queries(), next.points.len());
                assert_eq!(pools.num_supports(), layer.points.len());
                assert_eq!(ups.num_queries(), layer.points.len());
                assert_eq!(ups.num_supports(), next.points.len());
                // Every fine point has a coarse neighbour within 2 r (its cell's barycentre).
                assert!((0..ups.num_queries()).all(|i| ups.count(i) > 0));
            }
        }
        // Layer 1 is the 0.6 m grid of layer 0: 20 × 20 × 4 cells per cloud.
        assert_eq!(p.layers[1].lengths[0], 20 * 20 * 4);
        // An interior layer-0 point has the lattice points within 1.275 m (4.25 cells).
        let interior = (20 * 40 + 20) * 7 + 3;
        let count = p.layers[0].neighbors.count(interior);
        let mut want = 0;
        for i in -5i32..=5 {
            for j in -5i32..=5 {
                for k in -3i32..=3 {
                    let d2 = ((i * i + j * j + k * k) as f32) * 0.09;
                    if d2 < 1.275 * 1.275 {
                        want += 1;
                    }
                }
            }
        }
        assert_eq!(count, want);
        // Limits cut every list.
        let cut = build_pyramid(&[&a, &b], &cfg, Some(&[10, 9, 8, 7])).unwrap();
        assert_eq!(cut.layers[0].neighbors.width(), 10);
        assert_eq!(cut.layers[3].neighbors.width(), 7);
        assert!(build_pyramid(&[&a, &[]], &cfg, None).is_err());
        assert!(build_pyramid(&[&a], &cfg, Some(&[1, 2])).is_err());
    }

    #[test]
    fn calibration_keeps_the_reference_percentile() {
        assert_eq!(NeighborCalibration::histogram_size(5.0), 905);
        let mut c = NeighborCalibration::new(1, 10);
        // Counts 1 ×4, 2 ×4, 5 ×2, and 12 (dropped: past the histogram).
        let rows: Vec<Vec<u32>> = [1usize, 1, 1, 1, 2, 2, 2, 2, 5, 5, 12]
            .iter()
            .map(|&n| (0..n as u32).collect())
            .collect();
        let n = Neighbors::from_rows(20, &rows, None).unwrap();
        let layer = PyramidLayer {
            points: vec![[0.0; 3]; rows.len()],
            lengths: vec![rows.len()],
            radius: 1.0,
            neighbors: Arc::new(n),
            pools: None,
            upsamples: None,
        };
        c.add(&Pyramid {
            layers: vec![layer],
        })
        .unwrap();
        assert_eq!(c.min_samples(), 10);
        // cumsum over bins 0..10: 0, 4, 8, 8, 8, 10, …; 0.8 · 10 = 8: bins with cumsum < 8
        // are 0 and 1, so the limit is 2.
        assert_eq!(c.limits(0.8), vec![2]);
        assert_eq!(c.limits(1.0), vec![5]);
    }
}
