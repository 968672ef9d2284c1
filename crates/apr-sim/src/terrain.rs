//! The ground: a heightfield over a regular grid, Z-up, with an exact ray cast.
//!
//! Each grid cell is split into two triangles along its (0,0)–(1,1) diagonal, so the surface
//! is continuous and piecewise planar; heights between vertices, the vehicle's wheel contacts
//! and ray hits all use the same triangles. The ray cast walks a two-level grid (tiles of
//! `TILE` × `TILE` cells, then cells, both by Amanatides–Woo traversal) and skips every tile
//! and cell whose highest vertex lies below the ray, so a ray sees only the few cells where it
//! actually comes down to the ground. Before walking, the ray skips the stretch where it
//! cannot touch the ground at all: within the 3 × 3 tiles around its origin no vertex is
//! higher than a precomputed maximum, so a descending ray starts where it drops below that
//! height (or leaves that neighbourhood). This replaces parry's `HeightField` (Y-up, and tests
//! two triangles in every cell the ray crosses), which would dominate the scan time.

use rayon::prelude::*;

use crate::sectors::{SECTORS, for_each_sector, sector_span};

/// Cells per tile side of the coarse level.
const TILE: usize = 8;
/// Radial width of a [`Horizon`] band \[m\].
const BAND: f32 = 2.0;

/// The ground as seen from one viewpoint: per azimuth sector and per 2 m band of horizontal
/// distance, the highest terrain vertex there. A ray can only touch the ground in the first
/// band of its sector where it comes down to that height, so the exact cell walk starts there.
#[derive(Debug, Clone, Default)]
pub(crate) struct Horizon {
    origin: [f32; 3],
    num_bands: usize,
    /// `SECTORS × num_bands`, sector-major.
    max: Vec<f32>,
    /// Running maximum of `max` over each sector's bands: `max_upto[k][b] = max(max[k][..=b])`.
    max_upto: Vec<f32>,
}

/// A Z-up heightfield.
#[derive(Debug, Clone)]
pub(crate) struct Terrain {
    x0: f32,
    y0: f32,
    cell: f32,
    nx: usize,
    ny: usize,
    /// Vertex heights, `(nx + 1) × (ny + 1)`, row-major by y.
    h: Vec<f32>,
    cell_max: Vec<f32>,
    ntx: usize,
    nty: usize,
    tile_max: Vec<f32>,
    /// Per tile, the maximum over it and its 8 neighbours.
    around_max: Vec<f32>,
    max_height: f32,
    /// `cell` and the tile side for the grid walks.
    cell_side: Side,
    tile_side: Side,
}

/// The side of a grid's square cells, with its reciprocal when that is a power of two: then
/// `x / len` and `x · (1 / len)` are the rounding of the same real number, so the walk may
/// multiply instead of dividing and get the same bits.
#[derive(Debug, Clone, Copy)]
struct Side {
    len: f32,
    recip: Option<f32>,
}

impl Side {
    fn new(len: f32) -> Side {
        // A normal power of two has a zero mantissa; its reciprocal is exact (and normal).
        let pow2 = len.is_normal() && len > 0.0 && len.to_bits() & 0x007f_ffff == 0;
        Side {
            len,
            recip: pow2.then(|| 1.0 / len),
        }
    }

    /// `x / len`.
    #[inline]
    fn div(self, x: f32) -> f32 {
        match self.recip {
            Some(r) => x * r,
            None => x / self.len,
        }
    }
}

