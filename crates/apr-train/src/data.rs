//! From sequences to network inputs: pairs per stage, and per pair the voxelized key frames, their
//! APCs, the positive voxel pairs and the augmentation (FCGF `lib/data_loaders.py`, FCGF_APR
//! `lib/complement_data_loader.py`; docs/REFERENCES.md, 'Protocol by protocol').
//!
//! The trainer never opens dataset folders: the caller hands it [`NamedSource`]s (an
//! `apr_data::Sequence`, an `apr_aggregate::InMemorySequence`, anything implementing
//! `apr_aggregate::FrameSource`) and, optionally, pair lists and an APC disk cache
//! ([`TrainingData`]).
//!
//! A sample ([`prepare_sample`]) is made in the reference's order (FCGF_APR
//! `PairComplementKittiDataset.__getitem__`):
//! 1. both key frames in their LiDAR coordinates, optionally cut to `data.max_range`; their
//!    APCs (built by APG, cut the same way); the ground truth `M = P(t1)⁻¹·P(t0)`;
//! 2. the per-frame rigid augmentation `T0`, `T1` on key frame and APC, `M ← T1·M·T0⁻¹`;
//! 3. the scale `s` (key frames, APCs unless quirk 3 is reproduced, `M`'s translation unless
//!    that quirk is reproduced, the positive radius);
//! 4. MinkowskiEngine-style voxelization at `data.voxel_size` (`floor(p/v)`, first raw point
//!    per voxel: the representative points used for positives and validation);
//! 5. positives: every (source voxel, target voxel) within `1.5·v·s` after `M`
//!    (`apr_decoder::positive_pairs`);
//! 6. the input features: ones, jittered.
//!
//! A Predator sample ([`prepare_predator_sample`]; Predator `datasets/kitti.py` and
//! `collate_fn_descriptor`) takes instead:
//! 1. each key frame's layer-0 points, the range cut then the centroids of the first grid
//!    ([`apr_model::predator::layer0_points`]), and the APCs cut the same way;
//! 2. the correspondences on these **raw** points: every (source, target) pair closer than
//!    `predator.overlap_radius` after the ground truth;
//! 3. the network input: copies of the points with Predator's augmentation (noise, one cloud
//!    rotated, a common scale, a shift each; training only), stacked into the input pyramid
//!    cut to the calibrated neighbour limits; the APCs follow the augmentation when
//!    `predator.decoder_frame = "input"`.

use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Mutex};

use apr_aggregate::{AggregateConfig, ApcCache, FrameSource};
use apr_cloud::{PointCloud, Pose};
use apr_data::PairList;
use rand_chacha::ChaCha8Rng;

use apr_backbone::predator::PredatorConfig;
use apr_model::predator::{DecoderFrame, PredatorSettings, layer0_points};
use apr_model::preprocess::{range_cut, voxelize};
use apr_sparse::kpconv::Pyramid;

use crate::augment::AugmentationConfig;
use crate::{Error, Result};

/// A sequence the trainer can read, shared across threads.
pub type SharedSource = Arc<dyn FrameSource + Send + Sync>;

/// A sequence with the name pair lists use for it.
#[derive(Clone)]
pub struct NamedSource {
    /// The name (`00`, `8`, a nuScenes log, …).
    pub name: String,
    /// The frames and poses.
    pub source: SharedSource,
}

impl std::fmt::Debug for NamedSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("NamedSource")
            .field("name", &self.name)
            .field("source", &self.source.name())
            .field("num_frames", &self.source.num_frames())
            .finish()
    }
}

impl NamedSource {
    /// Wraps a source.
    pub fn new(name: impl Into<String>, source: SharedSource) -> NamedSource {
        NamedSource {
            name: name.into(),
            source,
        }
    }
}

