//! Reproducible initialisation: a `VarBuilder` backend that creates missing variables in a
//! `VarMap` from `rand_chacha` instead of candle's unseedable CPU generator (on the CPU,
//! `Device::set_seed` returns an error and `randn` draws from `rand::rng()`).
//!
//! Each variable draws from its own ChaCha8 stream seeded by `seed` and the FNV-1a hash of its
//! full name, so the values depend on (seed, name, shape, init) only — not on the order in which
//! layers are built. All of candle's [`Init`] variants are honoured with their candle meaning
//! (Kaiming fans as `candle_nn::init::FanInOut::for_shape`).

use candle_core::{DType, Device, Shape, Tensor, Var};
use candle_nn::init::{FanInOut, NormalOrUniform};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

fn fnv1a(s: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in s.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// The seed of the stream that serves `name` under `seed` (`seed` xor the FNV-1a hash of the
/// name), for anything else a network draws per layer (e.g. KPConv's kernel points).
pub fn name_seed(seed: u64, name: &str) -> u64 {
    seed ^ fnv1a(name)
}

/// The values `init` gives a variable called `name` of shape `shape` under `seed`.
pub fn seeded_values(init: Init, shape: &Shape, name: &str, seed: u64) -> Vec<f64> {
    let n = shape.elem_count();
    let mut rng = ChaCha8Rng::seed_from_u64(name_seed(seed, name));
    let uniform = |rng: &mut ChaCha8Rng, lo: f64, up: f64| -> Vec<f64> {
        (0..n)
            .map(|_| lo + (up - lo) * rng.random::<f64>())
            .collect()
    };
    let normal = |rng: &mut ChaCha8Rng, mean: f64, std: f64| -> Vec<f64> {
        (0..n)
            .map(|_| mean + std * rng.sample::<f64, _>(StandardNormal))
            .collect()
    };
    match init {
        Init::Const(v) => vec![v; n],
        Init::Uniform { lo, up } => uniform(&mut rng, lo, up),
        Init::Randn { mean, stdev } => normal(&mut rng, mean, stdev),
        Init::Kaiming {
            dist,
            fan,
            non_linearity,
        } => {
            let fan: FanInOut = fan;
            let std = non_linearity.gain() / (fan.for_shape(shape) as f64).sqrt();
            match dist {
                NormalOrUniform::Uniform => {
                    let b = 3f64.sqrt() * std;
                    uniform(&mut rng, -b, b)
                }
                NormalOrUniform::Normal => normal(&mut rng, 0.0, std),
            }
        }
    }
}

/// A `VarMap` whose missing variables are initialised from [`seeded_values`].
#[derive(Clone)]
pub struct SeededVarMap {
    varmap: VarMap,
    seed: u64,
}

impl std::fmt::Debug for SeededVarMap {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SeededVarMap")
            .field("seed", &self.seed)
            .field("num_vars", &self.varmap.all_vars().len())
            .finish()
    }
}

impl SeededVarMap {
    /// Wraps `varmap` (existing variables are kept as they are).
    pub fn new(varmap: VarMap, seed: u64) -> SeededVarMap {
        SeededVarMap { varmap, seed }
    }
}

impl SimpleBackend for SeededVarMap {
    fn get(
        &self,
        s: Shape,
        name: &str,
        h: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let mut data = self.varmap.data().lock().unwrap_or_else(|e| e.into_inner());
        if let Some(v) = data.get(name) {
            if v.shape() != &s {
                candle_core::bail!("shape mismatch on {name}: {s:?} <> {:?}", v.shape());
            }
            return Ok(v.as_tensor().clone());
        }
        let values = seeded_values(h, &s, name, self.seed);
        let t = Tensor::from_vec(values, s, &Device::Cpu)?
            .to_dtype(dtype)?
            .to_device(dev)?;
        let var = Var::from_tensor(&t)?;
        let out = var.as_tensor().clone();
        data.insert(name.to_string(), var);
        Ok(out)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let data = self.varmap.data().lock().unwrap_or_else(|e| e.into_inner());
        match data.get(name) {
            Some(v) => v.as_tensor().to_dtype(dtype)?.to_device(dev),
            None => candle_core::bail!("no variable {name} in the VarMap"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.varmap
            .data()
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .contains_key(name)
    }
}

/// A `VarBuilder` that fills `varmap`, initialising new variables reproducibly from `seed`.
pub fn seeded_var_builder(
    varmap: &VarMap,
    seed: u64,
    dtype: DType,
    device: &Device,
) -> VarBuilder<'static> {
    VarBuilder::from_backend(
        Box::new(SeededVarMap::new(varmap.clone(), seed)),
        dtype,
        device.clone(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn values_depend_on_seed_and_name_but_not_on_creation_order() {
        let build = |order: &[&str], seed: u64| {
            let vm = VarMap::new();
            let vb = seeded_var_builder(&vm, seed, DType::F32, &Device::Cpu);
            for n in order {
                vb.get_with_hints((3, 4), n, Init::Uniform { lo: -1.0, up: 1.0 })
                    .unwrap();
            }
            let data = vm.data().lock().unwrap();
            let mut v: Vec<(String, Vec<f32>)> = data
                .iter()
                .map(|(k, v)| {
                    (
                        k.clone(),
                        v.as_tensor().flatten_all().unwrap().to_vec1().unwrap(),
                    )
                })
                .collect();
            v.sort_by(|a, b| a.0.cmp(&b.0));
            v
        };
        let a = build(&["x", "y"], 7);
        let b = build(&["y", "x"], 7);
        assert_eq!(a, b);
        assert_ne!(a[0].1, a[1].1, "different names must give different values");
        let c = build(&["x", "y"], 8);
        assert_ne!(a[0].1, c[0].1, "different seeds must give different values");
        assert!(a[0].1.iter().all(|v| (-1.0..1.0).contains(v)));
    }

    #[test]
    fn normal_and_kaiming_have_the_requested_spread() {
        let shape = Shape::from((200, 50));
        let v = seeded_values(
            Init::Randn {
                mean: 1.0,
                stdev: 2.0,
            },
            &shape,
            "w",
            1,
        );
        let mean = v.iter().sum::<f64>() / v.len() as f64;
        let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / v.len() as f64;
        assert!((mean - 1.0).abs() < 0.1, "{mean}");
        assert!((var.sqrt() - 2.0).abs() < 0.1, "{}", var.sqrt());
        let k = seeded_values(candle_nn::init::DEFAULT_KAIMING_UNIFORM, &shape, "w", 1);
        // fan_in = 50, gain √2: bound √3·√2/√50.
        let bound = 3f64.sqrt() * 2f64.sqrt() / 50f64.sqrt();
        assert!(k.iter().all(|x| x.abs() <= bound));
        assert!(k.iter().any(|x| x.abs() > 0.9 * bound));
    }
}