impl Terrain {
    /// A heightfield of `nx × ny` cells of side `cell` \[m\] whose vertex `(i, j)` lies at
    /// `(x0 + i·cell, y0 + j·cell, heights[j·(nx+1) + i])`.
    pub(crate) fn new(x0: f32, y0: f32, cell: f32, nx: usize, ny: usize, h: Vec<f32>) -> Terrain {
        assert_eq!(h.len(), (nx + 1) * (ny + 1), "heightfield size");
        let stride = nx + 1;
        let mut cell_max = vec![f32::NEG_INFINITY; nx * ny];
        for j in 0..ny {
            for i in 0..nx {
                let v = [
                    h[j * stride + i],
                    h[j * stride + i + 1],
                    h[(j + 1) * stride + i],
                    h[(j + 1) * stride + i + 1],
                ];
                cell_max[j * nx + i] = v.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            }
        }
        let ntx = nx.div_ceil(TILE);
        let nty = ny.div_ceil(TILE);
        let mut tile_max = vec![f32::NEG_INFINITY; ntx * nty];
        for j in 0..ny {
            for i in 0..nx {
                let t = (j / TILE) * ntx + i / TILE;
                tile_max[t] = tile_max[t].max(cell_max[j * nx + i]);
            }
        }
        let mut around_max = vec![f32::NEG_INFINITY; ntx * nty];
        for tj in 0..nty {
            for ti in 0..ntx {
                let mut m = f32::NEG_INFINITY;
                for nj in tj.saturating_sub(1)..=(tj + 1).min(nty - 1) {
                    for ni in ti.saturating_sub(1)..=(ti + 1).min(ntx - 1) {
                        m = m.max(tile_max[nj * ntx + ni]);
                    }
                }
                around_max[tj * ntx + ti] = m;
            }
        }
        let max_height = tile_max.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        Terrain {
            x0,
            y0,
            cell,
            nx,
            ny,
            h,
            cell_max,
            ntx,
            nty,
            tile_max,
            around_max,
            max_height,
            cell_side: Side::new(cell),
            tile_side: Side::new(cell * TILE as f32),
        }
    }

    /// The horizon of `origin` up to `range` \[m\] of horizontal distance.
    pub(crate) fn horizon(&self, origin: [f32; 3], range: f32) -> Horizon {
        let num_bands = (range / BAND).ceil() as usize + 1;
        let reach = range + self.cell;
        let to_i = |v: f32, v0: f32, n: usize| (((v - v0) / self.cell).max(0.0) as usize).min(n);
        let i0 = to_i(origin[0] - reach, self.x0, self.nx);
        let i1 = to_i(origin[0] + reach, self.x0, self.nx);
        let j0 = to_i(origin[1] - reach, self.y0, self.ny);
        let j1 = to_i(origin[1] + reach, self.y0, self.ny);
        let half_diag = self.cell * std::f32::consts::FRAC_1_SQRT_2;
        // Rows in parallel, each worker into its own table, merged by `max`: exact and
        // order-independent, so the horizon does not depend on the threads.
        let row = |mut max: Vec<f32>, j: usize| {
            for i in i0..i1 {
                let cx = self.x0 + (i as f32 + 0.5) * self.cell - origin[0];
                let cy = self.y0 + (j as f32 + 0.5) * self.cell - origin[1];
                let r = (cx * cx + cy * cy).sqrt();
                let r_min = (r - half_diag).max(0.0);
                if r_min > range {
                    continue;
                }
                let b0 = (r_min / BAND) as usize;
                let b1 = (((r + half_diag) / BAND) as usize).min(num_bands - 1);
                let top = self.cell_max[j * self.nx + i];
                for_each_sector(sector_span(cx, cy, half_diag), |k| {
                    for m in &mut max[k * num_bands + b0..=k * num_bands + b1] {
                        *m = m.max(top);
                    }
                });
            }
            max
        };
        let empty = || vec![f32::NEG_INFINITY; SECTORS * num_bands];
        let max = (j0..j1)
            .into_par_iter()
            .with_min_len(16)
            .fold(empty, row)
            .reduce(empty, |mut a, b| {
                for (x, y) in a.iter_mut().zip(b) {
                    *x = x.max(y);
                }
                a
            });
        let mut max_upto = max.clone();
        if num_bands > 0 {
            for sector in max_upto.chunks_mut(num_bands) {
                for b in 1..num_bands {
                    sector[b] = sector[b].max(sector[b - 1]);
                }
            }
        }
        Horizon {
            origin,
            num_bands,
            max,
            max_upto,
        }
    }

