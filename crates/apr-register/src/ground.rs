//! Ground points of a LiDAR scan (z up), for scoring that does not reward the identity trap.
//!
//! Two scans of one street taken from the same lane see the road around each sensor alike:
//! the rings that the beams draw on it sit at the same ranges, and the road between the same
//! curbs looks the same wherever the car is. Their descriptors match at *equal positions in
//! the two sensor frames*, and those matches all agree with the identity. Measured on the
//! held-out synthetic pairs at [5, 30] m (docs/RESULTS.md, "What fails, and what supports the
//! identity"), 84 % of the identity's support is ground against 33 % of the truth's; a
//! correspondence between two ground points constrains only height, roll and pitch, never the
//! along-street offset that tells the truth from the identity. [`crate::GraphConfig::ground`] therefore weighs them
//! down in the scores.
//!
//! The classification is a height test over a horizontal grid: a point is ground when it lies
//! within `height` of the lowest point of its `cell × cell` column. It needs no normals and
//! costs one pass; walls and poles keep only their lowest slice as ground.

use rustc_hash::FxHashMap;
use serde::{Deserialize, Serialize};

use crate::error::{Result, check_positive};

/// How ground points are found and weighed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GroundConfig {
    /// Edge of the grid columns \[m\]. Default 4.
    pub cell_size: f64,
    /// Points within this height above their column's lowest point are ground \[m\].
    /// Default 0.3.
    pub height: f64,
    /// Weight [0–1] of a correspondence whose two points are both ground, in the scores and
    /// the refinement (1 treats it as any other). Default 0.2.
    pub weight: f64,
}

impl Default for GroundConfig {
    fn default() -> Self {
        GroundConfig {
            cell_size: 4.0,
            height: 0.3,
            weight: 0.2,
        }
    }
}

impl GroundConfig {
    /// Checks every field (the errors name the field).
    pub fn validate(&self) -> Result<()> {
        check_positive("ground.cell_size", self.cell_size)?;
        check_positive("ground.height", self.height)?;
        if !(0.0..=1.0).contains(&self.weight) {
            return Err(crate::Error::invalid(
                "ground.weight",
                self.weight,
                "must be in [0, 1]",
            ));
        }
        Ok(())
    }
}

/// Whether each point is ground (module docs): within `height` \[m\] of the lowest point of its
/// `cell_size` \[m\] grid column, z up. Non-finite points are not ground.
pub fn ground_mask(points: &[[f32; 3]], cell_size: f64, height: f64) -> Vec<bool> {
    let inv = 1.0 / cell_size;
    let key = |p: &[f32; 3]| {
        (
            (p[0] as f64 * inv).floor() as i64,
            (p[1] as f64 * inv).floor() as i64,
        )
    };
    let finite = |p: &[f32; 3]| p.iter().all(|c| c.is_finite());
    let mut lowest: FxHashMap<(i64, i64), f32> = FxHashMap::default();
    for p in points.iter().filter(|p| finite(p)) {
        let z = lowest.entry(key(p)).or_insert(p[2]);
        *z = z.min(p[2]);
    }
    points
        .iter()
        .map(|p| finite(p) && (p[2] as f64) < lowest[&key(p)] as f64 + height)
        .collect()
}

/// The weight of each correspondence under `cfg`: `cfg.weight` when both its points are ground
/// ([`ground_mask`]), 1 otherwise; all 1 without a config. Indices must be in range.
pub(crate) fn correspondence_weights(
    source: &[[f32; 3]],
    target: &[[f32; 3]],
    correspondences: &[crate::Correspondence],
    cfg: Option<&GroundConfig>,
) -> Vec<f32> {
    let Some(g) = cfg else {
        return vec![1.0; correspondences.len()];
    };
    let gs = ground_mask(source, g.cell_size, g.height);
    let gt = ground_mask(target, g.cell_size, g.height);
    correspondences
        .iter()
        .map(|c| {
            if gs[c.source as usize] && gt[c.target as usize] {
                g.weight as f32
            } else {
                1.0
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_lowest_slice_of_each_column_is_ground() {
        // A sloping road (z = 0.05 x) with a 3 m wall at x = 10.
        let mut pts = Vec::new();
        for i in 0..40 {
            for j in 0..10 {
                let (x, y) = (i as f32 * 0.5, j as f32 * 0.5);
                pts.push([x, y, 0.05 * x]);
            }
        }
        let road = pts.len();
        for k in 0..30 {
            pts.push([10.2, 1.0, 1.0 + 0.1 * k as f32]);
        }
        pts.push([f32::NAN, 0.0, 0.0]);
        let m = ground_mask(&pts, 4.0, 0.3);
        // The slope rises 0.2 m across a 4 m column: all road points are ground.
        assert!(m[..road].iter().all(|&g| g));
        // Only the wall's points below lowest + 0.3 m are.
        let wall_ground = m[road..road + 30].iter().filter(|&&g| g).count();
        assert_eq!(
            wall_ground, 0,
            "the wall starts 1 m up, above its column's lowest 0.3 m"
        );
        assert!(!m[road + 30]);
    }

    #[test]
    fn config_validation_names_the_field() {
        let bad = GroundConfig {
            weight: 1.5,
            ..GroundConfig::default()
        };
        assert!(
            bad.validate()
                .unwrap_err()
                .to_string()
                .contains("ground.weight")
        );
        assert!(
            GroundConfig {
                cell_size: 0.0,
                ..GroundConfig::default()
            }
            .validate()
            .is_err()
        );
    }
}
