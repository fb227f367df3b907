//! `stbooster pretrain` (SPEC §4): offline training on teacher-forced rollouts of train episodes
//! whose encoder features are cached on disk once ([`super::rollout`]). One iteration takes one
//! episode (drawn by the run's RNG) and one task drawn by the configured weights: MLM on its
//! instruction (with `model.mlm_context = "maps"` over the fused maps of the rollout run with the
//! masked instruction, the paper's Eq. MLM), HSAP (cross-entropy of the fused logits against the
//! teacher at every decision of the rollout) or GAHP (MSE of the GAH against the next reference
//! waypoint's bump).
//! The waypoint predictor and the depth encoder are frozen (trained by `train-waypoints`; the
//! cached candidates and features depend on them); the RGB encoder is frozen always.

use std::path::{Path, PathBuf};
use std::time::Instant;

use rand::Rng;

use super::config::TrainConfig;
use super::dropout::feature_dropout;
use super::losses;
use super::mlm::{mask_instruction, masked_word_loss, mlm_loss};
use super::optim::LrSchedule;
use super::rollout::{FeatureCache, Rollout};
use super::state::{poison_for_test, select_vars, Result, RunSpec, TrainError, Trainer};
use crate::model::agent::Agent;
use crate::model::booster::{DecideOptions, EncodedText, PassOutput};
use crate::model::MlmContext;

/// The pretraining tasks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Task {
    Mlm,
    Hsap,
    Gahp,
}

impl Task {
    pub fn name(self) -> &'static str {
        match self {
            Task::Mlm => "mlm",
            Task::Hsap => "hsap",
            Task::Gahp => "gahp",
        }
    }
}

/// Draws a task by the configured weights.
pub fn draw_task(weights: [f64; 3], rng: &mut impl Rng) -> Task {
    let total: f64 = weights.iter().sum();
    let mut x = rng.gen::<f64>() * total;
    for (w, t) in weights.iter().zip([Task::Mlm, Task::Hsap, Task::Gahp]) {
        if x < *w {
            return t;
        }
        x -= w;
    }
    Task::Gahp
}

/// The trainable variables of pretraining and fine-tuning: ST-Booster without the waypoint
/// predictor, the MLM head, and the text encoder when it trains.
pub fn policy_vars(agent: &Agent, train_text: bool) -> Vec<(String, candle_core::Var)> {
    let mut inc = vec!["booster.", "mlm."];
    if train_text {
        inc.push("text.");
    }
    select_vars(&agent.vars, &inc, &["booster.waypoint."])
}

/// `train.pretrain.train_only`: the variables under one of `prefixes` (all when empty); a prefix
/// that selects none is refused, naming it.
pub fn only(
    vars: Vec<(String, candle_core::Var)>,
    prefixes: &[String],
) -> Result<Vec<(String, candle_core::Var)>> {
    if prefixes.is_empty() {
        return Ok(vars);
    }
    if let Some(p) = prefixes
        .iter()
        .find(|p| !vars.iter().any(|(n, _)| n.starts_with(p.as_str())))
    {
        let text = vars.iter().any(|(n, _)| n.starts_with("text."));
        return Err(TrainError::Invalid(format!(
            "train.pretrain.train_only: \"{p}\" selects no trainable variable (their names start with booster., mlm.{})",
            if text { ", text." } else { "" }
        )));
    }
    Ok(vars
        .into_iter()
        .filter(|(n, _)| prefixes.iter().any(|p| n.starts_with(p.as_str())))
        .collect())
}

/// The encoded instruction, cut from the graph when the text encoder is frozen.
pub fn encode_text(agent: &Agent, instruction: &str, train_text: bool) -> Result<EncodedText> {
    let t = agent
        .encode_instruction(instruction)
        .map_err(|e| TrainError::Invalid(e.to_string()))?;
    Ok(if train_text {
        t
    } else {
        EncodedText {
            tokens: t.tokens.detach(),
            mask: t.mask,
        }
    })
}

