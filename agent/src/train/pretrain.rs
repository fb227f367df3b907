//! `stbooster pretrain` (SPEC §4): offline training on teacher-forced rollouts of train episodes
//! whose encoder features are cached on disk once ([`super::rollout`]). One iteration takes one
//! episode (drawn by the run's RNG) and one task drawn by the configured weights: MLM on its
//! instruction (with `model.mlm_context = "maps"` over the fused maps of the rollout run with the
//! masked instruction, the paper's Eq. MLM), HSAP (cross-entropy of the fused logits against the
//! teacher at every decision of the rollout) or GAHP (MSE of the GAH against the next reference
//! waypoint's bump). With `train.pretrain.batch = B` one iteration (one optimiser step) takes B
//! such draws and averages their gradients (accumulated: one rollout's graph at a time); with
//! `train.pretrain.gahp_with_hsap` every HSAP rollout adds GAHP from the same passes.
//! The waypoint predictor and the depth encoder are frozen (trained by `train-waypoints`; the
//! cached candidates and features depend on them); the RGB encoder is frozen always.

use std::path::{Path, PathBuf};
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::collective::Collective;
use super::config::TrainConfig;
use super::dropout::{feature_dropout, EnvDrop};
use super::losses;
use super::mlm::{mask_instruction, masked_word_loss, mlm_loss};
use super::node_aux::{self, AuxRecord, NodeAux, NodeAuxRun};
use super::optim::LrSchedule;
use super::rollout::{FeatureCache, Rollout, RolloutStep};
use super::state::{
    poison_for_test, select_vars, GradBatch, Result, RunSpec, Session, TrainError, Trainer,
};
use crate::model::agent::Agent;
use crate::model::booster::{DecideOptions, EncodedText, PassItem, PassOutput};
use crate::model::MlmContext;

/// The pretraining tasks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Task {
    Mlm,
    Hsap,
    Gahp,
    Contrast,
}

impl Task {
    pub fn name(self) -> &'static str {
        match self {
            Task::Mlm => "mlm",
            Task::Hsap => "hsap",
            Task::Gahp => "gahp",
            Task::Contrast => "contrast",
        }
    }
}

/// Draws a task by the configured weights (MLM, HSAP, GAHP, contrast); one draw of the RNG.
pub fn draw_task(weights: [f64; 4], rng: &mut impl Rng) -> Task {
    let total: f64 = weights.iter().sum();
    let mut x = rng.gen::<f64>() * total;
    for (w, t) in weights
        .iter()
        .zip([Task::Mlm, Task::Hsap, Task::Gahp, Task::Contrast])
    {
        if x < *w {
            return t;
        }
        x -= w;
    }
    // rounding past the end: the last task that can be drawn
    [Task::Mlm, Task::Hsap, Task::Gahp, Task::Contrast]
        .into_iter()
        .zip(weights)
        .filter(|(_, w)| *w > 0.0)
        .map(|(t, _)| t)
        .next_back()
        .unwrap_or(Task::Gahp)
}

/// The trainable variables of pretraining and fine-tuning: ST-Booster without the waypoint
/// predictor, the MLM head, the auxiliary tasks' node heads, and the text encoder when it trains.
pub fn policy_vars(agent: &Agent, train_text: bool) -> Vec<(String, candle_core::Var)> {
    // the node heads of the auxiliary tasks (present only when `model.goal_room` /
    // `model.landmark` build them) train with the layers their terms reach
    let mut inc = vec!["booster.", "mlm.", "goal_room.", "landmark."];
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
            rooms: t.rooms,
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
    /// Goal-room prediction (HSAP with [`NodeAux::goal_room`]): its mean term over the
    /// decisions (already in `loss`, weighted) and accuracy.
    pub goal_room: Option<AuxRecord>,
    /// Landmark grounding (HSAP with [`NodeAux::landmark`]): the same.
    pub landmark: Option<AuxRecord>,
    /// The room channel's view head (HSAP with [`NodeAux::rooms`]): its cross-entropy (in
    /// `bce`) and accuracy over the rollout's views.
    pub rooms: Option<AuxRecord>,
    /// GAHP from the HSAP pass (`train.pretrain.gahp_with_hsap`): its mean MSE over the
    /// decisions (already in `loss`, weighted).
    pub gahp: Option<f64>,
}

