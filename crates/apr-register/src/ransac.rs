//! RANSAC on putative correspondences, with Open3D's semantics (docs/REFERENCES.md, 'Protocol by
//! protocol': the RANSAC and evaluation rows).
//!
//! **[`RansacCriteria::Confidence`] (Open3D ≥ 0.12, what APR's `test_apr.py` / `test_fcgf.py`
//! run).** Each iteration draws `ransac_n` correspondences uniformly *with replacement*, fits a
//! rigid motion (Kabsch, no scale), applies the checkers (EdgeLength: every pair of sampled
//! points must have `‖sᵢ − sⱼ‖ ≥ sim·‖tᵢ − tⱼ‖` and `‖tᵢ − tⱼ‖ ≥ sim·‖sᵢ − sⱼ‖`; Distance: every
//! sampled pair must satisfy `‖T sᵢ − tᵢ‖ ≤ threshold`), and scores the survivors by the inlier
//! ratio over *all* correspondences (`‖T s − t‖ < max_correspondence_distance`), ties broken
//! by the lower inlier RMSE. After each improvement the run is cut to
//! `⌈log(1 − confidence) / log(1 − ratioⁿ)⌉` iterations; confidence 1 never stops early
//! (APR passes `(4_000_000, 10_000)`, and Open3D clamps 10 000 to 1).
//!
//! **[`RansacCriteria::MaxValidation`] (Open3D ≤ 0.11, what original FCGF and Predator ran).**
//! Same sampling and checkers, but a hypothesis is scored by the *geometric* overlap (fraction
//! of all source points with a target point within `max_correspondence_distance`), and the run
//! stops after `max_validation` hypotheses have passed the checkers.
//!
//! Neither Open3D version refits on the inliers; [`RansacConfig::refit_on_inliers`] adds the
//! refit (off by default, to reproduce the reference). The EdgeLength checker runs before the
//! fit (it does not need the transform), which changes no result.
//!
//! **Determinism.** Iterations are grouped in fixed batches of 256 whose random streams are
//! `ChaCha8(seed)` with stream number = batch index; batches run in parallel in waves and are
//! merged in batch order, replaying the sequential early-exit rule exactly. The result depends
//! on the seed only, never on the thread count (Open3D's depends on both).

use nalgebra::Vector3;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result, check_points, check_positive};
use crate::ground::{GroundConfig, correspondence_weights};
use crate::matching::{Correspondence, FeatureView};
use crate::result::Registration;
use crate::rigid::{Moments, fit_rigid_minimal};
use apr_cloud::{KdTree, Pose};

/// When RANSAC stops (besides `max_iterations`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "snake_case")]
pub enum RansacCriteria {
    /// Open3D ≥ 0.12 `RANSACConvergenceCriteria(max_iteration, confidence)`: stop once
    /// `⌈log(1 − confidence) / log(1 − inlier_ratioⁿ)⌉` iterations have run. Must be in
    /// [0, 1]; 1 never stops early.
    Confidence {
        /// Probability [0–1] that at least one all-inlier sample was drawn.
        confidence: f64,
    },
    /// Open3D ≤ 0.11 `RANSACConvergenceCriteria(max_iteration, max_validation)`: hypotheses
    /// are scored by geometric overlap, and the run stops after `max_validation` of them
    /// passed the checkers.
    MaxValidation {
        /// Scored hypotheses before stopping \[count\].
        max_validation: usize,
    },
}

