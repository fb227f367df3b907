//! `stbooster finetune` (SPEC §4): online in the simulator. One iteration is one train episode:
//! at every decision HSAP against the teacher (computed on the live map with the simulator's
//! geodesics), and the action executed is the teacher's with probability
//! r = 0.75^(⌊it / interval⌋ + 1), otherwise the policy's own action by the rule evaluation
//! uses (`train.finetune.student = "decide"`, the default) or a sample of its fused distribution
//! (`"sample"`, the rule before) (teacher forcing → student forcing). The HSAP label at the
//! decision cap is the teacher's choice, not STOP (the agent is made to stop there anyway). The GAH's stage runs during fine-tuning only when
//! `model.gah_use = "also_finetune"`. Every `val_every` iterations the eval loop runs on
//! `val_episodes` of `train.finetune.val_split` (val_select: unseen houses no result reports);
//! the best SR's weights go to `DIR/best.safetensors`. With `train.finetune.batch = B` one
//! iteration (one optimiser step) runs B episodes and averages their gradients. With
//! `train.finetune.goal_room` / `landmark`, the node-labelling tasks ([`super::node_aux`]) add
//! their terms at every decision, as in pretraining.

use std::time::Instant;

use candle_core::D;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use stbooster_scenes::episodes::Episode;
use stbooster_simbridge::{Panorama, Simulator};

use super::collective::Collective;
use super::config::{StudentAction, TrainConfig};
use super::dropout::{feature_dropout, EnvDrop};
use super::losses;
use super::node_aux::{self, AuxRecord, NodeAux, NodeAuxRun};
use super::optim::{teacher_ratio, LrSchedule};
use super::pretrain::{encode_text, policy_vars, slot_seed};
use super::state::{poison_for_test, GradBatch, Result, RunSpec, Session, TrainError, Trainer};
use crate::episode::{
    drive, teacher_choice, CandidateSource, DecisionPoint, EpisodeError, Limits, Navigator,
    ViewpointGraphs,
};
use crate::eval::record::Summary;
use crate::eval::run::{EvalConfig, Runner};
use crate::model::agent::Agent;
use crate::model::booster::{
    Choice, DecideOptions, EncodedText, GahMode, GahUse, Memory, Observation,
};
use crate::model::nn::softmax;
use crate::model::topo_map::{NodeId, TopoMap, STOP};

/// Validation episodes with their dense references.
pub struct Validation<'a> {
    pub runner: Runner<'a>,
    pub episodes: Vec<(&'a Episode, Vec<[f64; 3]>)>,
    /// The split's name (`train.finetune.val_split`).
    pub split: String,
}

impl Validation<'_> {
    pub fn run(&mut self) -> Summary {
        let recs: Vec<_> = self
            .episodes
            .iter()
            .map(|(ep, r)| self.runner.run_episode(ep, r))
            .collect();
        Summary::of(&self.split, "stbooster", &recs)
    }
}

/// Frozen encoder outputs cut from the graph, so that backward does not walk the depth encoder.
fn detached(mut o: Observation) -> Observation {
    o.depth = o.depth.detach();
    o.rgb_global = o.rgb_global.detach();
    o
}

/// What one online episode gave.
#[derive(Default)]
struct EpisodeOut {
    loss: Option<candle_core::Tensor>,
    correct: usize,
    decisions: usize,
    success: bool,
    sim_s: f64,
    encode_s: f64,
    goal_room: Option<AuxRecord>,
    landmark: Option<AuxRecord>,
}

/// The student in fine-tuning: the model's memory, HSAP against the teacher on the live map at
/// every decision, and the executed action the teacher's with probability `ratio`, else a sample
/// of the policy's fused distribution.
struct Student<'r> {
    agent: &'r Agent,
    mem: Memory,
    text: EncodedText,
    pano: &'r mut Panorama,
    ep: &'r Episode,
    goal: [f64; 3],
    ecfg: &'r EvalConfig,
    tcfg: &'r TrainConfig,
    ratio: f64,
    rng: &'r mut rand_chacha::ChaCha8Rng,
    /// The episode's environmental dropout (`train.env_dropout`).
    env: EnvDrop,
    graphs: &'r mut ViewpointGraphs,
    aux: Option<NodeAuxRun<'r>>,
    /// The GAH in fine-tuning's decisions (`model.gah_use = "also_finetune"`: fused).
    gah: GahMode,
    terms: Vec<candle_core::Tensor>,
    correct: usize,
    sim_s: f64,
    encode_s: f64,
    /// When the last walk began.
    walk_start: Instant,
}

