//! Registration evaluation of descriptors on pair lists: the protocol of APR's testers
//! (FCGF_APR `scripts/test_apr.py` and `scripts/test_fcgf.py`; docs/REFERENCES.md, the
//! evaluation rows) with FPFH as a built-in baseline, and the tables of the paper
//! (Table 1: RRE / RTE / RR under the loose, normal and strict criteria; Table 3: RR per
//! distance bin under the normal criterion).
//!
//! Per pair and method ([`register_pair`] for two loose scans):
//! 1. each key frame is voxelized as in training (`floor(p / v)`, the first raw point of each
//!    voxel, 0.3 m) and described: a learned [`Encoder`] gives its descriptors of every voxel
//!    (`data.max_range` applied as in training); [`MethodKind::Fpfh`] gives 33-D FPFH of the
//!    same voxel points (normals 0.6 m / 30, FPFH 1.5 m / 100);
//! 2. optionally `sample_points` voxels of each cloud are drawn (FCGF_APR `test_fcgf.py`'s
//!    5000 random points; the default keeps every voxel, as `test_apr.py`);
//! 3. source → target nearest neighbours in feature space and a global estimator, through
//!    [`apr_register::register_features`]'s matching: RANSAC with
//!    [`apr_register::RansacConfig`] (default: the reference's 0.3 m, `ransac_n` 4,
//!    EdgeLength 0.9 + Distance 0.3 m, no mutual filter, confidence 1, 4 000 000 iterations),
//!    and/or the correspondence-graph estimator ([`apr_register::GraphConfig`]; rows
//!    `NAME [graph]`), as [`EvalConfig::estimators`] lists;
//! 4. optionally ICP on the voxel points (point-to-plane needs target normals, estimated with
//!    the FPFH normal settings when the method has none);
//! 5. RRE / RTE against the ground truth and the verdict under each named criterion.
//!
//! **Density variation** (paper §5, "Impact of Density Variation", Table 5):
//! [`EvalConfig::source_keep_fraction`] keeps a seeded random fraction of every source scan's
//! raw points before step 1, so one cloud of each pair is sparser than the other.
//!
//! FPFH goes through the same voxels and matching as the learned descriptors, but by default
//! with its own RANSAC recipe ([`EvalConfig::fpfh_ransac`]: the project's FPFH baseline, mutual
//! filter, `ransac_n` 3, 0.6 m): under the reference's settings its few percent of correct
//! matches almost never yield a hypothesis that passes the checkers (`fpfh_ransac = None` runs
//! it so). Predator encoders take Predator's tester's RANSAC ([`EvalConfig::predator_ransac`]:
//! 50 000 iterations stopping after 1 000 validated hypotheses, on the 5 000 score-sampled
//! points), as the paper's Predator rows were made; `predator_ransac = None` gives them the
//! learned descriptors' `ransac`. Each record also carries the correspondences' true inlier ratio, which tells a
//! descriptor that gave RANSAC nothing from a RANSAC budget that was too small.
//!
//! **No pair is dropped.** A pair whose ground truth or frames fail to load, whose
//! descriptors fail, or for which RANSAC finds no hypothesis passing the checkers is a
//! [`PairRecord`] with that [`PairStatus`], no estimate and infinite errors: it counts in
//! every denominator as a failure. (The reference testers skip such pairs, which inflates
//! recall: quirk 12 of docs/REFERENCES.md.)
//!
//! The driver [`evaluate`] reads pairs through a [`PairSource`] (the caller opens datasets or
//! simulations) and reports each record to an [`EvalObserver`] (progress); it prints nothing
//! and touches no file. [`report`] aggregates records into [`EvalReport`] and renders CSV,
//! JSON and Markdown, and parses them back.
//!
//! **Determinism.** RANSAC and the point sampling draw from streams derived from the seeds in
//! [`EvalConfig`] and the pair's identity (sequence, t0, t1), so a pair's result does not depend
//! on the list it is evaluated in, its position there, or the thread count.

pub mod report;
pub mod stats;
pub mod turn;

use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;
use std::time::Instant;

use apr_cloud::{PointCloud, Pose};
use apr_data::Pair;
use apr_register::{
    Estimator, EstimatorKind, FeatureView, FpfhConfig, GraphConfig, IcpConfig, IcpMethod,
    NormalConfig, PoseError, RansacConfig, Registration, SuccessCriterion,
};
use serde::{Deserialize, Serialize};

use crate::features::Encoder;
use crate::rng::{Purpose, derive};
use crate::{Error, Result};

pub use report::{
    BinSummary, CriterionSummary, EvalReport, MarkdownTable, MethodSummary, NamedCriterion,
    parse_markdown_tables, parse_records_csv, records_csv, summarize,
};
pub use turn::Turned;

/// FPFH descriptors of the voxel points (the built-in baseline).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FpfhMethodConfig {
    /// Voxel edge \[m\]. Default 0.3 (the learned encoders' `data.voxel_size`).
    pub voxel_size: f32,
    /// Normal estimation. Default 0.6 m / 30 (2 × voxel, Open3D's FPFH recipe).
    pub normals: NormalConfig,
    /// FPFH. Default 1.5 m / 100 (5 × voxel).
    pub fpfh: FpfhConfig,
}

impl Default for FpfhMethodConfig {
    fn default() -> Self {
        FpfhMethodConfig {
            voxel_size: 0.3,
            normals: NormalConfig::default(),
            fpfh: FpfhConfig::default(),
        }
    }
}

impl FpfhMethodConfig {
    /// The defaults with the voxel-dependent radii scaled to `voxel` \[m\] (normals 2 v,
    /// FPFH 5 v, as Open3D's recipe at 0.3 m).
    pub fn for_voxel(voxel: f32) -> Self {
        let mut c = FpfhMethodConfig {
            voxel_size: voxel,
            ..FpfhMethodConfig::default()
        };
        c.normals.radius = 2.0 * voxel;
        c.fpfh.radius = 5.0 * voxel;
        c
    }
}

/// How a method describes a scan.
#[derive(Debug, Clone)]
pub enum MethodKind {
    /// FPFH of the voxel points.
    Fpfh(FpfhMethodConfig),
    /// A learned encoder (trained, or a seeded initialisation: [`Encoder::random`]).
    Encoder(Box<Encoder>),
}

/// A named descriptor method; the name labels its rows in every table.
#[derive(Debug, Clone)]
pub struct EvalMethod {
    /// Row label (`FPFH`, `FCGF`, `FCGF+APR(a)`, …).
    pub name: String,
    /// What computes the descriptors.
    pub kind: MethodKind,
}

/// The descriptors of one scan, row-aligned with its voxel points.
#[derive(Debug, Clone, PartialEq)]
pub struct Described {
    /// Representative point of each voxel \[m\].
    pub points: Vec<[f32; 3]>,
    /// Descriptors, `dim` per voxel, row-major.
    pub features: Vec<f32>,
    /// Descriptor dimension.
    pub dim: usize,
    /// Unit normals of the voxel points, when the method computed them (FPFH).
    pub normals: Option<Vec<[f32; 3]>>,
    /// Predator: the points registration uses are drawn by score ([`ScoredSampling`]).
    pub scored: Option<ScoredSampling>,
    /// Points of the raw scan.
    pub num_input_points: usize,
    /// Wall time of voxelization and description \[s\].
    pub seconds: f64,
}