/// RANSAC parameters. `Default` is the APR evaluation (FCGF_APR `scripts/test_apr.py`;
/// docs/REFERENCES.md, the evaluation row); [`RansacConfig::fpfh_baseline`] and
/// [`RansacConfig::predator`] are the other recipes of the project.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RansacConfig {
    /// Inlier threshold \[m\]: a correspondence is an inlier when `‖T s − t‖` is below it.
    /// Default 0.3 (1 × voxel, `test_apr.py`).
    pub max_correspondence_distance: f64,
    /// Correspondences per hypothesis \[count\], at least 3. Default 4 (`test_apr.py`).
    pub ransac_n: usize,
    /// EdgeLength checker similarity [0–1]; `None` disables it. Default 0.9 (`test_apr.py`).
    pub edge_length_similarity: Option<f64>,
    /// Distance checker threshold \[m\]; `None` disables it. Default 0.3 (`test_apr.py`).
    pub distance_threshold: Option<f64>,
    /// Iteration cap \[count\]. Default 4 000 000 (`test_apr.py`).
    pub max_iterations: usize,
    /// Stopping rule. Default confidence 1.0 (APR's 10 000, clamped by Open3D ≥ 0.12).
    pub criteria: RansacCriteria,
    /// Keep only mutual nearest neighbours in [`ransac_from_features`] (falling back to all
    /// matches when fewer than `3 · ransac_n` remain, as Open3D). Default false (`test_apr.py`).
    pub mutual_filter: bool,
    /// Refit the best hypothesis on its inliers (kept when it has at least as many inliers).
    /// Default false: neither Open3D version does it.
    pub refit_on_inliers: bool,
    /// Score hypotheses by inliers with correspondences between two ground points weighed
    /// down ([`crate::GroundConfig`], z-up sensor frames), the graph estimator's defence
    /// against the identity trap; confidence semantics only (the exit rule still uses the
    /// plain inlier ratio). Default `None`: Open3D's plain count.
    pub ground: Option<GroundConfig>,
    /// Seed of the random streams.
    pub seed: u64,
}

impl Default for RansacConfig {
    fn default() -> Self {
        RansacConfig {
            max_correspondence_distance: 0.3,
            ransac_n: 4,
            edge_length_similarity: Some(0.9),
            distance_threshold: Some(0.3),
            max_iterations: 4_000_000,
            criteria: RansacCriteria::Confidence { confidence: 1.0 },
            mutual_filter: false,
            refit_on_inliers: false,
            ground: None,
            seed: 0,
        }
    }
}

impl RansacConfig {
    /// The FPFH + RANSAC baseline (Open3D's tutorial recipe at 0.3 m voxels, as the Open3D peer
    /// benchmark runs it; docs/REFERENCES.md): 0.6 m threshold, `ransac_n` 3, EdgeLength 0.9,
    /// Distance 0.6 m, mutual filter, 50 000 iterations, confidence 0.999.
    pub fn fpfh_baseline() -> Self {
        RansacConfig {
            max_correspondence_distance: 0.6,
            ransac_n: 3,
            edge_length_similarity: Some(0.9),
            distance_threshold: Some(0.6),
            max_iterations: 50_000,
            criteria: RansacCriteria::Confidence { confidence: 0.999 },
            mutual_filter: true,
            refit_on_inliers: false,
            ground: None,
            seed: 0,
        }
    }

    /// Predator's KITTI evaluation on Open3D 0.10 (`lib/tester.py`, `KITTITester`): 0.3 m,
    /// `ransac_n` 4, EdgeLength 0.9, Distance 0.3 m, `(50 000, 1 000)` read as max-validation.
    pub fn predator() -> Self {
        RansacConfig {
            max_iterations: 50_000,
            criteria: RansacCriteria::MaxValidation {
                max_validation: 1_000,
            },
            ..RansacConfig::default()
        }
    }

    /// Checks every field (the errors name the field).
    pub fn validate(&self) -> Result<()> {
        check_positive(
            "max_correspondence_distance",
            self.max_correspondence_distance,
        )?;
        if self.ransac_n < 3 {
            return Err(Error::invalid(
                "ransac_n",
                self.ransac_n,
                "must be at least 3",
            ));
        }
        if let Some(s) = self.edge_length_similarity
            && !(s.is_finite() && s > 0.0 && s <= 1.0)
        {
            return Err(Error::invalid(
                "edge_length_similarity",
                s,
                "must be in (0, 1]",
            ));
        }
        if let Some(d) = self.distance_threshold {
            check_positive("distance_threshold", d)?;
        }
        if let Some(g) = &self.ground {
            g.validate()?;
        }
        if self.max_iterations == 0 {
            return Err(Error::invalid("max_iterations", 0, "must be at least 1"));
        }
        match self.criteria {
            RansacCriteria::Confidence { confidence } => {
                if !(0.0..=1.0).contains(&confidence) {
                    return Err(Error::invalid(
                        "confidence",
                        confidence,
                        "must be in [0, 1] (a count such as 10000 is a max_validation, \
                         Open3D <= 0.11 semantics: use RansacCriteria::MaxValidation)",
                    ));
                }
            }
            RansacCriteria::MaxValidation { max_validation } => {
                if max_validation == 0 {
                    return Err(Error::invalid("max_validation", 0, "must be at least 1"));
                }
            }
        }
        Ok(())
    }
}

