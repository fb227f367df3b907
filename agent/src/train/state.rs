//! A training run on disk and its optimisation loop's state (SPEC §4 "Checkpoints"): one
//! directory per run holding `checkpoint.safetensors` (every weight of the agent, the optimiser's
//! moments under `optim.`, and in the metadata the iteration, the RNG state and the stage — one
//! file written atomically, so that weights and optimiser can never disagree), `train.jsonl` (one
//! line per logged iteration) and `plots/`. `--resume DIR` reloads all of it and continues exactly:
//! the log is cut back to the checkpoint's iteration, and the data order comes from the restored
//! RNG, so a resumed run and an uninterrupted one end with identical weights on CPU.
//! A non-finite loss or gradient stops the run before the optimiser touches the weights, so the
//! last checkpoint on disk stays the last good one; the error names the iteration and the batch.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{Tensor, Var};
use candle_nn::VarMap;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::optim::{clip_scale, grad_norm, AdamW, AdamWConfig, LrSchedule};
use crate::model::checkpoint::{self, CheckpointError};
use crate::model::kernels;

/// Metadata key of the training state.
pub const TRAIN_KEY: &str = "stbooster.train";
/// File names inside a run directory.
pub const CHECKPOINT: &str = "checkpoint.safetensors";
pub const LOG: &str = "train.jsonl";
/// The moving average's weights (`train.ema_decay`), a model checkpoint.
pub const EMA_FILE: &str = "ema.safetensors";

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{0}")]
    Invalid(String),
    #[error("iteration {iteration}: the {what} is {value} on batch {batch}; the run stopped before updating the weights (the last checkpoint is intact: resume from it after fixing the cause)")]
    NonFinite {
        iteration: u64,
        what: &'static str,
        value: f64,
        batch: String,
    },
    #[error("training: {0}")]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Agent(#[from] crate::model::agent::AgentError),
}

pub type Result<T> = std::result::Result<T, TrainError>;

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |source| TrainError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// The RNG's state: seed, stream and position, so that a restored generator continues the
/// same sequence.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RngState {
    pub seed: String,
    pub stream: u64,
    /// `u128` as a decimal string (JSON numbers stop at 2⁵³).
    pub word_pos: String,
}

impl RngState {
    pub fn of(rng: &ChaCha8Rng) -> RngState {
        RngState {
            seed: rng.get_seed().iter().map(|b| format!("{b:02x}")).collect(),
            stream: rng.get_stream(),
            word_pos: rng.get_word_pos().to_string(),
        }
    }

    pub fn restore(&self) -> std::result::Result<ChaCha8Rng, String> {
        if self.seed.len() != 64 {
            return Err(format!("rng seed `{}` is not 32 hex bytes", self.seed));
        }
        let mut seed = [0u8; 32];
        for (i, b) in seed.iter_mut().enumerate() {
            *b = u8::from_str_radix(&self.seed[2 * i..2 * i + 2], 16)
                .map_err(|e| format!("rng seed `{}`: {e}", self.seed))?;
        }
        let mut rng = ChaCha8Rng::from_seed(seed);
        rng.set_stream(self.stream);
        rng.set_word_pos(
            self.word_pos
                .parse()
                .map_err(|e| format!("rng word_pos `{}`: {e}", self.word_pos))?,
        );
        Ok(rng)
    }
}

/// What the metadata records besides the config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainMeta {
    /// `waypoints`, `pretrain` or `finetune`.
    pub stage: String,
    /// Iterations done.
    pub iteration: u64,
    /// AdamW's step count.
    pub adam_step: u64,
    pub rng: RngState,
    /// Stage-specific state (the best validation score so far).
    #[serde(default)]
    pub extra: serde_json::Value,
}

/// Which variables train: those whose name starts with one of `include` and with none of
/// `exclude`, sorted by name.
pub fn select_vars(vars: &VarMap, include: &[&str], exclude: &[&str]) -> Vec<(String, Var)> {
    let data = vars.data().lock().unwrap_or_else(|e| e.into_inner());
    let mut out: Vec<(String, Var)> = data
        .iter()
        .filter(|(n, _)| include.iter().any(|p| n.starts_with(p)))
        .filter(|(n, _)| !exclude.iter().any(|p| n.starts_with(p)))
        .map(|(n, v)| (n.clone(), v.clone()))
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

/// What one optimiser step did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepStats {
    pub loss: f64,
    pub grad_norm: f64,
    pub lr: f64,
    pub backward_s: f64,
    pub optim_s: f64,
}

/// The gradients of one optimiser step's losses, summed as each loss is added (its graph is
/// freed after its backward, so a batch of B rollouts holds one rollout's graph at a time).
#[derive(Debug, Default)]
pub struct GradBatch {
    grads: Option<candle_core::backprop::GradStore>,
    /// The weighted sum of the losses added.
    pub loss: f64,
    pub backward_s: f64,
    /// Losses added.
    pub len: usize,
}