/// Predator's sampling of the points of a described scan (`KITTITester`): when the scan has
/// more than `num_points`, that many are drawn without replacement with probability ∝ the
/// point's overlap × matchability score. Should fewer points than that have a positive score
/// (where the reference's `np.random.choice` raises and the pair is lost), every positive one
/// is kept and the rest are drawn uniformly among the others. It takes the place of
/// [`EvalConfig::sample_points`] for the scans it comes with.
#[derive(Debug, Clone, PartialEq)]
pub struct ScoredSampling {
    /// Overlap × matchability of each point \[1\].
    pub scores: Vec<f32>,
    /// Points kept at most \[points\] (`predator.num_sample_points`, 5000).
    pub num_points: usize,
}

impl EvalMethod {
    /// FPFH with the default settings, named `FPFH`.
    pub fn fpfh() -> EvalMethod {
        EvalMethod {
            name: "FPFH".to_string(),
            kind: MethodKind::Fpfh(FpfhMethodConfig::default()),
        }
    }

    /// FPFH at `voxel` \[m\] ([`FpfhMethodConfig::for_voxel`]).
    pub fn fpfh_at(voxel: f32) -> EvalMethod {
        EvalMethod {
            name: "FPFH".to_string(),
            kind: MethodKind::Fpfh(FpfhMethodConfig::for_voxel(voxel)),
        }
    }

    /// A learned encoder under `name`.
    pub fn encoder(name: impl Into<String>, encoder: Encoder) -> EvalMethod {
        EvalMethod {
            name: name.into(),
            kind: MethodKind::Encoder(Box::new(encoder)),
        }
    }

    /// Describes `cloud` turned by `heading` \[rad\] about its sensor's vertical axis, with the
    /// voxel points (and normals) turned back into `cloud`'s frame: the descriptors of the scan
    /// as if the sensor had faced another way ([`HeadingSearch`]).
    pub fn describe_turned(&self, cloud: &PointCloud, heading: f64) -> Result<Described> {
        let turn = turn::heading_turn(heading);
        let mut d = self.describe(&cloud.transformed(&turn))?;
        let back = turn.inverse();
        apr_cloud::transform_points(&mut d.points, &back);
        if let Some(n) = d.normals.as_mut() {
            let r = Pose::from_parts(nalgebra::Translation3::identity(), back.rotation);
            apr_cloud::transform_points(n, &r);
        }
        Ok(d)
    }

    /// Whether the method describes a scan against the other scan of its pair (Predator):
    /// [`EvalMethod::describe_pair`] then, and no descriptor is reused across pairs.
    pub fn describes_pairs(&self) -> bool {
        matches!(&self.kind, MethodKind::Encoder(e) if e.describes_pairs())
    }

    /// Describes both scans of a pair; each [`Described::seconds`] is half the pair's time.
    pub fn describe_pair(
        &self,
        source: &PointCloud,
        target: &PointCloud,
    ) -> Result<(Described, Described)> {
        let MethodKind::Encoder(enc) = &self.kind else {
            return Ok((self.describe(source)?, self.describe(target)?));
        };
        let t = Instant::now();
        let (fs, ft) = enc.pair_features(source, target)?;
        let half = t.elapsed().as_secs_f64() / 2.0;
        let num_points = enc.config().predator.num_sample_points;
        let wrap = |f: crate::features::ScanFeatures, n: usize| Described {
            points: f.points,
            features: f.features,
            dim: f.dim,
            normals: None,
            scored: f.scores.map(|scores| ScoredSampling { scores, num_points }),
            num_input_points: n,
            seconds: half,
        };
        Ok((wrap(fs, source.len()), wrap(ft, target.len())))
    }

    /// Voxelizes and describes `cloud` (module docs, step 1).
    pub fn describe(&self, cloud: &PointCloud) -> Result<Described> {
        let t = Instant::now();
        let mut d = match &self.kind {
            MethodKind::Encoder(enc) => {
                let f = enc.features(cloud)?;
                Described {
                    points: f.points,
                    features: f.features,
                    dim: f.dim,
                    normals: None,
                    scored: None,
                    num_input_points: cloud.len(),
                    seconds: 0.0,
                }
            }
            MethodKind::Fpfh(cfg) => {
                let q = apr_cloud::voxel::quantize(cloud.positions(), cfg.voxel_size)?;
                let points: Vec<[f32; 3]> = q
                    .indices
                    .iter()
                    .map(|&i| cloud.positions()[i as usize])
                    .collect();
                let (normals, features) = if points.is_empty() {
                    (Vec::new(), Vec::new())
                } else {
                    let (n, f) =
                        apr_register::compute_normals_and_fpfh(&points, &cfg.normals, &cfg.fpfh)?;
                    (n, f.as_slice().to_vec())
                };
                Described {
                    points,
                    features,
                    dim: apr_register::FPFH_DIM,
                    normals: Some(normals),
                    scored: None,
                    num_input_points: cloud.len(),
                    seconds: 0.0,
                }
            }
        };
        d.seconds = t.elapsed().as_secs_f64();
        Ok(d)
    }
}

/// Settings of an evaluation. `Default` is the reference protocol of FCGF_APR `test_apr.py`
/// (docs/REFERENCES.md, the evaluation row) without ICP, over the paper's distance bins.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// RANSAC of the learned descriptors (default: the reference, 4 000 000 iterations;
    /// `max_iterations` is the iteration budget). Its seed is mixed with each pair's identity.
    pub ransac: RansacConfig,
    /// RANSAC of FPFH; `None` runs FPFH with `ransac` too. Default: the project's FPFH
    /// baseline ([`RansacConfig::fpfh_baseline`]: mutual filter, `ransac_n` 3, 0.6 m,
    /// confidence 0.999, 50 000 iterations): with the reference's settings (no mutual filter,
    /// 4 points within 0.3 m) FPFH's few percent of correct matches almost never give a
    /// hypothesis that passes the checkers within a budget that fits a CPU.
    pub fpfh_ransac: Option<RansacConfig>,
    /// RANSAC of Predator encoders (rows "Predator", "Predator+APR(a)"); `None` runs them with
    /// `ransac` too. Default: Predator's KITTI tester ([`RansacConfig::predator`]: 50 000
    /// iterations, stopping after 1 000 validated hypotheses, 0.3 m, `ransac_n` 4), the
    /// protocol of the paper's Predator rows (Predator_APR tests with Predator's tester).
    pub predator_ransac: Option<RansacConfig>,
    /// The correspondence-graph estimator of the learned descriptors (default
    /// [`GraphConfig::default`]: SC²-PCR's KITTI settings, no mutual filter).
    pub graph: GraphConfig,
    /// The graph estimator of FPFH; `None` runs FPFH with `graph` too. Default
    /// [`GraphConfig::fpfh`] (the mutual filter, as FPFH's RANSAC).
    pub fpfh_graph: Option<GraphConfig>,
    /// The global estimators evaluated, each a row per method: RANSAC rows carry the method's
    /// name, graph rows `NAME [graph]` ([`row_name`]). Default RANSAC only (the reference).
    pub estimators: Vec<EstimatorKind>,
    /// Voxels drawn from each cloud before matching \[points\]; `None` keeps all (`test_apr.py`),
    /// `Some(5000)` is `test_fcgf.py`'s sampling mode.
    pub sample_points: Option<usize>,
    /// Seed of the point sampling (mixed with each pair's identity).
    pub sample_seed: u64,
    /// ICP refinement of the RANSAC estimate on the voxel points; `None` skips it (the
    /// reference).
    pub icp: Option<IcpConfig>,
    /// Normals for point-to-plane ICP when the method has none.
    pub icp_normals: NormalConfig,
    /// Distance bins of Table 3 \[m\]: a pair belongs to the first bin with `d1 ≤ d ≤ d2`.
    /// Default the paper's [5, 10], [10, 20], [20, 30], [30, 40], [40, 50].
    pub bins: Vec<[f64; 2]>,
    /// The criterion of Table 3 (the paper: normal).
    pub bin_criterion: NamedCriterion,
    /// Distance ranges \[m\] over which the paired comparisons are also reported, beside each
    /// bin and the whole list (default: [10, 30], where the paper's APR gains most).
    pub comparison_ranges: Vec<[f64; 2]>,
    /// Test-time heading search for the learned descriptors ([`HeadingSearch`]); `None` (the
    /// default, the reference protocol) describes each scan once as it is.
    pub heading_search: Option<HeadingSearch>,
    /// The density study (paper Table 5: "one point cloud out of every pair downsampled"):
    /// keep this fraction of each source scan's raw points, in (0, 1] \[1\]; `None` (the
    /// default) keeps every point. The draw is uniform without replacement, seeded by
    /// `sample_seed` and the frame's identity (so a frame is thinned alike in every pair and
    /// run), and the kept points stay in scan order. The target scan is never thinned.
    pub source_keep_fraction: Option<f64>,
}