/// What one rollout's pass gave: the loss and the teacher-agreement counts.
#[derive(Debug)]
pub struct RolloutLoss {
    pub loss: Option<candle_core::Tensor>,
    pub correct: usize,
    pub decisions: usize,
    /// The last step's pass (MLM over the maps reads its `G̃^f` and `M̃^f`).
    pub last: Option<PassOutput>,
}

/// HSAP or GAHP over one cached rollout (teacher forcing: the map grows as the teacher moved).
pub fn rollout_loss(
    agent: &Agent,
    cache: &FeatureCache,
    r: &Rollout,
    text: &EncodedText,
    task: Task,
    tcfg: &TrainConfig,
    rng: &mut impl Rng,
) -> Result<RolloutLoss> {
    let net = &agent.net;
    let mut mem = net.memory();
    let mut terms = vec![];
    let mut correct = 0;
    let mut last = None;
    for (k, s) in r.steps.iter().enumerate() {
        let obs = feature_dropout(
            &cache.get(&r.scene_id, s.pose(), &agent.device)?,
            tcfg.feat_dropout,
            rng,
        )?;
        if task == Task::Mlm && k + 1 < r.steps.len() {
            // MLM reads the last step's maps only: the earlier steps just build them
            net.remember(&mut mem, &obs, &s.candidates)?;
            if let Some(g) = s.teacher {
                mem.topo.remove_ghost(g);
            }
            continue;
        }
        let (_, out) = net.decide_with(
            &mut mem,
            text,
            &obs,
            DecideOptions {
                given: Some(&s.candidates),
                ..Default::default()
            },
        )?;
        match task {
            Task::Hsap => {
                if let Some((l, ok)) = losses::hsap(&out, s.teacher, tcfg.expert_loss)? {
                    terms.push(l);
                    correct += ok as usize;
                }
            }
            Task::Gahp => terms.push(losses::gahp(
                &agent.model_cfg,
                &out,
                &obs.pose,
                s.next_reference,
            )?),
            Task::Mlm => last = Some(out),
        }
        if let Some(g) = s.teacher {
            mem.topo.remove_ghost(g);
        }
    }
    Ok(RolloutLoss {
        loss: losses::mean(&terms)?,
        correct,
        decisions: r.steps.len(),
        last,
    })
}

/// MLM conditioned on the maps (`model.mlm_context = "maps"`, the paper's Eq. MLM): mask the
/// instruction, run the teacher-forced rollout with the masked instruction (so the fused maps
/// never saw the hidden words), let the masked tokens attend to the last step's `G̃^f` and `M̃^f`
/// ([`crate::train::mlm::MlmHead::language_to_maps`]) and score the words. The loss and the
/// fraction of masked words predicted right; `None` when nothing was masked.
pub fn mlm_maps_loss(
    agent: &Agent,
    cache: &FeatureCache,
    r: &Rollout,
    tcfg: &TrainConfig,
    train_text: bool,
    rng: &mut rand_chacha::ChaCha8Rng,
) -> Result<Option<(candle_core::Tensor, f64)>> {
    let Some(m) = mask_instruction(agent, &r.instruction, rng)? else {
        return Ok(None);
    };
    let tokens = agent.text.forward(&m.ids, None, &m.mask)?;
    let text = EncodedText {
        tokens: if train_text { tokens } else { tokens.detach() },
        mask: m.mask.clone(),
    };
    let rl = rollout_loss(agent, cache, r, &text, Task::Mlm, tcfg, rng)?;
    let Some(last) = rl.last else {
        return Ok(None);
    };
    let (t, t_mask) = agent.net.encode_text(&text)?;
    let hidden = agent.mlm.language_to_maps(
        &agent.net.mgaf,
        &t,
        Some(&t_mask),
        &last.mgaf.graph,
        &last.mgaf.grid,
    )?;
    let (loss, correct) = masked_word_loss(agent, &hidden.squeeze(0)?, &m.picked)?;
    Ok(Some((loss, correct as f64 / m.picked.len() as f64)))
}

