//! The point-cloud type and its geometric operations.
//!
//! Positions are `f32` (a LiDAR scan needs no more, and half the memory of `f64` halves the
//! time of every pass over it); poses are `f64` ([`Pose`]) and are applied in `f64` before the
//! result is rounded back to `f32`, so chaining many poses does not accumulate `f32` error.
//!
//! Optional attributes are `Option<Vec<_>>`: an attribute is present because someone set it,
//! never "because the vector is non-empty". Their lengths always equal the number of points
//! (checked by every constructor and setter; [`Error::AttributeLength`] otherwise).

use nalgebra::{Isometry3, Point3, Vector3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::{Error, Result};

/// A rigid transform in `f64`. Name variables after the frames they connect:
/// `target_from_source` maps source coordinates into target coordinates.
pub type Pose = Isometry3<f64>;

/// A point cloud: positions plus optional per-point attributes of the same length.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PointCloud {
    positions: Vec<[f32; 3]>,
    intensity: Option<Vec<f32>>,
    ring: Option<Vec<u16>>,
    normals: Option<Vec<[f32; 3]>>,
    labels: Option<Vec<u32>>,
}

/// An axis-aligned box given by its two corners \[m\].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Aabb {
    /// Smallest coordinate on each axis.
    pub min: [f32; 3],
    /// Largest coordinate on each axis.
    pub max: [f32; 3],
}

impl Aabb {
    /// The box's extent on each axis \[m\].
    pub fn extent(&self) -> [f32; 3] {
        [
            self.max[0] - self.min[0],
            self.max[1] - self.min[1],
            self.max[2] - self.min[2],
        ]
    }

    /// Whether `p` lies inside or on the boundary.
    pub fn contains(&self, p: &[f32; 3]) -> bool {
        (0..3).all(|a| p[a] >= self.min[a] && p[a] <= self.max[a])
    }

    /// The smallest box holding all `points`, or `None` when there are none.
    pub fn from_points(points: &[[f32; 3]]) -> Option<Aabb> {
        let first = points.first()?;
        let mut b = Aabb {
            min: *first,
            max: *first,
        };
        for p in points {
            for a in 0..3 {
                b.min[a] = b.min[a].min(p[a]);
                b.max[a] = b.max[a].max(p[a]);
            }
        }
        Some(b)
    }
}

fn check_len(name: &'static str, expected: usize, got: usize) -> Result<()> {
    if expected == got {
        Ok(())
    } else {
        Err(Error::AttributeLength {
            name,
            expected,
            got,
        })
    }
}

impl PointCloud {
    /// A cloud of bare positions.
    pub fn new(positions: Vec<[f32; 3]>) -> Self {
        PointCloud {
            positions,
            ..Default::default()
        }
    }

    /// A cloud with per-point intensity (KITTI reflectance in [0, 1], nuScenes in [0, 255]).
    pub fn with_intensity(positions: Vec<[f32; 3]>, intensity: Vec<f32>) -> Result<Self> {
        let mut c = PointCloud::new(positions);
        c.set_intensity(Some(intensity))?;
        Ok(c)
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.positions.len()
    }

    /// Whether the cloud has no points.
    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    /// Positions \[m\], in the cloud's own frame.
    pub fn positions(&self) -> &[[f32; 3]] {
        &self.positions
    }

    /// Per-point intensity, if present.
    pub fn intensity(&self) -> Option<&[f32]> {
        self.intensity.as_deref()
    }

    /// Per-point laser ring (beam index), if present.
    pub fn ring(&self) -> Option<&[u16]> {
        self.ring.as_deref()
    }

    /// Per-point unit normals, if present.
    pub fn normals(&self) -> Option<&[[f32; 3]]> {
        self.normals.as_deref()
    }

    /// Per-point class labels (SemanticKITTI `uint32` layout: lower 16 bits class), if present.
    pub fn labels(&self) -> Option<&[u32]> {
        self.labels.as_deref()
    }

    /// Sets or clears the intensity.
    pub fn set_intensity(&mut self, v: Option<Vec<f32>>) -> Result<()> {
        if let Some(v) = &v {
            check_len("intensity", self.len(), v.len())?;
        }
        self.intensity = v;
        Ok(())
    }

