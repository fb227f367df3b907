//! The episode driver: paper Algorithm 1 run through a [`Simulator`], once for every user of it.
//! Evaluation ([`crate::eval::run`]), online fine-tuning ([`crate::train::finetune`]) and the
//! teacher-forced rollouts of pretraining ([`crate::train::rollout`]) are calls into [`drive`]:
//! at each decision point a [`Navigator`] adds what it sees to its topological map and chooses a
//! ghost or STOP; the driver forces STOP at the last decision, walks the map to the chosen ghost
//! through the low-level controller ([`crate::control`]) and counts the action budget. What each
//! caller needs beside the walk (records, losses, cached features) lives in its navigator.
//!
//! Also here, shared by every navigator: where candidate waypoints come from
//! ([`CandidateSource`]: the predictor, or oracle waypoints from the viewpoint graph, with the
//! per-scene graph cache [`ViewpointGraphs`]), SPEC §4's teacher ([`teacher_choice`]), the
//! feature-less map update of the model-free navigators ([`add_to_map`]) and the shortest-path
//! follower ([`ShortestPath`]), which acts on low-level actions instead of the graph.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use stbooster_scenes::episodes::read_json;
use stbooster_scenes::generate::scene_dir;
use stbooster_scenes::viewpoints::ViewpointGraph;
use stbooster_scenes::Action;
use stbooster_sim::{Pose, SimError, Simulator};

use crate::control::{go_through, Executed};
use crate::model::frame::{ego_to_world, world_to_ego};
use crate::model::topo_map::{NodeId, NodeKind, TopoMap};
use crate::model::waypoint::{Candidate, WaypointConfig};

/// Why an episode could not be driven to its end.
#[derive(Debug, thiserror::Error)]
pub enum EpisodeError {
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error(transparent)]
    Tensor(#[from] candle_core::Error),
    #[error(transparent)]
    Agent(#[from] crate::model::agent::AgentError),
    /// A caller's own error (training's cache, losses).
    #[error(transparent)]
    Other(Box<dyn std::error::Error + Send + Sync>),
    /// A navigator's own failure (a missing graph file, a model that is needed and absent).
    #[error("{0}")]
    Invalid(String),
}

impl EpisodeError {
    /// Wraps a caller's error.
    pub fn other(e: impl std::error::Error + Send + Sync + 'static) -> Self {
        EpisodeError::Other(Box::new(e))
    }
}

impl From<&str> for EpisodeError {
    fn from(s: &str) -> Self {
        EpisodeError::Invalid(s.to_string())
    }
}

impl From<String> for EpisodeError {
    fn from(s: String) -> Self {
        EpisodeError::Invalid(s)
    }
}

pub type Result<T> = std::result::Result<T, EpisodeError>;

/// An episode's budgets.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Planning decisions; the last is forced to STOP.
    pub max_decisions: usize,
    /// Low-level actions (STOP not counted).
    pub max_actions: usize,
    /// Also force STOP at a decision once the action budget is spent (evaluation's rule);
    /// otherwise the next walk ends the episode at its first action.
    pub stop_when_spent: bool,
}

/// Where a decision is taken.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DecisionPoint {
    /// Decisions taken before this one.
    pub step: usize,
    pub pose: Pose,
    /// The driver stops here whatever the navigator chooses.
    pub last: bool,
}

/// How a navigator moves.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Control {
    /// Decides on its topological map; the driver walks to the chosen ghost.
    Graph,
    /// Chooses low-level actions itself ([`Navigator::act`]).
    Actions,
}

/// An agent the driver runs: ST-Booster, the teacher, random, the shortest-path follower.
pub trait Navigator {
    /// At decision point `at`: adds this decision's nodes to the map and returns the ghost to
    /// go to, `None` for STOP.
    fn decide(&mut self, sim: &mut dyn Simulator, at: &DecisionPoint) -> Result<Option<NodeId>>;

    /// The map the driver walks.
    fn map(&mut self) -> &mut TopoMap;

