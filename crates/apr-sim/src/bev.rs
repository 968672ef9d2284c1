//! Bird's-eye views: one or more clouds, each under its pose, drawn from above into an RGB
//! image and encoded as PNG. `apr view` uses it; later crates use it to show registrations.
//!
//! The image covers the clouds' joint extent (x to the right, y up, like a map), at
//! `resolution` metres per pixel or coarser so the longer side stays within `max_pixels`.
//! Each pixel averages the colours of the points that fall into it and is blended over the
//! background by `1 − exp(−count / 1.5)`, so dense structure reads bright and sparse returns
//! faint. Colours are one per cloud ([`ColorMode::PerCloud`]) or a height ramp over the 2nd–98th
//! percentile of z ([`ColorMode::Height`]). Poses can be marked with a cross, and a 10 m
//! scale bar sits in the lower left corner.

use apr_cloud::{PointCloud, Pose};
use nalgebra::Point3;

use crate::{Error, Result};

/// How points are coloured.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ColorMode {
    /// One colour per cloud (a 10-colour palette, repeating).
    PerCloud,
    /// A blue–green–yellow–red ramp over height.
    Height,
}

/// Rendering options.
#[derive(Debug, Clone, PartialEq)]
pub struct BevOptions {
    /// Ground size of one pixel \[m\].
    pub resolution: f64,
    /// Largest image side \[pixels\]; the resolution is coarsened to respect it.
    pub max_pixels: u32,
    /// Point colours.
    pub color: ColorMode,
    /// Border around the clouds' extent \[m\].
    pub margin: f64,
    /// Draw a cross at the origin of every pose.
    pub mark_poses: bool,
    /// Points higher than this above the lowest 2 % of their own cloud are left out, e.g. to
    /// see under tree crowns \[m\]; `None` keeps all. Each cloud has its own floor, so a cloud
    /// placed lower or tilted (a wrong registration) does not cut another one away.
    pub max_height: Option<f64>,
}

impl Default for BevOptions {
    /// 0.1 m per pixel, at most 4000 pixels, coloured per cloud, 2 m margin, poses marked.
    fn default() -> Self {
        BevOptions {
            resolution: 0.1,
            max_pixels: 4000,
            color: ColorMode::PerCloud,
            margin: 2.0,
            mark_poses: true,
            max_height: None,
        }
    }
}

/// An RGB image, row-major from the top row, 3 bytes per pixel.
#[derive(Debug, Clone, PartialEq)]
pub struct BevImage {
    /// Width \[pixels\].
    pub width: u32,
    /// Height \[pixels\].
    pub height: u32,
    /// Ground size of a pixel actually used \[m\].
    pub resolution: f64,
    /// Pixel data.
    pub rgb: Vec<u8>,
}

/// Names of the [`PALETTE`] colours, in order, for legends.
pub const PALETTE_NAMES: [&str; 10] = [
    "blue", "orange", "green", "red", "purple", "brown", "pink", "grey", "olive", "cyan",
];

/// One colour per cloud, in order (matplotlib's tab10).
pub const PALETTE: [[u8; 3]; 10] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
    [188, 189, 34],
    [23, 190, 207],
];

const BACKGROUND: [f64; 3] = [12.0, 12.0, 16.0];

fn ramp(t: f64) -> [f64; 3] {
    // Blue → cyan → green → yellow → red.
    let stops = [
        [40.0, 60.0, 220.0],
        [30.0, 200.0, 230.0],
        [60.0, 210.0, 80.0],
        [240.0, 220.0, 40.0],
        [230.0, 50.0, 40.0],
    ];
    let x = t.clamp(0.0, 1.0) * (stops.len() - 1) as f64;
    let i = (x.floor() as usize).min(stops.len() - 2);
    let f = x - i as f64;
    std::array::from_fn(|c| stops[i][c] + f * (stops[i + 1][c] - stops[i][c]))
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let k = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[k]
}

