//! What a ray meets in the town: the scene of primitives behind a parry3d BVH, the
//! per-origin sector view that answers a frame's rays faster, car windows a ray may pass
//! through, and the moving scene rebuilt every frame.
//!
//! The scene is a parry3d [`Bvh`] over the objects' primitives (cuboids, cylinders, balls:
//! about 10–25 thousand leaves for the default 6 × 6 blocks); the terrain heightfield is cast
//! by [`crate::world::World`] beside it, first for steep rays so that its hit bounds the BVH
//! traversal. Everything here is independent of how the town was generated
//! ([`crate::world`]): a scene is built from any list of primitives grouped into objects.

use parry3d::bounding_volume::{Aabb, BoundingVolume};
use parry3d::math::Vector as GVec;
use parry3d::partitioning::{Bvh, BvhBuildStrategy};
use parry3d::query::Ray;
use rayon::prelude::*;
use std::sync::OnceLock;

use crate::label::Class;
use crate::sectors::{SECTORS, for_each_sector, sector_span};
use crate::shape::Primitive;
use crate::terrain::Horizon;

/// Diffuse reflectivity of a car window that returns a ray \[1\].
const WINDOW_REFLECTIVITY: f32 = 0.08;
/// Diffuse reflectivity of a car's interior seen through its windows \[1\].
const INTERIOR_REFLECTIVITY: f32 = 0.1;
/// Step past a window a ray has left through, before casting on \[m\].
const PANE_STEP: f32 = 1e-3;

/// Window panes a ray can pass through (the draws [`Panes`] holds).
pub(crate) const PANES: usize = 2;

/// Whether a ray passes through the car windows it meets: one uniform draw per pane, in the
/// order the ray meets them, each letting it through with probability `transmission`. Once
/// the draws are used up, further panes return the ray.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Panes {
    u: [f64; PANES],
    next: usize,
    transmission: f64,
}

impl Panes {
    /// Panes decided by the uniforms `u` in [0, 1).
    pub(crate) fn new(u: [f64; PANES], transmission: f64) -> Panes {
        Panes {
            u,
            next: 0,
            transmission,
        }
    }

    /// Windows that return every ray.
    pub(crate) fn opaque() -> Panes {
        Panes::new([1.0; PANES], 0.0)
    }

    /// Whether the next pane lets the ray through.
    fn pass(&mut self) -> bool {
        let Some(&u) = self.u.get(self.next) else {
            return false;
        };
        self.next += 1;
        u < self.transmission
    }
}

/// What a ray hit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    /// Distance along the ray \[m\].
    pub distance: f32,
    /// Unit surface normal, world frame.
    pub normal: [f32; 3],
    /// Semantic class.
    pub class: Class,
    /// Diffuse reflectivity of the surface \[1\].
    pub reflectivity: f32,
    /// Instance id (0 for stuff classes).
    pub instance: u16,
}

/// Primitives grouped into objects (each a contiguous run of primitives), with a parry3d
/// BVH whose leaves are the objects. One leaf per object rather than per primitive keeps the
/// tree shallow: a car's six primitives or a tree's trunk and crowns share one box.
#[derive(Debug)]
pub(crate) struct Scene {
    pub(crate) prims: Vec<Primitive>,
    /// World-frame box of every primitive.
    prim_aabbs: Vec<Aabb>,
    /// `[first, end)` primitive ranges.
    pub(crate) objects: Vec<[u32; 2]>,
    pub(crate) bvh: Bvh,
}

impl Scene {
    pub(crate) fn new(prims: Vec<Primitive>, objects: Vec<[u32; 2]>) -> Scene {
        let prim_aabbs: Vec<Aabb> = prims.iter().map(Primitive::aabb).collect();
        let aabbs: Vec<Aabb> = objects
            .iter()
            .map(|&[a, b]| {
                prim_aabbs[a as usize..b as usize]
                    .iter()
                    .copied()
                    .reduce(|x, y| x.merged(&y))
                    .expect("objects are not empty")
            })
            .collect();
        Scene {
            bvh: Bvh::from_leaves(BvhBuildStrategy::Binned, &aabbs),
            prims,
            prim_aabbs,
            objects,
        }
    }

    pub(crate) fn object(&self, leaf: u32) -> &[Primitive] {
        let [a, b] = self.objects[leaf as usize];
        &self.prims[a as usize..b as usize]
    }

