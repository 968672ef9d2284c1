//! The correspondence-graph estimator: a global registration from putative correspondences
//! that reasons about *pairs* of correspondences instead of sampling minimal sets.
//!
//! Two correct correspondences `(sᵢ, tᵢ)`, `(sⱼ, tⱼ)` preserve the distance between their
//! points under any rigid motion: `dᵢⱼ = |‖sᵢ − sⱼ‖ − ‖tᵢ − tⱼ‖|` is at most twice the noise
//! bound (TEASER++'s translation- and rotation-invariant measurements, Yang et al. 2020). The
//! estimator builds that graph and finds the motion in five steps:
//!
//! 1. **First-order compatibility.** Edge `i ~ j` when `dᵢⱼ < τ_c`
//!    ([`GraphConfig::compatibility_threshold`]), with the soft weight `1 − dᵢⱼ² / τ_c²`
//!    (SC²-PCR, Chen et al. CVPR 2022, Eq. 3). At most [`GraphConfig::max_correspondences`]
//!    correspondences enter the graph (the best-ranked ones when a ranking is given).
//! 2. **Seeds.** The leading eigenvector of the soft compatibility matrix (power iteration,
//!    spectral matching: Leordeanu & Hebert 2005) scores each correspondence; a correspondence
//!    is a seed when no correspondence within [`GraphConfig::nms_radius`] of its source point
//!    scores higher (non-maximum suppression), and the best `seed_ratio · K` of them are kept.
//! 3. **Second-order compatibility.** For a seed `s` and a neighbour `j`,
//!    `SC²(s, j) = |N(s) ∩ N(j)|`, the number of correspondences compatible with both
//!    (SC²-PCR Eq. 6); outliers rarely share many neighbours with an inlier, even when they are
//!    compatible with it by chance. The seed's consensus set is its `k1` best neighbours by SC²;
//!    SC² is recomputed inside that set and its `k2` best are kept (the two-stage sampling of
//!    SC²-PCR §3.3), weighted by the leading eigenvector of their local SC² matrix.
//! 4. **Hypotheses.** Each seed's consensus set gives one weighted Kabsch fit; every
//!    hypothesis is scored over *all* correspondences ([`GraphScoring`]), and the best wins (the
//!    higher-ranked seed on ties).
//! 5. **Refinement.** The winner is refitted on its inliers with Geman–McClure-style weights
//!    `1 / (1 + r² / τ²)` until its score stops improving (SC²-PCR's post-refinement).
//!
//! **Scoring.** [`GraphScoring::Truncated`] (default) scores a pose by the truncated quadratic
//! `Σ max(0, 1 − rᵢ² / τ²)` (MSAC, Torr & Zisserman 2000), which prefers the pose that puts its
//! inliers *closest*; [`GraphScoring::Count`] is the inlier count of Open3D's RANSAC. With
//! [`GraphConfig::ground`] (the default), a correspondence between two ground points weighs 0.2
//! in the seed scores (the spectral matrix becomes `wᵢ Mᵢⱼ wⱼ`), the hypothesis scores and the
//! refinement: the road around both sensors matches itself at equal positions and would
//! otherwise make the identity win ([`crate::ground_mask`], measured in docs/RESULTS.md).
//!
//! **Cost.** Steps 1–2 are `O(K²)` pairs of squared lengths (f32, vectorised, rows in
//! parallel; compatibility is decided without a square root, `|√a − √b| < τ_c` ⟺
//! `c < 0 ∨ c² < 4ab` with `c = a + b − τ_c²`); step 3 is `O(seeds · deg · K / 64)` bit
//! operations on packed adjacency rows (AVX2 + POPCNT where the CPU has them, with results
//! identical to the portable code: no fused operations). Nothing is random: the result depends
//! on the inputs only, never on the thread count (rows and seeds are computed in parallel and
//! combined in index order).

use nalgebra::Vector3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result, check_points, check_positive};
use crate::ground::{GroundConfig, correspondence_weights};
use crate::matching::Correspondence;
use crate::result::Registration;
use crate::rigid::Moments;
use apr_cloud::Pose;

/// How a hypothesis is scored over the correspondences.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GraphScoring {
    /// `Σ max(0, 1 − r² / τ²)` over all correspondences (MSAC's truncated quadratic).
    Truncated,
    /// The number of correspondences with `r < τ` (Open3D's RANSAC score).
    Count,
}

