//! The primitive shapes of the world and their ray casts (parry3d types, `f32`, world frame).
//!
//! Cuboids and balls use parry's exact ray casts. Cylinders use a closed-form cast written
//! here: parry 0.31 casts rays on cylinders through its generic GJK support-map routine, which
//! is iterative and several times slower. Cylinders keep parry's convention (axis along the
//! local **Y** axis), so parry computes their bounding boxes and point distances; a Z-up trunk
//! is a cylinder posed with a +90° rotation about X.

use parry3d::bounding_volume::Aabb;
use parry3d::math::{Pose as GPose, Vector as GVec};
use parry3d::query::{PointQuery, Ray, RayCast};
use parry3d::shape::{Ball, Cuboid, Cylinder};

use crate::label::Class;

/// The geometry of one primitive, in its local frame.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Shape {
    Cuboid(Cuboid),
    Cylinder(Cylinder),
    Ball(Ball),
}

/// One leaf of the scene's bounding volume hierarchy.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Primitive {
    pub shape: Shape,
    /// World from local.
    pub pose: GPose,
    pub class: Class,
    /// Diffuse reflectivity \[1\].
    pub reflectivity: f32,
    /// Instance id written into the label's upper 16 bits (0 for stuff classes).
    pub instance: u16,
    /// A car's glasshouse (cuboids only): its top face is the roof, of reflectivity
    /// `reflectivity`; its other faces are windows, which rays may pass through
    /// ([`Primitive::passage`]).
    pub glazed: bool,
}

/// How a ray crosses a cuboid (local frame of the cuboid).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Passage {
    /// Local axis of the face the ray enters through (0 = x, 1 = y, 2 = z).
    pub entry_axis: usize,
    /// Distance along the ray to the exit \[m\].
    pub t_exit: f32,
    /// Local axis of the face the ray leaves through.
    pub exit_axis: usize,
    /// World-frame outward unit normal of the exit face.
    pub exit_normal: GVec,
}

impl Primitive {
    pub(crate) fn cuboid(
        half: [f32; 3],
        pose: GPose,
        class: Class,
        reflectivity: f32,
        instance: u16,
    ) -> Primitive {
        Primitive {
            shape: Shape::Cuboid(Cuboid::new(GVec::new(half[0], half[1], half[2]))),
            pose,
            class,
            reflectivity,
            instance,
            glazed: false,
        }
    }

    /// The same primitive as a glasshouse (see [`Primitive::glazed`]).
    pub(crate) fn with_windows(self) -> Primitive {
        debug_assert!(
            matches!(self.shape, Shape::Cuboid(_)),
            "only cuboids are glazed"
        );
        Primitive {
            glazed: true,
            ..self
        }
    }

    pub(crate) fn cylinder(
        half_height: f32,
        radius: f32,
        pose: GPose,
        class: Class,
        reflectivity: f32,
        instance: u16,
    ) -> Primitive {
        Primitive {
            shape: Shape::Cylinder(Cylinder::new(half_height, radius)),
            pose,
            class,
            reflectivity,
            instance,
            glazed: false,
        }
    }

    pub(crate) fn ball(
        radius: f32,
        center: GVec,
        class: Class,
        reflectivity: f32,
        instance: u16,
    ) -> Primitive {
        Primitive {
            shape: Shape::Ball(Ball::new(radius)),
            pose: GPose::from_translation(center),
            class,
            reflectivity,
            instance,
            glazed: false,
        }
    }

    /// World-frame bounding box.
    pub(crate) fn aabb(&self) -> Aabb {
        match &self.shape {
            Shape::Cuboid(c) => c.aabb(&self.pose),
            Shape::Cylinder(c) => c.aabb(&self.pose),
            Shape::Ball(b) => b.aabb(&self.pose),
        }
    }

    /// Distance along the (unit-direction) ray to the first hit, if closer than `max_toi`.
    #[inline]
    pub(crate) fn cast(&self, ray: &Ray, max_toi: f32) -> Option<f32> {
        match &self.shape {
            Shape::Cuboid(c) => c.cast_ray(&self.pose, ray, max_toi, true),
            Shape::Ball(b) => b.cast_ray(&self.pose, ray, max_toi, true),
            Shape::Cylinder(c) => {
                let local = ray.inverse_transform_by(&self.pose);
                cylinder_cast(c.half_height, c.radius, &local, max_toi).map(|(t, _)| t)
            }
        }
    }

