//! Normals (PCA) and FPFH descriptors (Rusu, Blodow, Beetz, ICRA 2009) with Open3D's
//! semantics, parallel over points.
//!
//! **Normals** ([`estimate_normals`]): for each point, the covariance of its hybrid
//! neighbourhood (at most `max_nn` points within `radius`, the point included, as Open3D's
//! `KDTreeSearchParamHybrid`); the normal is the eigenvector of the smallest eigenvalue
//! (closed form, as Open3D's `FastEigen3x3`). With fewer than 3 neighbours the normal is
//! `(0, 0, 1)`, as in Open3D. The sign is a convention, and FPFH's angles depend on it:
//! - [`NormalOrientation::Unoriented`] keeps the eigen-solver's sign (Open3D). It follows the
//!   rows of the covariance, so it flips when a scan turns about its sensor: on real KITTI,
//!   turning every scan by a random heading drops the share of correct mutual FPFH matches
//!   from 5.6 % to 2.8–3.3 %, and FPFH + RANSAC from 19/19 to 10–12/19 pairs at [5, 10] m.
//! - [`NormalOrientation::TowardsViewpoint`] faces the sensor (PCL). Invariant, but a pole or
//!   a thin object seen from two sides gets opposite normals: 4.6–4.8 % correct matches.
//! - [`NormalOrientation::Upward`] (the default) signs every normal with `|n_z| ≥ 0.3` upwards
//!   and faces the sensor with the rest (walls, which two cars on one street see from the
//!   same side): 5.0–5.4 % whatever the heading (docs/RESULTS.md, "Heading invariance").
//!
//! **FPFH** ([`compute_fpfh`]): 33 bins = 3 × 11 for the angles (α, φ, θ) of the Darboux
//! frame of each point pair. SPFH(p) is the histogram over p's neighbours (the point itself
//! skipped), each pair adding `100 / (k − 1)`; FPFH(p) =
//! SPFH(p) + the `1/d²`-weighted sum of the neighbours' SPFH, each 11-bin block of that sum
//! renormalised to 100 (Open3D `Feature.cpp`: the squared distance is the weight). Points with
//! no neighbour get an all-zero row.

use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result, check_points, check_positive};
use crate::matching::Features;
use crate::neighbors::{NeighborLists, hybrid_self, restrict};
use apr_cloud::PointCloud;

/// How estimated normals are signed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "snake_case")]
pub enum NormalOrientation {
    /// Flip each normal so that it points towards `viewpoint` \[m\] (PCL's
    /// `flipNormalTowardsViewpoint`; for a LiDAR scan in its own frame, the origin).
    TowardsViewpoint {
        /// The viewpoint \[m\], in the cloud's frame.
        viewpoint: [f32; 3],
    },
    /// Keep the eigen-solver's sign (Open3D's behaviour when a cloud has no prior normals).
    /// Not invariant to rotation: the sign follows the covariance's rows, so it flips when the
    /// scan turns about its sensor.
    Unoriented,
    /// Normals with `|n_z| ≥ min_vertical` point up (`n_z > 0`); the others (walls, poles)
    /// face `viewpoint`. Invariant to turns about the vertical axis, and on the same side for
    /// two sensors on one street (the default; docs/RESULTS.md "Heading invariance").
    Upward {
        /// The viewpoint \[m\], in the cloud's frame (a LiDAR scan's: the origin).
        viewpoint: [f32; 3],
        /// Smallest `|n_z|` [0–1] of a normal signed upwards. Default 0.3.
        min_vertical: f32,
    },
}

impl NormalOrientation {
    /// [`NormalOrientation::Upward`] for a scan in its sensor frame: viewpoint at the origin,
    /// `min_vertical` 0.3.
    pub const UPWARD: NormalOrientation = NormalOrientation::Upward {
        viewpoint: [0.0; 3],
        min_vertical: 0.3,
    };
}