/// A rollout's per-decision terms: HSAP's (or GAHP's) and GAHP's from the HSAP pass, and the
/// teacher agreement.
#[derive(Default)]
struct Scores {
    terms: Vec<candle_core::Tensor>,
    correct: usize,
    gahp_terms: Vec<candle_core::Tensor>,
}

impl Scores {
    /// Decision `s`'s terms from its pass `out` at `pose`; the node tasks of `aux` label the
    /// graph `topo` the pass saw.
    #[allow(clippy::too_many_arguments)] // the pass, where it was taken, and the run's settings
    fn add(
        &mut self,
        agent: &Agent,
        tcfg: &TrainConfig,
        task: Task,
        out: &PassOutput,
        pose: &stbooster_sim::Pose,
        s: &RolloutStep,
        aux: Option<&mut NodeAuxRun>,
        topo: &crate::model::topo_map::TopoMap,
    ) -> Result<()> {
        match task {
            Task::Hsap => {
                if let Some((l, ok)) = losses::hsap(out, s.teacher, tcfg.expert_loss)? {
                    self.terms.push(l);
                    self.correct += ok as usize;
                }
                if let Some(a) = aux {
                    a.add(out, topo)?;
                }
                if tcfg.pretrain.gahp_with_hsap > 0.0 {
                    self.gahp_terms.push(losses::gahp(
                        &agent.model_cfg,
                        out,
                        pose,
                        s.next_reference,
                    )?);
                }
            }
            Task::Gahp => {
                self.terms
                    .push(losses::gahp(&agent.model_cfg, out, pose, s.next_reference)?)
            }
            Task::Mlm | Task::Contrast => {
                unreachable!("MLM reads the last pass; instruction contrast runs in contrast_loss")
            }
        }
        Ok(())
    }
}

/// HSAP or GAHP over one cached rollout (teacher forcing: the map grows as the teacher moved);
/// with `aux`, HSAP adds its tasks' terms at every decision.
#[allow(clippy::too_many_arguments)]
pub fn rollout_loss(
    agent: &Agent,
    cache: &FeatureCache,
    r: &Rollout,
    text: &EncodedText,
    task: Task,
    tcfg: &TrainConfig,
    aux: Option<NodeAux>,
    rng: &mut impl Rng,
) -> Result<RolloutLoss> {
    let net = &agent.net;
    let mut mem = net.memory();
    let mut scores = Scores::default();
    let mut last = None;
    // the episode ends at the last reference waypoint
    let goal = r.steps.last().map(|s| s.next_reference);
    let mut aux = aux
        .filter(|_| task == Task::Hsap)
        .zip(goal)
        .map(|(a, g)| NodeAuxRun::new(a, g, &r.instruction));
    let mut env = EnvDrop::new(tcfg.env_dropout)?;
    // `train.pretrain.batch_passes`: every step's observation first, then their views as one
    // batch, the maps step by step, and their passes as one batch; each step keeps its pose
    // and, for the node tasks' labels, the graph its pass saw
    let batched = tcfg.pretrain.batch_passes && task != Task::Mlm;
    let mut observed = vec![];
    for (k, s) in r.steps.iter().enumerate() {
        let clean = net.with_room_probs(cache.get(&r.scene_id, s.pose(), &agent.device)?)?;
        if let Some(a) = aux.as_mut() {
            a.add_views(&clean)?;
        }
        let obs = feature_dropout(&clean, tcfg.feat_dropout, rng)?;
        let obs = env.apply(obs, rng)?;
        if batched {
            observed.push(obs);
            continue;
        }
        if task == Task::Mlm && k + 1 < r.steps.len() {
            // MLM reads the last step's maps only: the earlier steps just build them
            net.remember(&mut mem, &obs, &s.candidates)?;
        } else {
            let (_, out) = net.decide_with(
                &mut mem,
                text,
                &obs,
                DecideOptions {
                    given: Some(&s.candidates),
                    ..Default::default()
                },
            )?;
            if task == Task::Mlm {
                last = Some(out);
            } else {
                scores.add(
                    agent,
                    tcfg,
                    task,
                    &out,
                    &obs.pose,
                    s,
                    aux.as_mut(),
                    &mem.topo,
                )?;
            }
        }
        if let Some(g) = s.teacher {
            mem.topo.remove_ghost(g);
        }
    }
    if batched && !observed.is_empty() {
        // the views of every step at once, then the maps step by step
        let views = net.views_batch(&observed)?;
        let mut prepared = Vec::with_capacity(observed.len());
        for (t, (obs, s)) in observed.iter().zip(&r.steps).enumerate() {
            let inp = net.step_inputs(&mut mem, obs, &views.get(t)?, &s.candidates)?;
            prepared.push((inp, obs.pose, aux.as_ref().map(|_| mem.topo.clone())));
            if let Some(g) = s.teacher {
                mem.topo.remove_ghost(g);
            }
        }
        let encoded = net.episode_text(&mut mem, text)?;
        let (inputs, seen): (Vec<_>, Vec<_>) = prepared
            .into_iter()
            .map(|(inp, pose, topo)| (inp, (pose, topo)))
            .unzip();
        let outs = net.pass_batch(
            inputs
                .into_iter()
                .map(|inp| PassItem {
                    inp,
                    text,
                    encoded: &encoded,
                })
                .collect(),
        )?;
        for ((out, (pose, topo)), s) in outs.iter().zip(&seen).zip(&r.steps) {
            let topo = topo.as_ref().unwrap_or(&mem.topo);
            scores.add(agent, tcfg, task, out, pose, s, aux.as_mut(), topo)?;
        }
    }
    let Scores {
        terms,
        correct,
        gahp_terms,
    } = scores;
    let gahp_w = tcfg.pretrain.gahp_with_hsap;
    let mut loss = losses::mean(&terms)?;
    let mut gahp = None;
    if let Some(g) = losses::mean(&gahp_terms)? {
        gahp = Some(g.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()?);
        let w = (g * gahp_w)?;
        loss = Some(match loss {
            Some(l) => (l + w)?,
            None => w,
        });
    }
    let (goal_room, landmark, rooms) = match aux {
        Some(a) => a.finish(&mut loss)?,
        None => (None, None, None),
    };
    Ok(RolloutLoss {
        loss,
        correct,
        decisions: r.steps.len(),
        last,
        goal_room,
        landmark,
        rooms,
        gahp,
    })
}