    /// Sets or clears the ring.
    pub fn set_ring(&mut self, v: Option<Vec<u16>>) -> Result<()> {
        if let Some(v) = &v {
            check_len("ring", self.len(), v.len())?;
        }
        self.ring = v;
        Ok(())
    }

    /// Sets or clears the normals.
    pub fn set_normals(&mut self, v: Option<Vec<[f32; 3]>>) -> Result<()> {
        if let Some(v) = &v {
            check_len("normals", self.len(), v.len())?;
        }
        self.normals = v;
        Ok(())
    }

    /// Sets or clears the labels.
    pub fn set_labels(&mut self, v: Option<Vec<u32>>) -> Result<()> {
        if let Some(v) = &v {
            check_len("labels", self.len(), v.len())?;
        }
        self.labels = v;
        Ok(())
    }

    /// Takes the positions out, dropping the attributes.
    pub fn into_positions(self) -> Vec<[f32; 3]> {
        self.positions
    }

    /// Appends a point with its attributes; each attribute must be given exactly when the cloud
    /// has it (an empty cloud takes the attributes of its first point).
    pub fn push(&mut self, p: [f32; 3], attrs: PointAttributes) -> Result<()> {
        let n = self.len();
        fn push_one<T>(
            name: &'static str,
            store: &mut Option<Vec<T>>,
            v: Option<T>,
            n: usize,
        ) -> Result<()> {
            match (store.as_mut(), v) {
                (Some(s), Some(v)) => s.push(v),
                (None, None) => {}
                (None, Some(v)) if n == 0 => *store = Some(vec![v]),
                (s, _) => {
                    return Err(Error::AttributeLength {
                        name,
                        expected: n + 1,
                        got: s.map_or(0, |s| s.len()),
                    });
                }
            }
            Ok(())
        }
        // Validate everything before mutating, so a failed push leaves the cloud unchanged.
        let mut probe = self.attribute_presence();
        probe.check(&attrs, n)?;
        push_one("intensity", &mut self.intensity, attrs.intensity, n)?;
        push_one("ring", &mut self.ring, attrs.ring, n)?;
        push_one("normals", &mut self.normals, attrs.normal, n)?;
        push_one("labels", &mut self.labels, attrs.label, n)?;
        self.positions.push(p);
        Ok(())
    }

    fn attribute_presence(&self) -> Presence {
        Presence {
            intensity: self.intensity.is_some(),
            ring: self.ring.is_some(),
            normals: self.normals.is_some(),
            labels: self.labels.is_some(),
        }
    }

    /// The cloud restricted to `indices`, in that order (indices may repeat).
    ///
    /// # Panics
    /// If an index is out of range (a programmer error: indices come from this cloud).
    pub fn select(&self, indices: &[usize]) -> PointCloud {
        fn pick<T: Copy>(v: &[T], idx: &[usize]) -> Vec<T> {
            idx.iter().map(|&i| v[i]).collect()
        }
        PointCloud {
            positions: pick(&self.positions, indices),
            intensity: self.intensity.as_deref().map(|v| pick(v, indices)),
            ring: self.ring.as_deref().map(|v| pick(v, indices)),
            normals: self.normals.as_deref().map(|v| pick(v, indices)),
            labels: self.labels.as_deref().map(|v| pick(v, indices)),
        }
    }

    /// The points for which `keep` returns true, with their attributes.
    pub fn filter(&self, mut keep: impl FnMut(usize, &[f32; 3]) -> bool) -> PointCloud {
        let idx: Vec<usize> = self
            .positions
            .iter()
            .enumerate()
            .filter(|(i, p)| keep(*i, p))
            .map(|(i, _)| i)
            .collect();
        self.select(&idx)
    }

    /// Appends `other` to this cloud. Attributes present in only one of the two are dropped
    /// (an attribute must cover every point).
    pub fn extend(&mut self, other: &PointCloud) {
        fn join<T: Copy>(a: &mut Option<Vec<T>>, b: &Option<Vec<T>>, a_was_empty: bool) {
            match (a.as_mut(), b) {
                (Some(a), Some(b)) => a.extend_from_slice(b),
                (None, Some(b)) if a_was_empty => *a = Some(b.clone()),
                _ => *a = None,
            }
        }
        let was_empty = self.is_empty();
        if other.is_empty() {
            return;
        }
        join(&mut self.intensity, &other.intensity, was_empty);
        join(&mut self.ring, &other.ring, was_empty);
        join(&mut self.normals, &other.normals, was_empty);
        join(&mut self.labels, &other.labels, was_empty);
        self.positions.extend_from_slice(&other.positions);
    }

