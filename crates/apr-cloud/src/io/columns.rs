//! What PLY and PCD share: typed scalars, the columns of a point record that become cloud
//! attributes, and a builder that turns rows into a [`PointCloud`].

use std::path::Path;

use crate::{Error, PointCloud, Result};

/// A numeric type of a PLY property or PCD field.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
}

impl Scalar {
    /// Size of one value \[bytes\].
    pub(crate) fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::I64 | Scalar::U64 | Scalar::F64 => 8,
        }
    }

    /// Whether the type is an integer type (PLY list counts must be).
    pub(crate) fn is_integer(self) -> bool {
        !matches!(self, Scalar::F32 | Scalar::F64)
    }

    /// Reads one value from the front of `b` (at least [`Scalar::size`] bytes long).
    #[inline]
    pub(crate) fn read(self, b: &[u8], big_endian: bool) -> f64 {
        macro_rules! get {
            ($t:ty, $n:expr) => {{
                let mut a = [0u8; $n];
                a.copy_from_slice(&b[..$n]);
                if big_endian {
                    <$t>::from_be_bytes(a) as f64
                } else {
                    <$t>::from_le_bytes(a) as f64
                }
            }};
        }
        match self {
            Scalar::I8 => b[0] as i8 as f64,
            Scalar::U8 => b[0] as f64,
            Scalar::I16 => get!(i16, 2),
            Scalar::U16 => get!(u16, 2),
            Scalar::I32 => get!(i32, 4),
            Scalar::U32 => get!(u32, 4),
            Scalar::I64 => get!(i64, 8),
            Scalar::U64 => get!(u64, 8),
            Scalar::F32 => get!(f32, 4),
            Scalar::F64 => get!(f64, 8),
        }
    }
}

/// Where one wanted value sits in a record: its property/field index, its type and its byte
/// offset inside a binary record.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Column {
    pub(crate) index: usize,
    pub(crate) scalar: Scalar,
    pub(crate) offset: usize,
}

/// The columns of a record that become positions and attributes.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Columns {
    pub(crate) position: [Column; 3],
    pub(crate) intensity: Option<Column>,
    pub(crate) normal: Option<[Column; 3]>,
    pub(crate) ring: Option<Column>,
    pub(crate) label: Option<Column>,
}

/// Names accepted for each attribute; the first of each list is the one this crate writes.
pub(crate) struct Names {
    pub(crate) intensity: &'static [&'static str],
    pub(crate) normal: [&'static [&'static str]; 3],
    pub(crate) ring: &'static [&'static str],
    pub(crate) label: &'static [&'static str],
}

impl Columns {
    /// Picks the columns out of `lookup(name)`; `x`, `y`, `z` are required and normals need all
    /// three components.
    pub(crate) fn find(
        lookup: impl Fn(&str) -> Option<Column>,
        names: &Names,
        path: &Path,
        what: &str,
    ) -> Result<Columns> {
        let any = |list: &[&str]| list.iter().find_map(|n| lookup(n));
        let need = |n: &str| {
            lookup(n).ok_or_else(|| Error::BadHeader {
                path: path.into(),
                reason: format!("{what} has no `{n}` coordinate"),
            })
        };
        let position = [need("x")?, need("y")?, need("z")?];
        let normal = {
            let parts = names.normal.map(&any);
            match parts {
                [Some(a), Some(b), Some(c)] => Some([a, b, c]),
                [None, None, None] => None,
                _ => {
                    return Err(Error::BadHeader {
                        path: path.into(),
                        reason: format!(
                            "{what} has only some of the normal components {:?}",
                            names.normal.map(|l| l[0])
                        ),
                    });
                }
            }
        };
        Ok(Columns {
            position,
            intensity: any(names.intensity),
            normal,
            ring: any(names.ring),
            label: any(names.label),
        })
    }
}

/// Accumulates decoded rows into the vectors of a [`PointCloud`].
pub(crate) struct Builder<'a> {
    cols: Columns,
    path: &'a Path,
    positions: Vec<[f32; 3]>,
    intensity: Option<Vec<f32>>,
    normals: Option<Vec<[f32; 3]>>,
    ring: Option<Vec<u16>>,
    labels: Option<Vec<u32>>,
}

