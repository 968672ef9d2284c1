//! The fused custom op equals the composed candle-op oracle, in value and gradients, and is
//! bitwise independent of the thread count.

mod common;

use std::sync::Arc;

use apr_sparse::{CoordinateManager, CoordinateSet, KernelMap, sparse_conv, sparse_conv_composed};
use candle_core::{DType, Tensor, Var};
use common::{max_abs_diff, random_shaped, random_tensor, random_voxels};

fn maps() -> Vec<(&'static str, Arc<KernelMap>)> {
    let coords: Vec<[i32; 4]> = random_voxels(1, 1500, 16)
        .into_iter()
        .map(|c| [0, c[0], c[1], c[2]])
        .collect();
    let (manager, fine) = CoordinateManager::new(CoordinateSet::new(1, coords).unwrap());
    let sub3 = manager.submanifold_map(&fine, 3).unwrap();
    let sub5 = manager.submanifold_map(&fine, 5).unwrap();
    let (coarse, strided) = manager.strided_map(&fine, 2, 3).unwrap();
    let (_, transposed) = manager.transposed_map(&coarse, 2, 3).unwrap();
    vec![
        ("submanifold 3", sub3),
        ("submanifold 5", sub5),
        ("strided", strided),
        ("transposed", transposed),
    ]
}

/// (output, grad features, grad weight) of `Σ y ⊙ G`.
fn run(
    fused: bool,
    map: &Arc<KernelMap>,
    x: &Var,
    w: &Var,
    g: &Tensor,
) -> (Tensor, Tensor, Tensor) {
    let y = if fused {
        sparse_conv(x.as_tensor(), w.as_tensor(), map).unwrap()
    } else {
        sparse_conv_composed(x.as_tensor(), w.as_tensor(), map).unwrap()
    };
    let grads = (&y * g).unwrap().sum_all().unwrap().backward().unwrap();
    (
        y,
        grads.get(x.as_tensor()).unwrap().clone(),
        grads.get(w.as_tensor()).unwrap().clone(),
    )
}

#[test]
fn fused_equals_composed() {
    for dtype in [DType::F64, DType::F32] {
        let tol = if dtype == DType::F64 { 1e-11 } else { 2e-4 };
        // (9, 7) runs the GEMM path, (1, 32) and (32, 2) the pair-by-pair path.
        for ((name, map), (c_in, c_out)) in maps()
            .into_iter()
            .flat_map(|m| [(9, 7), (1, 32), (32, 2)].map(|c| (m.clone(), c)))
        {
            let x = Var::from_tensor(&random_tensor(2, map.num_in(), c_in, dtype)).unwrap();
            let w = Var::from_tensor(&random_shaped(
                3,
                &[map.kernel_volume(), c_in, c_out],
                0.3,
                dtype,
            ))
            .unwrap();
            let g = random_tensor(4, map.num_out(), c_out, dtype);
            let (yf, gxf, gwf) = run(true, &map, &x, &w, &g);
            let (yc, gxc, gwc) = run(false, &map, &x, &w, &g);
            for (what, a, b) in [
                ("output", &yf, &yc),
                ("grad x", &gxf, &gxc),
                ("grad w", &gwf, &gwc),
            ] {
                let scale = max_abs_diff(b, &b.zeros_like().unwrap()).max(1.0);
                let d = max_abs_diff(a, b) / scale;
                assert!(
                    d < tol,
                    "{name} {c_in}→{c_out} {dtype:?} {what}: relative difference {d}"
                );
            }
        }
    }
}

#[test]
fn fused_results_do_not_depend_on_the_thread_count() {
    for (name, map) in maps() {
        let x = Var::from_tensor(&random_tensor(5, map.num_in(), 16, DType::F32)).unwrap();
        let w = Var::from_tensor(&random_shaped(
            6,
            &[map.kernel_volume(), 16, 8],
            0.2,
            DType::F32,
        ))
        .unwrap();
        let g = random_tensor(7, map.num_out(), 8, DType::F32);
        let results: Vec<Vec<Vec<f32>>> = [1, 2, 4]
            .iter()
            .map(|&threads| {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap();
                pool.install(|| {
                    let (y, gx, gw) = run(true, &map, &x, &w, &g);
                    [y, gx, gw]
                        .iter()
                        .map(|t| t.flatten_all().unwrap().to_vec1::<f32>().unwrap())
                        .collect()
                })
            })
            .collect();
        assert_eq!(results[0], results[1], "{name}: 1 vs 2 threads");
        assert_eq!(results[0], results[2], "{name}: 1 vs 4 threads");
    }
}
