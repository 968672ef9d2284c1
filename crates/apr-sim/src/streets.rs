//! The street network: junctions on a jittered grid, straight and curved streets between
//! them, and a raster of every ground cell's distance to the nearest carriageway.

use std::collections::VecDeque;

use rand::RngExt;
use rand_chacha::ChaCha8Rng;

use crate::config::WorldConfig;
use crate::geom::{self, Polyline, V2};
use crate::{Error, Result};

/// One street between two junctions.
#[derive(Debug, Clone)]
pub(crate) struct Street {
    /// Start junction.
    pub a: usize,
    /// End junction.
    pub b: usize,
    /// Centreline from `a` to `b`.
    pub line: Polyline,
    /// Half the carriageway width \[m\].
    pub half_width: f64,
    /// Sidewalk width \[m\].
    pub sidewalk_width: f64,
    /// Kerb height \[m\].
    pub kerb_height: f64,
    /// Whether both kerbsides have a parking strip.
    pub parking: bool,
    /// Asphalt brightness relative to the class's reflectivity \[1\].
    pub asphalt: f32,
}

/// Width of a kerbside parking strip \[m\].
pub(crate) const PARKING_WIDTH: f64 = 2.2;

/// Junctions and streets.
#[derive(Debug, Clone)]
pub(crate) struct Network {
    pub streets: Vec<Street>,
    /// Per junction: the streets that meet there, with `true` where the street leaves the
    /// junction in its own direction (the junction is its `a`).
    pub adjacency: Vec<Vec<(usize, bool)>>,
    /// Per junction: distance from its centre where lanes end and turns begin \[m\].
    pub clearance: Vec<f64>,
}

impl Network {
    /// A jittered grid of `num_blocks` blocks, with some streets removed and some curved.
    pub(crate) fn generate(cfg: &WorldConfig, rng: &mut ChaCha8Rng, seed: u64) -> Result<Network> {
        let [nbx, nby] = cfg.num_blocks;
        let mut axis = |n: usize| {
            let mut v = vec![0.0];
            for _ in 0..n {
                let last = *v.last().expect("non-empty");
                v.push(last + rng.random_range(cfg.block_size[0]..=cfg.block_size[1]));
            }
            let mid = 0.5 * v[n];
            v.iter().map(|x| x - mid).collect::<Vec<f64>>()
        };
        let xs = axis(nbx);
        let ys = axis(nby);
        let id = |i: usize, j: usize| j * (nbx + 1) + i;
        let mut nodes = Vec::with_capacity((nbx + 1) * (nby + 1));
        for y in &ys {
            for x in &xs {
                let jx = rng.random_range(-1.0..=1.0) * cfg.junction_jitter;
                let jy = rng.random_range(-1.0..=1.0) * cfg.junction_jitter;
                nodes.push([x + jx, y + jy]);
            }
        }
        let mut edges = Vec::new();
        for j in 0..=nby {
            for i in 0..nbx {
                edges.push((id(i, j), id(i + 1, j)));
            }
        }
        for j in 0..nby {
            for i in 0..=nbx {
                edges.push((id(i, j), id(i, j + 1)));
            }
        }
        // Remove streets where both junctions keep at least two and the network stays
        // connected (so every route can continue without a U-turn).
        let mut alive = vec![true; edges.len()];
        for k in 0..edges.len() {
            let draw: f64 = rng.random();
            if draw >= cfg.street_removal_probability {
                continue;
            }
            let (a, b) = edges[k];
            let degree = |n: usize, alive: &[bool]| {
                edges
                    .iter()
                    .zip(alive)
                    .filter(|((p, q), on)| **on && (*p == n || *q == n))
                    .count()
            };
            if degree(a, &alive) <= 2 || degree(b, &alive) <= 2 {
                continue;
            }
            alive[k] = false;
            if !connected(nodes.len(), &edges, &alive) {
                alive[k] = true;
            }
        }
        let mut streets = Vec::new();
        for (k, &(a, b)) in edges.iter().enumerate() {
            // Draw every value for every grid edge, so that removing one street does not
            // shift the random stream of the others.
            let curved = rng.random::<f64>() < cfg.curved_street_probability;
            let bulge = rng.random_range(cfg.curve_bulge[0]..=cfg.curve_bulge[1])
                * if rng.random::<bool>() { 1.0 } else { -1.0 };
            let half_width = rng.random_range(cfg.road_half_width[0]..=cfg.road_half_width[1]);
            let sidewalk_width = rng.random_range(cfg.sidewalk_width[0]..=cfg.sidewalk_width[1]);
            let kerb_height = rng.random_range(cfg.kerb_height[0]..=cfg.kerb_height[1]);
            let asphalt = rng.random_range(0.8f32..=1.2);
            if !alive[k] {
                continue;
            }
            let (pa, pb) = (nodes[a], nodes[b]);
            let len = geom::norm(geom::sub(pb, pa));
            let line = if curved && bulge != 0.0 {
                // The midpoint of a quadratic Bézier lies halfway to its control point.
                let dir = geom::normalize(geom::sub(pb, pa));
                let mid = geom::lerp(pa, pb, 0.5);
                let c = geom::add(mid, geom::scale(geom::left(dir), 2.0 * bulge * len));
                let n = (len / 2.0).ceil().max(2.0) as usize;
                Polyline::new(geom::quadratic_bezier(pa, c, pb, n))
            } else {
                Polyline::new(vec![pa, pb])
            };
            streets.push(Street {
                a,
                b,
                line,
                half_width,
                sidewalk_width,
                kerb_height,
                parking: half_width >= cfg.parking_min_half_width,
                asphalt,
            });
        }
        if streets.is_empty() {
            return Err(Error::World {
                seed,
                reason: "the street network is empty".into(),
            });
        }
        let mut adjacency = vec![Vec::new(); nodes.len()];
        for (e, s) in streets.iter().enumerate() {
            adjacency[s.a].push((e, true));
            adjacency[s.b].push((e, false));
        }
        let clearance = adjacency
            .iter()
            .map(|adj| {
                adj.iter()
                    .map(|&(e, _)| streets[e].half_width)
                    .fold(0.0, f64::max)
                    + 3.0
            })
            .collect();
        Ok(Network {
            streets,
            adjacency,
            clearance,
        })
    }