/// RANSAC from source/target feature descriptors: nearest neighbours in feature space (mutual
/// when `cfg.mutual_filter`), then [`ransac_from_correspondences`]. Feature rows correspond to
/// points (`source_features.len() == source.len()`).
pub fn ransac_from_features(
    source: &[[f32; 3]],
    target: &[[f32; 3]],
    source_features: FeatureView<'_>,
    target_features: FeatureView<'_>,
    cfg: &RansacConfig,
) -> Result<Registration> {
    let estimator = crate::estimator::Estimator::Ransac(*cfg);
    crate::estimator::register_features(
        source,
        target,
        source_features,
        target_features,
        &estimator,
    )
    .map(|r| r.registration)
}

/// The correspondences [`ransac_from_features`] runs on: all source → target feature
/// neighbours, or the mutual ones (with Open3D's fallback to all when fewer than
/// `3 · ransac_n` are mutual); [`crate::match_with_distances`] without the distances.
pub fn feature_correspondences(
    source_features: FeatureView<'_>,
    target_features: FeatureView<'_>,
    cfg: &RansacConfig,
) -> Result<Vec<Correspondence>> {
    crate::estimator::match_with_distances(
        source_features,
        target_features,
        cfg.mutual_filter,
        3 * cfg.ransac_n,
    )
    .map(|m| m.correspondences)
}

/// Iterations per batch (one random stream each).
const BATCH: usize = 256;
/// Batches per parallel wave.
const WAVE: usize = 16;

/// A scored hypothesis.
#[derive(Debug, Clone, Copy)]
struct Hypothesis {
    iteration: usize,
    /// Position among the batch's validated hypotheses (max-validation merging).
    validation: usize,
    num_inliers: usize,
    /// The inliers weighed (ground-to-ground ones by `GroundConfig::weight`); equal to
    /// `num_inliers` without ground weighting.
    support: f32,
    rmse: f64,
    pose: Pose,
}

impl Hypothesis {
    /// Open3D's `IsBetterRANSACThan`: more inliers, or as many with a lower RMSE (with ground
    /// weighting: more weighed support).
    fn better_than(&self, other: Option<&Hypothesis>) -> bool {
        match other {
            None => self.num_inliers > 0,
            Some(o) => {
                self.support > o.support || (self.support == o.support && self.rmse < o.rmse)
            }
        }
    }
}

struct BatchOut {
    /// Hypotheses that improved on the batch's own running best, in order.
    improving: Vec<Hypothesis>,
    /// Iteration index of every validated hypothesis, in order.
    validated: Vec<usize>,
}

/// Correspondence endpoints in structure-of-arrays form for the inlier count.
struct Soa {
    sx: Vec<f32>,
    sy: Vec<f32>,
    sz: Vec<f32>,
    tx: Vec<f32>,
    ty: Vec<f32>,
    tz: Vec<f32>,
    /// Weight of each correspondence (all 1 without ground weighting).
    w: Vec<f32>,
}

impl Soa {
    fn new(
        source: &[[f32; 3]],
        target: &[[f32; 3]],
        corr: &[Correspondence],
        ground: Option<&GroundConfig>,
    ) -> Soa {
        let w = correspondence_weights(source, target, corr, ground);
        let col = |pts: &[[f32; 3]], k: usize, src: bool| -> Vec<f32> {
            corr.iter()
                .map(|c| pts[if src { c.source } else { c.target } as usize][k])
                .collect()
        };
        Soa {
            sx: col(source, 0, true),
            sy: col(source, 1, true),
            sz: col(source, 2, true),
            tx: col(target, 0, false),
            ty: col(target, 1, false),
            tz: col(target, 2, false),
            w,
        }
    }
}

