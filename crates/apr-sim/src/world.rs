//! The procedural town: generation from a seed, and the casts a LiDAR sees it through.
//!
//! Generation is serial and draws from one ChaCha8 stream, so a seed always gives the same
//! town. Streets come first ([`crate::streets`]), then a raster of each ground cell's distance
//! to the nearest kerb, then the terrain, then the objects street side by street side
//! (sidewalk slabs, street lights, signs, street trees, parked cars, then lots with fences,
//! walls, hedges, buildings or gardens), then trees scattered over back yards and the
//! countryside. An occupancy raster keeps objects apart; the road raster keeps them off the
//! carriageways (parked cars: in the parking strip only).
//!
//! A [`World`] casts a ray against its objects' [`Scene`] (the BVH and the per-origin sector
//! view, in [`crate::scene`]) and its terrain heightfield; steep rays meet the ground first,
//! so its hit bounds the BVH traversal, shallow rays the other way round.

use parry3d::bounding_volume::Aabb;
use parry3d::math::Vector as GVec;
use parry3d::query::Ray;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::config::WorldConfig;
use crate::geom::{self, V2};
use crate::label::Class;
use crate::noise::gaussian;
use crate::objects::{self, BuildingShape, CarBody};
use crate::scene::{Hit, Panes, Scene, View};
use crate::sectors::sector_of;
use crate::shape::Primitive;
use crate::streets::{Network, PARKING_WIDTH, RoadCell, RoadMap};
use crate::terrain::Terrain;
use crate::{Error, Result};

/// Resolution of the road and occupancy rasters \[m\].
const RASTER: f64 = 0.5;
/// Extent of the land around the street network that gets objects \[m\].
const LOT_MARGIN: f64 = 45.0;
/// Shares of fences and walls among lot boundaries (the rest are hedges).
const FENCE_SHARE: f64 = 0.3;
const WALL_SHARE: f64 = 0.2;
/// Rays descending faster than this (sin of −8°, about where the HDL-64E's two laser blocks
/// meet) are cast against the ground first.
const STEEP: f32 = 0.14;
/// Extra terrain beyond the populated land, so that long rays still meet the ground \[m\].
const TERRAIN_MARGIN: f64 = 100.0;
/// A generated town.
#[derive(Debug)]
pub struct World {
    seed: u64,
    pub(crate) network: Network,
    roads: RoadMap,
    pub(crate) terrain: Terrain,
    pub(crate) scene: Scene,
    num_instances: u16,
    window_transmission: f64,
}

impl World {
    /// Generates the town of `seed`.
    pub fn generate(cfg: &WorldConfig, seed: u64) -> Result<World> {
        cfg.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let network = Network::generate(cfg, &mut rng, seed)?;
        let (lo, hi) = network.bounds();
        let pad = LOT_MARGIN + cfg.outskirts_width;
        let land_lo = [lo[0] - pad, lo[1] - pad];
        let land_hi = [hi[0] + pad, hi[1] + pad];
        let roads = RoadMap::build(&network.streets, land_lo, land_hi, RASTER, 10.0);
        let terrain = make_terrain(cfg, &mut rng, &roads, land_lo, land_hi);
        let mut populate = Populate {
            cfg,
            network: &network,
            roads: &roads,
            terrain: &terrain,
            occupancy: Occupancy::new(land_lo, land_hi, RASTER),
            prims: Vec::new(),
            objects: Vec::new(),
            next_instance: 1,
        };
        for e in 0..network.streets.len() {
            for side in [1.0, -1.0] {
                populate.street_side(e, side, &mut rng);
            }
        }
        populate.scatter_trees(land_lo, land_hi, &mut rng);
        let Populate {
            prims,
            objects,
            next_instance,
            ..
        } = populate;
        if prims.is_empty() {
            return Err(Error::World {
                seed,
                reason: "no objects were placed".into(),
            });
        }
        let scene = Scene::new(prims, objects);
        tracing::debug!(
            seed,
            num_streets = network.streets.len(),
            num_primitives = scene.prims.len(),
            num_objects = scene.objects.len(),
            "world generated"
        );
        Ok(World {
            seed,
            network,
            roads,
            terrain,
            scene,
            num_instances: next_instance - 1,
            window_transmission: cfg.window_transmission,
        })
    }

    /// The seed the town was generated from.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// Number of primitives (cuboids, cylinders, balls).
    pub fn num_primitives(&self) -> usize {
        self.scene.prims.len()
    }

    /// Number of objects (BVH leaves: a car, a tree, a building, a run of sidewalk, …).
    pub fn num_objects(&self) -> usize {
        self.scene.objects.len()
    }

    /// Number of primitives of each class, in [`Class::ALL`] order.
    pub fn primitives_per_class(&self) -> Vec<(Class, usize)> {
        Class::ALL
            .iter()
            .map(|&c| (c, self.scene.prims.iter().filter(|p| p.class == c).count()))
            .collect()
    }