    /// As [`Primitive::cast`], with the world-frame unit normal at the hit.
    pub(crate) fn cast_with_normal(&self, ray: &Ray, max_toi: f32) -> Option<(f32, GVec)> {
        match &self.shape {
            Shape::Cuboid(c) => c
                .cast_ray_and_get_normal(&self.pose, ray, max_toi, true)
                .map(|i| (i.time_of_impact, i.normal)),
            Shape::Ball(b) => b
                .cast_ray_and_get_normal(&self.pose, ray, max_toi, true)
                .map(|i| (i.time_of_impact, i.normal)),
            Shape::Cylinder(c) => {
                let local = ray.inverse_transform_by(&self.pose);
                cylinder_cast(c.half_height, c.radius, &local, max_toi)
                    .map(|(t, n)| (t, self.pose.rotation * n))
            }
        }
    }

    /// How the (unit-direction) ray crosses this cuboid: entry and exit faces and the exit
    /// distance; `None` for other shapes or when the ray misses the box.
    pub(crate) fn passage(&self, ray: &Ray) -> Option<Passage> {
        let Shape::Cuboid(c) = &self.shape else {
            return None;
        };
        let local = ray.inverse_transform_by(&self.pose);
        let (o, d, h) = (local.origin, local.dir, c.half_extents);
        let (mut t_in, mut t_out) = (f32::NEG_INFINITY, f32::INFINITY);
        let (mut entry_axis, mut exit_axis, mut exit_sign) = (0, 0, 1.0f32);
        for a in 0..3 {
            if d[a].abs() < 1e-12 {
                if o[a].abs() > h[a] {
                    return None;
                }
                continue;
            }
            let inv = 1.0 / d[a];
            let (t0, t1) = ((-h[a] - o[a]) * inv, (h[a] - o[a]) * inv);
            let (near, far) = (t0.min(t1), t0.max(t1));
            if near > t_in {
                t_in = near;
                entry_axis = a;
            }
            if far < t_out {
                t_out = far;
                exit_axis = a;
                exit_sign = d[a].signum();
            }
        }
        if t_in > t_out || t_out < 0.0 {
            return None;
        }
        let mut n = GVec::ZERO;
        n[exit_axis] = exit_sign;
        Some(Passage {
            entry_axis,
            t_exit: t_out,
            exit_axis,
            exit_normal: self.pose.rotation * n,
        })
    }

    /// Distance from `p` to the primitive's surface \[m\] (also from inside).
    pub(crate) fn surface_distance(&self, p: GVec) -> f32 {
        match &self.shape {
            // Non-solid distances are negative inside.
            Shape::Cuboid(c) => c.distance_to_point(&self.pose, p, false).abs(),
            Shape::Ball(b) => b.distance_to_point(&self.pose, p, false).abs(),
            Shape::Cylinder(c) => c.distance_to_point(&self.pose, p, false).abs(),
        }
    }
}

