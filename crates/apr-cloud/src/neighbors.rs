//! Exact nearest-neighbour search in 3-D: the one spatial index every crate uses.
//!
//! A purpose-built index rather than a wrapper: on LiDAR data (120k reference points, 100k
//! queries from a second scan) kiddo 6.3's `nearest_one` measured 2–3× slower than the
//! project's first k-d tree (docs/PERFORMANCE.md), and 1-NN of whole scans is the inner loop of
//! ICP, overlap ratios, Chamfer targets and positive-pair mining. [`KdTree`] keeps its name;
//! since the 1-NN speed work it is a binary radix tree over Morton-sorted points, which builds
//! in a few linear passes instead of a median recursion:
//!
//! * the points are sorted by the Morton (Z-order) code of a cubic grid over their bounding box
//!   (a stable LSD radix sort) and stored structure-of-arrays in that order, so a leaf's
//!   distances are one auto-vectorised loop over a fixed window of [`LEAF_SIZE`] lanes;
//! * a node splits its slot range where the highest differing Morton bit flips: a midpoint
//!   split of its octree cell along one axis, so siblings never overlap (a run of equal codes,
//!   which only duplicates or near-duplicates produce, is split at its middle). Every node
//!   stores the tight box of its points, and a descent prunes a node when the squared distance
//!   from the query to that box exceeds the current bound. The box distance is computed with
//!   the same operations, in the same order, as a point's distance, so by monotonicity of IEEE
//!   rounding it never exceeds the `f32` distance of any point inside: pruning is exact, not
//!   approximately so;
//! * batched 1-NN queries are processed in the same Morton order. Each query starts from the
//!   previous query's answer as its candidate (its distance is a valid upper bound), climbs from
//!   that answer's leaf to the lowest ancestor whose split cell holds the query's candidate ball
//!   with room to spare (every point outside that subtree is then provably farther), and
//!   searches only that subtree. Results are returned in query order.
//!
//! Distances are *squared* wherever they are returned (`distance_sq`, \[m²\]); radius arguments
//! are plain metres. All queries are exact. **Ties** (points at exactly the same `f32` squared
//! distance, computed as `dx² + dy² + dz²` in that order, like [`crate::dist_sq`]) resolve to
//! the lower original index: `nearest` returns the first index of the minimum, as a brute-force
//! scan would, and `knn`, `within` and `hybrid` order their results by (distance, index).
//! Batched queries run in parallel (rayon) and give the same results as the single queries.

use rayon::prelude::*;

use crate::{Error, Result};

/// One neighbour: its index in the indexed point set and its squared distance \[m²\].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Neighbor {
    /// Index into the points the tree was built from.
    pub index: u32,
    /// Squared Euclidean distance to the query \[m²\].
    pub distance_sq: f32,
}

/// Number of points in a leaf (the last real leaf may hold fewer).
pub const LEAF_SIZE: usize = 16;
const L: usize = LEAF_SIZE;
// Leaves are scanned in quarters of four lanes and their minima found through a `u32` mask.
const _: () = assert!(LEAF_SIZE.is_multiple_of(4) && LEAF_SIZE <= 32);

/// Queries per parallel task in the batched 1-NN (each task warm-starts within itself).
const BATCH_CHUNK: usize = 1024;

/// A node's bounding box: `[min x, min y, min z, max x, max y, max z]`.
type Bounds = [f32; 6];

/// A descent holds at most one pending sibling per level. Splits on Morton bits give at most
/// 63 levels, splits inside runs of equal codes at most 32 more.
const STACK: usize = 100;

type Stack = [(u32, f32); STACK];

/// A node's exclusion cell (see `KdTree::cells`) and its parent, read together on a climb.
/// Below a split inside a run of equal Morton codes the sibling's points share the cell, so
/// such nodes get an empty cell (`[+inf; 3]`, `[-inf; 3]`), which no query is safely inside.
#[derive(Debug, Clone, Copy)]
#[repr(C, align(32))]
struct Cell {
    bounds: Bounds,
    /// The parent node (the root's is itself).
    parent: u32,
}

/// Index of the root in `nodes` (slot 0 is a dummy, so that sibling pairs share a cache line).
const ROOT: usize = 1;

#[derive(Debug, Clone, Copy)]
#[repr(C, align(32))]
struct Node {
    /// Tight box of the node's points.
    bounds: Bounds,
    /// Inner node: index of the first child (the second is `a + 1`). Leaf: first slot.
    a: u32,
    /// Inner node: 0. Leaf: one past the last slot (at most [`LEAF_SIZE`] after `a`).
    b: u32,
}

impl Node {
    #[inline(always)]
    fn is_leaf(&self) -> bool {
        self.b != 0
    }
}

