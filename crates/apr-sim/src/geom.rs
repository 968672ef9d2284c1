//! Planar geometry of the world generator (`f64`, metres) and the glam ↔ nalgebra bridge.
//!
//! The simulator's public API speaks nalgebra (`Pose = Isometry3<f64>`); parry3d 0.31 speaks
//! glam (`f32`). Conversions happen only here and in the ray caster.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use parry3d::math::{Pose as GPose, Vector as GVec};

/// A point or vector of the ground plane \[m\].
pub(crate) type V2 = [f64; 2];

pub(crate) fn add(a: V2, b: V2) -> V2 {
    [a[0] + b[0], a[1] + b[1]]
}

pub(crate) fn sub(a: V2, b: V2) -> V2 {
    [a[0] - b[0], a[1] - b[1]]
}

pub(crate) fn scale(a: V2, s: f64) -> V2 {
    [a[0] * s, a[1] * s]
}

pub(crate) fn dot(a: V2, b: V2) -> f64 {
    a[0] * b[0] + a[1] * b[1]
}

pub(crate) fn cross(a: V2, b: V2) -> f64 {
    a[0] * b[1] - a[1] * b[0]
}

pub(crate) fn norm(a: V2) -> f64 {
    dot(a, a).sqrt()
}

/// `a / |a|`, or +x for a zero vector.
pub(crate) fn normalize(a: V2) -> V2 {
    let n = norm(a);
    if n > 0.0 {
        scale(a, 1.0 / n)
    } else {
        [1.0, 0.0]
    }
}

/// The vector rotated by +90° (to the left of a direction of travel).
pub(crate) fn left(a: V2) -> V2 {
    [-a[1], a[0]]
}

pub(crate) fn lerp(a: V2, b: V2, t: f64) -> V2 {
    [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t]
}

/// Signed distance of `p` from the segment `a`–`b` (positive on the left of a→b) and the
/// unsigned distance; the sign is that of the infinite line.
pub(crate) fn segment_distance(p: V2, a: V2, b: V2) -> (f64, f64) {
    let ab = sub(b, a);
    let ap = sub(p, a);
    let len2 = dot(ab, ab);
    let t = if len2 > 0.0 {
        (dot(ap, ab) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let d = norm(sub(ap, scale(ab, t)));
    let side = cross(ab, ap);
    (if side >= 0.0 { d } else { -d }, d)
}

/// A polyline parameterised by arc length.
#[derive(Debug, Clone)]
pub(crate) struct Polyline {
    pts: Vec<V2>,
    cum: Vec<f64>,
}

impl Polyline {
    /// A polyline through `pts` (consecutive duplicates removed; at least two points remain
    /// for any input with two distinct points).
    pub(crate) fn new(pts: Vec<V2>) -> Polyline {
        let mut clean: Vec<V2> = Vec::with_capacity(pts.len());
        for p in pts {
            if clean.last().is_none_or(|q| norm(sub(p, *q)) > 1e-9) {
                clean.push(p);
            }
        }
        let mut cum = Vec::with_capacity(clean.len());
        let mut s = 0.0;
        for i in 0..clean.len() {
            if i > 0 {
                s += norm(sub(clean[i], clean[i - 1]));
            }
            cum.push(s);
        }
        Polyline { pts: clean, cum }
    }

    pub(crate) fn points(&self) -> &[V2] {
        &self.pts
    }

    pub(crate) fn length(&self) -> f64 {
        self.cum.last().copied().unwrap_or(0.0)
    }

    /// The segment index holding arc length `s` (clamped).
    fn segment(&self, s: f64) -> usize {
        let n = self.pts.len();
        if n < 2 {
            return 0;
        }
        let i = self.cum.partition_point(|&c| c <= s);
        i.clamp(1, n - 1) - 1
    }

    /// Point and unit tangent at arc length `s` (clamped to the ends).
    pub(crate) fn at(&self, s: f64) -> (V2, V2) {
        if self.pts.len() < 2 {
            return (self.pts.first().copied().unwrap_or([0.0, 0.0]), [1.0, 0.0]);
        }
        let s = s.clamp(0.0, self.length());
        let i = self.segment(s);
        let a = self.pts[i];
        let b = self.pts[i + 1];
        let seg = self.cum[i + 1] - self.cum[i];
        let t = if seg > 0.0 {
            (s - self.cum[i]) / seg
        } else {
            0.0
        };
        (lerp(a, b, t), normalize(sub(b, a)))
    }

    /// The point `lateral` metres left of the polyline at arc length `s`.
    pub(crate) fn offset_point(&self, s: f64, lateral: f64) -> V2 {
        let (p, t) = self.at(s);
        add(p, scale(left(t), lateral))
    }

    /// The same street `lateral` metres to the left, sampled every `step` metres at most
    /// (curves) or at the ends only (straight streets).
    pub(crate) fn offset(&self, lateral: f64, step: f64) -> Polyline {
        let len = self.length();
        let n = if self.pts.len() <= 2 {
            1
        } else {
            (len / step).ceil().max(1.0) as usize
        };
        Polyline::new(
            (0..=n)
                .map(|k| self.offset_point(len * k as f64 / n as f64, lateral))
                .collect(),
        )
    }

    /// The reversed polyline.
    pub(crate) fn reversed(&self) -> Polyline {
        let mut p = self.pts.clone();
        p.reverse();
        Polyline::new(p)
    }

    /// Points between arc lengths `s0` and `s1`, every `step` metres at most, ends included.
    pub(crate) fn sample(&self, s0: f64, s1: f64, step: f64) -> Vec<V2> {
        let n = ((s1 - s0).abs() / step).ceil().max(1.0) as usize;
        (0..=n)
            .map(|k| self.at(s0 + (s1 - s0) * k as f64 / n as f64).0)
            .collect()
    }
}

/// Points of the quadratic Bézier `p0`, `c`, `p1`, `n` segments.
pub(crate) fn quadratic_bezier(p0: V2, c: V2, p1: V2, n: usize) -> Vec<V2> {
    (0..=n)
        .map(|k| {
            let t = k as f64 / n as f64;
            let a = lerp(p0, c, t);
            let b = lerp(c, p1, t);
            lerp(a, b, t)
        })
        .collect()
}

/// Points of the cubic Bézier `p0`, `c0`, `c1`, `p1`, `n` segments.
pub(crate) fn cubic_bezier(p0: V2, c0: V2, c1: V2, p1: V2, n: usize) -> Vec<V2> {
    (0..=n)
        .map(|k| {
            let t = k as f64 / n as f64;
            let u = 1.0 - t;
            let w = [u * u * u, 3.0 * u * u * t, 3.0 * u * t * t, t * t * t];
            [
                w[0] * p0[0] + w[1] * c0[0] + w[2] * c1[0] + w[3] * p1[0],
                w[0] * p0[1] + w[1] * c0[1] + w[2] * c1[1] + w[3] * p1[1],
            ]
        })
        .collect()
}

/// A pose from yaw (about z), pitch (about y) and roll (about x), applied as
/// `Rz(yaw)·Ry(pitch)·Rx(roll)` \[rad\], and a translation \[m\].
pub(crate) fn pose_ypr(t: [f64; 3], yaw: f64, pitch: f64, roll: f64) -> Isometry3<f64> {
    let rot = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw)
        * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), pitch)
        * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), roll);
    Isometry3::from_parts(Translation3::new(t[0], t[1], t[2]), rot)
}