#[inline(always)]
fn count_inliers_impl(soa: &Soa, m: &[f32; 12], thr2: f32) -> (usize, f64, f32) {
    let mut count = 0u32;
    let mut err = 0f32;
    let mut support = 0f32;
    let n = soa.sx.len();
    let (sx, sy, sz) = (&soa.sx[..n], &soa.sy[..n], &soa.sz[..n]);
    let (tx, ty, tz) = (&soa.tx[..n], &soa.ty[..n], &soa.tz[..n]);
    let w = &soa.w[..n];
    for k in 0..n {
        let dx = m[0] * sx[k] + m[1] * sy[k] + m[2] * sz[k] + m[3] - tx[k];
        let dy = m[4] * sx[k] + m[5] * sy[k] + m[6] * sz[k] + m[7] - ty[k];
        let dz = m[8] * sx[k] + m[9] * sy[k] + m[10] * sz[k] + m[11] - tz[k];
        let d2 = dx * dx + dy * dy + dz * dz;
        let inl = d2 < thr2;
        count += inl as u32;
        err += if inl { d2 } else { 0.0 };
        support += if inl { w[k] } else { 0.0 };
    }
    (count as usize, err as f64, support)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn count_inliers_avx2(soa: &Soa, m: &[f32; 12], thr2: f32) -> (usize, f64, f32) {
    count_inliers_impl(soa, m, thr2)
}

fn count_inliers(avx2: bool, soa: &Soa, m: &[f32; 12], thr2: f32) -> (usize, f64, f32) {
    #[cfg(target_arch = "x86_64")]
    if avx2 {
        // SAFETY: `avx2` is true only when the CPU reported AVX2 at run time.
        return unsafe { count_inliers_avx2(soa, m, thr2) };
    }
    let _ = avx2;
    count_inliers_impl(soa, m, thr2)
}

fn pose_rows_f32(p: &Pose) -> [f32; 12] {
    let h = p.to_homogeneous();
    std::array::from_fn(|k| h[(k / 4, k % 4)] as f32)
}

/// The exit iteration of the confidence rule for an inlier ratio.
fn exit_iteration(confidence: f64, ratio: f64, n: usize, max_iterations: usize) -> usize {
    let k = (1.0 - confidence).ln() / (1.0 - ratio.powi(n as i32)).ln();
    if k < max_iterations as f64 {
        k.ceil().max(0.0) as usize
    } else {
        max_iterations
    }
}

/// What a batch needs from the run.
struct Ctx<'a> {
    source: &'a [[f32; 3]],
    target: &'a [[f32; 3]],
    corr: &'a [Correspondence],
    soa: Soa,
    cfg: &'a RansacConfig,
    /// Target tree for geometric scoring (max-validation semantics only).
    target_tree: Option<KdTree>,
    avx2: bool,
}