/// Where a pretraining run writes.
#[derive(Debug, Clone)]
pub struct PretrainRun {
    pub dir: PathBuf,
    pub resume: bool,
}

/// The training loop over prepared rollouts; `progress(iteration)` after each iteration.
/// Returns the trainer at the end (its checkpoint written).
pub fn pretrain(
    agent: &Agent,
    tcfg: &TrainConfig,
    cache: &FeatureCache,
    rollouts: &[Rollout],
    run: &PretrainRun,
    mut progress: impl FnMut(u64, &serde_json::Value),
) -> Result<Trainer> {
    let pc = &tcfg.pretrain;
    tcfg.check().map_err(TrainError::Invalid)?;
    if !pc.train_text && pc.mlm > 0.0 && agent.model_cfg.mlm_context == MlmContext::Text {
        return Err(TrainError::Invalid(
            "train.pretrain.mlm > 0 needs train.pretrain.train_text = true with model.mlm_context = \"text\" (MLM then trains the text encoder alone); or set model.mlm_context = \"maps\"".into(),
        ));
    }
    if pc.mlm + pc.hsap + pc.gahp <= 0.0 || [pc.mlm, pc.hsap, pc.gahp].iter().any(|w| *w < 0.0) {
        return Err(TrainError::Invalid(format!(
            "train.pretrain: task weights mlm = {}, hsap = {}, gahp = {} must be ≥ 0 and not all 0",
            pc.mlm, pc.hsap, pc.gahp
        )));
    }
    if rollouts.is_empty() {
        return Err(TrainError::Invalid(
            "pretrain: no rollouts to train on".into(),
        ));
    }
    let cfg_json = agent.config_json();
    let mut tr = Trainer::open(
        RunSpec {
            stage: "pretrain",
            dir: &run.dir,
            resume: run.resume,
            schedule: LrSchedule {
                peak: pc.lr,
                warmup: pc.warmup,
                total: pc.iterations,
                floor: 0.1,
            },
            clip: tcfg.clip_norm,
            weight_decay: tcfg.weight_decay,
            seed: pc.seed,
            config_json: &cfg_json,
        },
        &agent.vars,
        only(policy_vars(agent, pc.train_text), &pc.train_only)?,
    )?;
    let weights = [pc.mlm, pc.hsap, pc.gahp];
    let mut texts: std::collections::HashMap<String, EncodedText> = Default::default();
    while tr.iteration < pc.iterations {
        let t0 = Instant::now();
        let k = tr.rng.gen_range(0..rollouts.len());
        let task = draw_task(weights, &mut tr.rng);
        let r = &rollouts[k];
        let batch = format!("{} episode {} ({})", r.split, r.episode_id, task.name());
        let (loss, acc) = match task {
            Task::Mlm => {
                let l = match agent.model_cfg.mlm_context {
                    MlmContext::Text => mlm_loss(agent, &r.instruction, &mut tr.rng)?,
                    MlmContext::Maps => {
                        mlm_maps_loss(agent, cache, r, tcfg, pc.train_text, &mut tr.rng)?
                    }
                };
                match l {
                    Some((l, a)) => (Some(l), Some(a)),
                    None => (None, None),
                }
            }
            _ => {
                // a frozen text encoder gives the same tokens every time: encode each once
                let text = match texts.get(&r.instruction) {
                    Some(t) => t.clone(),
                    None => {
                        let t = encode_text(agent, &r.instruction, pc.train_text)?;
                        if !pc.train_text {
                            texts.insert(r.instruction.clone(), t.clone());
                        }
                        t
                    }
                };
                let rl = rollout_loss(agent, cache, r, &text, task, tcfg, &mut tr.rng)?;
                let acc = (task == Task::Hsap && rl.decisions > 0)
                    .then(|| rl.correct as f64 / rl.decisions as f64);
                (rl.loss, acc)
            }
        };
        let forward_s = t0.elapsed().as_secs_f64();
        let Some(loss) = loss else {
            // nothing to learn from (no masked token): the draw still advanced the RNG
            continue;
        };
        let loss = poison_for_test(loss, tr.iteration)?;
        let s = tr.step(&loss, &batch)?;
        let rec = serde_json::json!({
            "task": task.name(),
            "loss": s.loss,
            format!("loss_{}", task.name()): s.loss,
            "hsap_acc": if task == Task::Hsap { acc } else { None },
            "mlm_acc": if task == Task::Mlm { acc } else { None },
            "lr": s.lr,
            "grad_norm": s.grad_norm,
            "split": r.split,
            "episode": r.episode_id,
            "forward_s": forward_s,
            "backward_s": s.backward_s,
            "optim_s": s.optim_s,
            "it_s": 1.0 / t0.elapsed().as_secs_f64().max(1e-9),
        });
        tr.log(rec.clone())?;
        if tr.iteration % pc.checkpoint_every.max(1) == 0 || tr.iteration == pc.iterations {
            tr.checkpoint(&agent.vars)?;
        }
        progress(tr.iteration, &rec);
    }
    Ok(tr)
}

