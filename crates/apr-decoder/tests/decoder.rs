//! The decoders: parameter counts, the reference's output semantics (non-negative offsets in
//! voxel units from the voxel corner, `φ` consecutive points per voxel), the signed and
//! symmetric variants, per-cloud batch norm, and gradients of the decoder path (decoder →
//! fusion → Chamfer + offset L2) against central finite differences in `f64`.

mod common;

use apr_decoder::{
    Anchor, AsymmetricConfig, ChamferTarget, Decoder, DecoderConfig, MlpDecoder, OffsetMode,
    PAPER_HIDDEN_SIZES, Reconstruction, reconstruction_loss,
};
use apr_sparse::checkpoint::{num_trainable_parameters, trainable_vars};
use apr_sparse::{SparseTensor, seeded_var_builder};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarMap;
use common::{max_gradient_error, rng, uniform};
use rand::RngExt;

fn voxels(r: &mut rand_chacha::ChaCha8Rng, n: usize, extent: i32) -> Vec<[i32; 3]> {
    let mut seen = std::collections::HashSet::new();
    let mut out = vec![];
    while out.len() < n {
        let c = [
            r.random_range(-extent..extent),
            r.random_range(-extent..extent),
            r.random_range(-2..2),
        ];
        if seen.insert(c) {
            out.push(c);
        }
    }
    out
}

fn build(config: &DecoderConfig, in_channels: usize, dtype: DType, seed: u64) -> (Decoder, VarMap) {
    let vm = VarMap::new();
    let d = Decoder::new(
        config,
        in_channels,
        seeded_var_builder(&vm, seed, dtype, &Device::Cpu),
    )
    .unwrap();
    (d, vm)
}

fn rows3(t: &Tensor) -> Vec<Vec<f64>> {
    t.to_dtype(DType::F64).unwrap().to_vec2::<f64>().unwrap()
}

#[test]
fn parameter_counts() {
    // FCGF_APR GenerativeMLP_98 at 128 → 12 (docs/REFERENCES.md, the asymmetric decoder row).
    let (d, vm) = build(&DecoderConfig::default(), 128, DType::F32, 0);
    assert_eq!(d.num_parameters(), 201_996);
    assert_eq!(num_trainable_parameters(&vm), 201_996);
    for h in PAPER_HIDDEN_SIZES {
        let mut c = DecoderConfig::default();
        c.asymmetric.hidden_channels = h.to_vec();
        let (d, vm) = build(&c, 32, DType::F32, 0);
        assert_eq!(d.num_parameters(), num_trainable_parameters(&vm), "{h:?}");
    }
    // ResUNetFatBN from 128 to 12 channels: ≈ 15.47 M (docs/REFERENCES.md, symmetric decoder).
    let sym = DecoderConfig::symmetric();
    let n = sym.symmetric.fcgf_config(128, 12).num_parameters();
    assert!((15_400_000..15_550_000).contains(&n), "{n}");
    let names: Vec<String> = trainable_vars(&vm).into_iter().map(|(n, _)| n).collect();
    assert!(names.contains(&"final.weight".to_string()), "{names:?}");
}

#[test]
fn asymmetric_offsets_are_non_negative_voxel_units_from_the_corner() {
    let mut r = rng(1);
    let coords = voxels(&mut r, 40, 20);
    let feats = uniform(&mut r, 40, 16, -1.0, 1.0)
        .to_dtype(DType::F32)
        .unwrap();
    let x = SparseTensor::from_voxels(&coords, feats).unwrap();
    let (d, _) = build(&DecoderConfig::default(), 16, DType::F32, 3);
    let out = d.forward(&x, true).unwrap();
    assert_eq!(out.dims(), &[40, 12]);
    let out = rows3(&out);
    assert!(out.iter().flatten().all(|v| *v >= 0.0));
    assert!(out.iter().flatten().any(|v| *v > 0.0));
    let v = 0.3;
    let rec = d.reconstruct(&x, v, true).unwrap();
    assert_eq!(rec.len(), 1);
    let Reconstruction {
        batch_index,
        rows,
        offsets,
        points,
    } = &rec[0];
    assert_eq!((*batch_index, rows.len()), (0, 40));
    assert_eq!(points.dims(), &[160, 3]);
    let (p, o) = (rows3(points), rows3(offsets));
    for i in 0..40 {
        for j in 0..4 {
            for k in 0..3 {
                let want_o = v * out[i][3 * j + k];
                assert!((o[4 * i + j][k] - want_o).abs() < 1e-6);
                let corner = v * coords[i][k] as f64;
                assert!((p[4 * i + j][k] - (corner + want_o)).abs() < 1e-5);
            }
        }
    }
    // The centre anchor shifts every point by half a voxel.
    let c = DecoderConfig {
        anchor: Anchor::VoxelCenter,
        ..DecoderConfig::default()
    };
    let (dc, _) = build(&c, 16, DType::F32, 3);
    let pc = rows3(&dc.reconstruct(&x, v, true).unwrap()[0].points);
    assert!((pc[5][1] - p[5][1] - 0.15).abs() < 1e-5);
}