/// A static spatial index over 3-D points (`f32`); see the module documentation.
#[derive(Debug, Clone)]
pub struct KdTree {
    /// Coordinates in slot (Morton) order, one array per axis, padded with [`LEAF_SIZE`] lanes
    /// of `+inf` so every leaf can be read as a full window.
    coords: [Vec<f32>; 3],
    /// Original index of each slot; padding slots hold `u32::MAX`.
    index: Vec<u32>,
    /// Nodes, parents before children, the root at [`ROOT`].
    nodes: Vec<Node>,
    /// Per node, a box outside of which every point not in the node's subtree lies (on or
    /// beyond one of its faces): the split planes of its ancestors, taken from the sibling's
    /// tight box. Lets a batched query start below the root (see `start_node`).
    cells: Vec<Cell>,
    len: usize,
    /// Grid the Morton codes are computed on (shared by the points and batched queries).
    frame: MortonFrame,
}

#[inline(always)]
fn d2(p: &[f32; 3], q: &[f32; 3]) -> f32 {
    let d = [p[0] - q[0], p[1] - q[1], p[2] - q[2]];
    d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
}

/// Squared distance from `q` to a box; never above the [`d2`] of a point inside (see the module
/// documentation), `+inf` for an empty box.
#[inline(always)]
fn box_d2(b: &Bounds, q: &[f32; 3]) -> f32 {
    let o = [
        fmax(fmax(b[0] - q[0], q[0] - b[3]), 0.0),
        fmax(fmax(b[1] - q[1], q[1] - b[4]), 0.0),
        fmax(fmax(b[2] - q[2], q[2] - b[5]), 0.0),
    ];
    o[0] * o[0] + o[1] * o[1] + o[2] * o[2]
}

/// `max` as one instruction (`maxss`); unlike `f32::max` it makes no promise about NaN, which
/// only a NaN query can produce (its distances are NaN and it gets an unspecified neighbour).
#[inline(always)]
fn fmax(a: f32, b: f32) -> f32 {
    if a > b { a } else { b }
}

/// `min` as one instruction (`minss`); see [`fmax`].
#[inline(always)]
fn fmin(a: f32, b: f32) -> f32 {
    if a < b { a } else { b }
}

/// The best 1-NN candidate so far.
#[derive(Clone, Copy)]
struct Best {
    d: f32,
    index: u32,
    slot: usize,
    /// A node near the candidate (the leaf it was found in), where the next query's climb
    /// begins.
    node: usize,
}

impl Best {
    /// Whether `(d, index)` beats the candidate: smaller distance, or equal and lower index.
    #[inline(always)]
    fn beaten_by(&self, d: f32, index: u32) -> bool {
        d < self.d || (d == self.d && index < self.index)
    }
}

impl KdTree {
    /// Builds the index. An empty slice gives a tree that finds nothing.
    ///
    /// Fails on NaN or infinite coordinates ([`Error::NonFinitePoint`]) and on more than
    /// `u32::MAX` points.
    pub fn new(points: &[[f32; 3]]) -> Result<KdTree> {
        crate::check_finite(points)?;
        if points.len() > u32::MAX as usize {
            return Err(Error::invalid(
                "points.len()",
                points.len(),
                "more than u32::MAX points cannot be indexed",
            ));
        }
        let n = points.len();
        let Some(bb) = crate::Aabb::from_points(points) else {
            return Ok(KdTree {
                coords: [Vec::new(), Vec::new(), Vec::new()],
                index: Vec::new(),
                nodes: Vec::new(),
                cells: Vec::new(),
                len: 0,
                frame: MortonFrame {
                    origin: [0.0; 3],
                    extent: 0.0,
                },
            });
        };
        let frame = MortonFrame::new(&bb);
        let (keys, idx_bits) = frame.sorted_keys(points);
        let idx_mask = (1u64 << idx_bits) - 1;
        let mut coords = [
            vec![f32::INFINITY; n + L],
            vec![f32::INFINITY; n + L],
            vec![f32::INFINITY; n + L],
        ];
        let mut index = vec![u32::MAX; n + L];
        {
            let [xs, ys, zs] = &mut coords;
            const GATHER: usize = 4096;
            xs[..n]
                .par_chunks_mut(GATHER)
                .zip(ys[..n].par_chunks_mut(GATHER))
                .zip(zs[..n].par_chunks_mut(GATHER))
                .zip(index[..n].par_chunks_mut(GATHER))
                .zip(keys.par_chunks(GATHER))
                .for_each(|((((xs, ys), zs), ids), ks)| {
                    for (k, &key) in ks.iter().enumerate() {
                        let i = (key & idx_mask) as u32;
                        let p = points[i as usize];
                        (ids[k], xs[k], ys[k], zs[k]) = (i, p[0], p[1], p[2]);
                    }
                });
        }
        let cap = 4 * n / L + 3;
        let blank = Node {
            bounds: [0.0; 6],
            a: 0,
            b: 0,
        };
        let mut builder = Builder {
            codes: &keys,
            idx_bits,
            coords: &coords,
            nodes: Vec::with_capacity(cap),
            axis: Vec::with_capacity(cap),
        };
        builder.nodes.extend([blank, blank]);
        builder.axis.extend([NO_AXIS, NO_AXIS]);
        builder.fill(ROOT, 0, n);
        let Builder { nodes, axis, .. } = builder;
        // Cells and parents, top-down (children always come after their parent).
        let inf = f32::INFINITY;
        let mut cells = vec![
            Cell {
                bounds: [-inf, -inf, -inf, inf, inf, inf],
                parent: ROOT as u32,
            };
            nodes.len()
        ];
        for i in ROOT..nodes.len() {
            let node = nodes[i];
            if node.is_leaf() {
                continue;
            }
            let c = node.a as usize;
            let cell = cells[i].bounds;
            let (lc, rc) = if axis[i] == NO_AXIS {
                let empty = [inf, inf, inf, -inf, -inf, -inf];
                (empty, empty)
            } else {
                // Grid order is monotone in the coordinate, so the left child's points lie
                // strictly below the right child's on the split axis.
                let ax = axis[i] as usize;
                let (mut lc, mut rc) = (cell, cell);
                lc[ax + 3] = lc[ax + 3].min(nodes[c + 1].bounds[ax]);
                rc[ax] = rc[ax].max(nodes[c].bounds[ax + 3]);
                (lc, rc)
            };
            let parent = i as u32;
            cells[c] = Cell { bounds: lc, parent };
            cells[c + 1] = Cell { bounds: rc, parent };
        }
        Ok(KdTree {
            coords,
            index,
            nodes,
            cells,
            len: n,
            frame,
        })
    }