    /// Number of parked cars (instance ids `1..=num_parked_cars`).
    pub fn num_parked_cars(&self) -> usize {
        usize::from(self.num_instances)
    }

    /// Number of streets.
    pub fn num_streets(&self) -> usize {
        self.network.streets.len()
    }

    /// Ground height at `(x, y)` \[m\].
    pub fn ground_height(&self, x: f64, y: f64) -> f64 {
        self.terrain.height_at(x, y)
    }

    /// The class of the ground at `(x, y)`: road, parking or terrain.
    pub fn ground_class(&self, x: f64, y: f64) -> Class {
        self.ground_material(self.roads.get(x, y)).0
    }

    fn ground_material(&self, c: RoadCell) -> (Class, f32) {
        if c.margin < 0.0 {
            let s = &self.network.streets[usize::from(c.street)];
            let class = if s.parking && f64::from(c.offset.abs()) > s.half_width - PARKING_WIDTH {
                Class::Parking
            } else {
                Class::Road
            };
            (class, class.reflectivity() * s.asphalt)
        } else {
            (Class::Terrain, Class::Terrain.reflectivity())
        }
    }

    /// The first surface along the ray from `origin` in unit direction `dir` (world frame)
    /// within `max_range` \[m\]. Car windows count as opaque here; the sensor lets rays pass
    /// through them at random ([`crate::config::WorldConfig::window_transmission`]).
    pub fn cast(&self, origin: [f32; 3], dir: [f32; 3], max_range: f32) -> Option<Hit> {
        self.cast_with(origin, dir, max_range, &mut Panes::opaque())
    }

    /// [`World::cast`] through the town's BVH, deciding at each window with `panes`.
    pub(crate) fn cast_with(
        &self,
        origin: [f32; 3],
        dir: [f32; 3],
        max_range: f32,
        panes: &mut Panes,
    ) -> Option<Hit> {
        let ray = Ray::new(GVec::from(origin), GVec::from(dir));
        let objects = |bound: f32, panes: &mut Panes| {
            self.scene
                .trace(|r, b| self.scene.first(r, b), &ray, bound, panes)
        };
        // Steep rays meet the ground soon: cast the ground first, and its distance bounds the
        // BVH walk. Shallow rays usually meet an object first: cast the objects first, and
        // their distance bounds the (otherwise long) ground walk.
        if dir[2] < -STEEP {
            let ground = self.cast_ground(origin, dir, max_range);
            let bound = ground.map_or(max_range, |h| h.distance);
            objects(bound, panes).or(ground)
        } else {
            let object = objects(max_range, panes);
            let bound = object.map_or(max_range, |h| h.distance);
            self.cast_ground(origin, dir, bound).or(object)
        }
    }

    /// The share of rays a car window lets through \[1\].
    pub(crate) fn window_transmission(&self) -> f64 {
        self.window_transmission
    }

    /// The town as seen from `origin` up to `range` \[m\], for casting many rays from there.
    pub(crate) fn view(&self, origin: [f32; 3], range: f32) -> View {
        // Independent: the sector lists and the horizon are built side by side.
        let (mut view, horizon) = rayon::join(
            || self.scene.view(origin, range),
            || self.terrain.horizon(origin, range),
        );
        view.horizon = horizon;
        view
    }

    /// [`World::cast_with`] for a ray from `view`'s origin: the same hit, found faster.
    pub(crate) fn cast_in(
        &self,
        view: &View,
        origin: [f32; 3],
        dir: [f32; 3],
        max_range: f32,
        panes: &mut Panes,
    ) -> Option<Hit> {
        let ray = Ray::new(GVec::from(origin), GVec::from(dir));
        let sector = sector_of(dir[0], dir[1]);
        // The ground's distance and normal; its material is looked up only for the hit that
        // is returned.
        let ground = |bound: f32| {
            self.terrain
                .cast_seen(&view.horizon, sector, origin, dir, bound)
        };
        let material = |(t, n): (f32, [f32; 3])| self.ground_hit(origin, dir, t, n);
        let objects = |bound: f32, panes: &mut Panes| {
            self.scene.trace(
                |r, b| self.scene.first_in(view, sector, r, b),
                &ray,
                bound,
                panes,
            )
        };
        if dir[2] < -STEEP {
            let ground = ground(max_range);
            let bound = ground.map_or(max_range, |(t, _)| t);
            objects(bound, panes).or_else(|| ground.map(material))
        } else {
            let object = objects(max_range, panes);
            let bound = object.map_or(max_range, |h| h.distance);
            ground(bound).map(material).or(object)
        }
    }

    fn cast_ground(&self, origin: [f32; 3], dir: [f32; 3], max_range: f32) -> Option<Hit> {
        let (t, n) = self.terrain.cast(origin, dir, max_range)?;
        Some(self.ground_hit(origin, dir, t, n))
    }