    /// Applies `target_from_source` to every point (and rotates the normals), in place.
    /// The arithmetic is `f64`.
    pub fn transform(&mut self, target_from_source: &Pose) {
        transform_points(&mut self.positions, target_from_source);
        if let Some(normals) = self.normals.as_mut() {
            let r = target_from_source.rotation;
            for n in normals.iter_mut() {
                let v = r * Vector3::new(n[0] as f64, n[1] as f64, n[2] as f64);
                *n = [v.x as f32, v.y as f32, v.z as f32];
            }
        }
    }

    /// A transformed copy; see [`PointCloud::transform`].
    pub fn transformed(&self, target_from_source: &Pose) -> PointCloud {
        let mut c = self.clone();
        c.transform(target_from_source);
        c
    }

    /// The bounding box, or `None` for an empty cloud.
    pub fn bounds(&self) -> Option<Aabb> {
        Aabb::from_points(&self.positions)
    }

    /// Points strictly closer than `radius` \[m\] to `center` (strict `<`, as the APR APC crop).
    pub fn crop_sphere(&self, center: [f32; 3], radius: f32) -> PointCloud {
        let r2 = radius * radius;
        self.filter(|_, p| dist_sq(p, &center) < r2)
    }

    /// Points inside `aabb` (boundary included).
    pub fn crop_box(&self, aabb: &Aabb) -> PointCloud {
        self.filter(|_, p| aabb.contains(p))
    }

    /// Index of the first point with a NaN or infinite coordinate, if any.
    pub fn first_non_finite(&self) -> Option<usize> {
        self.positions
            .iter()
            .position(|p| !p.iter().all(|c| c.is_finite()))
    }

    /// Checks that every coordinate is finite ([`Error::NonFinitePoint`] otherwise).
    pub fn check_finite(&self) -> Result<()> {
        check_finite(&self.positions)
    }

    /// A seeded random subsample of `num` points; see [`random_indices`].
    pub fn subsample(&self, num: usize, sampling: Sampling, seed: u64) -> Result<PointCloud> {
        Ok(self.select(&random_indices(self.len(), num, sampling, seed)?))
    }
}

/// Attributes of one point for [`PointCloud::push`].
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PointAttributes {
    /// Intensity.
    pub intensity: Option<f32>,
    /// Laser ring.
    pub ring: Option<u16>,
    /// Unit normal.
    pub normal: Option<[f32; 3]>,
    /// Class label.
    pub label: Option<u32>,
}

struct Presence {
    intensity: bool,
    ring: bool,
    normals: bool,
    labels: bool,
}

impl Presence {
    fn check(&mut self, a: &PointAttributes, n: usize) -> Result<()> {
        let pairs = [
            ("intensity", self.intensity, a.intensity.is_some()),
            ("ring", self.ring, a.ring.is_some()),
            ("normals", self.normals, a.normal.is_some()),
            ("labels", self.labels, a.label.is_some()),
        ];
        for (name, has, given) in pairs {
            if has != given && !(n == 0 && given) {
                return Err(Error::AttributeLength {
                    name,
                    expected: n + 1,
                    got: if has { n } else { usize::from(given) },
                });
            }
        }
        Ok(())
    }
}

/// How [`random_indices`] draws.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sampling {
    /// Each index at most once (partial Fisher–Yates); `num` may not exceed the population.
    WithoutReplacement,
    /// Independent uniform draws; `num` may exceed the population (the reference's density
    /// experiment up-samples sparse scans this way).
    WithReplacement,
}

