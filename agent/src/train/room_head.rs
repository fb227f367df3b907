//! The room channel's view head fitted before a pretraining run starts
//! (`train.pretrain.semantic_rooms_fit`; [`crate::model::semantic`], docs/DESIGN.md "The room
//! channel"). The head is a linear read-out of frozen features, so it need not wait for the
//! run's small learning rate: a softmax regression over every labelled view of the cached
//! teacher rollouts (each distinct panorama once), on standardised features, full batch, Adam,
//! folded back into the head's `Linear` on the raw features. Deterministic: the views are taken
//! in rollout order and the optimiser has no randomness. The run's own cross-entropy term
//! (`train.pretrain.semantic_rooms`) then keeps it trained under the run's feature dropout.

use std::collections::{HashMap, HashSet};

use candle_core::{DType, Device, Tensor};
use stbooster_scenes::layout::House;

use super::goal_room::kind_at;
use super::rollout::{FeatureCache, Rollout};
use super::state::{Result, TrainError};
use crate::model::agent::Agent;
use crate::model::semantic::{view_labels, KINDS};

/// What the fit gave.
#[derive(Debug, Clone, serde::Serialize)]
pub struct FitReport {
    pub panoramas: usize,
    pub views: usize,
    pub iterations: u64,
    /// Accuracy on the views it was fitted on.
    pub accuracy: f64,
    pub cross_entropy: f64,
}

/// Fits `booster.semantic_room.*` of `agent` on the labelled views of `rollouts`' panoramas
/// (`iterations` full-batch Adam steps at learning rate 0.05, L2 10⁻³ on the weights).
pub fn fit_room_head(
    agent: &Agent,
    cache: &FeatureCache,
    rollouts: &[Rollout],
    houses: &HashMap<String, House>,
    iterations: u64,
) -> Result<FitReport> {
    if agent.net.semantic_room.is_none() {
        return Err(TrainError::Invalid(
            "train.pretrain.semantic_rooms_fit needs the room channel: set model.semantic_rooms = true".into(),
        ));
    }
    let dev = Device::Cpu;
    let mut seen = HashSet::new();
    // the labelled views' features, row by row in one buffer (a 1,000-house set has ≈ 600,000
    // views of 1,280 numbers: one copy, standardised in place, is all the fit holds)
    let (mut z, mut labels, mut panoramas, mut d) = (Vec::<f32>::new(), vec![], 0usize, 0usize);
    for r in rollouts {
        let Some(house) = houses.get(&r.scene_id) else {
            continue;
        };
        for s in &r.steps {
            let pose = s.pose();
            let key = (
                r.scene_id.clone(),
                (pose.position[0] * 1000.0).round() as i64,
                (pose.position[2] * 1000.0).round() as i64,
                (pose.heading * 1e4).round() as i64,
            );
            if !seen.insert(key) {
                continue;
            }
            let obs = cache.get(&r.scene_id, pose, &dev)?;
            let l = view_labels(pose.position, pose.heading, |p| kind_at(house, p));
            let g: Vec<Vec<f32>> = obs.rgb_global.to_dtype(DType::F32)?.to_vec2()?;
            panoramas += 1;
            for (v, k) in l.iter().enumerate() {
                if let (Some(k), Some(row)) = (k, g.get(v)) {
                    d = row.len();
                    z.extend_from_slice(row);
                    labels.push(*k);
                }
            }
        }
    }
    if labels.is_empty() {
        return Err(TrainError::Invalid(
            "train.pretrain.semantic_rooms_fit: no view of the rollouts looks into a room".into(),
        ));
    }
    let n = labels.len();
    let fit = fit_softmax(z, d, &labels, iterations)?;
    let (correct, ce) = (fit.correct, fit.cross_entropy);
    let (w, b) = (
        Tensor::from_vec(fit.w, (d, KINDS), &dev)?,
        Tensor::from_vec(fit.b, KINDS, &dev)?,
    );
    let (mu, sd) = (
        Tensor::from_vec(fit.mu, d, &dev)?,
        Tensor::from_vec(fit.sd, d, &dev)?,
    );
    // on the raw features: z·w + b = x·(w / sd) + (b − (μ / sd)·w)
    let w_raw = w.broadcast_div(&sd.unsqueeze(1)?)?;
    let b_raw = (b - mu.unsqueeze(0)?.matmul(&w_raw)?.squeeze(0)?)?;
    let data = agent.vars.data().lock().unwrap_or_else(|e| e.into_inner());
    for (name, value) in [
        ("booster.semantic_room.weight", w_raw.t()?.contiguous()?),
        ("booster.semantic_room.bias", b_raw),
    ] {
        let var = data
            .get(name)
            .ok_or_else(|| TrainError::Invalid(format!("the model has no variable {name}")))?;
        var.set(&value.to_dtype(var.dtype())?)?;
    }
    Ok(FitReport {
        panoramas,
        views: n,
        iterations,
        accuracy: correct as f64 / n as f64,
        cross_entropy: ce,
    })
}