/// Parameters of [`graph_from_correspondences`]. Defaults: SC²-PCR's KITTI settings for
/// 0.3 m voxels (inlier threshold 0.6 m, compatibility 1.2 m, NMS 0.6 m, seed ratio 0.1,
/// k1 30, k2 20) with at most 5 000 correspondences in the graph.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GraphConfig {
    /// Inlier threshold τ \[m\]: a correspondence is an inlier of a pose when `‖T s − t‖ < τ`.
    /// Default 0.6.
    pub inlier_threshold: f64,
    /// Compatibility threshold τ_c \[m\] on `|‖sᵢ − sⱼ‖ − ‖tᵢ − tⱼ‖|`. Default 1.2 (2 τ: two
    /// endpoints, each off by up to τ).
    pub compatibility_threshold: f64,
    /// Correspondences in the graph \[count\], K; the best-ranked when a ranking is given,
    /// otherwise an evenly strided subset. Hypotheses are still scored over all. Default 5 000.
    pub max_correspondences: usize,
    /// Fraction of K kept as seeds after non-maximum suppression [0–1]. Default 0.1.
    pub seed_ratio: f64,
    /// Radius of the seeds' non-maximum suppression in the source cloud \[m\]. Default 0.6.
    pub nms_radius: f64,
    /// First-stage consensus set per seed \[count\]. Default 30.
    pub k1: usize,
    /// Second-stage consensus set per seed \[count\], at most `k1`. Default 20.
    pub k2: usize,
    /// Power iterations for the leading eigenvectors \[count\] (SC²-PCR runs 10). Default 10.
    pub power_iterations: usize,
    /// Refits of the winner on its inliers \[count\]; 0 skips refinement. Default 20.
    pub refine_iterations: usize,
    /// Hypothesis score. Default truncated.
    pub scoring: GraphScoring,
    /// Keep only mutual nearest neighbours when matching features
    /// ([`crate::register_features`]). Default false.
    pub mutual_filter: bool,
    /// Weigh down correspondences between two ground points in the seed scores, the
    /// hypothesis scores and the refinement ([`crate::GroundConfig`]; the points must be in
    /// z-up sensor frames); `None` treats every correspondence alike. Default on (weight 0.2).
    pub ground: Option<GroundConfig>,
}

impl Default for GraphConfig {
    fn default() -> Self {
        GraphConfig {
            inlier_threshold: 0.6,
            compatibility_threshold: 1.2,
            max_correspondences: 5_000,
            seed_ratio: 0.1,
            nms_radius: 0.6,
            k1: 30,
            k2: 20,
            power_iterations: 10,
            refine_iterations: 20,
            scoring: GraphScoring::Truncated,
            mutual_filter: false,
            ground: Some(GroundConfig::default()),
        }
    }
}

impl GraphConfig {
    /// The settings for FPFH: the defaults with the mutual filter (as the FPFH RANSAC
    /// baseline, [`crate::RansacConfig::fpfh_baseline`]).
    pub fn fpfh() -> Self {
        GraphConfig {
            mutual_filter: true,
            ..GraphConfig::default()
        }
    }

    /// Checks every field (the errors name the field).
    pub fn validate(&self) -> Result<()> {
        check_positive("inlier_threshold", self.inlier_threshold)?;
        check_positive("compatibility_threshold", self.compatibility_threshold)?;
        check_positive("nms_radius", self.nms_radius)?;
        if self.max_correspondences < 3 {
            return Err(Error::invalid(
                "max_correspondences",
                self.max_correspondences,
                "must be at least 3",
            ));
        }
        if !(self.seed_ratio > 0.0 && self.seed_ratio <= 1.0) {
            return Err(Error::invalid(
                "seed_ratio",
                self.seed_ratio,
                "must be in (0, 1]",
            ));
        }
        if self.k1 < 3 {
            return Err(Error::invalid("k1", self.k1, "must be at least 3"));
        }
        if self.k2 < 3 || self.k2 > self.k1 {
            return Err(Error::invalid(
                "k2",
                self.k2,
                "must be at least 3 and at most k1",
            ));
        }
        if let Some(g) = &self.ground {
            g.validate()?;
        }
        if self.power_iterations == 0 {
            return Err(Error::invalid("power_iterations", 0, "must be at least 1"));
        }
        Ok(())
    }
}

/// One adjacency row while the graph is built: bits, soft edges, NMS neighbours.
type GraphRow = (Vec<u64>, Vec<(u32, f32)>, Vec<u32>);

/// The graph's correspondences, their endpoints and packed adjacency.
struct Graph {
    /// Endpoints, structure of arrays: source x, y, z then target x, y, z.
    s: [Vec<f32>; 3],
    t: [Vec<f32>; 3],
    /// u64 words per adjacency row.
    words: usize,
    /// Row-major bitsets: bit `j` of row `i` set when `i ~ j` (and `i ≠ j`).
    bits: Vec<u64>,
    /// Soft compatibility of each edge, row by row: (neighbour, weight), neighbours ascending.
    soft: Vec<Vec<(u32, f32)>>,
    /// Whether some higher-scoring correspondence lies within the NMS radius is decided from
    /// these source-space neighbours (`‖sᵢ − sⱼ‖ < nms_radius`), per row.
    near: Vec<Vec<u32>>,
}

