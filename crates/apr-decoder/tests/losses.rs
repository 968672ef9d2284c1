//! The losses against hand-computed values and brute-force references on tiny inputs, and
//! their gradients against central finite differences in `f64`.

mod common;

use apr_decoder::{
    ChamferTarget, ContrastiveConfig, Error, chamfer_distance, chamfer_distance_to,
    hardest_contrastive,
};
use candle_core::{DType, Device, Tensor, Var};
use common::{max_gradient_error, rng, uniform};
use rand::RngExt;

fn scalar(t: &Tensor) -> f64 {
    t.to_scalar::<f64>().unwrap()
}

#[test]
fn chamfer_gradients_match_finite_differences() {
    let mut r = rng(1);
    let a = Var::from_tensor(&uniform(&mut r, 30, 3, -2.0, 2.0)).unwrap();
    let b = Var::from_tensor(&uniform(&mut r, 20, 3, -2.0, 2.0)).unwrap();
    let err = max_gradient_error(
        &[a.clone(), b.clone()],
        &|| chamfer_distance(a.as_tensor(), b.as_tensor()).unwrap(),
        1e-6,
        60,
    );
    assert!(err < 1e-6, "Chamfer gradient error {err}");

    let pts: Vec<[f32; 3]> = (0..25)
        .map(|_| {
            [
                r.random_range(-2.0..2.0),
                r.random_range(-2.0..2.0),
                r.random_range(-2.0..2.0),
            ]
        })
        .collect();
    let target = ChamferTarget::new(&pts, DType::F64, &Device::Cpu).unwrap();
    let err = max_gradient_error(
        std::slice::from_ref(&a),
        &|| chamfer_distance_to(a.as_tensor(), &target).unwrap(),
        1e-6,
        90,
    );
    assert!(err < 1e-6, "Chamfer-to-target gradient error {err}");
}

/// A straightforward re-statement of FCGF's hardest-contrastive loss (`lib/trainer.py`; the steps
/// of `contrastive.rs`'s module docs) on given selections, in `f64`.
fn brute_contrastive(
    f0: &[Vec<f64>],
    f1: &[Vec<f64>],
    all: &[[u32; 2]],
    used: &[[u32; 2]],
    sel0: &[usize],
    sel1: &[usize],
    cfg: &ContrastiveConfig,
) -> (f64, f64) {
    let sq = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>();
    let is_pos = |i: usize, j: usize| all.iter().any(|p| p[0] as usize == i && p[1] as usize == j);
    let pos = used
        .iter()
        .map(|p| (sq(&f0[p[0] as usize], &f1[p[1] as usize]) - cfg.pos_margin).max(0.0))
        .sum::<f64>()
        / used.len() as f64;
    let side = |anchor: &dyn Fn(&[u32; 2]) -> usize,
                fa: &[Vec<f64>],
                fb: &[Vec<f64>],
                sel: &[usize],
                positive: &dyn Fn(usize, usize) -> bool| {
        let mut terms = vec![];
        for p in used {
            let i = anchor(p);
            let d = |k: usize| (sq(&fa[i], &fb[k]) + cfg.eps).sqrt();
            let best = sel
                .iter()
                .copied()
                .min_by(|&x, &y| d(x).partial_cmp(&d(y)).unwrap())
                .unwrap();
            if !positive(i, best) {
                terms.push((cfg.neg_margin - d(best)).max(0.0).powi(2));
            }
        }
        if terms.is_empty() {
            0.0
        } else {
            terms.iter().sum::<f64>() / terms.len() as f64
        }
    };
    let n0 = side(&|p| p[0] as usize, f0, f1, sel1, &|i, k| is_pos(i, k));
    let n1 = side(&|p| p[1] as usize, f1, f0, sel0, &|j, k| is_pos(k, j));
    (pos, (n0 + n1) / 2.0)
}

fn rows(t: &Tensor) -> Vec<Vec<f64>> {
    t.to_vec2::<f64>().unwrap()
}

