//! The evaluation loop (paper Algorithm 1 driven through a simulator): per episode, at most
//! `max_decisions` decisions (the last forced to STOP) and `max_actions` low-level actions.
//! Agents: `stbooster` (the model), `teacher` (the same loop choosing the teacher's ghost, SPEC
//! §4: STOP within 1.5 m geodesic of the goal, else the ghost geodesically nearest the goal),
//! `shortest-path` (the geodesic follower on low-level actions) and `random` (a random current
//! candidate or STOP). Candidates come from the waypoint predictor or, as an oracle, from the
//! viewpoint graph's neighbours of the nearest viewpoint (CWP's training targets).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use stbooster_scenes::episodes::{read_json, Episode};
use stbooster_scenes::generate::scene_dir;
use stbooster_scenes::viewpoints::ViewpointGraph;
use stbooster_scenes::Action;
use stbooster_simbridge::{BridgeSimulator, Panorama, Pose, SimError, Simulator};

use super::disturb::{disturb_waypoints, local_noise, memory_decay, DisturbConfig};
use super::metrics::episode_metrics;
use super::record::{DecisionRecord, EpisodeRecord, RecordedCandidate};
use crate::control::go_through;
use crate::model::agent::Agent;
use crate::model::booster::{Choice, EncodedText, Memory};
use crate::model::grid_map::{ego_to_world, world_to_ego};
use crate::model::policy::{argmax, NodeKind as TokenKind};
use crate::model::topo_map::{NodeKind, TopoMap};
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

/// Where candidate waypoints come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum CandidateSource {
    /// The waypoint predictor (needs the model).
    #[default]
    Predictor,
    /// The viewpoint graph's neighbours of the viewpoint nearest the agent.
    Oracle,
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
    /// δ instead of the model config's (the GAH-weight analysis).
    #[serde(default)]
    pub gah_delta: Option<f64>,
    /// The instruction the agent is given (the unimodal ablation of Thomason et al., 2019):
    /// the episode's own, none, or another episode's.
    /// (Not written when `given`, so a run directory from before the switch still resumes.)
    #[serde(default, skip_serializing_if = "InstructionEval::is_given")]
    pub instruction: InstructionEval,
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
    pub fn apply(self, episodes: &mut [stbooster_scenes::episodes::Episode]) -> Result<(), String> {
        if self == InstructionEval::Other && episodes.len() < 2 {
            return Err(format!(
                "instruction = \"other\" needs a split of two episodes or more (this one has {}): \
                 each episode takes another's instruction",
                episodes.len()
            ));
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
            gah_delta: None,
            instruction: InstructionEval::Given,
        }
    }
}

/// Runs episodes on one simulator.
pub struct Runner<'a> {
    pub sim: BridgeSimulator,
    agent: Option<&'a Agent>,
    kind: AgentKind,
    cfg: EvalConfig,
    use_gah: bool,
    data: PathBuf,
    graphs: HashMap<String, ViewpointGraph>,
    wp: WaypointConfig,
    pano: Panorama,
    disturb: DisturbConfig,
}

impl std::fmt::Debug for Runner<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Runner").field("kind", &self.kind).finish()
    }
}

