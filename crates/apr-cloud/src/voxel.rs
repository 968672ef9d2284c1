//! Voxelization in the two flavours the reference code uses (docs/REFERENCES.md, 'Protocol by
//! protocol': the two voxelization rows).
//!
//! * [`quantize`]: sparse quantization as MinkowskiEngine's `sparse_quantize(xyz / v)` does it
//!   for FCGF and FCGF_APR. Integer coordinates are `floor(p / v)` (computed in `f32`, as numpy
//!   does on a float32 array), the grid is anchored at the origin, and each occupied voxel keeps
//!   one raw input point. MinkowskiEngine keeps "whichever point its hash insertion kept"; this
//!   crate fixes that to *the first point in input order*, and lists voxels in order of their
//!   first point, so the result depends only on the input order.
//! * [`voxel_downsample`]: Open3D's `voxel_down_sample(v)` as Predator uses it. The grid origin
//!   is the cloud's minimum bound minus half a voxel (so the grid moves with the cloud), the
//!   index is `floor((p − origin) / v)`, and each voxel yields the mean of its points (and the
//!   mean intensity, the renormalised mean normal, the most frequent label, the first ring).
//!   Open3D emits voxels in hash-map order; this crate emits them in first-point order.
//!
//! Both are serial hash passes: at 120k points the hashing is a few milliseconds and the
//! parallel variants measured slower on two cores (see docs/PERFORMANCE.md).

use rustc_hash::FxHashMap;

use crate::{Error, PointCloud, Result};

/// The result of [`quantize`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Quantization {
    /// Integer voxel coordinates `floor(p / v)`, one per occupied voxel, in first-point order.
    pub coords: Vec<[i32; 3]>,
    /// For each voxel, the index of its representative input point (the first one).
    pub indices: Vec<u32>,
    /// For each input point, the index of its voxel in `coords`.
    pub inverse: Vec<u32>,
}

impl Quantization {
    /// Number of occupied voxels.
    pub fn len(&self) -> usize {
        self.coords.len()
    }

    /// Whether no voxel is occupied.
    pub fn is_empty(&self) -> bool {
        self.coords.is_empty()
    }
}

fn check_voxel_size(voxel_size: f32) -> Result<()> {
    if voxel_size.is_finite() && voxel_size > 0.0 {
        Ok(())
    } else {
        Err(Error::invalid(
            "voxel_size",
            voxel_size,
            "must be a positive finite length [m]",
        ))
    }
}

/// Largest |coordinate| that packs into 21 signed bits.
const PACK_LIMIT: i32 = 1 << 20;

#[inline]
fn pack(c: [i32; 3]) -> u64 {
    let f = |v: i32| (v + PACK_LIMIT) as u64 & 0x1f_ffff;
    f(c[0]) | (f(c[1]) << 21) | (f(c[2]) << 42)
}

#[inline]
fn fits(c: &[i32; 3]) -> bool {
    c.iter().all(|&v| (-PACK_LIMIT..PACK_LIMIT).contains(&v))
}

/// Groups integer cells by first occurrence: returns (unique cells, first index, inverse).
fn group_cells(cells: &[[i32; 3]]) -> (Vec<[i32; 3]>, Vec<u32>, Vec<u32>) {
    let mut unique = Vec::new();
    let mut first = Vec::new();
    let mut inverse = Vec::with_capacity(cells.len());
    let mut visit = |slot: u32, is_new: bool, i: usize, c: [i32; 3]| {
        if is_new {
            unique.push(c);
            first.push(i as u32);
        }
        inverse.push(slot);
    };
    if cells.iter().all(fits) {
        // Fast path: 63-bit packed keys hash in one multiply.
        let mut map: FxHashMap<u64, u32> = FxHashMap::default();
        map.reserve(cells.len() / 4);
        for (i, c) in cells.iter().enumerate() {
            let n = map.len() as u32;
            let mut is_new = false;
            let slot = *map.entry(pack(*c)).or_insert_with(|| {
                is_new = true;
                n
            });
            visit(slot, is_new, i, *c);
        }
    } else {
        let mut map: FxHashMap<[i32; 3], u32> = FxHashMap::default();
        for (i, c) in cells.iter().enumerate() {
            let n = map.len() as u32;
            let mut is_new = false;
            let slot = *map.entry(*c).or_insert_with(|| {
                is_new = true;
                n
            });
            visit(slot, is_new, i, *c);
        }
    }
    (unique, first, inverse)
}