    fn ground_hit(&self, origin: [f32; 3], dir: [f32; 3], t: f32, n: [f32; 3]) -> Hit {
        let x = f64::from(origin[0] + dir[0] * t);
        let y = f64::from(origin[1] + dir[1] * t);
        let (class, reflectivity) = self.ground_material(self.roads.get(x, y));
        Hit {
            distance: t,
            normal: n,
            class,
            reflectivity,
            instance: 0,
        }
    }

    /// Distance from `p` (world frame) to the nearest surface of the town, ground included,
    /// capped at 1 m \[m\]. For checking that simulated points lie on the geometry.
    pub fn surface_distance(&self, p: [f64; 3]) -> f64 {
        let mut best = (p[2] - self.terrain.height_at(p[0], p[1])).abs().min(1.0);
        let q = GVec::new(p[0] as f32, p[1] as f32, p[2] as f32);
        let aabb = Aabb::new(q - GVec::splat(1.0), q + GVec::splat(1.0));
        for leaf in self.scene.bvh.intersect_aabb(&aabb) {
            for p in self.scene.object(leaf) {
                best = best.min(f64::from(p.surface_distance(q)));
            }
        }
        best
    }
}

/// Heights: a large-scale tilt, three long waves, small bumps off the carriageways, and the
/// carriageways' camber (raised by `road_camber` × the distance inside the kerb line, so the
/// crown is on the centreline and the gutters are level with the land beyond).
fn make_terrain(
    cfg: &WorldConfig,
    rng: &mut ChaCha8Rng,
    roads: &RoadMap,
    land_lo: V2,
    land_hi: V2,
) -> Terrain {
    let lo = [land_lo[0] - TERRAIN_MARGIN, land_lo[1] - TERRAIN_MARGIN];
    let hi = [land_hi[0] + TERRAIN_MARGIN, land_hi[1] + TERRAIN_MARGIN];
    let cell = cfg.terrain_cell;
    let nx = ((hi[0] - lo[0]) / cell).ceil() as usize;
    let ny = ((hi[1] - lo[1]) / cell).ceil() as usize;
    let grade_dir = rng.random_range(0.0..std::f64::consts::TAU);
    let grade = cfg.terrain_grade * rng.random_range(0.3..=1.0);
    let waves: Vec<(f64, f64, f64, f64)> = (0..3)
        .map(|_| {
            let dir = rng.random_range(0.0..std::f64::consts::TAU);
            let len = rng.random_range(cfg.terrain_wavelength[0]..=cfg.terrain_wavelength[1]);
            let phase = rng.random_range(0.0..std::f64::consts::TAU);
            let amp = cfg.terrain_undulation * rng.random_range(0.25..=0.45);
            (dir, std::f64::consts::TAU / len, phase, amp)
        })
        .collect();
    let mut h = Vec::with_capacity((nx + 1) * (ny + 1));
    for j in 0..=ny {
        let y = lo[1] + j as f64 * cell;
        for i in 0..=nx {
            let x = lo[0] + i as f64 * cell;
            let mut z = grade * (x * grade_dir.cos() + y * grade_dir.sin());
            for &(dir, k, phase, amp) in &waves {
                z += amp * (k * (x * dir.cos() + y * dir.sin()) + phase).sin();
            }
            // Draw for every vertex so the stream does not depend on the road layout.
            let bump = gaussian(rng) * cfg.terrain_roughness;
            let road = roads.get(x, y);
            if road.margin > 0.6 {
                z += bump;
            } else if road.margin < 0.0 {
                z -= cfg.road_camber * f64::from(road.margin);
            }
            h.push(z as f32);
        }
    }
    Terrain::new(lo[0] as f32, lo[1] as f32, cell as f32, nx, ny, h)
}

/// Which raster cells are taken by an object's footprint.
#[derive(Debug)]
struct Occupancy {
    x0: f64,
    y0: f64,
    res: f64,
    nx: usize,
    ny: usize,
    taken: Vec<bool>,
}

/// An oriented rectangle on the ground: centre, unit direction of its length, half length,
/// half width \[m\].
#[derive(Debug, Clone, Copy)]
struct Footprint {
    center: V2,
    along: V2,
    half_len: f64,
    half_wid: f64,
}

impl Footprint {
    fn new(center: V2, along: V2, half_len: f64, half_wid: f64) -> Footprint {
        Footprint {
            center,
            along: geom::normalize(along),
            half_len,
            half_wid,
        }
    }

    fn square(center: V2, half: f64) -> Footprint {
        Footprint::new(center, [1.0, 0.0], half, half)
    }
}

impl Occupancy {
    fn new(lo: V2, hi: V2, res: f64) -> Occupancy {
        let nx = ((hi[0] - lo[0]) / res).ceil() as usize + 1;
        let ny = ((hi[1] - lo[1]) / res).ceil() as usize + 1;
        Occupancy {
            x0: lo[0],
            y0: lo[1],
            res,
            nx,
            ny,
            taken: vec![false; nx * ny],
        }
    }