/// Normal estimation parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NormalConfig {
    /// Search radius \[m\]. Default 0.6 = 2 × voxel (0.3 m), the Open3D FPFH-baseline recipe as
    /// the Open3D peer benchmark runs it (docs/REFERENCES.md, the FPFH baseline row).
    pub radius: f32,
    /// At most this many nearest neighbours within `radius` \[count\]. Default 30 (same source).
    pub max_nn: usize,
    /// Sign convention. Default [`NormalOrientation::UPWARD`]: FPFH's share of correct
    /// matches on real KITTI stays 5.0–5.4 % whatever the heading, where the eigen-solver's
    /// sign (Open3D's) gives 5.6 % on aligned scans and 2.8–3.3 % on turned ones.
    pub orientation: NormalOrientation,
}

impl Default for NormalConfig {
    fn default() -> Self {
        NormalConfig {
            radius: 0.6,
            max_nn: 30,
            orientation: NormalOrientation::UPWARD,
        }
    }
}

/// FPFH parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FpfhConfig {
    /// Search radius \[m\]. Default 1.5 = 5 × voxel (0.3 m), the Open3D FPFH-baseline recipe
    /// (Open3D's global-registration tutorial; docs/REFERENCES.md, the FPFH baseline row).
    pub radius: f32,
    /// At most this many nearest neighbours within `radius` \[count\]. Default 100 (same source).
    pub max_nn: usize,
}

impl Default for FpfhConfig {
    fn default() -> Self {
        FpfhConfig {
            radius: 1.5,
            max_nn: 100,
        }
    }
}

/// FPFH descriptor length: 3 angles × 11 bins.
pub const FPFH_DIM: usize = 33;

fn check_search(radius: f32, max_nn: usize, radius_name: &'static str) -> Result<()> {
    check_positive(radius_name, radius as f64)?;
    if max_nn == 0 {
        return Err(Error::invalid("max_nn", 0, "must be at least 1"));
    }
    Ok(())
}

/// Unit normals of `points` (one per point), parallel. Errors on non-finite points or a
/// non-positive radius / zero `max_nn`.
pub fn compute_normals(points: &[[f32; 3]], cfg: &NormalConfig) -> Result<Vec<[f32; 3]>> {
    check_search(cfg.radius, cfg.max_nn, "normals.radius")?;
    check_points("points", points)?;
    let lists = hybrid_self(points, cfg.radius, cfg.max_nn);
    Ok(normals_from_lists(points, &lists, &cfg.orientation))
}

/// [`compute_normals`] stored into the cloud (replacing any normals it had).
pub fn estimate_normals(cloud: &mut PointCloud, cfg: &NormalConfig) -> Result<()> {
    let n = compute_normals(cloud.positions(), cfg)?;
    cloud.set_normals(Some(n))?;
    Ok(())
}

fn normals_from_lists(
    points: &[[f32; 3]],
    lists: &NeighborLists,
    orientation: &NormalOrientation,
) -> Vec<[f32; 3]> {
    (0..points.len())
        .into_par_iter()
        .with_min_len(1024)
        .map(|i| {
            let (idx, _) = lists.of(i);
            let mut n = if idx.len() < 3 {
                [0.0, 0.0, 1.0]
            } else {
                // Covariance about the neighbourhood mean, in f64, relative to the query point
                // (shifting does not change a covariance and keeps the sums small).
                let q = points[i];
                let mut s = Vector3::<f64>::zeros();
                let mut ss = Matrix3::<f64>::zeros();
                for &j in idx {
                    let p = points[j as usize];
                    let d = Vector3::new(
                        (p[0] - q[0]) as f64,
                        (p[1] - q[1]) as f64,
                        (p[2] - q[2]) as f64,
                    );
                    s += d;
                    ss += d * d.transpose();
                }
                let k = idx.len() as f64;
                let mean = s / k;
                let cov = ss / k - mean * mean.transpose();
                let v = smallest_eigenvector(&cov);
                [v.x as f32, v.y as f32, v.z as f32]
            };
            let faces = |n: &[f32; 3], viewpoint: &[f32; 3]| {
                let p = points[i];
                let to_vp = [
                    viewpoint[0] - p[0],
                    viewpoint[1] - p[1],
                    viewpoint[2] - p[2],
                ];
                n[0] * to_vp[0] + n[1] * to_vp[1] + n[2] * to_vp[2] >= 0.0
            };
            let flip = match orientation {
                NormalOrientation::Unoriented => false,
                NormalOrientation::TowardsViewpoint { viewpoint } => !faces(&n, viewpoint),
                NormalOrientation::Upward {
                    viewpoint,
                    min_vertical,
                } => {
                    if n[2].abs() >= *min_vertical {
                        n[2] < 0.0
                    } else {
                        !faces(&n, viewpoint)
                    }
                }
            };
            if flip {
                n = [-n[0], -n[1], -n[2]];
            }
            n
        })
        .collect()
}

