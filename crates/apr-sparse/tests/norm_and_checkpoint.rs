//! Batch-norm semantics (PyTorch momentum, unbiased running variance, eval mode), sparse
//! tensor operations, and safetensors round trips with stable names.

mod common;

use apr_sparse::checkpoint::{self, named_vars};
use apr_sparse::functional::{add, cat, l2_normalize, relu};
use apr_sparse::norm::batch_norm_train_composed;
use apr_sparse::{
    BatchNorm, BatchNormConfig, ConvSpec, Error, SparseConv3d, SparseTensor, seeded_var_builder,
};
use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use common::{max_abs_diff, random_tensor, random_voxels};

fn column_stats(x: &[Vec<f64>], j: usize) -> (f64, f64) {
    let n = x.len() as f64;
    let mean = x.iter().map(|r| r[j]).sum::<f64>() / n;
    let var = x.iter().map(|r| (r[j] - mean).powi(2)).sum::<f64>() / n;
    (mean, var)
}

#[test]
fn batch_norm_follows_pytorch_semantics() {
    let vm = VarMap::new();
    let bn = BatchNorm::new(
        4,
        BatchNormConfig::default(),
        seeded_var_builder(&vm, 1, DType::F64, &Device::Cpu),
    )
    .unwrap();
    let x = ((random_tensor(2, 50, 4, DType::F64) * 2.0).unwrap() + 0.7).unwrap();
    let rows = x.to_vec2::<f64>().unwrap();
    let y = bn
        .forward_features(&x, true)
        .unwrap()
        .to_vec2::<f64>()
        .unwrap();
    for j in 0..4 {
        let (m, v) = column_stats(&y, j);
        assert!(
            m.abs() < 1e-12 && (v - 1.0).abs() < 1e-3,
            "channel {j}: mean {m}, var {v}"
        );
    }
    // running ← 0.95 running + 0.05 batch, with the unbiased variance.
    let rm = bn.running_mean().to_vec1::<f64>().unwrap();
    let rv = bn.running_var().to_vec1::<f64>().unwrap();
    for j in 0..4 {
        let (m, v) = column_stats(&rows, j);
        assert!((rm[j] - 0.05 * m).abs() < 1e-12, "running mean {j}");
        assert!(
            (rv[j] - (0.95 + 0.05 * v * 50.0 / 49.0)).abs() < 1e-12,
            "running var {j}"
        );
    }
    // Evaluation uses the running statistics and changes nothing.
    let e = bn
        .forward_features(&x, false)
        .unwrap()
        .to_vec2::<f64>()
        .unwrap();
    for (r, row) in rows.iter().enumerate() {
        for j in 0..4 {
            let want = (row[j] - rm[j]) / (rv[j] + 1e-5).sqrt();
            assert!((e[r][j] - want).abs() < 1e-12);
        }
    }
    assert_eq!(bn.running_mean().to_vec1::<f64>().unwrap(), rm);
    // The running statistics live in the VarMap under PyTorch's names.
    let names: Vec<String> = named_vars(&vm).into_iter().map(|(n, _)| n).collect();
    assert_eq!(
        names,
        ["bn.bias", "bn.running_mean", "bn.running_var", "bn.weight"]
    );
    // One row cannot be normalised in training mode.
    assert!(
        bn.forward_features(&x.narrow(0, 0, 1).unwrap(), true)
            .is_err()
    );
}

#[test]
fn fused_batch_norm_equals_composed_and_ignores_threads() {
    let x = random_tensor(3, 3000, 6, DType::F32);
    let gamma = random_tensor(4, 1, 6, DType::F32).reshape(6).unwrap();
    let beta = random_tensor(5, 1, 6, DType::F32).reshape(6).unwrap();
    let vm = VarMap::new();
    let bn = BatchNorm::new(
        6,
        BatchNormConfig::default(),
        VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
    )
    .unwrap();
    vm.data().lock().unwrap()["bn.weight"].set(&gamma).unwrap();
    vm.data().lock().unwrap()["bn.bias"].set(&beta).unwrap();
    let composed = batch_norm_train_composed(&x, &gamma, &beta, 1e-5).unwrap();
    let fused = bn.forward_features(&x, true).unwrap();
    assert!(max_abs_diff(&fused, &composed) < 1e-5);
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            bn.forward_features(&x, true)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        })
    };
    assert_eq!(run(1), run(3));
}