    /// The cells whose centres lie in `f` (and always the cell of its centre), or `None`
    /// when part of it leaves the raster.
    fn cells(&self, f: &Footprint) -> Option<Vec<(usize, V2)>> {
        let r = f.half_len.hypot(f.half_wid);
        let to_cell = |v: f64, v0: f64| ((v - v0) / self.res).floor();
        let i0 = to_cell(f.center[0] - r, self.x0);
        let i1 = to_cell(f.center[0] + r, self.x0);
        let j0 = to_cell(f.center[1] - r, self.y0);
        let j1 = to_cell(f.center[1] + r, self.y0);
        if i0 < 0.0 || j0 < 0.0 || i1 >= self.nx as f64 || j1 >= self.ny as f64 {
            return None;
        }
        let across = geom::left(f.along);
        let mut out = Vec::new();
        for j in j0 as usize..=j1 as usize {
            for i in i0 as usize..=i1 as usize {
                let c = [
                    self.x0 + (i as f64 + 0.5) * self.res,
                    self.y0 + (j as f64 + 0.5) * self.res,
                ];
                let d = geom::sub(c, f.center);
                if geom::dot(d, f.along).abs() <= f.half_len
                    && geom::dot(d, across).abs() <= f.half_wid
                {
                    out.push((j * self.nx + i, c));
                }
            }
        }
        let ci = to_cell(f.center[0], self.x0) as usize;
        let cj = to_cell(f.center[1], self.y0) as usize;
        let k = cj * self.nx + ci;
        if !out.iter().any(|&(q, _)| q == k) {
            out.push((k, f.center));
        }
        Some(out)
    }
}

/// The generator's state while it places objects.
struct Populate<'a> {
    cfg: &'a WorldConfig,
    network: &'a Network,
    roads: &'a RoadMap,
    terrain: &'a Terrain,
    occupancy: Occupancy,
    prims: Vec<Primitive>,
    objects: Vec<[u32; 2]>,
    next_instance: u16,
}