/// Test-time heading search: a learned encoder is only as invariant to the heading as its
/// training rotations made it, so the source scan is described under `num_headings` turns about
/// its sensor (`k·360°/n`, `k = 0…n−1`; the voxel points turned back, so every candidate
/// estimates the same `target_from_source`), each candidate is registered against the target
/// with a `probe_iterations` RANSAC on `probe_points` sampled voxels of each side, and the full
/// matching and RANSAC (and ICP) run on the candidate with the most inliers. Costs `n − 1` more
/// source descriptions and `n` small matchings per pair; FPFH, invariant by construction, is
/// not searched.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HeadingSearch {
    /// Headings tried, evenly spaced over the circle \[count\] (at least 2).
    pub num_headings: usize,
    /// RANSAC hypotheses of each heading's probe \[count\] (at least 1).
    pub probe_iterations: usize,
    /// Voxels sampled from each cloud for the probes \[points\] (at least 1), seeded as
    /// [`EvalConfig::sample_points`]; the full registration matches as configured.
    pub probe_points: usize,
    /// Headings with the best probe scores that get the full registration \[count\] (at
    /// least 1); the one whose full RANSAC finds the most inliers wins. Each finalist costs
    /// one full registration; `num_headings` finalists is the exhaustive search.
    pub finalists: usize,
    /// How each heading is scored before the finalists are chosen.
    pub probe: HeadingProbe,
}

/// The score of one heading candidate in a [`HeadingSearch`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HeadingProbe {
    /// Inliers of a `probe_iterations` RANSAC on `probe_points` sampled voxels of each side.
    /// Weak at low inlier ratios: with a few per cent of correct matches (and fewer still
    /// between two samples) 100 000 hypotheses rarely hold four correct ones.
    Ransac,
    /// Mutual nearest neighbours in feature space between `probe_points` sampled source voxels
    /// and every target voxel (the default): no RANSAC, so it does not need the millions of
    /// hypotheses that low inlier ratios take; descriptors computed under the right heading
    /// agree with the target's more often.
    #[default]
    MutualMatches,
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig {
            ransac: RansacConfig::default(),
            fpfh_ransac: Some(RansacConfig::fpfh_baseline()),
            predator_ransac: Some(RansacConfig::predator()),
            graph: GraphConfig::default(),
            fpfh_graph: Some(GraphConfig::fpfh()),
            estimators: vec![EstimatorKind::Ransac],
            sample_points: None,
            sample_seed: 0,
            icp: None,
            icp_normals: NormalConfig::default(),
            bins: vec![
                [5.0, 10.0],
                [10.0, 20.0],
                [20.0, 30.0],
                [30.0, 40.0],
                [40.0, 50.0],
            ],
            bin_criterion: NamedCriterion::Normal,
            comparison_ranges: vec![[10.0, 30.0]],
            heading_search: None,
            source_keep_fraction: None,
        }
    }
}

impl EvalConfig {
    /// The RANSAC settings of `method`.
    pub fn ransac_for(&self, method: &EvalMethod) -> &RansacConfig {
        match (&method.kind, &self.fpfh_ransac, &self.predator_ransac) {
            (MethodKind::Fpfh(_), Some(r), _) => r,
            (MethodKind::Encoder(e), _, Some(r)) if e.describes_pairs() => r,
            _ => &self.ransac,
        }
    }

    /// FPFH's estimator thresholds scaled to `voxel` \[m\]: RANSAC's inlier and Distance
    /// thresholds 2 v, the graph's inlier threshold and NMS radius 2 v, its compatibility 4 v
    /// (the defaults at 0.3 m). Sets `fpfh_ransac` and `fpfh_graph` when they were `None`.
    pub fn scale_fpfh_estimators(&mut self, voxel: f32) {
        let v = voxel as f64;
        let mut r = self.fpfh_ransac.unwrap_or(self.ransac);
        r.max_correspondence_distance = 2.0 * v;
        r.distance_threshold = r.distance_threshold.map(|_| 2.0 * v);
        self.fpfh_ransac = Some(r);
        let mut g = self.fpfh_graph.unwrap_or(self.graph);
        g.inlier_threshold = 2.0 * v;
        g.compatibility_threshold = 4.0 * v;
        g.nms_radius = 2.0 * v;
        self.fpfh_graph = Some(g);
    }

    /// The graph-estimator settings of `method`.
    pub fn graph_for(&self, method: &EvalMethod) -> &GraphConfig {
        match (&method.kind, &self.fpfh_graph) {
            (MethodKind::Fpfh(_), Some(g)) => g,
            _ => &self.graph,
        }
    }

    /// The estimator of `kind` with `method`'s settings.
    pub fn estimator_for(&self, method: &EvalMethod, kind: EstimatorKind) -> Estimator {
        match kind {
            EstimatorKind::Ransac => Estimator::Ransac(*self.ransac_for(method)),
            EstimatorKind::Graph => Estimator::Graph(*self.graph_for(method)),
        }
    }

    /// The report's row names: each method with each estimator, method-major.
    pub fn row_names(&self, methods: &[EvalMethod]) -> Vec<String> {
        methods
            .iter()
            .flat_map(|m| self.estimators.iter().map(|&k| row_name(&m.name, k)))
            .collect()
    }