impl Graph {
    fn row(&self, i: usize) -> &[u64] {
        &self.bits[i * self.words..(i + 1) * self.words]
    }

    fn compatible(&self, i: usize, j: usize) -> bool {
        self.bits[i * self.words + j / 64] >> (j % 64) & 1 == 1
    }

    fn build(src: &[[f32; 3]], tgt: &[[f32; 3]], cfg: &GraphConfig) -> Graph {
        let k = src.len();
        let col = |p: &[[f32; 3]], c: usize| p.iter().map(|q| q[c]).collect::<Vec<f32>>();
        let s = [col(src, 0), col(src, 1), col(src, 2)];
        let t = [col(tgt, 0), col(tgt, 1), col(tgt, 2)];
        let words = k.div_ceil(64);
        let tau = cfg.compatibility_threshold as f32;
        let tau2 = tau * tau;
        let nms2 = (cfg.nms_radius * cfg.nms_radius) as f32;
        let avx2 = avx2_available();
        let rows: Vec<GraphRow> = (0..k)
            .into_par_iter()
            .map_init(
                || (vec![0f32; k], vec![0f32; k]),
                |(diff, ds2), i| {
                    let p = RowParams { words, tau2, nms2 };
                    #[cfg(target_arch = "x86_64")]
                    if avx2 {
                        // SAFETY: `avx2` is true only when the CPU reported AVX2 and POPCNT.
                        return unsafe { build_row_avx2(&s, &t, i, diff, ds2, &p) };
                    }
                    build_row(&s, &t, i, diff, ds2, &p)
                },
            )
            .collect();
        let mut bits = Vec::with_capacity(k * words);
        let mut soft = Vec::with_capacity(k);
        let mut near = Vec::with_capacity(k);
        for (b, s, n) in rows {
            bits.extend_from_slice(&b);
            soft.push(s);
            near.push(n);
        }
        Graph {
            s,
            t,
            words,
            bits,
            soft,
            near,
        }
    }

    fn source(&self, i: usize) -> Vector3<f64> {
        Vector3::new(
            self.s[0][i] as f64,
            self.s[1][i] as f64,
            self.s[2][i] as f64,
        )
    }

    fn target(&self, i: usize) -> Vector3<f64> {
        Vector3::new(
            self.t[0][i] as f64,
            self.t[1][i] as f64,
            self.t[2][i] as f64,
        )
    }
}

/// Constants of one adjacency row.
struct RowParams {
    words: usize,
    tau2: f32,
    nms2: f32,
}