impl Populate<'_> {
    /// Closes the object made of the primitives added since `start`.
    fn close(&mut self, start: usize) {
        if self.prims.len() > start {
            self.objects.push([start as u32, self.prims.len() as u32]);
        }
    }
    /// Whether every cell of `f` is free and satisfies `rule` on the road raster; marks the
    /// cells taken when it fits and `mark` is set.
    fn fits(&mut self, f: &Footprint, mark: bool, rule: impl Fn(RoadCell) -> bool) -> bool {
        let Some(cells) = self.occupancy.cells(f) else {
            return false;
        };
        let ok = cells
            .iter()
            .all(|&(k, c)| !self.occupancy.taken[k] && rule(self.roads.get(c[0], c[1])));
        if ok && mark {
            for (k, _) in cells {
                self.occupancy.taken[k] = true;
            }
        }
        ok
    }

    /// Whether `f` is free and at least `beyond` metres outside the sidewalks everywhere.
    fn clear(&self, f: &Footprint, beyond: f32) -> bool {
        self.occupancy.cells(f).is_some_and(|cells| {
            cells.iter().all(|&(k, q)| {
                let c = self.roads.get(q[0], q[1]);
                !self.occupancy.taken[k] && c.margin - self.sidewalk_of(c) >= beyond
            })
        })
    }

    /// Marks the cells of `f` taken.
    fn take(&mut self, f: &Footprint) {
        if let Some(cells) = self.occupancy.cells(f) {
            for (k, _) in cells {
                self.occupancy.taken[k] = true;
            }
        }
    }

    /// Sidewalk width of the street nearest to a raster cell (0 far from streets).
    fn sidewalk_of(&self, c: RoadCell) -> f32 {
        if c.street == u16::MAX {
            0.0
        } else {
            self.network.streets[usize::from(c.street)].sidewalk_width as f32
        }
    }

    /// Everything along one side (`side` = +1 left, −1 right) of street `e`.
    fn street_side(&mut self, e: usize, side: f64, rng: &mut ChaCha8Rng) {
        let network = self.network;
        let street = &network.streets[e];
        let (street_a, street_b) = (street.a, street.b);
        let line = street.line.clone();
        let len = line.length();
        let hw = street.half_width;
        let sw = street.sidewalk_width;
        let kerb = street.kerb_height;
        let parking = street.parking;
        let e16 = e as u16;

        // Sidewalk slabs, 4 m at most so they follow the undulating ground.
        let n = (len / 4.0).ceil().max(1.0) as usize;
        let lat = side * (hw + 0.5 * sw);
        let paving = rng.random_range(0.85f32..=1.15) * Class::Sidewalk.reflectivity();
        // Runs of up to four consecutive slabs form one object.
        let mut run_start = self.prims.len();
        for k in 0..n {
            let (s0, s1) = (len * k as f64 / n as f64, len * (k + 1) as f64 / n as f64);
            let p0 = line.offset_point(s0, lat);
            let p1 = line.offset_point(s1, lat);
            let f = Footprint::new(
                geom::lerp(p0, p1, 0.5),
                geom::sub(p1, p0),
                0.5 * geom::norm(geom::sub(p1, p0)),
                0.5 * sw - 0.1,
            );
            if self.fits(&f, false, |c| c.margin >= -0.05) {
                objects::sidewalk_piece(self.terrain, p0, p1, sw, kerb, paving, &mut self.prims);
                if self.prims.len() - run_start < 4 {
                    continue;
                }
            }
            self.close(run_start);
            run_start = self.prims.len();
        }
        self.close(run_start);

        // Street lights near the kerb, arms over the road.
        let mut s = rng.random_range(0.0..=self.cfg.pole_spacing[1]);
        while s < len {
            let p = line.offset_point(s, side * (hw + 0.45));
            let (_, t) = line.at(s);
            let height = rng.random_range(6.0..=8.0);
            let f = Footprint::square(p, 0.3);
            if self.fits(&f, true, |c| c.street == e16 && c.margin >= 0.2) {
                let towards_road = geom::scale(geom::left(t), -side);
                let start = self.prims.len();
                objects::street_light(self.terrain, p, towards_road, height, &mut self.prims);
                self.close(start);
            }
            s += rng.random_range(self.cfg.pole_spacing[0]..=self.cfg.pole_spacing[1]);
        }

        // One sign per side, before the junction the traffic on that side approaches
        // (right-hand traffic: the right side drives towards `b`), its plate facing the traffic.
        let (s_sign, facing) = if side < 0.0 {
            (len - self.network.clearance[street_b] - 1.0, -1.0)
        } else {
            (self.network.clearance[street_a] + 1.0, 1.0)
        };
        if rng.random::<f64>() < 0.4 && s_sign > 0.0 && s_sign < len {
            let p = line.offset_point(s_sign, side * (hw + 0.3));
            let (_, t) = line.at(s_sign);
            if self.fits(&Footprint::square(p, 0.25), true, |c| c.margin >= 0.1) {
                let start = self.prims.len();
                objects::traffic_sign(self.terrain, p, geom::scale(t, facing), &mut self.prims);
                self.close(start);
            }
        }

        // Street trees on the sidewalk.
        let mut s = rng.random_range(0.0..=self.cfg.street_tree_spacing[1]);
        while s < len {
            let keep = rng.random::<f64>() < self.cfg.street_tree_probability;
            let radius =
                0.8 * rng.random_range(self.cfg.crown_radius[0]..=self.cfg.crown_radius[1]);
            let p = line.offset_point(s, side * (hw + 0.6 * sw));
            if keep {
                let f = Footprint::square(p, 0.5);
                if self.fits(&f, true, |c| c.street == e16 && c.margin >= 0.4) {
                    let start = self.prims.len();
                    objects::tree(self.terrain, p, radius, rng, &mut self.prims);
                    self.close(start);
                }
            }
            s +=
                rng.random_range(self.cfg.street_tree_spacing[0]..=self.cfg.street_tree_spacing[1]);
        }

        // Parked cars in the kerbside strip; on the left they face the other way.
        if parking {
            let mut s = rng.random_range(1.0..=4.0);
            loop {
                let body = CarBody::random(rng);
                let slot = body.length + rng.random_range(0.8..=3.0);
                let keep = rng.random::<f64>() < self.cfg.parked_car_probability;
                let paint = rng.random_range(0.06f32..=0.6);
                if s + slot > len {
                    break;
                }
                let c = s + 0.5 * slot;
                if keep {
                    let p = line.offset_point(c, side * (hw - 1.05));
                    let (_, t) = line.at(c);
                    let yaw = t[1].atan2(t[0])
                        + if side > 0.0 {
                            std::f64::consts::PI
                        } else {
                            0.0
                        };
                    let f = Footprint::new(p, t, 0.5 * body.length + 0.2, 0.5 * body.width + 0.1);
                    let strip = -(PARKING_WIDTH as f32 + 0.15);
                    if self.fits(&f, true, |c| c.margin >= strip && c.margin <= 0.3) {
                        let pose = objects::vehicle_pose(
                            self.terrain,
                            p[0],
                            p[1],
                            yaw,
                            0.6 * body.length,
                            body.width - 0.25,
                        );
                        let id = self.next_instance;
                        self.next_instance = self.next_instance.saturating_add(1);
                        let start = self.prims.len();
                        body.primitives(&pose, Class::Car, paint, id, &mut self.prims);
                        self.close(start);
                    }
                }
                s += slot;
            }
        }

        // Lots beyond the sidewalk.
        let base = hw + sw;
        let mut s = rng.random_range(0.0..=4.0);
        while s < len - 4.0 {
            let w = rng
                .random_range(self.cfg.lot_width[0]..=self.cfg.lot_width[1])
                .min(len - s);
            if w < 6.0 {
                break;
            }
            self.lot(&line, s, w, side, base, rng);
            s += w;
        }
    }

    /// One lot: an optional boundary along the sidewalk, then a building or a garden.
    fn lot(
        &mut self,
        line: &geom::Polyline,
        s: f64,
        w: f64,
        side: f64,
        base: f64,
        rng: &mut ChaCha8Rng,
    ) {
        let cfg = self.cfg;
        let mid = s + 0.5 * w;
        let (_, t) = line.at(mid);
        let inward = geom::scale(geom::left(t), side);

        let bounded = rng.random::<f64>() < cfg.lot_boundary_probability;
        let kind = rng.random::<f64>();
        let offset = base + rng.random_range(0.2..=0.7);
        if bounded {
            let p0 = line.offset_point(s + 0.3, side * offset);
            let p1 = line.offset_point(s + w - 0.3, side * offset);
            let (thick, height, class, refl) = if kind < FENCE_SHARE {
                (0.1, rng.random_range(0.9..=1.6), Class::Fence, 0.36f32)
            } else if kind < FENCE_SHARE + WALL_SHARE {
                (0.25, rng.random_range(0.5..=1.8), Class::Fence, 0.42)
            } else {
                (
                    rng.random_range(0.6..=1.1),
                    rng.random_range(0.8..=2.0),
                    Class::Vegetation,
                    0.4,
                )
            };
            // At least 0.35 m either side, so that a thin fence still covers raster cells.
            let f = Footprint::new(
                geom::add(geom::lerp(p0, p1, 0.5), geom::scale(inward, 0.5 * thick)),
                geom::sub(p1, p0),
                0.5 * geom::norm(geom::sub(p1, p0)),
                (0.5 * thick).max(0.35),
            );
            if self.clear(&f, 0.1) {
                self.take(&f);
                let shift = geom::scale(inward, 0.5 * thick);
                let (q0, q1) = (geom::add(p0, shift), geom::add(p1, shift));
                if kind < FENCE_SHARE {
                    let start = self.prims.len();
                    objects::fence(self.terrain, q0, q1, height, refl, &mut self.prims);
                    self.close(start);
                } else {
                    let start = self.prims.len();
                    objects::wall(
                        self.terrain,
                        q0,
                        q1,
                        thick,
                        height,
                        class,
                        refl,
                        &mut self.prims,
                    );
                    self.close(start);
                }
            }
        }

        let is_building = rng.random::<f64>() < cfg.building_probability;
        let setback = rng.random_range(cfg.building_setback[0]..=cfg.building_setback[1]);
        let depth = rng.random_range(cfg.building_depth[0]..=cfg.building_depth[1]);
        let tall = rng.random::<f64>() < 0.1;
        let height = rng.random_range(cfg.building_height[0]..=cfg.building_height[1])
            * if tall { 1.6 } else { 1.0 };
        let width = w - rng.random_range(1.5..=4.0);
        let wing_draw = rng.random::<f64>();
        let wing = (
            rng.random_range(0.3..=0.5),
            rng.random_range(2.5..=5.0),
            rng.random_range(0.4..=0.8),
            if rng.random::<bool>() { 1.0 } else { -1.0 },
        );
        let gable = height <= 10.0 && rng.random::<f64>() < 0.45;
        let top_draw = rng.random::<f64>();
        let top = rng.random_range(2.5..=4.0);
        let brightness = rng.random_range(0.6f32..=1.3) * Class::Building.reflectivity();
        let num_garden_trees = rng.random_range(1..=3usize);
        let num_bushes = rng.random_range(0..=cfg.max_bushes_per_lot);
        // Bush positions are drawn now and planted last, around what the lot got.
        let yard = if is_building { setback.max(1.0) } else { 12.0 };
        let bushes: Vec<(V2, f64)> = (0..num_bushes)
            .map(|_| {
                let a = rng.random_range(s + 0.8..=s + w - 0.8);
                let d = rng.random_range(base + 0.8..=base + yard + 0.8);
                (line.offset_point(a, side * d), rng.random_range(0.5..=1.3))
            })
            .collect();
        let mut built = false;
        if is_building && width >= 4.0 {
            let wing = (wing_draw < 0.25 && setback - wing.1 >= 0.8).then_some(wing);
            let mut shape = BuildingShape {
                width,
                depth,
                height,
                wing,
                gable,
                top: (!gable && height >= 8.0 && top_draw < 0.3).then_some(top),
            };
            for attempt in 0..2 {
                if attempt == 1 {
                    shape.depth *= 0.6;
                    shape.wing = None;
                }
                let front = line.offset_point(mid, side * (base + setback));
                let main = Footprint::new(
                    geom::add(front, geom::scale(inward, 0.5 * shape.depth)),
                    t,
                    0.5 * shape.width,
                    0.5 * shape.depth,
                );
                let wing_fp = shape.wing.map(|(wf, wd, _, end)| {
                    let ww = wf * shape.width;
                    Footprint::new(
                        geom::add(
                            geom::add(front, geom::scale(t, end * 0.5 * (shape.width - ww))),
                            geom::scale(inward, -0.5 * wd),
                        ),
                        t,
                        0.5 * ww,
                        0.5 * wd,
                    )
                });
                if self.clear(&main, 0.5) && wing_fp.is_none_or(|f| self.clear(&f, 0.5)) {
                    self.take(&main);
                    if let Some(f) = wing_fp {
                        self.take(&f);
                    }
                    let start = self.prims.len();
                    objects::building(
                        self.terrain,
                        front,
                        inward,
                        &shape,
                        brightness,
                        &mut self.prims,
                    );
                    self.close(start);
                    built = true;
                    break;
                }
            }
        }
        // A garden: a few trees.
        let num_garden_trees = if built { 0 } else { num_garden_trees };
        for _ in 0..num_garden_trees {
            let a = rng.random_range(s + 1.0..=s + w - 1.0);
            let d = rng.random_range(base + 2.0..=base + 14.0);
            let radius = rng.random_range(cfg.crown_radius[0]..=cfg.crown_radius[1]);
            let p = line.offset_point(a, side * d);
            let f = Footprint::square(p, 0.5);
            if self.clear(&f, 1.0) {
                self.take(&f);
                let start = self.prims.len();
                objects::tree(self.terrain, p, radius, rng, &mut self.prims);
                self.close(start);
            }
        }
        for (p, radius) in bushes {
            let f = Footprint::square(p, 0.5 * radius);
            if self.clear(&f, 0.4) {
                self.take(&f);
                let start = self.prims.len();
                objects::bush(self.terrain, p, radius, rng, &mut self.prims);
                self.close(start);
            }
        }
    }

    /// Trees over back yards and the countryside.
    fn scatter_trees(&mut self, lo: V2, hi: V2, rng: &mut ChaCha8Rng) {
        let area = (hi[0] - lo[0]) * (hi[1] - lo[1]);
        let n = (self.cfg.outskirts_tree_density * area).round() as usize;
        for _ in 0..n {
            let p = [
                rng.random_range(lo[0]..hi[0]),
                rng.random_range(lo[1]..hi[1]),
            ];
            let radius = rng.random_range(self.cfg.crown_radius[0]..=self.cfg.crown_radius[1]);
            let f = Footprint::square(p, 0.75);
            if self.clear(&f, 2.0) {
                self.take(&f);
                let start = self.prims.len();
                objects::tree(self.terrain, p, radius, rng, &mut self.prims);
                self.close(start);
            }
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn small() -> WorldConfig {
        WorldConfig {
            num_blocks: [2, 2],
            outskirts_width: 20.0,
            ..WorldConfig::default()
        }
    }

    #[test]
    fn carriageways_are_crowned_on_their_centrelines() {
        let cfg = WorldConfig {
            terrain_roughness: 0.0,
            ..small()
        };
        let flat = World::generate(
            &WorldConfig {
                road_camber: 0.0,
                ..cfg.clone()
            },
            3,
        )
        .unwrap();
        let w = World::generate(&cfg, 3).unwrap();
        let mut checked = 0;
        for (e, s) in w.network.streets.iter().enumerate() {
            let len = s.line.length();
            for k in 1..8 {
                let at = len * f64::from(k) / 8.0;
                let (p, _) = s.line.at(at);
                // Away from junctions only, where no other street is nearer.
                let out = s
                    .line
                    .offset_point(at, s.half_width + s.sidewalk_width + 3.0);
                if usize::from(w.roads.get(p[0], p[1]).street) != e
                    || w.roads.get(out[0], out[1]).margin < 3.0
                {
                    continue;
                }
                let raise = |q: V2| w.ground_height(q[0], q[1]) - flat.ground_height(q[0], q[1]);
                let crown = raise(p);
                let kerbs =
                    [1.0, -1.0].map(|side| raise(s.line.offset_point(at, side * s.half_width)));
                let beyond = raise(out);
                // The heightfield's 2 m triangles blunt the crown a little.
                let want = cfg.road_camber * s.half_width;
                assert!(
                    crown > 0.7 * want && crown <= want + 1e-6,
                    "crown {crown} m, want about {want} m"
                );
                for k in kerbs {
                    assert!(k < 0.35 * want, "kerb raised by {k} m (crown {want} m)");
                }
                assert!(beyond.abs() < 1e-9, "land beyond raised by {beyond} m");
                checked += 1;
            }
        }
        assert!(checked > 20, "{checked}");
    }

    #[test]
    fn same_seed_same_town_other_seed_other_town() {
        let a = World::generate(&small(), 7).unwrap();
        let b = World::generate(&small(), 7).unwrap();
        let c = World::generate(&small(), 8).unwrap();
        assert_eq!(a.num_primitives(), b.num_primitives());
        assert_eq!(a.primitives_per_class(), b.primitives_per_class());
        let pa: Vec<_> = a.scene.prims.iter().map(|p| p.pose.translation).collect();
        let pb: Vec<_> = b.scene.prims.iter().map(|p| p.pose.translation).collect();
        assert_eq!(pa, pb);
        assert_ne!(a.num_primitives(), c.num_primitives());
    }

    #[test]
    fn every_class_is_placed_and_objects_stay_off_the_carriageway() {
        let w = World::generate(&WorldConfig::default(), 11).unwrap();
        for (class, n) in w.primitives_per_class() {
            if class != Class::MovingCar
                && !matches!(class, Class::Road | Class::Parking | Class::Terrain)
            {
                assert!(n > 0, "no {class:?}");
            }
        }
        assert!(w.num_parked_cars() > 20, "{}", w.num_parked_cars());
        for p in &w.scene.prims {
            let c = w.roads.get(
                f64::from(p.pose.translation.x),
                f64::from(p.pose.translation.y),
            );
            match p.class {
                Class::Building | Class::Trunk | Class::Fence => {
                    assert!(
                        c.margin > 0.0,
                        "{:?} on a road at {:?}",
                        p.class,
                        p.pose.translation
                    )
                }
                Class::Car => assert!(
                    c.margin < 0.5 && f64::from(c.margin) > -PARKING_WIDTH - 0.5,
                    "car outside the parking strip at {:?}: {c:?}",
                    p.pose.translation
                ),
                _ => {}
            }
        }
    }

    #[test]
    fn rays_hit_the_ground_below_and_objects_around() {
        let w = World::generate(&small(), 5).unwrap();
        let s = &w.network.streets[0];
        let (p, t) = s.line.at(0.5 * s.line.length());
        let g = w.ground_height(p[0], p[1]) as f32;
        let o = [p[0] as f32, p[1] as f32, g + 1.73];
        let down = w.cast(o, [0.0, 0.0, -1.0], 100.0).unwrap();
        assert!((down.distance - 1.73).abs() < 0.01, "{down:?}");
        assert!(matches!(down.class, Class::Road | Class::Parking));
        assert!(down.normal[2] > 0.95);
        // Sideways, something stands within 60 m on at least one side.
        let side = geom::left(t);
        let d = [side[0] as f32, side[1] as f32, 0.0];
        let nd = [-d[0], -d[1], 0.0];
        let hits = [w.cast(o, d, 60.0), w.cast(o, nd, 60.0)];
        assert!(hits.iter().any(Option::is_some));
        for h in hits.into_iter().flatten() {
            assert!(h.distance > 0.0 && h.distance <= 60.0);
        }
        // Straight up is sky (or a crown overhead).
        if let Some(h) = w.cast(o, [0.0, 0.0, 1.0], 100.0) {
            assert_eq!(h.class, Class::Vegetation);
        }
    }

    /// A sensor 1.73 m above the ground at `fraction` of street `street`'s length.
    pub(crate) fn sensor_on_street(w: &World, street: usize, fraction: f64) -> [f32; 3] {
        let s = &w.network.streets[street];
        let (p, _) = s.line.at(fraction * s.line.length());
        [
            p[0] as f32,
            p[1] as f32,
            w.ground_height(p[0], p[1]) as f32 + 1.73,
        ]
    }

    #[test]
    fn sector_view_finds_the_same_hits_as_the_town_bvh() {
        let w = World::generate(&small(), 21).unwrap();
        let o = sensor_on_street(&w, 2, 0.4);
        let view = w.view(o, 80.0);
        let mut hits = 0;
        for k in 0..6000 {
            let az = k as f32 * 0.77 + 0.001 * k as f32;
            let el = (-30.0 + 40.0 * ((k * 37 % 1000) as f32 / 1000.0)).to_radians();
            let d = [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()];
            // Every other ray passes through windows.
            let u = if k % 2 == 0 { [0.0, 0.0] } else { [1.0, 0.0] };
            let mut a_panes = Panes::new(u, 0.8);
            let mut b_panes = a_panes;
            match (
                w.cast_with(o, d, 80.0, &mut a_panes),
                w.cast_in(&view, o, d, 80.0, &mut b_panes),
            ) {
                (Some(a), Some(b)) => {
                    hits += 1;
                    assert!(
                        (a.distance - b.distance).abs() < 1e-4,
                        "ray {k}: {a:?} vs {b:?}"
                    );
                    assert_eq!(a.class, b.class, "ray {k}");
                }
                (None, None) => {}
                other => panic!("ray {k}: {other:?}"),
            }
        }
        assert!(hits > 4000, "{hits}");
    }

    #[test]
    fn hit_points_lie_on_the_surfaces() {
        let w = World::generate(&small(), 9).unwrap();
        let s = &w.network.streets[1];
        let (p, _) = s.line.at(0.3 * s.line.length());
        let g = w.ground_height(p[0], p[1]) as f32;
        let o = [p[0] as f32, p[1] as f32, g + 1.73];
        let mut n = 0;
        for k in 0..500 {
            let az = k as f32 * 0.05;
            let el = 0.05 - 0.0008 * k as f32;
            let d = [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()];
            if let Some(h) = w.cast(o, d, 80.0) {
                let q = [0, 1, 2].map(|a| f64::from(o[a] + d[a] * h.distance));
                let dist = w.surface_distance(q);
                assert!(dist < 0.01, "ray {k}: {h:?} is {dist} m off");
                n += 1;
            }
        }
        assert!(n > 400, "{n} hits");
    }
}
