//! The one path from descriptors to a pose: feature matching, then a global estimator
//! ([`Estimator`]: RANSAC or the correspondence graph), for descriptors of any dimension.
//!
//! [`register_features`] is what [`crate::register_fpfh`], `apr register --weights` and
//! `apr eval` call, so every descriptor meets the same matching and the same estimators. ICP
//! is left to the caller, which knows which points and normals to refine on.

use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::error::{Result, check_same_len};
use crate::graph::{GraphConfig, graph_from_correspondences};
use crate::matching::{Correspondence, FeatureView, nearest_features_both};
use crate::ransac::{RansacConfig, ransac_from_correspondences};
use crate::result::Registration;

/// A global estimator and its parameters. In TOML: `[estimator.ransac]` or
/// `[estimator.graph]` with the fields of the config.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Estimator {
    /// RANSAC with Open3D's semantics ([`crate::ransac_from_correspondences`]).
    Ransac(RansacConfig),
    /// The correspondence-graph estimator ([`crate::graph_from_correspondences`]).
    Graph(GraphConfig),
}

/// Which estimator, without its parameters (command lines, report rows).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EstimatorKind {
    /// RANSAC.
    Ransac,
    /// The correspondence graph.
    Graph,
}

impl EstimatorKind {
    /// Every kind, in display order.
    pub const ALL: [EstimatorKind; 2] = [EstimatorKind::Ransac, EstimatorKind::Graph];

    /// The command-line and report spelling: `ransac`, `graph`.
    pub fn name(self) -> &'static str {
        match self {
            EstimatorKind::Ransac => "ransac",
            EstimatorKind::Graph => "graph",
        }
    }

    /// Parses [`EstimatorKind::name`].
    pub fn from_name(s: &str) -> Option<EstimatorKind> {
        EstimatorKind::ALL.into_iter().find(|k| k.name() == s)
    }
}

impl std::fmt::Display for EstimatorKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl Estimator {
    /// Which estimator this is.
    pub fn kind(&self) -> EstimatorKind {
        match self {
            Estimator::Ransac(_) => EstimatorKind::Ransac,
            Estimator::Graph(_) => EstimatorKind::Graph,
        }
    }

    /// Checks the parameters (the errors name the field).
    pub fn validate(&self) -> Result<()> {
        match self {
            Estimator::Ransac(c) => c.validate(),
            Estimator::Graph(c) => c.validate(),
        }
    }

    /// Whether matching keeps only mutual nearest neighbours.
    pub fn mutual_filter(&self) -> bool {
        match self {
            Estimator::Ransac(c) => c.mutual_filter,
            Estimator::Graph(c) => c.mutual_filter,
        }
    }

    /// The inlier threshold of the estimate \[m\].
    pub fn inlier_threshold(&self) -> f64 {
        match self {
            Estimator::Ransac(c) => c.max_correspondence_distance,
            Estimator::Graph(c) => c.inlier_threshold,
        }
    }

    /// The smallest correspondence set the estimator fits (`ransac_n`, or 3).
    pub fn minimal_set(&self) -> usize {
        match self {
            Estimator::Ransac(c) => c.ransac_n,
            Estimator::Graph(_) => 3,
        }
    }

    /// The same estimator with its random streams keyed by `seed` (RANSAC; the graph
    /// estimator draws nothing).
    pub fn with_seed(self, seed: u64) -> Estimator {
        match self {
            Estimator::Ransac(mut c) => {
                c.seed = seed;
                Estimator::Ransac(c)
            }
            g => g,
        }
    }

    /// The estimate from given correspondences; `ranking` (lower is better, one per
    /// correspondence) lets the graph estimator keep the best ones (RANSAC ignores it).
    pub fn estimate(
        &self,
        source: &[[f32; 3]],
        target: &[[f32; 3]],
        correspondences: &[Correspondence],
        ranking: Option<&[f32]>,
    ) -> Result<Registration> {
        match self {
            Estimator::Ransac(c) => ransac_from_correspondences(source, target, correspondences, c),
            Estimator::Graph(c) => {
                graph_from_correspondences(source, target, correspondences, ranking, c)
            }
        }
    }
}

/// Feature-space matches and their squared descriptor distances.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Matches {
    /// Source → target nearest neighbours (mutual ones when filtered), by source index.
    pub correspondences: Vec<Correspondence>,
    /// `‖f_s − f_t‖²` of each correspondence.
    pub distance_sq: Vec<f32>,
}