pub fn candidate_at(pose: &Pose, q: [f64; 3], wp: &WaypointConfig) -> Candidate {
    let (fwd, left) = world_to_ego(pose.position, pose.heading, q);
    let angle = left.atan2(fwd).rem_euclid(std::f64::consts::TAU);
    let dist = fwd.hypot(left);
    let a = ((angle.to_degrees() / wp.angle_bin_deg).round() as usize) % wp.angle_bins;
    let d = ((dist / wp.distance_bin_m).round() as usize).clamp(1, wp.distance_bins) - 1;
    Candidate {
        angle_bin: a,
        distance_bin: d,
        angle_rad: angle,
        distance_m: dist,
        score: 1.0,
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

impl<'a> Runner<'a> {
    /// `agent` is needed for `stbooster` and for predictor candidates.
    pub fn new(
        sim: BridgeSimulator,
        agent: Option<&'a Agent>,
        kind: AgentKind,
        cfg: EvalConfig,
        data: &Path,
    ) -> Result<Self, SimError> {
        let wp = agent
            .map(|a| a.model_cfg.waypoint.clone())
            .unwrap_or_default();
        let use_gah = match cfg.gah {
            GahEval::Model => {
                agent.is_some_and(|a| a.model_cfg.gah_use != crate::model::booster::GahUse::Off)
            }
            GahEval::Off => false,
            GahEval::On | GahEval::Only | GahEval::Noise => true,
        };
        let pano = Panorama::new(sim.config());
        Ok(Runner {
            sim,
            agent,
            kind,
            cfg,
            use_gah,
            data: data.to_path_buf(),
            graphs: HashMap::new(),
            wp,
            pano,
            disturb: DisturbConfig::default(),
        })
    }

    /// Disturbs the runs that follow (SPEC §6).
    pub fn set_disturb(&mut self, d: DisturbConfig) {
        self.disturb = d;
    }

    fn graph(&mut self, scene: &str) -> Result<&ViewpointGraph, String> {
        if !self.graphs.contains_key(scene) {
            let p = scene_dir(&self.data, scene).join("viewpoints.json");
            let g: ViewpointGraph = read_json(&p).map_err(|e| e.to_string())?;
            self.graphs.insert(scene.to_string(), g);
        }
        Ok(&self.graphs[scene])
    }

    fn oracle(&mut self, scene: &str, pose: &Pose) -> Result<Vec<Candidate>, String> {
        let wp = self.wp.clone();
        let g = self.graph(scene)?;
        oracle_candidates(g, pose, &wp)
    }

    /// Runs one episode; failures become the record's `error`, never a panic.
    pub fn run_episode(&mut self, ep: &Episode, reference: &[[f64; 3]]) -> EpisodeRecord {
        let mut rec = EpisodeRecord::empty(ep, None);
        if let Err(e) = self.run_inner(ep, reference, &mut rec) {
            rec.error = Some(e);
        }
        rec
    }

    fn run_inner(
        &mut self,
        ep: &Episode,
        reference: &[[f64; 3]],
        rec: &mut EpisodeRecord,
    ) -> Result<(), String> {
        let goal = ep.goals.first().ok_or("the episode has no goal")?.position;
        let pose = self.sim.reset(ep).map_err(|e| e.to_string())?;
        rec.trajectory.push(pose.position);
        match self.kind {
            AgentKind::ShortestPath => {
                while rec.actions.len() < self.cfg.max_actions {
                    let a = self.sim.next_action(goal).map_err(|e| e.to_string())?;
                    rec.actions.push(a.code());
                    if a == Action::Stop {
                        rec.stopped = true;
                        break;
                    }
                    let s = self.sim.step(a).map_err(|e| e.to_string())?;
                    rec.trajectory.push(s.pose.position);
                }
            }
            _ => self.decision_loop(ep, goal, rec)?,
        }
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
        rec: &mut EpisodeRecord,
    ) -> Result<(), String> {
        let need_model =
            self.kind == AgentKind::Stbooster || self.cfg.candidates == CandidateSource::Predictor;
        let agent = match (need_model, self.agent) {
            (true, Some(a)) => Some(a),
            (true, None) => {
                return Err("this agent / candidate source needs the model (a checkpoint)".into())
            }
            (false, _) => None,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(self.cfg.seed ^ fxhash(&rec.episode_id));
        // the disturbances draw from their own stream, so a clean run's choices do not move
        let mut drng =
            ChaCha8Rng::seed_from_u64(self.cfg.seed ^ fxhash(&rec.episode_id) ^ 0x00D1_570B);
        let dist = self.disturb.clone();
        let wp = self.wp.clone();
        // the model's memory, or a feature-less map for the model-free agents
        let mut model_state: Option<(Memory, EncodedText)> = match (self.kind, agent) {
            (AgentKind::Stbooster, Some(a)) => Some(
                a.start(&ep.instruction.instruction_text)
                    .map_err(|e| e.to_string())?,
            ),
            _ => None,
        };
        let mut topo = TopoMap::new(1);
        for t in 0..self.cfg.max_decisions {
            let pose = self.sim.pose().map_err(|e| e.to_string())?;
            let last = t + 1 == self.cfg.max_decisions || rec.actions.len() >= self.cfg.max_actions;
            let oracle = if self.cfg.candidates == CandidateSource::Oracle {
                let mut c = self.oracle(&ep.scene_id, &pose)?;
                disturb_waypoints(&mut c, dist.waypoint_ratio, &wp, &mut drng);
                Some(c)
            } else {
                None
            };
            let (mut dec, choice) = match (&mut model_state, agent) {
                (Some((mem, text)), Some(a)) => {
                    self.sim
                        .panorama(&mut self.pano)
                        .map_err(|e| e.to_string())?;
                    local_noise(&mut self.pano, dist.noise_level, &mut drng);
                    let predicted = oracle.is_none() && dist.waypoint_ratio > 0.0;
                    let mut perturb = |c: &mut Vec<Candidate>| {
                        disturb_waypoints(c, dist.waypoint_ratio, &wp, &mut drng)
                    };
                    let perturb: Option<crate::model::booster::Perturb> =
                        if predicted { Some(&mut perturb) } else { None };
                    let (d, out) = a
                        .decide_with(
                            mem,
                            text,
                            &self.pano,
                            pose,
                            crate::model::booster::DecideOptions {
                                use_gah: self.use_gah,
                                gah_only: self.cfg.gah == GahEval::Only,
                                given: oracle.as_deref(),
                                perturb,
                                expert: self.cfg.expert,
                                gah_delta: self.cfg.gah_delta,
                                gah_noise: (self.cfg.gah == GahEval::Noise).then(|| {
                                    self.cfg.seed ^ fxhash(&rec.episode_id) ^ ((t as u64) << 32)
                                }),
                            },
                        )
                        .map_err(|e| e.to_string())?;
                    let g: Vec<f32> = out.logits.graph.to_vec1().map_err(|e| e.to_string())?;
                    let local: Vec<f32> = out.logits.grid.to_vec1().map_err(|e| e.to_string())?;
                    let best_g = argmax(&g);
                    let mut best_l = (local[out.layout.centre_cell], 0usize);
                    for &(node, cell) in &out.layout.current {
                        if local[cell] > best_l.0 {
                            best_l = (local[cell], node);
                        }
                    }
                    let (visited, ghosts) = node_positions(&mem.topo);
                    let rec_d = DecisionRecord {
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
                    };
                    let choice = match d.choice {
                        Choice::Ghost { node, position } => Some((node, position)),
                        Choice::Stop => None,
                    };
                    (rec_d, choice)
                }
                _ => {
                    let cands = match (oracle, agent) {
                        (Some(c), _) => c,
                        (None, Some(a)) => {
                            self.sim
                                .panorama(&mut self.pano)
                                .map_err(|e| e.to_string())?;
                            local_noise(&mut self.pano, dist.noise_level, &mut drng);
                            let obs = a.observe(&self.pano, pose).map_err(|e| e.to_string())?;
                            let (_, p) = a.net.perceive(&obs).map_err(|e| e.to_string())?;
                            let mut c = nms(
                                &p.to_vec1::<f32>().map_err(|e| e.to_string())?,
                                &a.model_cfg.waypoint,
                            );
                            disturb_waypoints(&mut c, dist.waypoint_ratio, &wp, &mut drng);
                            c
                        }
                        (None, None) => return Err("no candidate source".into()),
                    };
                    let cur = topo.add_visited(pose.position, t, vec![0.0]);
                    let mut current = vec![];
                    for c in &cands {
                        let (f, l) = c.ego();
                        let id = topo.add_candidate(
                            cur,
                            ego_to_world(pose.position, pose.heading, f, l),
                            &[0.0],
                        );
                        if topo.node(id).is_some_and(|n| n.kind == NodeKind::Ghost)
                            && !current.contains(&id)
                        {
                            current.push(id);
                        }
                    }
                    let choice = match self.kind {
                        AgentKind::Teacher => {
                            let here = self
                                .sim
                                .geodesic_distance(pose.position, goal)
                                .map_err(|e| e.to_string())?;
                            if here < self.cfg.teacher_stop_m {
                                None
                            } else {
                                let mut best: Option<(f64, usize, [f64; 3])> = None;
                                for g in topo.ghosts() {
                                    let p =
                                        topo.node(g).map(|n| n.position).ok_or("ghost vanished")?;
                                    let d = self
                                        .sim
                                        .geodesic_distance(p, goal)
                                        .map_err(|e| e.to_string())?;
                                    if best.is_none_or(|b| d < b.0) {
                                        best = Some((d, g, p));
                                    }
                                }
                                best.map(|(_, g, p)| (g, p))
                            }
                        }
                        _ => {
                            let k = rng.gen_range(0..=current.len());
                            current
                                .get(k)
                                .and_then(|&g| topo.node(g).map(|n| (g, n.position)))
                        }
                    };
                    let (visited, ghosts) = node_positions(&topo);
                    let rc = recorded(&pose, &cands);
                    (
                        DecisionRecord {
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
                        },
                        choice,
                    )
                }
            };
            let choice = if last { None } else { choice };
            dec.chosen = choice.map(|c| c.1);
            rec.decisions.push(dec);
            let Some((ghost, target)) = choice else {
                rec.stopped = true;
                rec.actions.push(Action::Stop.code());
                break;
            };
            // walk the graph: visited nodes on the shortest path, then the ghost
            let map = match &model_state {
                Some((mem, _)) => &mem.topo,
                None => &topo,
            };
            let cur = map.current().ok_or("no current node")?;
            let mut targets: Vec<[f64; 3]> = map
                .path(cur, ghost)
                .unwrap_or_default()
                .into_iter()
                .skip(1)
                .filter_map(|id| map.node(id).map(|n| n.position))
                .collect();
            if targets.last() != Some(&target) {
                targets.push(target);
            }
            let budget = self.cfg.max_actions.saturating_sub(rec.actions.len());
            let ex = go_through(&mut self.sim, &targets, budget).map_err(|e| e.to_string())?;
            rec.actions.extend(ex.actions.iter().map(|a| a.code()));
            rec.trajectory.extend(ex.positions);
            let map = match &mut model_state {
                Some((mem, _)) => &mut mem.topo,
                None => &mut topo,
            };
            map.remove_ghost(ghost);
            if dist.memory_decay > 0.0 {
                memory_decay(map, dist.memory_decay, &mut drng);
            }
            if ex.out_of_budget {
                break;
            }
        }
        Ok(())
    }
}

/// Oracle waypoints: the viewpoint graph's neighbours of the viewpoint nearest `pose` (CWP's
/// training targets), as candidates in `pose`'s ego frame.
pub fn oracle_candidates(
    g: &ViewpointGraph,
    pose: &Pose,
    wp: &WaypointConfig,
) -> Result<Vec<Candidate>, String> {
    let p = pose.position;
    let nearest = (0..g.viewpoints.len())
        .min_by(|&a, &b| {
            let d = |i: usize| {
                let q = g.viewpoints[i].position;
                (q[0] - p[0]).hypot(q[2] - p[2])
            };
            d(a).total_cmp(&d(b))
        })
        .ok_or("the scene has no viewpoints")?;
    Ok(g.neighbours(nearest)
        .map(|(j, _)| candidate_at(pose, g.viewpoints[j].position, wp))
        .filter(|c| c.distance_m > 0.3)
        .take(wp.max_candidates.max(1) * 2)
        .collect())
}

/// A stable hash of an episode id (FNV-1a), to seed per-episode randomness.
fn fxhash(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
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
        let err = InstructionEval::Other.apply(&mut one).unwrap_err();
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
