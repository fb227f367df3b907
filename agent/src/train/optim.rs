//! Optimisation for training (SPEC §4): AdamW (β 0.9 / 0.98, weight decay 0.01) whose state is
//! plain tensors that a checkpoint can save and restore exactly, gradient-norm clipping, and the
//! warm-up + linear-decay learning-rate schedule. candle-nn's AdamW keeps its moments private and
//! has neither clipping nor schedules, hence these.
//!
//! Weight decay, as BERT's and DUET's optimisers apply it, is for weight matrices only: biases,
//! LayerNorm gains and biases (every variable of rank ≤ 1: also the graph-bias scalars) and the
//! embedding tables ([`EMBEDDING_TABLES`]) are not decayed ([`decays`]).

use std::collections::BTreeMap;

use candle_core::backprop::GradStore;
use candle_core::{Result, Tensor, Var};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// AdamW's settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdamWConfig {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    /// SPEC §4: β 0.9 / 0.98, weight decay 0.01.
    fn default() -> Self {
        AdamWConfig {
            beta1: 0.9,
            beta2: 0.98,
            eps: 1e-8,
            weight_decay: 0.01,
        }
    }
}

/// Names that end an embedding table's variable: the step and navigability embeddings of the
/// node and cell embeddings, and Hugging Face's `*_embeddings` of a BERT encoder.
pub const EMBEDDING_TABLES: [&str; 3] = [
    "node_embedding.step.weight",
    "cell_embedding.nav_type.weight",
    "_embeddings.weight",
];

/// Whether AdamW decays the variable `name` of shape `dims`: weight matrices do; biases,
/// LayerNorm parameters (rank ≤ 1) and embedding tables do not.
pub fn decays(name: &str, dims: &[usize]) -> bool {
    dims.len() >= 2 && !EMBEDDING_TABLES.iter().any(|t| name.ends_with(t))
}

/// AdamW over named variables; the moments are kept by name so that they can be checkpointed.
#[derive(Debug)]
pub struct AdamW {
    cfg: AdamWConfig,
    vars: Vec<(String, Var)>,
    /// The weight decay of each of `vars` (the config's, or 0 where [`decays`] says no).
    decay: Vec<f64>,
    /// First and second moments by variable name.
    pub m: BTreeMap<String, Tensor>,
    pub v: BTreeMap<String, Tensor>,
    /// Steps taken.
    pub step: u64,
}

impl AdamW {
    /// `vars` in a stable order (sorted by name).
    pub fn new(mut vars: Vec<(String, Var)>, cfg: AdamWConfig) -> Result<Self> {
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let mut m = BTreeMap::new();
        let mut v = BTreeMap::new();
        for (name, var) in &vars {
            m.insert(name.clone(), var.zeros_like()?);
            v.insert(name.clone(), var.zeros_like()?);
        }
        let decay = vars
            .iter()
            .map(|(n, v)| {
                if decays(n, v.dims()) {
                    cfg.weight_decay
                } else {
                    0.0
                }
            })
            .collect();
        Ok(AdamW {
            cfg,
            vars,
            decay,
            m,
            v,
            step: 0,
        })
    }

    /// One update with learning rate `lr`; variables without a gradient are left alone.
    ///
    /// On the CPU in `f32` each variable is updated in one pass over its weights, gradient and
    /// moments, in place ([`fused_update`]), with the same `f32` operations in the same order as
    /// the tensor-op form ([`AdamW::step_ops`], kept for other devices), so both give the same
    /// bits. The moments are updated in place: a clone of one of `m`'s or `v`'s tensors shares
    /// its storage and moves with it ([`AdamW::state_tensors`] gives copies).
    pub fn step(&mut self, grads: &GradStore, lr: f64) -> Result<()> {
        self.step_scaled(grads, lr, None)
    }