#[test]
fn sparse_ops_check_coordinates() {
    let coords = random_voxels(6, 40, 5);
    let a = SparseTensor::from_voxels(&coords, random_tensor(7, 40, 3, DType::F32)).unwrap();
    let b = a
        .with_features(random_tensor(8, 40, 2, DType::F32))
        .unwrap();
    let c = cat(&[&a, &b]).unwrap();
    assert_eq!(c.features().dims(), &[40, 5]);
    // Order: first argument's channels first.
    assert_eq!(
        max_abs_diff(&c.features().narrow(1, 0, 3).unwrap(), a.features()),
        0.0
    );
    let other = SparseTensor::from_voxels(&coords, random_tensor(9, 40, 3, DType::F32)).unwrap();
    assert!(
        matches!(cat(&[&a, &other]), Err(Error::CoordinateMismatch { .. })),
        "same values, other set"
    );
    assert!(add(&a, &other).is_err());
    let r = relu(&add(&a, &a).unwrap())
        .unwrap()
        .features()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert!(r.iter().all(|v| *v >= 0.0) && r.iter().any(|v| *v > 0.0));
    let n = l2_normalize(&a, 1e-12)
        .unwrap()
        .features()
        .sqr()
        .unwrap()
        .sum(1)
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert!(n.iter().all(|v| (v - 1.0).abs() < 1e-5));
    assert!(SparseTensor::from_voxels(&coords, random_tensor(9, 39, 3, DType::F32)).is_err());
}

fn layers(vm: &VarMap, seed: u64) -> (SparseConv3d, SparseConv3d, BatchNorm) {
    let vb = seeded_var_builder(vm, seed, DType::F32, &Device::Cpu);
    (
        SparseConv3d::new(ConvSpec::submanifold(2, 3, 3), vb.pp("conv1")).unwrap(),
        SparseConv3d::new(ConvSpec::submanifold(3, 4, 1).with_bias(), vb.pp("final")).unwrap(),
        BatchNorm::new(3, BatchNormConfig::default(), vb.pp("norm1")).unwrap(),
    )
}