/// Row `i` of the graph: the compatibility bits, the soft edges and the NMS neighbours.
#[inline(always)]
fn build_row(
    s: &[Vec<f32>; 3],
    t: &[Vec<f32>; 3],
    i: usize,
    diff: &mut [f32],
    ds2: &mut [f32],
    p: &RowParams,
) -> GraphRow {
    let (words, tau2, nms2) = (p.words, p.tau2, p.nms2);
    let k = s[0].len();
    let dt2 = diff;
    row_lengths(s, t, i, ds2, dt2);
    // `|‖sᵢ − sⱼ‖ − ‖tᵢ − tⱼ‖| < τ_c` as one byte per pair (a vectorisable pass), then packed
    // 64 to a word, then the set bits visited.
    // Bit 0 of each byte: compatible; bit 1: within the NMS radius in the source.
    let mut mask = vec![0u8; words * 64];
    for ((m, &a), &b) in mask[..k].iter_mut().zip(&ds2[..k]).zip(&dt2[..k]) {
        *m = compatible_lengths(a, b, tau2) as u8 | (((a < nms2) as u8) << 1);
    }
    let mut bits = vec![0u64; words];
    let mut near_bits = vec![0u64; words];
    for ((word, near_word), chunk) in bits
        .iter_mut()
        .zip(near_bits.iter_mut())
        .zip(mask.chunks_exact(64))
    {
        let (mut packed, mut packed_near) = (0u64, 0u64);
        for (bit, &m) in chunk.iter().enumerate() {
            packed |= ((m & 1) as u64) << bit;
            packed_near |= ((m >> 1) as u64) << bit;
        }
        *word = packed;
        *near_word = packed_near;
    }
    near_bits[i / 64] &= !(1u64 << (i % 64));
    bits[i / 64] &= !(1u64 << (i % 64));
    let mut soft = Vec::new();
    let mut near = Vec::new();
    for (w, &word) in bits.iter().enumerate() {
        let mut b = word;
        while b != 0 {
            let j = w * 64 + b.trailing_zeros() as usize;
            b &= b - 1;
            let d = ds2[j].sqrt() - dt2[j].sqrt();
            soft.push((j as u32, (1.0 - d * d / tau2).max(0.0)));
        }
    }
    for (w, &word) in near_bits.iter().enumerate() {
        let mut b = word;
        while b != 0 {
            near.push((w * 64 + b.trailing_zeros() as usize) as u32);
            b &= b - 1;
        }
    }
    (bits, soft, near)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,popcnt")]
fn build_row_avx2(
    s: &[Vec<f32>; 3],
    t: &[Vec<f32>; 3],
    i: usize,
    diff: &mut [f32],
    ds2: &mut [f32],
    p: &RowParams,
) -> GraphRow {
    build_row(s, t, i, diff, ds2, p)
}

/// Row `i` of the squared lengths `‖sᵢ − sⱼ‖²` into `ds2` and `‖tᵢ − tⱼ‖²` into `dt2` (one
/// vectorisable pass).
#[inline(always)]
fn row_lengths(s: &[Vec<f32>; 3], t: &[Vec<f32>; 3], i: usize, ds2: &mut [f32], dt2: &mut [f32]) {
    let k = s[0].len();
    let (sx, sy, sz) = (s[0][i], s[1][i], s[2][i]);
    let (tx, ty, tz) = (t[0][i], t[1][i], t[2][i]);
    let (ax, ay, az) = (&s[0][..k], &s[1][..k], &s[2][..k]);
    let (bx, by, bz) = (&t[0][..k], &t[1][..k], &t[2][..k]);
    let ds2 = &mut ds2[..k];
    let dt2 = &mut dt2[..k];
    for j in 0..k {
        let (dx, dy, dz) = (ax[j] - sx, ay[j] - sy, az[j] - sz);
        let (ex, ey, ez) = (bx[j] - tx, by[j] - ty, bz[j] - tz);
        ds2[j] = dx * dx + dy * dy + dz * dz;
        dt2[j] = ex * ex + ey * ey + ez * ez;
    }
}

/// `|√a − √b| < τ` without a square root: with `c = a + b − τ²`, it holds when `c < 0` or
/// `c² < 4ab` (`(c² − 4ab) = (d² − τ²)((√a + √b)² − τ²)` for `d = √a − √b`).
#[inline(always)]
fn compatible_lengths(a: f32, b: f32, tau2: f32) -> bool {
    let c = a + b - tau2;
    c < 0.0 || c * c < 4.0 * a * b
}

/// Whether the AVX2 + POPCNT kernels may run (the same results as the portable ones: no
/// fused operations, exact square roots).
fn avx2_available() -> bool {
    crate::cpu::avx2_popcnt()
}

/// The leading eigenvector of a symmetric non-negative matrix given as a row function, by
/// power iteration from the all-ones vector (normalised to unit length).
fn leading_eigenvector(
    n: usize,
    iterations: usize,
    mul: impl Fn(&[f64], usize) -> f64 + Sync,
) -> Vec<f64> {
    let mut v = vec![1.0 / (n as f64).sqrt(); n];
    for _ in 0..iterations {
        // Small matrices (the seeds' consensus sets) stay on the calling thread.
        let w: Vec<f64> = if n >= 1024 {
            (0..n).into_par_iter().map(|i| mul(&v, i)).collect()
        } else {
            (0..n).map(|i| mul(&v, i)).collect()
        };
        let norm = w.iter().map(|x| x * x).sum::<f64>().sqrt();
        if norm <= 0.0 || !norm.is_finite() {
            break;
        }
        let next: Vec<f64> = w.iter().map(|x| x / norm).collect();
        let change = next
            .iter()
            .zip(&v)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        v = next;
        if change < 1e-7 {
            break;
        }
    }
    v
}

/// Scores of a pose over correspondence endpoints.
struct Scorer<'a> {
    src: &'a [[f32; 3]],
    tgt: &'a [[f32; 3]],
    corr: &'a [Correspondence],
    tau2: f64,
    scoring: GraphScoring,
    /// Endpoints of every correspondence: source x, y, z, target x, y, z.
    soa: [Vec<f32>; 6],
    /// Weight of every correspondence in the score (ground: `GroundConfig::weight`).
    weights: Vec<f32>,
    avx2: bool,
}

impl<'a> Scorer<'a> {
    fn new(
        src: &'a [[f32; 3]],
        tgt: &'a [[f32; 3]],
        corr: &'a [Correspondence],
        tau: f64,
        scoring: GraphScoring,
        weights: Vec<f32>,
    ) -> Self {
        let col = |from_source: bool, k: usize| -> Vec<f32> {
            corr.iter()
                .map(|c| {
                    if from_source {
                        src[c.source as usize][k]
                    } else {
                        tgt[c.target as usize][k]
                    }
                })
                .collect()
        };
        let avx2 = crate::cpu::avx2();
        Scorer {
            src,
            tgt,
            corr,
            tau2: tau * tau,
            scoring,
            soa: [
                col(true, 0),
                col(true, 1),
                col(true, 2),
                col(false, 0),
                col(false, 1),
                col(false, 2),
            ],
            weights,
            avx2,
        }
    }
}

