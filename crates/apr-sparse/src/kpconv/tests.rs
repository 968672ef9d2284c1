//! Tests of the KPConv operator: a hand-computed neighbourhood, the composed oracle, finite
//! differences, precision, thread-count determinism, bad input and the layer.

use super::*;
use crate::testing::max_abs_diff;
use candle_core::{DType, Device, Var};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Brute-force radius neighbours (closest first, ties by index), padded with the shadow.
fn radius_neighbors(
    queries: &[[f32; 3]],
    supports: &[[f32; 3]],
    r: f32,
    limit: Option<usize>,
) -> Neighbors {
    let rows: Vec<Vec<u32>> = queries
        .iter()
        .map(|q| {
            let mut v: Vec<(f32, u32)> = supports
                .iter()
                .enumerate()
                .filter_map(|(j, s)| {
                    let d = (0..3).map(|a| (s[a] - q[a]).powi(2)).sum::<f32>();
                    (d < r * r).then_some((d, j as u32))
                })
                .collect();
            v.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            v.into_iter().map(|(_, j)| j).collect()
        })
        .collect();
    Neighbors::from_rows(supports.len(), &rows, limit).unwrap()
}

fn cloud(n: usize, extent: f32, rng: &mut ChaCha8Rng) -> Vec<[f32; 3]> {
    (0..n)
        .map(|_| {
            [
                rng.random_range(-extent..extent),
                rng.random_range(-extent..extent),
                rng.random_range(-extent * 0.3..extent * 0.3),
            ]
        })
        .collect()
}

/// Features whose row sums are bounded away from zero (so that finite differences never
/// flip a row's positive-neighbour count), some rows negative, one all-zero row.
fn features(n: usize, c: usize, rng: &mut ChaCha8Rng) -> Vec<f64> {
    let mut x: Vec<f64> = (0..n * c).map(|_| rng.random_range(-1.0..1.0)).collect();
    for i in 0..n {
        let row = &mut x[i * c..(i + 1) * c];
        let s: f64 = row.iter().sum();
        if s.abs() < 0.05 {
            row[0] += if s >= 0.0 { 0.1 } else { -0.1 };
        }
    }
    for v in &mut x[3 * c..4 * c] {
        *v = 0.0;
    }
    x
}

struct Case {
    queries: Vec<[f32; 3]>,
    supports: Vec<[f32; 3]>,
    neighbors: Arc<Neighbors>,
    kp: Vec<[f32; 3]>,
    extent: f32,
    x: Vec<f64>,
    w: Vec<f64>,
    c_in: usize,
    c_out: usize,
}

fn case(seed: u64, c_in: usize, c_out: usize) -> Case {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let supports = cloud(300, 3.0, &mut rng);
    // Queries: a subsample of the supports (a strided layer) plus a few far away (empty
    // neighbourhoods).
    let mut queries: Vec<[f32; 3]> = supports.iter().step_by(3).copied().collect();
    queries.push([50.0, 50.0, 0.0]);
    let radius = 1.0;
    let neighbors = Arc::new(radius_neighbors(&queries, &supports, radius, Some(12)));
    let kp = kernel_points(radius, seed).unwrap();
    let x = features(supports.len(), c_in, &mut rng);
    let w: Vec<f64> = (0..15 * c_in * c_out)
        .map(|_| rng.random_range(-0.5..0.5))
        .collect();
    Case {
        queries,
        supports,
        neighbors,
        kp,
        extent: 0.47,
        x,
        w,
        c_in,
        c_out,
    }
}

impl Case {
    fn geometry(&self) -> Arc<KpGeometry> {
        Arc::new(
            KpGeometry::new(
                &self.queries,
                &self.supports,
                &self.neighbors,
                &self.kp,
                self.extent,
            )
            .unwrap(),
        )
    }
    fn tensors(&self, dt: DType) -> (Var, Var) {
        let d = Device::Cpu;
        let x = Tensor::from_vec(self.x.clone(), (self.supports.len(), self.c_in), &d)
            .unwrap()
            .to_dtype(dt)
            .unwrap();
        let w = Tensor::from_vec(self.w.clone(), (15, self.c_in, self.c_out), &d)
            .unwrap()
            .to_dtype(dt)
            .unwrap();
        (Var::from_tensor(&x).unwrap(), Var::from_tensor(&w).unwrap())
    }
    fn composed(&self, x: &Tensor, w: &Tensor) -> Tensor {
        kpconv_composed(
            x,
            w,
            &self.queries,
            &self.supports,
            &self.neighbors,
            &self.kp,
            self.extent,
        )
        .unwrap()
    }
}