/// Everything the trainer reads: sequences per split, optional pair lists (used instead of
/// distillation), an optional APC disk cache.
#[derive(Debug, Clone, Default)]
pub struct TrainingData {
    /// Training sequences.
    pub train: Vec<NamedSource>,
    /// Validation sequences.
    pub val: Vec<NamedSource>,
    /// Training pairs, for every stage (instead of distilling each stage's range).
    pub train_pairs: Option<PairList>,
    /// Validation pairs, likewise.
    pub val_pairs: Option<PairList>,
    /// APCs cached on disk.
    pub apc_cache: Option<ApcCache>,
}

/// A pair by positions: `sequence` indexes the split's sources.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct PairRef {
    /// Index into the split's sources.
    pub sequence: usize,
    /// Position of the source frame.
    pub t0: usize,
    /// Position of the target frame.
    pub t1: usize,
}

/// APR's distillation of every source with `config` (`prepare_kitty_ply`; docs/REFERENCES.md,
/// the pair-selection row).
pub fn distill_pairs(
    sources: &[NamedSource],
    config: &apr_data::AprPairConfig,
) -> Result<Vec<PairRef>> {
    let mut pairs = Vec::new();
    for (s, ns) in sources.iter().enumerate() {
        let got = apr_data::distill_apr(&ns.source.centres(), config)?;
        tracing::debug!(sequence = %ns.name, num_pairs = got.len(), "distilled");
        pairs.extend(got.into_iter().map(|d| PairRef {
            sequence: s,
            t0: d.t0,
            t1: d.t1,
        }));
    }
    Ok(pairs)
}

/// The pairs of a list, mapped to positions in `sources` (names compared as given and as
/// integers, so `8` finds `08`).
pub fn pairs_from_list(sources: &[NamedSource], list: &PairList) -> Result<Vec<PairRef>> {
    let same = |a: &str, b: &str| {
        a == b || matches!((a.parse::<u64>(), b.parse::<u64>()), (Ok(x), Ok(y)) if x == y)
    };
    let mut ids: HashMap<usize, HashMap<u64, usize>> = HashMap::new();
    list.pairs
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let err = |reason: String| Error::PairList {
                index: i,
                sequence: p.sequence.clone(),
                t0: p.t0,
                t1: p.t1,
                reason,
            };
            let s = sources
                .iter()
                .position(|ns| same(&ns.name, &p.sequence))
                .ok_or_else(|| {
                    err(format!(
                        "no such sequence among [{}]",
                        sources
                            .iter()
                            .map(|n| n.name.as_str())
                            .collect::<Vec<_>>()
                            .join(", ")
                    ))
                })?;
            let map = ids.entry(s).or_insert_with(|| {
                let src = &sources[s].source;
                (0..src.num_frames())
                    .map(|k| (src.frame_id(k), k))
                    .collect()
            });
            let pos = |id: u64| {
                map.get(&id)
                    .copied()
                    .ok_or_else(|| err(format!("the sequence has no frame {id}")))
            };
            Ok(PairRef {
                sequence: s,
                t0: pos(p.t0)?,
                t1: pos(p.t1)?,
            })
        })
        .collect()
}

/// One voxelized key frame of a sample.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameSample {
    /// Integer voxel coordinates `floor(p / v)` \[voxels\].
    pub coords: Vec<[i32; 3]>,
    /// The representative (first raw) point of each voxel \[m\], after augmentation.
    pub points: Vec<[f32; 3]>,
    /// The input feature of each voxel (ones, jittered) \[1\].
    pub features: Vec<f32>,
    /// The key frame's voxelized APC \[m\] in the same (augmented) coordinates, for APR.
    pub apc: Option<Vec<[f32; 3]>>,
}

/// A training or validation pair, ready for the network.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// Which pair.
    pub pair: PairRef,
    /// The source key frame.
    pub source: FrameSample,
    /// The target key frame.
    pub target: FrameSample,
    /// The ground truth in the augmented coordinates.
    pub target_from_source: Pose,
    /// The radius of the positives \[m\] (scaled with the pair).
    pub positive_radius: f32,
    /// Positive voxel pairs `(source row, target row)` (Predator: the correspondences of the
    /// raw layer-0 points).
    pub positives: Vec<[u32; 2]>,
    /// Predator's network input; `None` for FCGF samples and for Predator pairs with an empty
    /// scan (those are left out of their batch).
    pub predator: Option<Box<PredatorInput>>,
}