    /// Number of indexed points.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether the tree indexes no points.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The nearest point to `query` (the lowest index among equidistant ones), or `None` for an
    /// empty tree.
    pub fn nearest(&self, query: &[f32; 3]) -> Option<Neighbor> {
        if self.is_empty() {
            return None;
        }
        let mut stack: Stack = [(0, 0.0); STACK];
        let best = self.nearest_from(ROOT, query, self.candidate(0, ROOT, query), &mut stack);
        Some(Neighbor {
            index: best.index,
            distance_sq: best.d,
        })
    }

    /// The `k` nearest points, closest first, ties by index (fewer when the tree is smaller
    /// than `k`).
    pub fn knn(&self, query: &[f32; 3], k: usize) -> Vec<Neighbor> {
        self.knn_bounded(query, k, f32::INFINITY)
    }

    /// Every point within `radius` \[m\] (inclusive), closest first, ties by index.
    pub fn within(&self, query: &[f32; 3], radius: f32) -> Vec<Neighbor> {
        let mut v = self.within_unsorted(query, radius);
        v.sort_unstable_by(|a, b| {
            a.distance_sq
                .total_cmp(&b.distance_sq)
                .then(a.index.cmp(&b.index))
        });
        v
    }

    /// Every point within `radius` \[m\] (inclusive), in no particular order (faster).
    pub fn within_unsorted(&self, query: &[f32; 3], radius: f32) -> Vec<Neighbor> {
        let r2 = radius * radius;
        let mut out = Vec::new();
        if self.is_empty() || r2.is_nan() || radius < 0.0 {
            return out;
        }
        self.descend(
            query,
            &mut out,
            |_| r2,
            |out, index, d| {
                if d <= r2 {
                    out.push(Neighbor {
                        index,
                        distance_sq: d,
                    });
                }
            },
        );
        out
    }

    /// At most `max_nn` nearest points within `radius` \[m\] (inclusive), closest first: Open3D's
    /// `KDTreeSearchParamHybrid(radius, max_nn)` semantics.
    pub fn hybrid(&self, query: &[f32; 3], radius: f32, max_nn: usize) -> Vec<Neighbor> {
        if radius < 0.0 || radius.is_nan() {
            return Vec::new();
        }
        self.knn_bounded(query, max_nn, radius * radius)
    }

    /// [`KdTree::nearest`] for many queries, in parallel; `None` only for an empty tree.
    pub fn nearest_batch(&self, queries: &[[f32; 3]]) -> Option<Vec<Neighbor>> {
        if self.is_empty() {
            return None;
        }
        let order = self.frame.order(queries);
        let blank = Neighbor {
            index: 0,
            distance_sq: 0.0,
        };
        let mut sorted = vec![blank; queries.len()];
        sorted
            .par_chunks_mut(BATCH_CHUNK)
            .zip(order.par_chunks(BATCH_CHUNK))
            .for_each(|(out, ids)| {
                // Gathered first: the loads overlap here, not inside the dependent search loop.
                let qs: Vec<[f32; 3]> = ids.iter().map(|&qi| queries[qi as usize]).collect();
                let (mut slot, mut node) = (0, ROOT);
                let mut stack: Stack = [(0, 0.0); STACK];
                for (o, q) in out.iter_mut().zip(&qs) {
                    // The previous answer is a real point: its distance bounds this answer,
                    // and its leaf is where the climb to a safe starting node begins.
                    let cand = self.candidate(slot, node, q);
                    let start = self.start_node(node, q, cand.d);
                    let best = self.nearest_from(start, q, cand, &mut stack);
                    (slot, node) = (best.slot, best.node);
                    *o = Neighbor {
                        index: best.index,
                        distance_sq: best.d,
                    };
                }
            });
        let mut result = vec![blank; queries.len()];
        for (n, &qi) in sorted.iter().zip(&order) {
            result[qi as usize] = *n;
        }
        Some(result)
    }