    /// What the driver does with the decision at `at` (after the last-decision rule): the
    /// chosen ghost's position, `None` for STOP.
    fn chose(&mut self, _at: &DecisionPoint, _target: Option<[f64; 3]>) {}

    /// After the walk to a chosen ghost (already removed from the map).
    fn walked(&mut self, _map_walk: &Executed) {}

    /// Graph navigators decide; [`Control::Actions`] ones are asked for actions instead.
    fn control(&self) -> Control {
        Control::Graph
    }

    /// The next low-level action ([`Control::Actions`] navigators).
    fn act(&mut self, _sim: &mut dyn Simulator) -> Result<Action> {
        Err("this navigator decides on its map, not on low-level actions".into())
    }
}

/// What an episode did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Outcome {
    /// The position after each low-level action (the start not included).
    pub positions: Vec<[f64; 3]>,
    /// Every low-level action, STOP last when the agent stopped.
    pub actions: Vec<Action>,
    /// The agent called STOP (rather than running out of decisions' actions).
    pub stopped: bool,
    /// Decision points visited.
    pub decisions: usize,
}

impl Outcome {
    fn moves(&self) -> usize {
        self.actions.len()
    }
}

/// Runs one episode from the simulator's current pose (the caller resets it) to STOP or the end
/// of a budget.
pub fn drive(sim: &mut dyn Simulator, nav: &mut dyn Navigator, limits: Limits) -> Result<Outcome> {
    let mut out = Outcome::default();
    if nav.control() == Control::Actions {
        while out.moves() < limits.max_actions {
            let a = nav.act(sim)?;
            out.actions.push(a);
            if a == Action::Stop {
                out.stopped = true;
                break;
            }
            out.positions.push(sim.step(a)?.pose.position);
        }
        return Ok(out);
    }
    for step in 0..limits.max_decisions {
        let pose = sim.pose()?;
        let last = step + 1 == limits.max_decisions
            || (limits.stop_when_spent && out.moves() >= limits.max_actions);
        let at = DecisionPoint { step, pose, last };
        let choice = nav.decide(sim, &at)?;
        out.decisions += 1;
        let choice = if last { None } else { choice };
        let target = match choice {
            Some(g) => Some(
                nav.map()
                    .node(g)
                    .map(|n| n.position)
                    .ok_or_else(|| format!("the chosen node {g} is not on the map"))?,
            ),
            None => None,
        };
        nav.chose(&at, target);
        let Some(ghost) = choice else {
            out.stopped = true;
            out.actions.push(Action::Stop);
            break;
        };
        let budget = limits.max_actions.saturating_sub(out.moves());
        let ex = walk_to(sim, nav.map(), ghost, budget)?;
        out.actions.extend(&ex.actions);
        out.positions.extend(&ex.positions);
        nav.walked(&ex);
        if ex.out_of_budget {
            break;
        }
    }
    Ok(out)
}

/// Walks `topo` to node `ghost` through the controller: the visited nodes on the map's
/// shortest path, then the node itself, spending at most `budget` actions; the node leaves the
/// map's ghosts.
pub fn walk_to(
    sim: &mut dyn Simulator,
    topo: &mut TopoMap,
    ghost: NodeId,
    budget: usize,
) -> Result<Executed> {
    let cur = topo.current().ok_or("no current node")?;
    let target = topo
        .node(ghost)
        .map(|n| n.position)
        .ok_or_else(|| format!("the chosen node {ghost} is not on the map"))?;
    let mut targets: Vec<[f64; 3]> = topo
        .path(cur, ghost)
        .unwrap_or_default()
        .into_iter()
        .skip(1)
        .filter_map(|id| topo.node(id).map(|n| n.position))
        .collect();
    if targets.last() != Some(&target) {
        targets.push(target);
    }
    let ex = go_through(sim, &targets, budget)?;
    topo.remove_ghost(ghost);
    Ok(ex)
}