#[test]
fn signed_variant_produces_negative_offsets() {
    let mut r = rng(2);
    let coords = voxels(&mut r, 30, 10);
    let x = SparseTensor::from_voxels(&coords, uniform(&mut r, 30, 8, -1.0, 1.0)).unwrap();
    let mut c = DecoderConfig::default();
    c.asymmetric.offsets = OffsetMode::Signed;
    c.asymmetric.hidden_channels = vec![32, 16];
    let (d, _) = build(&c, 8, DType::F64, 4);
    let out = rows3(&d.forward(&x, true).unwrap());
    assert!(out.iter().flatten().any(|v| *v < 0.0));
    assert!(out.iter().flatten().any(|v| *v > 0.0));
}

#[test]
fn asymmetric_batch_norm_is_per_cloud_and_rows_keep_their_order() {
    let mut r = rng(3);
    let a = voxels(&mut r, 12, 10);
    let b = voxels(&mut r, 9, 10);
    let fa = uniform(&mut r, 12, 8, -1.0, 1.0);
    let fb = uniform(&mut r, 9, 8, -1.0, 1.0);
    let mut c = DecoderConfig::default();
    c.asymmetric.hidden_channels = vec![16];
    c.point_generation_ratio = 2;
    let (d, _) = build(&c, 8, DType::F64, 5);
    // Interleave the two clouds' rows: batch indices 0, 1, 0, 1, …
    let mut coords = vec![];
    let mut feats = vec![];
    let (ra, rb) = (rows3(&fa), rows3(&fb));
    let (mut ia, mut ib) = (0, 0);
    while ia < 12 || ib < 9 {
        if ia < 12 && (ia <= ib || ib == 9) {
            coords.push([0, a[ia][0], a[ia][1], a[ia][2]]);
            feats.extend_from_slice(&ra[ia]);
            ia += 1;
        } else {
            coords.push([1, b[ib][0], b[ib][1], b[ib][2]]);
            feats.extend_from_slice(&rb[ib]);
            ib += 1;
        }
    }
    let x = SparseTensor::new(
        coords.clone(),
        Tensor::from_vec(feats, (21, 8), &Device::Cpu).unwrap(),
    )
    .unwrap();
    let alone_a = rows3(
        &d.forward(&SparseTensor::from_voxels(&a, fa).unwrap(), true)
            .unwrap(),
    );
    let alone_b = rows3(
        &d.forward(&SparseTensor::from_voxels(&b, fb).unwrap(), true)
            .unwrap(),
    );
    let both = rows3(&d.forward(&x, true).unwrap());
    let (mut ia, mut ib) = (0, 0);
    for (row, c) in coords.iter().enumerate() {
        let want = if c[0] == 0 {
            ia += 1;
            &alone_a[ia - 1]
        } else {
            ib += 1;
            &alone_b[ib - 1]
        };
        for k in 0..6 {
            assert!((both[row][k] - want[k]).abs() < 1e-12, "row {row}");
        }
    }
    let rec = d.reconstruct(&x, 0.3, true).unwrap();
    assert_eq!(rec.len(), 2);
    assert_eq!((rec[0].batch_index, rec[1].batch_index), (0, 1));
    assert_eq!(rec[1].points.dims(), &[18, 3]);
    assert!(rec[1].rows.iter().all(|&r| coords[r as usize][0] == 1));
    let off = rows3(&rec[1].offsets);
    for k in 0..3 {
        assert!((off[2][k] - 0.3 * alone_b[1][k]).abs() < 1e-12);
    }
}

