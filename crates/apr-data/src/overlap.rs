//! Overlap ratios of ground-truth-aligned pairs, and the low-overlap selection of LoKITTI /
//! LoNuScenes (paper §5: "pairs with ≤ 30 % overlap, following 3DLoMatch").
//!
//! # The formula, and why
//!
//! The published lists come without the code that computed their overlaps (docs/REFERENCES.md,
//! the row on how the low-overlap lists were made), so the formula is a choice. The default
//! ([`OverlapConfig::default`]) is FCGF's `compute_overlap_ratio(pcd0, pcd1, T, voxel)`
//! (`util/pointcloud.py`) at the KITTI voxel:
//!
//! 1. both scans are voxel-downsampled at `v = 0.3 m` (Open3D centroids);
//! 2. the source is mapped into the target by the ground truth `T = P(t1)⁻¹ · P(t0)`;
//! 3. `ρ(A→B)` = the fraction of points of A with a point of B within `r = 0.3 m`;
//! 4. the overlap is `max(ρ(src→tgt), ρ(tgt→src))`.
//!
//! Reasons: (a) it is the overlap function of the codebase APR's FCGF branch is built on, so the
//! author had it at hand; (b) it works on the 0.3 m voxels the networks see, so "30 %" means 30 %
//! of what the feature extractor is given, the sense of 3DLoMatch, whose ratio Predator computes
//! on the voxelized fragments with a radius of a few voxels (`scripts/cal_overlap.py`:
//! `voxel_down_sample(0.01)`, radius 0.03 m, fraction of the source); (c) it is symmetric, so a
//! pair's overlap does not depend on which frame is called the source, and the `max` makes the
//! selection conservative: a pair is low-overlap only if neither scan sees more than 30 % of
//! itself in the other. The other hint, Predator's `get_overlap_ratio(src, tgt, 0.03)` imported
//! (but never called) by GCL-KPConv, uses a 3 cm radius tuned to 3DMatch's 2.5 cm voxels; on
//! 0.3 m KITTI voxels it would call almost every pair low-overlap and select nothing. The
//! measured curve on real KITTI frames is in `docs/ARCHITECTURE.md` (apr-data section).
//!
//! Every part of the formula is a field of [`OverlapConfig`], so the alternatives (one
//! direction, the minimum, raw points, another radius) are one setting away.

use std::sync::Arc;

use apr_cloud::{PointCloud, Pose, dist_sq, transform_points};
use rayon::prelude::*;
use rustc_hash::FxHashMap;
use serde::{Deserialize, Serialize};

use crate::frame_cache::FrameCache;
use crate::{Error, Result, Sequence};

/// Which directional ratios make the overlap.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OverlapDirection {
    /// `max(ρ(src→tgt), ρ(tgt→src))` (FCGF `compute_overlap_ratio`).
    Max,
    /// `min` of the two.
    Min,
    /// Their mean.
    Mean,
    /// `ρ(src→tgt)` only (Predator `get_overlap_ratio`).
    SourceToTarget,
    /// `ρ(tgt→src)` only.
    TargetToSource,
}

impl OverlapDirection {
    /// Every direction, in the order of the variants.
    pub const ALL: [OverlapDirection; 5] = [
        OverlapDirection::Max,
        OverlapDirection::Min,
        OverlapDirection::Mean,
        OverlapDirection::SourceToTarget,
        OverlapDirection::TargetToSource,
    ];

    /// The name on command lines: `max`, `min`, `mean`, `source-to-target`,
    /// `target-to-source`.
    pub fn name(self) -> &'static str {
        match self {
            OverlapDirection::Max => "max",
            OverlapDirection::Min => "min",
            OverlapDirection::Mean => "mean",
            OverlapDirection::SourceToTarget => "source-to-target",
            OverlapDirection::TargetToSource => "target-to-source",
        }
    }
}

impl std::fmt::Display for OverlapDirection {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for OverlapDirection {
    type Err = String;

    /// Parses [`OverlapDirection::name`]; anything else is an error listing the names.
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        OverlapDirection::ALL
            .into_iter()
            .find(|d| d.name() == s)
            .ok_or_else(|| {
                format!(
                    "`{s}`: expected one of {}",
                    OverlapDirection::ALL.map(|d| d.name()).join(", ")
                )
            })
    }
}

/// How scans are thinned before the ratio is counted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OverlapDownsample {
    /// Open3D `voxel_down_sample` (centroids), as FCGF's function.
    Centroid,
    /// One raw point per voxel (MinkowskiEngine quantization).
    FirstPoint,
    /// The raw scan.
    None,
}