/// The episodes a pretraining or fine-tuning run (or its validation) uses: `n` of the split spread
/// evenly over it (the episode at `⌊i·len/n⌋` for i < n), so that a subset covers every house of a
/// split ordered by house; 0 (or n ≥ len): all of them, in order.
pub fn take_episodes<T>(all: &[T], n: usize) -> Vec<&T> {
    if n == 0 || n >= all.len() {
        all.iter().collect()
    } else {
        (0..n).map(|i| &all[i * all.len() / n]).collect()
    }
}

/// `DIR/model.safetensors`: the weights alone (what `eval --checkpoint` and the shipped
/// checkpoint use), written atomically.
pub fn export_weights(agent: &Agent, dir: &Path) -> Result<PathBuf> {
    let p = dir.join("model.safetensors");
    agent
        .save_checkpoint(&p)
        .map_err(|e| TrainError::Invalid(e.to_string()))?;
    Ok(p)
}

#[cfg(test)]
mod tests {
    use super::{only, take_episodes};

    #[test]
    fn train_only_keeps_the_variables_under_its_prefixes_and_refuses_one_that_selects_none() {
        let var = || candle_core::Var::zeros(1, candle_core::DType::F32, &candle_core::Device::Cpu);
        let vars = || -> Vec<(String, candle_core::Var)> {
            ["booster.policy.w", "mlm.bias", "mlm.graph.0.w"]
                .iter()
                .map(|n| (n.to_string(), var().unwrap()))
                .collect()
        };
        let names = |v: Vec<(String, candle_core::Var)>| -> Vec<String> {
            v.into_iter().map(|(n, _)| n).collect()
        };
        assert_eq!(names(only(vars(), &[]).unwrap()).len(), 3);
        assert_eq!(
            names(only(vars(), &["mlm.".into()]).unwrap()),
            ["mlm.bias", "mlm.graph.0.w"]
        );
        let e = only(vars(), &["mlm.".into(), "booster.waypoint.".into()])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("train.pretrain.train_only") && e.contains("\"booster.waypoint.\""),
            "{e}"
        );
    }

    #[test]
    fn a_subset_of_episodes_spreads_over_the_split() {
        let all: Vec<usize> = (0..10).collect();
        assert_eq!(take_episodes(&all, 3), vec![&0, &3, &6]);
        assert_eq!(take_episodes(&all, 5), vec![&0, &2, &4, &6, &8]);
        assert_eq!(take_episodes(&all, 0).len(), 10);
        assert_eq!(take_episodes(&all, 99).len(), 10);
    }
}