    /// [`KdTree::knn`] for many queries, in parallel.
    pub fn knn_batch(&self, queries: &[[f32; 3]], k: usize) -> Vec<Vec<Neighbor>> {
        queries
            .par_iter()
            .with_min_len(256)
            .map(|q| self.knn(q, k))
            .collect()
    }

    /// [`KdTree::within`] for many queries, in parallel.
    pub fn within_batch(&self, queries: &[[f32; 3]], radius: f32) -> Vec<Vec<Neighbor>> {
        queries
            .par_iter()
            .with_min_len(256)
            .map(|q| self.within(q, radius))
            .collect()
    }

    /// [`KdTree::hybrid`] for many queries, in parallel.
    pub fn hybrid_batch(
        &self,
        queries: &[[f32; 3]],
        radius: f32,
        max_nn: usize,
    ) -> Vec<Vec<Neighbor>> {
        queries
            .par_iter()
            .with_min_len(256)
            .map(|q| self.hybrid(q, radius, max_nn))
            .collect()
    }

    /// The point in `slot` as a 1-NN candidate for `q`.
    #[inline(always)]
    fn candidate(&self, slot: usize, node: usize, q: &[f32; 3]) -> Best {
        Best {
            d: d2(&self.point(slot), q),
            index: self.index[slot],
            slot,
            node,
        }
    }

    /// The lowest ancestor of `node` (itself included) whose cell holds `q` with every face
    /// farther than `bound_sq`: every point outside its subtree is then strictly farther from
    /// `q` than `bound_sq`, so a search for a candidate at most that far may start there. For
    /// a point `p` beyond a face `f` on axis `a`, `|p_a - q_a| >= |f - q_a|` holds after
    /// rounding too (rounding is monotone), and the computed `d2(p, q) >= (p_a - q_a)²`, so the
    /// test is exact in `f32`.
    #[inline(always)]
    fn start_node(&self, mut node: usize, q: &[f32; 3], bound_sq: f32) -> usize {
        while node != ROOT {
            let cell = &self.cells[node];
            let c = &cell.bounds;
            let m = fmin(
                fmin(
                    fmin(q[0] - c[0], c[3] - q[0]),
                    fmin(q[1] - c[1], c[4] - q[1]),
                ),
                fmin(q[2] - c[2], c[5] - q[2]),
            );
            if m > 0.0 && m * m > bound_sq {
                return node;
            }
            node = cell.parent as usize;
        }
        ROOT
    }

    #[inline(always)]
    fn point(&self, slot: usize) -> [f32; 3] {
        [
            self.coords[0][slot],
            self.coords[1][slot],
            self.coords[2][slot],
        ]
    }

    /// The best of `best` and every point: smallest distance, then lowest index.
    #[inline]
    fn nearest_from(&self, start: usize, q: &[f32; 3], mut best: Best, stack: &mut Stack) -> Best {
        let mut top = 0;
        let mut ni = start;
        loop {
            let node = &self.nodes[ni];
            if node.is_leaf() {
                self.scan_leaf(node.a as usize, ni, q, &mut best);
            } else {
                let c = node.a as usize;
                let dl = box_d2(&self.nodes[c].bounds, q);
                let dr = box_d2(&self.nodes[c + 1].bounds, q);
                let (near, dn, far, df) = if dl <= dr {
                    (c, dl, c + 1, dr)
                } else {
                    (c + 1, dr, c, dl)
                };
                // A box at exactly the bound may hold an equidistant point of lower index.
                if dn <= best.d {
                    if df <= best.d {
                        stack[top] = (far as u32, df);
                        top += 1;
                    }
                    ni = near;
                    continue;
                }
            }
            loop {
                if top == 0 {
                    return best;
                }
                top -= 1;
                let (n, d) = stack[top];
                if d <= best.d {
                    ni = n as usize;
                    break;
                }
            }
        }
    }