impl GradBatch {
    /// Adds `weight · loss`'s gradients and returns the loss's value; a non-finite loss is
    /// refused before its backward.
    pub fn add(&mut self, tr: &Trainer, loss: &Tensor, weight: f64, batch: &str) -> Result<f64> {
        let value = loss.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()?;
        if !value.is_finite() {
            return Err(TrainError::NonFinite {
                iteration: tr.iteration,
                what: "loss",
                value,
                batch: batch.into(),
            });
        }
        let t = Instant::now();
        // a weight of 1 backpropagates the loss itself (bit for bit the single-loss step)
        // the kernels' parameter gradients go straight to the store (kernels::backward)
        let g = if weight == 1.0 {
            kernels::backward(loss)?
        } else {
            kernels::backward(&(loss * weight)?)?
        };
        self.backward_s += t.elapsed().as_secs_f64();
        self.loss += weight * value;
        self.len += 1;
        match self.grads.as_mut() {
            None => self.grads = Some(g),
            Some(acc) => {
                for (_, v) in &tr.vars {
                    let Some(x) = g.get(v.as_tensor()) else {
                        continue;
                    };
                    let sum = match acc.get(v.as_tensor()) {
                        Some(a) => (a + x)?,
                        None => x.clone(),
                    };
                    acc.insert(v.as_tensor(), sum);
                }
            }
        }
        Ok(value)
    }

    /// Sums the batch over data-parallel ranks ([`super::collective`]): every trainable
    /// variable's gradient (flattened in `vars`' order; one no rank has stays without one), the
    /// weighted loss and the count. Every rank then holds what one process running the whole
    /// batch would, up to the order of the sums.
    pub fn sum_over(
        &mut self,
        comm: &dyn super::collective::Collective,
        vars: &[(String, Var)],
    ) -> Result<()> {
        // one per variable (1 where this rank has its gradient), then the loss and the count
        let mut head = vec![0.0f64; vars.len() + 2];
        let mut sizes = Vec::with_capacity(vars.len());
        for (i, (_, v)) in vars.iter().enumerate() {
            sizes.push(v.as_tensor().elem_count());
            if self.grad(v.as_tensor()).is_some() {
                head[i] = 1.0;
            }
        }
        head[vars.len()] = self.loss;
        head[vars.len() + 1] = self.len as f64;
        let mut flat = vec![0.0f32; sizes.iter().sum()];
        let mut off = 0;
        for ((_, v), n) in vars.iter().zip(&sizes) {
            if let Some(g) = self.grad(v.as_tensor()) {
                let g: Vec<f32> = g
                    .to_dtype(candle_core::DType::F32)?
                    .flatten_all()?
                    .to_vec1()?;
                flat[off..off + n].copy_from_slice(&g);
            }
            off += n;
        }
        comm.sum_f32(&mut flat);
        comm.sum_f64(&mut head);
        let mut off = 0;
        let mut grads = Vec::with_capacity(vars.len());
        for (((_, v), n), p) in vars.iter().zip(&sizes).zip(&head) {
            if *p > 0.0 {
                let t = v.as_tensor();
                let g = Tensor::from_slice(&flat[off..off + n], t.shape(), t.device())?
                    .to_dtype(t.dtype())?;
                grads.push((t.clone(), g));
            }
            off += n;
        }
        self.replace_grads(grads)?;
        self.loss = head[vars.len()];
        self.len = head[vars.len() + 1] as usize;
        Ok(())
    }

    /// The summed gradient of `var` so far, if any loss reached it.
    pub fn grad(&self, var: &Tensor) -> Option<&Tensor> {
        self.grads.as_ref()?.get(var)
    }

    /// Replaces the summed gradients by `grads` (variable, gradient): a data-parallel step's
    /// sums over the ranks.
    pub fn replace_grads(&mut self, grads: Vec<(Tensor, Tensor)>) -> Result<()> {
        // a store with nothing in it: the gradients of a constant (candle makes stores only
        // by a backward pass)
        let mut store =
            Tensor::zeros((), candle_core::DType::F32, &candle_core::Device::Cpu)?.backward()?;
        for (v, g) in grads {
            store.insert(&v, g);
        }
        self.grads = Some(store);
        Ok(())
    }
}

/// A training run: the directory, the optimiser, the schedule, the RNG and the iteration.
#[derive(Debug)]
pub struct Trainer {
    pub dir: PathBuf,
    pub stage: String,
    pub opt: AdamW,
    pub vars: Vec<(String, Var)>,
    pub schedule: LrSchedule,
    pub rng: ChaCha8Rng,
    pub iteration: u64,
    pub clip: f64,
    pub extra: serde_json::Value,
    /// The run's seed (`RunSpec::seed`), for [`Trainer::dropout_seed`].
    seed: u64,
    /// The config JSON recorded in checkpoints (the agent's).
    config_json: String,
    /// Where this session ends ([`Session::stop_at`]).
    stop_at: Option<u64>,
    /// `train.jsonl`, appended to; `None` on a replica.
    log: Option<std::fs::File>,
    pub started: Instant,
    /// The exponential moving average of the trainable weights ([`Trainer::with_ema`]).
    ema: Option<Ema>,
}

