//! The fused element-wise ops equal their candle-op counterparts and pass finite differences.

mod common;

use apr_sparse::functional::l2_normalize_features_composed;
use apr_sparse::pointwise::{add_bias, add_relu, channel_affine, l2_normalize, relu};
use candle_core::{DType, Tensor, Var};
use common::{max_abs_diff, max_fd_error, random_tensor};

fn loss_of(y: &Tensor, g: &Tensor) -> Tensor {
    ((y * g).unwrap().sum_all().unwrap() + (y.sqr().unwrap().sum_all().unwrap() * 0.5).unwrap())
        .unwrap()
}

fn var(seed: u64, rows: usize, cols: usize) -> Var {
    Var::from_tensor(&random_tensor(seed, rows, cols, DType::F64)).unwrap()
}

#[test]
fn fused_ops_equal_candle_ops() {
    let x = random_tensor(1, 300, 7, DType::F32);
    let b = random_tensor(2, 300, 7, DType::F32);
    let a = random_tensor(3, 1, 7, DType::F32).reshape(7).unwrap();
    let c = random_tensor(4, 1, 7, DType::F32);
    assert_eq!(max_abs_diff(&relu(&x).unwrap(), &x.relu().unwrap()), 0.0);
    assert_eq!(
        max_abs_diff(
            &add_relu(&x, &b).unwrap(),
            &(&x + &b).unwrap().relu().unwrap()
        ),
        0.0
    );
    let want = x.broadcast_mul(&a).unwrap().broadcast_add(&c).unwrap();
    assert!(max_abs_diff(&channel_affine(&x, &a, &c).unwrap(), &want) < 1e-6);
    assert!(max_abs_diff(&add_bias(&x, &c).unwrap(), &x.broadcast_add(&c).unwrap()) < 1e-7);
    let want = l2_normalize_features_composed(&x, 1e-12).unwrap();
    assert!(max_abs_diff(&l2_normalize(&x, 1e-12).unwrap(), &want) < 1e-6);
    assert!(
        add_relu(&x, &x.narrow(0, 0, 10).unwrap()).is_err(),
        "shapes must match"
    );
}

#[test]
fn fused_ops_pass_finite_differences() {
    let g = random_tensor(10, 40, 5, DType::F64);
    // Shift away from 0 so that no entry sits on the ReLU kink within the step.
    let x = Var::from_tensor(&(random_tensor(11, 40, 5, DType::F64) + 0.013).unwrap()).unwrap();
    let y = var(12, 40, 5);
    let err = max_fd_error(
        std::slice::from_ref(&x),
        || loss_of(&relu(x.as_tensor()).unwrap(), &g),
        40,
        1,
    );
    assert!(err < 1e-6, "relu {err}");
    let err = max_fd_error(
        &[x.clone(), y.clone()],
        || loss_of(&add_relu(x.as_tensor(), y.as_tensor()).unwrap(), &g),
        40,
        2,
    );
    assert!(err < 1e-6, "add_relu {err}");
    let a = Var::from_tensor(&random_tensor(13, 1, 5, DType::F64).reshape(5).unwrap()).unwrap();
    let b = Var::from_tensor(&random_tensor(14, 1, 5, DType::F64)).unwrap();
    let err = max_fd_error(
        &[x.clone(), a.clone(), b.clone()],
        || {
            loss_of(
                &channel_affine(x.as_tensor(), a.as_tensor(), b.as_tensor()).unwrap(),
                &g,
            )
        },
        30,
        3,
    );
    assert!(err < 1e-6, "affine {err}");
    let err = max_fd_error(
        &[x.clone(), b.clone()],
        || loss_of(&add_bias(x.as_tensor(), b.as_tensor()).unwrap(), &g),
        30,
        4,
    );
    assert!(err < 1e-6, "bias {err}");
    let err = max_fd_error(
        std::slice::from_ref(&x),
        || loss_of(&l2_normalize(x.as_tensor(), 1e-9).unwrap(), &g),
        40,
        5,
    );
    assert!(err < 1e-6, "l2 {err}");
}
