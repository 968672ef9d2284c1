//! The spinning LiDAR: ray directions, ray casting in parallel, noise, dropouts, intensity.
//!
//! A frame casts `num_beams × num_columns` rays from the sensor's optical centre, all at the
//! frame's pose (the scan is instantaneous, i.e. motion-compensated). Column `c` looks at
//! azimuth `π − 2π·c / num_columns` (the sensor spins clockwise seen from above, starting
//! backwards); within a column the lasers go top to bottom, ring 0 first. Points are written
//! in that order, LiDAR frame (x forward, y left, z up).
//!
//! Per ray, in this order:
//! 1. rays that hit the ego car's boxes are dropped (the car's own points are removed);
//! 2. the nearest surface (terrain, static objects, moving cars) within `max_range`; a car
//!    window lets the ray through with probability `world.window_transmission` (one draw per
//!    pane, two panes at most), so rays cross cars' glasshouses to what lies beyond or come
//!    down on their interiors;
//! 3. porous surfaces (vegetation): the return comes from an exponentially distributed depth
//!    (mean `vegetation_penetration`, at most three times that) inside the volume;
//! 4. range noise `N(0, range_noise_std²)`; returns outside `[min_range, max_range]` dropped;
//! 5. detection: with `s = ρ·cos θ / r²` (ρ reflectivity, θ incidence, r range) and
//!    `s₀ = 0.1 / dark_target_range²`, the return survives with probability
//!    `(1 − dropout_probability)·(1 − exp(−s / s₀))`;
//! 6. intensity `ρ·(0.5 + 0.5·cos θ)·(1 + intensity_noise_std·N(0, 1))`, clamped to [0, 1] and
//!    multiplied by `intensity_scale` (rounded to integers when that exceeds 1, as nuScenes).
//!
//! The random numbers of a ray come from its own window of a counter-based stream keyed by
//! (seed, frame, ray) ([`crate::noise`]), and every ray's result goes to its own slot, so a
//! scan is identical for any number of threads.

use nalgebra::Vector3;
use rayon::prelude::*;

use apr_cloud::{PointCloud, Pose};

use crate::config::SensorConfig;
use crate::label::pack_label;
use crate::noise::{RayNoise, box_muller, ray_uniforms};
use crate::scene::{DynamicScene, Panes};
use crate::world::World;

/// One simulated frame.
#[derive(Debug, Clone)]
pub struct Scan {
    /// Points in the LiDAR frame with intensity, ring (laser index, 0 = top) and
    /// SemanticKITTI labels (class | instance << 16).
    pub cloud: PointCloud,
    /// Rays cast (beams × columns).
    pub num_rays: usize,
    /// Rays that hit the ego car.
    pub num_ego: usize,
    /// Rays that hit nothing within range.
    pub num_misses: usize,
    /// Returns lost to the detection model or the range limits.
    pub num_dropouts: usize,
}

/// A LiDAR model ready to scan: the configuration plus precomputed ray directions.
#[derive(Debug, Clone)]
pub struct Sensor {
    cfg: SensorConfig,
    num_beams: usize,
    /// Unit directions in the LiDAR frame, column-major (`c · num_beams + b`).
    dirs: Vec<[f32; 3]>,
    /// Rays that hit the ego car's box.
    ego: Vec<bool>,
}