    /// [`AdamW::step`] on every gradient times `scale` (`None`: 1), rounded as candle's `g *
    /// scale` rounds it, so that clipping ([`clip_scale`]) folds into the update's pass with the
    /// bits of [`clip_grad_norm`] then [`AdamW::step`], without writing the scaled gradients.
    pub fn step_scaled(&mut self, grads: &GradStore, lr: f64, scale: Option<f64>) -> Result<()> {
        self.step += 1;
        let t = self.step as i32;
        let (b1, b2) = (self.cfg.beta1, self.cfg.beta2);
        let c1 = 1.0 - b1.powi(t);
        let c2 = 1.0 - b2.powi(t);
        for ((name, var), wd) in self.vars.iter().zip(&self.decay) {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            let m = self
                .m
                .get(name)
                .ok_or_else(|| candle_core::Error::Msg(format!("no moment for {name}")))?;
            let v = self
                .v
                .get(name)
                .ok_or_else(|| candle_core::Error::Msg(format!("no moment for {name}")))?;
            let k = Coefficients {
                b1: b1 as f32,
                one_minus_b1: (1.0 - b1) as f32,
                b2: b2 as f32,
                one_minus_b2: (1.0 - b2) as f32,
                inv_c1: (1.0 / c1) as f32,
                inv_c2: (1.0 / c2) as f32,
                eps: self.cfg.eps as f32,
                decay: (1.0 - lr * wd) as f32,
                lr: lr as f32,
                scale: scale.map(|s| s as f32),
            };
            if fused_update(var, g, m, v, &k)? {
                continue;
            }
            let scaled;
            let g = match scale {
                Some(s) => {
                    scaled = (g * s)?;
                    &scaled
                }
                None => g,
            };
            let (m, v) = step_ops(var, g, m, v, (b1, b2), (c1, c2), self.cfg.eps, lr, *wd)?;
            self.m.insert(name.clone(), m);
            self.v.insert(name.clone(), v);
        }
        Ok(())
    }

    /// [`AdamW::step`] in tensor ops for every variable (the fused pass's reference).
    pub fn step_ops(&mut self, grads: &GradStore, lr: f64) -> Result<()> {
        self.step += 1;
        let t = self.step as i32;
        let (b1, b2) = (self.cfg.beta1, self.cfg.beta2);
        let c = (1.0 - b1.powi(t), 1.0 - b2.powi(t));
        for ((name, var), wd) in self.vars.iter().zip(&self.decay) {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            let (Some(m), Some(v)) = (self.m.get(name), self.v.get(name)) else {
                candle_core::bail!("no moment for {name}")
            };
            let (m, v) = step_ops(var, g, m, v, (b1, b2), c, self.cfg.eps, lr, *wd)?;
            self.m.insert(name.clone(), m);
            self.v.insert(name.clone(), v);
        }
        Ok(())
    }
}

/// One variable's AdamW update in tensor ops; returns the new moments.
#[allow(clippy::too_many_arguments)] // the update's scalars
fn step_ops(
    var: &Var,
    g: &Tensor,
    m: &Tensor,
    v: &Tensor,
    (b1, b2): (f64, f64),
    (c1, c2): (f64, f64),
    eps: f64,
    lr: f64,
    wd: f64,
) -> Result<(Tensor, Tensor)> {
    // detached: a stored moment must not keep this step's graph (and through it every
    // earlier step's) alive
    let g = g.detach();
    let m = ((m * b1)? + (&g * (1.0 - b1))?)?.detach();
    let v = ((v * b2)? + (g.sqr()? * (1.0 - b2))?)?.detach();
    let update = ((&m / c1)? / ((&v / c2)?.sqrt()? + eps)?)?;
    let decayed = (var.as_tensor() * (1.0 - lr * wd))?;
    var.set(&(decayed - (update * lr)?)?)?;
    Ok((m, v))
}

