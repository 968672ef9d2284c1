//! Builders that turn one object (a car, a tree, a building, …) into primitives.
//!
//! Every builder takes the object's ground position and heading and reads the terrain, so
//! objects stand on sloped ground: vehicles pitch and roll with it, buildings and walls reach
//! below its lowest point, poles and trunks are sunk into it.

use std::f64::consts::FRAC_PI_2;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use parry3d::math::Vector as GVec;
use rand::RngExt;
use rand_chacha::ChaCha8Rng;

use crate::geom::{self, V2, to_parry};
use crate::label::Class;
use crate::shape::Primitive;
use crate::terrain::Terrain;

/// A car body made of a lower box, a cabin box (the glasshouse: windows around, the roof on
/// top) and four wheels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct CarBody {
    /// Overall length \[m\].
    pub length: f64,
    /// Overall width \[m\].
    pub width: f64,
    /// Height of the lower body's bottom above the ground \[m\].
    pub body_bottom: f64,
    /// Height of the lower body's top (the belt line) \[m\].
    pub body_top: f64,
    /// Cabin length \[m\].
    pub cabin_length: f64,
    /// Cabin centre ahead of the car's centre \[m\] (negative: towards the back).
    pub cabin_offset: f64,
    /// Roof height \[m\].
    pub cabin_top: f64,
    /// Cabin width \[m\].
    pub cabin_width: f64,
    /// Wheel radius \[m\].
    pub wheel_radius: f64,
}

/// The body shapes parked and moving cars are drawn from: sedan, hatchback, SUV, van.
pub(crate) const CAR_BODIES: [CarBody; 4] = [
    CarBody {
        length: 4.6,
        width: 1.8,
        body_bottom: 0.30,
        body_top: 0.95,
        cabin_length: 2.5,
        cabin_offset: -0.25,
        cabin_top: 1.45,
        cabin_width: 1.6,
        wheel_radius: 0.32,
    },
    CarBody {
        length: 4.1,
        width: 1.75,
        body_bottom: 0.30,
        body_top: 0.95,
        cabin_length: 2.3,
        cabin_offset: -0.40,
        cabin_top: 1.50,
        cabin_width: 1.55,
        wheel_radius: 0.31,
    },
    CarBody {
        length: 4.7,
        width: 1.9,
        body_bottom: 0.40,
        body_top: 1.10,
        cabin_length: 2.9,
        cabin_offset: -0.30,
        cabin_top: 1.75,
        cabin_width: 1.7,
        wheel_radius: 0.36,
    },
    CarBody {
        length: 5.0,
        width: 2.0,
        body_bottom: 0.35,
        body_top: 1.05,
        cabin_length: 3.9,
        cabin_offset: -0.45,
        cabin_top: 2.15,
        cabin_width: 1.9,
        wheel_radius: 0.34,
    },
];

impl CarBody {
    /// A random body: one of [`CAR_BODIES`], scaled by ±5 %.
    pub(crate) fn random(rng: &mut ChaCha8Rng) -> CarBody {
        let base = CAR_BODIES[rng.random_range(0..CAR_BODIES.len())];
        let s = rng.random_range(0.95..=1.05);
        let h = rng.random_range(0.96..=1.04);
        CarBody {
            length: base.length * s,
            width: base.width * (0.5 + 0.5 * s),
            body_bottom: base.body_bottom,
            body_top: base.body_top * h,
            cabin_length: base.cabin_length * s,
            cabin_offset: base.cabin_offset * s,
            cabin_top: base.cabin_top * h,
            cabin_width: base.cabin_width * (0.5 + 0.5 * s),
            wheel_radius: base.wheel_radius,
        }
    }

    /// The car's primitives in its own frame (x forward, y left, z up, origin on the ground
    /// under the centre), composed with `world_from_car`.
    pub(crate) fn primitives(
        &self,
        world_from_car: &Isometry3<f64>,
        class: Class,
        paint: f32,
        instance: u16,
        out: &mut Vec<Primitive>,
    ) {
        let at =
            |x: f64, y: f64, z: f64| to_parry(&(world_from_car * Isometry3::translation(x, y, z)));
        let bh = 0.5 * (self.body_top - self.body_bottom);
        out.push(Primitive::cuboid(
            [
                (0.5 * self.length) as f32,
                (0.5 * self.width) as f32,
                bh as f32,
            ],
            at(0.0, 0.0, self.body_bottom + bh),
            class,
            paint,
            instance,
        ));
        let ch = 0.5 * (self.cabin_top - self.body_top);
        out.push(
            Primitive::cuboid(
                [
                    (0.5 * self.cabin_length) as f32,
                    (0.5 * self.cabin_width) as f32,
                    ch as f32,
                ],
                at(self.cabin_offset, 0.0, self.body_top + ch),
                class,
                // The roof; the windows around it are glass (`crate::world` casts through them).
                paint,
                instance,
            )
            .with_windows(),
        );
        let wx = 0.5 * self.length - 0.85;
        let wy = 0.5 * self.width - 0.12;
        for (sx, sy) in [(1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)] {
            // parry cylinders are Y-up: in the car frame Y is the axle, so no rotation.
            out.push(Primitive::cylinder(
                0.11,
                self.wheel_radius as f32,
                at(sx * wx, sy * wy, self.wheel_radius),
                class,
                0.05,
                instance,
            ));
        }
    }
}