/// `Σ max(0, 1 − r²/τ²)` (or the count of `r² < τ²`) of the pose rows `m` over `soa`.
#[inline(always)]
fn score_soa(
    soa: &[Vec<f32>; 6],
    weights: &[f32],
    m: &[f32; 12],
    tau2: f32,
    truncated: bool,
) -> f64 {
    let n = soa[0].len();
    let weights = &weights[..n];
    let (sx, sy, sz) = (&soa[0][..n], &soa[1][..n], &soa[2][..n]);
    let (tx, ty, tz) = (&soa[3][..n], &soa[4][..n], &soa[5][..n]);
    let inv = 1.0 / tau2;
    // Eight partial sums in a fixed order: vectorisable, and the same on every run.
    let mut acc = [0f32; 8];
    for k in 0..n {
        let dx = m[0] * sx[k] + m[1] * sy[k] + m[2] * sz[k] + m[3] - tx[k];
        let dy = m[4] * sx[k] + m[5] * sy[k] + m[6] * sz[k] + m[7] - ty[k];
        let dz = m[8] * sx[k] + m[9] * sy[k] + m[10] * sz[k] + m[11] - tz[k];
        let d2 = dx * dx + dy * dy + dz * dz;
        let w = if truncated {
            (1.0 - d2 * inv).max(0.0)
        } else if d2 < tau2 {
            1.0
        } else {
            0.0
        };
        acc[k % 8] += w * weights[k];
    }
    acc.iter().map(|&a| a as f64).sum()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn score_avx2(
    soa: &[Vec<f32>; 6],
    weights: &[f32],
    m: &[f32; 12],
    tau2: f32,
    truncated: bool,
) -> f64 {
    score_soa(soa, weights, m, tau2, truncated)
}

impl Scorer<'_> {
    fn residual_sq(&self, pose: &Pose, c: &Correspondence) -> f64 {
        let a = self.src[c.source as usize];
        let b = self.tgt[c.target as usize];
        let p = pose * nalgebra::Point3::new(a[0] as f64, a[1] as f64, a[2] as f64);
        (p.coords - Vector3::new(b[0] as f64, b[1] as f64, b[2] as f64)).norm_squared()
    }

    /// The score of a pose (module docs), over the structure-of-arrays endpoints in `f32`
    /// (vectorised; the same for every thread count).
    fn score(&self, pose: &Pose) -> f64 {
        let h = pose.to_homogeneous();
        let m: [f32; 12] = std::array::from_fn(|k| h[(k / 4, k % 4)] as f32);
        let truncated = self.scoring == GraphScoring::Truncated;
        #[cfg(target_arch = "x86_64")]
        if self.avx2 {
            // SAFETY: `avx2` is true only when the CPU reported AVX2 at run time.
            return unsafe {
                score_avx2(&self.soa, &self.weights, &m, self.tau2 as f32, truncated)
            };
        }
        score_soa(&self.soa, &self.weights, &m, self.tau2 as f32, truncated)
    }

    /// (inliers, RMSE over them \[m\]).
    fn inliers(&self, pose: &Pose) -> (Vec<usize>, f64) {
        let mut inl = Vec::new();
        let mut err = 0.0;
        for (k, c) in self.corr.iter().enumerate() {
            let r2 = self.residual_sq(pose, c);
            if r2 < self.tau2 {
                inl.push(k);
                err += r2;
            }
        }
        let rmse = if inl.is_empty() {
            0.0
        } else {
            (err / inl.len() as f64).sqrt()
        };
        (inl, rmse)
    }
}

/// The `k` entries of `items` with the largest key, ties to the lower index, in that order.
fn top_k(mut items: Vec<(usize, f64)>, k: usize) -> Vec<usize> {
    items.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    items.truncate(k);
    items.into_iter().map(|(i, _)| i).collect()
}

/// What one seed gave.
#[derive(Debug, Clone, Copy)]
enum SeedOutcome {
    /// A weighted fit of its consensus set.
    Pose(Pose),
    /// Fewer than 3 correspondences compatible with it.
    Isolated,
    /// A consensus set whose fit leaves the rotation undetermined (collinear points).
    Degenerate,
}