/// Source → target nearest neighbours in feature space; with `mutual`, only those whose target
/// row has the same source row as its own nearest neighbour, unless fewer than `min_mutual`
/// are (then all, as Open3D's RANSAC falls back).
pub fn match_with_distances(
    source: FeatureView<'_>,
    target: FeatureView<'_>,
    mutual: bool,
    min_mutual: usize,
) -> Result<Matches> {
    let (fwd, back) = nearest_features_both(source, target)?;
    let keep = |i: usize, t: u32| !mutual || back[t as usize].index as usize == i;
    let num_mutual = if mutual {
        fwd.iter()
            .enumerate()
            .filter(|(i, n)| keep(*i, n.index))
            .count()
    } else {
        fwd.len()
    };
    let filter = mutual && num_mutual >= min_mutual;
    if mutual && !filter {
        tracing::debug!(
            num_mutual,
            "too few mutual correspondences, falling back to all"
        );
    }
    let mut m = Matches::default();
    for (i, n) in fwd.iter().enumerate() {
        if !filter || keep(i, n.index) {
            m.correspondences.push(Correspondence {
                source: i as u32,
                target: n.index,
            });
            m.distance_sq.push(n.distance_sq);
        }
    }
    Ok(m)
}

/// Everything [`register_features`] produced.
#[derive(Debug, Clone)]
pub struct FeatureRegistration {
    /// The estimator's result.
    pub registration: Registration,
    /// The correspondences it ran on.
    pub matches: Matches,
    /// Wall time of the feature matching.
    pub matching: Duration,
    /// Wall time of the estimator.
    pub estimation: Duration,
}

/// Matches `source_features` to `target_features` (mutual when the estimator says so, with
/// Open3D's fallback below `3 ·` its minimal set) and runs the estimator on the matched
/// points. Feature rows correspond to points.
///
/// Errors: mismatched lengths or dimensions, empty inputs, an invalid estimator config, and the
/// estimator's own errors ([`crate::Error::NoValidHypothesis`], [`crate::Error::Unsupported`]).
pub fn register_features(
    source: &[[f32; 3]],
    target: &[[f32; 3]],
    source_features: FeatureView<'_>,
    target_features: FeatureView<'_>,
    estimator: &Estimator,
) -> Result<FeatureRegistration> {
    estimator.validate()?;
    check_same_len(
        "source",
        source.len(),
        "source_features",
        source_features.len(),
    )?;
    check_same_len(
        "target",
        target.len(),
        "target_features",
        target_features.len(),
    )?;
    let t = Instant::now();
    let matches = match_with_distances(
        source_features,
        target_features,
        estimator.mutual_filter(),
        3 * estimator.minimal_set(),
    )?;
    let matching = t.elapsed();
    let t = Instant::now();
    let registration = estimator.estimate(
        source,
        target,
        &matches.correspondences,
        Some(&matches.distance_sq),
    )?;
    Ok(FeatureRegistration {
        registration,
        matches,
        matching,
        estimation: t.elapsed(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::matching::Features;

    #[test]
    fn estimator_configs_round_trip_through_toml() {
        for e in [
            Estimator::Ransac(RansacConfig::fpfh_baseline()),
            Estimator::Graph(GraphConfig::default()),
        ] {
            #[derive(Serialize, Deserialize, PartialEq, Debug)]
            struct W {
                estimator: Estimator,
            }
            let s = toml::to_string(&W { estimator: e }).unwrap();
            let back: W = toml::from_str(&s).unwrap();
            assert_eq!(back.estimator, e);
        }
        assert_eq!(
            EstimatorKind::from_name("graph"),
            Some(EstimatorKind::Graph)
        );
        assert_eq!(EstimatorKind::from_name("teaser"), None);
    }

    #[test]
    fn mutual_matching_keeps_distances_and_falls_back() {
        // Source rows 0, 1 match target rows 0, 1 mutually; source row 2's nearest is target
        // row 1, which prefers source row 1.
        let s = Features::new(vec![0.0, 0.0, 1.0, 1.0, 1.2, 1.2], 2).unwrap();
        let t = Features::new(vec![0.1, 0.0, 1.0, 1.1], 2).unwrap();
        let m = match_with_distances(s.view(), t.view(), true, 1).unwrap();
        assert_eq!(m.correspondences.len(), 2);
        assert!((m.distance_sq[0] - 0.01).abs() < 1e-6);
        let all = match_with_distances(s.view(), t.view(), true, 3).unwrap();
        assert_eq!(all.correspondences.len(), 3);
        assert_eq!(all.correspondences[2].target, 1);
    }
}