    /// The nearest primitive the ray meets within `bound`: distance and primitive index.
    pub(crate) fn first(&self, ray: &Ray, bound: f32) -> Option<(f32, u32)> {
        if self.objects.is_empty() {
            return None;
        }
        let (leaf, _) = self.bvh.cast_ray(ray, bound, |leaf, best| {
            let mut found = None;
            let mut limit = best;
            for p in self.object(leaf) {
                if let Some(t) = p.cast(ray, limit)
                    && (t < limit || found.is_none())
                {
                    limit = t;
                    found = Some(t);
                }
            }
            found
        })?;
        let [a, b] = self.objects[leaf as usize];
        let mut best: Option<(f32, u32)> = None;
        for k in a..b {
            let limit = best.map_or(bound, |b| b.0);
            if let Some(t) = self.prims[k as usize].cast(ray, limit)
                && best.is_none_or(|b| t < b.0)
            {
                best = Some((t, k));
            }
        }
        best
    }

    /// The first surface along `ray` within `bound`, where `first` finds the nearest
    /// primitive along a ray within a bound ([`Scene::first`] or [`Scene::first_in`]).
    ///
    /// A ray that meets a car's window goes on if `panes` lets it ([`Panes`]): inside the
    /// glasshouse it leaves through the far window (a second pane) and continues beyond, or
    /// comes down on the interior (seats, dashboard: the top of the lower body) or up against
    /// the roof. A pane that does not let it through returns the ray.
    pub(crate) fn trace(
        &self,
        first: impl Fn(&Ray, f32) -> Option<(f32, u32)>,
        ray: &Ray,
        bound: f32,
        panes: &mut Panes,
    ) -> Option<Hit> {
        let mut t0 = 0.0f32;
        let mut r = *ray;
        loop {
            let (_, k) = first(&r, bound - t0)?;
            let p = &self.prims[k as usize];
            let (t, n) = p.cast_with_normal(&r, bound - t0)?;
            let hit = |t: f32, n: GVec, reflectivity: f32| Hit {
                distance: t0 + t,
                normal: n.into(),
                class: p.class,
                reflectivity,
                instance: p.instance,
            };
            if !p.glazed {
                return Some(hit(t, n, p.reflectivity));
            }
            // The roof (the top face) or a ray that misses the box: opaque.
            let Some(pass) = p.passage(&r).filter(|q| q.entry_axis != 2) else {
                return Some(hit(t, n, p.reflectivity));
            };
            if !panes.pass() {
                return Some(hit(t, n, WINDOW_REFLECTIVITY));
            }
            let back = -pass.exit_normal;
            if pass.exit_axis == 2 {
                let reflectivity = if pass.exit_normal.z < 0.0 {
                    INTERIOR_REFLECTIVITY
                } else {
                    p.reflectivity
                };
                return (t0 + pass.t_exit <= bound).then(|| hit(pass.t_exit, back, reflectivity));
            }
            if !panes.pass() {
                return (t0 + pass.t_exit <= bound)
                    .then(|| hit(pass.t_exit, back, WINDOW_REFLECTIVITY));
            }
            t0 += pass.t_exit + PANE_STEP;
            if t0 >= bound {
                return None;
            }
            r = Ray::new(ray.origin + ray.dir * t0, ray.dir);
        }
    }
}

/// The scene as seen from one point: the primitives within range, split into azimuth
/// sectors around the point ([`crate::sectors`]), plus the terrain's horizon from there.
///
/// A ray meets only what its sector lists, a few dozen primitives instead of the town's. Each
/// sector keeps its primitives' boxes as flat arrays ([`SectorList`]), which a ray tests all
/// at once; the parry BVH over the same boxes, which answers the rays the flat test cannot
/// decide, is built the first time such a ray comes ([`Scene::first_in`]).
#[derive(Debug)]
pub(crate) struct View {
    origin: [f32; 3],
    sectors: Vec<SectorList>,
    pub(crate) horizon: Horizon,
}

/// Boxes per [`Chunk`].
const LANES: usize = 8;
/// Coordinate of the padding boxes of the last chunk: a point so far away that no ray within
/// range reaches it.
const FAR_AWAY: f32 = 1e30;

/// Factor on the gaps a ray's bound is compared with ([`SectorList`]): it covers direction
/// components up to 1 + 1e-6 and the rounding of the product.
const GAP_SHRINK: f32 = 0.99999;