/// Polyak averaging: `shadow ← d·shadow + (1 − d)·w` after the `t`-th optimiser step, with
/// `d = min(decay, t / (t + 1))`: the plain mean of every weight so far (the starting ones
/// included) until that reaches the decay (t = 49 at 0.98), an exponential average over about
/// `1 / (1 − decay)` steps after. Training reads only the raw weights; the average is saved
/// beside them.
#[derive(Debug)]
struct Ema {
    decay: f64,
    /// In the order of [`Trainer::vars`].
    shadow: Vec<Tensor>,
}

/// Name prefix of the moving average's tensors in a training checkpoint.
const EMA_PREFIX: &str = "ema.";

/// One session of a run: new or resumed, and where it stops.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Session {
    /// Continue the run in its directory (else the directory must not hold a run yet).
    pub resume: bool,
    /// End this session after this iteration, with a checkpoint, on the schedule of the run's
    /// whole length (`--stop-at`); a later `--resume` continues exactly from there.
    pub stop_at: Option<u64>,
    /// A data-parallel rank other than 0 ([`super::collective`]): it reads the run (its
    /// checkpoint when resuming) and writes nothing, neither the log nor checkpoints.
    pub replica: bool,
}

/// How to open a run.
#[derive(Debug, Clone)]
pub struct RunSpec<'a> {
    pub stage: &'a str,
    pub dir: &'a Path,
    /// Continue the run in `dir` (else `dir` must not hold a run yet), and where this session
    /// stops.
    pub session: Session,
    pub schedule: LrSchedule,
    pub clip: f64,
    pub weight_decay: f64,
    pub seed: u64,
    pub config_json: &'a str,
}

impl Trainer {
    /// Opens a run over `trainable` (a subset of `all`, the agent's whole variable map). With
    /// `resume`, every variable of `all`, the moments, the iteration and the RNG come back from
    /// `dir/checkpoint.safetensors`.
    pub fn open(spec: RunSpec, all: &VarMap, trainable: Vec<(String, Var)>) -> Result<Trainer> {
        let dir = spec.dir.to_path_buf();
        let ck = dir.join(CHECKPOINT);
        let replica = spec.session.replica;
        if !replica {
            std::fs::create_dir_all(&dir).map_err(io_err(&dir))?;
        }
        let mut opt = AdamW::new(
            trainable.clone(),
            AdamWConfig {
                weight_decay: spec.weight_decay,
                ..Default::default()
            },
        )?;
        let mut rng = ChaCha8Rng::seed_from_u64(spec.seed);
        let mut iteration = 0;
        let mut extra = serde_json::Value::Null;
        let log_path = dir.join(LOG);
        if spec.session.resume {
            if !ck.is_file() {
                return Err(TrainError::Invalid(format!(
                    "--resume {}: no {CHECKPOINT} there (a run writes it every `checkpoint_every` iterations)",
                    dir.display()
                )));
            }
            let meta = read_meta(&ck)?;
            if meta.stage != spec.stage {
                return Err(TrainError::Invalid(format!(
                    "{}: a `{}` run, not `{}`",
                    ck.display(),
                    meta.stage,
                    spec.stage
                )));
            }
            checkpoint::load(all, &ck, Some(spec.config_json))?;
            let state = checkpoint::read_prefixed(&ck, "optim.")?;
            opt.restore(&state, meta.adam_step)
                .map_err(|e| TrainError::Invalid(format!("{}: {e}", ck.display())))?;
            rng = meta
                .rng
                .restore()
                .map_err(|e| TrainError::Invalid(format!("{}: {e}", ck.display())))?;
            iteration = meta.iteration;
            extra = meta.extra;
            if !replica {
                truncate_log(&log_path, iteration)?;
            }
        } else if replica {
            // rank 0 checks and prepares the directory
        } else if ck.exists() {
            return Err(TrainError::Invalid(format!(
                "{} already holds a run ({CHECKPOINT}); continue it with --resume {0}, or choose another --out",
                dir.display()
            )));
        } else if log_path.exists() {
            // a run that died before its first checkpoint: start over
            std::fs::remove_file(&log_path).map_err(io_err(&log_path))?;
        }
        if let Some(stop) = spec.session.stop_at {
            if stop <= iteration {
                return Err(TrainError::Invalid(format!(
                    "--stop-at {stop}: the run in {} is already at iteration {iteration}",
                    dir.display()
                )));
            }
        }
        let log = if replica {
            None
        } else {
            Some(
                std::fs::OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(&log_path)
                    .map_err(io_err(&log_path))?,
            )
        };
        Ok(Trainer {
            dir,
            stage: spec.stage.to_string(),
            opt,
            vars: trainable,
            schedule: spec.schedule,
            rng,
            iteration,
            clip: spec.clip,
            extra,
            seed: spec.seed,
            config_json: spec.config_json.to_string(),
            stop_at: spec.session.stop_at,
            log,
            started: Instant::now(),
            ema: None,
        })
    }

