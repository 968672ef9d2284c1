//! Predator's metric-learning losses (Huang et al., CVPR 2021; `OverlapPredator`
//! `lib/loss.py::MetricLoss`, docs/REFERENCES.md): the circle loss on the descriptors, the
//! class-balanced overlap loss and the matchability loss on the two score heads, and the
//! feature-match recall Predator selects models by.
//!
//! All of them take the *ground-truth-aligned* source points (the raw, non-augmented source
//! transformed into the target frame) and the correspondences `[i, j]` with
//! `‖T·s_i − t_j‖ ≤ overlap_radius` (0.45 m): Predator's `get_correspondences` is the same
//! Open3D radius search as FCGF's `get_matching_indices`, so they come from
//! [`crate::positive_pairs`].
//!
//! **Circle loss.** Correspondences closer than `pos_radius − 0.001` are kept (at most
//! `max_points`, drawn without replacement); with `a` their source and `b` their target points
//! (repeats allowed), `d_c(a, b) = ‖a − b‖` and `d_f(a, b) = √max(2 − 2 f_a·f_b, 10⁻¹²)`:
//!
//! ```text
//! pos = d_c < pos_radius        neg = d_c > safe_radius
//! w⁺ = max(0, d_f − 10⁵·¬pos − Δ⁺_opt)      w⁻ = max(0, Δ⁻_opt − d_f − 10⁵·¬neg)   (no gradient)
//! L_row(a) = softplus(LSE_b γ(d_f − m⁺)·w⁺ + LSE_b γ(m⁻ − d_f)·w⁻) / γ
//! ```
//!
//! and the same along columns; the loss is the mean of the rows with at least one positive and
//! one negative, averaged with the columns' mean. Masked entries have weight 0 and still add
//! `e⁰ = 1` inside each log-sum-exp, as in the reference. The reference's `MetricLoss` takes
//! `log_scale` from its constructor default, 16, whatever the config says (48 or 40): the
//! default here is that effective 16.
//!
//! **Overlap and matchability.** Both are a class-balanced binary cross-entropy: with `ρ` the
//! share of positive labels, positives weigh `1 − ρ`, negatives `ρ`, and the loss is the mean
//! of the weighted terms. Overlap labels mark every point that appears in a correspondence;
//! matchability is evaluated on those overlap points only, a source point being positive when
//! the target overlap point of highest descriptor inner product lies within
//! `matchability_radius` (0.3 m) of it, and likewise for target points. The cross-entropy is
//! computed from the heads' logits, `softplus(x) − y·x`, which equals the reference's
//! `BCELoss(sigmoid(x), y)` wherever its sigmoid does not saturate and stays finite where it
//! would (the reference clamps the logarithm at −100 instead).
//!
//! Empty cases, where the reference takes the mean of nothing (NaN): [`circle_loss`] returns
//! `None` when no correspondence survives the selection, and a zero loss (no gradient) with
//! the recall when no row or no column has both a positive and a negative (the reference's
//! `get_recall` reports that recall too); the class-balanced losses return `None` on an empty
//! label set.

use candle_core::{D, DType, Tensor};
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// Parameters of Predator's losses (`configs/train/kitti.yaml`, `lib/loss.py`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CircleConfig {
    /// Positive radius \[m\]: correspondences closer than this minus 1 mm enter the loss, and
    /// pairs of selected points closer than this are positives.
    pub pos_radius: f32,
    /// Safe radius \[m\]: pairs farther apart than this are negatives.
    pub safe_radius: f32,
    /// Positive margin `m⁺` on the descriptor distance \[1\].
    pub pos_margin: f64,
    /// Negative margin `m⁻` \[1\].
    pub neg_margin: f64,
    /// Positive optimum `Δ⁺_opt` \[1\].
    pub pos_optimal: f64,
    /// Negative optimum `Δ⁻_opt` \[1\].
    pub neg_optimal: f64,
    /// Scale `γ` \[1\] (the reference's effective 16).
    pub log_scale: f64,
    /// Correspondences kept at most \[pairs\].
    pub max_points: usize,
    /// Radius of a correct match for the matchability labels \[m\].
    pub matchability_radius: f32,
}