    /// Checks every field (errors name the field).
    pub fn validate(&self) -> Result<()> {
        self.ransac
            .validate()
            .map_err(|e| Error::config("ransac", "", e.to_string()))?;
        self.graph
            .validate()
            .map_err(|e| Error::config("graph", "", e.to_string()))?;
        if let Some(g) = &self.fpfh_graph {
            g.validate()
                .map_err(|e| Error::config("fpfh_graph", "", e.to_string()))?;
        }
        if self.estimators.is_empty() {
            return Err(Error::config(
                "estimators",
                "[]",
                "evaluate at least one estimator",
            ));
        }
        for (i, k) in self.estimators.iter().enumerate() {
            if self.estimators[..i].contains(k) {
                return Err(Error::config("estimators", k.name(), "listed twice"));
            }
        }
        if let Some(r) = &self.fpfh_ransac {
            r.validate()
                .map_err(|e| Error::config("fpfh_ransac", "", e.to_string()))?;
        }
        if let Some(r) = &self.predator_ransac {
            r.validate()
                .map_err(|e| Error::config("predator_ransac", "", e.to_string()))?;
        }
        if let Some(icp) = &self.icp {
            icp.validate()
                .map_err(|e| Error::config("icp", "", e.to_string()))?;
        }
        if let Some(f) = self.source_keep_fraction
            && !(f > 0.0 && f <= 1.0)
        {
            return Err(Error::config(
                "source_keep_fraction",
                f,
                "must be in (0, 1] (the fraction of each source scan's points kept)",
            ));
        }
        if let Some(h) = &self.heading_search {
            if h.num_headings < 2 {
                return Err(Error::config(
                    "heading_search.num_headings",
                    h.num_headings,
                    "must be at least 2 (or no heading search)",
                ));
            }
            if h.finalists == 0 {
                return Err(Error::config(
                    "heading_search.finalists",
                    0,
                    "must be at least 1",
                ));
            }
            if h.probe_iterations == 0 || h.probe_points == 0 {
                return Err(Error::config(
                    if h.probe_points == 0 {
                        "heading_search.probe_points"
                    } else {
                        "heading_search.probe_iterations"
                    },
                    0,
                    "must be at least 1",
                ));
            }
        }
        if self.sample_points == Some(0) {
            return Err(Error::config(
                "sample_points",
                0,
                "must be at least 1 (or absent to keep every voxel)",
            ));
        }
        for (key, ranges) in [
            ("bins", &self.bins),
            ("comparison_ranges", &self.comparison_ranges),
        ] {
            for (i, b) in ranges.iter().enumerate() {
                if !(b[0].is_finite() && b[1].is_finite() && 0.0 <= b[0] && b[0] < b[1]) {
                    return Err(Error::config(
                        format!("{key}[{i}]"),
                        format!("[{}, {}]", b[0], b[1]),
                        "must be finite with 0 <= d1 < d2 [m]",
                    ));
                }
            }
        }
        Ok(())
    }
}

/// The report row of `method` under `kind`: the method's name for RANSAC (the reference's
/// estimator), `NAME [graph]` for the graph estimator.
pub fn row_name(method: &str, kind: EstimatorKind) -> String {
    match kind {
        EstimatorKind::Ransac => method.to_string(),
        k => format!("{method} [{k}]"),
    }
}

/// What [`register_pair`] produced.
#[derive(Debug, Clone)]
pub struct PairRegistration {
    /// The final estimate `target_from_source` (ICP's when it ran).
    pub estimate: Pose,
    /// The global estimator's result (RANSAC's or the graph's).
    pub global: Registration,
    /// ICP's result, when it ran.
    pub icp: Option<Registration>,
    /// Voxels of each cloud that entered matching (after sampling).
    pub num_matched_points: [usize; 2],
    /// Fraction of the putative correspondences that the ground truth maps within the
    /// estimator's inlier threshold (the inlier ratio it had to find), when a truth was given.
    pub truth_inlier_ratio: Option<f64>,
    /// Wall time of matching, the estimator and ICP \[s\].
    pub seconds: f64,
    /// Of that, the feature-space nearest neighbours (correspondences) \[s\].
    pub matching_seconds: f64,
    /// Of that, the global estimator \[s\].
    pub estimation_seconds: f64,
    /// Of that, ICP \[s\] (`None` without ICP).
    pub icp_seconds: Option<f64>,
}

/// Why a pair has no estimate, or that it has one.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PairStatus {
    /// RANSAC (and ICP) produced an estimate; the verdicts say whether it is right.
    Registered,
    /// The ground truth or a frame could not be loaded.
    LoadFailed,
    /// The descriptors could not be computed (e.g. an empty scan).
    FeaturesFailed,
    /// Matching or the estimator failed (e.g. no RANSAC hypothesis passed the checkers).
    RegistrationFailed,
}

impl PairStatus {
    /// The CSV spelling.
    pub fn name(self) -> &'static str {
        match self {
            PairStatus::Registered => "registered",
            PairStatus::LoadFailed => "load_failed",
            PairStatus::FeaturesFailed => "features_failed",
            PairStatus::RegistrationFailed => "registration_failed",
        }
    }

    /// Parses [`PairStatus::name`].
    pub fn from_name(s: &str) -> Option<PairStatus> {
        [
            PairStatus::Registered,
            PairStatus::LoadFailed,
            PairStatus::FeaturesFailed,
            PairStatus::RegistrationFailed,
        ]
        .into_iter()
        .find(|p| p.name() == s)
    }
}

/// The result of one method on one pair. Fields that a failure leaves unknown are `None`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PairRecord {
    /// The method's name.
    pub method: String,
    /// Sequence name, as the pair list spells it.
    pub sequence: String,
    /// Source frame id.
    pub t0: u64,
    /// Target frame id.
    pub t1: u64,
    /// Distance between the two LiDAR centres, `‖t_gt‖` \[m\] (`None` when the ground truth
    /// failed to load).
    pub distance_m: Option<f64>,
    /// Outcome.
    pub status: PairStatus,
    /// The error message of a failure.
    pub message: Option<String>,
    /// RRE \[deg\] (`None` without an estimate, which counts as infinite).
    pub rre_deg: Option<f64>,
    /// RTE \[m\].
    pub rte_m: Option<f64>,
    /// Verdict under the loose criterion (5°, 2 m).
    pub loose: bool,
    /// Verdict under the normal criterion (1.5°, 0.6 m).
    pub normal: bool,
    /// Verdict under the strict criterion (0.5°, 0.3 m).
    pub strict: bool,
    /// Voxels of the source scan.
    pub num_source_voxels: Option<usize>,
    /// Voxels of the target scan.
    pub num_target_voxels: Option<usize>,
    /// Putative correspondences the estimator scored.
    pub num_correspondences: Option<usize>,
    /// Inliers of the estimator's best hypothesis.
    pub num_inliers: Option<usize>,
    /// Hypotheses the estimator scored (RANSAC: drawn; the graph: seeds).
    pub ransac_iterations: Option<usize>,
    /// Fraction of the putative correspondences within the estimator's inlier threshold under
    /// the ground truth (how many correct matches the descriptors gave it).
    pub truth_inlier_ratio: Option<f64>,
    /// Frames whose descriptors this record computed (0–2; descriptors of a frame shared with
    /// an earlier pair are reused).
    pub frames_described: usize,
    /// Wall time of those descriptors \[s\].
    pub features_s: f64,
    /// Wall time of matching, the estimator and ICP \[s\].
    pub registration_s: f64,
    /// Of that, nearest neighbours in feature space (correspondences) \[s\]; `None` when
    /// matching was not reached or failed.
    pub matching_s: Option<f64>,
    /// Of that, the global estimator (RANSAC or the graph) \[s\]; `None` when it was not
    /// reached or failed.
    pub ransac_s: Option<f64>,
    /// Of that, ICP \[s\]; `None` without ICP.
    pub icp_s: Option<f64>,
    /// The estimate `target_from_source`, row-major 3 × 4.
    pub estimate: Option<[[f64; 4]; 3]>,
}