    /// Keeps an exponential moving average of the trainable weights (`train.ema_decay`; 0 keeps
    /// none): from the weights as they are on a fresh run, from the checkpoint's `ema.*`
    /// tensors on a resumed one (iteration > 0), so that a resumed run's average is the one an
    /// uninterrupted run has, bit for bit. A data-parallel replica keeps none: only rank 0
    /// writes the average, and updating it cost each replica ≈ 25 ms a step.
    pub fn with_ema(mut self, decay: f64) -> Result<Trainer> {
        if !(0.0..1.0).contains(&decay) {
            return Err(TrainError::Invalid(format!(
                "train.ema_decay = {decay} must be in [0, 1)"
            )));
        }
        if decay == 0.0 || !self.writes() {
            return Ok(self);
        }
        let shadow = if self.iteration == 0 {
            self.vars
                .iter()
                .map(|(_, v)| v.as_tensor().detach().copy().map(|t| t.detach()))
                .collect::<candle_core::Result<Vec<_>>>()?
        } else {
            let ck = self.dir.join(CHECKPOINT);
            let mut stored = checkpoint::read_prefixed(&ck, EMA_PREFIX)?;
            let mut shadow = Vec::with_capacity(self.vars.len());
            for (name, v) in &self.vars {
                let t = stored.remove(name).ok_or_else(|| {
                    TrainError::Invalid(format!(
                        "{}: no `{EMA_PREFIX}{name}`: the run was checkpointed without train.ema_decay, so its average cannot be continued (resume it without the setting, or start a new run)",
                        ck.display()
                    ))
                })?;
                if t.dims() != v.as_tensor().dims() {
                    return Err(TrainError::Invalid(format!(
                        "{}: `{EMA_PREFIX}{name}` has shape {:?}, the weight {:?}",
                        ck.display(),
                        t.dims(),
                        v.as_tensor().dims()
                    )));
                }
                shadow.push(t);
            }
            shadow
        };
        self.ema = Some(Ema { decay, shadow });
        Ok(self)
    }

    /// The moving average's weights by name (`None` without [`Trainer::with_ema`]).
    pub fn ema_weights(&self) -> Option<Vec<(String, Tensor)>> {
        self.ema.as_ref().map(|e| {
            self.vars
                .iter()
                .zip(&e.shadow)
                .map(|((n, _), t)| (n.clone(), t.clone()))
                .collect()
        })
    }

    /// Writes `DIR/ema.safetensors`: every weight of `all`, the trainable ones replaced by their
    /// moving average (a model checkpoint, as `model.safetensors`), atomically; nothing without
    /// an average or on a replica. Returns the path written.
    pub fn export_ema(&self, all: &VarMap) -> Result<Option<PathBuf>> {
        let (Some(w), true) = (self.ema_weights(), self.writes()) else {
            return Ok(None);
        };
        let p = self.dir.join(EMA_FILE);
        checkpoint::save_replacing(all, &w, &self.config_json, &p)?;
        Ok(Some(p))
    }

    fn update_ema(&mut self) -> Result<()> {
        let Some(e) = self.ema.as_mut() else {
            return Ok(());
        };
        let t = self.iteration as f64;
        let d = e.decay.min(t / (t + 1.0));
        // detached: a result of a variable keeps the operation that made it (and through it
        // every earlier average) for backpropagation, which held each step's copy of the
        // weights alive (the first 1,000-house run with the average ran out of 24 GB by step 53)
        for ((_, v), s) in self.vars.iter().zip(e.shadow.iter_mut()) {
            *s = ((&*s * d)? + (v.as_tensor().detach() * (1.0 - d))?)?.detach();
        }
        Ok(())
    }

    /// Whether a loop over a run of `total` iterations goes on: neither at its end nor where
    /// this session stops.
    pub fn running(&self, total: u64) -> bool {
        self.iteration < total && self.stop_at.is_none_or(|s| self.iteration < s)
    }

    /// Whether the iteration just done ends with a checkpoint: every `every`, at the run's end,
    /// and where this session stops.
    pub fn checkpoint_due(&self, every: u64, total: u64) -> bool {
        self.iteration.is_multiple_of(every.max(1))
            || self.iteration == total
            || Some(self.iteration) == self.stop_at
    }

