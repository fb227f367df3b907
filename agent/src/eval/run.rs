//! The evaluation loop (paper Algorithm 1 driven through a simulator): per episode, at most
//! `max_decisions` decisions (the last forced to STOP) and `max_actions` low-level actions.
//! Agents: `stbooster` (the model), `teacher` (the same loop choosing the teacher's ghost, SPEC
//! §4: STOP within 1.5 m geodesic of the goal, else the ghost geodesically nearest the goal),
//! `shortest-path` (the geodesic follower on low-level actions) and `random` (a random current
//! candidate or STOP). Candidates come from the waypoint predictor or, as an oracle, from the
//! viewpoint graph's neighbours of the nearest viewpoint (CWP's training targets).

use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use stbooster_scenes::episodes::Episode;
use stbooster_simbridge::{BridgeSimulator, Panorama, Pose, SimError, Simulator};

use super::disturb::{disturb_waypoints, local_noise, memory_decay, DisturbConfig};
use super::metrics::episode_metrics;
use super::record::{DecisionRecord, EpisodeRecord, RecordedCandidate};
use super::EvalError;
pub use crate::episode::CandidateSource;
use crate::episode::{
    add_to_map, drive, fxhash, teacher_choice, DecisionPoint, EpisodeError, Limits, Navigator,
    Outcome, ShortestPath, ViewpointGraphs,
};
use crate::model::agent::Agent;
use crate::model::booster::{Choice, EncodedText, GahMode, GahUse, Memory};
use crate::model::frame::ego_to_world;
use crate::model::policy::{argmax, NodeKind as TokenKind};
use crate::model::topo_map::{NodeId, TopoMap};
use crate::model::waypoint::{nms, Candidate, WaypointConfig};

/// Which agent runs the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum AgentKind {
    Stbooster,
    Teacher,
    ShortestPath,
    Random,
}

impl AgentKind {
    pub fn name(self) -> &'static str {
        match self {
            AgentKind::Stbooster => "stbooster",
            AgentKind::Teacher => "teacher",
            AgentKind::ShortestPath => "shortest-path",
            AgentKind::Random => "random",
        }
    }
}

fn default_decisions() -> usize {
    15
}
fn default_actions() -> usize {
    500
}
fn default_teacher_stop() -> f64 {
    1.5
}

/// `[eval]` in a config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalConfig {
    /// Planning decisions per episode; the last is forced to STOP (ETPNav: 15).
    #[serde(default = "default_decisions")]
    pub max_decisions: usize,
    /// Low-level actions per episode (VLN-CE: 500).
    #[serde(default = "default_actions")]
    pub max_actions: usize,
    #[serde(default)]
    pub candidates: CandidateSource,
    /// The teacher stops within this geodesic distance of the goal (SPEC §4: 1.5 m).
    #[serde(default = "default_teacher_stop")]
    pub teacher_stop_m: f64,
    /// Seed of the random agent (per episode, mixed with the episode id).
    #[serde(default)]
    pub seed: u64,
    /// Which expert decides (`hybrid`, `graph`, `grid`): the expert ablation, LSR and GSR.
    #[serde(default)]
    pub expert: crate::model::policy::Expert,
    /// The GAH at evaluation (the GAH analysis): as the model config says, off, on, GAH-only
    /// decisions, or a noise map of the same magnitude in its place.
    #[serde(default)]
    pub gah: GahEval,
    /// The instruction the agent is given (the unimodal ablation of Thomason et al., 2019):
    /// the episode's own, none, or another episode's.
    /// (Not written when `given`, so a run directory from before the switch still resumes.)
    #[serde(default, skip_serializing_if = "InstructionEval::is_given")]
    pub instruction: InstructionEval,
    /// Taken from the stop action's logits before each decision, so the agent stops only where
    /// stop wins by this margin (not in the paper; 0, the paper's rule, by default; see
    /// docs/DESIGN.md). Not written when 0, so older run directories still resume.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub stop_margin: f32,
}

fn is_zero(v: &f32) -> bool {
    *v == 0.0
}