impl<'a> Builder<'a> {
    /// A builder for about `capacity` points (callers cap it by the input size, never trust a
    /// header's count alone).
    pub(crate) fn new(cols: Columns, capacity: usize, path: &'a Path) -> Self {
        Builder {
            cols,
            path,
            positions: Vec::with_capacity(capacity),
            intensity: cols.intensity.map(|_| Vec::with_capacity(capacity)),
            normals: cols.normal.map(|_| Vec::with_capacity(capacity)),
            ring: cols.ring.map(|_| Vec::with_capacity(capacity)),
            labels: cols.label.map(|_| Vec::with_capacity(capacity)),
        }
    }

    /// Appends one point whose values `get(column)` returns.
    #[inline]
    pub(crate) fn push(&mut self, get: impl Fn(&Column) -> f64) -> Result<()> {
        let c = &self.cols;
        let p = &c.position;
        self.positions
            .push([get(&p[0]) as f32, get(&p[1]) as f32, get(&p[2]) as f32]);
        if let (Some(v), Some(col)) = (self.intensity.as_mut(), c.intensity.as_ref()) {
            v.push(get(col) as f32);
        }
        if let (Some(v), Some(n)) = (self.normals.as_mut(), c.normal.as_ref()) {
            v.push([get(&n[0]) as f32, get(&n[1]) as f32, get(&n[2]) as f32]);
        }
        let point = self.positions.len() - 1;
        if let (Some(v), Some(col)) = (self.ring.as_mut(), c.ring.as_ref()) {
            v.push(to_integer(get(col), "ring", point, self.path)?);
        }
        if let (Some(v), Some(col)) = (self.labels.as_mut(), c.label.as_ref()) {
            v.push(to_integer(get(col), "label", point, self.path)?);
        }
        Ok(())
    }

    /// Number of points so far.
    pub(crate) fn len(&self) -> usize {
        self.positions.len()
    }

    /// The cloud.
    pub(crate) fn finish(self) -> Result<PointCloud> {
        let mut cloud = PointCloud::new(self.positions);
        cloud.set_intensity(self.intensity)?;
        cloud.set_normals(self.normals)?;
        cloud.set_ring(self.ring)?;
        cloud.set_labels(self.labels)?;
        Ok(cloud)
    }
}

/// Calls `put(i, value)` for the `scalar` at byte `start + i·stride` of `bytes`, for every
/// `i < n`. The type dispatch sits outside the loop, so each column is one tight pass.
/// The caller guarantees `start + (n−1)·stride + size ≤ bytes.len()` when `n > 0`.
#[inline]
pub(crate) fn for_each_in_column(
    scalar: Scalar,
    bytes: &[u8],
    start: usize,
    stride: usize,
    n: usize,
    big_endian: bool,
    put: impl FnMut(usize, f64),
) {
    #[inline(always)]
    fn run<const N: usize>(
        bytes: &[u8],
        start: usize,
        stride: usize,
        n: usize,
        mut put: impl FnMut(usize, f64),
        decode: impl Fn([u8; N]) -> f64,
    ) {
        if n == 0 {
            return;
        }
        let body = &bytes[start..start + (n - 1) * stride + N];
        for i in 0..n {
            let mut a = [0u8; N];
            a.copy_from_slice(&body[i * stride..i * stride + N]);
            put(i, decode(a));
        }
    }
    macro_rules! go {
        ($t:ty, $n:literal) => {
            if big_endian {
                run::<$n>(bytes, start, stride, n, put, |a| {
                    <$t>::from_be_bytes(a) as f64
                })
            } else {
                run::<$n>(bytes, start, stride, n, put, |a| {
                    <$t>::from_le_bytes(a) as f64
                })
            }
        };
    }
    match scalar {
        Scalar::I8 => go!(i8, 1),
        Scalar::U8 => go!(u8, 1),
        Scalar::I16 => go!(i16, 2),
        Scalar::U16 => go!(u16, 2),
        Scalar::I32 => go!(i32, 4),
        Scalar::U32 => go!(u32, 4),
        Scalar::I64 => go!(i64, 8),
        Scalar::U64 => go!(u64, 8),
        Scalar::F32 => go!(f32, 4),
        Scalar::F64 => go!(f64, 8),
    }
}