fn values(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

#[test]
fn a_hand_computed_neighbourhood() {
    // Kernel points at the query and 1 m along x, extent 0.5 m. Neighbours: at 1 m (only the
    // second kernel point, influence 1), at 0.25 m (the first, influence 0.5), at the query
    // with a negative feature (the first, influence 1; not counted), then shadow padding.
    let queries = [[0.0f32, 0.0, 0.0]];
    let supports = [[1.0f32, 0.0, 0.0], [0.25, 0.0, 0.0], [0.0, 0.0, 0.0]];
    let neighbors = Arc::new(Neighbors::new(3, 5, vec![2, 1, 0, 3, 3]).unwrap());
    let kp = vec![[0.0f32; 3], [1.0, 0.0, 0.0]];
    let g = Arc::new(KpGeometry::new(&queries, &supports, &neighbors, &kp, 0.5).unwrap());
    assert_eq!(g.num_influences(), 3);
    let d = Device::Cpu;
    let x = Tensor::new(&[[2.0f64], [4.0], [-3.0]], &d).unwrap();
    let w = Tensor::new(&[[[1.0f64, 0.0]], [[0.0, 1.0]]], &d).unwrap();
    // (0.5·4·W0 + 1·2·W1 + 1·(−3)·W0) / 2 = ([2, 0] + [0, 2] + [−3, 0]) / 2.
    let want = [-0.5, 1.0];
    let y = kpconv(&x, &w, &g).unwrap();
    assert_eq!(values(&y), want);
    let yc = kpconv_composed(&x, &w, &queries, &supports, &neighbors, &kp, 0.5).unwrap();
    for (a, b) in values(&yc).iter().zip(want) {
        assert!((a - b).abs() < 1e-12, "{a} vs {b}");
    }
}

#[test]
fn the_fused_operator_equals_the_composed_oracle_forward_and_backward() {
    for (seed, c_in, c_out) in [(1, 1, 8), (2, 7, 5), (3, 16, 33)] {
        let c = case(seed, c_in, c_out);
        let g = c.geometry();
        assert!(g.num_influences() > 100);
        let (x, w) = c.tensors(DType::F64);
        let y = kpconv(x.as_tensor(), w.as_tensor(), &g).unwrap();
        let yc = c.composed(x.as_tensor(), w.as_tensor());
        assert_eq!(y.dims(), &[c.queries.len(), c_out]);
        let scale = values(&yc).iter().fold(0.0f64, |m, v| m.max(v.abs()));
        assert!(scale > 0.1);
        assert!(
            max_abs_diff(&y, &yc) < 1e-12 * scale.max(1.0),
            "seed {seed}"
        );
        // The far query has no neighbours: zeros, not NaN.
        assert!(
            values(&y.get(c.queries.len() - 1).unwrap())
                .iter()
                .all(|v| *v == 0.0)
        );

        let mut rng = ChaCha8Rng::seed_from_u64(seed + 100);
        let r: Vec<f64> = (0..c.queries.len() * c_out)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let r = Tensor::from_vec(r, (c.queries.len(), c_out), &Device::Cpu).unwrap();
        let gf = y.mul(&r).unwrap().sum_all().unwrap().backward().unwrap();
        let gc = yc.mul(&r).unwrap().sum_all().unwrap().backward().unwrap();
        for v in [&x, &w] {
            let a = gf.get(v.as_tensor()).unwrap();
            let b = gc.get(v.as_tensor()).unwrap();
            let s = values(b).iter().fold(0.0f64, |m, v| m.max(v.abs()));
            assert!(s > 0.01);
            assert!(max_abs_diff(a, b) < 1e-12 * s.max(1.0), "seed {seed}");
        }
    }
}

#[test]
fn gradients_match_finite_differences() {
    let c = case(4, 6, 4);
    let g = c.geometry();
    let (x, w) = c.tensors(DType::F64);
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let r: Vec<f64> = (0..c.queries.len() * c.c_out)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let r = Tensor::from_vec(r, (c.queries.len(), c.c_out), &Device::Cpu).unwrap();
    let loss = |x: &Tensor, w: &Tensor| -> f64 {
        kpconv(x, w, &g)
            .unwrap()
            .mul(&r)
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar()
            .unwrap()
    };
    let grads = kpconv(x.as_tensor(), w.as_tensor(), &g)
        .unwrap()
        .mul(&r)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    let eps = 1e-6;
    for (v, n) in [(&x, c.x.len()), (&w, c.w.len())] {
        let analytic = values(grads.get(v.as_tensor()).unwrap());
        let base = values(v.as_tensor());
        let mut checked = 0;
        for idx in (0..n).step_by(n / 40 + 1) {
            let mut plus = base.clone();
            plus[idx] += eps;
            let mut minus = base.clone();
            minus[idx] -= eps;
            let t = |vals: Vec<f64>| {
                Tensor::from_vec(vals, v.as_tensor().shape(), &Device::Cpu).unwrap()
            };
            let (lp, lm) = if std::ptr::eq(v, &x) {
                (
                    loss(&t(plus), w.as_tensor()),
                    loss(&t(minus), w.as_tensor()),
                )
            } else {
                (
                    loss(x.as_tensor(), &t(plus)),
                    loss(x.as_tensor(), &t(minus)),
                )
            };
            let numeric = (lp - lm) / (2.0 * eps);
            assert!(
                (numeric - analytic[idx]).abs() < 1e-6 * (1.0 + numeric.abs()),
                "element {idx}: numeric {numeric}, analytic {}",
                analytic[idx]
            );
            checked += 1;
        }
        assert!(checked >= 35, "{checked}");
    }
}

#[test]
fn f32_follows_f64() {
    let c = case(5, 12, 9);
    let g = c.geometry();
    let (x64, w64) = c.tensors(DType::F64);
    let (x32, w32) = c.tensors(DType::F32);
    let y64 = kpconv(x64.as_tensor(), w64.as_tensor(), &g).unwrap();
    let y32 = kpconv(x32.as_tensor(), w32.as_tensor(), &g).unwrap();
    assert_eq!(y32.dtype(), DType::F32);
    assert!(max_abs_diff(&y32, &y64) < 1e-5);
    // Mixed dtypes are refused.
    assert!(kpconv(x32.as_tensor(), w64.as_tensor(), &g).is_err());
}

#[test]
fn results_are_bitwise_identical_on_any_thread_count() {
    let c = case(6, 32, 32);
    let g = c.geometry();
    let run = |threads: usize| -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let (x, w) = c.tensors(DType::F32);
            let y = kpconv(x.as_tensor(), w.as_tensor(), &g).unwrap();
            let gr = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
            (
                values(&y),
                values(gr.get(x.as_tensor()).unwrap()),
                values(gr.get(w.as_tensor()).unwrap()),
            )
        })
    };
    let one = run(1);
    assert_eq!(one, run(3));
    assert_eq!(one, run(2));
}