impl Navigator for Student<'_> {
    fn decide(
        &mut self,
        sim: &mut dyn Simulator,
        at: &DecisionPoint,
    ) -> std::result::Result<Option<NodeId>, EpisodeError> {
        let t = Instant::now();
        let pose = at.pose;
        sim.panorama(self.pano)?;
        self.sim_s += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let obs = self
            .agent
            .net
            .with_room_probs(detached(self.agent.observe(self.pano, pose)?))?;
        let obs = feature_dropout(&obs, self.tcfg.feat_dropout, self.rng)?;
        let obs = self.env.apply(obs, self.rng)?;
        self.encode_s += t.elapsed().as_secs_f64();
        let given = match self.ecfg.candidates {
            CandidateSource::Predictor => None,
            CandidateSource::Oracle => Some(self.graphs.oracle(
                &self.ep.scene_id,
                &pose,
                &self.agent.model_cfg.waypoint,
            )?),
        };
        let (decision, out) = self.agent.net.decide_with(
            &mut self.mem,
            &self.text,
            &obs,
            DecideOptions {
                gah: self.gah,
                given: given.as_deref(),
                ..Default::default()
            },
        )?;
        let t = Instant::now();
        // the label at the decision cap too (DUET): the driver makes the agent stop there anyway
        let teacher = teacher_choice(
            sim,
            &self.mem.topo,
            pose.position,
            self.goal,
            self.ecfg.teacher_stop_m,
        )?;
        self.sim_s += t.elapsed().as_secs_f64();
        if let Some(a) = self.aux.as_mut() {
            a.add(&out, &self.mem.topo).map_err(EpisodeError::other)?;
        }
        if let Some((l, ok)) = losses::hsap(&out, teacher, self.tcfg.expert_loss)? {
            self.terms.push(l);
            self.correct += ok as usize;
        }
        // the executed action: the teacher's with probability r, else a sample of the policy
        let executed = if at.last {
            None
        } else if self.rng.gen_bool(self.ratio.clamp(0.0, 1.0)) {
            teacher
        } else if self.tcfg.finetune.student == StudentAction::Decide {
            // the rule evaluation acts by, so that student forcing visits its states
            match decision.choice {
                Choice::Ghost { node, .. } => Some(node),
                Choice::Stop => None,
            }
        } else {
            let p: Vec<f32> = softmax(&out.logits.fused.detach(), D::Minus1)?.to_vec1()?;
            let mut x: f32 = self.rng.gen();
            let mut k = p.len() - 1;
            for (i, v) in p.iter().enumerate() {
                if x < *v {
                    k = i;
                    break;
                }
                x -= v;
            }
            match out.tokens[k] {
                STOP => None,
                id => Some(id).filter(|&id| {
                    self.mem
                        .topo
                        .node(id)
                        .is_some_and(|n| n.kind == crate::model::topo_map::NodeKind::Ghost)
                }),
            }
        };
        self.walk_start = Instant::now();
        Ok(executed)
    }

    fn map(&mut self) -> &mut TopoMap {
        &mut self.mem.topo
    }

    fn walked(&mut self, _ex: &crate::control::Executed) {
        self.sim_s += self.walk_start.elapsed().as_secs_f64();
    }
}