/// Margin past the best hit at which the flat test of a ray from the view's origin stops
/// looking at farther chunks ([`Scene::first_flat`]) \[m\]: hundreds of times the distance by
/// which a computed hit point can lie off its primitive's box at town coordinates (about
/// 1e-4 m within a few kilometres of the origin).
const STOP_MARGIN: f32 = 0.05;

/// [`LANES`] primitive boxes as structure-of-arrays, for testing a ray against all of them
/// at once.
#[derive(Debug, Clone, Copy)]
struct Chunk {
    mins: [[f32; LANES]; 3],
    maxs: [[f32; LANES]; 3],
    /// The smallest [`SectorList`] gap of the chunk's boxes.
    gap: f32,
    /// Each lane's gap (shrunk like `gap`; [`FAR_AWAY`] for padding), ascending.
    lane_gaps: [f32; LANES],
}

/// The primitives of one sector: their ids in ascending order with the parry BVH over their
/// boxes in that order (built on first use), and the same primitives sorted by their gap
/// from the view's origin, with their boxes in [`Chunk`]s (the last one padded with boxes at
/// [`FAR_AWAY`]).
///
/// The gap of a box is the larger of its horizontal axis gaps from the origin `o`:
/// `mins_a − o_a` when positive, `o_a − maxs_a` when positive, else 0, for `a` in x, y (in
/// `f32`). parry's slab test of a ray from `o` that enters the box gives an entry distance
/// of at least the gap: along an axis where the box lies ahead of `o`, the slab entry is that
/// same difference times `|1 / d_a| ≥ 1`, rounded (monotone), and the entry is the largest
/// slab entry. So a ray from `o` with bound `b` need not look at boxes with a gap ≥ `b`
/// (times [`GAP_SHRINK`], for unit directions whose components round above 1).
#[derive(Debug)]
struct SectorList {
    prims: Vec<u32>,
    bvh: OnceLock<Bvh>,
    by_gap: Vec<u32>,
    chunks: Vec<Chunk>,
}

impl SectorList {
    fn new(prims: Vec<u32>, prim_aabbs: &[Aabb], origin: [f32; 3]) -> SectorList {
        let gap = |p: u32| {
            let bb = &prim_aabbs[p as usize];
            let mut g = 0f32;
            for a in 0..2 {
                g = g.max(bb.mins[a] - origin[a]).max(origin[a] - bb.maxs[a]);
            }
            g
        };
        let mut by_gap: Vec<(f32, u32)> = prims.iter().map(|&p| (gap(p), p)).collect();
        by_gap.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        let chunks = by_gap
            .chunks(LANES)
            .map(|part| {
                let mut c = Chunk {
                    mins: [[FAR_AWAY; LANES]; 3],
                    maxs: [[FAR_AWAY; LANES]; 3],
                    // Shrunk a little: a direction component may exceed 1 by a rounding.
                    gap: part[0].0 * GAP_SHRINK,
                    lane_gaps: [FAR_AWAY; LANES],
                };
                for (l, &(g, p)) in part.iter().enumerate() {
                    c.lane_gaps[l] = g * GAP_SHRINK;
                    let bb = &prim_aabbs[p as usize];
                    for a in 0..3 {
                        c.mins[a][l] = bb.mins[a];
                        c.maxs[a][l] = bb.maxs[a];
                    }
                }
                c
            })
            .collect();
        SectorList {
            prims,
            bvh: OnceLock::new(),
            by_gap: by_gap.into_iter().map(|(_, p)| p).collect(),
            chunks,
        }
    }

    fn bvh(&self, prim_aabbs: &[Aabb]) -> &Bvh {
        self.bvh.get_or_init(|| {
            let aabbs: Vec<Aabb> = self.prims.iter().map(|&p| prim_aabbs[p as usize]).collect();
            Bvh::from_leaves(BvhBuildStrategy::Binned, &aabbs)
        })
    }
}

/// What the flat test of a sector found for a ray ([`Scene::first_flat`]).
#[derive(Debug, Clone, Copy, PartialEq)]
enum Flat {
    /// The BVH walk finds this hit (distance, primitive).
    Hit(f32, u32),
    /// The BVH walk finds nothing.
    Miss,
    /// A near-tie the flat test does not settle: ask the BVH.
    Undecided,
}