    /// The seed of this iteration's dropout masks (`net.dropout().train(tr.dropout_seed())` around
    /// the iteration's forward pass): a function of the run's seed and the iteration alone, so a
    /// resumed run draws the masks an uninterrupted one does without storing another RNG, and
    /// the data order drawn from [`Trainer::rng`] is the same with dropout on or off.
    pub fn dropout_seed(&self) -> u64 {
        // SplitMix64 of the pair
        let mut z = self
            .seed
            .wrapping_mul(0x9e37_79b9_7f4a_7c15)
            .wrapping_add(self.iteration)
            .wrapping_add(0x6a09_e667_f3bc_c908);
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Backward, checks, clipping and one AdamW step on `loss`; `batch` names the batch in
    /// errors. A non-finite loss or gradient norm leaves the weights untouched.
    pub fn step(&mut self, loss: &Tensor, batch: &str) -> Result<StepStats> {
        let mut b = GradBatch::default();
        b.add(self, loss, 1.0, batch)?;
        self.apply(b, batch)
    }

    /// Clipping and one AdamW step on a batch's summed gradients.
    pub fn apply(&mut self, b: GradBatch, batch: &str) -> Result<StepStats> {
        let Some(grads) = b.grads else {
            return Err(TrainError::Invalid(format!(
                "iteration {}: {batch}: no loss to step on",
                self.iteration
            )));
        };
        let norm = grad_norm(&grads, &self.vars)?;
        if !norm.is_finite() {
            return Err(TrainError::NonFinite {
                iteration: self.iteration,
                what: "gradient norm",
                value: norm,
                batch: batch.into(),
            });
        }
        let lr = self.schedule.at(self.iteration);
        let t = Instant::now();
        // the clipping folded into the update's pass: the bits of clip_grad_norm, then step
        self.opt
            .step_scaled(&grads, lr, clip_scale(norm, self.clip))?;
        self.iteration += 1;
        self.update_ema()?;
        Ok(StepStats {
            loss: b.loss,
            grad_norm: norm,
            lr,
            backward_s: b.backward_s,
            optim_s: t.elapsed().as_secs_f64(),
        })
    }

    /// Appends one record to `train.jsonl` (the iteration is added) and flushes it.
    pub fn log(&mut self, mut record: serde_json::Value) -> Result<()> {
        if let Some(o) = record.as_object_mut() {
            o.insert("iteration".into(), self.iteration.into());
        }
        let Some(log) = self.log.as_mut() else {
            return Ok(());
        };
        let path = self.dir.join(LOG);
        writeln!(log, "{record}").map_err(io_err(&path))?;
        log.flush().map_err(io_err(&path))
    }

    /// Whether this process writes the run's files (not a data-parallel replica).
    pub fn writes(&self) -> bool {
        self.log.is_some()
    }

    /// Writes `checkpoint.safetensors` atomically: every weight of `all`, the moments, the
    /// iteration, the RNG, `extra`.
    pub fn checkpoint(&self, all: &VarMap) -> Result<()> {
        if !self.writes() {
            return Ok(());
        }
        let meta = TrainMeta {
            stage: self.stage.clone(),
            iteration: self.iteration,
            adam_step: self.opt.step,
            rng: RngState::of(&self.rng),
            extra: self.extra.clone(),
        };
        let mut extra: Vec<(String, Tensor)> = self
            .opt
            .state_tensors()?
            .into_iter()
            .map(|(k, t)| (format!("optim.{k}"), t))
            .collect();
        if let Some(w) = self.ema_weights() {
            extra.extend(w.into_iter().map(|(k, t)| (format!("{EMA_PREFIX}{k}"), t)));
        }
        let meta_json = serde_json::to_string(&meta)
            .map_err(|e| TrainError::Invalid(format!("training state: {e}")))?;
        checkpoint::save_with(
            all,
            &extra,
            &[(TRAIN_KEY.to_string(), meta_json)],
            &self.config_json,
            &self.dir.join(CHECKPOINT),
        )?;
        Ok(())
    }

    /// Iterations per second since the run (or its resumption) started.
    pub fn elapsed_s(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }
}

/// The training state in a checkpoint.
pub fn read_meta(path: &Path) -> Result<TrainMeta> {
    let s = checkpoint::read_metadata(path, TRAIN_KEY)?.ok_or_else(|| {
        TrainError::Invalid(format!(
            "{}: not a training checkpoint (no `{TRAIN_KEY}` metadata)",
            path.display()
        ))
    })?;
    serde_json::from_str(&s)
        .map_err(|e| TrainError::Invalid(format!("{}: `{TRAIN_KEY}`: {e}", path.display())))
}

/// Keeps the log lines of iterations up to `iteration` (what the checkpoint has seen); a torn
/// last line goes too. Rewritten atomically.
fn truncate_log(path: &Path, iteration: u64) -> Result<()> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(());
    };
    let mut kept = String::new();
    for line in text.lines() {
        let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else {
            continue;
        };
        if v.get("iteration")
            .and_then(|i| i.as_u64())
            .is_some_and(|i| i <= iteration)
        {
            kept.push_str(line);
            kept.push('\n');
        }
    }
    stbooster_scenes::atomic::write_atomic(path, kept.as_bytes())
        .map_err(|e| TrainError::Invalid(format!("{}: {e}", path.display())))
}

/// Reads `train.jsonl` back (for plots and tests).
pub fn read_log(path: &Path) -> Result<Vec<serde_json::Value>> {
    let text = std::fs::read_to_string(path).map_err(io_err(path))?;
    Ok(text
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect())
}