/// SPEC §4's teacher on map `topo` at `pos`: `None` (STOP) within `stop_m` geodesic metres of
/// the goal, else the ghost whose position is geodesically nearest the goal (`None` when there is
/// no ghost).
pub fn teacher_choice(
    sim: &mut dyn Simulator,
    topo: &TopoMap,
    pos: [f64; 3],
    goal: [f64; 3],
    stop_m: f64,
) -> std::result::Result<Option<NodeId>, SimError> {
    if sim.geodesic_distance(pos, goal)? < stop_m {
        return Ok(None);
    }
    let mut best: Option<(f64, NodeId)> = None;
    for g in topo.ghosts() {
        let Some(p) = topo.node(g).map(|n| n.position) else {
            continue;
        };
        let d = sim.geodesic_distance(p, goal)?;
        if best.is_none_or(|b| d < b.0) {
            best = Some((d, g));
        }
    }
    Ok(best.map(|b| b.1))
}

/// Adds a decision's visited node and ghosts to a feature-less map, as
/// [`crate::model::booster::StBooster::update`] does (same ids). Returns the current node and
/// the ghosts this decision's candidates made or merged into, in candidate order.
pub fn add_to_map(
    topo: &mut TopoMap,
    pose: &Pose,
    cands: &[Candidate],
    step: usize,
) -> candle_core::Result<(NodeId, Vec<NodeId>)> {
    let feat = vec![0.0; topo.feat_dim()];
    let cur = topo.add_visited(pose.position, step, feat.clone())?;
    let mut current = vec![];
    for c in cands {
        let (f, l) = c.ego();
        let id = topo.add_candidate(cur, ego_to_world(pose.position, pose.heading, f, l), &feat)?;
        if topo.node(id).is_some_and(|n| n.kind == NodeKind::Ghost) && !current.contains(&id) {
            current.push(id);
        }
    }
    Ok((cur, current))
}

/// Where candidate waypoints come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum CandidateSource {
    /// The waypoint predictor (needs the model).
    #[default]
    Predictor,
    /// The viewpoint graph's neighbours of the viewpoint nearest the agent.
    Oracle,
}

/// The viewpoint graphs of a data directory's scenes, read once each.
#[derive(Debug, Clone)]
pub struct ViewpointGraphs {
    data: PathBuf,
    graphs: HashMap<String, ViewpointGraph>,
}

impl ViewpointGraphs {
    pub fn new(data: &Path) -> ViewpointGraphs {
        ViewpointGraphs {
            data: data.to_path_buf(),
            graphs: HashMap::new(),
        }
    }

    /// Scene `scene`'s graph (`data/scenes/<scene>/viewpoints.json`); a missing or damaged file
    /// is named.
    pub fn get(&mut self, scene: &str) -> Result<&ViewpointGraph> {
        if !self.graphs.contains_key(scene) {
            let p = scene_dir(&self.data, scene).join("viewpoints.json");
            let g: ViewpointGraph = read_json(&p).map_err(|e| e.to_string())?;
            self.graphs.insert(scene.to_string(), g);
        }
        Ok(&self.graphs[scene])
    }

    /// [`oracle_candidates`] in scene `scene`.
    pub fn oracle(
        &mut self,
        scene: &str,
        pose: &Pose,
        wp: &WaypointConfig,
    ) -> Result<Vec<Candidate>> {
        oracle_candidates(self.get(scene)?, pose, wp)
    }
}

/// The candidate at floor point `q` seen from `pose`, on the predictor's polar bins.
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