#[allow(clippy::too_many_arguments)] // the episode, the machinery and the schedule's state
fn run_episode(
    agent: &Agent,
    sim: &mut dyn Simulator,
    pano: &mut Panorama,
    ep: &Episode,
    ecfg: &EvalConfig,
    tcfg: &TrainConfig,
    ratio: f64,
    rng: &mut rand_chacha::ChaCha8Rng,
    graphs: &mut ViewpointGraphs,
    aux: Option<NodeAux>,
) -> std::result::Result<EpisodeOut, EpisodeError> {
    let goal = ep.goals.first().ok_or("the episode has no goal")?.position;
    let aux = aux.map(|a| NodeAuxRun::new(a, goal, &ep.instruction.instruction_text));
    let t = Instant::now();
    sim.reset(ep)?;
    let sim_s = t.elapsed().as_secs_f64();
    let text = encode_text(
        agent,
        &ep.instruction.instruction_text,
        tcfg.finetune.train_text,
    )
    .map_err(EpisodeError::other)?;
    let mut nav = Student {
        agent,
        mem: agent.net.memory(),
        text,
        pano,
        ep,
        goal,
        ecfg,
        tcfg,
        ratio,
        rng,
        env: EnvDrop::new(tcfg.env_dropout)?,
        graphs,
        aux,
        gah: if agent.model_cfg.gah_use == GahUse::AlsoFinetune {
            GahMode::Fused
        } else {
            GahMode::Off
        },
        terms: vec![],
        correct: 0,
        sim_s,
        encode_s: 0.0,
        walk_start: Instant::now(),
    };
    let limits = Limits {
        max_decisions: ecfg.max_decisions,
        max_actions: ecfg.max_actions,
        stop_when_spent: false,
    };
    let outcome = drive(sim, &mut nav, limits)?;
    let t = Instant::now();
    let end = sim.pose()?.position;
    let success = outcome.stopped && sim.geodesic_distance(end, goal)? < 3.0;
    let sim_s = nav.sim_s + t.elapsed().as_secs_f64();
    let mut loss = losses::mean(&nav.terms)?;
    let (goal_room, landmark, _) = match nav.aux {
        Some(a) => a.finish(&mut loss).map_err(EpisodeError::other)?,
        None => (None, None, None),
    };
    Ok(EpisodeOut {
        loss,
        correct: nav.correct,
        decisions: outcome.decisions,
        success,
        sim_s,
        encode_s: nav.encode_s,
        goal_room,
        landmark,
    })
}

/// Where a fine-tuning run lives and reads its scenes.
pub struct FinetuneRun {
    /// The run directory.
    pub dir: std::path::PathBuf,
    /// New or resumed, and where this session stops.
    pub session: Session,
    /// The data directory (scenes, viewpoint graphs, house layouts).
    pub data: std::path::PathBuf,
}

/// Numbers per episode in [`share_episodes`]'s sum: correct, decisions, success, and two
/// optional node-task records (present, bce, correct, labelled). The timings stay each rank's
/// own (the log's are rank 0's).
const EPISODE_NUMBERS: usize = 3 + 2 * 4;

/// Sums a data-parallel step over the ranks: the gradients, loss and count
/// ([`GradBatch::sum_over`]), and each episode's logged numbers from the rank that ran it.
fn share_episodes(
    comm: &dyn Collective,
    tr: &Trainer,
    gb: &mut GradBatch,
    outs: &mut [EpisodeOut],
) -> Result<()> {
    super::collective::die_for_test(comm.rank(), tr.iteration);
    gb.sum_over(comm, &tr.vars)?;
    let mut nums = vec![0.0f64; outs.len() * EPISODE_NUMBERS];
    for (b, o) in outs.iter().enumerate() {
        if !comm.owns(b) {
            continue;
        }
        let n = &mut nums[b * EPISODE_NUMBERS..(b + 1) * EPISODE_NUMBERS];
        n[..3].copy_from_slice(&[o.correct as f64, o.decisions as f64, o.success as u8 as f64]);
        for (j, a) in [o.goal_room, o.landmark].into_iter().enumerate() {
            n[3 + 4 * j..7 + 4 * j].copy_from_slice(&AuxRecord::to_numbers(a));
        }
    }
    comm.sum_f64(&mut nums);
    for (b, o) in outs.iter_mut().enumerate() {
        let n = &nums[b * EPISODE_NUMBERS..(b + 1) * EPISODE_NUMBERS];
        (o.correct, o.decisions, o.success) = (n[0] as usize, n[1] as usize, n[2] > 0.0);
        let aux = |j: usize| AuxRecord::from_numbers(&n[3 + 4 * j..7 + 4 * j]);
        (o.goal_room, o.landmark) = (aux(0), aux(1));
    }
    Ok(())
}