/// Renders `clouds`, each transformed by its `world_from_cloud` pose.
pub fn render(clouds: &[(&PointCloud, Pose)], opts: &BevOptions) -> Result<BevImage> {
    if !(opts.resolution.is_finite() && opts.resolution > 0.0) {
        return Err(Error::config("resolution", opts.resolution, "must be > 0"));
    }
    if opts.max_pixels < 16 {
        return Err(Error::config(
            "max_pixels",
            opts.max_pixels,
            "must be >= 16",
        ));
    }
    let world: Vec<Vec<[f64; 3]>> = clouds
        .iter()
        .map(|(c, pose)| {
            c.positions()
                .iter()
                .filter(|p| p.iter().all(|v| v.is_finite()))
                .map(|p| {
                    let q = pose * Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
                    [q.x, q.y, q.z]
                })
                .collect()
        })
        .collect();
    let mut zs: Vec<f64> = world.iter().flatten().map(|p| p[2]).collect();
    zs.sort_by(f64::total_cmp);
    let (z_lo, z_hi) = (percentile(&zs, 0.02), percentile(&zs, 0.98));
    let z_cuts: Vec<Option<f64>> = world
        .iter()
        .map(|pts| {
            opts.max_height.map(|h| {
                let mut z: Vec<f64> = pts.iter().map(|p| p[2]).collect();
                z.sort_by(f64::total_cmp);
                if z.is_empty() {
                    f64::INFINITY
                } else {
                    percentile(&z, 0.02) + h
                }
            })
        })
        .collect();
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    let mut extend = |x: f64, y: f64| {
        lo = [lo[0].min(x), lo[1].min(y)];
        hi = [hi[0].max(x), hi[1].max(y)];
    };
    for p in world.iter().flatten() {
        extend(p[0], p[1]);
    }
    if opts.mark_poses {
        for (_, pose) in clouds {
            extend(pose.translation.x, pose.translation.y);
        }
    }
    if !lo[0].is_finite() {
        lo = [-10.0, -10.0];
        hi = [10.0, 10.0];
    }
    let lo = [lo[0] - opts.margin, lo[1] - opts.margin];
    let hi = [hi[0] + opts.margin, hi[1] + opts.margin];
    let span = (hi[0] - lo[0]).max(hi[1] - lo[1]);
    let res = opts.resolution.max(span / f64::from(opts.max_pixels - 1));
    let width = (((hi[0] - lo[0]) / res).ceil() as u32 + 1).min(opts.max_pixels);
    let height = (((hi[1] - lo[1]) / res).ceil() as u32 + 1).min(opts.max_pixels);
    let (w, h) = (width as usize, height as usize);
    let mut sum = vec![[0.0f64; 3]; w * h];
    let mut count = vec![0u32; w * h];
    let pixel = |x: f64, y: f64| -> Option<usize> {
        let i = ((x - lo[0]) / res).floor();
        let j = ((hi[1] - y) / res).floor();
        (i >= 0.0 && j >= 0.0 && (i as usize) < w && (j as usize) < h)
            .then(|| j as usize * w + i as usize)
    };
    for (k, pts) in world.iter().enumerate() {
        let base = PALETTE[k % PALETTE.len()].map(f64::from);
        let z_cut = z_cuts[k];
        for p in pts {
            if z_cut.is_some_and(|zc| p[2] > zc) {
                continue;
            }
            let Some(q) = pixel(p[0], p[1]) else { continue };
            let c = match opts.color {
                ColorMode::PerCloud => base,
                ColorMode::Height => ramp((p[2] - z_lo) / (z_hi - z_lo).max(1e-6)),
            };
            for a in 0..3 {
                sum[q][a] += c[a];
            }
            count[q] += 1;
        }
    }
    let mut rgb = vec![0u8; w * h * 3];
    for q in 0..w * h {
        let alpha = 1.0 - (-f64::from(count[q]) / 1.5).exp();
        for a in 0..3 {
            let mean = if count[q] > 0 {
                sum[q][a] / f64::from(count[q])
            } else {
                0.0
            };
            rgb[3 * q + a] = (BACKGROUND[a] * (1.0 - alpha) + mean * alpha).round() as u8;
        }
    }
    let mut img = BevImage {
        width,
        height,
        resolution: res,
        rgb,
    };
    if opts.mark_poses {
        for (_, pose) in clouds {
            if let Some(q) = pixel(pose.translation.x, pose.translation.y) {
                let (cx, cy) = ((q % w) as i64, (q / w) as i64);
                let arm = 6;
                for d in -arm..=arm {
                    img.put(cx + d, cy, [255, 255, 255]);
                    img.put(cx, cy + d, [255, 255, 255]);
                }
            }
        }
    }
    // Scale bar: 10 m, 3 pixels thick, 10 pixels from the lower left corner.
    let bar = (10.0 / res).round() as i64;
    for x in 10..10 + bar {
        for y in 0..3 {
            img.put(x, height as i64 - 12 + y, [255, 255, 255]);
        }
    }
    Ok(img)
}