/// `num` indices in `0..population` drawn with a ChaCha8 stream seeded by `seed`.
///
/// Without replacement the result is in draw order (not sorted). The stream is ChaCha8, not
/// numpy's MT19937, so the indices differ from the reference's for the same seed; they are
/// identical on every machine and thread count.
pub fn random_indices(
    population: usize,
    num: usize,
    sampling: Sampling,
    seed: u64,
) -> Result<Vec<usize>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    match sampling {
        Sampling::WithReplacement => {
            if population == 0 && num > 0 {
                return Err(Error::invalid(
                    "population",
                    0,
                    "cannot draw from an empty cloud",
                ));
            }
            Ok((0..num).map(|_| rng.random_range(0..population)).collect())
        }
        Sampling::WithoutReplacement => {
            if num > population {
                return Err(Error::invalid(
                    "num",
                    num,
                    "exceeds the number of points (sampling without replacement)",
                ));
            }
            let mut idx: Vec<usize> = (0..population).collect();
            for i in 0..num {
                let j = rng.random_range(i..population);
                idx.swap(i, j);
            }
            idx.truncate(num);
            Ok(idx)
        }
    }
}

/// Applies `target_from_source` to points in place, in `f64`.
pub fn transform_points(points: &mut [[f32; 3]], target_from_source: &Pose) {
    let m = target_from_source.to_homogeneous();
    for p in points.iter_mut() {
        let (x, y, z) = (p[0] as f64, p[1] as f64, p[2] as f64);
        *p = [
            (m[(0, 0)] * x + m[(0, 1)] * y + m[(0, 2)] * z + m[(0, 3)]) as f32,
            (m[(1, 0)] * x + m[(1, 1)] * y + m[(1, 2)] * z + m[(1, 3)]) as f32,
            (m[(2, 0)] * x + m[(2, 1)] * y + m[(2, 2)] * z + m[(2, 3)]) as f32,
        ];
    }
}

/// One point mapped by `target_from_source`, in `f64`.
pub fn transform_point(p: &[f32; 3], target_from_source: &Pose) -> [f32; 3] {
    let q = target_from_source * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
    [q.x as f32, q.y as f32, q.z as f32]
}