impl PairRecord {
    /// The pose error, [`PoseError::NO_ESTIMATE`] without an estimate.
    pub fn pose_error(&self) -> PoseError {
        match (self.rre_deg, self.rte_m) {
            (Some(rre_deg), Some(rte_m)) => PoseError { rre_deg, rte_m },
            _ => PoseError::NO_ESTIMATE,
        }
    }

    /// Whether the criterion accepts the pair.
    pub fn accepted(&self, criterion: &SuccessCriterion) -> bool {
        criterion.accepts(&self.pose_error())
    }

    /// The estimate as a pose.
    pub fn estimate_pose(&self) -> Option<Pose> {
        self.estimate.as_ref().map(apr_cloud::pose_from_rows)
    }

    /// The pair this record is about.
    pub fn pair(&self) -> Pair {
        Pair {
            sequence: self.sequence.clone(),
            t0: self.t0,
            t1: self.t1,
        }
    }

    fn failed(method: &str, pair: &Pair, distance_m: Option<f64>, status: PairStatus) -> Self {
        PairRecord {
            method: method.to_string(),
            sequence: pair.sequence.clone(),
            t0: pair.t0,
            t1: pair.t1,
            distance_m,
            status,
            message: None,
            rre_deg: None,
            rte_m: None,
            loose: false,
            normal: false,
            strict: false,
            num_source_voxels: None,
            num_target_voxels: None,
            num_correspondences: None,
            num_inliers: None,
            ransac_iterations: None,
            truth_inlier_ratio: None,
            frames_described: 0,
            features_s: 0.0,
            registration_s: 0.0,
            matching_s: None,
            ransac_s: None,
            icp_s: None,
            estimate: None,
        }
    }
}

/// A stream key of a pair's identity (sequence, t0, t1).
fn pair_key(seed: u64, pair: &Pair, role: u64) -> u64 {
    let h = turn::name_hash(&pair.sequence);
    derive(seed, Purpose::Evaluation, &[h, pair.t0, pair.t1, role])
}

/// The fraction of `corr` that `truth` maps within `threshold` \[m\].
fn truth_inlier_ratio(
    source: &[[f32; 3]],
    target: &[[f32; 3]],
    corr: &[apr_register::Correspondence],
    truth: &Pose,
    threshold: f64,
) -> f64 {
    if corr.is_empty() {
        return 0.0;
    }
    let t2 = (threshold * threshold) as f32;
    let hits = corr
        .iter()
        .filter(|c| {
            let p = apr_cloud::transform_point(&source[c.source as usize], truth);
            apr_cloud::dist_sq(&p, &target[c.target as usize]) < t2
        })
        .count();
    hits as f64 / corr.len() as f64
}

/// Why [`register_described`] gave no estimate, with what was measured before.
#[derive(Debug)]
pub struct RegistrationFailure {
    /// The error (e.g. no RANSAC hypothesis passed the checkers).
    pub error: Error,
    /// Wall time until the failure \[s\].
    pub seconds: f64,
    /// Putative correspondences, when matching finished.
    pub num_correspondences: Option<usize>,
    /// Their true inlier ratio, when matching finished and a truth was given.
    pub truth_inlier_ratio: Option<f64>,
}

/// Matching, the global estimator and optional ICP of two described scans (module docs, steps
/// 2–4), through [`apr_register::register_features`]. `pair` keys the random streams; with
/// `truth`, the correspondences' true inlier ratio is measured too.
pub fn register_described(
    source: &Described,
    target: &Described,
    pair: &Pair,
    estimator: &Estimator,
    cfg: &EvalConfig,
    truth: Option<&Pose>,
) -> std::result::Result<PairRegistration, Box<RegistrationFailure>> {
    let t = Instant::now();
    let mut num_corr = None;
    let mut truth_ratio = None;
    let mut run = || -> Result<PairRegistration> {
        let pick = |d: &Described, role: u64| -> Result<(Vec<[f32; 3]>, Vec<f32>)> {
            let seed = pair_key(cfg.sample_seed, pair, role);
            match (&d.scored, cfg.sample_points) {
                (Some(sc), _) => sample_scored(d, sc, seed),
                (None, Some(n)) if !d.points.is_empty() => sample_described(d, n, seed),
                _ => Ok((d.points.clone(), d.features.clone())),
            }
        };
        let (sp, sf) = pick(source, 0)?;
        let (tp, tf) = pick(target, 1)?;
        let sv = FeatureView::new(&sf, source.dim)?;
        let tv = FeatureView::new(&tf, target.dim)?;
        let seed = match estimator {
            Estimator::Ransac(r) => r.seed,
            Estimator::Graph(_) => 0,
        };
        let est = estimator.with_seed(pair_key(seed, pair, 2));
        est.validate()?;
        let t_match = Instant::now();
        let matches =
            apr_register::match_with_distances(sv, tv, est.mutual_filter(), 3 * est.minimal_set())?;
        let matching_seconds = t_match.elapsed().as_secs_f64();
        let corr = &matches.correspondences;
        num_corr = Some(corr.len());
        truth_ratio =
            truth.map(|tr| truth_inlier_ratio(&sp, &tp, corr, tr, est.inlier_threshold()));
        let t_est = Instant::now();
        let global = est.estimate(&sp, &tp, corr, Some(&matches.distance_sq))?;
        let estimation_seconds = t_est.elapsed().as_secs_f64();
        let mut estimate = global.target_from_source;
        let mut icp_reg = None;
        let mut icp_seconds = None;
        if let Some(icp_cfg) = &cfg.icp {
            let t_icp = Instant::now();
            let src = PointCloud::new(source.points.clone());
            let mut tgt = PointCloud::new(target.points.clone());
            if icp_cfg.method == IcpMethod::PointToPlane {
                let normals = match &target.normals {
                    Some(n) => n.clone(),
                    None => apr_register::compute_normals(&target.points, &cfg.icp_normals)?,
                };
                tgt.set_normals(Some(normals))?;
            }
            let r = apr_register::icp(&src, &tgt, &estimate, icp_cfg)?;
            estimate = r.target_from_source;
            icp_reg = Some(r);
            icp_seconds = Some(t_icp.elapsed().as_secs_f64());
        }
        Ok(PairRegistration {
            estimate,
            global,
            icp: icp_reg,
            num_matched_points: [sp.len(), tp.len()],
            truth_inlier_ratio: None,
            seconds: 0.0,
            matching_seconds,
            estimation_seconds,
            icp_seconds,
        })
    };
    let result = run();
    match result {
        Ok(mut r) => {
            r.seconds = t.elapsed().as_secs_f64();
            r.truth_inlier_ratio = truth_ratio;
            Ok(r)
        }
        Err(error) => Err(Box::new(RegistrationFailure {
            error,
            seconds: t.elapsed().as_secs_f64(),
            num_correspondences: num_corr,
            truth_inlier_ratio: truth_ratio,
        })),
    }
}