/// The pose of a vehicle standing at `(x, y)` with heading `yaw` \[rad\]: on the ground, pitched
/// and rolled by the heights under its four wheels (`wheelbase` × `track` apart) \[m\].
pub(crate) fn vehicle_pose(
    terrain: &Terrain,
    x: f64,
    y: f64,
    yaw: f64,
    wheelbase: f64,
    track: f64,
) -> Isometry3<f64> {
    let (c, s) = (yaw.cos(), yaw.sin());
    let h = |dx: f64, dy: f64| terrain.height_at(x + c * dx - s * dy, y + s * dx + c * dy);
    let (fl, fr) = (
        h(0.5 * wheelbase, 0.5 * track),
        h(0.5 * wheelbase, -0.5 * track),
    );
    let (rl, rr) = (
        h(-0.5 * wheelbase, 0.5 * track),
        h(-0.5 * wheelbase, -0.5 * track),
    );
    let z = 0.25 * (fl + fr + rl + rr);
    let pitch = (0.5 * (rl + rr - fl - fr)).atan2(wheelbase);
    let roll = (0.5 * (fl + rl - fr - rr)).atan2(track);
    geom::pose_ypr([x, y, z], yaw, pitch, roll)
}

/// Pose of a box standing on the ground along the segment `p0`–`p1`: its local x runs along
/// the segment, it is pitched with the ground between the ends, and its bottom is `depth`
/// metres below the lower end. Returns the pose of the box's centre, its half extents and
/// the ground heights at both ends.
fn ground_box(
    terrain: &Terrain,
    p0: V2,
    p1: V2,
    half_width: f64,
    height: f64,
    depth: f64,
) -> (Isometry3<f64>, [f32; 3]) {
    let d = geom::sub(p1, p0);
    let len = geom::norm(d).max(1e-3);
    let yaw = d[1].atan2(d[0]);
    let h0 = terrain.height_at(p0[0], p0[1]);
    let h1 = terrain.height_at(p1[0], p1[1]);
    let pitch = -(h1 - h0).atan2(len);
    let mid = geom::lerp(p0, p1, 0.5);
    let z_mid = 0.5 * (h0 + h1);
    let half_h = 0.5 * (height + depth);
    let pose = geom::pose_ypr([mid[0], mid[1], z_mid - depth + half_h], yaw, pitch, 0.0);
    let half_len = 0.5 * (len * len + (h1 - h0) * (h1 - h0)).sqrt();
    (pose, [half_len as f32, half_width as f32, half_h as f32])
}

/// A slab of sidewalk (kerb included) centred on `p0`–`p1`, `width` wide, its top `kerb`
/// above the ground along that centre line; its side facing the road is the kerb.
pub(crate) fn sidewalk_piece(
    terrain: &Terrain,
    p0: V2,
    p1: V2,
    width: f64,
    kerb: f64,
    reflectivity: f32,
    out: &mut Vec<Primitive>,
) {
    let (pose, half) = ground_box(terrain, p0, p1, 0.5 * width, kerb, 0.4);
    out.push(Primitive::cuboid(
        half,
        to_parry(&pose),
        Class::Sidewalk,
        reflectivity,
        0,
    ));
}

/// A wall or hedge: one box along `p0`–`p1`.
pub(crate) fn wall(
    terrain: &Terrain,
    p0: V2,
    p1: V2,
    thickness: f64,
    height: f64,
    class: Class,
    reflectivity: f32,
    out: &mut Vec<Primitive>,
) {
    let (pose, half) = ground_box(terrain, p0, p1, 0.5 * thickness, height, 0.3);
    out.push(Primitive::cuboid(
        half,
        to_parry(&pose),
        class,
        reflectivity,
        0,
    ));
}