/// The overlap formula (module docs). Default: FCGF's `compute_overlap_ratio` at 0.3 m.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OverlapConfig {
    /// Voxel edge of the downsampling \[m\].
    pub voxel_size: f32,
    /// Downsampling flavour.
    pub downsample: OverlapDownsample,
    /// A point overlaps when the other scan has a point within this distance \[m\].
    pub radius: f32,
    /// How the two directional ratios combine.
    pub direction: OverlapDirection,
}

impl Default for OverlapConfig {
    fn default() -> Self {
        OverlapConfig {
            voxel_size: 0.3,
            downsample: OverlapDownsample::Centroid,
            radius: 0.3,
            direction: OverlapDirection::Max,
        }
    }
}

impl OverlapConfig {
    /// One line recording every parameter, for pair-list headers.
    pub fn describe(&self) -> String {
        format!(
            "overlap voxel={} downsample={:?} radius={} direction={:?}",
            self.voxel_size, self.downsample, self.radius, self.direction
        )
    }

    fn validate(&self) -> Result<()> {
        if !(self.radius.is_finite() && self.radius > 0.0) {
            return Err(Error::invalid(
                "radius",
                self.radius,
                "must be a positive finite length [m]",
            ));
        }
        if self.downsample != OverlapDownsample::None
            && !(self.voxel_size.is_finite() && self.voxel_size > 0.0)
        {
            return Err(Error::invalid(
                "voxel_size",
                self.voxel_size,
                "must be a positive finite length [m]",
            ));
        }
        Ok(())
    }
}

/// "Is there a point within `r`?" over a hash grid of cells of edge `2r`.
///
/// A ball of radius `r` about a query meets at most a 2 × 2 × 2 block of `2r` cells (the
/// neighbours on the query's side of its cell's mid-planes), so a query visits 8 cells (27 in
/// the worst tie) and stops at the first hit.
/// This fixed-radius test is the whole of what an overlap ratio needs; on 20k-point KITTI
/// scans it measured several times faster than exact nearest-neighbour queries, which must
/// search far for the many points without a partner (docs/PERFORMANCE.md). The answer equals
/// `nearest(q).distance_sq <= r²` exactly.
#[derive(Debug, Clone)]
pub struct RadiusGrid {
    radius: f32,
    inv_cell: f32,
    cells: FxHashMap<u64, (u32, u32)>,
    points: Vec<[f32; 3]>,
}

#[inline]
fn cell_key(c: [i64; 3]) -> u64 {
    // 21 bits per axis; far-apart cells that wrap onto one key only add candidates, which the
    // exact distance test then rejects.
    let f = |v: i64| (v as u64) & 0x1f_ffff;
    f(c[0]) | (f(c[1]) << 21) | (f(c[2]) << 42)
}

impl RadiusGrid {
    /// Indexes `points` for queries of radius `radius` \[m\] (> 0, finite; points finite).
    pub fn new(points: &[[f32; 3]], radius: f32) -> Result<RadiusGrid> {
        if !(radius.is_finite() && radius > 0.0) {
            return Err(Error::invalid(
                "radius",
                radius,
                "must be a positive finite length [m]",
            ));
        }
        apr_cloud::check_finite(points)?;
        let inv_cell = 1.0 / (2.0 * radius);
        let cell_of = |p: &[f32; 3]| p.map(|v| (v * inv_cell).floor() as i64);
        let mut keyed: Vec<(u64, [f32; 3])> =
            points.iter().map(|p| (cell_key(cell_of(p)), *p)).collect();
        keyed.sort_unstable_by_key(|k| k.0);
        let mut cells = FxHashMap::default();
        cells.reserve(keyed.len() / 4);
        let mut start = 0usize;
        while start < keyed.len() {
            let key = keyed[start].0;
            let mut end = start + 1;
            while end < keyed.len() && keyed[end].0 == key {
                end += 1;
            }
            cells.insert(key, (start as u32, (end - start) as u32));
            start = end;
        }
        Ok(RadiusGrid {
            radius,
            inv_cell,
            cells,
            points: keyed.into_iter().map(|k| k.1).collect(),
        })
    }