/// The online fine-tuning loop; returns the trainer (its checkpoint written).
#[allow(clippy::too_many_arguments)] // the run's parts
pub fn finetune(
    agent: &Agent,
    tcfg: &TrainConfig,
    ecfg: &EvalConfig,
    sim: &mut dyn Simulator,
    episodes: &[&Episode],
    run: &FinetuneRun,
    mut val: Option<Validation>,
    comm: &dyn Collective,
    mut progress: impl FnMut(u64, &serde_json::Value),
) -> Result<Trainer> {
    let fc = &tcfg.finetune;
    tcfg.check().map_err(TrainError::Invalid)?;
    if comm.size() > 1 && !fc.rollout_streams {
        return Err(TrainError::Invalid(format!(
            "{} ranks share each step: that needs train.finetune.rollout_streams = true (each episode its own seeded streams, so a rank can draw its slots alone)",
            comm.size()
        )));
    }
    if episodes.is_empty() {
        return Err(TrainError::Invalid("finetune: no train episodes".into()));
    }
    // refused before the run directory is opened
    node_aux::check_heads(agent, "finetune", fc.goal_room, fc.landmark)?;
    let cfg_json = agent.config_json();
    let mut tr = Trainer::open(
        RunSpec {
            stage: "finetune",
            dir: &run.dir,
            session: run.session,
            schedule: LrSchedule {
                peak: fc.lr,
                warmup: fc.warmup,
                total: fc.iterations,
                floor: 0.1,
            },
            clip: tcfg.clip_norm,
            weight_decay: tcfg.weight_decay,
            seed: fc.seed,
            config_json: &cfg_json,
        },
        &agent.vars,
        policy_vars(agent, fc.train_text),
    )?
    .with_ema(tcfg.ema_decay)?;
    let mut pano = Panorama::new(sim.config());
    let data = run.data.as_path();
    let mut graphs = ViewpointGraphs::new(data);
    let mut houses = std::collections::HashMap::new();
    // a step retried because none of its episodes had a loss: with per-episode streams the
    // retry must draw anew
    let mut retry = 0u64;
    while tr.running(fc.iterations) {
        let t0 = Instant::now();
        let ratio = teacher_ratio(tr.iteration, fc.teacher_interval);
        // the transformer layers' dropout, for this step's episodes only (not its validation):
        // one stream over the step, or with `rollout_streams` one per episode
        let step_seed = tr.dropout_seed();
        let dropout = (!fc.rollout_streams).then(|| agent.net.dropout().train(step_seed));
        let mut gb = GradBatch::default();
        let mut outs = Vec::with_capacity(fc.batch);
        let mut names = Vec::with_capacity(fc.batch);
        for slot in 0..fc.batch {
            // the run's one stream, taken for this episode and put back after it, or its own
            let mut rng = if fc.rollout_streams {
                ChaCha8Rng::seed_from_u64(slot_seed(step_seed, slot, retry, 0))
            } else {
                tr.rng.clone()
            };
            let _slot_dropout = fc.rollout_streams.then(|| {
                agent
                    .net
                    .dropout()
                    .train(slot_seed(step_seed, slot, retry, 1))
            });
            let ep = episodes[rng.gen_range(0..episodes.len())];
            let batch = format!("episode {} ({})", ep.episode_id, ep.scene_id);
            if !comm.owns(slot) {
                // another rank's episode: its numbers come with the sums below
                names.push((ep.episode_id.to_string(), batch));
                outs.push(EpisodeOut::default());
                continue;
            }
            if fc.goal_room > 0.0 || fc.landmark > 0.0 {
                node_aux::load_houses(&mut houses, data, [ep.scene_id.as_str()])?;
            }
            let aux = houses
                .get(&ep.scene_id)
                .and_then(|h| NodeAux::of(agent, h, fc.goal_room, fc.landmark, 0.0));
            let mut out = run_episode(
                agent,
                sim,
                &mut pano,
                ep,
                ecfg,
                tcfg,
                ratio,
                &mut rng,
                &mut graphs,
                aux,
            )
            .map_err(|e| TrainError::Invalid(format!("{batch}: {e}")))?;
            if !fc.rollout_streams {
                tr.rng = rng;
            }
            if let Some(loss) = out.loss.take() {
                let loss = poison_for_test(loss, tr.iteration)?;
                gb.add(&tr, &loss, 1.0 / fc.batch as f64, &batch)?;
            }
            names.push((ep.episode_id.to_string(), batch));
            outs.push(out);
        }
        drop(dropout);
        if comm.size() > 1 {
            share_episodes(comm, &tr, &mut gb, &mut outs)?;
        }
        if gb.len == 0 {
            retry += 1;
            continue;
        }
        retry = 0;
        let what = if fc.batch == 1 {
            names[0].1.clone()
        } else {
            format!("a batch of {} episodes", fc.batch)
        };
        let (sim_s, encode_s) = (
            outs.iter().map(|o| o.sim_s).sum::<f64>(),
            outs.iter().map(|o| o.encode_s).sum::<f64>(),
        );
        let forward_s = t0.elapsed().as_secs_f64() - sim_s - encode_s - gb.backward_s;
        let s = tr.apply(gb, &what)?;
        let n = outs.len() as f64;
        let mean = |f: &dyn Fn(&EpisodeOut) -> Option<f64>| -> Option<f64> {
            let v: Vec<f64> = outs.iter().filter_map(f).collect();
            (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
        };
        let mut rec = serde_json::json!({
            "loss": s.loss, "loss_hsap": s.loss,
            "hsap_acc": outs.iter().map(|o| o.correct as f64 / o.decisions.max(1) as f64).sum::<f64>() / n,
            "teacher_ratio": ratio,
            "episode_success": outs.iter().map(|o| o.success as u8 as f64).sum::<f64>() / n,
            "decisions": if outs.len() == 1 { serde_json::json!(outs[0].decisions) } else { serde_json::json!(outs.iter().map(|o| o.decisions).sum::<usize>() as f64 / n) },
            "lr": s.lr, "grad_norm": s.grad_norm,
            "episode": names[0].0,
            "sim_s": sim_s, "encode_s": encode_s, "forward_s": forward_s,
            "backward_s": s.backward_s, "optim_s": s.optim_s,
            "it_s": 1.0 / t0.elapsed().as_secs_f64().max(1e-9),
            "goal_room_bce": mean(&|o| o.goal_room.map(|g| g.bce)),
            "goal_room_acc": mean(&|o| o.goal_room.map(|g| g.accuracy())),
            "landmark_bce": mean(&|o| o.landmark.map(|g| g.bce)),
            "landmark_acc": mean(&|o| o.landmark.map(|g| g.accuracy())),
        });
        if let (true, Some(o)) = (fc.batch > 1, rec.as_object_mut()) {
            o.insert("batch".into(), fc.batch.into());
        }
        // rank 0 alone validates (it writes `best.safetensors`); the others wait in the next sum
        let validate = tr.writes()
            && fc.val_every > 0
            && (tr.iteration % fc.val_every == 0 || tr.iteration == fc.iterations);
        if let (true, Some(v)) = (validate, val.as_mut()) {
            let sm = v.run();
            let best = tr
                .extra
                .get("best_SR")
                .and_then(|b| b.as_f64())
                .unwrap_or(-1.0);
            if sm.mean.SR > best {
                agent
                    .save_checkpoint(&tr.dir.join("best.safetensors"))
                    .map_err(|e| TrainError::Invalid(e.to_string()))?;
                tr.extra =
                    serde_json::json!({ "best_SR": sm.mean.SR, "best_iteration": tr.iteration });
            }
            if let Some(o) = rec.as_object_mut() {
                o.insert("val_SR".into(), sm.mean.SR.into());
                o.insert("val_SPL".into(), sm.mean.SPL.into());
            }
        }
        tr.log(rec.clone())?;
        if tr.checkpoint_due(fc.checkpoint_every, fc.iterations) {
            tr.checkpoint(&agent.vars)?;
        }
        progress(tr.iteration, &rec);
    }
    Ok(tr)
}