    /// Offers the [`LEAF_SIZE`] slots from `start` to `best` (a leaf and, past its end, real
    /// points of the next leaves or padding: both are harmless candidates).
    #[inline(always)]
    fn scan_leaf(&self, start: usize, node: usize, q: &[f32; 3], best: &mut Best) {
        let window = |a: usize| -> &[f32; L] {
            self.coords[a][start..start + L]
                .try_into()
                .expect("padded to a full window")
        };
        let (xs, ys, zs) = (window(0), window(1), window(2));
        let mut d = [0f32; L];
        for (k, dk) in d.iter_mut().enumerate() {
            let dx = xs[k] - q[0];
            let dy = ys[k] - q[1];
            let dz = zs[k] - q[2];
            *dk = dx * dx + dy * dy + dz * dz;
        }
        // Lane-wise minimum of the four quarters (vectorises), then of four values.
        let mut m4 = [f32::INFINITY; 4];
        for chunk in d.chunks_exact(4) {
            for (m, &x) in m4.iter_mut().zip(chunk) {
                *m = fmin(*m, x);
            }
        }
        let min = fmin(fmin(m4[0], m4[1]), fmin(m4[2], m4[3]));
        if min <= best.d {
            // The leaf's best is (min, lowest index among the lanes at min).
            let mut at_min = 0u32;
            for (k, &dk) in d.iter().enumerate() {
                at_min |= u32::from(dk == min) << k;
            }
            let mut k = at_min.trailing_zeros() as usize;
            let mut index = self.index[start + k];
            let mut rest = at_min & at_min.wrapping_sub(1);
            while rest != 0 {
                let j = rest.trailing_zeros() as usize;
                if self.index[start + j] < index {
                    (k, index) = (j, self.index[start + j]);
                }
                rest &= rest - 1;
            }
            if best.beaten_by(min, index) {
                *best = Best {
                    d: min,
                    index,
                    slot: start + k,
                    node,
                };
            }
        }
    }

    /// The k best within `bound_sq` (inclusive), by (distance, index).
    fn knn_bounded(&self, q: &[f32; 3], k: usize, bound_sq: f32) -> Vec<Neighbor> {
        if k == 0 || self.is_empty() {
            return Vec::new();
        }
        // Sorted ascending by (distance, index); once full, the k-th distance bounds the rest.
        let mut best: Vec<(f32, u32)> = Vec::with_capacity(k + 1);
        self.descend(
            q,
            &mut best,
            |best| {
                if best.len() == k {
                    best[k - 1].0
                } else {
                    bound_sq
                }
            },
            |best, index, d| {
                if d <= bound_sq && (best.len() < k || (d, index) < best[k - 1]) {
                    let pos = best.partition_point(|e| *e < (d, index));
                    best.insert(pos, (d, index));
                    best.truncate(k);
                }
            },
        );
        best.into_iter()
            .map(|(distance_sq, index)| Neighbor { index, distance_sq })
            .collect()
    }

    /// Visits every point of every leaf whose box is within `bound(state)` (inclusive) of `q`;
    /// the bound may shrink as `visit` updates the state.
    fn descend<S, B, V>(&self, q: &[f32; 3], state: &mut S, bound: B, mut visit: V)
    where
        B: Fn(&S) -> f32,
        V: FnMut(&mut S, u32, f32),
    {
        let Some(root) = self.nodes.get(ROOT) else {
            return;
        };
        let mut stack: Stack = [(0u32, 0f32); STACK];
        stack[0] = (ROOT as u32, box_d2(&root.bounds, q));
        let mut top = 1;
        while top > 0 {
            top -= 1;
            let (ni, lb) = stack[top];
            if lb > bound(state) {
                continue;
            }
            let node = &self.nodes[ni as usize];
            if node.is_leaf() {
                for slot in node.a as usize..node.b as usize {
                    visit(state, self.index[slot], d2(&self.point(slot), q));
                }
                continue;
            }
            let c = node.a as usize;
            let dl = box_d2(&self.nodes[c].bounds, q);
            let dr = box_d2(&self.nodes[c + 1].bounds, q);
            let ((near, dn), (far, df)) = if dl <= dr {
                ((c, dl), (c + 1, dr))
            } else {
                ((c + 1, dr), (c, dl))
            };
            let b = bound(state);
            if df <= b {
                stack[top] = (far as u32, df);
                top += 1;
            }
            if dn <= b {
                stack[top] = (near as u32, dn);
                top += 1;
            }
        }
    }
}

/// Builds the nodes over Morton-sorted slots: a node splits where the highest Morton bit that
/// differs inside it flips (a midpoint split of its octree cell along one axis, so siblings
/// never overlap), or at the middle of a run of equal codes.
struct Builder<'a> {
    codes: &'a [u64],
    idx_bits: u32,
    coords: &'a [Vec<f32>; 3],
    nodes: Vec<Node>,
    /// Per node, the axis of its Morton-bit split, or [`NO_AXIS`] (leaf, or a split inside a
    /// run of equal codes, which separates nothing in space).
    axis: Vec<u8>,
}

const NO_AXIS: u8 = u8::MAX;