/// parry's inverse ray direction for its SIMD box test (`SimdInvRay`): `1 / d`, with
/// components below `f32::EPSILON` in magnitude replaced by `±1 / f32::EPSILON`.
fn inverse_direction(dir: GVec) -> [f32; 3] {
    [dir.x, dir.y, dir.z].map(|r| {
        if r.abs() < f32::EPSILON {
            r.signum() / f32::EPSILON
        } else {
            1.0 / r
        }
    })
}

impl Scene {
    /// The primitives within `range` of `origin`, sorted into azimuth sectors.
    pub(crate) fn view(&self, origin: [f32; 3], range: f32) -> View {
        let o = GVec::from(origin);
        let query = Aabb::new(
            o - GVec::new(range, range, range + 1e4),
            o + GVec::new(range, range, range + 1e4),
        );
        let mut per_sector: Vec<Vec<u32>> = vec![Vec::new(); SECTORS];
        let mut candidates: Vec<u32> = self
            .bvh
            .intersect_aabb(&query)
            .flat_map(|leaf| {
                let [a, b] = self.objects[leaf as usize];
                a..b
            })
            .collect();
        candidates.sort_unstable();
        // Spans in parallel, listed in primitive order.
        let spans: Vec<Option<Option<(i64, i64)>>> = candidates
            .par_iter()
            .with_min_len(256)
            .map(|&p| {
                let bb = &self.prim_aabbs[p as usize];
                let (x0, x1) = (bb.mins.x - o.x, bb.maxs.x - o.x);
                let (y0, y1) = (bb.mins.y - o.y, bb.maxs.y - o.y);
                // Nearest point of the footprint: beyond range, the primitive cannot be hit.
                let nx = 0f32.clamp(x0, x1);
                let ny = 0f32.clamp(y0, y1);
                if nx * nx + ny * ny > range * range {
                    return None;
                }
                let radius = 0.5 * (x1 - x0).hypot(y1 - y0);
                Some(sector_span(0.5 * (x0 + x1), 0.5 * (y0 + y1), radius))
            })
            .collect();
        for (&p, span) in candidates.iter().zip(spans) {
            if let Some(span) = span {
                for_each_sector(span, |k| per_sector[k].push(p));
            }
        }
        let sectors = per_sector
            .into_par_iter()
            .map(|prims| SectorList::new(prims, &self.prim_aabbs, origin))
            .collect();
        View {
            origin,
            sectors,
            horizon: Horizon::default(),
        }
    }

    /// [`Scene::first`] for a ray from the view's origin (or from a point further along such
    /// a ray) in azimuth sector `sector`: exactly what the sector's parry BVH walk
    /// (`Bvh::cast_ray` over the sector's boxes, each leaf cast with [`Primitive::cast`])
    /// returns, ties included. The flat test ([`Scene::first_flat`]) settles almost every
    /// ray; the others walk the BVH.
    pub(crate) fn first_in(
        &self,
        view: &View,
        sector: usize,
        ray: &Ray,
        bound: f32,
    ) -> Option<(f32, u32)> {
        debug_assert!({
            // The ray lies on a ray from the view's origin: its 2-D cross product with the
            // offset from the origin vanishes.
            let (dx, dy) = (ray.origin.x - view.origin[0], ray.origin.y - view.origin[1]);
            (dx * ray.dir.y - dy * ray.dir.x).abs() < 1e-2
        });
        let list = &view.sectors[sector];
        let from_origin = [ray.origin.x, ray.origin.y, ray.origin.z] == view.origin;
        match self.first_flat(list, ray, bound, from_origin) {
            Flat::Hit(t, p) => Some((t, p)),
            Flat::Miss => None,
            Flat::Undecided => self.first_walk(list, ray, bound),
        }
    }

    /// The sector's parry BVH walk (the reference [`Scene::first_in`] must agree with).
    fn first_walk(&self, list: &SectorList, ray: &Ray, bound: f32) -> Option<(f32, u32)> {
        if list.prims.is_empty() {
            return None;
        }
        let prims = &list.prims;
        let (leaf, t) = list
            .bvh(&self.prim_aabbs)
            .cast_ray(ray, bound, |leaf, best| {
                self.prims[prims[leaf as usize] as usize].cast(ray, best)
            })?;
        Some((t, prims[leaf as usize]))
    }