    /// Number of indexed points.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether nothing is indexed.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Whether some indexed point lies within the radius of `q` (inclusive).
    #[inline]
    pub fn any_within(&self, q: &[f32; 3]) -> bool {
        let r2 = self.radius * self.radius;
        // A point within r has its scaled coordinate within 0.5 of the query's; the margin
        // covers the rounding of the products, so the block is 2 cells per axis (3 at a tie).
        const MARGIN: f32 = 1e-4;
        let s = q.map(|v| v * self.inv_cell);
        let lo = s.map(|v| (v - 0.5 - MARGIN).floor() as i64);
        let hi = s.map(|v| (v + 0.5 + MARGIN).floor() as i64);
        for x in lo[0]..=hi[0] {
            for y in lo[1]..=hi[1] {
                for z in lo[2]..=hi[2] {
                    if let Some(&(start, len)) = self.cells.get(&cell_key([x, y, z])) {
                        let pts = &self.points[start as usize..(start + len) as usize];
                        if pts.iter().any(|p| dist_sq(p, q) <= r2) {
                            return true;
                        }
                    }
                }
            }
        }
        false
    }

    /// The fraction of `source` points that have a point within the radius after mapping by
    /// `target_from_source` (0 for an empty source): `apr_cloud::overlap_ratio`'s definition.
    pub fn ratio(&self, source: &[[f32; 3]], target_from_source: &Pose) -> f64 {
        if source.is_empty() {
            return 0.0;
        }
        let mut moved = source.to_vec();
        transform_points(&mut moved, target_from_source);
        let hits = moved.iter().filter(|q| self.any_within(q)).count();
        hits as f64 / source.len() as f64
    }
}

/// A scan thinned and indexed for overlap queries.
#[derive(Debug)]
pub struct PreparedScan {
    /// The thinned points.
    pub points: Vec<[f32; 3]>,
    /// A fixed-radius grid over them (radius = [`OverlapConfig::radius`]).
    pub grid: RadiusGrid,
}

/// Thins and indexes one scan.
pub fn prepare_scan(cloud: &PointCloud, config: &OverlapConfig) -> Result<PreparedScan> {
    config.validate()?;
    let points = match config.downsample {
        OverlapDownsample::Centroid => apr_cloud::voxel::voxel_downsample(
            &PointCloud::new(cloud.positions().to_vec()),
            config.voxel_size,
        )?
        .into_positions(),
        OverlapDownsample::FirstPoint => {
            let q = apr_cloud::voxel::quantize(cloud.positions(), config.voxel_size)?;
            q.indices
                .iter()
                .map(|&i| cloud.positions()[i as usize])
                .collect()
        }
        OverlapDownsample::None => cloud.positions().to_vec(),
    };
    let grid = RadiusGrid::new(&points, config.radius)?;
    Ok(PreparedScan { points, grid })
}

/// The overlap of two prepared scans under `target_from_source`.
pub fn prepared_overlap(
    source: &PreparedScan,
    target: &PreparedScan,
    target_from_source: &Pose,
    config: &OverlapConfig,
) -> Result<f64> {
    config.validate()?;
    if source.grid.radius != config.radius || target.grid.radius != config.radius {
        return Err(Error::invalid(
            "radius",
            config.radius,
            "the scans were prepared for another radius",
        ));
    }
    let fwd = || target.grid.ratio(&source.points, target_from_source);
    let bwd = || {
        source
            .grid
            .ratio(&target.points, &target_from_source.inverse())
    };
    Ok(match config.direction {
        OverlapDirection::SourceToTarget => fwd(),
        OverlapDirection::TargetToSource => bwd(),
        OverlapDirection::Max => fwd().max(bwd()),
        OverlapDirection::Min => fwd().min(bwd()),
        OverlapDirection::Mean => 0.5 * (fwd() + bwd()),
    })
}

/// The overlap of two scans under `target_from_source` (module docs).
pub fn pair_overlap(
    source: &PointCloud,
    target: &PointCloud,
    target_from_source: &Pose,
    config: &OverlapConfig,
) -> Result<f64> {
    let s = prepare_scan(source, config)?;
    let t = prepare_scan(target, config)?;
    prepared_overlap(&s, &t, target_from_source, config)
}