impl Builder<'_> {
    /// Fills node `me` (already pushed) over slots `a..b` (non-empty); children are pushed
    /// side by side, so the second child is always `child + 1`.
    fn fill(&mut self, me: usize, a: usize, b: usize) {
        if b - a <= L {
            self.nodes[me].a = a as u32;
            self.nodes[me].b = b as u32;
            let mut bx = [
                f32::INFINITY,
                f32::INFINITY,
                f32::INFINITY,
                f32::NEG_INFINITY,
                f32::NEG_INFINITY,
                f32::NEG_INFINITY,
            ];
            for slot in a..b {
                for ax in 0..3 {
                    let v = self.coords[ax][slot];
                    bx[ax] = bx[ax].min(v);
                    bx[ax + 3] = bx[ax + 3].max(v);
                }
            }
            self.nodes[me].bounds = bx;
            return;
        }
        let shift = self.idx_bits;
        let (first, last) = (self.codes[a] >> shift, self.codes[b - 1] >> shift);
        let mid = if first == last {
            (a + b) / 2
        } else {
            let bit = 63 - (first ^ last).leading_zeros();
            // Bit `bit` of the interleaved code belongs to axis `bit % 3`.
            self.axis[me] = (bit % 3) as u8;
            a + self.codes[a..b].partition_point(|&k| (k >> shift) >> bit & 1 == 0)
        };
        let c = self.nodes.len();
        self.nodes.extend([self.nodes[me], self.nodes[me]]);
        self.axis.extend([NO_AXIS, NO_AXIS]);
        self.fill(c, a, mid);
        self.fill(c + 1, mid, b);
        let (l, r) = (self.nodes[c].bounds, self.nodes[c + 1].bounds);
        let mut u = l;
        for ax in 0..3 {
            u[ax] = l[ax].min(r[ax]);
            u[ax + 3] = l[ax + 3].max(r[ax + 3]);
        }
        self.nodes[me].bounds = u;
        self.nodes[me].a = c as u32;
        self.nodes[me].b = 0;
    }
}

/// The cubic grid Morton codes are computed on: the points' bounding box corner and its widest
/// extent \[m\].
#[derive(Debug, Clone, Copy)]
struct MortonFrame {
    origin: [f32; 3],
    extent: f32,
}

impl MortonFrame {
    fn new(b: &crate::Aabb) -> MortonFrame {
        let e = b.extent();
        MortonFrame {
            origin: b.min,
            extent: e[0].max(e[1]).max(e[2]),
        }
    }

    /// Keys `code << idx_bits | i` sorted by code (stable: equal codes in index order), and
    /// `idx_bits`. Codes interleave as many bits per axis (at most 13) as fit beside the index;
    /// points outside the frame (queries) are clamped to its faces.
    fn sorted_keys(&self, points: &[[f32; 3]]) -> (Vec<u64>, u32) {
        let idx_bits = (usize::BITS - points.len().saturating_sub(1).leading_zeros()).max(1);
        // 13 bits per axis (a cell of 2 cm on a 160 m scan) keep the sort at three passes.
        let bits = ((64 - idx_bits) / 3).min(13);
        let cells = ((1u32 << bits) - 1) as f32;
        let scale = if self.extent > 0.0 {
            cells / self.extent
        } else {
            0.0
        };
        let o = self.origin;
        let mut keys: Vec<u64> = points
            .par_iter()
            .with_min_len(4096)
            .enumerate()
            .map(|(i, p)| {
                // NaN (only possible in queries) converts to cell 0.
                let c = |a: usize| ((p[a] - o[a]) * scale).clamp(0.0, cells) as u32;
                let code = spread(c(0)) | spread(c(1)) << 1 | spread(c(2)) << 2;
                code << idx_bits | i as u64
            })
            .collect();
        radix_sort(&mut keys, idx_bits, 3 * bits);
        (keys, idx_bits)
    }

    /// Indices of `queries` in Morton order on this frame (ties by index).
    fn order(&self, queries: &[[f32; 3]]) -> Vec<u32> {
        let (keys, idx_bits) = self.sorted_keys(queries);
        let mask = (1u64 << idx_bits) - 1;
        keys.into_iter().map(|k| (k & mask) as u32).collect()
    }
}

/// `SPREAD[v]`: the 10 bits of `v` moved to every third bit.
static SPREAD: [u32; 1024] = {
    let mut t = [0u32; 1024];
    let mut v = 0;
    while v < 1024 {
        let mut bit = 0;
        while bit < 10 {
            t[v] |= (((v >> bit) & 1) as u32) << (3 * bit);
            bit += 1;
        }
        v += 1;
    }
    t
};

/// The low 21 bits of `v`, spread to every third bit.
#[inline(always)]
fn spread(v: u32) -> u64 {
    let v = v as usize;
    SPREAD[v & 1023] as u64
        | (SPREAD[(v >> 10) & 1023] as u64) << 30
        | (SPREAD[(v >> 20) & 1] as u64) << 60
}