/// A step's scalars in `f32`, as candle's `tensor * f64` (`x · (s as f32) + 0`) rounds them.
struct Coefficients {
    b1: f32,
    one_minus_b1: f32,
    b2: f32,
    one_minus_b2: f32,
    inv_c1: f32,
    inv_c2: f32,
    eps: f32,
    decay: f32,
    lr: f32,
    /// The clipping's factor on the gradient (`g · s + 0`, as candle's `g * s`), if any.
    scale: Option<f32>,
}

/// Whether `t` is contiguous `f32` on the CPU (what [`fused_update`] works on in place).
fn cpu_f32(t: &Tensor) -> bool {
    let (s, l) = t.storage_and_layout();
    matches!(
        &*s,
        candle_core::Storage::Cpu(candle_core::CpuStorage::F32(_))
    ) && l.is_contiguous()
}

/// Where `t`'s storage lives: two tensors with the same address share their storage.
fn storage_of(t: &Tensor) -> *const candle_core::Storage {
    let (s, _) = t.storage_and_layout();
    &*s as *const candle_core::Storage
}

/// Runs `f` on the contiguous `f32` data of a CPU tensor in place (candle's in-place op: no
/// copy, the storage's write lock held while `f` runs); `None` where `t` is not that.
fn with_f32_mut<R>(t: &Tensor, f: impl FnOnce(&mut [f32]) -> R) -> Result<Option<R>> {
    struct InPlace<F, R> {
        f: std::cell::RefCell<Option<F>>,
        out: std::cell::RefCell<Option<R>>,
    }
    impl<F: FnOnce(&mut [f32]) -> R, R> candle_core::InplaceOp1 for InPlace<F, R> {
        fn name(&self) -> &'static str {
            "adamw-in-place"
        }
        fn cpu_fwd(
            &self,
            storage: &mut candle_core::CpuStorage,
            layout: &candle_core::Layout,
        ) -> Result<()> {
            if let (candle_core::CpuStorage::F32(d), Some((a, b))) =
                (storage, layout.contiguous_offsets())
            {
                if let Some(f) = self.f.borrow_mut().take() {
                    *self.out.borrow_mut() = Some(f(&mut d[a..b]));
                }
            }
            Ok(())
        }
    }
    if !cpu_f32(t) {
        return Ok(None);
    }
    let op = InPlace {
        f: std::cell::RefCell::new(Some(f)),
        out: std::cell::RefCell::new(None),
    };
    t.inplace_op1(&op)?;
    Ok(op.out.into_inner())
}

/// One variable's update in one pass over its weights, gradient and moments, in place (`false`:
/// not four distinct contiguous `f32` CPU tensors of one size, for [`step_ops`]). Each element
/// goes through the tensor-op form's operations in its order: `g·s` when clipping scales it,
/// `m' = m·β₁ + g·(1−β₁)`, `v' = v·β₂ + g²·(1−β₂)`, `w' = w·(1−lr·wd) − lr · (m'/c₁) / (√(v'/c₂) + ε)`,
/// every scalar product followed by candle's `+ 0`.
fn fused_update(var: &Var, g: &Tensor, m: &Tensor, v: &Tensor, k: &Coefficients) -> Result<bool> {
    let w = var.as_tensor();
    let n = w.elem_count();
    let all = [w, g, m, v];
    if all.iter().any(|t| t.elem_count() != n || !cpu_f32(t)) {
        return Ok(false);
    }
    // a write lock taken twice on one storage would never be granted
    let at: Vec<_> = all.iter().map(|t| storage_of(t)).collect();
    if (0..4).any(|i| (i + 1..4).any(|j| at[i] == at[j])) {
        return Ok(false);
    }
    let (gs, gl) = g.storage_and_layout();
    let (candle_core::Storage::Cpu(candle_core::CpuStorage::F32(gd)), Some((ga, gb))) =
        (&*gs, gl.contiguous_offsets())
    else {
        return Ok(false);
    };
    let g = &gd[ga..gb];
    let done = with_f32_mut(w, |w| {
        with_f32_mut(m, |m| with_f32_mut(v, |v| update(w, m, v, g, k)))
    })?;
    match done {
        Some(Ok(Some(Ok(Some(()))))) => Ok(true),
        _ => candle_core::bail!("AdamW: the in-place update of a {n}-element variable did not run"),
    }
}