/// Closed-form ray cast on the solid cylinder `x² + z² ≤ r²`, `|y| ≤ h` (local frame): the
/// distance of the first hit not beyond `max_toi`, and the local outward normal. A ray that
/// starts inside hits at distance 0.
pub(crate) fn cylinder_cast(h: f32, r: f32, ray: &Ray, max_toi: f32) -> Option<(f32, GVec)> {
    let o = ray.origin;
    let d = ray.dir;
    let c = o.x * o.x + o.z * o.z - r * r;
    if c <= 0.0 && o.y.abs() <= h {
        return Some((0.0, GVec::Y));
    }
    let mut best: Option<(f32, GVec)> = None;
    // Lateral surface.
    let a = d.x * d.x + d.z * d.z;
    if a > 1e-12 {
        let b = o.x * d.x + o.z * d.z;
        let disc = b * b - a * c;
        if disc >= 0.0 && c > 0.0 {
            let t = (-b - disc.sqrt()) / a;
            if t >= 0.0 && t <= max_toi {
                let y = o.y + t * d.y;
                // A rim tolerance, so rays grazing the edge do not slip between side and cap.
                if y.abs() <= h + 1e-5 * (1.0 + h) {
                    let (x, z) = (o.x + t * d.x, o.z + t * d.z);
                    best = Some((t, GVec::new(x / r, 0.0, z / r)));
                }
            }
        }
    }
    // Caps: only the one facing the origin can be entered first.
    if d.y != 0.0 {
        let (y_cap, n) = if o.y > h && d.y < 0.0 {
            (h, GVec::Y)
        } else if o.y < -h && d.y > 0.0 {
            (-h, -GVec::Y)
        } else {
            (f32::NAN, GVec::ZERO)
        };
        if !y_cap.is_nan() {
            let t = (y_cap - o.y) / d.y;
            let (x, z) = (o.x + t * d.x, o.z + t * d.z);
            if t >= 0.0
                && t <= max_toi
                && x * x + z * z <= r * r * (1.0 + 1e-5)
                && best.is_none_or(|(bt, _)| t < bt)
            {
                best = Some((t, n));
            }
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cylinder_cast_agrees_with_parry_gjk() {
        let cyl = Cylinder::new(1.5, 0.4);
        let pose = GPose::new(GVec::new(2.0, 1.0, 0.5), GVec::new(0.3, -0.2, 0.9));
        let mut hits = 0;
        for k in 0..2000 {
            let a = k as f32 * 0.618;
            let b = k as f32 * 0.377;
            let origin = GVec::new(6.0 * a.cos(), 6.0 * a.sin(), 3.0 * b.sin());
            let target = GVec::new(2.0 + 0.6 * b.cos(), 1.0 + 0.7 * a.sin(), 0.5 + b.sin());
            let ray = Ray::new(origin, (target - origin).normalize());
            let local = ray.inverse_transform_by(&pose);
            let mine = cylinder_cast(1.5, 0.4, &local, 100.0);
            if let Some((t, _)) = mine {
                // Exactly on the surface (parry's iterative cast is only within ~1e-3).
                let q = local.point_at(t);
                let side = ((q.x * q.x + q.z * q.z).sqrt() - 0.4).abs();
                let cap = (q.y.abs() - 1.5).abs();
                assert!(side.min(cap) < 1e-4, "ray {k}: {q:?} off the surface");
            }
            let parry = cyl.cast_ray_and_get_normal(&pose, &ray, 100.0, true);
            match (mine, parry) {
                (Some((t, n)), Some(p)) => {
                    hits += 1;
                    assert!(
                        (t - p.time_of_impact).abs() < 5e-3,
                        "ray {k}: {t} vs {} ({ray:?})",
                        p.time_of_impact
                    );
                    let n = pose.rotation * n;
                    assert!(n.dot(p.normal) > 0.99, "ray {k}: {n:?} vs {:?}", p.normal);
                }
                (None, None) => {}
                (None, Some(p)) => {
                    // parry's iterative cast accepts rays grazing the rim within its tolerance.
                    let q = local.point_at(p.time_of_impact);
                    let radial = ((q.x * q.x + q.z * q.z).sqrt() - 0.4).abs();
                    let rim = (q.y.abs() - 1.5).abs();
                    assert!(radial < 2e-3 && rim < 2e-3, "ray {k}: missed {q:?}");
                }
                other => panic!("ray {k}: {other:?} local {local:?}"),
            }
        }
        assert!(hits > 200, "only {hits} hits: the test rays miss too often");
    }

    #[test]
    fn primitives_report_hits_normals_and_distances() {
        let p = Primitive::cuboid(
            [1.0, 2.0, 3.0],
            GPose::from_translation(GVec::new(10.0, 0.0, 0.0)),
            Class::Building,
            0.5,
            0,
        );
        let ray = Ray::new(GVec::ZERO, GVec::X);
        assert_eq!(p.cast(&ray, 100.0), Some(9.0));
        assert_eq!(p.cast(&ray, 8.0), None);
        let (t, n) = p.cast_with_normal(&ray, 100.0).unwrap();
        assert_eq!(t, 9.0);
        assert!((n - (-GVec::X)).length() < 1e-6);
        assert!((p.surface_distance(GVec::new(5.0, 0.0, 0.0)) - 4.0).abs() < 1e-6);
        assert!((p.surface_distance(GVec::new(10.0, 0.0, 0.0)) - 1.0).abs() < 1e-6);
        // A Z-up trunk: cylinder posed with +90° about X.
        let trunk = Primitive::cylinder(
            2.0,
            0.3,
            GPose::new(
                GVec::new(0.0, 5.0, 2.0),
                GVec::new(std::f32::consts::FRAC_PI_2, 0.0, 0.0),
            ),
            Class::Trunk,
            0.3,
            0,
        );
        let aabb = trunk.aabb();
        assert!((aabb.maxs.z - 4.0).abs() < 1e-5 && (aabb.mins.z - 0.0).abs() < 1e-5);
        let up = Ray::new(GVec::new(0.0, 0.0, 3.9), GVec::Y);
        let (t, n) = trunk.cast_with_normal(&up, 100.0).unwrap();
        assert!((t - 4.7).abs() < 1e-5 && (n + GVec::Y).length() < 1e-5);
        let over = Ray::new(GVec::new(0.0, 0.0, 4.1), GVec::Y);
        assert_eq!(trunk.cast(&over, 100.0), None);
        let ball = Primitive::ball(2.0, GVec::new(0.0, 0.0, 10.0), Class::Vegetation, 0.4, 0);
        assert_eq!(ball.cast(&Ray::new(GVec::ZERO, GVec::Z), 100.0), Some(8.0));
    }
}