/// A fence along `p0`–`p1`: posts every 2.4 m and two rails.
pub(crate) fn fence(
    terrain: &Terrain,
    p0: V2,
    p1: V2,
    height: f64,
    reflectivity: f32,
    out: &mut Vec<Primitive>,
) {
    let len = geom::norm(geom::sub(p1, p0));
    let n = (len / 2.4).ceil().max(1.0) as usize;
    for k in 0..=n {
        let p = geom::lerp(p0, p1, k as f64 / n as f64);
        let g = terrain.height_at(p[0], p[1]);
        let yaw = (p1[1] - p0[1]).atan2(p1[0] - p0[0]);
        let pose = geom::pose_ypr([p[0], p[1], g - 0.3 + 0.5 * (height + 0.3)], yaw, 0.0, 0.0);
        out.push(Primitive::cuboid(
            [0.04, 0.04, (0.5 * (height + 0.3)) as f32],
            to_parry(&pose),
            Class::Fence,
            reflectivity,
            0,
        ));
    }
    for frac in [0.3, 0.9] {
        let (pose, half) = ground_box(terrain, p0, p1, 0.025, 0.08, 0.0);
        let lift = Isometry3::translation(0.0, 0.0, frac * height - 0.04);
        out.push(Primitive::cuboid(
            half,
            to_parry(&(lift * pose)),
            Class::Fence,
            reflectivity,
            0,
        ));
    }
}

/// A tree at `(x, y)`: a trunk up to the crown's centre and one or two spherical crowns.
pub(crate) fn tree(
    terrain: &Terrain,
    p: V2,
    crown_radius: f64,
    rng: &mut ChaCha8Rng,
    out: &mut Vec<Primitive>,
) {
    let g = terrain.height_at(p[0], p[1]);
    let clear = rng.random_range(1.0..=3.0);
    let trunk_r = (0.06 * crown_radius + rng.random_range(0.04..=0.12)).min(0.35);
    let center_z = g + clear + crown_radius;
    let trunk_len = center_z - g + 0.3;
    let trunk_pose = geom::pose_ypr([p[0], p[1], g - 0.3 + 0.5 * trunk_len], 0.0, 0.0, FRAC_PI_2);
    out.push(Primitive::cylinder(
        (0.5 * trunk_len) as f32,
        trunk_r as f32,
        to_parry(&trunk_pose),
        Class::Trunk,
        rng.random_range(0.28f32..=0.4),
        0,
    ));
    let leaf = rng.random_range(0.32f32..=0.48);
    out.push(Primitive::ball(
        crown_radius as f32,
        GVec::new(p[0] as f32, p[1] as f32, center_z as f32),
        Class::Vegetation,
        leaf,
        0,
    ));
    if rng.random::<f64>() < 0.5 {
        let a = rng.random_range(0.0..std::f64::consts::TAU);
        let r2 = 0.7 * crown_radius;
        let c = [
            p[0] + 0.6 * crown_radius * a.cos(),
            p[1] + 0.6 * crown_radius * a.sin(),
            center_z + 0.35 * crown_radius,
        ];
        out.push(Primitive::ball(
            r2 as f32,
            GVec::new(c[0] as f32, c[1] as f32, c[2] as f32),
            Class::Vegetation,
            leaf,
            0,
        ));
    }
}

/// A bush at `p`: one or two balls of about `radius` sitting on the ground.
pub(crate) fn bush(
    terrain: &Terrain,
    p: V2,
    radius: f64,
    rng: &mut ChaCha8Rng,
    out: &mut Vec<Primitive>,
) {
    let g = terrain.height_at(p[0], p[1]);
    let leaf = rng.random_range(0.3f32..=0.46);
    out.push(Primitive::ball(
        radius as f32,
        GVec::new(p[0] as f32, p[1] as f32, (g + 0.55 * radius) as f32),
        Class::Vegetation,
        leaf,
        0,
    ));
    if rng.random::<f64>() < 0.5 {
        let a = rng.random_range(0.0..std::f64::consts::TAU);
        let r2 = rng.random_range(0.6..=0.9) * radius;
        let c = [p[0] + 0.7 * radius * a.cos(), p[1] + 0.7 * radius * a.sin()];
        out.push(Primitive::ball(
            r2 as f32,
            GVec::new(c[0] as f32, c[1] as f32, (g + 0.5 * r2) as f32),
            Class::Vegetation,
            leaf,
            0,
        ));
    }
}

/// A vertical pole of `radius` and `height` standing at `p`.
fn pole(terrain: &Terrain, p: V2, radius: f64, height: f64, out: &mut Vec<Primitive>) -> f64 {
    let g = terrain.height_at(p[0], p[1]);
    let len = height + 0.3;
    let pose = geom::pose_ypr([p[0], p[1], g - 0.3 + 0.5 * len], 0.0, 0.0, FRAC_PI_2);
    out.push(Primitive::cylinder(
        (0.5 * len) as f32,
        radius as f32,
        to_parry(&pose),
        Class::Pole,
        0.3,
        0,
    ));
    g
}

