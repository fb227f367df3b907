//! Seeded initialisation. candle's CPU random generator cannot be seeded, so a freshly built
//! model would differ from process to process; [`seeded_builder`] draws every new variable from
//! a ChaCha8 stream keyed by the variable's name instead, with candle's own init rules
//! (constant, uniform, normal, Kaiming), so the untrained model — and every training run started
//! from it — is the same bit for bit on every run.

use candle_core::{DType, Device, Result, Shape, Tensor, Var};
use candle_nn::init::{NormalOrUniform, DEFAULT_KAIMING_NORMAL};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

struct Seeded {
    vars: VarMap,
    seed: u64,
}

fn name_seed(seed: u64, name: &str) -> u64 {
    name.bytes().fold(0xcbf2_9ce4_8422_2325u64 ^ seed, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

/// Draws `init` for `shape` from a stream keyed by `seed` and `name`.
pub fn draw(init: Init, shape: &Shape, name: &str, seed: u64) -> Vec<f32> {
    let n = shape.elem_count();
    let mut rng = ChaCha8Rng::seed_from_u64(name_seed(seed, name));
    let normal = |rng: &mut ChaCha8Rng, mean: f64, std: f64| {
        // Box–Muller
        let u1: f64 = rng.gen_range(f64::MIN_POSITIVE..1.0);
        let u2: f64 = rng.gen();
        (mean + std * (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
    };
    match init {
        Init::Const(v) => vec![v as f32; n],
        Init::Uniform { lo, up } => (0..n).map(|_| rng.gen_range(lo..up) as f32).collect(),
        Init::Randn { mean, stdev } => (0..n).map(|_| normal(&mut rng, mean, stdev)).collect(),
        Init::Kaiming {
            dist,
            fan,
            non_linearity,
        } => {
            let std = non_linearity.gain() / (fan.for_shape(shape) as f64).sqrt();
            match dist {
                NormalOrUniform::Uniform => {
                    let b = 3f64.sqrt() * std;
                    (0..n).map(|_| rng.gen_range(-b..b) as f32).collect()
                }
                NormalOrUniform::Normal => (0..n).map(|_| normal(&mut rng, 0.0, std)).collect(),
            }
        }
    }
}

impl SimpleBackend for Seeded {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        let mut data = self.vars.data().lock().unwrap_or_else(|e| e.into_inner());
        if let Some(t) = data.get(name) {
            if t.shape() != &s {
                candle_core::bail!("shape mismatch on {name}: {s:?} <> {:?}", t.shape());
            }
            return Ok(t.as_tensor().clone());
        }
        let v = Tensor::from_vec(draw(h, &s, name, self.seed), s, dev)?.to_dtype(dtype)?;
        let var = Var::from_tensor(&v)?;
        let t = var.as_tensor().clone();
        data.insert(name.to_string(), var);
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> Result<Tensor> {
        candle_core::bail!("{name}: a seeded variable map needs the shape and init")
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.vars
            .data()
            .lock()
            .map(|d| d.contains_key(name))
            .unwrap_or(false)
    }
}

/// A [`VarBuilder`] that creates its variables in `vars`, initialised from `seed`.
pub fn seeded_builder(vars: &VarMap, seed: u64, dtype: DType, dev: &Device) -> VarBuilder<'static> {
    VarBuilder::from_backend(
        Box::new(Seeded {
            vars: vars.clone(),
            seed,
        }),
        dtype,
        dev.clone(),
    )
}

/// The Kaiming-normal rule, for tests.
pub const KAIMING_NORMAL: Init = DEFAULT_KAIMING_NORMAL;

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::linear;

    #[test]
    fn two_builds_with_one_seed_are_identical_and_follow_the_init_rule() {
        let build = |seed| {
            let vm = VarMap::new();
            let vb = seeded_builder(&vm, seed, DType::F32, &Device::Cpu);
            let l = linear(64, 32, vb.pp("l")).unwrap();
            l.weight().flatten_all().unwrap().to_vec1::<f32>().unwrap()
        };
        let (a, b, c) = (build(1), build(1), build(2));
        assert_eq!(a, b);
        assert_ne!(a, c);
        // candle's linear weight: Kaiming normal, fan-in 64, ReLU gain √2 → σ = √2/8
        let std = |v: &[f32]| {
            (v.iter().map(|x| (*x as f64).powi(2)).sum::<f64>() / v.len() as f64).sqrt()
        };
        assert!((std(&a) - 2f64.sqrt() / 8.0).abs() < 0.02, "{}", std(&a));
        // uniform draws stay inside their bounds
        let u = draw(
            Init::Uniform { lo: -0.5, up: 0.25 },
            &Shape::from(4000),
            "u",
            0,
        );
        assert!(u.iter().all(|x| (-0.5..0.25).contains(x)) && u.iter().any(|x| *x < -0.45));
        let s = KAIMING_NORMAL;
        let v = draw(s, &Shape::from((1000, 100)), "n", 0);
        let std = (v.iter().map(|x| (*x as f64).powi(2)).sum::<f64>() / v.len() as f64).sqrt();
        assert!((std - 2f64.sqrt() / 10.0).abs() < 0.01, "{std}");
    }
}