/// [`register_described`] over heading candidates of the source ([`HeadingSearch`]): each
/// candidate is scored by its probe ([`HeadingProbe`]: mutual feature matches of
/// `probe_points` sampled source voxels, or the inliers of the estimator (a
/// `probe_iterations` RANSAC) on `probe_points` sampled voxels per side without ICP); the
/// `finalists` best-scored candidates (the earlier on ties) are registered with `estimator`
/// and `cfg`, and the one with the most inliers wins (the better-scored on ties). The probes'
/// and the losing finalists' time is added to the result's matching, estimation and total
/// times. One candidate is plain [`register_described`].
pub fn register_searched(
    sources: &[Arc<Described>],
    target: &Described,
    pair: &Pair,
    estimator: &Estimator,
    cfg: &EvalConfig,
    truth: Option<&Pose>,
) -> std::result::Result<PairRegistration, Box<RegistrationFailure>> {
    let Some(search) = cfg.heading_search.filter(|_| sources.len() > 1) else {
        return register_described(&sources[0], target, pair, estimator, cfg, truth);
    };
    let t = Instant::now();
    let probe = match *estimator {
        Estimator::Ransac(mut r) => {
            r.max_iterations = search.probe_iterations.min(r.max_iterations);
            Estimator::Ransac(r)
        }
        g => g,
    };
    let probe_cfg = EvalConfig {
        icp: None,
        sample_points: Some(
            cfg.sample_points
                .map_or(search.probe_points, |n| n.min(search.probe_points)),
        ),
        ..cfg.clone()
    };
    let (mut matching, mut estimation_s) = (0.0, 0.0);
    // (probe score, candidate), best first; failed probes rank last.
    let mut ranked: Vec<(usize, usize)> = match search.probe {
        HeadingProbe::Ransac => sources
            .iter()
            .enumerate()
            .map(
                |(k, s)| match register_described(s, target, pair, &probe, &probe_cfg, None) {
                    Ok(r) => {
                        matching += r.matching_seconds;
                        estimation_s += r.estimation_seconds;
                        (r.global.num_inliers, k)
                    }
                    Err(_) => (0, k),
                },
            )
            .collect(),
        HeadingProbe::MutualMatches => {
            let t_match = Instant::now();
            let scores = sources
                .iter()
                .enumerate()
                .map(|(k, s)| (mutual_matches(s, target, pair, cfg, search.probe_points), k))
                .collect();
            matching += t_match.elapsed().as_secs_f64();
            scores
        }
    };
    ranked.sort_by(|a, b| b.0.cmp(&a.0).then(a.1.cmp(&b.1)));
    let mut best: Option<PairRegistration> = None;
    let mut first_failure: Option<Box<RegistrationFailure>> = None;
    for &(_, k) in ranked.iter().take(search.finalists.max(1)) {
        match register_described(&sources[k], target, pair, estimator, cfg, truth) {
            Ok(r) => {
                matching += r.matching_seconds;
                estimation_s += r.estimation_seconds;
                if best
                    .as_ref()
                    .is_none_or(|b| r.global.num_inliers > b.global.num_inliers)
                {
                    best = Some(r);
                }
            }
            Err(f) => {
                first_failure.get_or_insert(f);
            }
        }
    }
    let seconds = t.elapsed().as_secs_f64();
    match best {
        Some(mut r) => {
            r.seconds = seconds;
            r.matching_seconds = matching;
            r.estimation_seconds = estimation_s;
            Ok(r)
        }
        None => {
            let mut f = first_failure.expect("at least one finalist ran");
            f.seconds = seconds;
            Err(f)
        }
    }
}

/// The points of `d` and their rows of features at `idx`.
fn rows_of(d: &Described, idx: &[usize]) -> (Vec<[f32; 3]>, Vec<f32>) {
    let points = idx.iter().map(|&i| d.points[i]).collect();
    let mut features = Vec::with_capacity(idx.len() * d.dim);
    for &i in idx {
        features.extend_from_slice(&d.features[i * d.dim..(i + 1) * d.dim]);
    }
    (points, features)
}

/// [`ScoredSampling`] of `d` with `seed`.
fn sample_scored(
    d: &Described,
    sc: &ScoredSampling,
    seed: u64,
) -> Result<(Vec<[f32; 3]>, Vec<f32>)> {
    let n = d.points.len();
    if sc.scores.len() != n {
        return Err(Error::config(
            "scores",
            sc.scores.len(),
            format!("need one score per described point ({n})"),
        ));
    }
    if n <= sc.num_points {
        return Ok((d.points.clone(), d.features.clone()));
    }
    let positive = sc.scores.iter().filter(|&&w| w > 0.0).count();
    let idx = if positive >= sc.num_points {
        apr_register::sample_weighted(&sc.scores, sc.num_points, seed)?
    } else {
        let mut idx: Vec<usize> = (0..n).filter(|&i| sc.scores[i] > 0.0).collect();
        let rest: Vec<usize> = (0..n).filter(|&i| sc.scores[i] <= 0.0).collect();
        let more = apr_cloud::random_indices(
            rest.len(),
            sc.num_points - positive,
            apr_cloud::Sampling::WithoutReplacement,
            seed,
        )?;
        idx.extend(more.into_iter().map(|k| rest[k]));
        idx
    };
    Ok(rows_of(d, &idx))
}

/// `num` voxels of `d` drawn by [`apr_register::sample_uniform`] with `seed`: their points and
/// their rows of features.
fn sample_described(d: &Described, num: usize, seed: u64) -> Result<(Vec<[f32; 3]>, Vec<f32>)> {
    let idx = apr_register::sample_uniform(d.points.len(), num, seed)?;
    Ok(rows_of(d, &idx))
}

/// Mutual nearest neighbours in feature space between `num` sampled voxels of `source`
/// (seeded as [`register_described`]'s source sample) and every voxel of `target`; 0 when
/// either side is empty or the features do not fit.
fn mutual_matches(
    source: &Described,
    target: &Described,
    pair: &Pair,
    cfg: &EvalConfig,
    num: usize,
) -> usize {
    if source.points.is_empty() || target.points.is_empty() {
        return 0;
    }
    let seed = pair_key(cfg.sample_seed, pair, 0);
    let Ok((_, f)) = sample_described(source, num.min(source.points.len()), seed) else {
        return 0;
    };
    let (Ok(sv), Ok(tv)) = (
        FeatureView::new(&f, source.dim),
        FeatureView::new(&target.features, target.dim),
    ) else {
        return 0;
    };
    apr_register::match_features(sv, tv, true).map_or(0, |m| m.len())
}

/// Describes and registers two loose scans with `method` and the first of
/// `cfg.estimators` (`apr register --weights`).
pub fn register_pair(
    method: &EvalMethod,
    source: &PointCloud,
    target: &PointCloud,
    cfg: &EvalConfig,
) -> Result<(Described, Described, PairRegistration)> {
    cfg.validate()?;
    let (s, t) = method.describe_pair(source, target)?;
    let pair = Pair {
        sequence: String::new(),
        t0: 0,
        t1: 1,
    };
    let estimator = cfg.estimator_for(method, cfg.estimators[0]);
    let r = register_described(&s, &t, &pair, &estimator, cfg, None).map_err(|f| f.error)?;
    Ok((s, t, r))
}