/// The parry (glam, `f32`) pose of an nalgebra pose.
pub(crate) fn to_parry(p: &Isometry3<f64>) -> GPose {
    let q = p.rotation.quaternion();
    let t = p.translation.vector;
    GPose::from_parts(
        GVec::new(t.x as f32, t.y as f32, t.z as f32),
        parry3d::math::Rot3::from_xyzw(q.i as f32, q.j as f32, q.k as f32, q.w as f32).normalize(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn polyline_arc_length_and_offsets() {
        let p = Polyline::new(vec![[0.0, 0.0], [3.0, 0.0], [3.0, 0.0], [3.0, 4.0]]);
        assert_eq!(p.points().len(), 3);
        assert!((p.length() - 7.0).abs() < 1e-12);
        let (q, t) = p.at(5.0);
        assert!((q[0] - 3.0).abs() < 1e-12 && (q[1] - 2.0).abs() < 1e-12);
        assert!((t[1] - 1.0).abs() < 1e-12);
        // Left of +y travel is -x.
        let o = p.offset_point(5.0, 1.0);
        assert!((o[0] - 2.0).abs() < 1e-12);
        let r = p.reversed();
        assert!((r.at(0.0).0[1] - 4.0).abs() < 1e-12);
        assert_eq!(p.at(-1.0).0, [0.0, 0.0]);
        assert_eq!(p.at(99.0).0, [3.0, 4.0]);
    }

    #[test]
    fn segment_distance_is_signed_by_side() {
        let (s, d) = segment_distance([1.0, 2.0], [0.0, 0.0], [4.0, 0.0]);
        assert_eq!((s, d), (2.0, 2.0));
        let (s, _) = segment_distance([1.0, -2.0], [0.0, 0.0], [4.0, 0.0]);
        assert_eq!(s, -2.0);
        let (_, d) = segment_distance([7.0, 4.0], [0.0, 0.0], [4.0, 0.0]);
        assert!((d - 5.0).abs() < 1e-12);
    }

    #[test]
    fn beziers_hit_their_end_points() {
        let q = quadratic_bezier([0.0, 0.0], [5.0, 5.0], [10.0, 0.0], 10);
        assert_eq!(q[0], [0.0, 0.0]);
        assert_eq!(q[10], [10.0, 0.0]);
        assert!((q[5][1] - 2.5).abs() < 1e-12);
        let c = cubic_bezier([0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0], 3);
        assert!((c[1][0] - 1.0).abs() < 1e-12);
    }

    #[test]
    fn parry_pose_matches_nalgebra() {
        let p = pose_ypr([1.0, 2.0, 3.0], 0.7, -0.1, 0.05);
        let g = to_parry(&p);
        let x = nalgebra::Point3::new(0.3, -1.2, 2.0);
        let a = p * x;
        let b = g.transform_point(GVec::new(0.3, -1.2, 2.0));
        assert!((a.x as f32 - b.x).abs() < 1e-5);
        assert!((a.y as f32 - b.y).abs() < 1e-5);
        assert!((a.z as f32 - b.z).abs() < 1e-5);
    }
}