    /// [`Terrain::cast`] for a ray from `horizon`'s origin in azimuth sector `sector`.
    pub(crate) fn cast_seen(
        &self,
        horizon: &Horizon,
        sector: usize,
        o: [f32; 3],
        d: [f32; 3],
        t_max: f32,
    ) -> Option<(f32, [f32; 3])> {
        debug_assert!((o[0] - horizon.origin[0]).abs() < 1e-3);
        let horiz = (d[0] * d[0] + d[1] * d[1]).sqrt();
        if horiz < 1e-6 || horizon.num_bands == 0 {
            return self.cast(o, d, t_max);
        }
        let nb = horizon.num_bands;
        let bands = &horizon.max[sector * nb..(sector + 1) * nb];
        let per_band = BAND / horiz;
        // Most rays that end at an object (shallow rays to walls, cars) stay above every band
        // they reach: skip the band loop below, with exactly its outcome. Bands past `reach`
        // start at `ta ≥ t_max` (margin of two bands, 4 m, against roundings of ~1e-5 m),
        // so the loop looks at none beyond it. Every band it looks at has `z_low ≥ z_min`:
        // a descending ray's `z_low` uses `tb ≤ t_max`, a rising one's `ta ≥ 0`, and the
        // roundings of `d·t` and `o + ·` are monotone. So none triggers when `z_min` exceeds
        // their maximum: the loop returns `None` at the first band with `ta ≥ t_max` (band
        // `reach + 1` at the latest, or the last band) or else walks past the bands. NaN
        // bounds fail the comparison and take the loop.
        let reach = ((t_max * horiz / BAND) as usize)
            .saturating_add(2)
            .min(nb - 1);
        let z_min = o[2].min(o[2] + d[2] * t_max);
        if z_min > horizon.max_upto[sector * nb + reach] {
            if reach < nb - 1 || (nb - 1) as f32 * per_band >= t_max {
                return None;
            }
            return self.cast_from(o, d, nb as f32 * per_band, t_max);
        }
        self.walk_bands(bands, per_band, o, d, t_max)
    }

    /// The band loop of [`Terrain::cast_seen`]: the ground walk starts at the first band
    /// (`per_band` of ray parameter each) whose lowest ray point is not above the band's top.
    fn walk_bands(
        &self,
        bands: &[f32],
        per_band: f32,
        o: [f32; 3],
        d: [f32; 3],
        t_max: f32,
    ) -> Option<(f32, [f32; 3])> {
        for (b, &top) in bands.iter().enumerate() {
            let ta = b as f32 * per_band;
            if ta >= t_max {
                return None;
            }
            let tb = (ta + per_band).min(t_max);
            let z_low = o[2] + d[2] * if d[2] < 0.0 { tb } else { ta };
            if z_low <= top {
                return self.cast_from(o, d, ta, t_max);
            }
        }
        // Beyond the horizon's bands: walk the rest.
        self.cast_from(o, d, bands.len() as f32 * per_band, t_max)
    }

    /// Where a ray from `o` along `d` can first touch the ground: it cannot while it stays
    /// above every vertex of the 3 × 3 tiles around its origin's tile and inside them.
    fn first_contact(&self, o: [f32; 3], d: [f32; 3]) -> f32 {
        let tile = self.cell * TILE as f32;
        let gx = (o[0] - self.x0) / tile;
        let gy = (o[1] - self.y0) / tile;
        if !(gx >= 0.0 && gy >= 0.0 && gx < self.ntx as f32 && gy < self.nty as f32) {
            return 0.0;
        }
        let (ti, tj) = (gx as usize, gy as usize);
        let top = self.around_max[tj * self.ntx + ti];
        let above = o[2] - top;
        if above <= 0.0 {
            return 0.0;
        }
        // Distance from the origin to the border of the 3 × 3 block (clipped to the grid,
        // beyond which nothing is hit anyway).
        let bx0 = ti.saturating_sub(1) as f32;
        let bx1 = ((ti + 2).min(self.ntx)) as f32;
        let by0 = tj.saturating_sub(1) as f32;
        let by1 = ((tj + 2).min(self.nty)) as f32;
        let r_safe = tile * (gx - bx0).min(bx1 - gx).min(gy - by0).min(by1 - gy);
        let horiz = (d[0] * d[0] + d[1] * d[1]).sqrt();
        let t_leave = if horiz > 0.0 {
            r_safe / horiz
        } else {
            f32::INFINITY
        };
        let t_below = if d[2] < 0.0 {
            above / -d[2]
        } else {
            f32::INFINITY
        };
        t_leave.min(t_below)
    }