fn to_cell(v: f32) -> Result<i32, f32> {
    if v.is_finite() && v > i32::MIN as f32 && v < i32::MAX as f32 {
        Ok(v as i32)
    } else {
        Err(v)
    }
}

/// Integer voxel coordinates `floor(p / voxel_size)`.
///
/// Fails on a non-positive voxel size, on non-finite coordinates, and on coordinates whose
/// voxel index does not fit in `i32`.
pub fn voxel_coords(points: &[[f32; 3]], voxel_size: f32) -> Result<Vec<[i32; 3]>> {
    check_voxel_size(voxel_size)?;
    points
        .iter()
        .enumerate()
        .map(|(index, p)| {
            let c = [
                to_cell((p[0] / voxel_size).floor()),
                to_cell((p[1] / voxel_size).floor()),
                to_cell((p[2] / voxel_size).floor()),
            ];
            match c {
                [Ok(x), Ok(y), Ok(z)] => Ok([x, y, z]),
                _ => Err(Error::NonFinitePoint { index, point: *p }),
            }
        })
        .collect()
}

/// MinkowskiEngine-style sparse quantization; see the module docs.
pub fn quantize(points: &[[f32; 3]], voxel_size: f32) -> Result<Quantization> {
    let cells = voxel_coords(points, voxel_size)?;
    let (coords, indices, inverse) = group_cells(&cells);
    Ok(Quantization {
        coords,
        indices,
        inverse,
    })
}

/// Open3D-style centroid downsampling; see the module docs.
pub fn voxel_downsample(cloud: &PointCloud, voxel_size: f32) -> Result<PointCloud> {
    check_voxel_size(voxel_size)?;
    cloud.check_finite()?;
    let Some(bounds) = cloud.bounds() else {
        return Ok(PointCloud::default());
    };
    // Open3D computes in double: origin = min_bound - v/2, index = floor((p - origin) / v).
    let v = voxel_size as f64;
    let origin = bounds.min.map(|m| m as f64 - 0.5 * v);
    let cells: Vec<[i32; 3]> = cloud
        .positions()
        .iter()
        .enumerate()
        .map(|(index, p)| {
            let c: [Result<i32, f32>; 3] =
                std::array::from_fn(|a| to_cell(((p[a] as f64 - origin[a]) / v).floor() as f32));
            match c {
                [Ok(x), Ok(y), Ok(z)] => Ok([x, y, z]),
                _ => Err(Error::NonFinitePoint { index, point: *p }),
            }
        })
        .collect::<Result<_>>()?;
    let (unique, first, inverse) = group_cells(&cells);
    let n = unique.len();
    let mut count = vec![0u32; n];
    let mut sum = vec![[0f64; 3]; n];
    for (p, &s) in cloud.positions().iter().zip(&inverse) {
        let s = s as usize;
        count[s] += 1;
        for a in 0..3 {
            sum[s][a] += p[a] as f64;
        }
    }
    let positions = sum
        .iter()
        .zip(&count)
        .map(|(s, &c)| s.map(|x| (x / c as f64) as f32))
        .collect();
    let mut out = PointCloud::new(positions);
    if let Some(intensity) = cloud.intensity() {
        let mut acc = vec![0f64; n];
        for (&i, &s) in intensity.iter().zip(&inverse) {
            acc[s as usize] += i as f64;
        }
        let mean = acc
            .iter()
            .zip(&count)
            .map(|(a, &c)| (a / c as f64) as f32)
            .collect();
        out.set_intensity(Some(mean))?;
    }
    if let Some(normals) = cloud.normals() {
        let mut acc = vec![[0f64; 3]; n];
        for (nrm, &s) in normals.iter().zip(&inverse) {
            for a in 0..3 {
                acc[s as usize][a] += nrm[a] as f64;
            }
        }
        let mean = acc
            .iter()
            .map(|a| {
                let len = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
                if len > 0.0 {
                    a.map(|x| (x / len) as f32)
                } else {
                    [0.0; 3]
                }
            })
            .collect();
        out.set_normals(Some(mean))?;
    }
    if let Some(ring) = cloud.ring() {
        out.set_ring(Some(first.iter().map(|&i| ring[i as usize]).collect()))?;
    }
    if let Some(labels) = cloud.labels() {
        let mut votes: Vec<FxHashMap<u32, u32>> = vec![FxHashMap::default(); n];
        for (&l, &s) in labels.iter().zip(&inverse) {
            *votes[s as usize].entry(l).or_default() += 1;
        }
        let majority = votes
            .iter()
            .map(|v| {
                v.iter()
                    .max_by(|a, b| a.1.cmp(b.1).then(b.0.cmp(a.0)))
                    .map_or(0, |(l, _)| *l)
            })
            .collect();
        out.set_labels(Some(majority))?;
    }
    Ok(out)
}