    /// The flat test: parry's SIMD slab test (`BvhNode::cast_inv_ray_simd`, the same
    /// operations, so the same entry distance `s`) on every box of the sector, then the exact
    /// cast of every primitive whose box the ray enters before `bound`. With `m` the nearest
    /// of those hits (primitive `q`, box entry `s_q`) and `m₂` the nearest hit of any other
    /// primitive (`bound` when none is nearer), the walk returns `(m, q)` whenever
    /// `m < m₂`, `s_q < m₂` and `m < bound`:
    ///
    /// * a node's box contains its children's boxes, and the rounded slab operations are
    ///   monotone, so no ancestor of `q` scores more than `s_q`;
    /// * the walk's bound starts at `bound` and only drops to hits it accepts, each the exact
    ///   cast of a primitive whose box scored below `bound`, i.e. one tested here, so it never
    ///   drops to `s_q` or below before `q` is reached: `q` is tested;
    /// * a primitive's cast distance does not depend on the limit it is given (parry's box and
    ///   ball casts and [`crate::shape::cylinder_cast`] only filter by it), so `q`'s test gives `m`,
    ///   below the bound then; afterwards nothing at `m₂ > m` or beyond replaces it.
    ///
    /// With no hit before `bound` the walk finds none either. Otherwise (a tie): undecided.
    ///
    /// A ray from the origin stops at the first chunk whose gap reaches
    /// `max(m, s_q) + STOP_MARGIN` for the current best: every box of that chunk and the later
    /// ones lies at least that gap away horizontally. A primitive's computed hit distance `t`
    /// puts the point `o + t·d` on its surface up to the rounding of the cast (a slab,
    /// quadratic or cap solve in the primitive's frame: at grazing incidence `t` itself may be
    /// off by centimetres, but only along the surface, so the point stays within a few ULPs
    /// of the town's coordinates, about 1e-4 m, of the primitive), hence of its box; and
    /// `t ≥` the point's horizontal distance from `o`. So every hit of the skipped primitives
    /// lies beyond `max(m, s_q)`: it could only have raised `m₂` above a value that already
    /// exceeds `m` and `s_q`, which changes neither the hit nor the verdict. Within a chunk,
    /// the test stops in the same way at the first lane whose own gap reaches that bound (the
    /// lanes are in gap order too). (Rays that start
    /// past a window are not from the origin and look at every chunk.)
    fn first_flat(&self, list: &SectorList, ray: &Ray, bound: f32, from_origin: bool) -> Flat {
        let inv = inverse_direction(ray.dir);
        let o = [ray.origin.x, ray.origin.y, ray.origin.z];
        // (m, q, s_q) and m₂.
        let mut best: Option<(f32, u32, f32)> = None;
        let mut second = f32::INFINITY;
        // Where a ray from the origin may stop looking (see the doc comment).
        let mut stop = bound;
        for (c, chunk) in list.chunks.iter().enumerate() {
            // Chunks come by increasing gap (see `SectorList`).
            if from_origin && chunk.gap >= stop {
                break;
            }
            let mut entry = [f32::NEG_INFINITY; LANES];
            let mut exit = [f32::INFINITY; LANES];
            for a in 0..3 {
                let (lo, hi) = (&chunk.mins[a], &chunk.maxs[a]);
                for l in 0..LANES {
                    let t1 = (lo[l] - o[a]) * inv[a];
                    let t2 = (hi[l] - o[a]) * inv[a];
                    // min and max of numbers (no NaN here), as branch-free selects.
                    let (near, far) = if t1 < t2 { (t1, t2) } else { (t2, t1) };
                    entry[l] = if near > entry[l] { near } else { entry[l] };
                    exit[l] = if far < exit[l] { far } else { exit[l] };
                }
            }
            let mut mask = 0u32;
            for l in 0..LANES {
                let hit = exit[l] >= entry[l] && exit[l] >= 0.0 && entry[l] < bound;
                mask |= u32::from(hit) << l;
            }
            while mask != 0 {
                let l = mask.trailing_zeros() as usize;
                mask &= mask - 1;
                // The chunk-level stop below, per lane: lanes come by increasing gap, so the
                // ones left lie at least `stop` away too.
                if from_origin && chunk.lane_gaps[l] >= stop {
                    break;
                }
                let Some(&p) = list.by_gap.get(c * LANES + l) else {
                    continue;
                };
                let Some(t) = self.prims[p as usize].cast(ray, bound) else {
                    continue;
                };
                match best {
                    Some((m, _, _)) if t >= m => second = second.min(t),
                    _ => {
                        if let Some((m, _, _)) = best {
                            second = second.min(m);
                        }
                        best = Some((t, p, entry[l]));
                        stop = bound.min(t.max(entry[l]) + STOP_MARGIN);
                    }
                }
            }
        }
        let Some((m, q, s_q)) = best else {
            return Flat::Miss;
        };
        let limit = second.min(bound);
        if m < limit && s_q < limit {
            Flat::Hit(m, q)
        } else {
            Flat::Undecided
        }
    }
}

