//! Tests of Predator's losses against hand-computed values.

use super::*;
use candle_core::{Device, Var};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn unit(deg: f64) -> [f64; 2] {
    let r = deg.to_radians();
    [r.cos(), r.sin()]
}

fn feats(rows: &[[f64; 2]]) -> Var {
    let v: Vec<f64> = rows.iter().flatten().copied().collect();
    Var::from_tensor(&Tensor::from_vec(v, (rows.len(), 2), &Device::Cpu).unwrap()).unwrap()
}

#[test]
fn the_circle_loss_of_a_hand_computed_pair() {
    // Two correspondences 5 m apart. Descriptor distances: 0.5 on the diagonal (positives),
    // 1.0 off it (negatives): cos = 1 − d²/2 = 0.875 and 0.5.
    let a = 0.875f64.acos().to_degrees();
    let fs = feats(&[unit(0.0), unit(a - 60.0)]);
    let ft = feats(&[unit(a), unit(-60.0)]);
    let src = [[0.0f32, 0.0, 0.0], [5.0, 0.0, 0.0]];
    let tgt = src;
    let out = circle_loss(
        fs.as_tensor(),
        ft.as_tensor(),
        &src,
        &tgt,
        &[[0, 0], [1, 1]],
        &CircleConfig::default(),
        &mut ChaCha8Rng::seed_from_u64(0),
    )
    .unwrap()
    .unwrap();
    // Each row and column: LSE⁺ = ln(e^{16·0.4·0.4} + 1) (the masked entry adds e⁰), LSE⁻ the
    // same (1.4 − 1.0 = 0.4), loss = softplus(LSE⁺ + LSE⁻) / 16.
    let e = 2.56f64.exp() + 1.0;
    let want = (e * e + 1.0).ln() / 16.0;
    let got: f64 = out.loss.to_scalar().unwrap();
    assert!((got - want).abs() < 1e-9, "{got} vs {want}");
    assert!((out.recall - 1.0).abs() < 1e-9);
    assert_eq!(out.num_points, 2);
    // The gradient pulls positives together: it is finite and non-zero on both sides.
    let g = out.loss.backward().unwrap();
    for v in [&fs, &ft] {
        let gv: Vec<Vec<f64>> = g.get(v.as_tensor()).unwrap().to_vec2().unwrap();
        assert!(gv.iter().flatten().all(|x| x.is_finite()));
        assert!(gv.iter().flatten().any(|x| x.abs() > 1e-3));
    }
}

#[test]
fn the_circle_loss_selects_and_caps_and_knows_when_it_is_undefined() {
    let n = 700;
    // Points on a 1 m line lattice; correspondence i ↔ i, plus a far one past pos_radius.
    let src: Vec<[f32; 3]> = (0..n).map(|i| [i as f32, 0.0, 0.0]).collect();
    let mut tgt = src.clone();
    tgt[5][1] = 0.3; // 0.3 m off: past pos_radius − 0.001, not selected
    let corr: Vec<[u32; 2]> = (0..n as u32).map(|i| [i, i]).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let rows: Vec<[f64; 2]> = (0..n).map(|i| unit(i as f64 * 0.37)).collect();
    let fs = feats(&rows);
    let ft = feats(&rows);
    let cfg = CircleConfig::default();
    let out = circle_loss(
        fs.as_tensor(),
        ft.as_tensor(),
        &src,
        &tgt,
        &corr,
        &cfg,
        &mut rng,
    )
    .unwrap()
    .unwrap();
    assert_eq!(out.num_points, 512);
    let few = circle_loss(
        fs.as_tensor(),
        ft.as_tensor(),
        &src,
        &tgt,
        &corr[..40],
        &cfg,
        &mut rng,
    )
    .unwrap()
    .unwrap();
    assert_eq!(few.num_points, 39);
    // Identical descriptors on both sides: every source point's nearest is its own match.
    assert!((few.recall - 1.0).abs() < 1e-9);
    // Nothing within the radius: undefined.
    assert!(
        circle_loss(
            fs.as_tensor(),
            ft.as_tensor(),
            &src,
            &tgt,
            &[[5, 5]],
            &cfg,
            &mut rng
        )
        .unwrap()
        .is_none()
    );
    // No negatives (all points together): no loss, but the recall is still measured (every
    // pair is a positive, so every nearest descriptor is one).
    let same = vec![[0.0f32; 3]; n];
    let together = circle_loss(
        fs.as_tensor(),
        ft.as_tensor(),
        &same,
        &same,
        &corr[..10],
        &cfg,
        &mut rng,
    )
    .unwrap()
    .unwrap();
    assert_eq!(
        together
            .loss
            .to_dtype(candle_core::DType::F64)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap(),
        0.0
    );
    assert!((together.recall - 1.0).abs() < 1e-9);
    assert_eq!(together.num_points, 10);
    // Bad input names itself.
    let e = circle_loss(
        fs.as_tensor(),
        ft.as_tensor(),
        &src,
        &tgt,
        &[[0, n as u32]],
        &cfg,
        &mut rng,
    )
    .unwrap_err();
    assert!(e.to_string().contains("correspondence"), "{e}");
    let bad = CircleConfig {
        safe_radius: 0.1,
        ..CircleConfig::default()
    };
    assert!(
        circle_loss(
            fs.as_tensor(),
            ft.as_tensor(),
            &src,
            &tgt,
            &corr,
            &bad,
            &mut rng
        )
        .is_err()
    );
}