#[test]
fn contrastive_hand_computed_value() {
    let dev = Device::Cpu;
    let f0 = Tensor::new(&[[0.0f64, 0.0], [1.0, 0.0], [0.0, 1.0]], &dev).unwrap();
    let f1 = Tensor::new(&[[0.0f64, 0.2], [0.9, 1.0], [0.1, 0.0]], &dev).unwrap();
    let p = [[0u32, 0], [1, 1]];
    let cfg = ContrastiveConfig::default();
    let l = hardest_contrastive(&f0, &f1, &p, 1, &cfg, &mut rng(3)).unwrap();
    // Positives: ‖a0 − b0‖² = 0.04 → 0; ‖a1 − b1‖² = 1.01 → 0.91. Mean 0.455.
    assert!((scalar(&l.positive) - 0.455).abs() < 1e-12);
    // F0 → F1 hardest: a0 → b2 (0.01), a1 → b2 (0.81); neither is a positive pair.
    // F1 → F0 hardest: b0 → a0 (a positive pair: masked), b1 → a2 (0.81).
    let e = 1e-7;
    let t = |d2: f64| (1.4 - (d2 + e).sqrt()).powi(2);
    let neg = ((t(0.01) + t(0.81)) / 2.0 + t(0.81)) / 2.0;
    assert!(
        (scalar(&l.negative) - neg).abs() < 1e-12,
        "{} vs {neg}",
        scalar(&l.negative)
    );
    assert!((scalar(&l.total) - (0.455 + neg)).abs() < 1e-12);
    assert_eq!(l.num_positive, 2);
    assert_eq!(l.num_negative, [2, 1]);
    // neg_weight scales the negative term only.
    let half = ContrastiveConfig {
        neg_weight: 0.5,
        ..cfg.clone()
    };
    let l = hardest_contrastive(&f0, &f1, &p, 1, &half, &mut rng(3)).unwrap();
    assert!((scalar(&l.total) - (0.455 + 0.5 * neg)).abs() < 1e-12);
}

#[test]
fn contrastive_matches_brute_force_with_and_without_sampling() {
    let mut r = rng(7);
    let (n0, n1, c) = (60, 50, 8);
    let f0 = uniform(&mut r, n0, c, -0.6, 0.6);
    let f1 = uniform(&mut r, n1, c, -0.6, 0.6);
    // A correspondence-like positive set: near-diagonal pairs, some with two partners.
    let mut all = vec![];
    for i in 0..45u32 {
        all.push([i, i]);
        if i % 4 == 0 {
            all.push([i, (i + 1) % n1 as u32]);
        }
    }
    // (a) pools and positives larger than the data: no sampling, result independent of the rng.
    let cfg = ContrastiveConfig::default();
    let l = hardest_contrastive(&f0, &f1, &all, 1, &cfg, &mut rng(1)).unwrap();
    let s0: Vec<usize> = (0..n0).collect();
    let s1: Vec<usize> = (0..n1).collect();
    let (pos, neg) = brute_contrastive(&rows(&f0), &rows(&f1), &all, &all, &s0, &s1, &cfg);
    assert!((scalar(&l.positive) - pos).abs() < 1e-12);
    assert!(
        (scalar(&l.negative) - neg).abs() < 1e-12,
        "{} vs {neg}",
        scalar(&l.negative)
    );
    let again = hardest_contrastive(&f0, &f1, &all, 1, &cfg, &mut rng(99)).unwrap();
    assert_eq!(scalar(&again.total), scalar(&l.total));

    // (b) batch of 2 with 8 positives and 6 candidates per element: the draws are, in order,
    // sel0, sel1, then the positives, each without replacement from the caller's stream.
    let small = ContrastiveConfig {
        num_pos_per_batch: 8,
        num_hn_samples_per_batch: 6,
        ..cfg
    };
    let mut stream = rng(42);
    let mut replay = stream.clone();
    let l = hardest_contrastive(&f0, &f1, &all, 2, &small, &mut stream).unwrap();
    let sel0 = rand::seq::index::sample(&mut replay, n0, 12).into_vec();
    let sel1 = rand::seq::index::sample(&mut replay, n1, 12).into_vec();
    let used: Vec<[u32; 2]> = rand::seq::index::sample(&mut replay, all.len(), 16)
        .into_iter()
        .map(|k| all[k])
        .collect();
    assert_eq!(l.num_positive, 16);
    let (pos, neg) = brute_contrastive(&rows(&f0), &rows(&f1), &all, &used, &sel0, &sel1, &small);
    assert!((scalar(&l.positive) - pos).abs() < 1e-12);
    assert!((scalar(&l.negative) - neg).abs() < 1e-12);
    // And the sampled loss is not the unsampled one.
    assert_ne!(scalar(&l.total), scalar(&again.total));
}

