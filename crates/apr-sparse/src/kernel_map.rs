//! Kernel maps: for every kernel offset, the (input row, output row) pairs a convolution
//! connects, with MinkowskiEngine 0.5 semantics.
//!
//! **Offset order** (MinkowskiEngine's `HYPER_CUBE` region, `kernel_region.hpp`): for an odd
//! kernel size `K`, offset index `k = i_x + K·i_y + K²·i_z` with `i_a ∈ 0..K`, and the offset
//! along axis `a` is `(i_a − ⌊K/2⌋)`, in units of the tensor stride of the kernel region. `x`
//! varies fastest; for `K = 3` index 0 is `(−1, −1, −1)`, 13 the centre and 26 `(1, 1, 1)`.
//! Weights are `[K³, C_in, C_out]` in this order, so MinkowskiEngine kernels load unpermuted.
//!
//! **Which coordinates pair up** (`CoordinateMapCPU::kernel_map`): the region is centred on the
//! *output* coordinate `u` and scaled by the *input* tensor stride `s_in`; offset `k` pairs
//! output `u` with input `u + d_k·s_in` when that input exists, and the convolution computes
//! `y_u = Σ_k x_{u + d_k·s_in} · W_k`.
//! * submanifold (stride 1): output coordinates = input coordinates;
//! * strided (stride `f`): outputs = the input set floored to multiples of `f·s_in`
//!   ([`CoordinateSet::strided`]);
//! * transposed (stride `f`, non-generative): outputs = the existing finer set of stride
//!   `s_in / f`; the map is the strided map from that finer set with inputs and outputs
//!   swapped (MinkowskiEngine builds it exactly so: the region is scaled by the *output*
//!   stride and the pairs are swapped), so `y_v = Σ_k x_u · W_k` over coarse `u` with
//!   `v = u + d_k·s_out`.
//!
//! Within each offset the pairs are sorted by output row, which lets the fused kernels
//! (`crate::kernels`) cut them into contiguous per-block segments.

use std::sync::{Arc, OnceLock};

use rayon::prelude::*;

use crate::coords::{COORD_LIMIT, CoordinateSet, key_delta, pack};
use crate::{Error, Result};

/// The kernel offsets of an odd cubic kernel in MinkowskiEngine order (see the module docs),
/// in units of the region's tensor stride.
pub fn kernel_offsets(kernel_size: u32) -> Result<Vec<[i32; 3]>> {
    if kernel_size == 0 || kernel_size.is_multiple_of(2) || kernel_size > 15 {
        return Err(Error::invalid(
            "kernel_size",
            kernel_size,
            "must be odd and at most 15 (MinkowskiEngine's even kernels are not supported)",
        ));
    }
    let k = kernel_size as i32;
    let h = k / 2;
    let mut out = Vec::with_capacity((k * k * k) as usize);
    for iz in 0..k {
        for iy in 0..k {
            for ix in 0..k {
                out.push([ix - h, iy - h, iz - h]);
            }
        }
    }
    Ok(out)
}

/// What a kernel map connects.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum MapKind {
    /// Stride-1 convolution on one coordinate set.
    Submanifold,
    /// Strided convolution onto the coarser set.
    Strided,
    /// Transposed convolution back onto the finer set.
    Transposed,
}

/// Rows per output block of the fused kernels, a function of the output count only (so the
/// blocking, and with it every floating-point sum, is independent of the thread count).
fn block_rows(num_out: usize) -> usize {
    (num_out / 32).clamp(128, 1024)
}

/// Per-offset pair lists plus the block schedule of the fused kernels.
#[derive(Debug)]
pub struct KernelMap {
    kind: MapKind,
    kernel_size: u32,
    num_in: usize,
    num_out: usize,
    offsets: Vec<[i32; 3]>,
    /// `ptr[k]..ptr[k + 1]` are the pairs of offset `k`.
    ptr: Vec<usize>,
    in_rows: Vec<u32>,
    out_rows: Vec<u32>,
    /// Output rows per block.
    block_rows: usize,
    num_blocks: usize,
    /// `seg[k * (num_blocks + 1) + b]`: first pair of offset `k` whose output is in block `b`
    /// or later.
    seg: Vec<usize>,
    transposed: OnceLock<Arc<KernelMap>>,
}