/// Unit eigenvector of the smallest eigenvalue of a symmetric 3×3 matrix, in closed form
/// (trigonometric eigenvalues, then the largest cross product of two rows of `A − λI`).
fn smallest_eigenvector(a: &Matrix3<f64>) -> Vector3<f64> {
    let scale = a.abs().max();
    if scale == 0.0 || !scale.is_finite() {
        return Vector3::new(0.0, 0.0, 1.0);
    }
    let a = a / scale;
    let p1 = a[(0, 1)].powi(2) + a[(0, 2)].powi(2) + a[(1, 2)].powi(2);
    if p1 == 0.0 {
        // Diagonal: the axis of the smallest diagonal entry.
        let d = [a[(0, 0)], a[(1, 1)], a[(2, 2)]];
        let k = (0..3).min_by(|&x, &y| d[x].total_cmp(&d[y])).unwrap_or(2);
        let mut v = Vector3::zeros();
        v[k] = 1.0;
        return v;
    }
    let q = a.trace() / 3.0;
    let p2 = (a[(0, 0)] - q).powi(2) + (a[(1, 1)] - q).powi(2) + (a[(2, 2)] - q).powi(2) + 2.0 * p1;
    let p = (p2 / 6.0).sqrt();
    let b = (a - Matrix3::identity() * q) / p;
    let r = (b.determinant() / 2.0).clamp(-1.0, 1.0);
    let phi = r.acos() / 3.0;
    let lambda_min = q + 2.0 * p * (phi + 2.0 * std::f64::consts::PI / 3.0).cos();
    let lambda_max = q + 2.0 * p * phi.cos();
    if let Some(v) = null_vector(&(a - Matrix3::identity() * lambda_min)) {
        return v;
    }
    // The smallest eigenvalue is (nearly) double: any vector orthogonal to the eigenvector of
    // the largest one is an eigenvector.
    match null_vector(&(a - Matrix3::identity() * lambda_max)) {
        Some(e) => {
            let helper = if e.x.abs() < 0.9 {
                Vector3::x()
            } else {
                Vector3::y()
            };
            e.cross(&helper).normalize()
        }
        None => Vector3::new(0.0, 0.0, 1.0),
    }
}

/// A unit vector in the null space of a rank-2 matrix `m` (largest cross product of its rows).
fn null_vector(m: &Matrix3<f64>) -> Option<Vector3<f64>> {
    let r0 = m.row(0).transpose();
    let r1 = m.row(1).transpose();
    let r2 = m.row(2).transpose();
    let c = [r0.cross(&r1), r0.cross(&r2), r1.cross(&r2)];
    let n = [
        c[0].norm_squared(),
        c[1].norm_squared(),
        c[2].norm_squared(),
    ];
    let k = (0..3).max_by(|&x, &y| n[x].total_cmp(&n[y])).unwrap_or(0);
    // Relative to the squared row norms: below this the rows are (nearly) parallel.
    let rows = r0
        .norm_squared()
        .max(r1.norm_squared())
        .max(r2.norm_squared());
    if n[k] > 1e-12 * rows * rows && n[k] > 0.0 {
        Some(c[k] / n[k].sqrt())
    } else {
        None
    }
}