/// A softmax regression fitted on standardised features: `w` (`d × KINDS`, row-major) and `b`
/// act on `(x − mu) / sd`.
#[derive(Debug, Clone)]
struct SoftmaxFit {
    w: Vec<f32>,
    b: Vec<f32>,
    mu: Vec<f32>,
    sd: Vec<f32>,
    correct: usize,
    cross_entropy: f64,
}

/// Fits [`SoftmaxFit`] on `z` (`labels.len()` rows of `d` features, standardised in place):
/// `iterations` full-batch Adam steps at 0.05 on the mean cross-entropy plus `0.5·10⁻³·|w|²`.
fn fit_softmax(mut z: Vec<f32>, d: usize, labels: &[usize], iterations: u64) -> Result<SoftmaxFit> {
    let dev = Device::Cpu;
    let n = labels.len();
    // standardise each feature (mean and deviation accumulated in f64)
    let (mut mu, mut sd) = (vec![0f64; d], vec![0f64; d]);
    for row in z.chunks_exact(d) {
        for (m, &x) in mu.iter_mut().zip(row) {
            *m += x as f64;
        }
    }
    mu.iter_mut().for_each(|m| *m /= n as f64);
    for row in z.chunks_exact(d) {
        for ((s, &x), &m) in sd.iter_mut().zip(row).zip(&mu) {
            *s += (x as f64 - m).powi(2);
        }
    }
    let sd: Vec<f32> = sd
        .iter()
        .map(|s| ((s / n as f64).sqrt() + 1e-6) as f32)
        .collect();
    let mu: Vec<f32> = mu.iter().map(|&m| m as f32).collect();
    for row in z.chunks_exact_mut(d) {
        for ((x, &m), &s) in row.iter_mut().zip(&mu).zip(&sd) {
            *x = (*x - m) / s;
        }
    }
    let z = Tensor::from_vec(z, (n, d), &dev)?;
    // softmax regression, full batch: the cross-entropy's gradient by hand (p − onehot) / n and
    // the L2 term's 10⁻³·w, then Adam at 0.05 (candle's AdamW defaults, no weight decay)
    let (mut w, mut b) = (vec![0f32; d * KINDS], vec![0f32; KINDS]);
    let mut adam = Adam::new(d * KINDS + KINDS);
    let probs = |w: &[f32], b: &[f32]| -> Result<Vec<f32>> {
        let logits: Vec<f32> = z
            .matmul(&Tensor::from_slice(w, (d, KINDS), &dev)?)?
            .flatten_all()?
            .to_vec1()?;
        let mut p = logits;
        for row in p.chunks_exact_mut(KINDS) {
            let mut max = f32::NEG_INFINITY;
            for (x, &bk) in row.iter_mut().zip(b) {
                *x += bk;
                max = max.max(*x);
            }
            let mut sum = 0f32;
            for x in row.iter_mut() {
                *x = (*x - max).exp();
                sum += *x;
            }
            row.iter_mut().for_each(|x| *x /= sum);
        }
        Ok(p)
    };
    for _ in 0..iterations {
        let mut g = probs(&w, &b)?;
        let mut grad = vec![0f32; d * KINDS + KINDS];
        for (row, &y) in g.chunks_exact_mut(KINDS).zip(labels) {
            row[y] -= 1.0;
            for (k, x) in row.iter_mut().enumerate() {
                *x /= n as f32;
                grad[d * KINDS + k] += *x;
            }
        }
        let gw: Vec<f32> = z
            .t()?
            .matmul(&Tensor::from_vec(g, (n, KINDS), &dev)?)?
            .flatten_all()?
            .to_vec1()?;
        for ((o, gw), &w) in grad.iter_mut().zip(gw).zip(&w) {
            *o = gw + 1e-3 * w;
        }
        adam.step(&mut w, &mut b, &grad, 0.05);
    }
    let p = probs(&w, &b)?;
    let (mut ce, mut correct) = (0f64, 0usize);
    for (row, &y) in p.chunks_exact(KINDS).zip(labels) {
        ce -= (row[y].max(f32::MIN_POSITIVE) as f64).ln();
        let arg = (0..KINDS).fold(0, |a, k| if row[k] > row[a] { k } else { a });
        correct += (arg == y) as usize;
    }
    Ok(SoftmaxFit {
        w,
        b,
        mu,
        sd,
        correct,
        cross_entropy: ce / n as f64,
    })
}