impl KernelMap {
    /// Builds a map from per-offset pair lists (each sorted by output row, outputs unique
    /// within an offset). Checks every index.
    pub fn from_pairs(
        kind: MapKind,
        kernel_size: u32,
        num_in: usize,
        num_out: usize,
        pairs: Vec<(Vec<u32>, Vec<u32>)>,
    ) -> Result<KernelMap> {
        let offsets = kernel_offsets(kernel_size)?;
        if pairs.len() != offsets.len() {
            return Err(Error::invalid(
                "pairs",
                pairs.len(),
                "needs one (inputs, outputs) list per kernel offset",
            ));
        }
        let total: usize = pairs.iter().map(|p| p.0.len()).sum();
        let mut ptr = Vec::with_capacity(offsets.len() + 1);
        let mut in_rows = Vec::with_capacity(total);
        let mut out_rows = Vec::with_capacity(total);
        ptr.push(0);
        for (ins, outs) in pairs {
            if ins.len() != outs.len() {
                return Err(Error::invalid(
                    "pairs",
                    ins.len(),
                    "input and output lists differ in length",
                ));
            }
            if ins.iter().any(|&i| i as usize >= num_in) {
                return Err(Error::invalid(
                    "pairs",
                    num_in,
                    "an input row is out of range",
                ));
            }
            if outs.iter().any(|&o| o as usize >= num_out) {
                return Err(Error::invalid(
                    "pairs",
                    num_out,
                    "an output row is out of range",
                ));
            }
            if outs.windows(2).any(|w| w[0] >= w[1]) {
                return Err(Error::invalid(
                    "pairs",
                    "outputs",
                    "output rows of one offset must be strictly increasing",
                ));
            }
            in_rows.extend_from_slice(&ins);
            out_rows.extend_from_slice(&outs);
            ptr.push(in_rows.len());
        }
        let block_rows = block_rows(num_out);
        let num_blocks = num_out.div_ceil(block_rows);
        let mut seg = Vec::with_capacity(offsets.len() * (num_blocks + 1));
        for k in 0..offsets.len() {
            let outs = &out_rows[ptr[k]..ptr[k + 1]];
            for b in 0..=num_blocks {
                let bound = (b * block_rows) as u32;
                seg.push(ptr[k] + outs.partition_point(|&o| o < bound));
            }
        }
        Ok(KernelMap {
            kind,
            kernel_size,
            num_in,
            num_out,
            offsets,
            ptr,
            in_rows,
            out_rows,
            block_rows,
            num_blocks,
            seg,
            transposed: OnceLock::new(),
        })
    }

    /// Submanifold map of one set onto itself.
    pub fn submanifold(set: &CoordinateSet, kernel_size: u32) -> Result<KernelMap> {
        Self::build(MapKind::Submanifold, set, set, kernel_size)
    }

    /// Strided map from `fine` onto `coarse` (`coarse = fine.strided(f)`).
    pub fn strided(
        fine: &CoordinateSet,
        coarse: &CoordinateSet,
        kernel_size: u32,
    ) -> Result<KernelMap> {
        if coarse.tensor_stride() <= fine.tensor_stride()
            || !coarse.tensor_stride().is_multiple_of(fine.tensor_stride())
        {
            return Err(Error::invalid(
                "tensor_stride",
                coarse.tensor_stride(),
                "the output stride must be a multiple (> 1) of the input stride",
            ));
        }
        Self::build(MapKind::Strided, fine, coarse, kernel_size)
    }