impl Default for CircleConfig {
    fn default() -> Self {
        CircleConfig {
            pos_radius: 0.21,
            safe_radius: 0.75,
            pos_margin: 0.1,
            neg_margin: 1.4,
            pos_optimal: 0.1,
            neg_optimal: 1.4,
            log_scale: 16.0,
            max_points: 512,
            matchability_radius: 0.3,
        }
    }
}

impl CircleConfig {
    /// Rejects values that make the loss meaningless, naming the field.
    pub fn validate(&self) -> Result<()> {
        for (name, v) in [
            ("pos_radius", self.pos_radius),
            ("safe_radius", self.safe_radius),
            ("matchability_radius", self.matchability_radius),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(Error::invalid(
                    name,
                    v,
                    "must be a positive finite length [m]",
                ));
            }
        }
        if self.safe_radius < self.pos_radius {
            return Err(Error::invalid(
                "safe_radius",
                self.safe_radius,
                "must not be below pos_radius",
            ));
        }
        if !(self.log_scale.is_finite() && self.log_scale > 0.0) {
            return Err(Error::invalid(
                "log_scale",
                self.log_scale,
                "must be positive",
            ));
        }
        if self.max_points == 0 {
            return Err(Error::invalid("max_points", 0, "must be at least 1"));
        }
        Ok(())
    }
}

/// The circle loss of one pair and the feature-match recall on the same points.
#[derive(Debug, Clone)]
pub struct CircleOutput {
    /// The scalar loss (differentiable in both feature tensors).
    pub loss: Tensor,
    /// Share of the selected source points with a positive whose descriptor nearest
    /// neighbour among the selected target points is a positive \[1\].
    pub recall: f64,
    /// Correspondences that entered the loss.
    pub num_points: usize,
}

