//! Tests of the KPFCNN: the reference parameter count and names, a forward and backward pass
//! on a synthetic pair, bad input.

use super::*;
use apr_sparse::kpconv::{build_pyramid, grid_subsample};
use candle_core::{DType, Device};
use candle_nn::VarMap;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Trainable scalars of a KPFCNN, walked from the reference's constructor
/// (`models/architectures.py::KPFCNN.__init__`, `models/blocks.py`): KPConv `K·i·o`, unary
/// `i·o` (no bias), Conv1d `i·o + o`, EdgeConv 1×1 convolutions without bias.
fn reference_count(first: usize, gnn: usize, fin: usize, layers: usize) -> usize {
    let k = 15;
    let kp = |i: usize, o: usize| k * i * o;
    let bottleneck = |i: usize, o: usize| {
        let q = o / 4;
        (if i != q { i * q } else { 0 }) + kp(q, q) + q * o + if i != o { i * o } else { 0 }
    };
    let mut n = kp(1, first / 2) + bottleneck(first / 2, first);
    let (mut i, mut o) = (first, first);
    let mut skips = vec![];
    for _ in 1..layers {
        skips.push(i);
        n += bottleneck(i, o);
        i = o;
        o *= 2;
        n += bottleneck(i, o) + bottleneck(o, o);
        i = o;
    }
    let conv1d = |i: usize, o: usize| i * o + o;
    n += conv1d(i, gnn);
    let self_layer = 2 * gnn * gnn + 2 * gnn * 2 * gnn + 4 * gnn * gnn;
    let cross = 4 * conv1d(gnn, gnn) + conv1d(2 * gnn, 2 * gnn) + conv1d(2 * gnn, gnn);
    n += 2 * self_layer + cross;
    n += conv1d(gnn, gnn) + conv1d(gnn, 1) + 1;
    let (mut din, mut dout) = (gnn + 2, gnn + 2);
    for l in (1..layers).rev() {
        dout /= 2;
        let cat = din + skips[l - 1];
        n += if l == 1 { cat * (fin + 2) } else { cat * dout };
        din = dout;
    }
    n
}

fn count(varmap: &VarMap) -> usize {
    varmap.all_vars().iter().map(|v| v.elem_count()).sum()
}

#[test]
fn the_reference_network_has_the_reference_parameter_count() {
    // By hand from the constructor: encoder 19 990 400, bottleneck 524 544, GNN 1 967 872,
    // heads 66 050 (with ε), decoder 217 282 — 22 766 148 (the spec's analytic 22.77 M, with
    // the 495 kernel-point coordinates the reference also counts left out).
    assert_eq!(reference_count(256, 256, 32, 4), 22_766_148);
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    let net = Predator::new(&PredatorConfig::preset(PredatorPreset::Reference), vb).unwrap();
    assert_eq!(count(&varmap), 22_766_148);
    assert_eq!(net.config().first_channels, 256);
    // The names follow the reference's state_dict.
    let names: Vec<String> = varmap.data().lock().unwrap().keys().cloned().collect();
    for want in [
        "encoder_blocks.0.KPConv.weights",
        "encoder_blocks.1.unary1.mlp.weight",
        "encoder_blocks.2.KPConv.weights",
        "encoder_blocks.10.unary2.mlp.weight",
        "bottle.weight",
        "gnn.layers.1.attn.proj.0.weight",
        "gnn.layers.1.mlp.3.bias",
        "gnn.layers.2.conv3.weight",
        "proj_score.bias",
        "epsilon",
        "decoder_blocks.5.mlp.weight",
    ] {
        assert!(names.iter().any(|n| n == want), "{want} missing");
    }
    let lite = VarMap::new();
    let vb = VarBuilder::from_varmap(&lite, DType::F32, &Device::Cpu);
    Predator::new(&PredatorConfig::preset(PredatorPreset::Lite), vb).unwrap();
    assert_eq!(count(&lite), reference_count(64, 128, 32, 4));
}

/// A street-like pair: ground, two walls and clutter, the target shifted by 1 m.
fn pair() -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let mut scene = Vec::new();
    for _ in 0..6000 {
        let x: f32 = rng.random_range(-15.0..15.0);
        let y: f32 = rng.random_range(-6.0..6.0);
        scene.push([x, y, rng.random_range(-0.02..0.02)]);
    }
    for _ in 0..3000 {
        let x: f32 = rng.random_range(-15.0..15.0);
        let z: f32 = rng.random_range(0.0..4.0);
        let side = if rng.random::<bool>() { 6.0 } else { -6.0 };
        scene.push([x, side, z]);
    }
    let src = grid_subsample(&scene, 0.3).unwrap();
    let moved: Vec<[f32; 3]> = scene.iter().map(|p| [p[0] - 1.0, p[1], p[2]]).collect();
    let tgt = grid_subsample(&moved, 0.3).unwrap();
    (src, tgt)
}

fn small() -> PredatorConfig {
    PredatorConfig {
        first_channels: 16,
        final_channels: 8,
        gnn_channels: 16,
        ..PredatorConfig::default()
    }
}