impl Sample {
    /// The source's points moved into the target frame by the ground truth (the first argument
    /// of Predator's losses).
    pub fn aligned_source_points(&self) -> Vec<[f32; 3]> {
        let mut p = self.source.points.clone();
        apr_cloud::transform_points(&mut p, &self.target_from_source);
        p
    }
}

/// What Predator's network takes of a sample (the losses read the raw points of
/// [`Sample::source`] and [`Sample::target`]).
#[derive(Debug, Clone, PartialEq)]
pub struct PredatorInput {
    /// The input pyramid of the augmented layer-0 points, source first.
    pub pyramid: Pyramid,
    /// The augmented layer-0 points of the source, row-aligned with the raw ones \[m\].
    pub source_points: Vec<[f32; 3]>,
    /// The same for the target \[m\].
    pub target_points: Vec<[f32; 3]>,
}

/// The Predator part of [`SampleOptions`].
#[derive(Debug, Clone)]
pub struct PredatorSampleOptions {
    /// The network (its first grid and pyramid).
    pub network: PredatorConfig,
    /// The `[predator]` settings (overlap radius, augmentation, decoder frame).
    pub settings: PredatorSettings,
    /// The calibrated neighbour limits; `None` cuts nothing beyond the calibration's histogram
    /// size (used while calibrating).
    pub limits: Option<Vec<usize>>,
}

/// Which augmentation a sample gets.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AugmentMode {
    /// Rotation (and centring), scale and jitter as configured.
    Train,
    /// Only the rigid part (FCGF_APR's hard-coded `test_augmentation`, quirk 1).
    RigidOnly,
    /// None.
    None,
}

/// The inputs of [`prepare_sample`] that do not change between pairs.
#[derive(Debug, Clone)]
pub struct SampleOptions {
    /// Voxel edge \[m\].
    pub voxel_size: f32,
    /// Points at least this far from the sensor are dropped \[m\].
    pub max_range: Option<f32>,
    /// Radius of the positives before scaling \[m\].
    pub positive_radius: f32,
    /// The augmentation.
    pub augmentation: AugmentationConfig,
    /// Predator samples instead of FCGF ones, when set.
    pub predator: Option<PredatorSampleOptions>,
}

fn moved(points: &mut [[f32; 3]], pose: &Pose, scale: f32) {
    apr_cloud::transform_points(points, pose);
    if scale != 1.0 {
        for p in points.iter_mut() {
            for v in p.iter_mut() {
                *v *= scale;
            }
        }
    }
}

