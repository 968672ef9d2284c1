//! Coordinate sets: the occupied voxels of one tensor stride, with a hash map from coordinate
//! to row.
//!
//! Coordinates are `[batch, x, y, z]` in units of the finest grid, as in MinkowskiEngine: a set
//! of tensor stride `s` holds only multiples of `s`. Each coordinate packs into one `u64` key
//! (10 bits of batch, 18 signed bits per axis), so lookups hash one integer.

use rustc_hash::FxHashMap;

use crate::{Error, Result};

/// Largest batch index plus one.
pub const MAX_BATCH: i32 = 1 << 10;
/// Coordinates must satisfy `|c| < COORD_LIMIT` on every axis (in finest-grid units).
pub const COORD_LIMIT: i32 = 1 << 17;

/// Packs `[batch, x, y, z]` into a `u64`, or `None` when out of range.
#[inline]
pub(crate) fn pack(c: [i32; 4]) -> Option<u64> {
    if !(0..MAX_BATCH).contains(&c[0]) {
        return None;
    }
    let mut key = c[0] as u64;
    for &v in &c[1..] {
        if !(-COORD_LIMIT..COORD_LIMIT).contains(&v) {
            return None;
        }
        key = (key << 18) | (v + COORD_LIMIT) as u64;
    }
    Some(key)
}

fn check(row: usize, c: [i32; 4]) -> Result<u64> {
    pack(c).ok_or(Error::CoordinateOutOfRange {
        row,
        coord: c,
        reason: if (0..MAX_BATCH).contains(&c[0]) {
            "each spatial coordinate must satisfy |c| < 2^17"
        } else {
            "the batch index must be in 0..1024"
        },
    })
}

/// The occupied coordinates of one tensor stride, in row order, with their hash index.
#[derive(Debug)]
pub struct CoordinateSet {
    tensor_stride: u32,
    coords: Vec<[i32; 4]>,
    index: FxHashMap<u64, u32>,
}

impl CoordinateSet {
    /// Builds a set from unique coordinates that are multiples of `tensor_stride`.
    ///
    /// Fails on duplicates, misaligned coordinates and coordinates outside the packed range.
    pub fn new(tensor_stride: u32, coords: Vec<[i32; 4]>) -> Result<CoordinateSet> {
        if tensor_stride == 0 || tensor_stride > COORD_LIMIT as u32 {
            return Err(Error::invalid(
                "tensor_stride",
                tensor_stride,
                "must be in 1..2^17",
            ));
        }
        if coords.len() > u32::MAX as usize {
            return Err(Error::invalid(
                "num_coords",
                coords.len(),
                "must fit in u32",
            ));
        }
        let s = tensor_stride as i32;
        let mut index = FxHashMap::default();
        index.reserve(coords.len());
        for (row, &c) in coords.iter().enumerate() {
            let key = check(row, c)?;
            if c[1..].iter().any(|v| v.rem_euclid(s) != 0) {
                return Err(Error::Misaligned {
                    row,
                    coord: c,
                    tensor_stride,
                });
            }
            if let Some(first) = index.insert(key, row as u32) {
                return Err(Error::DuplicateCoordinate {
                    coord: c,
                    first: first as usize,
                    second: row,
                });
            }
        }
        Ok(CoordinateSet {
            tensor_stride,
            coords,
            index,
        })
    }

    /// The coarser set of tensor stride `tensor_stride · factor`, as MinkowskiEngine's
    /// `CoordinateMapCPU::stride` builds it: every coordinate is floored to a multiple of the
    /// new stride (`floor(c / s') · s'` per axis; the batch index is kept) and duplicates
    /// collapse. Rows are listed in order of their first fine coordinate (MinkowskiEngine lists
    /// them in hash-map order, which is not reproducible).
    pub fn strided(&self, factor: u32) -> Result<CoordinateSet> {
        if factor < 2 {
            return Err(Error::invalid(
                "stride",
                factor,
                "a strided set needs a factor >= 2",
            ));
        }
        let out_stride = self
            .tensor_stride
            .checked_mul(factor)
            .filter(|&s| s <= COORD_LIMIT as u32)
            .ok_or_else(|| {
                Error::invalid("stride", factor, "the tensor stride would exceed 2^17")
            })?;
        let s = out_stride as i32;
        let mut coords = Vec::with_capacity(self.coords.len() / 2);
        let mut index = FxHashMap::default();
        index.reserve(self.coords.len() / 2);
        for c in &self.coords {
            let d = [
                c[0],
                c[1].div_euclid(s) * s,
                c[2].div_euclid(s) * s,
                c[3].div_euclid(s) * s,
            ];
            // Flooring can reach exactly -2^17, the one value `pack` rejects.
            let key = pack(d).ok_or(Error::CoordinateOutOfRange {
                row: coords.len(),
                coord: d,
                reason: "the strided coordinate reaches -2^17",
            })?;
            let n = coords.len() as u32;
            index.entry(key).or_insert_with(|| {
                coords.push(d);
                n
            });
        }
        Ok(CoordinateSet {
            tensor_stride: out_stride,
            coords,
            index,
        })
    }