/// `[eval] instruction`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum InstructionEval {
    /// The episode's own instruction.
    #[default]
    Given,
    /// No words at all (the text encoder sees only its special tokens).
    Empty,
    /// The instruction of the episode half the split away (split order: another house where
    /// the split has several), so its words describe some other path.
    Other,
    /// The own instruction with `left` and `right` swapped (`probe-instruction --other` has
    /// the same three).
    Directions,
    /// The own instruction with every room name changed to the next room kind's.
    Rooms,
    /// The own instruction with every furniture name and colour changed.
    Objects,
}

impl InstructionEval {
    fn is_given(&self) -> bool {
        *self == InstructionEval::Given
    }

    /// Applies the ablation to a split's episodes, in split order (the same pairing whatever
    /// the `--episodes` selection and in every worker). `other` needs two episodes at least.
    pub fn apply(
        self,
        episodes: &mut [stbooster_scenes::episodes::Episode],
    ) -> Result<(), EvalError> {
        if self == InstructionEval::Other && episodes.len() < 2 {
            return Err(EvalError::OtherInstruction {
                episodes: episodes.len(),
            });
        }
        match self {
            InstructionEval::Given => {}
            InstructionEval::Empty => {
                for e in episodes.iter_mut() {
                    e.instruction.instruction_text.clear();
                    e.instruction.instruction_tokens.clear();
                }
            }
            InstructionEval::Other => {
                let n = episodes.len();
                let given: Vec<_> = episodes.iter().map(|e| e.instruction.clone()).collect();
                for (i, e) in episodes.iter_mut().enumerate() {
                    e.instruction = given[(i + n / 2) % n].clone();
                }
            }
            InstructionEval::Directions | InstructionEval::Rooms | InstructionEval::Objects => {
                use stbooster_scenes::instructions::{perturb, Perturbation};
                let p = match self {
                    InstructionEval::Directions => Perturbation::Directions,
                    InstructionEval::Rooms => Perturbation::Rooms,
                    _ => Perturbation::Objects,
                };
                for e in episodes.iter_mut() {
                    let text = perturb(&e.instruction.instruction_text, p);
                    if text != e.instruction.instruction_text {
                        // the data set's word ids no longer match: the agent reads the text
                        e.instruction.instruction_text = text;
                        e.instruction.instruction_tokens.clear();
                    }
                }
            }
        }
        Ok(())
    }
}

/// `[eval] gah`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum GahEval {
    /// `model.gah_use` decides (on unless `off`).
    #[default]
    Model,
    Off,
    On,
    /// Choose the top waypoint of Ĥ instead of the policy.
    Only,
    /// The GAH's values shuffled over its cells before fusion (same magnitude, no layout).
    Noise,
}

impl GahEval {
    /// The decisions' [`GahMode`] for a model whose config says `gah_use`; `noise_seed` draws
    /// the noise map's shuffle (`noise`).
    pub fn mode(self, gah_use: GahUse, noise_seed: u64) -> GahMode {
        match self {
            GahEval::Model if gah_use == GahUse::Off => GahMode::Off,
            GahEval::Model | GahEval::On => GahMode::Fused,
            GahEval::Off => GahMode::Off,
            GahEval::Only => GahMode::Only,
            GahEval::Noise => GahMode::Noise(noise_seed),
        }
    }
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig {
            max_decisions: default_decisions(),
            max_actions: default_actions(),
            candidates: CandidateSource::default(),
            teacher_stop_m: default_teacher_stop(),
            seed: 0,
            expert: Default::default(),
            gah: GahEval::Model,
            instruction: InstructionEval::Given,
            stop_margin: 0.0,
        }
    }
}

/// Runs episodes on one simulator.
pub struct Runner<'a, S: Simulator = BridgeSimulator> {
    sim: S,
    agent: Option<&'a Agent>,
    kind: AgentKind,
    cfg: EvalConfig,
    graphs: ViewpointGraphs,
    wp: WaypointConfig,
    pano: Panorama,
    disturb: DisturbConfig,
}

impl<S: Simulator> std::fmt::Debug for Runner<'_, S> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Runner").field("kind", &self.kind).finish()
    }
}