    /// The vertex heights' range \[m\].
    #[cfg(test)]
    pub(crate) fn height_range(&self) -> (f32, f32) {
        let lo = self.h.iter().copied().fold(f32::INFINITY, f32::min);
        let hi = self.h.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        (lo, hi)
    }

    fn vertex(&self, i: usize, j: usize) -> f32 {
        self.h[j * (self.nx + 1) + i]
    }

    /// Ground height at `(x, y)` \[m\]; outside the grid, the height of the nearest border point.
    pub(crate) fn height_at(&self, x: f64, y: f64) -> f64 {
        let cell = f64::from(self.cell);
        let gx = ((x - f64::from(self.x0)) / cell).clamp(0.0, self.nx as f64);
        let gy = ((y - f64::from(self.y0)) / cell).clamp(0.0, self.ny as f64);
        // Truncation is the floor of these non-negative values.
        let i = (gx as usize).min(self.nx - 1);
        let j = (gy as usize).min(self.ny - 1);
        let u = gx - i as f64;
        let v = gy - j as f64;
        let h00 = f64::from(self.vertex(i, j));
        let h10 = f64::from(self.vertex(i + 1, j));
        let h01 = f64::from(self.vertex(i, j + 1));
        let h11 = f64::from(self.vertex(i + 1, j + 1));
        if u >= v {
            h00 + u * (h10 - h00) + v * (h11 - h10)
        } else {
            h00 + v * (h01 - h00) + u * (h11 - h01)
        }
    }

    /// The first intersection of the ray `o + t·d` (`d` of unit length) with the ground for
    /// `t` in `[0, t_max]`: distance \[m\] and upward unit normal.
    pub(crate) fn cast(&self, o: [f32; 3], d: [f32; 3], t_max: f32) -> Option<(f32, [f32; 3])> {
        // Nothing to hit if the ray stays above the highest vertex.
        if o[2].min(o[2] + d[2] * t_max) > self.max_height {
            return None;
        }
        self.cast_from(o, d, self.first_contact(o, d), t_max)
    }

    /// The first intersection for `t` in `[t_start, t_max]`, the ray known not to touch the
    /// ground before `t_start`.
    fn cast_from(
        &self,
        o: [f32; 3],
        d: [f32; 3],
        t_start: f32,
        t_max: f32,
    ) -> Option<(f32, [f32; 3])> {
        if t_start >= t_max || o[2].min(o[2] + d[2] * t_max) > self.max_height {
            return None;
        }
        // Long spans walk tiles and only descend into those the ray can touch; short ones
        // (most rays, once the start is skipped ahead) walk cells directly.
        let horiz = (d[0] * d[0] + d[1] * d[1]).sqrt();
        let tile = self.cell * TILE as f32;
        // The reciprocals every grid walk of this ray would compute (unused where `d` is 0).
        let inv_d = [1.0 / d[0], 1.0 / d[1]];
        let mut result = None;
        if (t_max - t_start) * horiz <= 2.0 * tile {
            self.walk_cells(
                o,
                d,
                inv_d,
                t_start,
                t_max,
                0,
                0,
                self.nx,
                self.ny,
                &mut result,
            );
            return result;
        }
        traverse(
            [o[0], o[1]],
            [d[0], d[1]],
            inv_d,
            t_start,
            t_max,
            [self.x0, self.y0],
            self.tile_side,
            [self.ntx, self.nty],
            |ti, tj, ta, tb| {
                let z_low = o[2] + d[2] * if d[2] < 0.0 { tb } else { ta };
                if z_low > self.tile_max[tj * self.ntx + ti] {
                    return false;
                }
                let (ci0, cj0) = (ti * TILE, tj * TILE);
                let ncx = TILE.min(self.nx - ci0);
                let ncy = TILE.min(self.ny - cj0);
                self.walk_cells(o, d, inv_d, ta, tb, ci0, cj0, ncx, ncy, &mut result)
            },
        );
        result
    }