/// The pair features (φ-bin input `atan2`, α = v·n₂, θ = n₁·d/‖d‖) of Open3D's
/// `ComputePairFeatures`; `None` for coincident points or a degenerate frame.
#[inline]
fn pair_features(p1: &[f32; 3], n1: &[f32; 3], p2: &[f32; 3], n2: &[f32; 3]) -> Option<[f32; 3]> {
    let mut dp = [p2[0] - p1[0], p2[1] - p1[1], p2[2] - p1[2]];
    let len = (dp[0] * dp[0] + dp[1] * dp[1] + dp[2] * dp[2]).sqrt();
    if len == 0.0 {
        return None;
    }
    let dot = |a: &[f32; 3], b: &[f32; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let cross = |a: &[f32; 3], b: &[f32; 3]| {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    };
    let angle1 = dot(n1, &dp) / len;
    let angle2 = dot(n2, &dp) / len;
    // acos(|a1|) > acos(|a2|)  ⇔  |a1| < |a2|: the source of the frame is the point whose
    // normal is closer to the connecting line.
    let (na, nb, theta) = if angle1.abs() < angle2.abs() {
        dp = [-dp[0], -dp[1], -dp[2]];
        (n2, n1, -angle2)
    } else {
        (n1, n2, angle1)
    };
    let v = cross(&dp, na);
    let vn = dot(&v, &v).sqrt();
    if vn == 0.0 {
        return None;
    }
    let v = [v[0] / vn, v[1] / vn, v[2] / vn];
    let w = cross(na, &v);
    let alpha = dot(&v, nb);
    let phi = atan2_fast(dot(&w, nb), dot(na, nb));
    Some([phi, alpha, theta])
}

/// `atan2(y, x)` with an absolute error below 1e-5 rad (octant reduction and a degree-11 odd
/// minimax polynomial), without a libm call. Only used to pick one of 11 bins 0.57 rad wide.
#[inline]
fn atan2_fast(y: f32, x: f32) -> f32 {
    let (ax, ay) = (x.abs(), y.abs());
    let mx = ax.max(ay);
    if mx == 0.0 {
        return 0.0;
    }
    let t = ax.min(ay) / mx;
    let t2 = t * t;
    let mut p = -0.013_480_47f32;
    p = p * t2 + 0.057_477_314;
    p = p * t2 - 0.121_239_07;
    p = p * t2 + 0.195_635_93;
    p = p * t2 - 0.332_994_6;
    p = p * t2 + 0.999_995_6;
    let mut r = p * t;
    if ay > ax {
        r = std::f32::consts::FRAC_PI_2 - r;
    }
    if x < 0.0 {
        r = std::f32::consts::PI - r;
    }
    if y < 0.0 { -r } else { r }
}

#[inline]
fn bin(x: f32) -> usize {
    // floor(11 · x) clamped to 0..=10; truncation equals floor for the non-negative values
    // that are not clamped, and `as` saturates (NaN → 0).
    (11.0 * x).clamp(0.0, 10.0) as usize
}

/// FPFH rows `first..` from the SPFH histograms: the `1/d²`-weighted neighbour sum, each
/// 11-bin block renormalised to 100, plus the point's own SPFH.
#[inline(always)]
fn fpfh_rows(rows: &mut [f32], first: usize, lists: &NeighborLists, spfh: &[f32]) {
    let mut acc = [0f32; FPFH_DIM];
    for (r, out) in rows.chunks_mut(FPFH_DIM).enumerate() {
        let i = first + r;
        let (idx, d2) = lists.of(i);
        if idx.len() <= 1 {
            continue;
        }
        acc.fill(0.0);
        for k in 0..idx.len() {
            let j = idx[k] as usize;
            if j == i || d2[k] == 0.0 {
                continue;
            }
            let w = 1.0 / d2[k];
            let row: &[f32; FPFH_DIM] = spfh[j * FPFH_DIM..(j + 1) * FPFH_DIM]
                .try_into()
                .expect("33 bins");
            for b in 0..FPFH_DIM {
                acc[b] += row[b] * w;
            }
        }
        let own = &spfh[i * FPFH_DIM..(i + 1) * FPFH_DIM];
        for block in 0..3 {
            let range = block * 11..(block + 1) * 11;
            let sum: f32 = acc[range.clone()].iter().sum();
            let scale = if sum != 0.0 { 100.0 / sum } else { 0.0 };
            for b in range {
                out[b] = acc[b] * scale + own[b];
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn fpfh_rows_avx2(rows: &mut [f32], first: usize, lists: &NeighborLists, spfh: &[f32]) {
    fpfh_rows(rows, first, lists, spfh)
}

/// FPFH descriptors (`N × 33`, row per point) of a cloud with normals, parallel.
///
/// Errors: the cloud has no normals ([`Error::MissingNormals`]), non-finite points, or a
/// non-positive radius / zero `max_nn`.
pub fn compute_fpfh(cloud: &PointCloud, cfg: &FpfhConfig) -> Result<Features> {
    let normals = cloud
        .normals()
        .ok_or(Error::MissingNormals { name: "cloud" })?;
    compute_fpfh_with_normals(cloud.positions(), normals, cfg)
}

/// [`compute_fpfh`] on separate position and normal slices (equal lengths).
pub fn compute_fpfh_with_normals(
    points: &[[f32; 3]],
    normals: &[[f32; 3]],
    cfg: &FpfhConfig,
) -> Result<Features> {
    check_search(cfg.radius, cfg.max_nn, "fpfh.radius")?;
    crate::error::check_same_len("points", points.len(), "normals", normals.len())?;
    check_points("points", points)?;
    check_points("normals", normals)?;
    let lists = hybrid_self(points, cfg.radius, cfg.max_nn);
    fpfh_from_lists(points, normals, &lists)
}

/// Normals and FPFH of `points` in one neighbour pass when the FPFH search contains the
/// normal search (`fpfh.radius ≥ normals.radius` and `fpfh.max_nn ≥ normals.max_nn`, true for
/// the defaults); otherwise two passes. Same results as [`compute_normals`] followed by
/// [`compute_fpfh_with_normals`], up to the summation order.
pub fn compute_normals_and_fpfh(
    points: &[[f32; 3]],
    normals: &NormalConfig,
    fpfh: &FpfhConfig,
) -> Result<(Vec<[f32; 3]>, Features)> {
    check_search(normals.radius, normals.max_nn, "normals.radius")?;
    check_search(fpfh.radius, fpfh.max_nn, "fpfh.radius")?;
    check_points("points", points)?;
    if fpfh.radius >= normals.radius && fpfh.max_nn >= normals.max_nn {
        let big = hybrid_self(points, fpfh.radius, fpfh.max_nn);
        let small = restrict(&big, normals.radius, normals.max_nn);
        let n = normals_from_lists(points, &small, &normals.orientation);
        let f = fpfh_from_lists(points, &n, &big)?;
        Ok((n, f))
    } else {
        let n = compute_normals(points, normals)?;
        let f = compute_fpfh_with_normals(points, &n, fpfh)?;
        Ok((n, f))
    }
}

fn fpfh_from_lists(
    points: &[[f32; 3]],
    normals: &[[f32; 3]],
    lists: &NeighborLists,
) -> Result<Features> {
    let n = points.len();
    const ROWS: usize = 256;
    let mut spfh = vec![0f32; n * FPFH_DIM];
    spfh.par_chunks_mut(FPFH_DIM * ROWS)
        .enumerate()
        .for_each(|(c, rows)| {
            for (r, h) in rows.chunks_mut(FPFH_DIM).enumerate() {
                let i = c * ROWS + r;
                let (idx, _) = lists.of(i);
                if idx.len() <= 1 {
                    continue;
                }
                let incr = 100.0 / (idx.len() - 1) as f32;
                for &j in idx {
                    let j = j as usize;
                    if j == i {
                        continue;
                    }
                    let (b0, b1, b2) =
                        match pair_features(&points[i], &normals[i], &points[j], &normals[j]) {
                            Some(f) => (
                                bin((f[0] + std::f32::consts::PI) / (2.0 * std::f32::consts::PI)),
                                bin((f[1] + 1.0) * 0.5),
                                bin((f[2] + 1.0) * 0.5),
                            ),
                            // Open3D's zero feature vector: φ = α = θ = 0.
                            None => (bin(0.5), bin(0.5), bin(0.5)),
                        };
                    h[b0] += incr;
                    h[11 + b1] += incr;
                    h[22 + b2] += incr;
                }
            }
        });
    let mut fpfh = vec![0f32; n * FPFH_DIM];
    let avx2 = crate::cpu::avx2();
    fpfh.par_chunks_mut(FPFH_DIM * ROWS)
        .enumerate()
        .for_each(|(c, rows)| {
            #[cfg(target_arch = "x86_64")]
            if avx2 {
                // SAFETY: AVX2 was detected at run time.
                return unsafe { fpfh_rows_avx2(rows, c * ROWS, lists, &spfh) };
            }
            let _ = avx2;
            fpfh_rows(rows, c * ROWS, lists, &spfh);
        });
    Features::new(fpfh, FPFH_DIM)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};

    fn plane_points(n: usize, seed: u64) -> Vec<[f32; 3]> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                let x: f32 = rng.random_range(-5.0..5.0);
                let y: f32 = rng.random_range(-5.0..5.0);
                // Plane z = 0.2 x + 3, with the sensor at the origin below it.
                [x, y, 0.2 * x + 3.0]
            })
            .collect()
    }

    #[test]
    fn plane_normals_are_the_plane_normal_facing_the_sensor() {
        let pts = plane_points(3000, 1);
        let cfg = NormalConfig {
            orientation: NormalOrientation::TowardsViewpoint {
                viewpoint: [0.0; 3],
            },
            ..Default::default()
        };
        let n = compute_normals(&pts, &cfg).unwrap();
        let want = Vector3::new(-0.2f64, 0.0, 1.0).normalize();
        for v in &n {
            let v = Vector3::new(v[0] as f64, v[1] as f64, v[2] as f64);
            assert!((v.norm() - 1.0).abs() < 1e-5);
            // Facing the origin: the normal points down (−z side of the plane).
            assert!((v + want).norm() < 1e-3, "normal {v:?}");
        }
    }

    #[test]
    fn fast_atan2_is_within_1e_5_rad() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        for _ in 0..100_000 {
            let y: f32 = rng.random_range(-2.0..2.0);
            let x: f32 = rng.random_range(-2.0..2.0);
            assert!((atan2_fast(y, x) - y.atan2(x)).abs() < 1e-5, "{y} {x}");
        }
        assert_eq!(atan2_fast(0.0, 1.0), 0.0);
        assert!((atan2_fast(1.0, 0.0) - std::f32::consts::FRAC_PI_2).abs() < 1e-6);
        assert_eq!(bin(-0.1), 0);
        assert_eq!(bin(0.0), 0);
        assert_eq!(bin(0.5), 5);
        assert_eq!(bin(1.0), 10);
        assert_eq!(bin(f32::NAN), 0);
    }

    #[test]
    fn eigenvector_of_known_matrices() {
        let m = Matrix3::from_diagonal(&Vector3::new(3.0, 1.0, 2.0));
        assert_eq!(smallest_eigenvector(&m), Vector3::new(0.0, 1.0, 0.0));
        let rot = nalgebra::Rotation3::from_euler_angles(0.3, -0.2, 1.1).into_inner();
        let a = rot * Matrix3::from_diagonal(&Vector3::new(5.0, 2.0, 0.01)) * rot.transpose();
        let v = smallest_eigenvector(&a);
        let want = rot.column(2).into_owned();
        assert!(v.dot(&want).abs() > 1.0 - 1e-9);
        // Double smallest eigenvalue (a line): the result is orthogonal to the line.
        let b = rot * Matrix3::from_diagonal(&Vector3::new(5.0, 0.0, 0.0)) * rot.transpose();
        let v = smallest_eigenvector(&b);
        assert!(v.dot(&rot.column(0).into_owned()).abs() < 1e-9);
        assert!((v.norm() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn fpfh_rows_sum_to_600_and_are_rigidly_invariant() {
        // A curved surface patch so the histograms are not trivial.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let pts: Vec<[f32; 3]> = (0..3000)
            .map(|_| {
                let x: f32 = rng.random_range(-4.0..4.0);
                let y: f32 = rng.random_range(-4.0..4.0);
                [x, y, 0.1 * x * x - 0.05 * y * y + 0.2 * (x * y).sin() - 3.0]
            })
            .collect();
        let cfg_n = NormalConfig {
            orientation: NormalOrientation::TowardsViewpoint {
                viewpoint: [0.0; 3],
            },
            ..Default::default()
        };
        let cfg_f = FpfhConfig::default();
        let n = compute_normals(&pts, &cfg_n).unwrap();
        let f = compute_fpfh_with_normals(&pts, &n, &cfg_f).unwrap();
        assert_eq!(f.len(), pts.len());
        // The one-pass variant gives the same normals and descriptors (summation order aside).
        let (n1, f1) = compute_normals_and_fpfh(&pts, &cfg_n, &cfg_f).unwrap();
        for (a, b) in n.iter().zip(&n1) {
            assert!((0..3).all(|k| (a[k] - b[k]).abs() < 1e-4));
        }
        let l1: f32 = f
            .as_slice()
            .iter()
            .zip(f1.as_slice())
            .map(|(a, b)| (a - b).abs())
            .sum();
        assert!(
            l1 / (pts.len() as f32) < 0.5,
            "mean L1 {}",
            l1 / pts.len() as f32
        );
        for row in f.rows().take(200) {
            let s: f32 = row.iter().sum();
            // Each 11-bin block: 100 (own SPFH) + 100 (renormalised neighbour sum).
            assert!((s - 600.0).abs() < 1e-2, "row sum {s}");
        }
        // Move the patch rigidly, and the viewpoint with it: descriptors are unchanged.
        let pose = apr_cloud::Pose::new(Vector3::new(3.0, -1.0, 0.5), Vector3::new(0.1, 0.2, 0.7));
        let mut moved = pts.clone();
        apr_cloud::transform_points(&mut moved, &pose);
        let vp = apr_cloud::transform_point(&[0.0; 3], &pose);
        let cfg_m = NormalConfig {
            orientation: NormalOrientation::TowardsViewpoint { viewpoint: vp },
            ..cfg_n
        };
        let nm = compute_normals(&moved, &cfg_m).unwrap();
        let fm = compute_fpfh_with_normals(&moved, &nm, &cfg_f).unwrap();
        let mut max_diff = 0f32;
        let mut sum_diff = 0f64;
        for (a, b) in f.rows().zip(fm.rows()) {
            let d: f32 = a.iter().zip(b).map(|(x, y)| (x - y).abs()).sum();
            max_diff = max_diff.max(d);
            sum_diff += d as f64;
        }
        // Bin boundaries may flip for a few pairs under f32 rounding; on average nothing moves.
        assert!(
            sum_diff / (pts.len() as f64) < 1.0,
            "mean L1 diff {}",
            sum_diff / pts.len() as f64
        );
    }

    #[test]
    fn invalid_inputs_are_errors() {
        let pts = plane_points(10, 3);
        let bad = NormalConfig {
            radius: 0.0,
            ..Default::default()
        };
        assert!(matches!(
            compute_normals(&pts, &bad),
            Err(Error::InvalidParameter { .. })
        ));
        let zero_nn = FpfhConfig {
            max_nn: 0,
            ..Default::default()
        };
        assert!(matches!(
            compute_fpfh_with_normals(&pts, &pts, &zero_nn),
            Err(Error::InvalidParameter { name: "max_nn", .. })
        ));
        assert!(matches!(
            compute_fpfh(&PointCloud::new(pts.clone()), &FpfhConfig::default()),
            Err(Error::MissingNormals { .. })
        ));
        assert!(matches!(
            compute_fpfh_with_normals(&pts, &pts[..5], &FpfhConfig::default()),
            Err(Error::LengthMismatch { .. })
        ));
        let mut nan = pts.clone();
        nan[4][0] = f32::INFINITY;
        assert!(matches!(
            compute_normals(&nan, &NormalConfig::default()),
            Err(Error::NonFinite { index: 4, .. })
        ));
    }
}