/// Primitives that move: rebuilt for every frame, one object per group in `objects`.
#[derive(Debug)]
pub(crate) struct DynamicScene {
    scene: Scene,
}

impl DynamicScene {
    pub(crate) fn new(prims: Vec<Primitive>, objects: Vec<[u32; 2]>) -> DynamicScene {
        DynamicScene {
            scene: Scene::new(prims, objects),
        }
    }

    /// The first moving surface within `bound`, through windows as `panes` decides.
    pub(crate) fn cast(
        &self,
        origin: [f32; 3],
        dir: [f32; 3],
        bound: f32,
        panes: &mut Panes,
    ) -> Option<Hit> {
        let ray = Ray::new(GVec::from(origin), GVec::from(dir));
        self.scene
            .trace(|r, b| self.scene.first(r, b), &ray, bound, panes)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::objects;
    use crate::sectors::sector_of;
    use crate::world::World;
    use crate::world::tests::{sensor_on_street, small};

    #[test]
    fn rays_pass_through_car_windows_but_not_roofs() {
        use nalgebra::Isometry3;
        use parry3d::math::Pose as GPose;
        // One sedan along +x at the origin and a wall 6 m to its left.
        let body = objects::CAR_BODIES[0];
        let mut prims = Vec::new();
        body.primitives(&Isometry3::identity(), Class::Car, 0.4, 7, &mut prims);
        let car_end = prims.len() as u32;
        let wall = Primitive::cuboid(
            [10.0, 0.2, 3.0],
            GPose::from_translation(GVec::new(0.0, 6.0, 1.5)),
            Class::Building,
            0.5,
            0,
        );
        prims.push(wall);
        let scene = Scene::new(prims, vec![[0, car_end], [car_end, car_end + 1]]);
        let first = |r: &Ray, b: f32| scene.first(r, b);
        // From 3 m to the car's right, 1.25 m up: through both side windows to the wall.
        let through = Ray::new(GVec::new(0.0, -3.0, 1.25), GVec::Y);
        let pass = [0.0, 0.0];
        let hit = scene
            .trace(first, &through, 50.0, &mut Panes::new(pass, 0.8))
            .unwrap();
        assert_eq!(hit.class, Class::Building);
        assert!((hit.distance - 8.8).abs() < 1e-3, "{hit:?}");
        // A pane that returns the ray: the near window, then (second draw) the far one.
        let near = scene
            .trace(first, &through, 50.0, &mut Panes::opaque())
            .unwrap();
        let half_cabin = 0.5 * body.cabin_width as f32;
        assert_eq!((near.class, near.instance), (Class::Car, 7));
        assert!((near.distance - (3.0 - half_cabin)).abs() < 1e-3);
        assert_eq!(near.reflectivity, WINDOW_REFLECTIVITY);
        let far = scene
            .trace(first, &through, 50.0, &mut Panes::new([0.0, 0.9], 0.8))
            .unwrap();
        assert!((far.distance - (3.0 + half_cabin)).abs() < 1e-3, "{far:?}");
        assert!(
            far.normal[1] < -0.99,
            "the far pane's inner side faces the ray"
        );
        // Descending through the near window onto the interior (the lower body's top).
        let d = GVec::new(0.0, 1.0, -0.3).normalize();
        let down = scene
            .trace(
                first,
                &Ray::new(GVec::new(0.0, -3.0, 1.9), d),
                50.0,
                &mut Panes::new(pass, 0.8),
            )
            .unwrap();
        assert_eq!(down.reflectivity, INTERIOR_REFLECTIVITY);
        let z = 1.9 + d.z * down.distance;
        assert!(
            (f64::from(z) - body.body_top).abs() < 1e-3,
            "{down:?} at z = {z}"
        );
        // The roof is opaque whatever the draws.
        let roof = Ray::new(
            GVec::new(0.0, -3.0, 3.0),
            GVec::new(0.0, 3.0, -1.6).normalize(),
        );
        let hit = scene
            .trace(first, &roof, 50.0, &mut Panes::new(pass, 1.0))
            .unwrap();
        assert_eq!(hit.reflectivity, 0.4);
        assert!(hit.normal[2] > 0.99);
        // Bounds hold after a pass: the wall lies beyond 8 m.
        assert!(
            scene
                .trace(first, &through, 8.0, &mut Panes::new(pass, 0.8))
                .is_none()
        );
    }

    #[test]
    fn flat_sector_test_returns_exactly_what_the_sector_bvh_walk_returns() {
        use parry3d::math::Pose as GPose;
        let w = World::generate(&small(), 21).unwrap();
        let o = sensor_on_street(&w, 3, 0.6);
        let view = w.scene.view(o, 80.0);
        let (mut decided, mut hits) = (0, 0);
        for k in 0..20000 {
            let az = k as f32 * 0.377 + 0.0007 * k as f32;
            let el = (-25.0 + 30.0 * ((k * 53 % 1000) as f32 / 1000.0)).to_radians();
            let d = GVec::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
            // Rays from the origin, and every third from further along (past a window).
            let start = if k % 3 == 0 {
                0.7 * (k % 7) as f32
            } else {
                0.0
            };
            let ray = Ray::new(GVec::from(o) + d * start, d);
            let bound = [80.0, 12.0, 3.5][k % 3];
            let list = &view.sectors[sector_of(d.x, d.y)];
            let walk = w.scene.first_walk(list, &ray, bound);
            let from_origin = start == 0.0;
            match w.scene.first_flat(list, &ray, bound, from_origin) {
                Flat::Hit(t, q) => {
                    decided += 1;
                    hits += 1;
                    assert_eq!(walk.map(|h| (h.0.to_bits(), h.1)), Some((t.to_bits(), q)));
                }
                Flat::Miss => {
                    decided += 1;
                    assert_eq!(walk, None, "ray {k}");
                }
                Flat::Undecided => {}
            }
            assert_eq!(
                w.scene.first_in(&view, sector_of(d.x, d.y), &ray, bound),
                walk
            );
        }
        assert!(
            hits > 4000 && decided > 19900,
            "{hits} hits, {decided} decided"
        );

        // Two copies of one box: an exact tie, which only the walk settles (the copy it meets
        // first), and a box just behind.
        let wall = |x: f32, instance: u16| {
            Primitive::cuboid(
                [0.2, 3.0, 2.0],
                GPose::from_translation(GVec::new(x, 0.0, 1.0)),
                Class::Building,
                0.5,
                instance,
            )
        };
        let prims = vec![wall(10.0, 1), wall(10.0, 2), wall(10.5, 3)];
        let scene = Scene::new(prims, vec![[0, 1], [1, 2], [2, 3]]);
        let view = scene.view([0.0, 0.0, 1.0], 50.0);
        let ray = Ray::new(GVec::new(0.0, 0.0, 1.0), GVec::X);
        let list = &view.sectors[sector_of(1.0, 0.0)];
        assert_eq!(scene.first_flat(list, &ray, 50.0, true), Flat::Undecided);
        let walk = scene.first_walk(list, &ray, 50.0).unwrap();
        assert_eq!(
            scene.first_in(&view, sector_of(1.0, 0.0), &ray, 50.0),
            Some(walk)
        );
        assert!((walk.0 - 9.8).abs() < 1e-5 && walk.1 < 2, "{walk:?}");
        // Without the copy the flat test decides, and the bound cuts it off.
        let scene = Scene::new(vec![wall(10.0, 1), wall(10.5, 3)], vec![[0, 1], [1, 2]]);
        let view = scene.view([0.0, 0.0, 1.0], 50.0);
        let list = &view.sectors[sector_of(1.0, 0.0)];
        let Flat::Hit(t, 0) = scene.first_flat(list, &ray, 50.0, true) else {
            panic!("the nearer wall")
        };
        assert!((t - 9.8).abs() < 1e-5);
        assert_eq!(scene.first_flat(list, &ray, 9.0, true), Flat::Miss);
        assert_eq!(scene.first_walk(list, &ray, 9.0), None);
    }
}