/// [`fused_update`]'s pass, in pieces over rayon's threads (each element's update is independent
/// of the split, and the vector form rounds each operation as the scalar one: the same bits).
fn update(w: &mut [f32], m: &mut [f32], v: &mut [f32], g: &[f32], k: &Coefficients) {
    const PIECE: usize = 1 << 15;
    w.par_chunks_mut(PIECE)
        .zip(m.par_chunks_mut(PIECE))
        .zip(v.par_chunks_mut(PIECE))
        .zip(g.par_chunks(PIECE))
        .for_each(|(((w, m), v), g)| update_piece(w, m, v, g, k));
}

crate::model::kernels::dispatched! {
    /// One piece of [`update`], the clipping's factor on the gradient or none.
    fn update_piece(w: &mut [f32], m: &mut [f32], v: &mut [f32], g: &[f32], k: &Coefficients) {
        match k.scale {
            Some(s) => update_with(w, m, v, g, k, |x| x * s + 0.0),
            None => update_with(w, m, v, g, k, |x| x),
        }
    }
}

/// The update of each element, `grad` mapping a stored gradient to the one it reads (zipped
/// slices: no bounds checks, so the loop vectorises).
#[inline(always)]
fn update_with(
    w: &mut [f32],
    m: &mut [f32],
    v: &mut [f32],
    g: &[f32],
    k: &Coefficients,
    grad: impl Fn(f32) -> f32,
) {
    for (((w, m), v), &g) in w.iter_mut().zip(m.iter_mut()).zip(v.iter_mut()).zip(g) {
        let gi = grad(g);
        let mi = (*m * k.b1 + 0.0) + (gi * k.one_minus_b1 + 0.0);
        let vi = (*v * k.b2 + 0.0) + ((gi * gi) * k.one_minus_b2 + 0.0);
        let u = (mi * k.inv_c1 + 0.0) / ((vi * k.inv_c2 + 0.0).sqrt() * 1.0 + k.eps);
        *w = (*w * k.decay + 0.0) - (u * k.lr + 0.0);
        *m = mi;
        *v = vi;
    }
}

impl AdamW {
    /// The weight decay applied to variable `name` (`None`: not one of the optimiser's).
    pub fn decay_of(&self, name: &str) -> Option<f64> {
        self.vars
            .iter()
            .position(|(n, _)| n == name)
            .map(|i| self.decay[i])
    }

    /// The optimiser state as named tensors (`m.NAME`, `v.NAME`) plus the step count, for a
    /// checkpoint (`step` goes into the metadata).
    /// They are copies: the next step updates the moments in place.
    pub fn state_tensors(&self) -> Result<BTreeMap<String, Tensor>> {
        let mut out = BTreeMap::new();
        for (k, t) in &self.m {
            out.insert(format!("m.{k}"), t.copy()?);
        }
        for (k, t) in &self.v {
            out.insert(format!("v.{k}"), t.copy()?);
        }
        Ok(out)
    }

    /// Restores the state written by [`AdamW::state_tensors`]; every moment must be present with
    /// its variable's shape (the error names the tensor).
    pub fn restore(&mut self, state: &BTreeMap<String, Tensor>, step: u64) -> Result<()> {
        for (name, var) in &self.vars {
            for (prefix, map) in [("m", &mut self.m), ("v", &mut self.v)] {
                let key = format!("{prefix}.{name}");
                let t = state.get(&key).ok_or_else(|| {
                    candle_core::Error::Msg(format!("optimizer state: tensor `{key}` is missing"))
                })?;
                if t.dims() != var.dims() {
                    candle_core::bail!(
                        "optimizer state: tensor `{key}` has shape {:?}, expected {:?}",
                        t.dims(),
                        var.dims()
                    );
                }
                // a copy: the steps update it in place, and `state` stays the caller's
                map.insert(name.clone(), t.copy()?);
            }
        }
        self.step = step;
        Ok(())
    }
}