/// Builds a sample from clouds in memory (module docs, steps 1–6). `apcs` are the key frames'
/// APCs in their LiDAR coordinates (for APR), `target_from_source` the ground truth `M`.
/// With `mode` other than [`AugmentMode::None`], `rng` (the pair's stream) must be given.
pub fn prepare_sample(
    pair: PairRef,
    source: &PointCloud,
    target: &PointCloud,
    apcs: Option<(&PointCloud, &PointCloud)>,
    target_from_source: &Pose,
    options: &SampleOptions,
    mode: AugmentMode,
    mut rng: Option<&mut ChaCha8Rng>,
) -> Result<Sample> {
    let aug = &options.augmentation;
    let mode = if aug.enabled || mode == AugmentMode::RigidOnly {
        mode
    } else {
        AugmentMode::None
    };
    let mut p0 = range_cut(source.positions(), options.max_range);
    let mut p1 = range_cut(target.positions(), options.max_range);
    let mut a = apcs.map(|(a0, a1)| {
        (
            range_cut(a0.positions(), options.max_range),
            range_cut(a1.positions(), options.max_range),
        )
    });
    let mut m = *target_from_source;
    let (mut t0, mut t1, mut scale) = (Pose::identity(), Pose::identity(), 1.0f64);
    if mode != AugmentMode::None {
        let rng = rng
            .as_deref_mut()
            .expect("an augmented sample needs the pair's random stream");
        t0 = aug.draw_rigid(&p0, rng);
        t1 = aug.draw_rigid(&p1, rng);
        if mode == AugmentMode::Train {
            scale = aug.draw_scale(rng);
        }
    }
    m = t1 * m * t0.inverse();
    if aug.scale_translation || mode != AugmentMode::Train {
        m.translation.vector *= scale;
    }
    let s = scale as f32;
    moved(&mut p0, &t0, s);
    moved(&mut p1, &t1, s);
    if let Some((a0, a1)) = a.as_mut() {
        let sa = if aug.scale_apc { s } else { 1.0 };
        moved(a0, &t0, sa);
        moved(a1, &t1, sa);
    }
    let (c0, r0) = voxelize(&p0, options.voxel_size)?;
    let (c1, r1) = voxelize(&p1, options.voxel_size)?;
    let radius = options.positive_radius * s;
    let positives = if r0.is_empty() || r1.is_empty() {
        Vec::new()
    } else {
        apr_decoder::positive_pairs(&r0, &r1, &m, radius)?
    };
    let jitter = mode == AugmentMode::Train;
    let f0 = aug.input_features(c0.len(), rng.as_deref_mut().filter(|_| jitter));
    let f1 = aug.input_features(c1.len(), rng.filter(|_| jitter));
    let (apc0, apc1) = match a {
        Some((a0, a1)) => (Some(a0), Some(a1)),
        None => (None, None),
    };
    Ok(Sample {
        pair,
        source: FrameSample {
            coords: c0,
            points: r0,
            features: f0,
            apc: apc0,
        },
        target: FrameSample {
            coords: c1,
            points: r1,
            features: f1,
            apc: apc1,
        },
        target_from_source: m,
        positive_radius: radius,
        positives,
        predator: None,
    })
}

/// Builds a Predator sample from clouds in memory (module docs, the Predator steps). `apcs`
/// and `target_from_source` as [`prepare_sample`]; `rng` must be given for
/// [`AugmentMode::Train`] (the other modes leave the input as it is).
#[allow(clippy::too_many_arguments)]
pub fn prepare_predator_sample(
    pair: PairRef,
    source: &PointCloud,
    target: &PointCloud,
    apcs: Option<(&PointCloud, &PointCloud)>,
    target_from_source: &Pose,
    max_range: Option<f32>,
    options: &PredatorSampleOptions,
    mode: AugmentMode,
    rng: Option<&mut ChaCha8Rng>,
) -> Result<Sample> {
    let grid = options.network.first_subsampling;
    let settings = &options.settings;
    let p0 = layer0_points(source, grid, max_range)?;
    let p1 = layer0_points(target, grid, max_range)?;
    let mut a = apcs.map(|(a0, a1)| {
        (
            range_cut(a0.positions(), max_range),
            range_cut(a1.positions(), max_range),
        )
    });
    let frame = |points: Vec<[f32; 3]>, apc: Option<Vec<[f32; 3]>>| FrameSample {
        coords: Vec::new(),
        features: vec![1.0; points.len()],
        points,
        apc,
    };
    let m = *target_from_source;
    if p0.is_empty() || p1.is_empty() {
        let (apc0, apc1) = a.map_or((None, None), |(x, y)| (Some(x), Some(y)));
        return Ok(Sample {
            pair,
            source: frame(p0, apc0),
            target: frame(p1, apc1),
            target_from_source: m,
            positive_radius: settings.overlap_radius,
            positives: Vec::new(),
            predator: None,
        });
    }
    let positives = apr_decoder::positive_pairs(&p0, &p1, &m, settings.overlap_radius)?;
    let (mut s_in, mut t_in) = (p0.clone(), p1.clone());
    let aug = match (mode, rng) {
        (AugmentMode::Train, Some(rng)) => settings.augmentation.draw(&mut s_in, &mut t_in, rng),
        (AugmentMode::Train, None) => {
            return Err(Error::config(
                "augmentation",
                "train",
                "an augmented Predator sample needs the pair's random stream",
            ));
        }
        _ => apr_model::predator::PairAugmentation::identity(),
    };
    if settings.decoder_frame == DecoderFrame::Input
        && let Some((a0, a1)) = a.as_mut()
    {
        aug.apply_source(a0);
        aug.apply_target(a1);
    }
    let pyramid = apr_model::features::predator_pyramid(
        &s_in,
        &t_in,
        &options.network,
        options.limits.as_deref(),
    )?;
    let (apc0, apc1) = a.map_or((None, None), |(x, y)| (Some(x), Some(y)));
    Ok(Sample {
        pair,
        source: frame(p0, apc0),
        target: frame(p1, apc1),
        target_from_source: m,
        positive_radius: settings.overlap_radius,
        positives,
        predator: Some(Box::new(PredatorInput {
            pyramid,
            source_points: s_in,
            target_points: t_in,
        })),
    })
}