/// Squared Euclidean distance.
#[inline]
pub fn dist_sq(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    let d = [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
}

/// Checks that every coordinate is finite ([`Error::NonFinitePoint`] otherwise).
pub fn check_finite(points: &[[f32; 3]]) -> Result<()> {
    match points.iter().position(|p| !p.iter().all(|c| c.is_finite())) {
        None => Ok(()),
        Some(index) => Err(Error::NonFinitePoint {
            index,
            point: points[index],
        }),
    }
}

/// A pose from a row-major 4×4 (or the top 3×4 of one) matrix, with the rotation projected
/// onto SO(3) by SVD (the nearest rotation in the Frobenius norm), so a pose read from text
/// with 6–9 significant digits is a proper isometry.
pub fn pose_from_rows(rows: &[[f64; 4]; 3]) -> Pose {
    let m = nalgebra::Matrix3::from_fn(|r, c| rows[r][c]);
    let t = Vector3::new(rows[0][3], rows[1][3], rows[2][3]);
    let rot = nalgebra::Rotation3::from_matrix_unchecked(project_to_so3(&m));
    Isometry3::from_parts(
        nalgebra::Translation3::from(t),
        nalgebra::UnitQuaternion::from_rotation_matrix(&rot),
    )
}

/// The rotation closest to `m` (SVD with the reflection guard).
pub fn project_to_so3(m: &nalgebra::Matrix3<f64>) -> nalgebra::Matrix3<f64> {
    let svd = m.svd(true, true);
    let (u, vt) = (svd.u.expect("u requested"), svd.v_t.expect("v_t requested"));
    let d = (u * vt).determinant().signum();
    u * nalgebra::Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * vt
}

/// The top three rows of a pose's homogeneous matrix, row-major.
pub fn pose_to_rows(pose: &Pose) -> [[f64; 4]; 3] {
    let m = pose.to_homogeneous();
    std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud3() -> PointCloud {
        let mut c = PointCloud::with_intensity(
            vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 5.0, 0.0]],
            vec![0.1, 0.2, 0.3],
        )
        .unwrap();
        c.set_labels(Some(vec![1, 2, 3])).unwrap();
        c
    }

    #[test]
    fn attribute_lengths_are_checked() {
        let mut c = PointCloud::new(vec![[0.0; 3]; 3]);
        assert!(matches!(
            c.set_intensity(Some(vec![1.0; 2])),
            Err(Error::AttributeLength {
                name: "intensity",
                expected: 3,
                got: 2
            })
        ));
        assert!(c.intensity().is_none());
        assert!(c.normals().is_none());
    }

    #[test]
    fn push_keeps_attributes_consistent() {
        let mut c = PointCloud::default();
        let a = PointAttributes {
            intensity: Some(0.5),
            ..Default::default()
        };
        c.push([1.0, 2.0, 3.0], a).unwrap();
        assert_eq!(c.intensity(), Some(&[0.5][..]));
        // Second point without intensity is refused and leaves the cloud unchanged.
        assert!(c.push([0.0; 3], PointAttributes::default()).is_err());
        assert_eq!(c.len(), 1);
        c.push([0.0; 3], a).unwrap();
        assert_eq!(c.len(), 2);
    }

    #[test]
    fn crop_sphere_is_strict_and_carries_attributes() {
        let c = cloud3();
        let s = c.crop_sphere([0.0; 3], 1.0);
        assert_eq!(s.positions(), &[[0.0, 0.0, 0.0]]);
        assert_eq!(s.intensity(), Some(&[0.1][..]));
        assert_eq!(s.labels(), Some(&[1][..]));
        let b = c.crop_box(&Aabb {
            min: [-0.5, -0.5, -0.5],
            max: [1.0, 0.5, 0.5],
        });
        assert_eq!(b.len(), 2);
    }

    #[test]
    fn bounds_of_points() {
        let b = cloud3().bounds().unwrap();
        assert_eq!(b.min, [0.0, 0.0, 0.0]);
        assert_eq!(b.max, [1.0, 5.0, 0.0]);
        assert!(PointCloud::default().bounds().is_none());
    }

    #[test]
    fn sampling_without_replacement_is_a_seeded_permutation_prefix() {
        let a = random_indices(100, 40, Sampling::WithoutReplacement, 7).unwrap();
        let b = random_indices(100, 40, Sampling::WithoutReplacement, 7).unwrap();
        assert_eq!(a, b);
        let mut s = a.clone();
        s.sort_unstable();
        s.dedup();
        assert_eq!(s.len(), 40);
        assert_ne!(
            a,
            random_indices(100, 40, Sampling::WithoutReplacement, 8).unwrap()
        );
        assert!(random_indices(10, 11, Sampling::WithoutReplacement, 0).is_err());
        let r = random_indices(10, 50, Sampling::WithReplacement, 0).unwrap();
        assert_eq!(r.len(), 50);
        assert!(r.iter().all(|&i| i < 10));
    }

    #[test]
    fn transform_rotates_normals_and_points() {
        let mut c = PointCloud::new(vec![[1.0, 0.0, 0.0]]);
        c.set_normals(Some(vec![[1.0, 0.0, 0.0]])).unwrap();
        let pose = Pose::new(
            Vector3::new(0.0, 0.0, 1.0),
            Vector3::new(0.0, 0.0, std::f64::consts::FRAC_PI_2),
        );
        c.transform(&pose);
        let p = c.positions()[0];
        let n = c.normals().unwrap()[0];
        assert!((p[0]).abs() < 1e-6 && (p[1] - 1.0).abs() < 1e-6 && (p[2] - 1.0).abs() < 1e-6);
        assert!((n[1] - 1.0).abs() < 1e-6);
    }

    #[test]
    fn pose_rows_round_trip_and_projection() {
        let pose = Pose::new(Vector3::new(1.0, -2.0, 3.0), Vector3::new(0.1, 0.2, -0.3));
        let rows = pose_to_rows(&pose);
        let back = pose_from_rows(&rows);
        assert!((back.to_homogeneous() - pose.to_homogeneous()).abs().max() < 1e-12);
        // A slightly non-orthonormal matrix projects to a rotation.
        let mut noisy = rows;
        noisy[0][0] += 1e-4;
        let p = pose_from_rows(&noisy);
        let r = p.rotation.to_rotation_matrix().into_inner();
        assert!(
            ((r.transpose() * r) - nalgebra::Matrix3::identity())
                .abs()
                .max()
                < 1e-12
        );
    }

    #[test]
    fn extend_drops_attributes_missing_on_one_side() {
        let mut a = cloud3();
        let b = PointCloud::new(vec![[9.0; 3]]);
        a.extend(&b);
        assert_eq!(a.len(), 4);
        assert!(a.intensity().is_none());
        let mut e = PointCloud::default();
        e.extend(&cloud3());
        assert_eq!(e.intensity().map(|i| i.len()), Some(3));
    }
}