/// What an instruction-contrast rollout gave.
#[derive(Debug)]
pub struct ContrastLoss {
    /// HSAP under the rollout's own instruction plus the contrast term.
    pub loss: Option<candle_core::Tensor>,
    /// Teacher agreement under its own instruction (as HSAP's).
    pub correct: usize,
    /// Teacher agreement of the fused argmax under the other instruction.
    pub correct_other: usize,
    pub decisions: usize,
    /// `Σ_t log π(a*_t | I) − Σ_t log π(a*_t | I')`: the log-likelihood ratio of the teacher's
    /// actions under the own instruction against the other path's (> 0: told apart).
    pub ratio: f64,
}

/// Instruction contrast (`train.pretrain.contrast`; not in the paper): the teacher-forced
/// rollout decided under its own instruction `text` and under `other`, the instruction of
/// another path in the same house, on the same maps ([`crate::model::booster::StBooster::decide_each`]).
/// The policy is a model of the path given the instruction, `P(path | I) = Π_t π(a*_t | I)`;
/// with the two instructions equally likely a priori, Bayes' rule names the own one with
/// probability `σ(log P(path | I) − log P(path | I'))`, and the loss is HSAP's plus that
/// identification's cross-entropy, `−log σ(·)`. A policy that ignores the words scores
/// `ln 2` and is pushed to read them; HSAP alone never asks for more than the training path's
/// likelihood, which the start views can give without the words (docs/RESULTS.md §4).
pub fn contrast_loss(
    agent: &Agent,
    cache: &FeatureCache,
    r: &Rollout,
    text: &EncodedText,
    other: &EncodedText,
    tcfg: &TrainConfig,
    rng: &mut impl Rng,
) -> Result<ContrastLoss> {
    let net = &agent.net;
    let mut mem = net.memory();
    let mut terms = vec![];
    let (mut own, mut alt) = (vec![], vec![]);
    let (mut correct, mut correct_other) = (0, 0);
    let mut env = EnvDrop::new(tcfg.env_dropout)?;
    for s in &r.steps {
        let obs = feature_dropout(
            &net.with_room_probs(cache.get(&r.scene_id, s.pose(), &agent.device)?)?,
            tcfg.feat_dropout,
            rng,
        )?;
        let obs = env.apply(obs, rng)?;
        let outs = net.decide_each(&mut mem, &[text, other], &obs, &s.candidates)?;
        if let (Some((l, ok)), Some((l0, _)), Some((l1, ok1))) = (
            losses::hsap(&outs[0], s.teacher, tcfg.expert_loss)?,
            losses::hsap(&outs[0], s.teacher, 0.0)?,
            losses::hsap(&outs[1], s.teacher, 0.0)?,
        ) {
            terms.push(l);
            correct += ok as usize;
            correct_other += ok1 as usize;
            // −log π(a* | ·) of the fused logits, the action the policy takes
            own.push(l0);
            alt.push(l1);
        }
        if let Some(g) = s.teacher {
            mem.topo.remove_ghost(g);
        }
    }
    let (Some(hsap), false) = (losses::mean(&terms)?, own.is_empty()) else {
        return Ok(ContrastLoss {
            loss: None,
            correct,
            correct_other,
            decisions: r.steps.len(),
            ratio: 0.0,
        });
    };
    // log P(path | I) − log P(path | I') = Σ (−log π(a*|I')) − Σ (−log π(a*|I))
    let ratio = (candle_core::Tensor::stack(&alt, 0)?.sum_all()?
        - candle_core::Tensor::stack(&own, 0)?.sum_all()?)?;
    let r_v = ratio.to_scalar::<f32>()? as f64;
    // −log σ(x) = softplus(−x) = log(1 + e^{−x}), stable for either sign
    let contrast = softplus(&ratio.neg()?)?;
    Ok(ContrastLoss {
        loss: Some((hsap + contrast)?),
        correct,
        correct_other,
        decisions: r.steps.len(),
        ratio: r_v,
    })
}