/// A street light at `p` whose arm reaches over the road in direction `towards_road`.
pub(crate) fn street_light(
    terrain: &Terrain,
    p: V2,
    towards_road: V2,
    height: f64,
    out: &mut Vec<Primitive>,
) {
    let g = pole(terrain, p, 0.09, height, out);
    let yaw = towards_road[1].atan2(towards_road[0]);
    let arm = geom::add(p, geom::scale(towards_road, 0.7));
    let pose = geom::pose_ypr([arm[0], arm[1], g + height - 0.05], yaw, 0.0, 0.0);
    out.push(Primitive::cuboid(
        [0.75, 0.05, 0.05],
        to_parry(&pose),
        Class::Pole,
        0.3,
        0,
    ));
    let head = geom::add(p, geom::scale(towards_road, 1.35));
    let pose = geom::pose_ypr([head[0], head[1], g + height - 0.15], yaw, 0.0, 0.0);
    out.push(Primitive::cuboid(
        [0.3, 0.14, 0.08],
        to_parry(&pose),
        Class::Pole,
        0.45,
        0,
    ));
}

/// A traffic sign at `p`: a post and a plate facing along `facing`.
pub(crate) fn traffic_sign(terrain: &Terrain, p: V2, facing: V2, out: &mut Vec<Primitive>) {
    let g = pole(terrain, p, 0.035, 2.3, out);
    let yaw = facing[1].atan2(facing[0]);
    let pose = geom::pose_ypr([p[0], p[1], g + 2.05], yaw, 0.0, 0.0);
    out.push(Primitive::cuboid(
        [0.02, 0.32, 0.32],
        to_parry(&pose),
        Class::TrafficSign,
        0.85,
        0,
    ));
}

/// A building shape: a main block, an optional front wing, an optional gable roof and an
/// optional set-back top storey.
#[derive(Debug, Clone, Copy)]
pub(crate) struct BuildingShape {
    /// Width along the street \[m\].
    pub width: f64,
    /// Depth perpendicular to the street \[m\].
    pub depth: f64,
    /// Wall height \[m\].
    pub height: f64,
    /// Front wing: (width fraction, depth \[m\], height fraction, +1 / −1 for the end).
    pub wing: Option<(f64, f64, f64, f64)>,
    /// Gable roof along the street.
    pub gable: bool,
    /// Set-back top storey height \[m\].
    pub top: Option<f64>,
}

/// Builds `shape` with its front centre at `front` and its depth running along `inward`
/// (away from the street).
pub(crate) fn building(
    terrain: &Terrain,
    front: V2,
    inward: V2,
    shape: &BuildingShape,
    reflectivity: f32,
    out: &mut Vec<Primitive>,
) {
    let along = [inward[1], -inward[0]];
    let yaw = along[1].atan2(along[0]);
    let center = geom::add(front, geom::scale(inward, 0.5 * shape.depth));
    // Ground range under the footprint.
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for (a, b) in [(-0.5, 0.0), (0.5, 0.0), (-0.5, 1.0), (0.5, 1.0), (0.0, 0.5)] {
        let q = geom::add(
            geom::add(front, geom::scale(along, a * shape.width)),
            geom::scale(inward, b * shape.depth),
        );
        let g = terrain.height_at(q[0], q[1]);
        lo = lo.min(g);
        hi = hi.max(g);
    }
    let bottom = lo - 0.5;
    let top = hi + shape.height;
    let block = |c: V2, w: f64, d: f64, z0: f64, z1: f64, out: &mut Vec<Primitive>| {
        let pose = geom::pose_ypr([c[0], c[1], 0.5 * (z0 + z1)], yaw, 0.0, 0.0);
        out.push(Primitive::cuboid(
            [(0.5 * w) as f32, (0.5 * d) as f32, (0.5 * (z1 - z0)) as f32],
            to_parry(&pose),
            Class::Building,
            reflectivity,
            0,
        ));
    };
    block(center, shape.width, shape.depth, bottom, top, out);
    if let Some((wf, wd, hf, end)) = shape.wing {
        let w = wf * shape.width;
        let c = geom::add(
            geom::add(front, geom::scale(along, end * 0.5 * (shape.width - w))),
            geom::scale(inward, -0.5 * wd + 0.05),
        );
        block(c, w, wd + 0.1, bottom, hi + hf * shape.height, out);
    }
    if shape.gable {
        // A square beam turned 45° about the street direction: its upper half is the roof.
        let side = shape.depth / std::f64::consts::SQRT_2;
        let rot = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw)
            * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::FRAC_PI_4);
        let pose = Isometry3::from_parts(Translation3::new(center[0], center[1], top), rot);
        out.push(Primitive::cuboid(
            [
                (0.5 * shape.width + 0.2) as f32,
                (0.5 * side) as f32,
                (0.5 * side) as f32,
            ],
            to_parry(&pose),
            Class::Building,
            reflectivity * 0.8,
            0,
        ));
    } else if let Some(th) = shape.top {
        block(
            center,
            0.7 * shape.width,
            0.7 * shape.depth,
            top - 0.1,
            top + th,
            out,
        );
    }
}