/// Overlaps of many pairs `(t0, t1)` (positions) of one sequence under its poses, in parallel
/// over pairs; prepared scans are cached (`cache_capacity` scans), so frames shared by several
/// pairs are thinned once. `on_done` is called once per finished pair (for progress bars).
pub fn sequence_overlaps(
    sequence: &Sequence,
    pairs: &[(usize, usize)],
    config: &OverlapConfig,
    cache_capacity: usize,
    on_done: &(dyn Fn() + Sync),
) -> Result<Vec<f64>> {
    config.validate()?;
    let cache: FrameCache<PreparedScan> = FrameCache::new(cache_capacity);
    let prepared = |i: usize| -> Result<Arc<PreparedScan>> {
        cache.get_or_load(i, || {
            let frame = sequence.frame(i)?;
            prepare_scan(&frame, config)
        })
    };
    pairs
        .par_iter()
        .map(|&(t0, t1)| {
            let s = prepared(t0)?;
            let t = prepared(t1)?;
            let o = prepared_overlap(&s, &t, &sequence.relative_pose(t0, t1), config)?;
            on_done();
            Ok(o)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn directions_round_trip_their_names() {
        for d in OverlapDirection::ALL {
            assert_eq!(d.name().parse::<OverlapDirection>(), Ok(d));
        }
        let e = "both".parse::<OverlapDirection>().unwrap_err();
        assert!(
            e.contains("`both`") && e.contains("source-to-target"),
            "{e}"
        );
    }

    /// A 20 m × 20 m floor sampled every 0.1 m, centred `shift_x` m behind the sensor.
    fn floor(shift_x: f32) -> PointCloud {
        let mut pts = Vec::new();
        for i in 0..200 {
            for j in 0..200 {
                pts.push([i as f32 * 0.1 - 10.0 - shift_x, j as f32 * 0.1 - 10.0, -1.7]);
            }
        }
        PointCloud::new(pts)
    }

    #[test]
    fn overlap_follows_the_shift() {
        let cfg = OverlapConfig::default();
        // Two sensors `shift` m apart, each seeing the 20 m floor patch centred on itself.
        let a = floor(0.0);
        let b = floor(0.0);
        for shift in [0.0f64, 5.0, 10.0, 15.0] {
            let b_from_a = Pose::translation(-shift, 0.0, 0.0);
            let o = pair_overlap(&a, &b, &b_from_a, &cfg).unwrap();
            let expected = (20.0 - shift) / 20.0;
            assert!(
                (o - expected).abs() < 0.04,
                "shift {shift}: {o} vs {expected}"
            );
        }
        // The ratio is measured after alignment: the identity would call them identical.
        assert!(pair_overlap(&a, &b, &Pose::identity(), &cfg).unwrap() > 0.99);
    }

    #[test]
    fn radius_grid_agrees_with_exact_nearest_neighbours() {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let pts: Vec<[f32; 3]> = (0..3000)
            .map(|_| std::array::from_fn(|_| rng.random_range(-4.0f32..4.0)))
            .collect();
        // Queries near, far and exactly on cell boundaries (multiples of 2r = 0.6).
        let mut queries: Vec<[f32; 3]> = (0..3000)
            .map(|_| std::array::from_fn(|_| rng.random_range(-5.0f32..5.0)))
            .collect();
        queries.extend((0..50).map(|i| [i as f32 * 0.6 - 15.0, 0.6, -1.2]));
        let grid = RadiusGrid::new(&pts, 0.3).unwrap();
        let tree = apr_cloud::KdTree::new(&pts).unwrap();
        let mut hits = 0;
        for q in &queries {
            let exact = tree.nearest(q).unwrap().distance_sq <= 0.09;
            assert_eq!(grid.any_within(q), exact, "{q:?}");
            hits += exact as usize;
        }
        assert!(hits > 200 && hits < 3000, "{hits}");
        let id = Pose::identity();
        let a = apr_cloud::overlap_ratio(&queries, &pts, &id, 0.3).unwrap();
        assert_eq!(grid.ratio(&queries, &id), a);
        assert!(RadiusGrid::new(&pts, 0.0).is_err());
    }

    #[test]
    fn directions_differ_for_unequal_extents() {
        let a = floor(0.0);
        let small = a.filter(|_, p| p[0] < -5.0); // a quarter of the floor
        let mut cfg = OverlapConfig::default();
        let id = Pose::identity();
        cfg.direction = OverlapDirection::SourceToTarget;
        let fwd = pair_overlap(&small, &a, &id, &cfg).unwrap();
        cfg.direction = OverlapDirection::TargetToSource;
        let bwd = pair_overlap(&small, &a, &id, &cfg).unwrap();
        assert!(fwd > 0.99 && (bwd - 0.25).abs() < 0.03, "{fwd} {bwd}");
        cfg.direction = OverlapDirection::Max;
        assert_eq!(pair_overlap(&small, &a, &id, &cfg).unwrap(), fwd);
        cfg.direction = OverlapDirection::Min;
        assert_eq!(pair_overlap(&small, &a, &id, &cfg).unwrap(), bwd);
        cfg.radius = 0.0;
        assert!(pair_overlap(&small, &a, &id, &cfg).is_err());
    }
}
