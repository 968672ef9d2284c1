//! Azimuth sectors around a viewpoint: how a frame's rays are sorted for casting.
//!
//! All rays of a frame leave the sensor; a ray can only meet what overlaps its own azimuth.
//! The circle is cut into [`SECTORS`] equal sectors, and every object (and terrain cell) is
//! listed in the sectors its footprint may overlap: the sectors within `asin(R / r)` of the
//! direction of its centre, where `r` is the centre's distance and `R` the footprint's
//! half-diagonal (a conservative bound), or every sector when `r ≤ R + 1 m`.

use std::f32::consts::{PI, TAU};

/// Number of azimuth sectors.
pub(crate) const SECTORS: usize = 128;

/// The sector of the azimuth of direction `(dx, dy)`: [`sector_exact`]'s value, found without
/// the `atan2f` call for every direction not within a thousandth of a sector of a border.
#[inline]
pub(crate) fn sector_of(dx: f32, dy: f32) -> usize {
    sector_estimate(dx, dy).unwrap_or_else(|| sector_exact(dx, dy))
}

/// The sector of the azimuth of direction `(dx, dy)`, by definition.
pub(crate) fn sector_exact(dx: f32, dy: f32) -> usize {
    let a = dy.atan2(dx); // (−π, π]
    (((a + PI) * (SECTORS as f32 / TAU)) as usize).min(SECTORS - 1)
}

/// [`sector_exact`] where it is certain: the position `(a + π)·SECTORS/τ` in `f64` from a
/// polynomial arctangent (Abramowitz & Stegun 4.4.49, error below 2e-8 rad), and a sector
/// when that position lies more than [`BORDER`] from every integer. `sector_exact`'s
/// position differs from it by less than 3e-5: `atan2f`'s error (about an ULP, 2.4e-7 rad
/// near π), the `f32` roundings of the sum and the product (up to an ULP of 128, 7.6e-6)
/// and the polynomial's error, times `SECTORS/τ ≈ 20.4` where they are angles. `None`
/// near borders, at the ±π seam, for zero and non-finite directions.
#[inline]
fn sector_estimate(dx: f32, dy: f32) -> Option<usize> {
    const BORDER: f64 = 1e-3;
    let (x, y) = (f64::from(dx), f64::from(dy));
    let (ax, ay) = (x.abs(), y.abs());
    let (lo, hi) = if ay > ax { (ax, ay) } else { (ay, ax) };
    // Zero, NaN and infinite components go to the exact path.
    if !(hi > 0.0 && hi < f64::INFINITY) {
        return None;
    }
    let r = lo / hi;
    let r2 = r * r;
    let p = (-0.002_866_225_7f64)
        .mul_add_plain(r2, 0.016_165_736_7)
        .mul_add_plain(r2, -0.042_909_613_8)
        .mul_add_plain(r2, 0.075_289_640_0)
        .mul_add_plain(r2, -0.106_562_639_3)
        .mul_add_plain(r2, 0.142_088_994_4)
        .mul_add_plain(r2, -0.199_935_508_5)
        .mul_add_plain(r2, 0.333_331_452_8);
    let mut a = r - r * r2 * p;
    if ay > ax {
        a = std::f64::consts::FRAC_PI_2 - a;
    }
    if x < 0.0 {
        a = std::f64::consts::PI - a;
    }
    if y < 0.0 {
        a = -a;
    }
    let v = (a + std::f64::consts::PI) * (SECTORS as f64 / std::f64::consts::TAU);
    let (below, above) = (v - BORDER, v + BORDER);
    // Truncation is the floor of these non-negative values.
    (below > 0.0 && above < SECTORS as f64 && below as usize == above as usize)
        .then_some(below as usize)
}

/// `a · b + c` with two roundings (no fused multiply-add, whose absence on the baseline
/// target would make it a libm call).
trait MulAddPlain {
    fn mul_add_plain(self, b: Self, c: Self) -> Self;
}

impl MulAddPlain for f64 {
    #[inline]
    fn mul_add_plain(self, b: f64, c: f64) -> f64 {
        self * b + c
    }
}