impl BevImage {
    fn put(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as u32) < self.width && (y as u32) < self.height {
            let q = 3 * (y as usize * self.width as usize + x as usize);
            self.rgb[q..q + 3].copy_from_slice(&c);
        }
    }

    /// The colour of pixel `(x, y)` (row 0 is the top).
    pub fn pixel(&self, x: u32, y: u32) -> [u8; 3] {
        let q = 3 * (y as usize * self.width as usize + x as usize);
        [self.rgb[q], self.rgb[q + 1], self.rgb[q + 2]]
    }

    /// The image as PNG bytes (8-bit RGB).
    pub fn encode_png(&self) -> Result<Vec<u8>> {
        let mut out = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut out, self.width, self.height);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut writer = enc.write_header()?;
            writer.write_image_data(&self.rgb)?;
            writer.finish()?;
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn points_land_where_their_pose_puts_them() {
        let a = PointCloud::new(vec![[0.0, 0.0, 0.0]; 5]);
        let b = PointCloud::new(vec![[0.0, 0.0, 0.0]; 5]);
        let pb = Pose::translation(10.0, 0.0, 0.0);
        let opts = BevOptions {
            resolution: 0.5,
            margin: 1.0,
            mark_poses: false,
            ..BevOptions::default()
        };
        let img = render(&[(&a, Pose::identity()), (&b, pb)], &opts).unwrap();
        assert_eq!(img.width, ((12.0f64 / 0.5).ceil() as u32) + 1);
        // Cloud 0 at x = 0 is 1 m (2 px) from the left border, cloud 1 at 22 px; row of y = 0.
        let row = (1.0f64 / 0.5).floor() as u32;
        let c0 = img.pixel(2, row);
        let c1 = img.pixel(22, row);
        let bg = img.pixel(12, row);
        assert!(c0[2] > 100 && c0[0] < 60, "{c0:?}");
        assert!(c1[0] > 200, "{c1:?}");
        assert!(bg[0] < 20 && bg[1] < 20, "{bg:?}");
        let png = img.encode_png().unwrap();
        assert_eq!(&png[1..4], b"PNG");
    }

    #[test]
    fn large_extents_are_coarsened_and_bad_options_rejected() {
        let c = PointCloud::new(vec![[0.0, 0.0, 0.0], [1000.0, 500.0, 3.0]]);
        let opts = BevOptions {
            max_pixels: 200,
            color: ColorMode::Height,
            ..BevOptions::default()
        };
        let img = render(&[(&c, Pose::identity())], &opts).unwrap();
        assert!(img.width <= 200 && img.height <= 200);
        assert!(img.resolution > 5.0);
        let bad = BevOptions {
            resolution: 0.0,
            ..BevOptions::default()
        };
        assert!(render(&[(&c, Pose::identity())], &bad).is_err());
    }

    /// The height cut is per cloud: a cloud placed 20 m lower (a wrong registration) does not
    /// remove the other one, and each cloud's own tree crown above the cut is still left out.
    #[test]
    fn the_height_cut_keeps_every_cloud() {
        let ground = |z: f32, x: f32| {
            let mut p: Vec<[f32; 3]> = (0..50).map(|i| [x + 0.1 * i as f32, 0.0, z]).collect();
            p.push([x, 0.0, z + 10.0]); // a crown 10 m up
            PointCloud::new(p)
        };
        let (a, b) = (ground(0.0, 0.0), ground(-20.0, 10.0));
        let opts = BevOptions {
            resolution: 0.5,
            margin: 1.0,
            mark_poses: false,
            max_height: Some(4.0),
            ..BevOptions::default()
        };
        let img = render(&[(&a, Pose::identity()), (&b, Pose::identity())], &opts).unwrap();
        let row = 2; // y = 0
        let a_px = img.pixel(4, row);
        let b_px = img.pixel(24, row);
        assert!(a_px[2] > 100, "cloud 0 was cut away: {a_px:?}");
        assert!(b_px[0] > 150, "cloud 1 was cut away: {b_px:?}");
        // Without the cut the crowns (one point each, on a ground pixel) change nothing visible,
        // so check the count another way: a crown alone is left out.
        let crown = PointCloud::new(
            vec![[0.0, 0.0, 0.0]; 60]
                .into_iter()
                .chain([[5.0, 0.0, 10.0]])
                .collect(),
        );
        let img = render(&[(&crown, Pose::identity())], &opts).unwrap();
        let x = ((5.0 + 1.0) / img.resolution).floor() as u32;
        assert!(img.pixel(x, row)[2] < 30, "the crown above 4 m was drawn");
    }
}