/// `STBOOSTER_TEST_NAN_AT=K`: the test hook that poisons the loss of iteration K (to prove a
/// NaN stops the run cleanly).
pub fn poison_for_test(loss: Tensor, iteration: u64) -> candle_core::Result<Tensor> {
    match std::env::var("STBOOSTER_TEST_NAN_AT")
        .ok()
        .and_then(|v| v.parse::<u64>().ok())
    {
        Some(k) if k == iteration => loss * f64::NAN,
        _ => Ok(loss),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::{linear, Module, VarBuilder};
    use rand::Rng;

    #[test]
    fn rng_state_round_trips_mid_stream() {
        let mut a = ChaCha8Rng::seed_from_u64(42);
        for _ in 0..13 {
            let _: u32 = a.gen();
        }
        let mut b = RngState::of(&a).restore().unwrap();
        let xa: Vec<u64> = (0..5).map(|_| a.gen()).collect();
        let xb: Vec<u64> = (0..5).map(|_| b.gen()).collect();
        assert_eq!(xa, xb);
    }

    /// A fresh run at a constant rate 0.1, without weight decay.
    fn plain_spec(dir: &Path, total: u64) -> RunSpec<'_> {
        RunSpec {
            stage: "test",
            dir,
            session: Session::default(),
            schedule: LrSchedule {
                peak: 0.1,
                warmup: 0,
                total,
                floor: 0.0,
            },
            clip: 5.0,
            weight_decay: 0.0,
            seed: 0,
            config_json: "{}",
        }
    }

    /// A 10-iteration run checkpointed every 2 iterations, this session stopping after `iters`.
    fn run(dir: &Path, iters: u64, resume: bool) -> Vec<f32> {
        let vm = VarMap::new();
        let vb = crate::model::init::seeded_builder(&vm, 5, DType::F32, &Device::Cpu);
        let lin = linear(3, 1, vb.pp("head")).unwrap();
        let vars = select_vars(&vm, &["head"], &[]);
        let spec = RunSpec {
            stage: "test",
            dir,
            session: Session {
                resume,
                stop_at: (iters < 10).then_some(iters),
                replica: false,
            },
            schedule: LrSchedule {
                peak: 0.05,
                warmup: 2,
                total: 10,
                floor: 0.1,
            },
            clip: 5.0,
            weight_decay: 0.01,
            seed: 3,
            config_json: "{}",
        };
        let mut tr = Trainer::open(spec, &vm, vars).unwrap();
        while tr.running(10) {
            let x: Vec<f32> = (0..6).map(|_| tr.rng.gen_range(-1.0..1.0)).collect();
            let x = Tensor::from_vec(x, (2, 3), &Device::Cpu).unwrap();
            let y = lin.forward(&x).unwrap();
            let loss = (y - 1.0).unwrap().sqr().unwrap().mean_all().unwrap();
            let loss = poison_for_test(loss, tr.iteration).unwrap();
            let s = tr.step(&loss, "b").unwrap();
            tr.log(serde_json::json!({ "loss": s.loss })).unwrap();
            if tr.checkpoint_due(2, 10) {
                tr.checkpoint(&vm).unwrap();
            }
        }
        let data = vm.data().lock().unwrap();
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        names
            .iter()
            .flat_map(|n| {
                data[*n]
                    .as_tensor()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
            })
            .collect()
    }

    /// `run` with a moving average of decay 0.8 (the plain mean for 4 steps, then exponential): the raw weights after each step of this
    /// session, the average at its end, and the file it exported.
    fn run_ema(
        dir: &Path,
        iters: u64,
        resume: bool,
    ) -> (Vec<Vec<f32>>, Vec<f32>, PathBuf, Vec<bool>) {
        let vm = VarMap::new();
        let vb = crate::model::init::seeded_builder(&vm, 5, DType::F32, &Device::Cpu);
        let lin = linear(3, 1, vb.pp("head")).unwrap();
        let vars = select_vars(&vm, &["head"], &[]);
        let mut spec = plain_spec(dir, 10);
        spec.session = Session {
            resume,
            stop_at: (iters < 10).then_some(iters),
            replica: false,
        };
        let flat = |ts: Vec<Tensor>| -> Vec<f32> {
            ts.iter()
                .flat_map(|t| t.flatten_all().unwrap().to_vec1::<f32>().unwrap())
                .collect()
        };
        let mut tr = Trainer::open(spec, &vm, vars)
            .unwrap()
            .with_ema(0.8)
            .unwrap();
        let mut raw = vec![];
        if !resume {
            raw.push(flat(
                tr.vars.iter().map(|(_, v)| v.as_tensor().clone()).collect(),
            ));
        }
        while tr.running(10) {
            let x: Vec<f32> = (0..6).map(|_| tr.rng.gen_range(-1.0..1.0)).collect();
            let x = Tensor::from_vec(x, (2, 3), &Device::Cpu).unwrap();
            let loss = (lin.forward(&x).unwrap() - 1.0)
                .unwrap()
                .sqr()
                .unwrap()
                .mean_all()
                .unwrap();
            tr.step(&loss, "b").unwrap();
            raw.push(flat(
                tr.vars.iter().map(|(_, v)| v.as_tensor().clone()).collect(),
            ));
            if tr.checkpoint_due(2, 10) {
                tr.checkpoint(&vm).unwrap();
            }
        }
        let ema = flat(
            tr.ema_weights()
                .unwrap()
                .into_iter()
                .map(|(_, t)| t)
                .collect(),
        );
        let tracks = tr
            .ema_weights()
            .unwrap()
            .iter()
            .map(|(_, t)| t.track_op())
            .collect();
        let file = tr.export_ema(&vm).unwrap().unwrap();
        (raw, ema, file, tracks)
    }

    /// `train.ema_decay`: the average follows `s ← d·s + (1 − d)·w` with `d = min(decay, t /
    /// (t + 1))` from the starting weights (their plain mean while that is below the decay); it is written as a model checkpoint of the
    /// averaged values; a run stopped at 4 and resumed ends with the same average bit for bit; a
    /// replica keeps no average; a decay outside [0, 1) is refused, and a run checkpointed without an average cannot
    /// continue one.
    #[test]
    fn the_moving_average_follows_its_recurrence_and_resumes_exactly() {
        let d = tempfile::tempdir().unwrap();
        let (raw, ema, file, tr_tracks) = run_ema(&d.path().join("whole"), 10, false);
        assert_eq!(raw.len(), 11);
        let mut want = raw[0].clone();
        for (t, w) in raw.iter().enumerate().skip(1) {
            let dt = 0.8f64.min(t as f64 / (t as f64 + 1.0));
            for (s, x) in want.iter_mut().zip(w) {
                *s = *s * dt as f32 + x * (1.0 - dt) as f32;
            }
        }
        for (a, b) in ema.iter().zip(&want) {
            assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
        assert_ne!(
            &ema,
            raw.last().unwrap(),
            "the average is not the last weights"
        );
        assert!(
            tr_tracks.iter().all(|t| !t),
            "the average keeps no backpropagation graph (each step's weights would stay alive)"
        );
        // the file holds the averaged values (the same numbers, in the file's name order)
        let mut stored: Vec<f32> = checkpoint::read_prefixed(&file, "head.")
            .unwrap()
            .values()
            .flat_map(|t| t.flatten_all().unwrap().to_vec1::<f32>().unwrap())
            .collect();
        let mut sorted = ema.clone();
        stored.sort_by(f32::total_cmp);
        sorted.sort_by(f32::total_cmp);
        assert_eq!(stored, sorted);
        // stopped at 4, resumed to the end: the same average, bit for bit
        let split = d.path().join("split");
        run_ema(&split, 4, false);
        let (_, resumed, _, _) = run_ema(&split, 10, true);
        assert_eq!(resumed, ema);
        // a replica of that run keeps no average (rank 0 alone writes it)
        let vm = VarMap::new();
        let vb = crate::model::init::seeded_builder(&vm, 5, DType::F32, &Device::Cpu);
        linear(3, 1, vb.pp("head")).unwrap();
        let mut spec = plain_spec(&split, 10);
        spec.session = Session {
            resume: true,
            stop_at: None,
            replica: true,
        };
        let replica = Trainer::open(spec, &vm, select_vars(&vm, &["head"], &[]))
            .unwrap()
            .with_ema(0.8)
            .unwrap();
        assert!(replica.ema_weights().is_none());
        assert!(replica.export_ema(&vm).unwrap().is_none());
        // a decay out of range; a run without an average resumed with one
        let vm = VarMap::new();
        let vb = crate::model::init::seeded_builder(&vm, 5, DType::F32, &Device::Cpu);
        linear(3, 1, vb.pp("head")).unwrap();
        let fresh = Trainer::open(
            plain_spec(&d.path().join("bad"), 10),
            &vm,
            select_vars(&vm, &["head"], &[]),
        )
        .unwrap();
        let err = fresh.with_ema(1.0).unwrap_err();
        assert!(err.to_string().contains("ema_decay = 1"), "{err}");
        let plain = d.path().join("plain");
        run(&plain, 4, false);
        let mut spec = plain_spec(&plain, 10);
        spec.session.resume = true;
        let tr = Trainer::open(spec, &vm, select_vars(&vm, &["head"], &[])).unwrap();
        let err = tr.with_ema(0.5).unwrap_err().to_string();
        assert!(err.contains("no `ema.head."), "{err}");
    }

    /// A batch of two losses, weighted ½ each, steps exactly as the gradient of their mean,
    /// and an empty batch is refused.
    #[test]
    fn a_batch_of_losses_steps_on_the_mean_of_their_gradients() {
        let d = tempfile::tempdir().unwrap();
        let weights = |batched: bool, dir: &Path| -> Vec<f32> {
            let vm = VarMap::new();
            let vb = crate::model::init::seeded_builder(&vm, 5, DType::F32, &Device::Cpu);
            let lin = linear(3, 1, vb.pp("head")).unwrap();
            let vars = select_vars(&vm, &["head"], &[]);
            let mut tr = Trainer::open(plain_spec(dir, 4), &vm, vars).unwrap();
            let x1 = Tensor::new(&[[1f32, 2.0, -1.0], [0.5, 0.0, 3.0]], &Device::Cpu).unwrap();
            let x2 = Tensor::new(&[[-2f32, 1.0, 0.5]], &Device::Cpu).unwrap();
            let l1 = (lin.forward(&x1).unwrap() - 1.0)
                .unwrap()
                .sqr()
                .unwrap()
                .mean_all()
                .unwrap();
            let l2 = lin.forward(&x2).unwrap().abs().unwrap().sum_all().unwrap();
            if batched {
                let mut b = GradBatch::default();
                b.add(&tr, &l1, 0.5, "a").unwrap();
                b.add(&tr, &l2, 0.5, "b").unwrap();
                assert_eq!(b.len, 2);
                let s = tr.apply(b, "ab").unwrap();
                let want = 0.5 * (l1.to_scalar::<f32>().unwrap() + l2.to_scalar::<f32>().unwrap());
                assert!((s.loss - want as f64).abs() < 1e-6);
            } else {
                let mean = ((l1 + l2).unwrap() * 0.5).unwrap();
                tr.step(&mean, "mean").unwrap();
            }
            let w = vm.data().lock().unwrap();
            let mut names: Vec<&String> = w.keys().collect();
            names.sort();
            names
                .iter()
                .flat_map(|n| {
                    w[*n]
                        .as_tensor()
                        .flatten_all()
                        .unwrap()
                        .to_vec1::<f32>()
                        .unwrap()
                })
                .collect()
        };
        let a = weights(true, &d.path().join("a"));
        let b = weights(false, &d.path().join("b"));
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-6, "{a:?} vs {b:?}");
        }
        let vm = VarMap::new();
        let vb = crate::model::init::seeded_builder(&vm, 5, DType::F32, &Device::Cpu);
        linear(3, 1, vb.pp("head")).unwrap();
        let vars = select_vars(&vm, &["head"], &[]);
        let mut tr = Trainer::open(plain_spec(&d.path().join("c"), 4), &vm, vars).unwrap();
        let e = tr
            .apply(GradBatch::default(), "none")
            .unwrap_err()
            .to_string();
        assert!(e.contains("no loss to step on"), "{e}");
    }

    #[test]
    fn a_session_stopped_between_checkpoints_resumes_into_the_uninterrupted_run() {
        let d = tempfile::tempdir().unwrap();
        let whole = run(&d.path().join("a"), 10, false);
        // 3 is not a multiple of the checkpoint interval: the stop writes its own checkpoint
        run(&d.path().join("b"), 3, false);
        let meta = read_meta(&d.path().join("b").join(CHECKPOINT)).unwrap();
        assert_eq!(meta.iteration, 3);
        run(&d.path().join("b"), 7, true);
        let resumed = run(&d.path().join("b"), 10, true);
        assert_eq!(whole, resumed);
        let la = read_log(&d.path().join("a").join(LOG)).unwrap();
        let lb = read_log(&d.path().join("b").join(LOG)).unwrap();
        assert_eq!(la, lb);
        // a stop the run has already passed is refused, naming both
        let vm = VarMap::new();
        let vb = crate::model::init::seeded_builder(&vm, 5, DType::F32, &Device::Cpu);
        linear(3, 1, vb.pp("head")).unwrap();
        let vars = select_vars(&vm, &["head"], &[]);
        let b = d.path().join("b");
        let mut spec = plain_spec(&b, 10);
        spec.session = Session {
            resume: true,
            stop_at: Some(5),
            replica: false,
        };
        let e = Trainer::open(spec, &vm, vars).unwrap_err().to_string();
        assert!(
            e.contains("--stop-at 5") && e.contains("iteration 10"),
            "{e}"
        );
    }

    #[test]
    fn a_resumed_run_equals_an_uninterrupted_one() {
        let d = tempfile::tempdir().unwrap();
        let whole = run(&d.path().join("a"), 8, false);
        run(&d.path().join("b"), 4, false);
        let resumed = run(&d.path().join("b"), 8, true);
        assert_eq!(whole, resumed);
        let la = read_log(&d.path().join("a").join(LOG)).unwrap();
        let lb = read_log(&d.path().join("b").join(LOG)).unwrap();
        assert_eq!(la, lb);
        // a second fresh run into a used directory is refused
        let vm = VarMap::new();
        let e = Trainer::open(plain_spec(&d.path().join("a"), 1), &vm, vec![])
            .unwrap_err()
            .to_string();
        assert!(e.contains("--resume"), "{e}");
    }

    #[test]
    fn a_non_finite_loss_stops_before_the_update() {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let lin = linear(3, 1, vb.pp("head")).unwrap();
        let d = tempfile::tempdir().unwrap();
        let mut tr = Trainer::open(
            plain_spec(d.path(), 10),
            &vm,
            select_vars(&vm, &["head"], &[]),
        )
        .unwrap();
        let before = lin.weight().to_vec2::<f32>().unwrap();
        let x = Tensor::ones((1, 3), DType::F32, &Device::Cpu).unwrap();
        let loss = (lin.forward(&x).unwrap().sum_all().unwrap() * f64::NAN).unwrap();
        let e = tr.step(&loss, "episode 7").unwrap_err().to_string();
        assert!(e.contains("episode 7") && e.contains("iteration 0"), "{e}");
        assert_eq!(lin.weight().to_vec2::<f32>().unwrap(), before);
        assert_eq!(tr.iteration, 0);
    }
}