impl Ctx<'_> {
    /// Scores a pose: (inliers, weighed support, RMSE \[m\]) under the run's semantics.
    fn score(&self, pose: &Pose) -> (usize, f32, f64) {
        let thr = self.cfg.max_correspondence_distance;
        match &self.target_tree {
            None => {
                let (n, err, support) = count_inliers(
                    self.avx2,
                    &self.soa,
                    &pose_rows_f32(pose),
                    (thr * thr) as f32,
                );
                let support = if self.cfg.ground.is_some() {
                    support
                } else {
                    n as f32
                };
                (
                    n,
                    support,
                    if n > 0 { (err / n as f64).sqrt() } else { 0.0 },
                )
            }
            Some(tree) => {
                // Open3D ≤ 0.11 `GetRegistrationResultAndCorrespondences`: every source point,
                // nearest target point within the threshold.
                let r2 = (thr * thr) as f32;
                let mut n = 0usize;
                let mut err = 0f64;
                for p in self.source {
                    let q = apr_cloud::transform_point(p, pose);
                    if let Some(nn) = tree.nearest(&q)
                        && nn.distance_sq <= r2
                    {
                        n += 1;
                        err += nn.distance_sq as f64;
                    }
                }
                (
                    n,
                    n as f32,
                    if n > 0 { (err / n as f64).sqrt() } else { 0.0 },
                )
            }
        }
    }

    fn run_batch(&self, batch: usize, exit_at_start: usize, validations_left: usize) -> BatchOut {
        let cfg = self.cfg;
        let n = cfg.ransac_n;
        let lo = batch * BATCH;
        let hi = (lo + BATCH).min(cfg.max_iterations);
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        rng.set_stream(batch as u64);
        let mut out = BatchOut {
            improving: Vec::new(),
            validated: Vec::new(),
        };
        let mut local_best: Option<Hypothesis> = None;
        let mut exit = exit_at_start;
        let mut s = vec![Vector3::<f64>::zeros(); n];
        let mut t = vec![Vector3::<f64>::zeros(); n];
        let m = self.corr.len();
        let edge = cfg.edge_length_similarity;
        let dist = cfg.distance_threshold;
        for itr in lo..hi {
            if itr >= exit || out.validated.len() >= validations_left {
                break;
            }
            for j in 0..n {
                let c = self.corr[rng.random_range(0..m)];
                let a = self.source[c.source as usize];
                let b = self.target[c.target as usize];
                s[j] = Vector3::new(a[0] as f64, a[1] as f64, a[2] as f64);
                t[j] = Vector3::new(b[0] as f64, b[1] as f64, b[2] as f64);
            }
            if let Some(sim) = edge
                && !edge_length_ok(&s, &t, sim)
            {
                continue;
            }
            let Some(pose) = fit_rigid_minimal(&s, &t) else {
                continue;
            };
            if let Some(d) = dist
                && !s
                    .iter()
                    .zip(&t)
                    .all(|(a, b)| (pose * nalgebra::Point3::from(*a) - b).coords.norm() <= d)
            {
                continue;
            }
            let (num_inliers, support, rmse) = self.score(&pose);
            let h = Hypothesis {
                iteration: itr,
                validation: out.validated.len(),
                num_inliers,
                support,
                rmse,
                pose,
            };
            out.validated.push(itr);
            if h.better_than(local_best.as_ref()) {
                local_best = Some(h);
                out.improving.push(h);
                if let RansacCriteria::Confidence { confidence } = cfg.criteria {
                    let ratio = num_inliers as f64 / m as f64;
                    exit = exit.min(exit_iteration(confidence, ratio, n, cfg.max_iterations));
                }
            }
        }
        out
    }
}

/// Open3D's `CorrespondenceCheckerBasedOnEdgeLength`.
fn edge_length_ok(s: &[Vector3<f64>], t: &[Vector3<f64>], sim: f64) -> bool {
    for i in 0..s.len() {
        for j in i + 1..s.len() {
            let ds = (s[i] - s[j]).norm();
            let dt = (t[i] - t[j]).norm();
            if ds < sim * dt || dt < sim * ds {
                return false;
            }
        }
    }
    true
}

pub(crate) fn check_correspondences(
    source: &[[f32; 3]],
    target: &[[f32; 3]],
    corr: &[Correspondence],
) -> Result<()> {
    for (entry, c) in corr.iter().enumerate() {
        if c.source as usize >= source.len() {
            return Err(Error::IndexOutOfRange {
                name: "correspondences.source",
                entry,
                index: c.source as usize,
                len: source.len(),
            });
        }
        if c.target as usize >= target.len() {
            return Err(Error::IndexOutOfRange {
                name: "correspondences.target",
                entry,
                index: c.target as usize,
                len: target.len(),
            });
        }
    }
    Ok(())
}