#[test]
fn bad_input_is_an_error_naming_it() {
    let c = case(7, 3, 2);
    let g = c.geometry();
    let (x, w) = c.tensors(DType::F64);
    // Features of another number of rows, weights of another kernel size.
    let e = kpconv(&x.as_tensor().narrow(0, 0, 10).unwrap(), w.as_tensor(), &g).unwrap_err();
    assert!(e.to_string().contains("kpconv features"), "{e}");
    let e = kpconv(x.as_tensor(), &w.as_tensor().narrow(0, 0, 14).unwrap(), &g).unwrap_err();
    assert!(e.to_string().contains("kpconv weight"), "{e}");
    // Neighbour indices past the shadow, ragged rows.
    assert!(Neighbors::new(3, 2, vec![0, 4]).is_err());
    assert!(Neighbors::new(3, 2, vec![0, 1, 2]).is_err());
    // Geometry that does not fit its points.
    let short = &c.queries[..5];
    let e = KpGeometry::new(short, &c.supports, &c.neighbors, &c.kp, 0.5).unwrap_err();
    assert!(e.to_string().contains("neighbour rows"), "{e}");
    let mut bad = c.supports.clone();
    bad[7][1] = f32::NAN;
    let e = KpGeometry::new(&c.queries, &bad, &c.neighbors, &c.kp, 0.5).unwrap_err();
    assert!(e.to_string().contains("support point"), "{e}");
    assert!(KpGeometry::new(&c.queries, &c.supports, &c.neighbors, &c.kp, 0.0).is_err());
}

#[test]
fn the_layer_initialises_as_pytorch_and_applies_the_operator() {
    let varmap = candle_nn::VarMap::new();
    let vb = crate::seeded_var_builder(&varmap, 3, DType::F32, &Device::Cpu);
    let kp = kernel_points(1.275, 1).unwrap();
    let layer = KpConv::new(vb.pp("conv"), 64, 32, kp.clone(), 0.6).unwrap();
    assert_eq!(layer.weight().dims(), &[15, 64, 32]);
    let b = 1.0 / (64.0f64 * 32.0).sqrt();
    let w = values(layer.weight());
    assert!(w.iter().all(|v| v.abs() <= b + 1e-7));
    assert!(w.iter().fold(0.0f64, |m, v| m.max(v.abs())) > 0.9 * b);
    assert!(varmap.data().lock().unwrap().contains_key("conv.weights"));
    assert!(
        KpConv::new(
            crate::seeded_var_builder(&varmap, 3, DType::F32, &Device::Cpu),
            0,
            4,
            kp.clone(),
            0.6
        )
        .is_err()
    );

    let c = case(8, 64, 32);
    let g = layer
        .geometry(&c.queries, &c.supports, &c.neighbors)
        .unwrap();
    let (x, _) = c.tensors(DType::F32);
    let y = layer.forward(x.as_tensor(), &g).unwrap();
    let yc = kpconv_composed(
        x.as_tensor(),
        layer.weight(),
        &c.queries,
        &c.supports,
        &c.neighbors,
        &kp,
        0.6,
    )
    .unwrap();
    assert!(max_abs_diff(&y, &yc) < 1e-5);
    // A geometry of another kernel size is refused.
    let other =
        Arc::new(KpGeometry::new(&c.queries, &c.supports, &c.neighbors, &kp[..5], 0.6).unwrap());
    assert!(layer.forward(x.as_tensor(), &other).is_err());
}