/// The global L2 norm of the gradients of `vars`.
pub fn grad_norm(grads: &GradStore, vars: &[(String, Var)]) -> Result<f64> {
    let mut total = 0f64;
    for (_, var) in vars {
        if let Some(g) = grads.get(var.as_tensor()) {
            total += g
                .sqr()?
                .sum_all()?
                .to_dtype(candle_core::DType::F64)?
                .to_scalar::<f64>()?;
        }
    }
    Ok(total.sqrt())
}

/// Scales every gradient so that their global norm is at most `max_norm` (SPEC §4: 5); returns
/// the norm before clipping.
pub fn clip_grad_norm(grads: &mut GradStore, vars: &[(String, Var)], max_norm: f64) -> Result<f64> {
    let norm = grad_norm(grads, vars)?;
    if let Some(scale) = clip_scale(norm, max_norm) {
        for (_, var) in vars {
            if let Some(g) = grads.get(var.as_tensor()) {
                let scaled = (g * scale)?;
                grads.insert(var.as_tensor(), scaled);
            }
        }
    }
    Ok(norm)
}

/// The factor [`clip_grad_norm`] scales the gradients by when their norm is `norm` (`None`:
/// they stay as they are), for [`AdamW::step_scaled`].
pub fn clip_scale(norm: f64, max_norm: f64) -> Option<f64> {
    (norm > max_norm && norm.is_finite()).then(|| max_norm / (norm + 1e-6))
}

/// Linear warm-up to `peak` over `warmup` iterations, then linear decay to `floor · peak` at
/// `total`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LrSchedule {
    pub peak: f64,
    pub warmup: u64,
    pub total: u64,
    /// Fraction of the peak left at the end.
    pub floor: f64,
}

impl LrSchedule {
    pub fn at(&self, it: u64) -> f64 {
        if self.warmup > 0 && it < self.warmup {
            return self.peak * (it + 1) as f64 / self.warmup as f64;
        }
        let span = self.total.saturating_sub(self.warmup).max(1) as f64;
        let done = (it.saturating_sub(self.warmup) as f64 / span).min(1.0);
        self.peak * (1.0 - done * (1.0 - self.floor))
    }
}