    /// Map of the ME rule: for each output `u` and offset `k`, input `u + d_k·s_in`.
    fn build(
        kind: MapKind,
        input: &CoordinateSet,
        output: &CoordinateSet,
        kernel_size: u32,
    ) -> Result<KernelMap> {
        let offsets = kernel_offsets(kernel_size)?;
        let num_k = offsets.len();
        let s = input.tensor_stride() as i32;
        let reach = (kernel_size / 2) as i32 * s;
        // Shifting a packed key by a packed offset is exact while no moved coordinate leaves
        // the packed range; otherwise look every neighbour up from its coordinate.
        let shift_keys = output.bounds().is_none_or(|b| {
            b.iter()
                .all(|ax| ax[0] - reach > -COORD_LIMIT && ax[1] + reach < COORD_LIMIT)
        });
        let deltas: Vec<i64> = offsets
            .iter()
            .map(|d| key_delta([d[0] * s, d[1] * s, d[2] * s]))
            .collect();
        const CHUNK: usize = 2048;
        type Pairs = Vec<(Vec<u32>, Vec<u32>)>;
        let parts: Vec<Pairs> = output
            .coords()
            .par_chunks(CHUNK)
            .enumerate()
            .map(|(ci, chunk)| {
                let mut per_k: Pairs = (0..num_k).map(|_| (Vec::new(), Vec::new())).collect();
                for (j, c) in chunk.iter().enumerate() {
                    let o = (ci * CHUNK + j) as u32;
                    if shift_keys {
                        let key = pack(*c).map_or(0, |k| k as i64);
                        for (k, d) in deltas.iter().enumerate() {
                            if let Some(i) = input.row_of_key((key + d) as u64) {
                                per_k[k].0.push(i);
                                per_k[k].1.push(o);
                            }
                        }
                    } else {
                        for (k, d) in offsets.iter().enumerate() {
                            let q = [c[0], c[1] + d[0] * s, c[2] + d[1] * s, c[3] + d[2] * s];
                            if let Some(i) = input.row(q) {
                                per_k[k].0.push(i);
                                per_k[k].1.push(o);
                            }
                        }
                    }
                }
                per_k
            })
            .collect();
        let mut pairs: Pairs = (0..num_k)
            .map(|k| {
                let n = parts.iter().map(|p| p[k].0.len()).sum();
                (Vec::with_capacity(n), Vec::with_capacity(n))
            })
            .collect();
        for part in parts {
            for (k, (i, o)) in part.into_iter().enumerate() {
                pairs[k].0.extend(i);
                pairs[k].1.extend(o);
            }
        }
        Self::from_pairs(kind, kernel_size, input.len(), output.len(), pairs)
    }

    /// The map with inputs and outputs swapped (pairs re-sorted by the new output row).
    /// Computed once and cached. The transpose of a strided map is the transposed-conv map;
    /// the transpose of any map carries the gradient with respect to the input features.
    pub fn transposed(&self) -> Arc<KernelMap> {
        self.transposed
            .get_or_init(|| {
                let kind = match self.kind {
                    MapKind::Submanifold => MapKind::Submanifold,
                    MapKind::Strided => MapKind::Transposed,
                    MapKind::Transposed => MapKind::Strided,
                };
                let pairs = (0..self.offsets.len())
                    .map(|k| {
                        let r = self.ptr[k]..self.ptr[k + 1];
                        let mut p: Vec<(u32, u32)> = self.out_rows[r.clone()]
                            .iter()
                            .zip(&self.in_rows[r])
                            .map(|(&o, &i)| (o, i))
                            .collect();
                        // New outputs (old inputs) are unique within an offset.
                        p.sort_unstable_by_key(|&(_, new_out)| new_out);
                        p.into_iter().unzip()
                    })
                    .collect();
                let map =
                    Self::from_pairs(kind, self.kernel_size, self.num_out, self.num_in, pairs)
                        .expect("the transpose of a valid kernel map is valid");
                Arc::new(map)
            })
            .clone()
    }

    /// What the map connects.
    pub fn kind(&self) -> MapKind {
        self.kind
    }

    /// Kernel size `K` (the map has `K³` offsets).
    pub fn kernel_size(&self) -> u32 {
        self.kernel_size
    }

    /// Number of kernel offsets `K³`.
    pub fn kernel_volume(&self) -> usize {
        self.offsets.len()
    }

    /// The offsets in MinkowskiEngine order, in units of the region's tensor stride.
    pub fn offsets(&self) -> &[[i32; 3]] {
        &self.offsets
    }

    /// Number of input rows.
    pub fn num_in(&self) -> usize {
        self.num_in
    }

    /// Number of output rows.
    pub fn num_out(&self) -> usize {
        self.num_out
    }

    /// Total number of (input, output) pairs.
    pub fn num_pairs(&self) -> usize {
        self.in_rows.len()
    }