/// The sectors a footprint of half-diagonal `radius` centred at `(cx, cy)` (relative to the
/// viewpoint) may overlap, as an inclusive range to be taken modulo [`SECTORS`], or `None`
/// for all of them.
pub(crate) fn sector_span(cx: f32, cy: f32, radius: f32) -> Option<(i64, i64)> {
    let r = (cx * cx + cy * cy).sqrt();
    if r <= radius + 1.0 {
        return None;
    }
    let half = (radius / r).asin() + 1e-3;
    if half >= PI {
        return None;
    }
    let c = cy.atan2(cx);
    let width = TAU / SECTORS as f32;
    let first = ((c - half + PI) / width).floor() as i64;
    let last = ((c + half + PI) / width).floor() as i64;
    Some((first, last.min(first + SECTORS as i64 - 1)))
}

/// Calls `f` for every sector of `span` (see [`sector_span`]).
pub(crate) fn for_each_sector(span: Option<(i64, i64)>, mut f: impl FnMut(usize)) {
    match span {
        None => (0..SECTORS).for_each(f),
        Some((first, last)) => {
            for k in first..=last {
                f(k.rem_euclid(SECTORS as i64) as usize);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spans_cover_every_direction_that_meets_the_footprint() {
        // A 2 m × 2 m footprint at (10, 3): sample rays through it.
        let (cx, cy, half) = (10.0f32, 3.0f32, 1.0f32);
        let span = sector_span(cx, cy, half * std::f32::consts::SQRT_2);
        let mut listed = [false; SECTORS];
        for_each_sector(span, |k| listed[k] = true);
        for i in 0..=20 {
            for j in 0..=20 {
                let x = cx - half + 0.1 * i as f32;
                let y = cy - half + 0.1 * j as f32;
                assert!(listed[sector_of(x, y)], "({x}, {y})");
            }
        }
        assert!(listed.iter().filter(|&&l| l).count() < 10);
        // Around the viewpoint: everything. Across the ±π seam: both ends.
        assert_eq!(sector_span(0.5, 0.0, 0.3), None);
        let mut seam = [false; SECTORS];
        for_each_sector(sector_span(-10.0, 0.0, 0.5), |k| seam[k] = true);
        assert!(seam[0] && seam[SECTORS - 1]);
        assert_eq!(sector_of(-1.0, -1e-7), 0);
        assert_eq!(sector_of(-1.0, 0.0), SECTORS - 1);
    }

    #[test]
    fn the_estimate_agrees_with_atan2_and_decides_almost_everywhere() {
        let mut decided = 0usize;
        let mut total = 0usize;
        let mut check = |dx: f32, dy: f32| {
            total += 1;
            if let Some(k) = sector_estimate(dx, dy) {
                decided += 1;
                assert_eq!(k, sector_exact(dx, dy), "({dx}, {dy})");
            }
            assert_eq!(sector_of(dx, dy), sector_exact(dx, dy), "({dx}, {dy})");
        };
        // A fine sweep of the circle, horizontal parts of several lengths (tilted rays).
        for i in 0..400_000u32 {
            let a = f64::from(i) * (std::f64::consts::TAU / 400_000.0) - std::f64::consts::PI;
            let len = [1.0, 0.97, 0.4, 0.1][i as usize % 4];
            check((len * a.cos()) as f32, (len * a.sin()) as f32);
        }
        // Right at and around every border, and the axes.
        for k in 0..=SECTORS {
            let a = k as f64 * std::f64::consts::TAU / SECTORS as f64 - std::f64::consts::PI;
            for e in [-1e-3, -1e-5, -1e-7, 0.0, 1e-7, 1e-5, 1e-3] {
                check((a + e).cos() as f32, (a + e).sin() as f32);
            }
        }
        for (dx, dy) in [(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0), (0.0, 0.0)] {
            check(dx, dy);
            check(-dx, -dy);
        }
        assert!(sector_estimate(f32::NAN, 1.0).is_none());
        assert!(decided as f64 > 0.99 * total as f64, "{decided} of {total}");
    }
}