/// Adam over one flat buffer (candle's `AdamW` with its default betas and ε, no weight decay):
/// the weights first, then the bias.
struct Adam {
    m: Vec<f32>,
    v: Vec<f32>,
    t: i32,
}

impl Adam {
    fn new(len: usize) -> Self {
        Adam {
            m: vec![0.0; len],
            v: vec![0.0; len],
            t: 0,
        }
    }

    /// One step in f32, as candle's `AdamW` computes it.
    fn step(&mut self, w: &mut [f32], b: &mut [f32], grad: &[f32], lr: f64) {
        let (beta1, beta2, eps) = (0.9f64, 0.999f64, 1e-8f64);
        self.t += 1;
        let (scale_m, scale_v) = (
            (1.0 / (1.0 - beta1.powi(self.t))) as f32,
            (1.0 / (1.0 - beta2.powi(self.t))) as f32,
        );
        let (b1, b2, c1, c2) = (
            beta1 as f32,
            beta2 as f32,
            (1.0 - beta1) as f32,
            (1.0 - beta2) as f32,
        );
        for (((p, &g), m), v) in w
            .iter_mut()
            .chain(b.iter_mut())
            .zip(grad)
            .zip(self.m.iter_mut())
            .zip(self.v.iter_mut())
        {
            *m = *m * b1 + g * c1;
            *v = *v * b2 + g * g * c2;
            let adjusted = (*m * scale_m) / ((*v * scale_v).sqrt() + eps as f32);
            *p -= adjusted * lr as f32;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Var, D};
    use candle_nn::optim::{AdamW, Optimizer, ParamsAdamW};

    /// The fit by hand against the same fit by candle's autograd and `AdamW` (the head's fit
    /// before session 19): the same weights to float rounding, the same accuracy.
    #[test]
    fn the_fit_by_hand_is_the_autograd_fit() {
        let (n, d, iterations) = (600usize, 24usize, 60u64);
        let dev = Device::Cpu;
        // features with a class signal in the first KINDS columns, offsets and scales per column
        let labels: Vec<usize> = (0..n).map(|i| (i * 7 + i / 5) % KINDS).collect();
        let x: Vec<f32> = (0..n * d)
            .map(|i| {
                let (r, c) = (i / d, i % d);
                let noise = (((i as u64 * 2654435761) % 1000) as f32 / 500.0) - 1.0;
                let signal = if c == labels[r] { 1.5 } else { 0.0 };
                (signal + noise) * (1.0 + c as f32 / 8.0) + c as f32
            })
            .collect();
        let fit = fit_softmax(x.clone(), d, &labels, iterations).unwrap();

        let xt = Tensor::from_vec(x, (n, d), &dev).unwrap();
        let y = Tensor::new(
            labels
                .iter()
                .map(|&l| l as u32)
                .collect::<Vec<_>>()
                .as_slice(),
            &dev,
        )
        .unwrap();
        let mu = xt.mean(0).unwrap();
        let sd = (xt
            .broadcast_sub(&mu)
            .unwrap()
            .sqr()
            .unwrap()
            .mean(0)
            .unwrap()
            .sqrt()
            .unwrap()
            + 1e-6)
            .unwrap();
        let z = xt.broadcast_sub(&mu).unwrap().broadcast_div(&sd).unwrap();
        let w = Var::zeros((d, KINDS), DType::F32, &dev).unwrap();
        let b = Var::zeros(KINDS, DType::F32, &dev).unwrap();
        let mut opt = AdamW::new(
            vec![w.clone(), b.clone()],
            ParamsAdamW {
                lr: 0.05,
                weight_decay: 0.0,
                ..Default::default()
            },
        )
        .unwrap();
        let logits = |w: &Tensor, b: &Tensor| z.matmul(w).unwrap().broadcast_add(b).unwrap();
        for _ in 0..iterations {
            let ce =
                candle_nn::loss::cross_entropy(&logits(w.as_tensor(), b.as_tensor()), &y).unwrap();
            let loss =
                (ce + (w.as_tensor().sqr().unwrap().sum_all().unwrap() * 0.5e-3).unwrap()).unwrap();
            opt.backward_step(&loss).unwrap();
        }
        let out = logits(w.as_tensor(), b.as_tensor());
        let ce = candle_nn::loss::cross_entropy(&out, &y)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap() as f64;
        let arg: Vec<u32> = out.argmax(D::Minus1).unwrap().to_vec1().unwrap();
        let correct = arg
            .iter()
            .zip(&labels)
            .filter(|(a, b)| **a as usize == **b)
            .count();
        // within 1% of the largest value: Adam divides each gradient by its running size, so
        // a weight whose gradient is rounding noise moves by up to lr a step either way
        let close = |a: &[f32], b: &[f32], what: &str| {
            let scale = b.iter().fold(0f32, |m, x| m.max(x.abs()));
            let worst = a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs()));
            assert!(worst <= 1e-2 * scale, "{what}: {worst} against {scale}");
        };
        close(&fit.mu, &mu.to_vec1::<f32>().unwrap(), "mean");
        close(&fit.sd, &sd.to_vec1::<f32>().unwrap(), "deviation");
        close(
            &fit.w,
            &w.as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap(),
            "weights",
        );
        // what the fit is for, the probabilities of every row, to 10⁻² (Adam's first steps are
        // ±lr by the gradient's sign, so a component whose gradient is near zero moves by
        // rounding noise: the two fits agree to 0.2% here, and a wrong gradient is far off)
        let mine = Tensor::from_vec(fit.w.clone(), (d, KINDS), &dev).unwrap();
        let mine = candle_nn::ops::softmax(
            &logits(
                &mine,
                &Tensor::from_vec(fit.b.clone(), KINDS, &dev).unwrap(),
            ),
            D::Minus1,
        )
        .unwrap();
        let theirs = candle_nn::ops::softmax(&out, D::Minus1).unwrap();
        let worst = (mine - theirs)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(worst < 1e-2, "probabilities: {worst}");
        assert!(
            (fit.cross_entropy - ce).abs() < 1e-3,
            "{} {ce}",
            fit.cross_entropy
        );
        assert!(
            fit.correct.abs_diff(correct) <= n / 100,
            "{} against {correct}",
            fit.correct
        );
        assert!(
            correct as f64 > 0.5 * n as f64,
            "the signal is learnt: {correct}/{n}"
        );
    }
}