    /// The pairs of offset `k` as (input rows, output rows), sorted by output row.
    pub fn pairs(&self, k: usize) -> (&[u32], &[u32]) {
        let r = self.ptr[k]..self.ptr[k + 1];
        (&self.in_rows[r.clone()], &self.out_rows[r])
    }

    /// Output rows per block of the fused kernels.
    pub fn block_rows(&self) -> usize {
        self.block_rows
    }

    /// Number of output blocks of the fused kernels.
    pub fn num_blocks(&self) -> usize {
        self.num_blocks
    }

    /// Pair range of offset `k` whose outputs lie in block `b`.
    #[inline]
    pub(crate) fn segment(&self, k: usize, b: usize) -> (usize, usize) {
        let base = k * (self.num_blocks + 1) + b;
        (self.seg[base], self.seg[base + 1])
    }

    /// All input rows (pairs of all offsets, offset-major).
    pub(crate) fn all_in_rows(&self) -> &[u32] {
        &self.in_rows
    }

    /// All output rows (pairs of all offsets, offset-major).
    pub(crate) fn all_out_rows(&self) -> &[u32] {
        &self.out_rows
    }

    /// `ptr[k]..ptr[k + 1]` are the pairs of offset `k`.
    pub(crate) fn offset_range(&self, k: usize) -> (usize, usize) {
        (self.ptr[k], self.ptr[k + 1])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn offsets_follow_minkowski_order() {
        let o = kernel_offsets(3).unwrap();
        assert_eq!(o.len(), 27);
        assert_eq!(o[0], [-1, -1, -1]);
        assert_eq!(o[1], [0, -1, -1]);
        assert_eq!(o[3], [-1, 0, -1]);
        assert_eq!(o[9], [-1, -1, 0]);
        assert_eq!(o[13], [0, 0, 0]);
        assert_eq!(o[26], [1, 1, 1]);
        assert_eq!(kernel_offsets(1).unwrap(), vec![[0, 0, 0]]);
        assert_eq!(kernel_offsets(5).unwrap()[62], [0, 0, 0]);
        assert!(kernel_offsets(2).is_err());
        assert!(kernel_offsets(0).is_err());
    }

    #[test]
    fn from_pairs_checks_indices_and_order() {
        let ok = KernelMap::from_pairs(
            MapKind::Submanifold,
            1,
            3,
            3,
            vec![(vec![2, 0], vec![0, 2])],
        );
        assert!(ok.is_ok());
        let bad_in = KernelMap::from_pairs(MapKind::Submanifold, 1, 3, 3, vec![(vec![3], vec![0])]);
        assert!(bad_in.is_err());
        let unsorted = KernelMap::from_pairs(
            MapKind::Submanifold,
            1,
            3,
            3,
            vec![(vec![0, 1], vec![2, 1])],
        );
        assert!(unsorted.is_err());
        let wrong_k =
            KernelMap::from_pairs(MapKind::Submanifold, 3, 3, 3, vec![(vec![0], vec![0])]);
        assert!(wrong_k.is_err());
    }

    #[test]
    fn segments_cover_each_offset_in_block_order() {
        let n = 1000;
        let set = CoordinateSet::new(
            1,
            (0..n)
                .map(|i| [0, i % 10, (i / 10) % 10, i / 100])
                .collect(),
        )
        .unwrap();
        let map = KernelMap::submanifold(&set, 3).unwrap();
        assert_eq!(map.block_rows(), 128);
        assert_eq!(map.num_blocks(), 8);
        for k in 0..27 {
            let (s, e) = map.offset_range(k);
            assert_eq!(map.segment(k, 0).0, s);
            assert_eq!(map.segment(k, map.num_blocks() - 1).1, e);
            for b in 0..map.num_blocks() {
                let (bs, be) = map.segment(k, b);
                for &o in &map.all_out_rows()[bs..be] {
                    assert_eq!(o as usize / map.block_rows(), b);
                }
            }
        }
        // The centre offset of a submanifold map pairs every row with itself.
        let (ins, outs) = map.pairs(13);
        assert_eq!(ins, outs);
        assert_eq!(ins.len(), n as usize);
        // The transpose of a submanifold map swaps offsets k and K³-1-k.
        let t = map.transposed();
        for k in 0..27 {
            assert_eq!(t.pairs(k), map.pairs(26 - k));
        }
    }
}