fn recorded(pose: &Pose, cands: &[Candidate]) -> Vec<RecordedCandidate> {
    cands
        .iter()
        .map(|c| {
            let (f, l) = c.ego();
            RecordedCandidate {
                angle_rad: c.angle_rad,
                distance_m: c.distance_m,
                score: c.score,
                position: ego_to_world(pose.position, pose.heading, f, l),
            }
        })
        .collect()
}

fn node_positions(topo: &TopoMap) -> (Vec<[f64; 3]>, Vec<[f64; 3]>) {
    let pos = |ids: Vec<usize>| {
        ids.iter()
            .filter_map(|&i| topo.node(i).map(|n| n.position))
            .collect()
    };
    (pos(topo.visited()), pos(topo.ghosts()))
}

impl<'a, S: Simulator> Runner<'a, S> {
    /// `agent` is needed for `stbooster` and for predictor candidates.
    pub fn new(
        sim: S,
        agent: Option<&'a Agent>,
        kind: AgentKind,
        cfg: EvalConfig,
        data: &Path,
    ) -> Result<Self, SimError> {
        let wp = agent
            .map(|a| a.model_cfg.waypoint.clone())
            .unwrap_or_default();
        let pano = Panorama::new(sim.config());
        Ok(Runner {
            sim,
            agent,
            kind,
            cfg,
            graphs: ViewpointGraphs::new(data),
            wp,
            pano,
            disturb: DisturbConfig::default(),
        })
    }

    /// Disturbs the runs that follow (SPEC §6).
    pub fn set_disturb(&mut self, d: DisturbConfig) {
        self.disturb = d;
    }

    /// The simulator the episodes run on.
    pub fn sim_mut(&mut self) -> &mut S {
        &mut self.sim
    }

    /// Runs one episode; failures become the record's `error`, never a panic.
    pub fn run_episode(&mut self, ep: &Episode, reference: &[[f64; 3]]) -> EpisodeRecord {
        let mut rec = EpisodeRecord::empty(ep, None);
        if let Err(e) = self.run_inner(ep, reference, &mut rec) {
            rec.error = Some(e.to_string());
        }
        rec
    }

    fn run_inner(
        &mut self,
        ep: &Episode,
        reference: &[[f64; 3]],
        rec: &mut EpisodeRecord,
    ) -> Result<(), EpisodeError> {
        let goal = ep.goals.first().ok_or("the episode has no goal")?.position;
        let pose = self.sim.reset(ep)?;
        rec.trajectory.push(pose.position);
        let limits = Limits {
            max_decisions: self.cfg.max_decisions,
            max_actions: self.cfg.max_actions,
            stop_when_spent: true,
        };
        let out = match self.kind {
            AgentKind::ShortestPath => drive(&mut self.sim, &mut ShortestPath::new(goal), limits)?,
            _ => self.decision_loop(ep, goal, limits, &mut rec.decisions)?,
        };
        rec.actions.extend(out.actions.iter().map(|a| a.code()));
        rec.trajectory.extend(out.positions);
        rec.stopped = out.stopped;
        let sim = &mut self.sim;
        let mut geo = |p: [f64; 3]| sim.geodesic_distance(p, goal).unwrap_or(f64::INFINITY);
        let reference = if reference.is_empty() {
            &ep.reference_path[..]
        } else {
            reference
        };
        let m = episode_metrics(
            &rec.trajectory,
            rec.stopped,
            reference,
            ep.info.geodesic_distance,
            &mut geo,
        );
        rec.success = m.SR > 0.5;
        rec.TL = m.TL;
        rec.NE = if m.NE.is_finite() { m.NE } else { 1e3 };
        rec.OSR = m.OSR;
        rec.SPL = m.SPL;
        rec.nDTW = m.nDTW;
        rec.SDTW = m.SDTW;
        Ok(())
    }