fn small_symmetric() -> DecoderConfig {
    let mut c = DecoderConfig::symmetric();
    c.point_generation_ratio = 2;
    c.symmetric.channels = [4, 4, 4, 4];
    c.symmetric.tr_channels = [4, 4, 4, 4];
    c.symmetric.conv1_kernel_size = 3;
    c
}

#[test]
fn symmetric_decoder_shapes_and_normalised_option() {
    let mut r = rng(4);
    let a = voxels(&mut r, 50, 6);
    let b = voxels(&mut r, 40, 6);
    let feats = uniform(&mut r, 90, 8, -1.0, 1.0);
    let x = SparseTensor::from_batches(&[&a, &b], feats).unwrap();
    let mut c = small_symmetric();
    let (d, _) = build(&c, 8, DType::F64, 6);
    let out = rows3(&d.forward(&x, true).unwrap());
    assert_eq!(out.len(), 90);
    assert_eq!(out[0].len(), 6);
    assert!(out.iter().flatten().any(|v| *v < 0.0), "signed by default");
    let rec = d.reconstruct(&x, 0.3, true).unwrap();
    assert_eq!(rec.len(), 2);
    assert_eq!(rec[0].points.dims(), &[100, 3]);
    assert_eq!(rec[1].rows[0], 50);
    // FCGF_APR's normalised output: each voxel's 3φ offsets have norm exactly one voxel.
    c.symmetric.normalize_output = true;
    let (d, _) = build(&c, 8, DType::F64, 6);
    let rec = d.reconstruct(&x, 0.3, true).unwrap();
    let off = rows3(&rec[1].offsets);
    for i in 0..40 {
        let n: f64 = off[2 * i..2 * i + 2].iter().flatten().map(|v| v * v).sum();
        assert!((n.sqrt() - 0.3).abs() < 1e-9, "voxel {i}: {}", n.sqrt());
    }
}

#[test]
fn bad_inputs_are_errors() {
    let (d, _) = build(&DecoderConfig::default(), 8, DType::F32, 0);
    let x = SparseTensor::from_voxels(
        &[[0, 0, 0], [1, 0, 0]],
        Tensor::zeros((2, 4), DType::F32, &Device::Cpu).unwrap(),
    )
    .unwrap();
    assert!(matches!(
        d.forward(&x, true),
        Err(apr_decoder::Error::Shape { .. })
    ));
    let x = SparseTensor::from_voxels(
        &[[0, 0, 0], [1, 0, 0]],
        Tensor::zeros((2, 8), DType::F32, &Device::Cpu).unwrap(),
    )
    .unwrap();
    assert!(d.reconstruct(&x, 0.0, true).is_err());
    assert!(d.reconstruct(&x, f64::NAN, true).is_err());
    let bad = DecoderConfig {
        point_generation_ratio: 0,
        ..DecoderConfig::default()
    };
    let vm = VarMap::new();
    assert!(
        Decoder::new(
            &bad,
            8,
            seeded_var_builder(&vm, 0, DType::F32, &Device::Cpu)
        )
        .is_err()
    );
    assert_eq!(
        MlpDecoder::num_parameters(&AsymmetricConfig::default(), 8, 12),
        d.num_parameters()
    );
}