/// RANSAC over given correspondences (Open3D's `registration_ransac_based_on_correspondence`;
/// semantics in the module docs).
///
/// Errors: an invalid config, fewer correspondences than `ransac_n`, an index out of range,
/// non-finite points, [`Error::NoValidHypothesis`] when no hypothesis passed the checkers, or
/// [`Error::Unsupported`] when the best one has fewer inliers than a minimal sample.
pub fn ransac_from_correspondences(
    source: &[[f32; 3]],
    target: &[[f32; 3]],
    correspondences: &[Correspondence],
    cfg: &RansacConfig,
) -> Result<Registration> {
    cfg.validate()?;
    if correspondences.len() < cfg.ransac_n {
        return Err(Error::TooFew {
            name: "correspondences",
            got: correspondences.len(),
            need: cfg.ransac_n,
        });
    }
    check_correspondences(source, target, correspondences)?;
    check_points("source", source)?;
    check_points("target", target)?;
    let target_tree = match cfg.criteria {
        RansacCriteria::MaxValidation { .. } => Some(KdTree::new(target)?),
        RansacCriteria::Confidence { .. } => None,
    };
    let avx2 = crate::cpu::avx2();
    let ctx = Ctx {
        source,
        target,
        corr: correspondences,
        soa: Soa::new(source, target, correspondences, cfg.ground.as_ref()),
        cfg,
        target_tree,
        avx2,
    };
    let max_validation = match cfg.criteria {
        RansacCriteria::MaxValidation { max_validation } => max_validation,
        RansacCriteria::Confidence { .. } => usize::MAX,
    };
    let num_batches = cfg.max_iterations.div_ceil(BATCH);
    let mut best: Option<Hypothesis> = None;
    let mut exit = cfg.max_iterations;
    let mut num_validated = 0usize;
    // One past the last iteration that ran (an improvement may cut `exit` below it).
    let mut last_run = 0usize;
    // Iterations actually run when the validation budget ran out.
    let mut stopped_at: Option<usize> = None;
    let mut wave_start = 0;
    'waves: while wave_start < num_batches && wave_start * BATCH < exit {
        let wave_end = (wave_start + WAVE).min(num_batches);
        let left = max_validation - num_validated;
        let outs: Vec<BatchOut> = (wave_start..wave_end)
            .into_par_iter()
            .map(|b| ctx.run_batch(b, exit, left))
            .collect();
        for (k, out) in outs.iter().enumerate() {
            let batch = wave_start + k;
            if batch * BATCH >= exit {
                break 'waves;
            }
            // Validations this batch may still contribute.
            let allowed = (max_validation - num_validated).min(out.validated.len());
            for h in &out.improving {
                if h.iteration >= exit || h.validation >= allowed {
                    break;
                }
                last_run = last_run.max(h.iteration + 1);
                if h.better_than(best.as_ref()) {
                    best = Some(*h);
                    if let RansacCriteria::Confidence { confidence } = cfg.criteria {
                        let ratio = h.num_inliers as f64 / correspondences.len() as f64;
                        exit = exit.min(exit_iteration(
                            confidence,
                            ratio,
                            cfg.ransac_n,
                            cfg.max_iterations,
                        ));
                    }
                }
            }
            num_validated += out
                .validated
                .iter()
                .take(allowed)
                .filter(|&&i| i < exit)
                .count();
            if num_validated >= max_validation {
                stopped_at = Some(out.validated[allowed - 1] + 1);
                break 'waves;
            }
        }
        wave_start = wave_end;
    }
    let num_iterations = stopped_at.unwrap_or(exit.max(last_run).min(cfg.max_iterations));
    let converged = num_iterations < cfg.max_iterations;
    let Some(best) = best else {
        return Err(Error::NoValidHypothesis { num_iterations });
    };
    tracing::debug!(
        num_iterations,
        num_validated,
        num_inliers = best.num_inliers,
        "RANSAC finished"
    );
    let mut pose = best.pose;
    let thr = cfg.max_correspondence_distance;
    let mut eval = evaluate_correspondences(source, target, correspondences, &pose, thr);
    if cfg.refit_on_inliers && eval.0.len() >= 3 {
        let mut acc = Moments::default();
        for &k in &eval.0 {
            let c = correspondences[k];
            let a = source[c.source as usize];
            let b = target[c.target as usize];
            acc.add(
                &Vector3::new(a[0] as f64, a[1] as f64, a[2] as f64),
                &Vector3::new(b[0] as f64, b[1] as f64, b[2] as f64),
                1.0,
            );
        }
        if let Ok(refit) = acc.solve(false) {
            let e2 = evaluate_correspondences(
                source,
                target,
                correspondences,
                &refit.target_from_source,
                thr,
            );
            if e2.0.len() > eval.0.len() || (e2.0.len() == eval.0.len() && e2.1 <= eval.1) {
                pose = refit.target_from_source;
                eval = e2;
            }
        }
    }
    let num_inliers = eval.0.len();
    if num_inliers < cfg.ransac_n {
        // Not even a minimal sample agrees with the estimate: it is not supported by the data
        // (two 3-point clouds used to come back "converged" with one inlier).
        return Err(Error::Unsupported {
            estimator: "RANSAC",
            num_inliers,
            need: cfg.ransac_n,
            num_iterations,
        });
    }
    Ok(Registration {
        target_from_source: pose,
        num_correspondences: correspondences.len(),
        num_inliers,
        inlier_ratio: num_inliers as f64 / correspondences.len() as f64,
        inlier_rmse: eval.1,
        num_iterations,
        converged,
    })
}