    fn decision_loop(
        &mut self,
        ep: &Episode,
        goal: [f64; 3],
        limits: Limits,
        records: &mut Vec<DecisionRecord>,
    ) -> Result<Outcome, EpisodeError> {
        let need_model =
            self.kind == AgentKind::Stbooster || self.cfg.candidates == CandidateSource::Predictor;
        let agent = match (need_model, self.agent) {
            (true, Some(a)) => Some(a),
            (true, None) => {
                return Err("this agent / candidate source needs the model (a checkpoint)".into())
            }
            (false, _) => None,
        };
        let seed = self.cfg.seed ^ fxhash(&ep.episode_id.to_string());
        // the disturbances draw from their own stream, so a clean run's choices do not move
        let senses = Senses {
            agent,
            pano: &mut self.pano,
            graphs: &mut self.graphs,
            source: self.cfg.candidates,
            scene: &ep.scene_id,
            wp: &self.wp,
            disturb: &self.disturb,
            drng: ChaCha8Rng::seed_from_u64(seed ^ 0x00D1_570B),
        };
        match (self.kind, agent) {
            (AgentKind::Stbooster, Some(a)) => {
                let (mem, text) = a.start(&ep.instruction.instruction_text)?;
                let mut nav = BoosterNav {
                    agent: a,
                    mem,
                    text,
                    senses,
                    cfg: &self.cfg,
                    seed,
                    records,
                };
                drive(&mut self.sim, &mut nav, limits)
            }
            (kind, _) => {
                let chooser = match kind {
                    AgentKind::Teacher => Chooser::Teacher {
                        goal,
                        stop_m: self.cfg.teacher_stop_m,
                    },
                    _ => Chooser::Random(Box::new(ChaCha8Rng::seed_from_u64(seed))),
                };
                let mut nav = MapNav {
                    topo: TopoMap::new(1),
                    senses,
                    chooser,
                    records,
                };
                drive(&mut self.sim, &mut nav, limits)
            }
        }
    }
}

/// What evaluation's navigators see: candidates from the predictor (on a rendered, possibly
/// noised panorama) or the viewpoint graph, with the robustness study's disturbances.
struct Senses<'r> {
    agent: Option<&'r Agent>,
    pano: &'r mut Panorama,
    graphs: &'r mut ViewpointGraphs,
    source: CandidateSource,
    scene: &'r str,
    wp: &'r WaypointConfig,
    disturb: &'r DisturbConfig,
    drng: ChaCha8Rng,
}

impl Senses<'_> {
    /// Oracle candidates (disturbed), or `None` for the predictor's.
    fn oracle(&mut self, pose: &Pose) -> Result<Option<Vec<Candidate>>, EpisodeError> {
        if self.source != CandidateSource::Oracle {
            return Ok(None);
        }
        let mut c = self.graphs.oracle(self.scene, pose, self.wp)?;
        disturb_waypoints(&mut c, self.disturb.waypoint_ratio, self.wp, &mut self.drng);
        Ok(Some(c))
    }

    /// The robustness study's memory decay, after each walk.
    fn decay(&mut self, topo: &mut TopoMap) {
        if self.disturb.memory_decay > 0.0 {
            memory_decay(topo, self.disturb.memory_decay, &mut self.drng);
        }
    }

    /// Renders the panorama at the current pose, with the local noise.
    fn look(&mut self, sim: &mut dyn Simulator) -> Result<(), EpisodeError> {
        sim.panorama(self.pano)?;
        local_noise(self.pano, self.disturb.noise_level, &mut self.drng);
        Ok(())
    }
}

/// The driver's choice (after the last-decision rule) into the decision's record.
fn record_choice(records: &mut [DecisionRecord], target: Option<[f64; 3]>) {
    if let Some(d) = records.last_mut() {
        d.chosen = target;
    }
}

/// ST-Booster in evaluation: the model's memory and a record per decision.
struct BoosterNav<'r> {
    agent: &'r Agent,
    mem: Memory,
    text: EncodedText,
    senses: Senses<'r>,
    cfg: &'r EvalConfig,
    seed: u64,
    records: &'r mut Vec<DecisionRecord>,
}