    /// The tensor stride `s` (coordinates are multiples of it).
    pub fn tensor_stride(&self) -> u32 {
        self.tensor_stride
    }

    /// Number of coordinates (rows).
    pub fn len(&self) -> usize {
        self.coords.len()
    }

    /// Whether the set is empty.
    pub fn is_empty(&self) -> bool {
        self.coords.is_empty()
    }

    /// The coordinates `[batch, x, y, z]` in row order.
    pub fn coords(&self) -> &[[i32; 4]] {
        &self.coords
    }

    /// The row of a coordinate, if present.
    #[inline]
    pub fn row(&self, c: [i32; 4]) -> Option<u32> {
        pack(c).and_then(|k| self.index.get(&k).copied())
    }

    /// The row of a packed key.
    #[inline]
    pub(crate) fn row_of_key(&self, key: u64) -> Option<u32> {
        self.index.get(&key).copied()
    }

    /// Per-axis `[min, max]` of the spatial coordinates (`None` when empty).
    pub(crate) fn bounds(&self) -> Option<[[i32; 2]; 3]> {
        let first = self.coords.first()?;
        let mut b = [
            [first[1], first[1]],
            [first[2], first[2]],
            [first[3], first[3]],
        ];
        for c in &self.coords {
            for a in 0..3 {
                b[a][0] = b[a][0].min(c[a + 1]);
                b[a][1] = b[a][1].max(c[a + 1]);
            }
        }
        Some(b)
    }
}

/// The change of a packed key when the spatial coordinates move by `d` (valid while every
/// moved coordinate stays inside the packed range).
#[inline]
pub(crate) fn key_delta(d: [i32; 3]) -> i64 {
    ((d[0] as i64) << 36) + ((d[1] as i64) << 18) + d[2] as i64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pack_is_injective_on_corners_and_rejects_out_of_range() {
        let corners = [
            [0, -COORD_LIMIT, -COORD_LIMIT, -COORD_LIMIT],
            [
                MAX_BATCH - 1,
                COORD_LIMIT - 1,
                COORD_LIMIT - 1,
                COORD_LIMIT - 1,
            ],
            [1, 0, 0, 0],
            [0, 0, 0, 1],
            [0, 0, 1, 0],
            [0, 1, 0, 0],
        ];
        let keys: Vec<u64> = corners.iter().map(|&c| pack(c).unwrap()).collect();
        for i in 0..keys.len() {
            for j in 0..i {
                assert_ne!(keys[i], keys[j], "{:?} vs {:?}", corners[i], corners[j]);
            }
        }
        assert!(pack([MAX_BATCH, 0, 0, 0]).is_none());
        assert!(pack([-1, 0, 0, 0]).is_none());
        assert!(pack([0, COORD_LIMIT, 0, 0]).is_none());
        assert!(pack([0, 0, 0, -COORD_LIMIT - 1]).is_none());
    }

    #[test]
    fn set_rejects_duplicates_and_misalignment() {
        let e = CoordinateSet::new(1, vec![[0, 1, 2, 3], [0, 1, 2, 4], [0, 1, 2, 3]]).unwrap_err();
        assert!(
            matches!(
                e,
                Error::DuplicateCoordinate {
                    first: 0,
                    second: 2,
                    ..
                }
            ),
            "{e}"
        );
        let e = CoordinateSet::new(2, vec![[0, 2, 4, 6], [0, 2, 3, 6]]).unwrap_err();
        assert!(matches!(e, Error::Misaligned { row: 1, .. }), "{e}");
        let e = CoordinateSet::new(1, vec![[0, 1 << 20, 0, 0]]).unwrap_err();
        assert!(
            matches!(e, Error::CoordinateOutOfRange { row: 0, .. }),
            "{e}"
        );
    }

    #[test]
    fn strided_floors_towards_negative_infinity_in_first_occurrence_order() {
        let set = CoordinateSet::new(
            1,
            vec![
                [0, -1, 0, 0],
                [0, 0, 0, 0],
                [0, 1, 1, 1],
                [0, -2, 0, 0],
                [1, 0, 0, 0],
                [0, 3, 0, 0],
            ],
        )
        .unwrap();
        let s2 = set.strided(2).unwrap();
        assert_eq!(s2.tensor_stride(), 2);
        assert_eq!(
            s2.coords(),
            &[[0, -2, 0, 0], [0, 0, 0, 0], [1, 0, 0, 0], [0, 2, 0, 0]]
        );
        assert_eq!(s2.row([0, 0, 0, 0]), Some(1));
        assert_eq!(s2.row([0, 1, 0, 0]), None);
        let s4 = s2.strided(2).unwrap();
        assert_eq!(s4.tensor_stride(), 4);
        assert_eq!(s4.coords(), &[[0, -4, 0, 0], [0, 0, 0, 0], [1, 0, 0, 0]]);
    }
}
