//! The room channel's view head fitted before a pretraining run starts
//! (`train.pretrain.semantic_rooms_fit`; [`crate::model::semantic`], docs/DESIGN.md "The room
//! channel"). The head is a linear read-out of frozen features, so it need not wait for the
//! run's small learning rate: a softmax regression over every labelled view of the cached
//! teacher rollouts (each distinct panorama once), on standardised features, full batch, Adam,
//! folded back into the head's `Linear` on the raw features. Deterministic: the views are taken
//! in rollout order and the optimiser has no randomness. The run's own cross-entropy term
//! (`train.pretrain.semantic_rooms`) then keeps it trained under the run's feature dropout.

use std::collections::{HashMap, HashSet};

use candle_core::{DType, Device, Tensor, Var, D};
use candle_nn::optim::{AdamW, Optimizer, ParamsAdamW};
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
    let (mut rows, mut labels, mut panoramas) = (vec![], vec![], 0usize);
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
            let g = obs.rgb_global.to_dtype(DType::F32)?;
            panoramas += 1;
            for (v, k) in l.iter().enumerate() {
                if let Some(k) = k {
                    rows.push(g.get(v)?);
                    labels.push(*k as u32);
                }
            }
        }
    }
    if rows.is_empty() {
        return Err(TrainError::Invalid(
            "train.pretrain.semantic_rooms_fit: no view of the rollouts looks into a room".into(),
        ));
    }
    let x = Tensor::stack(&rows, 0)?;
    let n = labels.len();
    let y = Tensor::new(labels.as_slice(), &dev)?;
    let mu = x.mean(0)?;
    let sd = (x.broadcast_sub(&mu)?.sqr()?.mean(0)?.sqrt()? + 1e-6)?;
    let z = x.broadcast_sub(&mu)?.broadcast_div(&sd)?;
    let d = z.dim(1)?;
    let w = Var::zeros((d, KINDS), DType::F32, &dev)?;
    let b = Var::zeros(KINDS, DType::F32, &dev)?;
    let mut opt = AdamW::new(
        vec![w.clone(), b.clone()],
        ParamsAdamW {
            lr: 0.05,
            weight_decay: 0.0,
            ..Default::default()
        },
    )?;
    let logits = |w: &Tensor, b: &Tensor| z.matmul(w)?.broadcast_add(b);
    for _ in 0..iterations {
        let ce = candle_nn::loss::cross_entropy(&logits(w.as_tensor(), b.as_tensor())?, &y)?;
        let loss = (ce + (w.as_tensor().sqr()?.sum_all()? * 0.5e-3)?)?;
        opt.backward_step(&loss)?;
    }
    let out = logits(w.as_tensor(), b.as_tensor())?;
    let ce = candle_nn::loss::cross_entropy(&out, &y)?.to_scalar::<f32>()? as f64;
    let arg: Vec<u32> = out.argmax(D::Minus1)?.to_vec1()?;
    let correct = arg.iter().zip(&labels).filter(|(a, b)| a == b).count();
    // on the raw features: z·w + b = x·(w / sd) + (b − (μ / sd)·w)
    let w_raw = w.as_tensor().broadcast_div(&sd.unsqueeze(1)?)?;
    let b_raw = (b.as_tensor() - mu.unsqueeze(0)?.matmul(&w_raw)?.squeeze(0)?)?;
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