/// The sample `options` ask for: [`prepare_predator_sample`] when `options.predator` is set,
/// [`prepare_sample`] otherwise (arguments as theirs).
#[allow(clippy::too_many_arguments)]
pub fn prepare_either(
    pair: PairRef,
    source: &PointCloud,
    target: &PointCloud,
    apcs: Option<(&PointCloud, &PointCloud)>,
    target_from_source: &Pose,
    options: &SampleOptions,
    mode: AugmentMode,
    rng: Option<&mut ChaCha8Rng>,
) -> Result<Sample> {
    match &options.predator {
        Some(p) => prepare_predator_sample(
            pair,
            source,
            target,
            apcs,
            target_from_source,
            options.max_range,
            p,
            mode,
            rng,
        ),
        None => prepare_sample(
            pair,
            source,
            target,
            apcs,
            target_from_source,
            options,
            mode,
            rng,
        ),
    }
}

/// A bounded first-in-first-out memo of APCs (they depend only on (sequence, key frame)).
#[derive(Debug, Default)]
struct ApcMemo {
    capacity: usize,
    map: HashMap<(usize, usize), Arc<PointCloud>>,
    order: VecDeque<(usize, usize)>,
}

/// Loads frames and APCs of a split and turns pairs into [`Sample`]s.
#[derive(Debug)]
pub struct SampleSource {
    sources: Vec<NamedSource>,
    options: SampleOptions,
    aggregate: Option<AggregateConfig>,
    cache: Option<ApcCache>,
    memo: Mutex<ApcMemo>,
}

impl SampleSource {
    /// A sample source over `sources`; `aggregate` is `Some` when APCs are needed (APR).
    pub fn new(
        sources: Vec<NamedSource>,
        options: SampleOptions,
        aggregate: Option<AggregateConfig>,
        cache: Option<ApcCache>,
        memo_capacity: usize,
    ) -> SampleSource {
        SampleSource {
            sources,
            options,
            aggregate,
            cache,
            memo: Mutex::new(ApcMemo {
                capacity: memo_capacity,
                ..Default::default()
            }),
        }
    }

    /// The sequences.
    pub fn sources(&self) -> &[NamedSource] {
        &self.sources
    }

    /// The options.
    pub fn options(&self) -> &SampleOptions {
        &self.options
    }

    /// Sets the neighbour limits of Predator's pyramids (after the calibration).
    pub fn set_neighbor_limits(&mut self, limits: Option<Vec<usize>>) {
        if let Some(p) = self.options.predator.as_mut() {
            p.limits = limits;
        }
    }

    fn sample_error(&self, pair: PairRef, reason: impl std::fmt::Display) -> Error {
        Error::Sample {
            sequence: self
                .sources
                .get(pair.sequence)
                .map_or_else(|| format!("#{}", pair.sequence), |s| s.name.clone()),
            t0: pair.t0,
            t1: pair.t1,
            reason: reason.to_string(),
        }
    }