/// One seed's hypothesis (module docs, step 3–4): the consensus set and its weighted fit.
fn seed_hypothesis(g: &Graph, seed: usize, cfg: &GraphConfig, avx2: bool) -> SeedOutcome {
    #[cfg(target_arch = "x86_64")]
    if avx2 {
        // SAFETY: `avx2` is true only when the CPU reported AVX2 and POPCNT.
        return unsafe { seed_hypothesis_avx2(g, seed, cfg) };
    }
    let _ = avx2;
    seed_hypothesis_impl(g, seed, cfg)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,popcnt")]
fn seed_hypothesis_avx2(g: &Graph, seed: usize, cfg: &GraphConfig) -> SeedOutcome {
    seed_hypothesis_impl(g, seed, cfg)
}

#[inline(always)]
fn seed_hypothesis_impl(g: &Graph, seed: usize, cfg: &GraphConfig) -> SeedOutcome {
    let row = g.row(seed);
    // SC²(seed, j) over the seed's neighbours; the seed itself leads (it shares every one).
    let mut cands: Vec<(usize, f64)> = vec![(seed, f64::INFINITY)];
    for &(j, _) in &g.soft[seed] {
        let j = j as usize;
        let shared: u32 = row
            .iter()
            .zip(g.row(j))
            .map(|(a, b)| (a & b).count_ones())
            .sum();
        cands.push((j, shared as f64));
    }
    if cands.len() < 3 {
        return SeedOutcome::Isolated;
    }
    let first = top_k(cands, cfg.k1);
    // Local hard compatibility and SC² inside the first-stage set.
    let n = first.len();
    let hard: Vec<bool> = (0..n * n)
        .map(|ab| {
            let (a, b) = (ab / n, ab % n);
            a == b || g.compatible(first[a], first[b])
        })
        .collect();
    let local_sc2 = |set: &[usize], a: usize, b: usize| -> f64 {
        if a != b && !hard[set[a] * n + set[b]] {
            return 0.0;
        }
        set.iter()
            .filter(|&&c| hard[set[a] * n + c] && hard[c * n + set[b]])
            .count() as f64
    };
    let all: Vec<usize> = (0..n).collect();
    let second_keys: Vec<(usize, f64)> = (0..n)
        .map(|b| {
            (
                b,
                if b == 0 {
                    f64::INFINITY
                } else {
                    local_sc2(&all, 0, b)
                },
            )
        })
        .collect();
    let second = top_k(second_keys, cfg.k2);
    let m = second.len();
    let mut sc2 = vec![0.0; m * m];
    for a in 0..m {
        for b in 0..m {
            if a != b {
                sc2[a * m + b] = local_sc2(&second, a, b);
            }
        }
    }
    let weights = leading_eigenvector(m, cfg.power_iterations, |v, a| {
        (0..m).map(|b| sc2[a * m + b] * v[b]).sum()
    });
    let mut acc = Moments::default();
    for (a, &b) in second.iter().enumerate() {
        let i = first[b];
        acc.add(&g.source(i), &g.target(i), weights[a].max(0.0));
    }
    match acc.solve(false) {
        Ok(s) => SeedOutcome::Pose(s.target_from_source),
        Err(_) => SeedOutcome::Degenerate,
    }
}

/// The correspondence-graph estimator (module docs) over putative correspondences.
///
/// `ranking`, when given, holds one value per correspondence, lower is better (e.g. the
/// feature-space distance); it chooses which `max_correspondences` enter the graph. All
/// correspondences are scored either way.
///
/// Errors: an invalid config, fewer than 3 correspondences, an index out of range, non-finite
/// points, a ranking of the wrong length or with NaN, or [`Error::Unsupported`] when the best
/// pose has fewer than 3 inliers.
pub fn graph_from_correspondences(
    source: &[[f32; 3]],
    target: &[[f32; 3]],
    correspondences: &[Correspondence],
    ranking: Option<&[f32]>,
    cfg: &GraphConfig,
) -> Result<Registration> {
    cfg.validate()?;
    if correspondences.len() < 3 {
        return Err(Error::TooFew {
            name: "correspondences",
            got: correspondences.len(),
            need: 3,
        });
    }
    crate::ransac::check_correspondences(source, target, correspondences)?;
    check_points("source", source)?;
    check_points("target", target)?;
    if let Some(r) = ranking {
        crate::error::check_same_len("ranking", r.len(), "correspondences", correspondences.len())?;
        if let Some(index) = r.iter().position(|x| x.is_nan()) {
            return Err(Error::NonFinite {
                name: "ranking",
                index,
            });
        }
    }
    let n = correspondences.len();
    let k = n.min(cfg.max_correspondences);
    let chosen: Vec<usize> = match ranking {
        Some(r) if k < n => {
            let mut idx: Vec<usize> = (0..n).collect();
            idx.sort_by(|&a, &b| r[a].total_cmp(&r[b]).then(a.cmp(&b)));
            idx.truncate(k);
            idx
        }
        _ => (0..k).map(|i| i * n / k).collect(),
    };
    let sp: Vec<[f32; 3]> = chosen
        .iter()
        .map(|&i| source[correspondences[i].source as usize])
        .collect();
    let tp: Vec<[f32; 3]> = chosen
        .iter()
        .map(|&i| target[correspondences[i].target as usize])
        .collect();
    // Ground-to-ground correspondences weigh less (crate::ground's module docs).
    let weights = correspondence_weights(source, target, correspondences, cfg.ground.as_ref());
    let g = Graph::build(&sp, &tp, cfg);
    let w_graph: Vec<f64> = chosen.iter().map(|&i| weights[i] as f64).collect();

    // Seeds: spectral scores, non-maximum suppression in the source cloud.
    // The soft matrix with the ground weights folded in: wᵢ · Mᵢⱼ · wⱼ.
    let weighted: Vec<Vec<(u32, f32)>> = (0..k)
        .into_par_iter()
        .map(|i| {
            g.soft[i]
                .iter()
                .map(|&(j, w)| (j, w * (w_graph[i] * w_graph[j as usize]) as f32))
                .collect()
        })
        .collect();
    let score = leading_eigenvector(k, cfg.power_iterations, |v, i| {
        weighted[i]
            .iter()
            .map(|&(j, w)| w as f64 * v[j as usize])
            .sum::<f64>()
    });
    let local_max: Vec<(usize, f64)> = (0..k)
        .filter(|&i| g.near[i].iter().all(|&j| score[i] >= score[j as usize]))
        .map(|i| (i, score[i]))
        .collect();
    let num_seeds = ((k as f64 * cfg.seed_ratio).ceil() as usize).max(1);
    let seeds = top_k(local_max, num_seeds);

    let avx2 = avx2_available();
    let outcomes: Vec<SeedOutcome> = seeds
        .par_iter()
        .map(|&s| seed_hypothesis(&g, s, cfg, avx2))
        .collect();
    let hypotheses: Vec<Option<Pose>> = outcomes
        .iter()
        .map(|o| match o {
            SeedOutcome::Pose(p) => Some(*p),
            _ => None,
        })
        .collect();
    let scorer = Scorer::new(
        source,
        target,
        correspondences,
        cfg.inlier_threshold,
        cfg.scoring,
        weights,
    );
    let scored: Vec<Option<(Pose, f64)>> = hypotheses
        .par_iter()
        .map(|h| h.map(|p| (p, scorer.score(&p))))
        .collect();
    let mut best: Option<(Pose, f64)> = None;
    for (p, sc) in scored.into_iter().flatten() {
        if best.is_none_or(|(_, b)| sc > b) {
            best = Some((p, sc));
        }
    }
    let num_hypotheses = seeds.len();
    let Some((mut pose, mut best_score)) = best else {
        if outcomes
            .iter()
            .any(|o| matches!(o, SeedOutcome::Degenerate))
        {
            return Err(Error::Degenerate {
                reason: "every consensus set of the graph estimator is collinear: the rotation \
                         about their line is undetermined",
            });
        }
        return Err(Error::Unsupported {
            estimator: "the graph estimator",
            num_inliers: 0,
            need: 3,
            num_iterations: num_hypotheses,
        });
    };

    // Refinement: Geman–McClure-weighted refits on the inliers while the score improves.
    for _ in 0..cfg.refine_iterations {
        let mut acc = Moments::default();
        let mut count = 0;
        for (c, &w) in correspondences.iter().zip(&scorer.weights) {
            let r2 = scorer.residual_sq(&pose, c);
            if r2 < scorer.tau2 {
                let a = source[c.source as usize];
                let b = target[c.target as usize];
                acc.add(
                    &Vector3::new(a[0] as f64, a[1] as f64, a[2] as f64),
                    &Vector3::new(b[0] as f64, b[1] as f64, b[2] as f64),
                    w as f64 / (1.0 + r2 / scorer.tau2),
                );
                count += 1;
            }
        }
        if count < 3 {
            break;
        }
        let Ok(refit) = acc.solve(false) else { break };
        let sc = scorer.score(&refit.target_from_source);
        if sc <= best_score {
            break;
        }
        pose = refit.target_from_source;
        best_score = sc;
    }

    let (inliers, rmse) = scorer.inliers(&pose);
    if inliers.len() < 3 {
        return Err(Error::Unsupported {
            estimator: "the graph estimator",
            num_inliers: inliers.len(),
            need: 3,
            num_iterations: num_hypotheses,
        });
    }
    tracing::debug!(
        graph = k,
        seeds = num_hypotheses,
        num_inliers = inliers.len(),
        "graph estimator finished"
    );
    Ok(Registration {
        target_from_source: pose,
        num_correspondences: n,
        num_inliers: inliers.len(),
        inlier_ratio: inliers.len() as f64 / n as f64,
        inlier_rmse: rmse,
        num_iterations: num_hypotheses,
        converged: true,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};

    /// `n` correspondences of which the first `inliers` follow `pose` (with noise), the rest
    /// random.
    fn synthetic(
        n: usize,
        inliers: usize,
        pose: &Pose,
        seed: u64,
    ) -> (Vec<[f32; 3]>, Vec<[f32; 3]>, Vec<Correspondence>) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut src = Vec::with_capacity(n);
        let mut tgt = Vec::with_capacity(n);
        for i in 0..n {
            let s: [f32; 3] = [
                rng.random_range(-40.0..40.0),
                rng.random_range(-40.0..40.0),
                rng.random_range(-2.0..6.0),
            ];
            let t = if i < inliers {
                let p = pose * nalgebra::Point3::new(s[0] as f64, s[1] as f64, s[2] as f64);
                [
                    p.x as f32 + rng.random_range(-0.1..0.1),
                    p.y as f32 + rng.random_range(-0.1..0.1),
                    p.z as f32 + rng.random_range(-0.1..0.1),
                ]
            } else {
                [
                    rng.random_range(-40.0..40.0),
                    rng.random_range(-40.0..40.0),
                    rng.random_range(-2.0..6.0),
                ]
            };
            src.push(s);
            tgt.push(t);
        }
        let corr = (0..n as u32)
            .map(|i| Correspondence {
                source: i,
                target: i,
            })
            .collect();
        (src, tgt, corr)
    }

    #[test]
    fn recovers_a_pose_at_95_percent_outliers() {
        let pose = Pose::new(
            Vector3::new(12.0, -3.0, 0.4),
            Vector3::new(0.01, -0.02, 0.9),
        );
        let (s, t, c) = synthetic(2000, 100, &pose, 1);
        let r = graph_from_correspondences(&s, &t, &c, None, &GraphConfig::default()).unwrap();
        let e = crate::pose_error(&r.target_from_source, &pose);
        assert!(e.rre_deg < 0.5 && e.rte_m < 0.2, "{e:?}");
        assert!(r.num_inliers >= 95, "{r}");
    }

    #[test]
    fn deterministic_across_thread_counts() {
        let pose = Pose::new(Vector3::new(5.0, 1.0, 0.0), Vector3::new(0.0, 0.0, -0.5));
        let (s, t, c) = synthetic(1500, 60, &pose, 2);
        let run = |threads| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| {
                    graph_from_correspondences(&s, &t, &c, None, &GraphConfig::default()).unwrap()
                })
        };
        assert_eq!(run(1), run(3));
    }

    #[test]
    fn the_ranking_chooses_the_graph() {
        // 6 000 correspondences, the 200 inliers ranked best: a 500-correspondence graph of the
        // best-ranked holds them all; an unranked strided one holds about 17.
        let pose = Pose::new(Vector3::new(-8.0, 2.0, 0.1), Vector3::new(0.0, 0.0, 2.0));
        let (s, t, c) = synthetic(6000, 200, &pose, 3);
        let ranking: Vec<f32> = (0..6000).map(|i| if i < 200 { 0.0 } else { 1.0 }).collect();
        let cfg = GraphConfig {
            max_correspondences: 500,
            ..GraphConfig::default()
        };
        let r = graph_from_correspondences(&s, &t, &c, Some(&ranking), &cfg).unwrap();
        let e = crate::pose_error(&r.target_from_source, &pose);
        assert!(e.rre_deg < 0.5 && e.rte_m < 0.2, "{e:?}");
        assert_eq!(r.num_correspondences, 6000);
        assert!(matches!(
            graph_from_correspondences(&s, &t, &c, Some(&ranking[1..]), &cfg),
            Err(Error::LengthMismatch { .. })
        ));
    }

    #[test]
    fn config_validation_names_the_field() {
        let bad = |f: fn(&mut GraphConfig)| {
            let mut c = GraphConfig::default();
            f(&mut c);
            match c.validate() {
                Err(Error::InvalidParameter { name, .. }) => name,
                other => panic!("expected an error, got {other:?}"),
            }
        };
        assert_eq!(bad(|c| c.inlier_threshold = 0.0), "inlier_threshold");
        assert_eq!(
            bad(|c| c.compatibility_threshold = f64::NAN),
            "compatibility_threshold"
        );
        assert_eq!(bad(|c| c.max_correspondences = 2), "max_correspondences");
        assert_eq!(bad(|c| c.seed_ratio = 0.0), "seed_ratio");
        assert_eq!(bad(|c| c.k2 = 40), "k2");
        assert_eq!(bad(|c| c.k1 = 2), "k1");
        assert_eq!(bad(|c| c.power_iterations = 0), "power_iterations");
        assert_eq!(bad(|c| c.nms_radius = -1.0), "nms_radius");
    }
}