fn dist(a: [f32; 3], b: [f32; 3]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

fn check_inputs(
    src_feats: &Tensor,
    tgt_feats: &Tensor,
    src: &[[f32; 3]],
    tgt: &[[f32; 3]],
    correspondences: &[[u32; 2]],
) -> Result<()> {
    let (ns, cs) = src_feats.dims2()?;
    let (nt, ct) = tgt_feats.dims2()?;
    if ns != src.len() || nt != tgt.len() || cs != ct {
        return Err(Error::invalid(
            "predator loss inputs",
            format!(
                "features [{ns}, {cs}] / [{nt}, {ct}] for {} / {} points",
                src.len(),
                tgt.len()
            ),
            "need one feature row per point and the same width on both sides",
        ));
    }
    if let Some(&[i, j]) = correspondences
        .iter()
        .find(|&&[i, j]| i as usize >= ns || j as usize >= nt)
    {
        return Err(Error::invalid(
            "correspondence",
            format!("({i}, {j})"),
            "indexes past the points",
        ));
    }
    Ok(())
}

/// Numerically stable `log Σ exp` along the last dimension.
fn logsumexp_last(x: &Tensor) -> Result<Tensor> {
    let m = x.max_keepdim(D::Minus1)?.detach();
    Ok(x.broadcast_sub(&m)?
        .exp()?
        .sum_keepdim(D::Minus1)?
        .log()?
        .add(&m)?
        .squeeze(D::Minus1)?)
}

/// `softplus(x) = max(x, 0) + ln(1 + e^{−|x|})`.
fn softplus(x: &Tensor) -> Result<Tensor> {
    Ok(x.relu()?
        .add(&x.abs()?.neg()?.exp()?.affine(1.0, 1.0)?.log()?)?)
}

/// Predator's circle loss (module docs). `rng` draws the subset when more than `max_points`
/// correspondences qualify.
///
/// # Shapes
/// `src_feats`: `[N, C]`, `tgt_feats`: `[M, C]` (L2-normalised rows); `src_aligned`: `N`
/// source points in the target frame; `tgt`: `M` points; result: a scalar.
pub fn circle_loss<R: Rng + ?Sized>(
    src_feats: &Tensor,
    tgt_feats: &Tensor,
    src_aligned: &[[f32; 3]],
    tgt: &[[f32; 3]],
    correspondences: &[[u32; 2]],
    config: &CircleConfig,
    rng: &mut R,
) -> Result<Option<CircleOutput>> {
    config.validate()?;
    check_inputs(src_feats, tgt_feats, src_aligned, tgt, correspondences)?;
    let mut kept: Vec<[u32; 2]> = correspondences
        .iter()
        .copied()
        .filter(|&[i, j]| {
            dist(src_aligned[i as usize], tgt[j as usize]) < config.pos_radius - 0.001
        })
        .collect();
    if kept.len() > config.max_points {
        let pick = rand::seq::index::sample(rng, kept.len(), config.max_points);
        kept = pick.iter().map(|k| kept[k]).collect();
    }
    let p = kept.len();
    if p == 0 {
        return Ok(None);
    }
    let dev = src_feats.device();
    let dt = src_feats.dtype();
    let si: Vec<u32> = kept.iter().map(|c| c[0]).collect();
    let ti: Vec<u32> = kept.iter().map(|c| c[1]).collect();
    let mut coords = vec![0f32; p * p];
    for (a, &i) in si.iter().enumerate() {
        for (b, &j) in ti.iter().enumerate() {
            coords[a * p + b] = dist(src_aligned[i as usize], tgt[j as usize]);
        }
    }
    let pos: Vec<bool> = coords.iter().map(|&d| d < config.pos_radius).collect();
    let neg: Vec<bool> = coords.iter().map(|&d| d > config.safe_radius).collect();
    let row_sel: Vec<u32> = (0..p)
        .filter(|&a| (0..p).any(|b| pos[a * p + b]) && (0..p).any(|b| neg[a * p + b]))
        .map(|a| a as u32)
        .collect();
    let col_sel: Vec<u32> = (0..p)
        .filter(|&b| (0..p).any(|a| pos[a * p + b]) && (0..p).any(|a| neg[a * p + b]))
        .map(|b| b as u32)
        .collect();

    let fs = src_feats.index_select(&Tensor::from_slice(&si, p, dev)?, 0)?;
    let ft = tgt_feats.index_select(&Tensor::from_slice(&ti, p, dev)?, 0)?;
    let fd = fs
        .matmul(&ft.t()?)?
        .affine(-2.0, 2.0)?
        .maximum(1e-12)?
        .sqrt()?;
    // Recall, from the distances without gradient.
    let fdv: Vec<Vec<f64>> = fd.to_dtype(DType::F64)?.to_vec2()?;
    let (mut gt_pos, mut hit) = (0usize, 0usize);
    for a in 0..p {
        if !(0..p).any(|b| pos[a * p + b]) {
            continue;
        }
        gt_pos += 1;
        let mut best = 0;
        for b in 1..p {
            if fdv[a][b] < fdv[a][best] {
                best = b;
            }
        }
        if pos[a * p + best] {
            hit += 1;
        }
    }
    let recall = hit as f64 / (gt_pos as f64 + 1e-12);
    if row_sel.is_empty() || col_sel.is_empty() {
        return Ok(Some(CircleOutput {
            loss: Tensor::zeros((), dt, dev)?,
            recall,
            num_points: p,
        }));
    }

    let mask = |m: &[bool]| -> Result<Tensor> {
        let v: Vec<f32> = m.iter().map(|&b| if b { 0.0 } else { 1.0 }).collect();
        Ok(Tensor::from_vec(v, (p, p), dev)?.to_dtype(dt)?)
    };
    let not_pos = mask(&pos)?;
    let not_neg = mask(&neg)?;
    let c = config;
    let fdd = fd.detach();
    let w_pos = fdd
        .sub(&not_pos.affine(1e5, 0.0)?)?
        .affine(1.0, -c.pos_optimal)?
        .relu()?;
    let w_neg = fdd
        .add(&not_neg.affine(1e5, 0.0)?)?
        .affine(-1.0, c.neg_optimal)?
        .relu()?;
    let pos_logits = fd
        .affine(c.log_scale, -c.log_scale * c.pos_margin)?
        .mul(&w_pos)?;
    let neg_logits = fd
        .affine(-c.log_scale, c.log_scale * c.neg_margin)?
        .mul(&w_neg)?;
    let side = |pl: &Tensor, nl: &Tensor, sel: &[u32]| -> Result<Tensor> {
        let l = softplus(&logsumexp_last(pl)?.add(&logsumexp_last(nl)?)?)?
            .affine(1.0 / c.log_scale, 0.0)?;
        let sel = Tensor::from_slice(sel, sel.len(), dev)?;
        Ok(l.index_select(&sel, 0)?.mean_all()?)
    };
    let rows = side(&pos_logits, &neg_logits, &row_sel)?;
    let cols = side(
        &pos_logits.t()?.contiguous()?,
        &neg_logits.t()?.contiguous()?,
        &col_sel,
    )?;
    let loss = rows.add(&cols)?.affine(0.5, 0.0)?;
    Ok(Some(CircleOutput {
        loss,
        recall,
        num_points: p,
    }))
}

/// A class-balanced binary cross-entropy and the classification it implies.
#[derive(Debug, Clone)]
pub struct BalancedBce {
    /// The scalar loss.
    pub loss: Tensor,
    /// Precision of `sigmoid(logit) ≥ 0.5` against the labels \[1\] (0 with no predicted
    /// positive).
    pub precision: f64,
    /// Recall of the same \[1\] (0 with no positive label).
    pub recall: f64,
}

/// Predator's `get_weighted_bce_loss` on logits (module docs).
///
/// # Shapes
/// `logits`: `[N]`; `labels`: `N` values in {0, 1}; result: a scalar.
pub fn balanced_bce(logits: &Tensor, labels: &[f32]) -> Result<Option<BalancedBce>> {
    let n = logits.dims1()?;
    if n != labels.len() {
        return Err(Error::invalid(
            "labels",
            labels.len(),
            "need one label per logit",
        ));
    }
    if n == 0 {
        return Ok(None);
    }
    let dev = logits.device();
    let dt = logits.dtype();
    let rho = labels.iter().map(|&y| f64::from(y)).sum::<f64>() / n as f64;
    let w: Vec<f32> = labels
        .iter()
        .map(|&y| {
            if y >= 0.5 {
                (1.0 - rho) as f32
            } else {
                rho as f32
            }
        })
        .collect();
    let y = Tensor::from_slice(labels, n, dev)?.to_dtype(dt)?;
    let w = Tensor::from_vec(w, n, dev)?.to_dtype(dt)?;
    let bce = softplus(logits)?.sub(&logits.mul(&y)?)?;
    let loss = bce.mul(&w)?.mean_all()?;
    let x: Vec<f64> = logits.to_dtype(DType::F64)?.to_vec1()?;
    let (mut tp, mut fp, mut fneg) = (0usize, 0usize, 0usize);
    for (&x, &y) in x.iter().zip(labels) {
        // `round(sigmoid(x))` is 1 from x = 0 on (round half to even gives 0 at exactly 0.5,
        // which numpy's `round` does as well).
        let predicted = x > 0.0;
        match (predicted, y >= 0.5) {
            (true, true) => tp += 1,
            (true, false) => fp += 1,
            (false, true) => fneg += 1,
            _ => {}
        }
    }
    let ratio = |a: usize, b: usize| {
        if a + b == 0 {
            0.0
        } else {
            a as f64 / (a + b) as f64
        }
    };
    Ok(Some(BalancedBce {
        loss,
        precision: ratio(tp, fp),
        recall: ratio(tp, fneg),
    }))
}

/// Rows of `a` per block of [`best_inner_products`].
const ARGMAX_BLOCK_ROWS: usize = 256;

/// For each row of `a`, the row of `b` of largest inner product, and for each row of `b`, the
/// row of `a` (the first on ties), computed block by block so the `|a| × |b|` matrix is never
/// held whole (overlap points of two dense scans make it gigabytes).
fn best_inner_products(a: &Tensor, b: &Tensor) -> Result<(Vec<u32>, Vec<u32>)> {
    let a = a.to_dtype(DType::F32)?;
    let bt = b.to_dtype(DType::F32)?.t()?.contiguous()?;
    let (na, nb) = (a.dim(0)?, bt.dim(1)?);
    let mut rows = Vec::with_capacity(na);
    let mut col_value = vec![f32::NEG_INFINITY; nb];
    let mut col_arg = vec![0u32; nb];
    let mut start = 0;
    while start < na {
        let n = ARGMAX_BLOCK_ROWS.min(na - start);
        let block: Vec<f32> = a
            .narrow(0, start, n)?
            .matmul(&bt)?
            .flatten_all()?
            .to_vec1()?;
        for (i, row) in block.chunks_exact(nb).enumerate() {
            let mut best = 0;
            for (k, &v) in row.iter().enumerate() {
                if v > row[best] {
                    best = k;
                }
                if v > col_value[k] {
                    col_value[k] = v;
                    col_arg[k] = (start + i) as u32;
                }
            }
            rows.push(best as u32);
        }
        start += n;
    }
    Ok((rows, col_arg))
}

/// The overlap points of each side: sorted unique indices appearing in the correspondences.
fn overlap_points(correspondences: &[[u32; 2]]) -> (Vec<u32>, Vec<u32>) {
    let mut s: Vec<u32> = correspondences.iter().map(|c| c[0]).collect();
    let mut t: Vec<u32> = correspondences.iter().map(|c| c[1]).collect();
    s.sort_unstable();
    s.dedup();
    t.sort_unstable();
    t.dedup();
    (s, t)
}

/// Predator's overlap loss: labels 1 on every source and target point in a correspondence,
/// class-balanced BCE over all `N + M` points.
///
/// # Shapes
/// `overlap_logits`: `[N + M]` (source rows first); result: a scalar.
pub fn overlap_loss(
    overlap_logits: &Tensor,
    num_src: usize,
    correspondences: &[[u32; 2]],
) -> Result<Option<BalancedBce>> {
    let n = overlap_logits.dims1()?;
    if num_src > n {
        return Err(Error::invalid("num_src", num_src, "exceeds the score rows"));
    }
    let mut labels = vec![0f32; n];
    let (s, t) = overlap_points(correspondences);
    for &i in &s {
        *labels.get_mut(i as usize).ok_or_else(|| {
            Error::invalid("correspondence source", i, "indexes past the points")
        })? = 1.0;
    }
    for &j in &t {
        *labels.get_mut(num_src + j as usize).ok_or_else(|| {
            Error::invalid("correspondence target", j, "indexes past the points")
        })? = 1.0;
    }
    balanced_bce(overlap_logits, &labels)
}

/// Predator's matchability ("saliency") loss on the overlap points (module docs).
///
/// # Shapes
/// `saliency_logits`: `[N + M]` (source rows first); `src_feats` `[N, C]`, `tgt_feats`
/// `[M, C]`; result: a scalar.
pub fn matchability_loss(
    saliency_logits: &Tensor,
    src_feats: &Tensor,
    tgt_feats: &Tensor,
    src_aligned: &[[f32; 3]],
    tgt: &[[f32; 3]],
    correspondences: &[[u32; 2]],
    config: &CircleConfig,
) -> Result<Option<BalancedBce>> {
    config.validate()?;
    check_inputs(src_feats, tgt_feats, src_aligned, tgt, correspondences)?;
    let n = src_aligned.len();
    if saliency_logits.dims1()? != n + tgt.len() {
        return Err(Error::invalid(
            "saliency scores",
            saliency_logits.dims1()?,
            "need one score per source and target point",
        ));
    }
    let (s, t) = overlap_points(correspondences);
    if s.is_empty() {
        return Ok(None);
    }
    let dev = src_feats.device();
    let fs = src_feats
        .detach()
        .index_select(&Tensor::from_slice(&s, s.len(), dev)?, 0)?;
    let ft = tgt_feats
        .detach()
        .index_select(&Tensor::from_slice(&t, t.len(), dev)?, 0)?;
    let (row_best, col_best) = best_inner_products(&fs, &ft)?;
    let r = config.matchability_radius;
    let mut labels = Vec::with_capacity(s.len() + t.len());
    for (a, &i) in s.iter().enumerate() {
        let b = row_best[a] as usize;
        labels.push(f32::from(u8::from(
            dist(src_aligned[i as usize], tgt[t[b] as usize]) < r,
        )));
    }
    for (b, &j) in t.iter().enumerate() {
        let a = col_best[b] as usize;
        labels.push(f32::from(u8::from(
            dist(tgt[j as usize], src_aligned[s[a] as usize]) < r,
        )));
    }
    let rows: Vec<u32> = s
        .iter()
        .copied()
        .chain(t.iter().map(|&j| n as u32 + j))
        .collect();
    let picked = saliency_logits
        .contiguous()?
        .index_select(&Tensor::from_slice(&rows, rows.len(), dev)?, 0)?;
    balanced_bce(&picked, &labels)
}

#[cfg(test)]
mod tests;