/// Inlier positions and RMSE \[m\] of a pose over correspondences, in `f64`.
fn evaluate_correspondences(
    source: &[[f32; 3]],
    target: &[[f32; 3]],
    corr: &[Correspondence],
    pose: &Pose,
    thr: f64,
) -> (Vec<usize>, f64) {
    let mut inl = Vec::new();
    let mut err = 0.0;
    for (k, c) in corr.iter().enumerate() {
        let a = source[c.source as usize];
        let b = target[c.target as usize];
        let p = pose * nalgebra::Point3::new(a[0] as f64, a[1] as f64, a[2] as f64);
        let d2 = (p.coords - Vector3::new(b[0] as f64, b[1] as f64, b[2] as f64)).norm_squared();
        if d2 < thr * thr {
            inl.push(k);
            err += d2;
        }
    }
    let rmse = if inl.is_empty() {
        0.0
    } else {
        (err / inl.len() as f64).sqrt()
    };
    (inl, rmse)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exit_iteration_follows_the_formula() {
        // ratio 0.5, n 3: log(0.001)/log(0.875) = 51.7 → 52.
        assert_eq!(exit_iteration(0.999, 0.5, 3, 1_000_000), 52);
        assert_eq!(exit_iteration(1.0, 0.5, 3, 1000), 1000);
        assert_eq!(exit_iteration(0.999, 0.001, 3, 1000), 1000);
        assert_eq!(exit_iteration(0.999, 1.0, 3, 1000), 0);
    }

    #[test]
    fn edge_length_checker_matches_open3d() {
        let s = [Vector3::new(0.0, 0.0, 0.0), Vector3::new(1.0, 0.0, 0.0)];
        let t_ok = [Vector3::new(5.0, 5.0, 0.0), Vector3::new(5.0, 5.95, 0.0)];
        let t_bad = [Vector3::new(5.0, 5.0, 0.0), Vector3::new(5.0, 5.85, 0.0)];
        assert!(edge_length_ok(&s, &t_ok, 0.9));
        assert!(!edge_length_ok(&s, &t_bad, 0.9));
    }

    #[test]
    fn config_validation_names_the_field() {
        let bad = |f: fn(&mut RansacConfig)| {
            let mut c = RansacConfig::default();
            f(&mut c);
            match c.validate() {
                Err(Error::InvalidParameter { name, .. }) => name,
                other => panic!("expected an error, got {other:?}"),
            }
        };
        assert_eq!(
            bad(|c| c.max_correspondence_distance = 0.0),
            "max_correspondence_distance"
        );
        assert_eq!(
            bad(|c| c.max_correspondence_distance = f64::NAN),
            "max_correspondence_distance"
        );
        assert_eq!(bad(|c| c.ransac_n = 2), "ransac_n");
        assert_eq!(
            bad(|c| c.edge_length_similarity = Some(1.5)),
            "edge_length_similarity"
        );
        assert_eq!(
            bad(|c| c.distance_threshold = Some(-1.0)),
            "distance_threshold"
        );
        assert_eq!(bad(|c| c.max_iterations = 0), "max_iterations");
        assert_eq!(
            bad(|c| c.criteria = RansacCriteria::Confidence {
                confidence: 10_000.0
            }),
            "confidence"
        );
        assert_eq!(
            bad(|c| c.criteria = RansacCriteria::MaxValidation { max_validation: 0 }),
            "max_validation"
        );
        RansacConfig::fpfh_baseline().validate().unwrap();
        RansacConfig::predator().validate().unwrap();
    }

    #[test]
    fn config_round_trips_and_rejects_unknown_keys() {
        let c = RansacConfig::fpfh_baseline();
        let s = toml::to_string(&c).unwrap();
        let back: RansacConfig = toml::from_str(&s).unwrap();
        assert_eq!(back, c);
        let partial: RansacConfig = toml::from_str("ransac_n = 3").unwrap();
        assert_eq!(partial.ransac_n, 3);
        assert_eq!(partial.max_iterations, 4_000_000);
        assert!(toml::from_str::<RansacConfig>("ransac_m = 3").is_err());
    }
}