/// Oracle waypoints: the viewpoint graph's neighbours of the viewpoint nearest `pose` (CWP's
/// training targets), as candidates in `pose`'s ego frame.
pub fn oracle_candidates(
    g: &ViewpointGraph,
    pose: &Pose,
    wp: &WaypointConfig,
) -> Result<Vec<Candidate>> {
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

/// The shortest-path follower on low-level actions (the geodesic upper bound of the loop).
#[derive(Debug, Clone)]
pub struct ShortestPath {
    pub goal: [f64; 3],
    /// Never used: the follower has no map.
    map: TopoMap,
}

impl ShortestPath {
    pub fn new(goal: [f64; 3]) -> ShortestPath {
        ShortestPath {
            goal,
            map: TopoMap::new(1),
        }
    }
}

impl Navigator for ShortestPath {
    fn decide(&mut self, _sim: &mut dyn Simulator, _at: &DecisionPoint) -> Result<Option<NodeId>> {
        Err("the shortest-path follower acts on low-level actions".into())
    }
    fn map(&mut self) -> &mut TopoMap {
        &mut self.map
    }
    fn control(&self) -> Control {
        Control::Actions
    }
    fn act(&mut self, sim: &mut dyn Simulator) -> Result<Action> {
        Ok(sim.next_action(self.goal)?)
    }
}

/// A stable hash of an episode id (FNV-1a), to seed per-episode randomness.
pub fn fxhash(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)] // a panic is how a test fails
mod tests {
    //! The driver over [`FakeSimulator`]: motion and geodesics on a generated house's grid, no
    //! Python. The real bridge's own runs are the integration tests'.

    use std::path::PathBuf;
    use std::sync::OnceLock;

    use stbooster_scenes::episodes::{load_split, Episode};
    use stbooster_scenes::generate::{episodes_dir, generate, GenerateOptions};
    use stbooster_sim::{FakeSimulator, Panorama, Recording, SimConfig};

    use super::*;
    use crate::eval::run::{AgentKind, EvalConfig, Runner};