/// Where [`evaluate`] gets its pairs' data. Errors are messages; they become failed records.
pub trait PairSource {
    /// The ground truth `target_from_source` of `pair` (source = `t0`, target = `t1`).
    fn ground_truth(&mut self, pair: &Pair) -> std::result::Result<Pose, String>;
    /// The points of frame `frame` of `sequence`, in its sensor frame.
    fn frame(&mut self, sequence: &str, frame: u64)
    -> std::result::Result<Arc<PointCloud>, String>;
}

/// Progress of [`evaluate`].
pub trait EvalObserver {
    /// Before the first pair: the number of pairs and the methods, in evaluation order.
    fn on_start(&mut self, _num_pairs: usize, _methods: &[String]) {}
    /// After each method finished a pair (`num_pairs × methods` calls in all, less the records
    /// of pairs done in an earlier run and passed to [`evaluate_from`]).
    fn on_record(&mut self, _record: &PairRecord) {}
    /// Asked after every pair: `true` ends the evaluation there, and the report covers the
    /// pairs done so far ([`EvalReport::num_pairs_listed`] says how many were asked for).
    fn should_stop(&mut self) -> bool {
        false
    }
    /// After every method finished the pair at `index` of the list (not for the pairs passed
    /// to [`evaluate_from`] as done): its records, in method order (to log them as they come).
    fn on_pair_done(&mut self, _index: usize, _records: &[PairRecord]) {}
}

impl EvalObserver for () {}

/// A scan of the list: (sequence, frame, thinned by [`EvalConfig::source_keep_fraction`]).
type FrameKey = (String, u64, bool);

/// Role index of the source thinning's random stream (beside the sampling's roles 0 and 1).
const THIN_ROLE: u64 = 7;

/// Loads the scan of `key`, thinned to `fraction` of its points when the key says so.
fn load_frame(
    source: &mut dyn PairSource,
    key: &FrameKey,
    fraction: Option<f64>,
    seed: u64,
) -> std::result::Result<Arc<PointCloud>, String> {
    let cloud = source.frame(&key.0, key.1)?;
    match fraction {
        Some(f) if key.2 && f < 1.0 => {
            let keep = ((f * cloud.len() as f64).round() as usize).min(cloud.len());
            let stream = derive(
                seed,
                Purpose::Evaluation,
                &[turn::name_hash(&key.0), key.1, key.1, THIN_ROLE],
            );
            let mut idx = apr_cloud::random_indices(
                cloud.len(),
                keep,
                apr_cloud::Sampling::WithoutReplacement,
                stream,
            )
            .map_err(|e| e.to_string())?;
            idx.sort_unstable();
            Ok(Arc::new(cloud.select(&idx)))
        }
        _ => Ok(cloud),
    }
}

/// A shared scan or descriptor, or why it could not be had.
type Cached<T> = std::result::Result<Arc<T>, String>;

/// The scan of `key`, loaded (and thinned, [`EvalConfig::source_keep_fraction`]) on first use
/// and kept in `frames` until its last pair.
fn cached_frame(
    frames: &mut HashMap<FrameKey, Cached<PointCloud>>,
    source: &mut dyn PairSource,
    key: &FrameKey,
    cfg: &EvalConfig,
) -> Cached<PointCloud> {
    frames
        .entry(key.clone())
        .or_insert_with(|| load_frame(source, key, cfg.source_keep_fraction, cfg.sample_seed))
        .clone()
}

/// Evaluates every method on every pair (module docs) and aggregates the records.
///
/// Pairs run one after another, each method in turn; frames and descriptors shared by several
/// pairs are loaded and computed once and dropped after their last use. Errors only for an
/// invalid `cfg`, an empty method list or duplicate method names: per-pair failures are
/// records.
pub fn evaluate(
    methods: &[EvalMethod],
    pairs: &[Pair],
    source: &mut dyn PairSource,
    cfg: &EvalConfig,
    observer: &mut dyn EvalObserver,
) -> Result<EvalReport> {
    evaluate_from(methods, pairs, source, cfg, observer, &BTreeMap::new())
}