/// `log(1 + eˣ)` of a scalar, stable for large |x|: `max(x, 0) + log(1 + e^{−|x|})`.
fn softplus(x: &candle_core::Tensor) -> candle_core::Result<candle_core::Tensor> {
    let pos = x.relu()?;
    let e = x.abs()?.neg()?.exp()?;
    pos + (e + 1.0)?.log()?
}

/// For each rollout, the rollouts of other paths in its house (instruction contrast draws its
/// `I'` among them): another start or goal; a house with one path falls back to every other
/// house's rollouts.
pub fn contrast_partners(rollouts: &[Rollout]) -> Vec<Vec<usize>> {
    let q = |p: [f64; 3]| p.map(|v| (v * 100.0).round() as i64);
    let keys: Vec<_> = rollouts
        .iter()
        .map(|r| {
            let (a, b) = (r.steps.first(), r.steps.last());
            (a.map(|s| q(s.position)), b.map(|s| q(s.position)))
        })
        .collect();
    rollouts
        .iter()
        .enumerate()
        .map(|(i, r)| {
            let same: Vec<usize> = (0..rollouts.len())
                .filter(|&j| rollouts[j].scene_id == r.scene_id && keys[j] != keys[i])
                .collect();
            if same.is_empty() {
                (0..rollouts.len())
                    .filter(|&j| rollouts[j].scene_id != r.scene_id)
                    .collect()
            } else {
                same
            }
        })
        .collect()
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
        rooms: crate::model::semantic::room_mentions(&r.instruction),
    };
    let rl = rollout_loss(agent, cache, r, &text, Task::Mlm, tcfg, None, rng)?;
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
    /// New or resumed, and where this session stops.
    pub session: Session,
    /// The data directory (goal-room prediction reads the houses' layouts from it).
    pub data: PathBuf,
}