/// Stable LSD radix sort of `keys` by bits `lo..lo + width` (the bits above must be zero).
/// Passes whose digit is the same in every key are skipped.
fn radix_sort(keys: &mut Vec<u64>, lo: u32, width: u32) {
    let n = keys.len();
    if n < 2 || width == 0 {
        return;
    }
    if n < 256 {
        keys.sort_unstable();
        return;
    }
    let passes = width.div_ceil(13);
    let digit = width.div_ceil(passes);
    let buckets = 1usize << digit;
    let mask = (buckets - 1) as u64;
    let mut hist = vec![0u32; passes as usize * buckets];
    for &k in keys.iter() {
        for p in 0..passes {
            let d = ((k >> (lo + p * digit)) & mask) as usize;
            hist[p as usize * buckets + d] += 1;
        }
    }
    let mut tmp = vec![0u64; n];
    for p in 0..passes {
        let h = &mut hist[p as usize * buckets..(p as usize + 1) * buckets];
        if h.iter().any(|&c| c as usize == n) {
            continue;
        }
        let mut sum = 0u32;
        for c in h.iter_mut() {
            let next = sum + *c;
            *c = sum;
            sum = next;
        }
        let shift = lo + p * digit;
        for &k in keys.iter() {
            let d = ((k >> shift) & mask) as usize;
            tmp[h[d] as usize] = k;
            h[d] += 1;
        }
        std::mem::swap(keys, &mut tmp);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dist_sq;
    use rand::{RngExt, SeedableRng};

    fn random_points(n: usize, seed: u64) -> Vec<[f32; 3]> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                [
                    rng.random_range(-20.0..20.0),
                    rng.random_range(-20.0..20.0),
                    rng.random_range(-2.0..2.0),
                ]
            })
            .collect()
    }

    fn brute_knn(pts: &[[f32; 3]], q: &[f32; 3], k: usize) -> Vec<f32> {
        let mut d: Vec<f32> = pts.iter().map(|p| dist_sq(p, q)).collect();
        d.sort_by(f32::total_cmp);
        d.truncate(k);
        d
    }

    #[test]
    fn knn_within_and_nearest_match_brute_force() {
        let pts = random_points(3000, 1);
        let queries = random_points(200, 2);
        let tree = KdTree::new(&pts).unwrap();
        let nn = tree.nearest_batch(&queries).unwrap();
        for (q, n) in queries.iter().zip(&nn) {
            let want = brute_knn(&pts, q, 1)[0];
            assert_eq!(n.distance_sq, want);
            assert_eq!(dist_sq(&pts[n.index as usize], q), want);
            assert_eq!(tree.nearest(q).unwrap().distance_sq, want);
            let k = tree.knn(q, 7);
            let dk: Vec<f32> = k.iter().map(|n| n.distance_sq).collect();
            assert_eq!(dk, brute_knn(&pts, q, 7));
            for n in &k {
                assert_eq!(dist_sq(&pts[n.index as usize], q), n.distance_sq);
            }
            let r = 2.5f32;
            let w = tree.within(q, r);
            let want_count = pts.iter().filter(|p| dist_sq(p, q) <= r * r).count();
            assert_eq!(w.len(), want_count);
            assert!(w.windows(2).all(|p| p[0].distance_sq <= p[1].distance_sq));
            let h = tree.hybrid(q, r, 5);
            assert_eq!(h.len(), want_count.min(5));
            assert_eq!(
                &w[..h.len()]
                    .iter()
                    .map(|n| n.distance_sq)
                    .collect::<Vec<_>>(),
                &h.iter().map(|n| n.distance_sq).collect::<Vec<_>>()
            );
        }
    }

    #[test]
    fn duplicates_and_boundaries_are_exact() {
        // Many identical points and points exactly on the radius.
        let mut pts = vec![[1.0, 0.0, 0.0]; 50];
        pts.extend((0..50).map(|i| [0.0, i as f32, 0.0]));
        let tree = KdTree::new(&pts).unwrap();
        assert_eq!(tree.within(&[0.0, 0.0, 0.0], 1.0).len(), 52);
        assert_eq!(tree.knn(&[1.0, 0.0, 0.0], 60).len(), 60);
        assert_eq!(tree.knn(&[1.0, 0.0, 0.0], 200).len(), 100);
        assert_eq!(
            tree.nearest(&[1.0, 0.1, 0.0]).unwrap().distance_sq,
            0.1f32 * 0.1
        );
        let batch = tree.nearest_batch(&pts).unwrap();
        assert!(batch.iter().all(|n| n.distance_sq == 0.0));
    }

    #[test]
    fn empty_tree_finds_nothing_and_nan_is_rejected() {
        let t = KdTree::new(&[]).unwrap();
        assert!(t.nearest(&[0.0; 3]).is_none());
        assert!(t.knn(&[0.0; 3], 3).is_empty());
        assert!(t.within(&[0.0; 3], 1.0).is_empty());
        assert!(t.nearest_batch(&[[0.0; 3]]).is_none());
        assert!(matches!(
            KdTree::new(&[[0.0, f32::NAN, 0.0]]),
            Err(Error::NonFinitePoint { index: 0, .. })
        ));
    }

    /// Brute-force 1-NN: the first index of the minimum distance.
    fn brute_nearest(pts: &[[f32; 3]], q: &[f32; 3]) -> Neighbor {
        let mut best = Neighbor {
            index: 0,
            distance_sq: f32::INFINITY,
        };
        for (i, p) in pts.iter().enumerate() {
            let d = dist_sq(p, q);
            if d < best.distance_sq {
                best = Neighbor {
                    index: i as u32,
                    distance_sq: d,
                };
            }
        }
        best
    }

    /// Batched and single 1-NN must equal brute force exactly: distance and index (the lowest
    /// among equidistant points).
    fn assert_nearest_is_brute_force(pts: &[[f32; 3]], queries: &[[f32; 3]]) {
        let tree = KdTree::new(pts).unwrap();
        let batch = tree.nearest_batch(queries).unwrap();
        for (q, got) in queries.iter().zip(&batch) {
            let want = brute_nearest(pts, q);
            assert_eq!(*got, want, "query {q:?}");
            assert_eq!(tree.nearest(q).unwrap(), want, "query {q:?}");
        }
    }

    #[test]
    fn nearest_batch_equals_brute_force_on_random_cloud() {
        let pts = random_points(20_000, 11);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(12);
        // Queries inside and well outside the cloud's box, plus queries on points.
        let mut queries: Vec<[f32; 3]> = (0..4000)
            .map(|_| {
                [
                    rng.random_range(-30.0..30.0),
                    rng.random_range(-30.0..30.0),
                    rng.random_range(-6.0..6.0),
                ]
            })
            .collect();
        queries.extend(pts.iter().step_by(17).copied());
        assert_nearest_is_brute_force(&pts, &queries);
    }

    /// Clustered points with exact duplicates, a cluster of distinct points inside one Morton
    /// cell (more than a leaf, so it is split inside a run of equal codes), and a lattice whose
    /// half-integer queries are equidistant from several points.
    fn clustered_cloud(seed: u64) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut pts = Vec::new();
        let mut queries = Vec::new();
        for _ in 0..40 {
            let c: [f32; 3] = [
                rng.random_range(-50.0..50.0),
                rng.random_range(-50.0..50.0),
                rng.random_range(-3.0..3.0),
            ];
            let spread = rng.random_range(0.01..0.5f32);
            for _ in 0..150 {
                let p = c.map(|x| x + rng.random_range(-spread..spread));
                // Up to three exact copies of each point.
                for _ in 0..rng.random_range(1..4) {
                    pts.push(p);
                }
                queries.push(p.map(|x| x + rng.random_range(-spread..spread) * 0.3));
            }
        }
        let tight = [12.5f32, -7.25, 1.0];
        for i in 0..(5 * LEAF_SIZE) {
            pts.push(tight.map(|x| x + (i as f32) * 1e-5));
            queries.push(tight.map(|x| x + (i as f32) * 1e-5 + rng.random_range(-4e-5..4e-5)));
        }
        for x in -3..=3 {
            for y in -3..=3 {
                for z in 0..2 {
                    pts.push([x as f32, y as f32, z as f32]);
                    queries.push([x as f32 + 0.5, y as f32 + 0.5, z as f32 + 0.5]);
                    queries.push([x as f32 + 0.5, y as f32, z as f32]);
                }
            }
        }
        queries.extend(pts.iter().step_by(7).copied());
        (pts, queries)
    }

    #[test]
    fn nearest_batch_equals_brute_force_on_clustered_data_with_duplicates() {
        for seed in [21, 22] {
            let (pts, queries) = clustered_cloud(seed);
            assert_nearest_is_brute_force(&pts, &queries);
        }
    }

    #[test]
    fn knn_and_within_order_ties_by_index() {
        let (pts, queries) = clustered_cloud(23);
        let tree = KdTree::new(&pts).unwrap();
        for q in queries.iter().step_by(5) {
            let mut want: Vec<(f32, u32)> = pts
                .iter()
                .enumerate()
                .map(|(i, p)| (dist_sq(p, q), i as u32))
                .collect();
            want.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            let got: Vec<(f32, u32)> = tree
                .knn(q, 9)
                .iter()
                .map(|n| (n.distance_sq, n.index))
                .collect();
            assert_eq!(got, want[..9]);
            let r = 0.75f32;
            let got: Vec<(f32, u32)> = tree
                .within(q, r)
                .iter()
                .map(|n| (n.distance_sq, n.index))
                .collect();
            let inside: Vec<(f32, u32)> = want.iter().copied().filter(|e| e.0 <= r * r).collect();
            assert_eq!(got, inside);
        }
    }

    #[test]
    fn batch_equals_single() {
        let pts = random_points(5000, 3);
        let queries = random_points(3000, 4);
        let tree = KdTree::new(&pts).unwrap();
        let nb = tree.nearest_batch(&queries).unwrap();
        let kb = tree.knn_batch(&queries, 4);
        let wb = tree.within_batch(&queries, 3.0);
        let hb = tree.hybrid_batch(&queries, 3.0, 2);
        for (i, q) in queries.iter().enumerate() {
            assert_eq!(nb[i].distance_sq, tree.nearest(q).unwrap().distance_sq);
            assert_eq!(kb[i], tree.knn(q, 4));
            assert_eq!(wb[i], tree.within(q, 3.0));
            assert_eq!(hb[i], tree.hybrid(q, 3.0, 2));
        }
    }
}