#[test]
fn contrastive_masks_false_negatives() {
    let dev = Device::Cpu;
    // Source 0 has two positive partners, targets 0 and 1; source 1 pairs with target 2.
    let f0 = Tensor::new(&[[0.0f64, 0.0], [5.0, 5.0]], &dev).unwrap();
    let f1 = Tensor::new(&[[0.0f64, 0.0], [0.01, 0.0], [5.0, 5.02]], &dev).unwrap();
    let all = [[0u32, 0], [0, 1], [1, 2]];
    let cfg = ContrastiveConfig::default();
    let l = hardest_contrastive(&f0, &f1, &all, 1, &cfg, &mut rng(0)).unwrap();
    // Every anchor's hardest candidate is one of its own partners, so every negative is
    // masked and nothing is pushed apart.
    assert_eq!(l.num_negative, [0, 0]);
    assert_eq!(scalar(&l.negative), 0.0);
    // With (0, 0) no longer a positive, target 0 is a true hardest negative of pair (0, 1)
    // (distance √ε) and is pushed; the other side (target 1 → source 0) stays masked.
    let l = hardest_contrastive(&f0, &f1, &all[1..2], 1, &cfg, &mut rng(0)).unwrap();
    assert_eq!(l.num_negative, [1, 0]);
    let want = (1.4 - 1e-7f64.sqrt()).powi(2) / 2.0;
    assert!(
        (scalar(&l.negative) - want).abs() < 1e-12,
        "{}",
        scalar(&l.negative)
    );
}

#[test]
fn contrastive_gradients_match_finite_differences() {
    let mut r = rng(5);
    let a = Var::from_tensor(&uniform(&mut r, 20, 6, -0.5, 0.5)).unwrap();
    let b = Var::from_tensor(&uniform(&mut r, 18, 6, -0.5, 0.5)).unwrap();
    let p: Vec<[u32; 2]> = (0..15u32).map(|i| [i, i]).collect();
    let cfg = ContrastiveConfig {
        pos_margin: 0.01,
        ..ContrastiveConfig::default()
    };
    let err = max_gradient_error(
        &[a.clone(), b.clone()],
        &|| {
            hardest_contrastive(a.as_tensor(), b.as_tensor(), &p, 1, &cfg, &mut rng(2))
                .unwrap()
                .total
        },
        1e-6,
        120,
    );
    assert!(err < 1e-6, "contrastive gradient error {err}");
}

#[test]
fn contrastive_rejects_bad_input() {
    let dev = Device::Cpu;
    let f = Tensor::zeros((3, 4), DType::F64, &dev).unwrap();
    let g = Tensor::zeros((3, 5), DType::F64, &dev).unwrap();
    let cfg = ContrastiveConfig::default();
    assert!(matches!(
        hardest_contrastive(&f, &f, &[], 1, &cfg, &mut rng(0)),
        Err(Error::NoPositivePairs)
    ));
    assert!(matches!(
        hardest_contrastive(&f, &g, &[[0, 0]], 1, &cfg, &mut rng(0)),
        Err(Error::Shape { .. })
    ));
    let e = hardest_contrastive(&f, &f, &[[0, 0], [1, 3]], 1, &cfg, &mut rng(0)).unwrap_err();
    assert!(
        matches!(
            e,
            Error::PairIndex {
                pair: 1,
                side: "target",
                index: 3,
                len: 3,
                ..
            }
        ),
        "{e}"
    );
    let bad = ContrastiveConfig { eps: 0.0, ..cfg };
    assert!(matches!(
        hardest_contrastive(&f, &f, &[[0, 0]], 1, &bad, &mut rng(0)),
        Err(Error::Config {
            field: "contrastive.eps",
            ..
        })
    ));
}