impl Sensor {
    /// Precomputes the ray table of `cfg` (validated).
    pub fn new(cfg: &SensorConfig) -> crate::Result<Sensor> {
        let mut whole = crate::SimConfig::hdl64e();
        whole.sensor = cfg.clone();
        whole.validate()?;
        let elev: Vec<f64> = cfg
            .elevations_deg()
            .iter()
            .map(|e| e.to_radians())
            .collect();
        let num_beams = elev.len();
        let mut dirs = Vec::with_capacity(num_beams * cfg.num_columns);
        let mut ego = Vec::with_capacity(num_beams * cfg.num_columns);
        for c in 0..cfg.num_columns {
            let az =
                std::f64::consts::PI - std::f64::consts::TAU * c as f64 / cfg.num_columns as f64;
            for &el in &elev {
                let d = [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()];
                ego.push(
                    cfg.ego_boxes
                        .iter()
                        .any(|b| hits_box(d, b.min, b.max, cfg.max_range)),
                );
                dirs.push(d.map(|v| v as f32));
            }
        }
        Ok(Sensor {
            cfg: cfg.clone(),
            num_beams,
            dirs,
            ego,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &SensorConfig {
        &self.cfg
    }

    /// Rays per frame.
    pub fn num_rays(&self) -> usize {
        self.dirs.len()
    }

    /// Scans `world` (plus moving objects) from `world_from_lidar`, drawing noise from
    /// frame `frame` of the stream seeded with `seed`.
    pub(crate) fn scan(
        &self,
        world: &World,
        dynamic: Option<&DynamicScene>,
        world_from_lidar: &Pose,
        seed: u64,
        frame: u64,
    ) -> Scan {
        let noise = RayNoise::new(seed, frame);
        let rot = world_from_lidar.rotation.to_rotation_matrix();
        let m = rot.matrix();
        let r: [[f32; 3]; 3] = std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)] as f32));
        let t = world_from_lidar.translation.vector;
        let origin = [t.x as f32, t.y as f32, t.z as f32];
        let cfg = &self.cfg;
        let max_range = cfg.max_range as f32;
        let s0 = 0.1 / (cfg.dark_target_range * cfg.dark_target_range);
        let view = world.view(origin, max_range);
        // Blocks of whole columns in parallel, each casting its rays and keeping its points
        // in ray order; the blocks are joined in order.
        let nb = self.num_beams;
        let blocks: Vec<Compacted> = self
            .dirs
            .par_chunks(BLOCK_COLUMNS * nb)
            .enumerate()
            .map(|(block, dirs)| {
                let mut c = Compacted::with_capacity(dirs.len());
                for (k, column) in dirs.chunks(nb).enumerate() {
                    let first = (block * BLOCK_COLUMNS + k) * nb;
                    let mut rng = noise.for_ray(first as u64);
                    for (b, &ds) in column.iter().enumerate() {
                        let ray = first + b;
                        // Always consume the ray's draws, so windows stay aligned.
                        let u = ray_uniforms(&mut rng);
                        if self.ego[ray] {
                            c.num_ego += 1;
                            continue;
                        }
                        let dw =
                            [0, 1, 2].map(|i| r[i][0] * ds[0] + r[i][1] * ds[1] + r[i][2] * ds[2]);
                        let mut panes = Panes::new([u[4], u[5]], world.window_transmission());
                        let mut hit = world.cast_in(&view, origin, dw, max_range, &mut panes);
                        if let Some(dynamic) = dynamic {
                            let bound = hit.map_or(max_range, |h| h.distance);
                            if let Some(h) = dynamic.cast(origin, dw, bound, &mut panes) {
                                hit = Some(h);
                            }
                        }
                        let Some(h) = hit else {
                            c.num_misses += 1;
                            continue;
                        };
                        let cos_inc = f64::from(
                            (h.normal[0] * dw[0] + h.normal[1] * dw[1] + h.normal[2] * dw[2]).abs(),
                        )
                        .min(1.0);
                        let mut range = f64::from(h.distance);
                        if h.class.is_porous() {
                            let mean = cfg.vegetation_penetration;
                            range += (-mean * (1.0 - u[3]).ln()).min(3.0 * mean);
                        }
                        let (g_range, g_int) = box_muller(1.0 - u[0], u[1]);
                        range += cfg.range_noise_std * g_range;
                        let rho = f64::from(h.reflectivity);
                        let strength = rho * cos_inc / (range * range).max(1e-6);
                        let p_detect =
                            (1.0 - cfg.dropout_probability) * detect_factor(strength / s0);
                        if range < cfg.min_range || range > cfg.max_range || u[2] >= p_detect {
                            c.num_dropouts += 1;
                            continue;
                        }
                        let mut intensity =
                            (rho * (0.5 + 0.5 * cos_inc) * (1.0 + cfg.intensity_noise_std * g_int))
                                .clamp(0.0, 1.0)
                                * cfg.intensity_scale;
                        if cfg.intensity_scale > 1.0 {
                            intensity = intensity.round();
                        }
                        let rf = range as f32;
                        c.positions.push([ds[0] * rf, ds[1] * rf, ds[2] * rf]);
                        c.intensity.push(intensity as f32);
                        c.ring.push(b as u16);
                        c.labels.push(pack_label(h.class, h.instance));
                    }
                }
                c
            })
            .collect();
        let n = blocks.iter().map(|b| b.positions.len()).sum();
        // The positions on one side, the attributes on the other.
        let (positions, (intensity, ring, labels)) = rayon::join(
            || {
                let mut positions = Vec::with_capacity(n);
                for b in &blocks {
                    positions.extend_from_slice(&b.positions);
                }
                positions
            },
            || {
                let mut intensity = Vec::with_capacity(n);
                let mut ring = Vec::with_capacity(n);
                let mut labels = Vec::with_capacity(n);
                for b in &blocks {
                    intensity.extend_from_slice(&b.intensity);
                    ring.extend_from_slice(&b.ring);
                    labels.extend_from_slice(&b.labels);
                }
                (intensity, ring, labels)
            },
        );
        let (mut num_ego, mut num_misses, mut num_dropouts) = (0, 0, 0);
        for b in &blocks {
            num_ego += b.num_ego;
            num_misses += b.num_misses;
            num_dropouts += b.num_dropouts;
        }
        let mut cloud = PointCloud::new(positions);
        cloud
            .set_intensity(Some(intensity))
            .and_then(|()| cloud.set_ring(Some(ring)))
            .and_then(|()| cloud.set_labels(Some(labels)))
            .expect("attribute lengths equal the point count by construction");
        Scan {
            cloud,
            num_rays: self.dirs.len(),
            num_ego,
            num_misses,
            num_dropouts,
        }
    }
}