    /// The bounding box of all centrelines.
    pub(crate) fn bounds(&self) -> (V2, V2) {
        let mut lo = [f64::INFINITY; 2];
        let mut hi = [f64::NEG_INFINITY; 2];
        for s in &self.streets {
            for p in s.line.points() {
                for a in 0..2 {
                    lo[a] = lo[a].min(p[a]);
                    hi[a] = hi[a].max(p[a]);
                }
            }
        }
        (lo, hi)
    }
}

fn connected(num_nodes: usize, edges: &[(usize, usize)], alive: &[bool]) -> bool {
    let mut adj = vec![Vec::new(); num_nodes];
    for (&(a, b), &on) in edges.iter().zip(alive) {
        if on {
            adj[a].push(b);
            adj[b].push(a);
        }
    }
    let mut seen = vec![false; num_nodes];
    let mut queue = VecDeque::from([0]);
    seen[0] = true;
    while let Some(n) = queue.pop_front() {
        for &m in &adj[n] {
            if !seen[m] {
                seen[m] = true;
                queue.push_back(m);
            }
        }
    }
    seen.iter().all(|&s| s)
}

/// One cell of the [`RoadMap`].
#[derive(Debug, Clone, Copy)]
pub(crate) struct RoadCell {
    /// Distance outside the nearest carriageway's kerb line \[m\]: negative on the road,
    /// `INFINITY` farther than the map's reach from every street.
    pub margin: f32,
    /// Signed distance from that street's centreline, positive on its left \[m\].
    pub offset: f32,
    /// That street's index (`u16::MAX` where `margin` is infinite).
    pub street: u16,
}

const FAR: RoadCell = RoadCell {
    margin: f32::INFINITY,
    offset: f32::INFINITY,
    street: u16::MAX,
};

/// A raster of [`RoadCell`]s: which street is nearest to each point and how far its kerb is.
/// Exact (point-to-polyline distances) within `reach` of a kerb line.
#[derive(Debug, Clone)]
pub(crate) struct RoadMap {
    x0: f64,
    y0: f64,
    res: f64,
    nx: usize,
    ny: usize,
    cells: Vec<RoadCell>,
}