#[test]
fn a_pair_gives_unit_descriptors_finite_scores_and_gradients() {
    let (src, tgt) = pair();
    let cfg = small();
    let pyr = build_pyramid(&[&src, &tgt], &cfg.pyramid(), Some(&[24, 24, 24, 24])).unwrap();
    let n0 = src.len() + tgt.len();
    let varmap = VarMap::new();
    let vb = apr_sparse::seeded_var_builder(&varmap, 1, DType::F32, &Device::Cpu);
    let net = Predator::new(&cfg, vb).unwrap();
    let ones = Tensor::ones((n0, 1), DType::F32, &Device::Cpu).unwrap();
    let out = net.forward(&pyr, &ones).unwrap();
    assert_eq!(out.features.dims(), &[n0, 8]);
    assert_eq!(out.overlap_logits.dims(), &[n0]);
    assert_eq!(out.num_source, src.len());
    let f: Vec<Vec<f32>> = out.features.to_vec2().unwrap();
    for row in &f {
        let n: f32 = row.iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!((n - 1.0).abs() < 1e-4, "{n}");
    }
    let s = out.overlap_scores().unwrap();
    assert!(s.iter().all(|v| (0.0..=1.0).contains(v)));
    // Descriptors differ between points (the network is not constant).
    assert!(f.iter().any(|r| (r[0] - f[0][0]).abs() > 1e-3));
    // Every variable receives a finite gradient.
    let loss = out
        .features
        .sum_all()
        .unwrap()
        .add(&out.overlap_logits.sqr().unwrap().sum_all().unwrap())
        .unwrap()
        .add(&out.saliency_logits.sum_all().unwrap())
        .unwrap();
    let grads = loss.backward().unwrap();
    let mut without = Vec::new();
    for (name, v) in varmap.data().lock().unwrap().iter() {
        match grads.get(v.as_tensor()) {
            Some(g) => {
                let g: Vec<f32> = g.flatten_all().unwrap().to_vec1().unwrap();
                assert!(g.iter().all(|x| x.is_finite()), "{name}");
            }
            None => without.push(name.clone()),
        }
    }
    assert!(without.is_empty(), "no gradient: {without:?}");
    // The same config and seed rebuild the same network (kernel points included).
    let again = VarMap::new();
    let vb = apr_sparse::seeded_var_builder(&again, 1, DType::F32, &Device::Cpu);
    let out2 = Predator::new(&cfg, vb)
        .unwrap()
        .forward(&pyr, &ones)
        .unwrap();
    let f2: Vec<Vec<f32>> = out2.features.to_vec2().unwrap();
    assert_eq!(f, f2);
}

#[test]
fn inputs_that_do_not_fit_are_errors() {
    let (src, tgt) = pair();
    let cfg = small();
    let varmap = VarMap::new();
    let vb = apr_sparse::seeded_var_builder(&varmap, 1, DType::F32, &Device::Cpu);
    let net = Predator::new(&cfg, vb).unwrap();
    let one = build_pyramid(&[&src], &cfg.pyramid(), None).unwrap();
    let ones = Tensor::ones((src.len(), 1), DType::F32, &Device::Cpu).unwrap();
    assert!(
        net.forward(&one, &ones)
            .unwrap_err()
            .to_string()
            .contains("two clouds")
    );
    let pyr = build_pyramid(&[&src, &tgt], &cfg.pyramid(), None).unwrap();
    assert!(
        net.forward(&pyr, &ones)
            .unwrap_err()
            .to_string()
            .contains("features")
    );
    let three = PredatorConfig {
        num_layers: 3,
        ..cfg.clone()
    };
    let short = build_pyramid(&[&src, &tgt], &three.pyramid(), None).unwrap();
    let n0 = src.len() + tgt.len();
    let ones = Tensor::ones((n0, 1), DType::F32, &Device::Cpu).unwrap();
    assert!(
        net.forward(&short, &ones)
            .unwrap_err()
            .to_string()
            .contains("layers")
    );
    // A tiny pair (a handful of points, one coarse point per cloud) still runs.
    let a = [[0.0f32, 0.0, 0.0], [0.3, 0.0, 0.0], [0.0, 0.3, 0.0]];
    let b = [[0.1f32, 0.0, 0.0], [0.4, 0.1, 0.0]];
    let tiny = build_pyramid(&[&a, &b], &cfg.pyramid(), None).unwrap();
    let ones = Tensor::ones((5, 1), DType::F32, &Device::Cpu).unwrap();
    let out = net.forward(&tiny, &ones).unwrap();
    let f: Vec<f32> = out.features.flatten_all().unwrap().to_vec1().unwrap();
    assert!(f.iter().all(|v| v.is_finite()));
    // Every point of each cloud in one voxel: one layer-0 point per cloud, one coarse point,
    // an EdgeConv graph with no neighbours, attention over one key. Defined, finite.
    let one_a = [[5.0f32, 5.0, 0.0]];
    let one_b = [[5.1f32, 5.0, 0.0]];
    let single = build_pyramid(&[&one_a, &one_b], &cfg.pyramid(), None).unwrap();
    assert!(single.layers.iter().all(|l| l.lengths == [1, 1]));
    let ones = Tensor::ones((2, 1), DType::F32, &Device::Cpu).unwrap();
    let out = net.forward(&single, &ones).unwrap();
    let f: Vec<f32> = out.features.flatten_all().unwrap().to_vec1().unwrap();
    assert!(f.iter().all(|v| v.is_finite()));
    assert!(out.overlap_scores().unwrap().iter().all(|v| v.is_finite()));
    for bad in [
        PredatorConfig {
            first_channels: 12,
            ..cfg.clone()
        },
        PredatorConfig {
            gnn_channels: 18,
            ..cfg.clone()
        },
        PredatorConfig {
            num_layers: 1,
            ..cfg.clone()
        },
    ] {
        let vb = VarBuilder::from_varmap(&VarMap::new(), DType::F32, &Device::Cpu);
        assert!(Predator::new(&bad, vb).is_err());
    }
}