impl Navigator for BoosterNav<'_> {
    fn decide(
        &mut self,
        sim: &mut dyn Simulator,
        at: &DecisionPoint,
    ) -> Result<Option<NodeId>, EpisodeError> {
        let (t, pose) = (at.step, at.pose);
        let oracle = self.senses.oracle(&pose)?;
        self.senses.look(sim)?;
        let s = &mut self.senses;
        let predicted = oracle.is_none() && s.disturb.waypoint_ratio > 0.0;
        let (ratio, wp, drng) = (s.disturb.waypoint_ratio, s.wp, &mut s.drng);
        let mut perturb = |c: &mut Vec<Candidate>| disturb_waypoints(c, ratio, wp, drng);
        let perturb: Option<crate::model::booster::Perturb> =
            if predicted { Some(&mut perturb) } else { None };
        let (d, out) = self.agent.decide_with(
            &mut self.mem,
            &self.text,
            s.pano,
            pose,
            crate::model::booster::DecideOptions {
                gah: self
                    .cfg
                    .gah
                    .mode(self.agent.model_cfg.gah_use, self.seed ^ ((t as u64) << 32)),
                given: oracle.as_deref(),
                perturb,
                expert: self.cfg.expert,
                stop_margin: self.cfg.stop_margin,
            },
        )?;
        let g: Vec<f32> = out.logits.graph.to_vec1()?;
        let local: Vec<f32> = out.logits.grid.to_vec1()?;
        let best_g = argmax(&g);
        let mut best_l = (local[out.layout.centre_cell], 0usize);
        for &(node, cell) in &out.layout.current {
            if local[cell] > best_l.0 {
                best_l = (local[cell], node);
            }
        }
        let (visited, ghosts) = node_positions(&self.mem.topo);
        self.records.push(DecisionRecord {
            step: t,
            position: pose.position,
            heading: pose.heading,
            candidates: recorded(&pose, &d.candidates),
            fused_candidates: recorded(&pose, &d.fused_candidates),
            chosen: None,
            gamma: Some(d.gamma),
            stop_prob: Some(d.stop_prob),
            visited_nodes: visited,
            ghost_nodes: ghosts,
            gah: d.gah.clone(),
            experts_agree: Some(
                best_g == best_l.1 && out.layout.kinds[best_g] != TokenKind::Visited,
            ),
            room_here: d.room_here.clone(),
        });
        Ok(match d.choice {
            Choice::Ghost { node, .. } => Some(node),
            Choice::Stop => None,
        })
    }

    fn map(&mut self) -> &mut TopoMap {
        &mut self.mem.topo
    }

    fn chose(&mut self, _at: &DecisionPoint, target: Option<[f64; 3]>) {
        record_choice(self.records, target);
    }

    fn walked(&mut self, _ex: &crate::control::Executed) {
        self.senses.decay(&mut self.mem.topo);
    }
}

/// How the model-free navigators choose among their map's ghosts.
enum Chooser {
    /// SPEC §4's teacher.
    Teacher { goal: [f64; 3], stop_m: f64 },
    /// A random current candidate or STOP.
    Random(Box<ChaCha8Rng>),
}

/// The teacher and the random agent: a feature-less map of the candidates.
struct MapNav<'r> {
    topo: TopoMap,
    senses: Senses<'r>,
    chooser: Chooser,
    records: &'r mut Vec<DecisionRecord>,
}

impl Navigator for MapNav<'_> {
    fn decide(
        &mut self,
        sim: &mut dyn Simulator,
        at: &DecisionPoint,
    ) -> Result<Option<NodeId>, EpisodeError> {
        let (t, pose) = (at.step, at.pose);
        let cands = match (self.senses.oracle(&pose)?, self.senses.agent) {
            (Some(c), _) => c,
            (None, Some(a)) => {
                self.senses.look(sim)?;
                let s = &mut self.senses;
                let obs = a.observe(s.pano, pose)?;
                let (_, p) = a.net.perceive(&obs)?;
                let mut c = nms(&p.to_vec1::<f32>()?, &a.model_cfg.waypoint)?;
                disturb_waypoints(&mut c, s.disturb.waypoint_ratio, s.wp, &mut s.drng);
                c
            }
            (None, None) => return Err("no candidate source".into()),
        };
        let (_, current) = add_to_map(&mut self.topo, &pose, &cands, t)?;
        let choice = match &mut self.chooser {
            Chooser::Teacher { goal, stop_m } => {
                teacher_choice(sim, &self.topo, pose.position, *goal, *stop_m)?
            }
            Chooser::Random(rng) => {
                let k = rng.gen_range(0..=current.len());
                current.get(k).copied()
            }
        };
        let (visited, ghosts) = node_positions(&self.topo);
        let rc = recorded(&pose, &cands);
        self.records.push(DecisionRecord {
            step: t,
            position: pose.position,
            heading: pose.heading,
            candidates: rc.clone(),
            fused_candidates: rc,
            chosen: None,
            gamma: None,
            stop_prob: None,
            visited_nodes: visited,
            ghost_nodes: ghosts,
            gah: None,
            experts_agree: None,
            room_here: None,
        });
        Ok(choice)
    }

    fn map(&mut self) -> &mut TopoMap {
        &mut self.topo
    }

    fn chose(&mut self, _at: &DecisionPoint, target: Option<[f64; 3]>) {
        record_choice(self.records, target);
    }

    fn walked(&mut self, _ex: &crate::control::Executed) {
        self.senses.decay(&mut self.topo);
    }
}