/// The fine-tuning sample ratio (SPEC §4): the teacher's action is executed with probability
/// `r = 0.75^(⌊it / interval⌋ + 1)`.
pub fn teacher_ratio(it: u64, interval: u64) -> f64 {
    0.75f64.powi((it / interval.max(1)) as i32 + 1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    /// The gradients of Σ x².
    fn sum_sq_grad(x: &Var) -> GradStore {
        x.as_tensor()
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap()
    }

    /// With and without clipping folded in (`step_scaled` against `clip_grad_norm` then the
    /// tensor ops), on variables small and large (two pieces of the pass, vector remainders).
    #[test]
    fn the_fused_step_gives_the_tensor_ops_bits() {
        let dev = Device::Cpu;
        let vals = |n: usize, s: f32| -> Vec<f32> {
            (0..n)
                .map(|i| ((i * 37 % 101) as f32 / 50.0 - 1.0) * s)
                .collect()
        };
        let make = || {
            vec![
                (
                    "a.weight".to_string(),
                    Var::from_vec(vals(24, 1.0), (4, 6), &dev).unwrap(),
                ),
                (
                    "a.bias".to_string(),
                    Var::from_vec(vals(6, 0.3), 6, &dev).unwrap(),
                ),
                (
                    "c.weight".to_string(),
                    Var::from_vec(vals(7 * 5715, 0.5), (7, 5715), &dev).unwrap(),
                ),
            ]
        };
        let (va, vb) = (make(), make());
        let mut fused = AdamW::new(va.clone(), AdamWConfig::default()).unwrap();
        let mut ops = AdamW::new(vb.clone(), AdamWConfig::default()).unwrap();
        for (step, lr) in [3e-4, 1e-2, 0.3].into_iter().enumerate() {
            let loss = |vars: &[(String, Var)]| {
                let w = vars[0].1.as_tensor();
                let b = vars[1].1.as_tensor();
                let c = vars[2].1.as_tensor();
                let k = (step + 1) as f64;
                ((w.sqr().unwrap() * k).unwrap().sum_all().unwrap()
                    + b.exp().unwrap().sum_all().unwrap()
                    + c.sin().unwrap().sum_all().unwrap())
                .unwrap()
            };
            // the fused pass ran, in place: the moments are the same tensors after the step
            let at: Vec<_> = fused.m.values().map(storage_of).collect();
            let ga = loss(&va).backward().unwrap();
            let mut gb = loss(&vb).backward().unwrap();
            if step == 0 {
                fused.step(&ga, lr).unwrap();
            } else {
                // clipped to a norm under the gradients' (about 100)
                let norm = grad_norm(&ga, &va).unwrap();
                let scale = clip_scale(norm, 3.0);
                assert!(scale.is_some(), "norm {norm}");
                fused.step_scaled(&ga, lr, scale).unwrap();
                assert_eq!(clip_grad_norm(&mut gb, &vb, 3.0).unwrap(), norm);
            }
            ops.step_ops(&gb, lr).unwrap();
            assert_eq!(at, fused.m.values().map(storage_of).collect::<Vec<_>>());
            for ((_, a), (_, b)) in va.iter().zip(&vb) {
                let a: Vec<f32> = a.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
                let b: Vec<f32> = b.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
                let (a, b): (Vec<u32>, Vec<u32>) = (
                    a.iter().map(|x| x.to_bits()).collect(),
                    b.iter().map(|x| x.to_bits()).collect(),
                );
                assert_eq!(a, b, "weights after step {step}");
            }
            for (name, m) in &fused.m {
                let a: Vec<f32> = m.flatten_all().unwrap().to_vec1().unwrap();
                let b: Vec<f32> = ops.m[name].flatten_all().unwrap().to_vec1().unwrap();
                assert_eq!(a, b, "first moment of {name} after step {step}");
                let a: Vec<f32> = fused.v[name].flatten_all().unwrap().to_vec1().unwrap();
                let b: Vec<f32> = ops.v[name].flatten_all().unwrap().to_vec1().unwrap();
                assert_eq!(a, b, "second moment of {name} after step {step}");
            }
        }
    }

    /// The steps update the moments in place; the state a checkpoint takes does not move.
    #[test]
    fn the_saved_state_is_a_copy_that_later_steps_leave_alone() {
        let dev = Device::Cpu;
        let x = Var::from_vec(vec![1.0f32, -2.0, 0.5], (1, 3), &dev).unwrap();
        let mut opt = AdamW::new(vec![("x".into(), x.clone())], AdamWConfig::default()).unwrap();
        opt.step(&sum_sq_grad(&x), 0.1).unwrap();
        let saved = opt.state_tensors().unwrap();
        let before: Vec<f32> = saved["m.x"].flatten_all().unwrap().to_vec1().unwrap();
        opt.step(&sum_sq_grad(&x), 0.1).unwrap();
        let after: Vec<f32> = saved["m.x"].flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(before, after);
        let now: Vec<f32> = opt.m["x"].flatten_all().unwrap().to_vec1().unwrap();
        assert_ne!(now, before, "the moment moved with the second step");
        // a restored optimiser holds its own copy: stepping it leaves `saved` alone
        let y = Var::from_vec(vec![1.0f32, -2.0, 0.5], (1, 3), &dev).unwrap();
        let mut back = AdamW::new(vec![("x".into(), y.clone())], AdamWConfig::default()).unwrap();
        back.restore(&saved, 1).unwrap();
        back.step(&sum_sq_grad(&y), 0.1).unwrap();
        let still: Vec<f32> = saved["m.x"].flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(before, still);
    }

    #[test]
    fn adamw_matches_a_hand_computed_first_step_and_minimises_a_quadratic() {
        let dev = Device::Cpu;
        // a weight matrix [1, 2], so that it is decayed
        let x = Var::from_vec(vec![1.0f32, -2.0], (1, 2), &dev).unwrap();
        let mut opt = AdamW::new(vec![("x".into(), x.clone())], AdamWConfig::default()).unwrap();
        // loss = Σ x², gradient 2x; the first Adam step moves each coordinate by lr·sign(g)
        let g = sum_sq_grad(&x);
        opt.step(&g, 0.1).unwrap();
        let v: Vec<f32> = x.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        let want = [
            1.0 * (1.0 - 0.1 * 0.01) - 0.1,
            -2.0 * (1.0 - 0.1 * 0.01) + 0.1,
        ];
        for (a, b) in v.iter().zip(want) {
            assert!((*a as f64 - b).abs() < 1e-5, "{v:?} vs {want:?}");
        }
        for _ in 0..300 {
            let g = sum_sq_grad(&x);
            opt.step(&g, 0.05).unwrap();
        }
        let n: f32 = x
            .as_tensor()
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar()
            .unwrap();
        assert!(n < 1e-3, "{n}");
        assert_eq!(opt.step, 301);
        assert_eq!(opt.m["x"].dtype(), DType::F32);
    }

    /// Weight decay reaches weight matrices only: on a first step with gradient 1 everywhere (an
    /// Adam update of `lr`), a matrix goes to `x·(1 − lr·wd) − lr`, and biases, LayerNorm
    /// parameters and embedding tables to `x − lr`.
    #[test]
    fn adamw_decays_weight_matrices_and_not_biases_layer_norms_or_embeddings() {
        let dev = Device::Cpu;
        let var = |dims: &[usize]| {
            let n: usize = dims.iter().product();
            Var::from_vec(vec![0.5f32; n], dims, &dev).unwrap()
        };
        let named = [
            (
                "booster.pano.layer.0.attention.self.query.weight",
                vec![4, 4],
            ),
            ("booster.pano.layer.0.attention.self.query.bias", vec![4]),
            ("booster.pano.layer.0.output.LayerNorm.weight", vec![4]),
            ("booster.pano.layer.0.output.LayerNorm.bias", vec![4]),
            ("booster.policy.gate.2.weight", vec![4]),
            ("booster.mgaf.tcmt.distance_weight", vec![1]),
            ("booster.mgaf.node_embedding.step.weight", vec![50, 4]),
            ("booster.mgaf.cell_embedding.nav_type.weight", vec![2, 4]),
            ("text.embeddings.word_embeddings.weight", vec![10, 4]),
            (
                "booster.mgaf.node_embedding.position.linear.weight",
                vec![4, 7],
            ),
        ];
        let vars: Vec<(String, Var)> = named.iter().map(|(n, d)| (n.to_string(), var(d))).collect();
        let mut opt = AdamW::new(vars.clone(), AdamWConfig::default()).unwrap();
        let loss = vars
            .iter()
            .map(|(_, v)| v.as_tensor().sum_all().unwrap())
            .reduce(|a, b| (a + b).unwrap())
            .unwrap();
        let lr = 0.1;
        opt.step(&loss.backward().unwrap(), lr).unwrap();
        for (name, v) in &vars {
            let matrix = name.ends_with("query.weight") || name.ends_with("linear.weight");
            let want = if matrix { 0.5 * (1.0 - lr * 0.01) } else { 0.5 } - lr;
            assert_eq!(
                opt.decay_of(name),
                Some(if matrix { 0.01 } else { 0.0 }),
                "{name}"
            );
            let got: Vec<f32> = v.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
            assert!(
                got.iter().all(|x| (*x as f64 - want).abs() < 1e-6),
                "{name}: {got:?} vs {want}"
            );
        }
    }

    #[test]
    fn a_restored_optimizer_continues_exactly() {
        let dev = Device::Cpu;
        let run = |restart_at: Option<usize>| {
            let x = Var::from_vec(vec![1.0f32, -2.0, 0.5], 3, &dev).unwrap();
            let mut opt =
                AdamW::new(vec![("x".into(), x.clone())], AdamWConfig::default()).unwrap();
            for i in 0..20 {
                if Some(i) == restart_at {
                    let (state, step) = (opt.state_tensors().unwrap(), opt.step);
                    let saved = x.as_tensor().copy().unwrap();
                    let y = Var::from_tensor(&saved).unwrap();
                    opt =
                        AdamW::new(vec![("x".into(), y.clone())], AdamWConfig::default()).unwrap();
                    opt.restore(&state, step).unwrap();
                    return (y, opt, i);
                }
                let g = sum_sq_grad(&x);
                opt.step(&g, 0.01).unwrap();
            }
            (x, opt, 20)
        };
        let (x, _, _) = run(None);
        let (y, mut opt, from) = run(Some(7));
        for _ in from..20 {
            let g = y
                .as_tensor()
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            opt.step(&g, 0.01).unwrap();
        }
        assert_eq!(
            x.as_tensor().to_vec1::<f32>().unwrap(),
            y.as_tensor().to_vec1::<f32>().unwrap()
        );
        let mut bad = opt.state_tensors().unwrap();
        bad.remove("v.x");
        let e = opt.restore(&bad, 3).unwrap_err().to_string();
        assert!(e.contains("v.x"), "{e}");
    }

    #[test]
    fn clipping_bounds_the_global_norm() {
        let dev = Device::Cpu;
        let a = Var::from_vec(vec![3.0f32], 1, &dev).unwrap();
        let b = Var::from_vec(vec![4.0f32], 1, &dev).unwrap();
        let vars = vec![("a".to_string(), a.clone()), ("b".to_string(), b.clone())];
        // loss = a·3 + b·4 → gradients (3, 4), norm 5
        let loss = ((a.as_tensor() * 3.0).unwrap() + (b.as_tensor() * 4.0).unwrap())
            .unwrap()
            .sum_all()
            .unwrap();
        let mut g = loss.backward().unwrap();
        let before = clip_grad_norm(&mut g, &vars, 1.0).unwrap();
        assert!((before - 5.0).abs() < 1e-6);
        let after = grad_norm(&g, &vars).unwrap();
        assert!((after - 1.0).abs() < 1e-4, "{after}");
        // below the bound nothing changes
        let mut g2 = loss.backward().unwrap();
        clip_grad_norm(&mut g2, &vars, 10.0).unwrap();
        assert!((grad_norm(&g2, &vars).unwrap() - 5.0).abs() < 1e-6);
    }

    #[test]
    fn schedules() {
        let s = LrSchedule {
            peak: 1e-4,
            warmup: 10,
            total: 110,
            floor: 0.1,
        };
        assert!((s.at(0) - 1e-5).abs() < 1e-12);
        assert!((s.at(9) - 1e-4).abs() < 1e-12);
        assert!((s.at(60) - 1e-4 * 0.55).abs() < 1e-12);
        assert!((s.at(110) - 1e-5).abs() < 1e-12);
        assert!((s.at(1000) - 1e-5).abs() < 1e-12);
        // ETPNav's interval 3000: r = 0.75, then 0.5625 from iteration 3000
        assert_eq!(teacher_ratio(0, 3000), 0.75);
        assert_eq!(teacher_ratio(2999, 3000), 0.75);
        assert_eq!(teacher_ratio(3000, 3000), 0.5625);
        assert!((teacher_ratio(9000, 3000) - 0.75f64.powi(4)).abs() < 1e-15);
    }
}