#[test]
fn checkpoints_round_trip_and_name_their_errors() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("model.safetensors");
    let a = VarMap::new();
    let _la = layers(&a, 1);
    let names: Vec<String> = named_vars(&a).into_iter().map(|(n, _)| n).collect();
    assert_eq!(
        names,
        [
            "conv1.kernel",
            "final.bias",
            "final.kernel",
            "norm1.bn.bias",
            "norm1.bn.running_mean",
            "norm1.bn.running_var",
            "norm1.bn.weight"
        ]
    );
    let shapes: Vec<Vec<usize>> = named_vars(&a)
        .iter()
        .map(|(_, v)| v.dims().to_vec())
        .collect();
    assert_eq!(shapes[0], [27, 2, 3], "kernels are [K³, C_in, C_out]");
    assert_eq!(shapes[1], [1, 4], "biases are [1, C_out]");
    assert_eq!(shapes[2], [3, 4], "a pointwise kernel is [C_in, C_out]");
    checkpoint::save(&a, &path).unwrap();
    let b = VarMap::new();
    let _lb = layers(&b, 2);
    let differs = |x: &VarMap, y: &VarMap| {
        named_vars(x)
            .iter()
            .zip(named_vars(y))
            .map(|((_, u), (_, v))| max_abs_diff(u.as_tensor(), v.as_tensor()))
            .fold(0.0, f64::max)
    };
    assert!(differs(&a, &b) > 0.0, "another seed gives other weights");
    checkpoint::load(&b, &path).unwrap();
    assert_eq!(differs(&a, &b), 0.0);
    assert_eq!(
        checkpoint::num_trainable_parameters(&a),
        27 * 6 + 4 + 12 + 6
    );

    // A model with an extra layer finds the tensor missing; one with another width, the shape.
    let c = VarMap::new();
    let _lc = layers(&c, 3);
    SparseConv3d::new(
        ConvSpec::submanifold(1, 1, 3),
        seeded_var_builder(&c, 3, DType::F32, &Device::Cpu).pp("extra"),
    )
    .unwrap();
    assert!(
        matches!(checkpoint::load(&c, &path), Err(Error::MissingTensor { name, .. }) if name == "extra.kernel")
    );
    let d = VarMap::new();
    let vb = seeded_var_builder(&d, 4, DType::F32, &Device::Cpu);
    SparseConv3d::new(ConvSpec::submanifold(2, 5, 3), vb.pp("conv1")).unwrap();
    SparseConv3d::new(ConvSpec::submanifold(3, 4, 1).with_bias(), vb.pp("final")).unwrap();
    BatchNorm::new(3, BatchNormConfig::default(), vb.pp("norm1")).unwrap();
    assert!(
        matches!(checkpoint::load(&d, &path), Err(Error::TensorShape { name, .. }) if name == "conv1.kernel")
    );
    let e = VarMap::new();
    SparseConv3d::new(
        ConvSpec::submanifold(2, 3, 3),
        seeded_var_builder(&e, 5, DType::F32, &Device::Cpu).pp("conv1"),
    )
    .unwrap();
    assert!(
        matches!(checkpoint::load(&e, &path), Err(Error::UnexpectedTensors { names, .. }) if names.len() == 6)
    );
    assert!(matches!(
        checkpoint::load(&e, &dir.path().join("absent.safetensors")),
        Err(Error::Io { .. })
    ));
}

/// The fused batch norm + ReLU gives the same bits as batch norm followed by `relu`: the
/// output and the gradients of the input, `γ` and `β`, in training mode, and the output in
/// evaluation mode.
#[test]
fn fused_batch_norm_relu_equals_batch_norm_then_relu_bitwise() {
    let x = candle_core::Var::from_tensor(&random_tensor(6, 2500, 7, DType::F32)).unwrap();
    let probe = random_tensor(7, 2500, 7, DType::F32);
    let vm = VarMap::new();
    let bn = BatchNorm::new(
        7,
        BatchNormConfig::default(),
        VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
    )
    .unwrap();
    let gamma = random_tensor(8, 1, 7, DType::F32).reshape(7).unwrap();
    let beta = random_tensor(9, 1, 7, DType::F32).reshape(7).unwrap();
    vm.data().lock().unwrap()["bn.weight"].set(&gamma).unwrap();
    vm.data().lock().unwrap()["bn.bias"].set(&beta).unwrap();
    let bits = |t: &candle_core::Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let run = |fused: bool| {
        let y = if fused {
            bn.forward_features_relu(&x, true).unwrap()
        } else {
            apr_sparse::pointwise::relu(&bn.forward_features(&x, true).unwrap()).unwrap()
        };
        let g = (&y * &probe)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let grad = |t: &candle_core::Tensor| bits(g.get(t).unwrap());
        (
            bits(&y),
            grad(x.as_tensor()),
            grad(bn.weight()),
            grad(bn.bias()),
        )
    };
    let (fused, composed) = (run(true), run(false));
    assert!(fused.0.contains(&0.0) && fused.0.iter().any(|&v| v > 0.0));
    assert_eq!(fused, composed);
    let eval_fused = bits(&bn.forward_features_relu(&x, false).unwrap());
    let eval =
        bits(&apr_sparse::pointwise::relu(&bn.forward_features(&x, false).unwrap()).unwrap());
    assert_eq!(eval_fused, eval);
}