    fn apc(
        &self,
        sequence: usize,
        key: usize,
        config: &AggregateConfig,
    ) -> Result<Arc<PointCloud>> {
        {
            let memo = self.memo.lock().unwrap_or_else(|e| e.into_inner());
            if let Some(c) = memo.map.get(&(sequence, key)) {
                return Ok(c.clone());
            }
        }
        let src: &dyn FrameSource = self.sources[sequence].source.as_ref();
        let apc = match &self.cache {
            Some(cache) => cache.get_or_build(src, key, config)?.0,
            None => apr_aggregate::build_apc(src, key, config)?,
        };
        let cloud = Arc::new(apc.cloud);
        let mut memo = self.memo.lock().unwrap_or_else(|e| e.into_inner());
        if memo.capacity > 0 && !memo.map.contains_key(&(sequence, key)) {
            if memo.map.len() >= memo.capacity
                && let Some(old) = memo.order.pop_front()
            {
                memo.map.remove(&old);
            }
            memo.map.insert((sequence, key), cloud.clone());
            memo.order.push_back((sequence, key));
        }
        Ok(cloud)
    }

    /// The sample of `pair` (module docs).
    pub fn sample(
        &self,
        pair: PairRef,
        mode: AugmentMode,
        rng: Option<&mut ChaCha8Rng>,
    ) -> Result<Sample> {
        let ns = self
            .sources
            .get(pair.sequence)
            .ok_or_else(|| self.sample_error(pair, "no such sequence"))?;
        let src = &ns.source;
        let n = src.num_frames();
        if pair.t0 >= n || pair.t1 >= n {
            return Err(self.sample_error(pair, format!("the sequence has {n} frames")));
        }
        let load = |i: usize| {
            src.load(i)
                .map_err(|e| self.sample_error(pair, format!("loading frame {i}: {e}")))
        };
        let k0 = load(pair.t0)?;
        let k1 = load(pair.t1)?;
        let apcs = match &self.aggregate {
            Some(cfg) => Some((
                self.apc(pair.sequence, pair.t0, cfg)?,
                self.apc(pair.sequence, pair.t1, cfg)?,
            )),
            None => None,
        };
        let m = src.pose(pair.t1).inverse() * src.pose(pair.t0);
        prepare_either(
            pair,
            &k0,
            &k1,
            apcs.as_ref().map(|(a, b)| (a.as_ref(), b.as_ref())),
            &m,
            &self.options,
            mode,
            rng,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn grid(offset: f32) -> PointCloud {
        let mut p = Vec::new();
        for i in 0..30 {
            for j in 0..30 {
                p.push([
                    i as f32 * 0.31 + offset,
                    j as f32 * 0.29,
                    ((i + j) % 3) as f32 * 0.3,
                ]);
            }
        }
        PointCloud::new(p)
    }

    fn options() -> SampleOptions {
        SampleOptions {
            voxel_size: 0.3,
            max_range: None,
            positive_radius: 0.45,
            augmentation: AugmentationConfig::default(),
            predator: None,
        }
    }

    #[test]
    fn augmentation_keeps_the_positives_consistent_with_the_ground_truth() {
        // The target is the source moved by 1 m along x: M maps source points onto target ones.
        let source = grid(0.0);
        let target = grid(-1.0);
        let m = Pose::translation(-1.0, 0.0, 0.0);
        let apc0 = grid(0.5);
        let apc1 = grid(-0.5);
        let pair = PairRef {
            sequence: 0,
            t0: 0,
            t1: 1,
        };
        let plain = prepare_sample(
            pair,
            &source,
            &target,
            None,
            &m,
            &options(),
            AugmentMode::None,
            None,
        )
        .unwrap();
        assert!(plain.positives.len() > 500);
        assert_eq!(plain.source.features, vec![1.0; plain.source.coords.len()]);
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let s = prepare_sample(
            pair,
            &source,
            &target,
            Some((&apc0, &apc1)),
            &m,
            &options(),
            AugmentMode::Train,
            Some(&mut rng),
        )
        .unwrap();
        // Every positive lies within the (scaled) radius under the augmented ground truth, and
        // the augmented frames are centred.
        for &[i, j] in &s.positives {
            let p = apr_cloud::transform_point(&s.source.points[i as usize], &s.target_from_source);
            let q = s.target.points[j as usize];
            assert!(apr_cloud::dist_sq(&p, &q).sqrt() <= s.positive_radius + 1e-4);
        }
        assert!(s.positives.len() > 200, "{}", s.positives.len());
        // The APC moved with its key frame: its offset from the key frame's mean (0.5 m along
        // x before augmentation) keeps its length, times the scale.
        let scale = s.positive_radius / 0.45;
        let mean = |p: &[[f32; 3]]| {
            let mut m = [0f64; 3];
            for q in p {
                for k in 0..3 {
                    m[k] += q[k] as f64 / p.len() as f64;
                }
            }
            m
        };
        let a = mean(s.source.apc.as_ref().unwrap());
        let d = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
        assert!(
            (d - 0.5 * scale as f64).abs() < 1e-3,
            "{d} vs {}",
            0.5 * scale
        );
        // Same stream, same sample.
        let again = prepare_sample(
            pair,
            &source,
            &target,
            Some((&apc0, &apc1)),
            &m,
            &options(),
            AugmentMode::Train,
            Some(&mut ChaCha8Rng::seed_from_u64(9)),
        )
        .unwrap();
        assert_eq!(again, s);
    }

    #[test]
    fn quirk_options_reproduce_the_reference() {
        let source = grid(0.0);
        let target = grid(-1.0);
        let m = Pose::translation(-1.0, 0.0, 0.0);
        let mut opt = options();
        opt.augmentation.rotation_range_deg = 0.0;
        opt.augmentation.center = false;
        opt.augmentation.scale_probability = 1.0;
        opt.augmentation.scale_translation = false;
        opt.augmentation.scale_apc = false;
        let pair = PairRef {
            sequence: 0,
            t0: 0,
            t1: 1,
        };
        let s = prepare_sample(
            pair,
            &source,
            &target,
            Some((&source, &target)),
            &m,
            &opt,
            AugmentMode::Train,
            Some(&mut ChaCha8Rng::seed_from_u64(2)),
        )
        .unwrap();
        // FCGF's loader: the clouds scale, the translation does not; FCGF_APR: the APC does
        // not scale.
        assert_eq!(s.target_from_source.translation.vector.x, -1.0);
        assert_eq!(s.source.apc.as_ref().unwrap(), &source.positions().to_vec());
        let max_x = s
            .source
            .points
            .iter()
            .map(|p| p[0])
            .fold(f32::MIN, f32::max);
        assert!(
            (max_x - 29.0 * 0.31).abs() > 0.1,
            "the key frame is scaled: {max_x}"
        );
    }

    #[test]
    fn pair_lists_map_ids_to_positions() {
        let seq = apr_aggregate::InMemorySequence {
            name: "s".into(),
            poses: vec![Pose::identity(); 5],
            frames: (0..5).map(|_| Arc::new(grid(0.0))).collect(),
        };
        let sources = vec![NamedSource::new("08", Arc::new(seq))];
        let list = PairList::new(
            vec![],
            vec![apr_data::Pair {
                sequence: "8".into(),
                t0: 1,
                t1: 3,
            }],
        );
        assert_eq!(
            pairs_from_list(&sources, &list).unwrap(),
            vec![PairRef {
                sequence: 0,
                t0: 1,
                t1: 3
            }]
        );
        let bad = PairList::new(
            vec![],
            vec![apr_data::Pair {
                sequence: "9".into(),
                t0: 1,
                t1: 3,
            }],
        );
        let e = pairs_from_list(&sources, &bad).unwrap_err().to_string();
        assert!(e.contains("no such sequence"), "{e}");
        let bad = PairList::new(
            vec![],
            vec![apr_data::Pair {
                sequence: "08".into(),
                t0: 1,
                t1: 7,
            }],
        );
        assert!(
            pairs_from_list(&sources, &bad)
                .unwrap_err()
                .to_string()
                .contains("no frame 7")
        );
    }
}