    /// Walks the cells of the block `[ci0, ci0 + ncx) × [cj0, cj0 + ncy)` along the ray for
    /// `t` in `[ta, tb]`; stores the first hit in `result` and returns whether there was one.
    fn walk_cells(
        &self,
        o: [f32; 3],
        d: [f32; 3],
        inv_d: [f32; 2],
        ta: f32,
        tb: f32,
        ci0: usize,
        cj0: usize,
        ncx: usize,
        ncy: usize,
        result: &mut Option<(f32, [f32; 3])>,
    ) -> bool {
        let origin = [
            self.x0 + ci0 as f32 * self.cell,
            self.y0 + cj0 as f32 * self.cell,
        ];
        traverse(
            [o[0], o[1]],
            [d[0], d[1]],
            inv_d,
            ta,
            tb,
            origin,
            self.cell_side,
            [ncx, ncy],
            |ci, cj, ca, cb| {
                let (i, j) = (ci0 + ci, cj0 + cj);
                let z_low = o[2] + d[2] * if d[2] < 0.0 { cb } else { ca };
                if z_low > self.cell_max[j * self.nx + i] {
                    return false;
                }
                *result = self.cell_hit(i, j, o, d, ca, cb);
                result.is_some()
            },
        );
        result.is_some()
    }

    /// The ray's intersection with the two triangles of cell `(i, j)` for `t` in `[ca, cb]`.
    fn cell_hit(
        &self,
        i: usize,
        j: usize,
        o: [f32; 3],
        d: [f32; 3],
        ca: f32,
        cb: f32,
    ) -> Option<(f32, [f32; 3])> {
        // A margin so that rounding at cell borders cannot open a gap between neighbours.
        const EPS: f32 = 1e-4;
        let (ca, cb) = (ca - EPS, cb + EPS);
        let xc = self.x0 + i as f32 * self.cell;
        let yc = self.y0 + j as f32 * self.cell;
        let inv = 1.0 / self.cell;
        let h00 = self.vertex(i, j);
        let h10 = self.vertex(i + 1, j);
        let h01 = self.vertex(i, j + 1);
        let h11 = self.vertex(i + 1, j + 1);
        let u = |t: f32| (o[0] + d[0] * t - xc) * inv;
        let v = |t: f32| (o[1] + d[1] * t - yc) * inv;
        // Height of the triangle holding (u, v) — the lower-right one when u >= v.
        let tri_h = |lower: bool, uu: f32, vv: f32| {
            if lower {
                h00 + uu * (h10 - h00) + vv * (h11 - h10)
            } else {
                h00 + vv * (h01 - h00) + uu * (h11 - h01)
            }
        };
        let mut bounds = [ca, cb, cb];
        let mut num = 2;
        let ddiff = d[0] - d[1];
        if ddiff != 0.0 {
            let td = ((o[1] - yc) - (o[0] - xc)) / ddiff;
            if td > ca && td < cb {
                bounds = [ca, td, cb];
                num = 3;
            }
        }
        for k in 0..num - 1 {
            let (a, b) = (bounds[k], bounds[k + 1]);
            let m = 0.5 * (a + b);
            let lower = u(m) >= v(m);
            let fa = o[2] + d[2] * a - tri_h(lower, u(a), v(a));
            if fa <= 0.0 {
                return Some((a.max(0.0), self.normal(lower, h00, h10, h01, h11)));
            }
            let fb = o[2] + d[2] * b - tri_h(lower, u(b), v(b));
            if fb <= 0.0 {
                let t = a + (b - a) * fa / (fa - fb);
                return Some((t, self.normal(lower, h00, h10, h01, h11)));
            }
        }
        None
    }