/// Decoder → fusion → Chamfer + offset L2, differentiated with respect to the input features
/// and every trainable variable.
fn decoder_path_gradient_error(config: &DecoderConfig, n: usize, seed: u64) -> f64 {
    let mut r = rng(seed);
    let coords = voxels(&mut r, n, 4);
    let feats = Var::from_tensor(&uniform(&mut r, n, 5, -1.0, 1.0)).unwrap();
    let target: Vec<[f32; 3]> = (0..n * 2)
        .map(|_| {
            [
                r.random_range(-1.2..1.2),
                r.random_range(-1.2..1.2),
                r.random_range(-0.6..0.6),
            ]
        })
        .collect();
    let apc = ChamferTarget::new(&target, DType::F64, &Device::Cpu).unwrap();
    let (d, vm) = build(config, 5, DType::F64, seed);
    let mut vars = vec![feats.clone()];
    vars.extend(trainable_vars(&vm).into_iter().map(|(_, v)| v));
    let loss = || {
        let x = SparseTensor::from_voxels(&coords, feats.as_tensor().clone()).unwrap();
        let rec = d.reconstruct(&x, 0.3, true).unwrap();
        let l = reconstruction_loss(&rec[0].points, &rec[0].offsets, &apc).unwrap();
        (l.chamfer + (l.offset_l2 * 0.5).unwrap()).unwrap()
    };
    max_gradient_error(&vars, &loss, 1e-6, 12)
}

#[test]
fn asymmetric_decoder_path_gradients_match_finite_differences() {
    for offsets in [OffsetMode::NonNegative, OffsetMode::Signed] {
        let c = DecoderConfig {
            point_generation_ratio: 2,
            asymmetric: AsymmetricConfig {
                hidden_channels: vec![6, 4],
                offsets,
                ..AsymmetricConfig::default()
            },
            ..DecoderConfig::default()
        };
        let err = decoder_path_gradient_error(&c, 16, 11);
        assert!(err < 1e-5, "{offsets:?}: gradient error {err}");
    }
}

#[test]
fn symmetric_decoder_path_gradients_match_finite_differences() {
    let err = decoder_path_gradient_error(&small_symmetric(), 24, 12);
    assert!(err < 1e-5, "gradient error {err}");
}

#[test]
fn predator_apr_decoder_adds_metre_offsets_to_the_given_points() {
    // Predator_APR's MLP (quirk 5: the last layer also ends in ReLU → BatchNorm) on dense
    // features, fused with the layer-0 points themselves.
    let mut c = DecoderConfig::default();
    c.asymmetric.offsets = OffsetMode::ReluBatchNorm;
    c.asymmetric.bn_momentum = 0.02;
    let (d, vm) = build(&c, 32, DType::F64, 3);
    // 32 → 512 → 256 → 12, each with BN, the last BN included (2·12 more than GenerativeMLP_98).
    let plain = MlpDecoder::num_parameters(&AsymmetricConfig::default(), 32, 12);
    assert_eq!(d.num_parameters(), plain + 24);
    assert_eq!(num_trainable_parameters(&vm), d.num_parameters());
    let mut r = rng(5);
    let n = 40;
    let feats = uniform(&mut r, n, 32, -1.0, 1.0);
    let anchors: Vec<[f32; 3]> = (0..n).map(|i| [i as f32, -(i as f32), 2.0]).collect();
    let rec = d.reconstruct_points(&feats, &anchors, 1.0, true).unwrap();
    assert_eq!(rec.points.dims(), [n * 4, 3]);
    let pts = rows3(&rec.points);
    let off = rows3(&rec.offsets);
    let mut negative = 0;
    for (k, (p, o)) in pts.iter().zip(&off).enumerate() {
        let a = anchors[k / 4];
        for ax in 0..3 {
            assert!((p[ax] - (f64::from(a[ax]) + o[ax])).abs() < 1e-5);
            negative += usize::from(o[ax] < 0.0);
        }
    }
    // Batch-normalised in training: offsets of both signs, zero mean per output channel.
    assert!(negative > 0);
    let out = rec.offsets.reshape((n, 12)).unwrap();
    let mean = rows3(&out.mean_keepdim(0).unwrap());
    assert!(mean[0].iter().all(|m| m.abs() < 1e-6), "{mean:?}");
    // Wrong shapes and the symmetric decoder are errors.
    assert!(
        d.reconstruct_points(&feats, &anchors[1..], 1.0, true)
            .is_err()
    );
    assert!(d.reconstruct_points(&feats, &anchors, 0.0, true).is_err());
    let mut s = small_symmetric();
    s.symmetric.offsets = OffsetMode::ReluBatchNorm;
    assert!(s.validate().is_err());
    let (sym, _) = build(&small_symmetric(), 32, DType::F64, 3);
    assert!(sym.reconstruct_points(&feats, &anchors, 1.0, true).is_err());
}