/// The training loop over prepared rollouts; `progress(iteration)` after each iteration.
/// Returns the trainer at the end (its checkpoint written).
pub fn pretrain(
    agent: &Agent,
    tcfg: &TrainConfig,
    cache: &FeatureCache,
    rollouts: &[Rollout],
    run: &PretrainRun,
    comm: &dyn Collective,
    mut progress: impl FnMut(u64, &serde_json::Value),
) -> Result<Trainer> {
    let pc = &tcfg.pretrain;
    tcfg.check().map_err(TrainError::Invalid)?;
    if comm.size() > 1 && !pc.rollout_streams {
        return Err(TrainError::Invalid(format!(
            "{} ranks share each step: that needs train.pretrain.rollout_streams = true (each rollout its own seeded streams, so a rank can draw its slots alone)",
            comm.size()
        )));
    }
    if !pc.train_text && pc.mlm > 0.0 && agent.model_cfg.mlm_context == MlmContext::Text {
        return Err(TrainError::Invalid(
            "train.pretrain.mlm > 0 needs train.pretrain.train_text = true with model.mlm_context = \"text\" (MLM then trains the text encoder alone); or set model.mlm_context = \"maps\"".into(),
        ));
    }
    let weights = [pc.mlm, pc.hsap, pc.gahp, pc.contrast];
    if weights.iter().sum::<f64>() <= 0.0 || weights.iter().any(|w| !(*w >= 0.0 && w.is_finite())) {
        return Err(TrainError::Invalid(format!(
            "train.pretrain: task weights mlm = {}, hsap = {}, gahp = {}, contrast = {} must be ≥ 0 and not all 0",
            pc.mlm, pc.hsap, pc.gahp, pc.contrast
        )));
    }
    if rollouts.is_empty() {
        return Err(TrainError::Invalid(
            "pretrain: no rollouts to train on".into(),
        ));
    }
    // refused before the run directory is opened
    node_aux::check_heads(agent, "pretrain", pc.goal_room, pc.landmark)?;
    node_aux::check_room_channel(agent, pc)?;
    let cfg_json = agent.config_json();
    let mut tr = Trainer::open(
        RunSpec {
            stage: "pretrain",
            dir: &run.dir,
            session: run.session,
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
    )?
    .with_ema(tcfg.ema_decay)?;
    let partners = if pc.contrast > 0.0 {
        let p = contrast_partners(rollouts);
        if let Some(i) = p.iter().position(|p| p.is_empty()) {
            return Err(TrainError::Invalid(format!(
                "train.pretrain.contrast = {} needs another path to compare each rollout with, and {} episode {} has none (the {} rollouts hold one path): use more episodes or contrast = 0",
                pc.contrast, rollouts[i].split, rollouts[i].episode_id, rollouts.len()
            )));
        }
        p
    } else {
        vec![]
    };
    let mut houses = Default::default();
    let fit_head = pc.semantic_rooms_fit > 0 && tr.iteration == 0;
    if pc.goal_room > 0.0 || pc.landmark > 0.0 || pc.semantic_rooms > 0.0 || fit_head {
        node_aux::load_houses(
            &mut houses,
            &run.data,
            rollouts.iter().map(|r| r.scene_id.as_str()),
        )?;
    }
    if fit_head {
        let t = Instant::now();
        let rep = super::room_head::fit_room_head(
            agent,
            cache,
            rollouts,
            &houses,
            pc.semantic_rooms_fit,
        )?;
        tracing::info!(
            "room head fitted on {} views of {} panoramas in {:.0} s: accuracy {:.1}%, cross-entropy {:.3}",
            rep.views,
            rep.panoramas,
            t.elapsed().as_secs_f64(),
            100.0 * rep.accuracy,
            rep.cross_entropy
        );
        let json = serde_json::to_vec_pretty(&rep)
            .map_err(|e| TrainError::Invalid(format!("room head report: {e}")))?;
        if tr.writes() {
            stbooster_scenes::atomic::write_atomic(&run.dir.join("room_head.json"), &json)
                .map_err(|e| TrainError::Invalid(e.to_string()))?;
        }
    }
    let aux_of = |r: &Rollout| -> Option<NodeAux> {
        NodeAux::of(
            agent,
            houses.get(&r.scene_id)?,
            pc.goal_room,
            pc.landmark,
            pc.semantic_rooms,
        )
    };
    let mut texts: std::collections::HashMap<String, EncodedText> = Default::default();
    // a frozen text encoder gives the same tokens every time: encode each once
    let mut text_of = |instruction: &str| -> Result<EncodedText> {
        if let Some(t) = texts.get(instruction) {
            return Ok(t.clone());
        }
        let t = encode_text(agent, instruction, pc.train_text)?;
        if !pc.train_text {
            texts.insert(instruction.to_string(), t.clone());
        }
        Ok(t)
    };
    // a step retried because none of its rollouts had anything to learn from (no masked
    // token): with per-rollout streams the retry must draw anew
    let mut retry = 0u64;
    while tr.running(pc.iterations) {
        let t0 = Instant::now();
        // the transformer layers' dropout, for this step's passes only: one seeded stream over
        // its B rollouts, or with `rollout_streams` one per rollout
        let step_seed = tr.dropout_seed();
        let dropout = (!pc.rollout_streams).then(|| agent.net.dropout().train(step_seed));
        let mut gb = GradBatch::default();
        let mut items: Vec<Item> = Vec::with_capacity(pc.batch);
        let mut forward_s = 0.0;
        for slot in 0..pc.batch {
            let tf = Instant::now();
            // the run's one stream, taken for this rollout and put back after it, or the
            // rollout's own
            let mut rng = if pc.rollout_streams {
                ChaCha8Rng::seed_from_u64(slot_seed(step_seed, slot, retry, 0))
            } else {
                tr.rng.clone()
            };
            let _slot_dropout = pc.rollout_streams.then(|| {
                agent
                    .net
                    .dropout()
                    .train(slot_seed(step_seed, slot, retry, 1))
            });
            let k = rng.gen_range(0..rollouts.len());
            let task = draw_task(weights, &mut rng);
            let r = &rollouts[k];
            let batch = format!("{} episode {} ({})", r.split, r.episode_id, task.name());
            let mut item = Item {
                task,
                split: r.split.clone(),
                episode: r.episode_id.clone(),
                loss: None,
                acc: None,
                ratio: None,
                goal_room: None,
                landmark: None,
                rooms: None,
                gahp: None,
            };
            if !comm.owns(slot) {
                // another rank's rollout: its numbers come with the sums below
                items.push(item);
                continue;
            }
            let loss = match task {
                Task::Mlm => {
                    let l = match agent.model_cfg.mlm_context {
                        MlmContext::Text => mlm_loss(agent, &r.instruction, &mut rng)?,
                        MlmContext::Maps => {
                            mlm_maps_loss(agent, cache, r, tcfg, pc.train_text, &mut rng)?
                        }
                    };
                    l.map(|(l, a)| {
                        item.acc = Some(a);
                        l
                    })
                }
                Task::Contrast => {
                    let p = &partners[k];
                    let other = &rollouts[p[rng.gen_range(0..p.len())]];
                    let (text, alt) = (text_of(&r.instruction)?, text_of(&other.instruction)?);
                    let c = contrast_loss(agent, cache, r, &text, &alt, tcfg, &mut rng)?;
                    if c.loss.is_some() {
                        item.ratio = Some(c.ratio);
                    }
                    item.acc = (c.decisions > 0).then(|| c.correct as f64 / c.decisions as f64);
                    c.loss
                }
                _ => {
                    let text = text_of(&r.instruction)?;
                    let rl = rollout_loss(agent, cache, r, &text, task, tcfg, aux_of(r), &mut rng)?;
                    item.acc = (task == Task::Hsap && rl.decisions > 0)
                        .then(|| rl.correct as f64 / rl.decisions as f64);
                    item.goal_room = rl.goal_room;
                    item.landmark = rl.landmark;
                    item.rooms = rl.rooms;
                    item.gahp = rl.gahp;
                    rl.loss
                }
            };
            if !pc.rollout_streams {
                tr.rng = rng;
            }
            forward_s += tf.elapsed().as_secs_f64();
            if let Some(loss) = loss {
                // nothing to learn from (no masked token) adds nothing: the draw still
                // advanced the RNG
                let loss = poison_for_test(loss, tr.iteration)?;
                item.loss = Some(gb.add(&tr, &loss, 1.0 / pc.batch as f64, &batch)?);
            }
            items.push(item);
        }
        drop(dropout);
        if comm.size() > 1 {
            share_step(comm, &tr, &mut gb, &mut items)?;
        }
        if gb.len == 0 {
            retry += 1;
            continue;
        }
        retry = 0;
        let what = if pc.batch == 1 {
            let i = &items[0];
            format!("{} episode {} ({})", i.split, i.episode, i.task.name())
        } else {
            format!("a batch of {} rollouts", pc.batch)
        };
        let s = tr.apply(gb, &what)?;
        let rec = step_record(&items, &s, forward_s, t0);
        tr.log(rec.clone())?;
        if tr.checkpoint_due(pc.checkpoint_every, pc.iterations) {
            tr.checkpoint(&agent.vars)?;
        }
        progress(tr.iteration, &rec);
    }
    Ok(tr)
}

/// The seed of stream `which` (0: the rollout's draws, 1: its transformer dropout) of slot
/// `slot` of the step whose dropout seed is `step_seed`, on its `retry`-th attempt
/// ([`super::config::PretrainConfig::rollout_streams`]): SplitMix64 over the words.
pub(crate) fn slot_seed(step_seed: u64, slot: usize, retry: u64, which: u64) -> u64 {
    let mut z = step_seed;
    for w in [slot as u64, retry, which] {
        z = z
            .wrapping_add(w)
            .wrapping_add(0x9e37_79b9_7f4a_7c15)
            .wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^= z >> 31;
    }
    z
}

/// Numbers per slot in [`share_step`]'s sum: four optional values (present, value) and three
/// optional node-task records (present, bce, correct, labelled).
const SLOT_NUMBERS: usize = 4 * 2 + 3 * 4;

/// Sums a data-parallel step over the ranks: the gradients, the batch's loss and count
/// ([`GradBatch::sum_over`]), and each slot's logged numbers from the rank that rolled it out.
/// Every rank then holds what one process rolling out the whole batch would, up to the order
/// of the gradients' sums.
fn share_step(
    comm: &dyn Collective,
    tr: &Trainer,
    gb: &mut GradBatch,
    items: &mut [Item],
) -> Result<()> {
    super::collective::die_for_test(comm.rank(), tr.iteration);
    gb.sum_over(comm, &tr.vars)?;
    // the slots' numbers
    let mut nums = vec![0.0f64; items.len() * SLOT_NUMBERS];
    for (b, it) in items.iter().enumerate() {
        if !comm.owns(b) {
            continue;
        }
        let o = &mut nums[b * SLOT_NUMBERS..(b + 1) * SLOT_NUMBERS];
        for (j, v) in [it.loss, it.acc, it.ratio, it.gahp].iter().enumerate() {
            if let Some(v) = v {
                o[2 * j] = 1.0;
                o[2 * j + 1] = *v;
            }
        }
        for (j, a) in [it.goal_room, it.landmark, it.rooms]
            .into_iter()
            .enumerate()
        {
            o[8 + 4 * j..12 + 4 * j].copy_from_slice(&AuxRecord::to_numbers(a));
        }
    }
    comm.sum_f64(&mut nums);
    for (b, it) in items.iter_mut().enumerate() {
        let o = &nums[b * SLOT_NUMBERS..(b + 1) * SLOT_NUMBERS];
        let opt = |j: usize| (o[2 * j] > 0.0).then_some(o[2 * j + 1]);
        (it.loss, it.acc, it.ratio, it.gahp) = (opt(0), opt(1), opt(2), opt(3));
        let aux = |j: usize| AuxRecord::from_numbers(&o[8 + 4 * j..12 + 4 * j]);
        (it.goal_room, it.landmark, it.rooms) = (aux(0), aux(1), aux(2));
    }
    Ok(())
}

/// One rollout of an optimiser step's batch, as logged.
struct Item {
    task: Task,
    split: String,
    episode: String,
    /// `None`: nothing to learn from (no masked token).
    loss: Option<f64>,
    acc: Option<f64>,
    ratio: Option<f64>,
    goal_room: Option<AuxRecord>,
    landmark: Option<AuxRecord>,
    rooms: Option<AuxRecord>,
    gahp: Option<f64>,
}

/// The mean of the values present, `None` when there is none.
fn mean_of(v: impl Iterator<Item = Option<f64>>) -> Option<f64> {
    let v: Vec<f64> = v.flatten().collect();
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

/// `train.jsonl`'s record of one optimiser step: with one rollout per step its task's fields as
/// they always were; with a batch, each field's mean over the rollouts that have it, the tasks'
/// counts and each task's mean loss.
fn step_record(
    items: &[Item],
    s: &super::state::StepStats,
    forward_s: f64,
    t0: Instant,
) -> serde_json::Value {
    let hsap = |i: &&Item| matches!(i.task, Task::Hsap | Task::Contrast);
    let acc = mean_of(items.iter().filter(hsap).map(|i| i.acc));
    let mlm_acc = mean_of(items.iter().filter(|i| i.task == Task::Mlm).map(|i| i.acc));
    let ratio = mean_of(items.iter().map(|i| i.ratio));
    let contrast_acc = mean_of(
        items
            .iter()
            .map(|i| i.ratio.map(|x| if x > 0.0 { 1.0 } else { 0.0 })),
    );
    let gr = |f: fn(&AuxRecord) -> f64, pick: fn(&Item) -> Option<AuxRecord>| {
        mean_of(items.iter().map(|i| pick(i).map(|a| f(&a))))
    };
    let mut rec = serde_json::json!({
        "task": if items.len() == 1 { items[0].task.name() } else { "batch" },
        "loss": s.loss,
        "hsap_acc": acc,
        "contrast_ratio": ratio,
        "contrast_acc": contrast_acc,
        "mlm_acc": mlm_acc,
        "goal_room_bce": gr(|a| a.bce, |i| i.goal_room),
        "goal_room_acc": gr(|a| a.accuracy(), |i| i.goal_room),
        "landmark_bce": gr(|a| a.bce, |i| i.landmark),
        "landmark_acc": gr(|a| a.accuracy(), |i| i.landmark),
        "lr": s.lr,
        "grad_norm": s.grad_norm,
        "split": items[0].split,
        "episode": items[0].episode,
        "forward_s": forward_s,
        "backward_s": s.backward_s,
        "optim_s": s.optim_s,
        "it_s": 1.0 / t0.elapsed().as_secs_f64().max(1e-9),
    });
    if let Some(o) = rec.as_object_mut() {
        if items.len() == 1 {
            o.insert(format!("loss_{}", items[0].task.name()), s.loss.into());
        } else {
            o.insert("batch".into(), items.len().into());
            for t in [Task::Mlm, Task::Hsap, Task::Gahp, Task::Contrast] {
                let n = items.iter().filter(|i| i.task == t).count();
                if n > 0 {
                    o.insert(format!("n_{}", t.name()), n.into());
                    let l = mean_of(items.iter().filter(|i| i.task == t).map(|i| i.loss));
                    o.insert(format!("loss_{}", t.name()), l.into());
                }
            }
        }
        if let Some(g) = mean_of(items.iter().map(|i| i.gahp)) {
            o.insert("gahp_with_hsap".into(), g.into());
        }
        // the room channel's head (only in runs that train it, so other logs read as before)
        if let Some(ce) = gr(|a| a.bce, |i| i.rooms) {
            o.insert("room_ce".into(), ce.into());
            o.insert("room_acc".into(), gr(|a| a.accuracy(), |i| i.rooms).into());
        }
    }
    rec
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
    use super::{contrast_partners, draw_task, only, softplus, take_episodes, Task};
    use crate::train::rollout::{Rollout, RolloutStep};
    use rand::SeedableRng;

    fn rollout(scene: &str, start: f64, goal: f64) -> Rollout {
        let step = |x: f64| RolloutStep {
            position: [x, 0.0, 0.0],
            heading: 0.0,
            candidates: vec![],
            teacher: None,
            next_reference: [x, 0.0, 0.0],
        };
        Rollout {
            split: "train".into(),
            episode_id: format!("{scene}-{start}-{goal}"),
            scene_id: scene.into(),
            instruction: String::new(),
            steps: vec![step(start), step(goal)],
        }
    }

    #[test]
    fn contrast_partners_are_other_paths_of_the_same_house() {
        // 0 and 1: one path, two phrasings; 2: same start, another goal; 3: another house
        let rs = [
            rollout("a", 0.0, 5.0),
            rollout("a", 0.0, 5.0),
            rollout("a", 0.0, 7.0),
            rollout("b", 1.0, 2.0),
        ];
        let p = contrast_partners(&rs);
        assert_eq!(p[0], vec![2]);
        assert_eq!(p[1], vec![2]);
        assert_eq!(p[2], vec![0, 1]);
        // a house with one path: the other houses' rollouts
        assert_eq!(p[3], vec![0, 1, 2]);
    }

    #[test]
    fn a_zero_contrast_weight_draws_the_tasks_as_before_and_softplus_is_stable() {
        let mut a = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut b = a.clone();
        for _ in 0..200 {
            let t = draw_task([0.0, 1.0, 0.5, 0.0], &mut a);
            let x = rand::Rng::gen::<f64>(&mut b) * 1.5;
            assert_eq!(t, if x < 1.0 { Task::Hsap } else { Task::Gahp });
        }
        assert!((0..50).all(|_| draw_task([0.0, 0.0, 0.0, 2.0], &mut a) == Task::Contrast));
        let sp = |x: f32| {
            softplus(&candle_core::Tensor::new(x, &candle_core::Device::Cpu).unwrap())
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        };
        assert!((sp(0.0) - 2f32.ln()).abs() < 1e-6);
        assert!((sp(200.0) - 200.0).abs() < 1e-3);
        assert!(sp(-200.0) >= 0.0 && sp(-200.0) < 1e-30);
    }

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