/// [`evaluate`], continuing an evaluation that stopped: `done` holds the records of the pairs
/// already evaluated, by their index in `pairs`, one per method in `methods`' order. Those
/// pairs are not evaluated again; entries that do not match their pair or the methods are
/// ignored (evaluated anew). Every random stream is derived from the pair itself, so the
/// report equals that of an uninterrupted run, costs aside (wall times, and
/// `frames_described`: a frame that an earlier pair shared is described again).
pub fn evaluate_from(
    methods: &[EvalMethod],
    pairs: &[Pair],
    source: &mut dyn PairSource,
    cfg: &EvalConfig,
    observer: &mut dyn EvalObserver,
    done: &BTreeMap<usize, Vec<PairRecord>>,
) -> Result<EvalReport> {
    cfg.validate()?;
    if methods.is_empty() {
        return Err(Error::config(
            "methods",
            "[]",
            "evaluate at least one method",
        ));
    }
    for (i, m) in methods.iter().enumerate() {
        if methods[..i].iter().any(|o| o.name == m.name) {
            return Err(Error::config(
                "methods",
                &m.name,
                "two methods have this name; the tables need distinct names",
            ));
        }
    }
    let names = cfg.row_names(methods);
    for (i, n) in names.iter().enumerate() {
        if names[..i].contains(n) {
            return Err(Error::config(
                "methods",
                n,
                "two report rows have this name; the tables need distinct names",
            ));
        }
    }
    observer.on_start(pairs.len(), &names);

    let thin = cfg.source_keep_fraction.is_some();
    let mut last_use: HashMap<FrameKey, usize> = HashMap::new();
    for (i, p) in pairs.iter().enumerate() {
        last_use.insert((p.sequence.clone(), p.t0, thin), i);
        last_use.insert((p.sequence.clone(), p.t1, false), i);
    }
    let mut frames: HashMap<FrameKey, Cached<PointCloud>> = HashMap::new();
    let mut described: Vec<HashMap<FrameKey, Cached<Described>>> =
        vec![HashMap::new(); methods.len()];
    let mut turned: Vec<HashMap<(FrameKey, usize), Cached<Described>>> =
        vec![HashMap::new(); methods.len()];
    let mut records = Vec::with_capacity(pairs.len() * methods.len());

    let reusable = |i: usize, pair: &Pair| {
        done.get(&i).filter(|rs| {
            rs.len() == names.len()
                && rs.iter().zip(&names).all(|(r, name)| {
                    r.method == *name
                        && r.sequence == pair.sequence
                        && r.t0 == pair.t0
                        && r.t1 == pair.t1
                })
        })
    };
    for (i, pair) in pairs.iter().enumerate() {
        if i > 0 && observer.should_stop() {
            break;
        }
        if let Some(rs) = reusable(i, pair) {
            records.extend(rs.iter().cloned());
            continue;
        }
        let first_record = records.len();
        let truth = source.ground_truth(pair);
        let distance = truth.as_ref().ok().map(|t| t.translation.vector.norm());
        let keys = [
            (pair.sequence.clone(), pair.t0, thin),
            (pair.sequence.clone(), pair.t1, false),
        ];
        for (m, method) in methods.iter().enumerate() {
            // One record per estimator: failures before registration are copied to each row.
            let per_row = |r: PairRecord| -> Vec<PairRecord> {
                cfg.estimators
                    .iter()
                    .map(|&k| PairRecord {
                        method: row_name(&method.name, k),
                        ..r.clone()
                    })
                    .collect()
            };
            let rows: Vec<PairRecord> = match &truth {
                Err(msg) => {
                    let mut r =
                        PairRecord::failed(&method.name, pair, None, PairStatus::LoadFailed);
                    r.message = Some(format!("ground truth: {msg}"));
                    per_row(r)
                }
                Ok(truth) => {
                    let mut features_s = 0.0;
                    let mut frames_described = 0;
                    let mut got: Vec<std::result::Result<Arc<Described>, (PairStatus, String)>> =
                        Vec::with_capacity(2);
                    if method.describes_pairs() {
                        let mut clouds = Vec::with_capacity(2);
                        for key in &keys {
                            let c = cached_frame(&mut frames, source, key, cfg).map_err(|e| {
                                (
                                    PairStatus::LoadFailed,
                                    format!("frame {} of sequence {}: {e}", key.1, key.0),
                                )
                            });
                            clouds.push(c);
                        }
                        match (&clouds[0], &clouds[1]) {
                            (Err(e), _) | (_, Err(e)) => {
                                got.push(Err(e.clone()));
                                got.push(Err(e.clone()));
                            }
                            (Ok(a), Ok(b)) => match method.describe_pair(a, b) {
                                Ok((ds, dt)) => {
                                    features_s += ds.seconds + dt.seconds;
                                    frames_described += 2;
                                    got.push(Ok(Arc::new(ds)));
                                    got.push(Ok(Arc::new(dt)));
                                }
                                Err(e) => {
                                    let msg = format!(
                                        "descriptors of the pair {} → {} of {}: {e}",
                                        pair.t0, pair.t1, pair.sequence
                                    );
                                    got.push(Err((PairStatus::FeaturesFailed, msg.clone())));
                                    got.push(Err((PairStatus::FeaturesFailed, msg)));
                                }
                            },
                        }
                    } else {
                        for key in &keys {
                            if let Some(d) = described[m].get(key) {
                                got.push(d.clone().map_err(|e| (PairStatus::FeaturesFailed, e)));
                                continue;
                            }
                            let cloud = cached_frame(&mut frames, source, key, cfg);
                            let d = match cloud {
                                Err(e) => Err((
                                    PairStatus::LoadFailed,
                                    format!("frame {} of sequence {}: {e}", key.1, key.0),
                                )),
                                Ok(c) => {
                                    let d = method.describe(&c).map(Arc::new).map_err(|e| {
                                        format!("descriptors of frame {} of {}: {e}", key.1, key.0)
                                    });
                                    if let Ok(d) = &d {
                                        features_s += d.seconds;
                                        frames_described += 1;
                                    }
                                    described[m].insert(key.clone(), d.clone());
                                    d.map_err(|e| (PairStatus::FeaturesFailed, e))
                                }
                            };
                            got.push(d);
                        }
                    }
                    let (s, t) = (got[0].clone(), got[1].clone());
                    match (s, t) {
                        (Err((status, msg)), _) | (_, Err((status, msg))) => {
                            let mut r = PairRecord::failed(&method.name, pair, distance, status);
                            r.message = Some(msg);
                            r.features_s = features_s;
                            r.frames_described = frames_described;
                            per_row(r)
                        }
                        (Ok(s), Ok(t)) => {
                            let mut r = PairRecord::failed(
                                &method.name,
                                pair,
                                distance,
                                PairStatus::RegistrationFailed,
                            );
                            r.num_source_voxels = Some(s.points.len());
                            r.num_target_voxels = Some(t.points.len());
                            // The source's heading candidates (HeadingSearch), learned only.
                            let mut sources = vec![s.clone()];
                            let searched = match (&cfg.heading_search, &method.kind) {
                                (Some(h), MethodKind::Encoder(e)) if !e.describes_pairs() => {
                                    h.num_headings
                                }
                                _ => 1,
                            };
                            for k in 1..searched {
                                let key = (keys[0].clone(), k);
                                let d = match turned[m].get(&key) {
                                    Some(d) => d.clone(),
                                    None => {
                                        let cloud =
                                            cached_frame(&mut frames, source, &keys[0], cfg);
                                        let heading =
                                            std::f64::consts::TAU * k as f64 / searched as f64;
                                        let d = cloud
                                            .and_then(|c| {
                                                method
                                                    .describe_turned(&c, heading)
                                                    .map_err(|e| e.to_string())
                                            })
                                            .map(Arc::new);
                                        if let Ok(d) = &d {
                                            features_s += d.seconds;
                                        }
                                        turned[m].insert(key, d.clone());
                                        d
                                    }
                                };
                                match d {
                                    Ok(d) => sources.push(d),
                                    Err(e) => {
                                        r.message = Some(format!(
                                            "descriptors of frame {} of {} at heading {k} of \
                                             {searched}: {e}",
                                            keys[0].1, keys[0].0
                                        ));
                                    }
                                }
                            }
                            r.features_s = features_s;
                            r.frames_described = frames_described;
                            let base = r;
                            let mut rows = Vec::with_capacity(cfg.estimators.len());
                            for &kind in &cfg.estimators {
                                let mut r = PairRecord {
                                    method: row_name(&method.name, kind),
                                    ..base.clone()
                                };
                                let estimator = cfg.estimator_for(method, kind);
                                match register_searched(
                                    &sources,
                                    &t,
                                    pair,
                                    &estimator,
                                    cfg,
                                    Some(truth),
                                ) {
                                    Err(f) => {
                                        r.message = Some(f.error.to_string());
                                        r.registration_s = f.seconds;
                                        r.num_correspondences = f.num_correspondences;
                                        r.truth_inlier_ratio = f.truth_inlier_ratio;
                                    }
                                    Ok(reg) => {
                                        let e = apr_register::pose_error(&reg.estimate, truth);
                                        r.status = PairStatus::Registered;
                                        r.rre_deg = Some(e.rre_deg);
                                        r.rte_m = Some(e.rte_m);
                                        r.loose = SuccessCriterion::LOOSE.accepts(&e);
                                        r.normal = SuccessCriterion::NORMAL.accepts(&e);
                                        r.strict = SuccessCriterion::STRICT.accepts(&e);
                                        r.num_correspondences =
                                            Some(reg.global.num_correspondences);
                                        r.num_inliers = Some(reg.global.num_inliers);
                                        r.ransac_iterations = Some(reg.global.num_iterations);
                                        r.truth_inlier_ratio = reg.truth_inlier_ratio;
                                        r.registration_s = reg.seconds;
                                        r.matching_s = Some(reg.matching_seconds);
                                        r.ransac_s = Some(reg.estimation_seconds);
                                        r.icp_s = reg.icp_seconds;
                                        r.estimate = Some(apr_cloud::pose_to_rows(&reg.estimate));
                                    }
                                }
                                rows.push(r);
                            }
                            rows
                        }
                    }
                }
            };
            for record in rows {
                observer.on_record(&record);
                records.push(record);
            }
        }
        observer.on_pair_done(i, &records[first_record..]);
        for key in &keys {
            if last_use.get(key) == Some(&i) {
                frames.remove(key);
                for d in &mut described {
                    d.remove(key);
                }
                for d in &mut turned {
                    d.retain(|(k, _), _| k != key);
                }
            }
        }
    }
    let mut report = summarize(records, &names, cfg);
    report.num_pairs_listed = pairs.len();
    Ok(report)
}

#[cfg(test)]
mod tests;