/// Decodes `n` fixed-size binary records column by column. Column `c` of point `i` sits at
/// `start(c) + i·stride(c)`: `(n·offset, size)` for struct-of-arrays bodies, `(offset, record)`
/// for packed records. The caller has checked that all `n` records are within `bytes`.
pub(crate) fn decode_columns(
    cols: &Columns,
    bytes: &[u8],
    n: usize,
    big_endian: bool,
    place: impl Fn(&Column) -> (usize, usize),
    path: &Path,
) -> Result<PointCloud> {
    let column = |c: &Column, put: &mut dyn FnMut(usize, f64)| {
        let (start, stride) = place(c);
        for_each_in_column(c.scalar, bytes, start, stride, n, big_endian, put);
    };
    let [px, py, pz] = cols.position.map(|c| place(&c));
    let f32_le = |c: &Column| c.scalar == Scalar::F32 && !big_endian;
    let positions = if cols.position.iter().all(f32_le) && px.1 == py.1 && py.1 == pz.1 && n > 0 {
        // The common layout (float x y z): one pass over the records instead of three.
        let stride = px.1;
        let end = px.0.max(py.0).max(pz.0) + (n - 1) * stride + 4;
        let body = &bytes[..end];
        let f = |at: usize| {
            let mut a = [0u8; 4];
            a.copy_from_slice(&body[at..at + 4]);
            f32::from_le_bytes(a)
        };
        (0..n)
            .map(|i| {
                [
                    f(px.0 + i * stride),
                    f(py.0 + i * stride),
                    f(pz.0 + i * stride),
                ]
            })
            .collect()
    } else {
        let mut positions = vec![[0.0f32; 3]; n];
        for (axis, c) in cols.position.iter().enumerate() {
            column(c, &mut |i, v| positions[i][axis] = v as f32);
        }
        positions
    };
    let mut cloud = PointCloud::new(positions);
    if let Some(c) = &cols.intensity {
        let mut v = vec![0.0f32; n];
        column(c, &mut |i, x| v[i] = x as f32);
        cloud.set_intensity(Some(v))?;
    }
    if let Some(cs) = &cols.normal {
        let mut v = vec![[0.0f32; 3]; n];
        for (axis, c) in cs.iter().enumerate() {
            column(c, &mut |i, x| v[i][axis] = x as f32);
        }
        cloud.set_normals(Some(v))?;
    }
    // Integer attributes: the first value that is not a valid integer is an error.
    let integers = |c: &Column, name: &str, max: u64| -> Result<Vec<u64>> {
        let mut v = vec![0u64; n];
        let mut bad: Option<(usize, f64)> = None;
        column(c, &mut |i, x| {
            if x.is_finite() && x >= 0.0 && x.fract() == 0.0 && x <= max as f64 {
                v[i] = x as u64;
            } else if bad.is_none() {
                bad = Some((i, x));
            }
        });
        match bad {
            Some((i, x)) => Err(not_integer(x, name, i, max, path)),
            None => Ok(v),
        }
    };
    let ring = cols
        .ring
        .as_ref()
        .map(|c| integers(c, "ring", u16::MAX.into()))
        .transpose()?;
    let labels = cols
        .label
        .as_ref()
        .map(|c| integers(c, "label", u32::MAX.into()))
        .transpose()?;
    cloud.set_ring(ring.map(|v| v.into_iter().map(|x| x as u16).collect()))?;
    cloud.set_labels(labels.map(|v| v.into_iter().map(|x| x as u32).collect()))?;
    Ok(cloud)
}