    fn data() -> &'static PathBuf {
        static DIR: OnceLock<PathBuf> = OnceLock::new();
        DIR.get_or_init(|| {
            let dir = tempfile::tempdir().unwrap().keep();
            let opts = GenerateOptions {
                seed: 5,
                train_houses: 1,
                val_unseen_houses: 1,
                test_houses: 1,
                train_paths_per_house: 1,
                val_seen_paths_per_house: 1,
                eval_paths_per_house: 3,
                aug_paths_per_house: 0,
                instructions_per_path: 1,
                val_select_houses: 1,
                ..GenerateOptions::default()
            };
            generate(&dir, &opts, &|_, _| {}).unwrap();
            dir
        })
    }

    fn episodes() -> Vec<Episode> {
        load_split(&episodes_dir(data()), "val_unseen")
            .unwrap()
            .episodes
    }

    fn sim() -> FakeSimulator {
        FakeSimulator::new(&SimConfig::default(), data(), Recording::default()).unwrap()
    }

    fn oracle_cfg() -> EvalConfig {
        EvalConfig {
            candidates: CandidateSource::Oracle,
            ..EvalConfig::default()
        }
    }

    /// Always the first ghost of the map (never STOP).
    struct FirstGhost {
        topo: TopoMap,
        graphs: ViewpointGraphs,
        scene: String,
        seen: Vec<DecisionPoint>,
    }

    impl Navigator for FirstGhost {
        fn decide(
            &mut self,
            _sim: &mut dyn Simulator,
            at: &DecisionPoint,
        ) -> Result<Option<NodeId>> {
            let c = self
                .graphs
                .oracle(&self.scene, &at.pose, &WaypointConfig::default())?;
            add_to_map(&mut self.topo, &at.pose, &c, at.step)?;
            self.seen.push(*at);
            Ok(self.topo.ghosts().first().copied())
        }
        fn map(&mut self) -> &mut TopoMap {
            &mut self.topo
        }
    }

    fn first_ghost(ep: &Episode) -> FirstGhost {
        FirstGhost {
            topo: TopoMap::new(1),
            graphs: ViewpointGraphs::new(data()),
            scene: ep.scene_id.clone(),
            seen: vec![],
        }
    }

    #[test]
    fn the_teacher_reaches_the_goals_on_oracle_waypoints_without_python() {
        let eps = episodes();
        assert!(eps.len() >= 3);
        let mut r = Runner::new(sim(), None, AgentKind::Teacher, oracle_cfg(), data()).unwrap();
        let recs: Vec<_> = eps.iter().map(|e| r.run_episode(e, &[])).collect();
        for rec in &recs {
            assert!(rec.error.is_none(), "{:?}", rec.error);
            assert!(rec.stopped && rec.actions.last() == Some(&0));
            assert_eq!(rec.trajectory.len(), rec.actions.len());
            assert!(rec.decisions.len() <= 15);
            // the last decision chose STOP, every other one a ghost
            let (last, rest) = rec.decisions.split_last().unwrap();
            assert!(last.chosen.is_none() && rest.iter().all(|d| d.chosen.is_some()));
        }
        let sr = recs.iter().filter(|r| r.success).count();
        assert!(sr * 3 >= recs.len() * 2, "teacher SR {sr}/{}", recs.len());
    }

    #[test]
    fn the_shortest_path_follower_stops_at_the_goal_and_random_runs_repeat() {
        let eps = episodes();
        let mut r =
            Runner::new(sim(), None, AgentKind::ShortestPath, oracle_cfg(), data()).unwrap();
        let rec = r.run_episode(&eps[0], &[]);
        assert!(rec.error.is_none() && rec.stopped && rec.success, "{rec:?}");
        assert!(rec.decisions.is_empty());
        assert_eq!(rec.trajectory.len(), rec.actions.len());
        let cfg = EvalConfig {
            seed: 9,
            ..oracle_cfg()
        };
        let run = || {
            let mut r = Runner::new(sim(), None, AgentKind::Random, cfg.clone(), data()).unwrap();
            eps.iter()
                .map(|e| r.run_episode(e, &[]))
                .collect::<Vec<_>>()
        };
        assert_eq!(run(), run());
    }

    #[test]
    fn the_last_decision_is_forced_to_stop_and_the_action_budget_holds() {
        let ep = &episodes()[0];
        let mut s = sim();
        s.reset(ep).unwrap();
        let mut nav = first_ghost(ep);
        let limits = Limits {
            max_decisions: 3,
            max_actions: 500,
            stop_when_spent: true,
        };
        let out = drive(&mut s, &mut nav, limits).unwrap();
        assert_eq!(out.decisions, 3);
        assert!(out.stopped);
        assert_eq!(out.actions.last(), Some(&Action::Stop));
        assert_eq!(out.positions.len() + 1, out.actions.len());
        assert_eq!(
            nav.seen.iter().map(|d| d.last).collect::<Vec<_>>(),
            [false, false, true]
        );
        // a budget of 5 actions runs out in the first walk: no STOP, 5 moves
        s.reset(ep).unwrap();
        let mut nav = first_ghost(ep);
        let limits = Limits {
            max_decisions: 15,
            max_actions: 5,
            stop_when_spent: true,
        };
        let out = drive(&mut s, &mut nav, limits).unwrap();
        assert!(!out.stopped);
        assert_eq!(out.actions.len(), 5);
        assert_eq!(out.decisions, 1);
    }

    #[test]
    fn a_navigator_that_needs_panoramas_gets_a_clear_error_from_an_empty_recording() {
        let ep = &episodes()[0];
        let mut s = sim();
        s.reset(ep).unwrap();
        let mut p = Panorama::new(s.config());
        let e = s.panorama(&mut p).unwrap_err().to_string();
        assert!(e.contains("no panorama was recorded at this pose"), "{e}");
    }

    /// The fake refuses an episode whose positions lie off its scene, as the bridge does (one
    /// check, `stbooster_sim::sim::check_inside_scene`), instead of measuring or walking them.
    #[test]
    fn the_fake_refuses_an_episode_off_its_scene_as_the_bridge_does() {
        let mut ep = episodes()[0].clone();
        ep.goals[0].position[0] = 1e308;
        let e = sim().reset(&ep).unwrap_err().to_string();
        assert!(e.contains("outside the scene"), "{e}");
    }
}