impl RoadMap {
    /// Rasterises `streets` over the box `lo`–`hi` at `res` metres per cell.
    pub(crate) fn build(streets: &[Street], lo: V2, hi: V2, res: f64, reach: f64) -> RoadMap {
        let nx = ((hi[0] - lo[0]) / res).ceil() as usize + 1;
        let ny = ((hi[1] - lo[1]) / res).ceil() as usize + 1;
        let mut cells = vec![FAR; nx * ny];
        for (e, s) in streets.iter().enumerate() {
            let r = s.half_width + reach;
            let pts = s.line.points();
            for w in pts.windows(2) {
                let (a, b) = (w[0], w[1]);
                let i0 = (((a[0].min(b[0]) - r - lo[0]) / res).floor().max(0.0)) as usize;
                let i1 = ((((a[0].max(b[0]) + r - lo[0]) / res).ceil()) as usize).min(nx - 1);
                let j0 = (((a[1].min(b[1]) - r - lo[1]) / res).floor().max(0.0)) as usize;
                let j1 = ((((a[1].max(b[1]) + r - lo[1]) / res).ceil()) as usize).min(ny - 1);
                for j in j0..=j1 {
                    let y = lo[1] + (j as f64 + 0.5) * res;
                    for i in i0..=i1 {
                        let x = lo[0] + (i as f64 + 0.5) * res;
                        let (signed, dist) = geom::segment_distance([x, y], a, b);
                        if dist > r {
                            continue;
                        }
                        let margin = (dist - s.half_width) as f32;
                        let c = &mut cells[j * nx + i];
                        if margin < c.margin {
                            *c = RoadCell {
                                margin,
                                offset: signed as f32,
                                street: e as u16,
                            };
                        }
                    }
                }
            }
        }
        RoadMap {
            x0: lo[0],
            y0: lo[1],
            res,
            nx,
            ny,
            cells,
        }
    }

    /// The cell holding `(x, y)` (a far cell outside the map).
    pub(crate) fn get(&self, x: f64, y: f64) -> RoadCell {
        let i = floor((x - self.x0) / self.res);
        let j = floor((y - self.y0) / self.res);
        if i < 0.0 || j < 0.0 || i >= self.nx as f64 || j >= self.ny as f64 {
            return FAR;
        }
        self.cells[j as usize * self.nx + i as usize]
    }
}

/// `v.floor()`, without the libm call the baseline x86-64 target makes of it (no SSE4.1
/// rounding instruction): the same value for every `v`, `-0.0` aside (which maps to `0.0`;
/// the raster lookup treats both alike).
#[inline]
fn floor(v: f64) -> f64 {
    // Below 2^52 in magnitude the truncating conversion is exact.
    if v.abs() < 4.0e15 {
        let t = v as i64 as f64;
        if t > v { t - 1.0 } else { t }
    } else {
        v.floor()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn fast_floor_is_floor() {
        for v in [
            0.0,
            0.3,
            1.0,
            1.5,
            -0.3,
            -1.0,
            -1.5,
            -2.0,
            7.999_999_999,
            -7.000_000_001,
            4.2e15,
            -4.2e15,
            1e300,
            -1e300,
        ] {
            assert_eq!(floor(v), v.floor(), "{v}");
        }
        assert!(floor(f64::NAN).is_nan());
        assert_eq!(floor(f64::NEG_INFINITY), f64::NEG_INFINITY);
        let mut x = -1000.0f64;
        while x < 1000.0 {
            assert_eq!(floor(x), x.floor(), "{x}");
            x += 0.123_456_7;
        }
    }

    #[test]
    fn network_is_connected_and_keeps_two_streets_per_junction() {
        let cfg = WorldConfig {
            street_removal_probability: 0.6,
            ..WorldConfig::default()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let net = Network::generate(&cfg, &mut rng, 3).unwrap();
        let n = net.adjacency.len();
        assert_eq!(n, 49);
        assert!(net.streets.len() < 84, "with p = 0.6 some street must go");
        assert!(net.adjacency.iter().all(|a| a.len() >= 2));
        let edges: Vec<_> = net.streets.iter().map(|s| (s.a, s.b)).collect();
        assert!(connected(n, &edges, &vec![true; edges.len()]));
        assert!(
            net.streets.iter().any(|s| s.line.points().len() > 2),
            "no curve"
        );
        for s in &net.streets {
            assert!(s.line.length() >= cfg.block_size[0] - 2.0 * cfg.junction_jitter - 1.0);
        }
    }

    #[test]
    fn road_map_margins_are_distances_to_the_kerb() {
        let street = Street {
            a: 0,
            b: 1,
            line: Polyline::new(vec![[0.0, 0.0], [100.0, 0.0]]),
            half_width: 4.0,
            sidewalk_width: 2.0,
            kerb_height: 0.12,
            parking: false,
            asphalt: 1.0,
        };
        let map = RoadMap::build(&[street], [-20.0, -20.0], [120.0, 20.0], 0.5, 8.0);
        let c = map.get(50.1, 1.1);
        assert!((c.margin - (1.25 - 4.0)).abs() < 1e-5, "{c:?}");
        assert!((c.offset - 1.25).abs() < 1e-5);
        assert_eq!(c.street, 0);
        let c = map.get(50.1, -6.1);
        assert!((c.margin - 2.25).abs() < 1e-5 && c.offset < 0.0);
        assert!(map.get(50.0, 15.0).margin.is_infinite());
        assert!(map.get(500.0, 0.0).margin.is_infinite());
    }
}