/// Columns per block of the parallel ray loop: small enough for the blocks to balance over
/// the threads, large enough that a block's vectors and its rayon task cost little.
const BLOCK_COLUMNS: usize = 16;

/// The points of a block of whole columns of rays, in ray order, and its counts.
#[derive(Debug, Default)]
struct Compacted {
    positions: Vec<[f32; 3]>,
    intensity: Vec<f32>,
    ring: Vec<u16>,
    labels: Vec<u32>,
    num_ego: usize,
    num_misses: usize,
    num_dropouts: usize,
}

impl Compacted {
    fn with_capacity(rays: usize) -> Compacted {
        Compacted {
            positions: Vec::with_capacity(rays),
            intensity: Vec::with_capacity(rays),
            ring: Vec::with_capacity(rays),
            labels: Vec::with_capacity(rays),
            ..Compacted::default()
        }
    }
}

/// `1 − exp(−x)` for `x ≥ 0`, the detection model's saturation, as computed in `f64`: beyond
/// `x = 38`, `exp(−x) < 2⁻⁵⁴` and the difference rounds to exactly 1, so the exponential is
/// skipped there (most returns from near, bright surfaces).
#[inline]
fn detect_factor(x: f64) -> f64 {
    if x > 38.0 { 1.0 } else { 1.0 - (-x).exp() }
}

/// Whether the ray from the origin along `d` meets the box `lo`–`hi` within `max_t`.
fn hits_box(d: [f64; 3], lo: [f64; 3], hi: [f64; 3], max_t: f64) -> bool {
    let (mut t0, mut t1) = (0.0f64, max_t);
    for a in 0..3 {
        if d[a].abs() < 1e-12 {
            if 0.0 < lo[a] || 0.0 > hi[a] {
                return false;
            }
        } else {
            let (s0, s1) = (lo[a] / d[a], hi[a] / d[a]);
            t0 = t0.max(s0.min(s1));
            t1 = t1.min(s0.max(s1));
        }
    }
    t0 <= t1
}

/// The LiDAR-frame unit direction of an elevation and azimuth \[rad\].
pub fn direction(elevation: f64, azimuth: f64) -> Vector3<f64> {
    Vector3::new(
        elevation.cos() * azimuth.cos(),
        elevation.cos() * azimuth.sin(),
        elevation.sin(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ray_table_covers_every_beam_and_column() {
        let cfg = SensorConfig {
            num_columns: 360,
            ..SensorConfig::hdl64e()
        };
        let s = Sensor::new(&cfg).unwrap();
        assert_eq!(s.num_rays(), 64 * 360);
        // Column 0 looks backwards, the top laser first.
        let d = s.dirs[0];
        assert!(d[0] < -0.99 && (d[2] as f64 - 2f64.to_radians().sin()).abs() < 1e-6);
        // Column 90 of 360 has azimuth π − π/2 = π/2: it looks left (+y).
        let d = s.dirs[90 * 64];
        assert!(d[1] > 0.99, "{d:?}");
        let norm = |d: [f32; 3]| (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        assert!(s.dirs.iter().all(|&d| (norm(d) - 1.0).abs() < 1e-6));
        // The steepest lasers looking forward hit the ego box, the top ones never do.
        assert!((0..360).any(|c| s.ego[c * 64 + 63]));
        assert!((0..360).all(|c| !s.ego[c * 64]));
        let v = direction(0.0, std::f64::consts::FRAC_PI_2);
        assert!((v.y - 1.0).abs() < 1e-12);
    }

    #[test]
    fn detect_factor_equals_the_formula() {
        let mut x = 0.0f64;
        while x < 60.0 {
            assert_eq!(
                detect_factor(x).to_bits(),
                (1.0 - (-x).exp()).to_bits(),
                "{x}"
            );
            x += 0.001_37;
        }
        for x in [38.0, 38.000_001, 1e3, 1e300, f64::INFINITY] {
            assert_eq!(detect_factor(x), 1.0 - (-x).exp(), "{x}");
        }
    }

    #[test]
    fn box_test() {
        assert!(hits_box(
            [0.0, 0.0, -1.0],
            [-1.0, -1.0, -2.0],
            [1.0, 1.0, -0.5],
            10.0
        ));
        assert!(!hits_box(
            [0.0, 0.0, 1.0],
            [-1.0, -1.0, -2.0],
            [1.0, 1.0, -0.5],
            10.0
        ));
        assert!(!hits_box(
            [1.0, 0.0, 0.0],
            [-1.0, -1.0, -2.0],
            [1.0, 1.0, -0.5],
            10.0
        ));
        assert!(!hits_box(
            [0.0, 0.0, -1.0],
            [-1.0, -1.0, -20.0],
            [1.0, 1.0, -15.0],
            10.0
        ));
    }
}