    fn normal(&self, lower: bool, h00: f32, h10: f32, h01: f32, h11: f32) -> [f32; 3] {
        let (hx, hy) = if lower {
            (h10 - h00, h11 - h10)
        } else {
            (h11 - h01, h01 - h00)
        };
        let (hx, hy) = (self.cell_side.div(hx), self.cell_side.div(hy));
        let n = (hx * hx + hy * hy + 1.0).sqrt();
        [-hx / n, -hy / n, 1.0 / n]
    }
}

/// Visits, in order along the ray `o + t·d` (2-D), the cells of an `n[0] × n[1]` grid with
/// lower corner `g0` and square cells of side `cell` that the ray crosses for `t` in
/// `[t0, t1]`, calling `visit(i, j, t_enter, t_exit)` until it returns `true`. `inv_d` is
/// `1 / d`, per axis.
fn traverse(
    o: [f32; 2],
    d: [f32; 2],
    inv_d: [f32; 2],
    t0: f32,
    t1: f32,
    g0: [f32; 2],
    side: Side,
    n: [usize; 2],
    mut visit: impl FnMut(usize, usize, f32, f32) -> bool,
) {
    let cell = side.len;
    let (mut ta, mut tb) = (t0, t1);
    for a in 0..2 {
        let lo = g0[a];
        let hi = g0[a] + n[a] as f32 * cell;
        if d[a] == 0.0 {
            if o[a] < lo || o[a] > hi {
                return;
            }
        } else {
            let inv = inv_d[a];
            let (s0, s1) = ((lo - o[a]) * inv, (hi - o[a]) * inv);
            ta = ta.max(s0.min(s1));
            tb = tb.min(s0.max(s1));
        }
    }
    if ta >= tb || ta.is_nan() || tb.is_nan() {
        return;
    }
    let mut idx = [0usize; 2];
    let mut step = [0isize; 2];
    let mut t_next = [f32::INFINITY; 2];
    for a in 0..2 {
        let p = o[a] + d[a] * ta;
        // `as usize` truncates (the floor of a non-negative value) and maps NaN to 0.
        idx[a] = (side.div(p - g0[a]).max(0.0) as usize).min(n[a] - 1);
        if d[a] > 0.0 {
            step[a] = 1;
            t_next[a] = (g0[a] + (idx[a] + 1) as f32 * cell - o[a]) / d[a];
        } else if d[a] < 0.0 {
            step[a] = -1;
            t_next[a] = (g0[a] + idx[a] as f32 * cell - o[a]) / d[a];
        }
    }
    // The steps `cell / |d|`, divided out on an axis's first step only: most walks end in
    // their first cell or two.
    let mut t_delta = [f32::NAN; 2];
    let mut t = ta;
    loop {
        let axis = usize::from(t_next[1] < t_next[0]);
        let t_exit = t_next[axis].min(tb);
        if visit(idx[0], idx[1], t, t_exit) || t_exit >= tb {
            return;
        }
        let next = idx[axis] as isize + step[axis];
        if next < 0 || next as usize >= n[axis] {
            return;
        }
        idx[axis] = next as usize;
        if t_delta[axis].is_nan() {
            // The axis steps, so `d[axis]` is not 0.
            t_delta[axis] = if d[axis] > 0.0 {
                cell / d[axis]
            } else {
                -cell / d[axis]
            };
        }
        t_next[axis] += t_delta[axis];
        t = t_exit;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A tilted plane z = 0.1 x − 0.05 y + 1 sampled on a 50 × 40 grid of 2 m cells.
    fn plane() -> Terrain {
        let (nx, ny, cell) = (50, 40, 2.0f32);
        let mut h = Vec::new();
        for j in 0..=ny {
            for i in 0..=nx {
                let (x, y) = (-20.0 + i as f32 * cell, -30.0 + j as f32 * cell);
                h.push(0.1 * x - 0.05 * y + 1.0);
            }
        }
        Terrain::new(-20.0, -30.0, cell, nx, ny, h)
    }

    #[test]
    fn rays_hit_a_tilted_plane_exactly() {
        let t = plane();
        let o = [1.0f32, 2.0, 5.0];
        for k in 0..200 {
            let az = k as f32 * 0.0314;
            let el = -0.05 - 0.004 * k as f32;
            let d = [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()];
            let got = t.cast(o, d, 200.0);
            // Analytic: o_z + t d_z = 0.1 (o_x + t d_x) − 0.05 (o_y + t d_y) + 1.
            let denom = d[2] - 0.1 * d[0] + 0.05 * d[1];
            let tt = (0.1 * o[0] - 0.05 * o[1] + 1.0 - o[2]) / denom;
            let p = [o[0] + tt * d[0], o[1] + tt * d[1]];
            let inside = p[0] > -20.0 && p[0] < 80.0 && p[1] > -30.0 && p[1] < 50.0;
            if tt > 0.0 && tt < 200.0 && inside {
                let (g, n) = got.unwrap_or_else(|| panic!("ray {k} missed, expected t = {tt}"));
                assert!((g - tt).abs() < 1e-3 * tt.max(1.0), "ray {k}: {g} vs {tt}");
                let nn = (0.01f32 + 0.0025 + 1.0).sqrt();
                assert!((n[0] + 0.1 / nn).abs() < 1e-5 && (n[2] - 1.0 / nn).abs() < 1e-5);
            } else {
                assert!(got.is_none(), "ray {k} hit outside the grid");
            }
        }
        // Rays pointing up never hit.
        assert!(t.cast(o, [0.0, 0.6, 0.8], 200.0).is_none());
        // The range limit is honoured.
        assert!(t.cast(o, [0.0, 0.0, -1.0], 3.0).is_none());
        let (g, _) = t.cast(o, [0.0, 0.0, -1.0], 10.0).unwrap();
        assert!((g - (5.0 - (0.1 - 0.1 + 1.0))).abs() < 1e-4);
    }

    #[test]
    fn height_at_interpolates_the_triangles() {
        let t = plane();
        for (x, y) in [(0.3, 0.7), (13.1, -7.9), (-19.5, 49.0)] {
            let want = 0.1 * x - 0.05 * y + 1.0;
            assert!((t.height_at(x, y) - want).abs() < 1e-5, "{x} {y}");
        }
        // Clamped outside.
        assert!((t.height_at(-100.0, -30.0) - t.height_at(-20.0, -30.0)).abs() < 1e-9);
        let (lo, hi) = t.height_range();
        assert!(lo < hi);
    }

    #[test]
    fn bumpy_terrain_matches_brute_force_marching() {
        let (nx, ny, cell) = (30, 30, 1.0f32);
        let mut h = Vec::new();
        for j in 0..=ny {
            for i in 0..=nx {
                h.push(((i * 7 + j * 13) % 11) as f32 * 0.15);
            }
        }
        let t = Terrain::new(0.0, 0.0, cell, nx, ny, h);
        let o = [15.2f32, 14.7, 3.0];
        let horizon = t.horizon(o, 40.0);
        for k in 0..300 {
            let az = k as f32 * 0.021;
            let el = -0.08 - 0.003 * k as f32;
            let d = [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()];
            // March in 1 mm steps.
            let mut brute = None;
            let mut s = 0.0f32;
            while s < 40.0 {
                let (x, y, z) = (o[0] + d[0] * s, o[1] + d[1] * s, o[2] + d[2] * s);
                if !(0.0..30.0).contains(&x) || !(0.0..30.0).contains(&y) {
                    break;
                }
                if z <= t.height_at(f64::from(x), f64::from(y)) as f32 {
                    brute = Some(s);
                    break;
                }
                s += 0.001;
            }
            let got = t.cast(o, d, 40.0).map(|g| g.0);
            let seen = t.cast_seen(&horizon, crate::sectors::sector_of(d[0], d[1]), o, d, 40.0);
            match (seen, got) {
                (Some(a), Some(b)) => assert!((a.0 - b).abs() < 1e-4, "ray {k}: {a:?} vs {b}"),
                (None, None) => {}
                other => panic!("ray {k}: horizon and plain casts differ: {other:?}"),
            }
            match (brute, got) {
                (Some(b), Some(g)) => assert!((b - g).abs() < 0.01, "ray {k}: {b} vs {g}"),
                (None, None) => {}
                other => panic!("ray {k}: {other:?}"),
            }
        }
    }

    /// `cast_seen` before its skip of the band loop: the loop alone.
    fn cast_seen_by_loop(
        t: &Terrain,
        horizon: &Horizon,
        sector: usize,
        o: [f32; 3],
        d: [f32; 3],
        t_max: f32,
    ) -> Option<(f32, [f32; 3])> {
        let horiz = (d[0] * d[0] + d[1] * d[1]).sqrt();
        if horiz < 1e-6 || horizon.num_bands == 0 {
            return t.cast(o, d, t_max);
        }
        let nb = horizon.num_bands;
        let bands = &horizon.max[sector * nb..(sector + 1) * nb];
        t.walk_bands(bands, BAND / horiz, o, d, t_max)
    }

    #[test]
    fn skipping_the_band_loop_changes_no_bit() {
        // Hilly ground of 2 m cells (the town's), higher than the sensor in places.
        let (nx, ny, cell) = (120, 110, 2.0f32);
        let mut h = Vec::new();
        for j in 0..=ny {
            for i in 0..=nx {
                let (x, y) = (i as f32 * cell, j as f32 * cell);
                h.push(
                    1.5 * (x * 0.03).sin()
                        + 0.8 * (y * 0.05).cos()
                        + ((i * 7 + j * 13) % 5) as f32 * 0.05,
                );
            }
        }
        let t = Terrain::new(0.0, 0.0, cell, nx, ny, h);
        let bits = |r: Option<(f32, [f32; 3])>| r.map(|(a, n)| (a.to_bits(), n.map(f32::to_bits)));
        let mut skipped = 0;
        for o in [[118.3f32, 104.9, 1.9], [40.2, 30.7, 3.5], [5.0, 200.0, 0.4]] {
            let horizon = t.horizon(o, 120.0);
            for k in 0..720 {
                let az = k as f32 * 0.008_73;
                for e in 0..40 {
                    let el = (3.0 - e as f32 * 0.8).to_radians();
                    let d = [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()];
                    let sector = crate::sectors::sector_of(d[0], d[1]);
                    for t_max in [0.5f32, 3.0, 7.7, 19.0, 42.0, 80.0, 120.0] {
                        let got = t.cast_seen(&horizon, sector, o, d, t_max);
                        let want = cast_seen_by_loop(&t, &horizon, sector, o, d, t_max);
                        assert_eq!(bits(got), bits(want), "o {o:?} d {d:?} t_max {t_max}");
                        let nb = horizon.num_bands;
                        let horiz = (d[0] * d[0] + d[1] * d[1]).sqrt();
                        let reach = ((t_max * horiz / BAND) as usize)
                            .saturating_add(2)
                            .min(nb - 1);
                        skipped += usize::from(
                            o[2].min(o[2] + d[2] * t_max) > horizon.max_upto[sector * nb + reach],
                        );
                    }
                }
            }
        }
        // The skip is taken often (not a vacuous test).
        assert!(skipped > 10_000, "{skipped}");
    }
}