#[test]
fn the_balanced_cross_entropy_of_hand_computed_logits() {
    let x = Var::from_tensor(&Tensor::new(&[0.0f64, 3f64.ln()], &Device::Cpu).unwrap()).unwrap();
    let out = balanced_bce(x.as_tensor(), &[0.0, 1.0]).unwrap().unwrap();
    // ρ = 0.5: both weigh 0.5; terms ln 2 and ln(4/3).
    let want = 0.25 * (8.0f64 / 3.0).ln();
    let got: f64 = out.loss.to_scalar().unwrap();
    assert!((got - want).abs() < 1e-12);
    assert_eq!((out.precision, out.recall), (1.0, 1.0));
    // d/dx = w (σ(x) − y) / n.
    let g: Vec<f64> = out
        .loss
        .backward()
        .unwrap()
        .get(x.as_tensor())
        .unwrap()
        .to_vec1()
        .unwrap();
    assert!((g[0] - 0.5 * 0.5 / 2.0).abs() < 1e-12);
    assert!((g[1] - 0.5 * (0.75 - 1.0) / 2.0).abs() < 1e-12);
    // Saturated logits stay finite, gradients too.
    let x =
        Var::from_tensor(&Tensor::new(&[200.0f32, -200.0, 90.0], &Device::Cpu).unwrap()).unwrap();
    let out = balanced_bce(x.as_tensor(), &[0.0, 1.0, 1.0])
        .unwrap()
        .unwrap();
    let l: f32 = out.loss.to_scalar().unwrap();
    assert!(l.is_finite() && l > 50.0);
    let g: Vec<f32> = out
        .loss
        .backward()
        .unwrap()
        .get(x.as_tensor())
        .unwrap()
        .to_vec1()
        .unwrap();
    assert!(g.iter().all(|v| v.is_finite()));
    assert!((out.precision - 0.5).abs() < 1e-12 && (out.recall - 0.5).abs() < 1e-12);
    assert!(balanced_bce(x.as_tensor(), &[1.0]).is_err());
}

#[test]
fn overlap_labels_mark_every_corresponding_point() {
    // Source 2 points, target 3; correspondences (0,1), (0,2): labels 1 0 | 0 1 1, ρ = 3/5.
    let x = Tensor::new(&[0.5f64, -1.0, 0.2, 1.5, -0.3], &Device::Cpu).unwrap();
    let got = overlap_loss(&x, 2, &[[0, 1], [0, 2]]).unwrap().unwrap();
    let want = balanced_bce(&x, &[1.0, 0.0, 0.0, 1.0, 1.0])
        .unwrap()
        .unwrap();
    let (a, b): (f64, f64) = (
        got.loss.to_scalar().unwrap(),
        want.loss.to_scalar().unwrap(),
    );
    assert_eq!(a, b);
    assert!(overlap_loss(&x, 2, &[[0, 3]]).is_err());
    assert!(overlap_loss(&x, 6, &[]).is_err());
}

#[test]
fn matchability_labels_follow_the_descriptor_nearest_neighbour() {
    // Overlap points s0, s1 and t0, t1. s0's best descriptor match is t1, 4 m away (label 0);
    // s1's is t1, on top of it (1); t0's best source is s0, on top (1); t1's is s1 (1).
    let src = [[0.0f32, 0.0, 0.0], [4.0, 0.0, 0.0], [9.0, 9.0, 9.0]];
    let tgt = [[0.1f32, 0.0, 0.0], [4.0, 0.1, 0.0]];
    let fs = feats(&[unit(50.0), unit(88.0), unit(0.0)]);
    let ft = feats(&[unit(0.0), unit(90.0)]);
    let x = Tensor::new(&[0.3f64, -0.2, 5.0, 1.0, 0.4], &Device::Cpu).unwrap();
    let cfg = CircleConfig::default();
    let got = matchability_loss(
        &x,
        fs.as_tensor(),
        ft.as_tensor(),
        &src,
        &tgt,
        &[[0, 0], [1, 1]],
        &cfg,
    )
    .unwrap()
    .unwrap();
    // Rows s0, s1, t0, t1 of the scores: 0.3, −0.2, 1.0, 0.4 with labels 0 1 1 1.
    let picked = Tensor::new(&[0.3f64, -0.2, 1.0, 0.4], &Device::Cpu).unwrap();
    let want = balanced_bce(&picked, &[0.0, 1.0, 1.0, 1.0])
        .unwrap()
        .unwrap();
    let (a, b): (f64, f64) = (
        got.loss.to_scalar().unwrap(),
        want.loss.to_scalar().unwrap(),
    );
    assert!((a - b).abs() < 1e-15, "{a} vs {b}");
    assert!(
        matchability_loss(&x, fs.as_tensor(), ft.as_tensor(), &src, &tgt, &[], &cfg)
            .unwrap()
            .is_none()
    );
}

#[test]
fn blocked_best_inner_products_equal_the_whole_matrix() {
    use rand::{RngExt, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let (na, nb, c) = (600, 457, 8);
    let mut v = |n: usize| -> Tensor {
        let x: Vec<f32> = (0..n * c).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        Tensor::from_vec(x, (n, c), &candle_core::Device::Cpu).unwrap()
    };
    let (a, b) = (v(na), v(nb));
    let (rows, cols) = best_inner_products(&a, &b).unwrap();
    let m: Vec<Vec<f32>> = a.matmul(&b.t().unwrap()).unwrap().to_vec2().unwrap();
    let first_max = |x: &[f32]| {
        let mut best = 0;
        for k in 1..x.len() {
            if x[k] > x[best] {
                best = k;
            }
        }
        best as u32
    };
    for (i, row) in m.iter().enumerate() {
        assert_eq!(rows[i], first_max(row), "row {i}");
    }
    for j in 0..nb {
        let col: Vec<f32> = m.iter().map(|r| r[j]).collect();
        assert_eq!(cols[j], first_max(&col), "column {j}");
    }
}