/// The points of [`quantize`]'s representatives as a cloud (attributes carried), plus the
/// quantization itself.
pub fn quantize_cloud(cloud: &PointCloud, voxel_size: f32) -> Result<(PointCloud, Quantization)> {
    let q = quantize(cloud.positions(), voxel_size)?;
    let idx: Vec<usize> = q.indices.iter().map(|&i| i as usize).collect();
    Ok((cloud.select(&idx), q))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    fn brute(points: &[[f32; 3]], v: f32) -> BTreeMap<[i32; 3], usize> {
        let mut m = BTreeMap::new();
        for (i, p) in points.iter().enumerate() {
            let c = p.map(|x| (x / v).floor() as i32);
            m.entry(c).or_insert(i);
        }
        m
    }

    #[test]
    fn quantize_matches_brute_force_with_negative_coordinates() {
        let pts: Vec<[f32; 3]> = (0..500)
            .map(|i| {
                let t = i as f32 * 0.37;
                [t.sin() * 3.0, t.cos() * -2.0, (t * 0.1) - 1.0]
            })
            .collect();
        let q = quantize(&pts, 0.3).unwrap();
        let b = brute(&pts, 0.3);
        assert_eq!(q.len(), b.len());
        for (c, &i) in q.coords.iter().zip(&q.indices) {
            assert_eq!(b[c], i as usize);
        }
        for (i, &s) in q.inverse.iter().enumerate() {
            assert_eq!(
                q.coords[s as usize],
                pts[i].map(|x| (x / 0.3).floor() as i32)
            );
        }
        // floor, not truncation: -0.1 / 0.3 lands in voxel -1.
        assert_eq!(
            quantize(&[[-0.1, 0.1, 0.0]], 0.3).unwrap().coords,
            vec![[-1, 0, 0]]
        );
    }

    #[test]
    fn wide_coordinates_take_the_unpacked_path() {
        let pts = [[1e7f32, 0.0, 0.0], [-1e7, 0.0, 0.0], [1e7, 0.0, 0.0]];
        let q = quantize(&pts, 0.01).unwrap();
        assert_eq!(q.len(), 2);
        assert_eq!(q.inverse, vec![0, 1, 0]);
    }

    #[test]
    fn bad_parameters_are_errors() {
        assert!(quantize(&[[0.0; 3]], 0.0).is_err());
        assert!(quantize(&[[0.0; 3]], f32::NAN).is_err());
        assert!(matches!(
            quantize(&[[0.0; 3], [f32::INFINITY, 0.0, 0.0]], 0.3),
            Err(Error::NonFinitePoint { index: 1, .. })
        ));
    }

    #[test]
    fn downsample_averages_on_a_grid_anchored_at_the_minimum() {
        // min bound x = 0.0 → origin -0.5: voxel 0 covers [-0.5, 0.5), voxel 1 [0.5, 1.5).
        let mut c = PointCloud::with_intensity(
            vec![
                [0.0, 0.0, 0.0],
                [0.4, 0.0, 0.0],
                [0.6, 0.0, 0.0],
                [1.4, 0.0, 0.0],
            ],
            vec![1.0, 3.0, 5.0, 7.0],
        )
        .unwrap();
        c.set_labels(Some(vec![4, 4, 9, 2])).unwrap();
        let d = voxel_downsample(&c, 1.0).unwrap();
        assert_eq!(d.len(), 2);
        assert!((d.positions()[0][0] - 0.2).abs() < 1e-6);
        assert!((d.positions()[1][0] - 1.0).abs() < 1e-6);
        assert_eq!(d.intensity().unwrap(), &[2.0, 6.0]);
        // Tie 9 vs 2 resolves to the smaller label.
        assert_eq!(d.labels().unwrap(), &[4, 2]);
        // Quantize (origin-anchored) splits the same points differently: 0.4 and 0.6 share voxel 0.
        assert_eq!(quantize(c.positions(), 1.0).unwrap().len(), 2);
        assert_eq!(
            quantize(c.positions(), 1.0).unwrap().inverse,
            vec![0, 0, 0, 1]
        );
    }
}