/// The binary body of `cloud` in the written layout x y z [intensity] [nx ny nz] [ring]
/// [label] (`f32`, ring `u16`, label `u32`): packed records, or with `soa` each column for all
/// points in turn (PCD `binary_compressed` before compression). Written column by column into
/// a buffer of the final size.
pub(crate) fn encode_records(cloud: &PointCloud, big_endian: bool, soa: bool) -> Vec<u8> {
    let n = cloud.len();
    let record = 12
        + 4 * usize::from(cloud.intensity().is_some())
        + 12 * usize::from(cloud.normals().is_some())
        + 2 * usize::from(cloud.ring().is_some())
        + 4 * usize::from(cloud.labels().is_some());
    let mut out = vec![0u8; n * record];
    let mut offset = 0;
    let mut put = |size: usize, write: &dyn Fn(&mut [u8], usize, usize)| {
        let (start, stride) = if soa {
            (n * offset, size)
        } else {
            (offset, record)
        };
        write(&mut out, start, stride);
        offset += size;
    };
    fn column<const N: usize>(
        out: &mut [u8],
        start: usize,
        stride: usize,
        n: usize,
        value: impl Fn(usize) -> [u8; N],
    ) {
        for i in 0..n {
            out[start + i * stride..start + i * stride + N].copy_from_slice(&value(i));
        }
    }
    let f32s = |v: f32| {
        if big_endian {
            v.to_be_bytes()
        } else {
            v.to_le_bytes()
        }
    };
    let p = cloud.positions();
    for axis in 0..3 {
        put(4, &|o, s, t| column(o, s, t, n, |i| f32s(p[i][axis])));
    }
    if let Some(v) = cloud.intensity() {
        put(4, &|o, s, t| column(o, s, t, n, |i| f32s(v[i])));
    }
    if let Some(v) = cloud.normals() {
        for axis in 0..3 {
            put(4, &|o, s, t| column(o, s, t, n, |i| f32s(v[i][axis])));
        }
    }
    if let Some(v) = cloud.ring() {
        let b = |x: u16| {
            if big_endian {
                x.to_be_bytes()
            } else {
                x.to_le_bytes()
            }
        };
        put(2, &|o, s, t| column(o, s, t, n, |i| b(v[i])));
    }
    if let Some(v) = cloud.labels() {
        let b = |x: u32| {
            if big_endian {
                x.to_be_bytes()
            } else {
                x.to_le_bytes()
            }
        };
        put(4, &|o, s, t| column(o, s, t, n, |i| b(v[i])));
    }
    out
}

/// An integer attribute stored as a number of any type: it must be integral and fit `T`.
pub(crate) fn to_integer<T: TryFrom<u64>>(
    v: f64,
    name: &str,
    point: usize,
    path: &Path,
) -> Result<T> {
    if v.is_finite()
        && v >= 0.0
        && v.fract() == 0.0
        && v <= u64::MAX as f64
        && let Ok(t) = T::try_from(v as u64)
    {
        return Ok(t);
    }
    let max = if std::mem::size_of::<T>() == 2 {
        u16::MAX as u64
    } else {
        u32::MAX as u64
    };
    Err(not_integer(v, name, point, max, path))
}

fn not_integer(v: f64, name: &str, point: usize, max: u64, path: &Path) -> Error {
    Error::BadBody {
        path: path.into(),
        reason: format!("point {point}: {name} {v} is not an integer in 0..={max}"),
    }
}

/// Splits `bytes` into ASCII-whitespace separated tokens.
pub(crate) fn tokens(bytes: &[u8]) -> impl Iterator<Item = &[u8]> {
    bytes
        .split(|b| b.is_ascii_whitespace())
        .filter(|t| !t.is_empty())
}

/// Parses one ASCII number (`nan`, `inf` included).
pub(crate) fn parse_number(token: &[u8]) -> Option<f64> {
    std::str::from_utf8(token).ok()?.parse::<f64>().ok()
}

/// Formats a value for ASCII output so that it reads back bit-exactly (Rust's shortest
/// round-trip representation).
pub(crate) fn push_ascii(out: &mut String, v: impl std::fmt::Display) {
    use std::fmt::Write;
    let _ = write!(out, "{v}");
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scalars_read_both_endians() {
        assert_eq!(Scalar::I16.read(&(-2i16).to_be_bytes(), true), -2.0);
        assert_eq!(Scalar::U32.read(&7u32.to_le_bytes(), false), 7.0);
        assert_eq!(Scalar::F64.read(&1.5f64.to_be_bytes(), true), 1.5);
        assert_eq!(Scalar::I8.read(&[0xff], false), -1.0);
    }

    #[test]
    fn integer_attributes_are_checked() {
        let p = Path::new("f");
        assert_eq!(to_integer::<u16>(31.0, "ring", 0, p).unwrap(), 31);
        assert!(to_integer::<u16>(65536.0, "ring", 0, p).is_err());
        assert!(to_integer::<u16>(1.5, "ring", 0, p).is_err());
        assert!(to_integer::<u32>(-1.0, "label", 0, p).is_err());
        assert!(to_integer::<u32>(f64::NAN, "label", 0, p).is_err());
    }
}