#[cfg(test)]
mod tests {
    use super::InstructionEval;
    use stbooster_scenes::episodes::{Episode, EpisodeInfo, Goal, Id, Instruction};

    fn episodes(n: i64) -> Vec<Episode> {
        (0..n)
            .map(|i| Episode {
                episode_id: Id::Int(i),
                trajectory_id: Id::Int(i),
                scene_id: format!("house_{i}"),
                start_position: [0.0; 3],
                start_rotation: [0.0, 0.0, 0.0, 1.0],
                info: EpisodeInfo {
                    geodesic_distance: 1.0,
                },
                goals: vec![Goal {
                    position: [1.0, 0.0, 0.0],
                    radius: None,
                }],
                instruction: Instruction {
                    instruction_text: format!("walk to room {i}"),
                    instruction_tokens: vec![i],
                },
                reference_path: vec![],
            })
            .collect()
    }

    #[test]
    fn other_takes_the_instruction_half_the_split_away_and_needs_two_episodes() {
        let mut e = episodes(4);
        InstructionEval::Other.apply(&mut e).unwrap();
        let texts: Vec<&str> = e
            .iter()
            .map(|e| e.instruction.instruction_text.as_str())
            .collect();
        assert_eq!(
            texts,
            [
                "walk to room 2",
                "walk to room 3",
                "walk to room 0",
                "walk to room 1"
            ]
        );
        assert_eq!(e[0].instruction.instruction_tokens, vec![2]);
        let mut one = episodes(1);
        let err = InstructionEval::Other
            .apply(&mut one)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("two episodes or more (this one has 1)"),
            "{err}"
        );
        assert_eq!(one[0].instruction.instruction_text, "walk to room 0");
        let mut e = episodes(2);
        InstructionEval::Empty.apply(&mut e).unwrap();
        assert!(e.iter().all(|e| e.instruction.instruction_text.is_empty()
            && e.instruction.instruction_tokens.is_empty()));
        let mut e = episodes(2);
        InstructionEval::Given.apply(&mut e).unwrap();
        assert_eq!(e, episodes(2));
    }

    #[test]
    fn perturbations_change_only_their_words() {
        let mut e = episodes(2);
        e[0].instruction.instruction_text = "Turn left and go into the kitchen.".into();
        InstructionEval::Directions.apply(&mut e).unwrap();
        assert_eq!(
            e[0].instruction.instruction_text,
            "Turn right and go into the kitchen."
        );
        assert!(e[0].instruction.instruction_tokens.is_empty());
        // nothing to change: the episode is as it was
        assert_eq!(e[1], episodes(2)[1]);
        InstructionEval::Rooms.apply(&mut e).unwrap();
        assert_eq!(
            e[0].instruction.instruction_text,
            "Turn right and go into the bedroom."
        );
        let mut one = episodes(1);
        one[0].instruction.instruction_text = "stop by the red sofa".into();
        InstructionEval::Objects.apply(&mut one).unwrap();
        assert_eq!(
            one[0].instruction.instruction_text,
            "stop by the blue armchair"
        );
    }
}
