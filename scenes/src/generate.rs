//! `stbooster scenes generate`: the embedded default data set. Houses, navigation grids and
//! viewpoint graphs per scene; reference paths, instructions, R2R-CE episode files and dense
//! ground truth per split. Everything derives from one seed, houses are built in parallel and
//! gathered in index order, and files are written with stable formatting, so the same seed gives
//! byte-identical files.
//!
//! Every part of a house that a split depends on is drawn from its own seeded stream, so that a
//! later addition moves no byte of an earlier split: the original path stream (train's paths as
//! first drawn, then val_seen's, in the train houses; the paths of a val_unseen / test house), the
//! shared-start stream (train's and train_aug's paths when they share start poses), the look
//! stream (a train house's floors and walls) and the val_select houses, numbered from their own
//! range. val_seen, val_unseen and test are therefore byte-identical to the set generator
//! version 1 made with the same options (a test holds their SHA-256 for the default set).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::atomic::write_atomic;
use crate::episodes::{
    split_paths, tokenize, write_json, Episode, EpisodeFile, EpisodeInfo, Goal, GroundTruth, Id,
    Instruction, Vocab,
};
use crate::error::{Result, SceneError};
use crate::geometry::{heading_to_quat, r4, wrap_angle, P2};
use crate::instructions;
use crate::layout::House;
use crate::mjcf::house_mjcf;
use crate::navgrid::{Action, NavGrid};
use crate::viewpoints::ViewpointGraph;

/// Version of the generator; part of the manifest so stale data is regenerated.
/// Version 2: shared start poses in train / train_aug, per-house looks in the train houses, the
/// val_select split, and eval houses that stay put whatever `--train-houses` is.
pub const GENERATOR_VERSION: u32 = 2;

/// The splits, in R2R-CE's names, then `train_aug`: further sampled paths and instructions in the
/// train houses, the role R2R's augmented data (PREVALENT) plays in pretraining, and `val_select`:
/// houses of their own, never reported, for choosing checkpoints. The last two draw from streams
/// of their own, so adding them changes none of the others.
pub const SPLITS: [&str; 6] = [
    "train",
    "val_seen",
    "val_unseen",
    "test",
    "train_aug",
    "val_select",
];

/// The augmentation split of [`SPLITS`].
pub const TRAIN_AUG: &str = "train_aug";

/// The checkpoint-selection split of [`SPLITS`]: unseen houses, none of them a train, val_unseen
/// or test house, drawn as val_unseen's are (the canonical look, paths without shared starts).
pub const VAL_SELECT: &str = "val_select";

/// The val_unseen and test houses follow the first this-many train houses (the default set's
/// 48), or all of them when there are fewer, so that they are the same houses for every larger
/// `--train-houses`: results at 48, 250 or 1,000 train houses are paired on the same episodes.
pub const EVAL_AFTER_TRAIN_HOUSES: usize = 48;
/// House index (and `house_NNNN` scene id) of the first val_select house.
pub const VAL_SELECT_FIRST_INDEX: usize = 5_000;
/// House index of train house number [`EVAL_AFTER_TRAIN_HOUSES`] (the 49th) and on.
pub const EXTRA_TRAIN_FIRST_INDEX: usize = 10_000;

/// Goals per shared start pose, at least and at most.
pub const SHARED_GOALS: (usize, usize) = (2, 4);
/// Goals of one shared start are farther apart than this (the success radius), in metres.
pub const SHARED_GOAL_SEPARATION_M: f64 = 3.0;

/// Salts of the house's own streams (XORed into its seed).
const PATH_STREAM: u64 = 0xA11CE;
const SHARED_STREAM: u64 = 0x5_4A2E_D000;
const LOOK_STREAM: u64 = 0x100C_0000_0000;

/// What to generate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GenerateOptions {
    pub seed: u64,
    pub train_houses: usize,
    pub val_unseen_houses: usize,
    pub test_houses: usize,
    /// Reference paths per train house for `train`.
    pub train_paths_per_house: usize,
    /// Further reference paths per train house for `val_seen`.
    pub val_seen_paths_per_house: usize,
    /// Reference paths per val_unseen / test house.
    pub eval_paths_per_house: usize,
    /// Further reference paths per train house for `train_aug` (0: an empty split; absent in a
    /// manifest written before the split existed, which is 0).
    #[serde(default)]
    pub aug_paths_per_house: usize,
    /// Phrasings (episodes) per reference path, as R2R's three.
    pub instructions_per_path: usize,
    /// Train and train_aug paths share start poses: most start poses (position and heading) lead
    /// to 2–4 goals in different rooms, each path with its own instructions, so that only the
    /// words tell them apart (absent in a version-1 manifest: false, one path per start).
    #[serde(default)]
    pub shared_starts: bool,
    /// Every train house draws its own floor material and colours and wall paint per room kind
    /// (val_seen shares the train houses' looks; val_unseen, test and val_select houses keep each
    /// kind's canonical look). Absent in a version-1 manifest: false.
    #[serde(default)]
    pub train_appearance: bool,
    /// Houses of the `val_select` split (absent: 0, an empty split).
    #[serde(default)]
    pub val_select_houses: usize,
    /// Reference paths per val_select house.
    #[serde(default)]
    pub val_select_paths_per_house: usize,
    pub cell_size_m: f64,
    pub agent_radius_m: f64,
    /// Worker threads.
    #[serde(skip)]
    pub threads: usize,
}

impl Default for GenerateOptions {
    fn default() -> Self {
        GenerateOptions {
            seed: 7,
            train_houses: 48,
            val_unseen_houses: 12,
            test_houses: 12,
            train_paths_per_house: 8,
            val_seen_paths_per_house: 1,
            eval_paths_per_house: 4,
            aug_paths_per_house: 16,
            instructions_per_path: 3,
            shared_starts: true,
            train_appearance: true,
            val_select_houses: 10,
            val_select_paths_per_house: 4,
            cell_size_m: 0.05,
            agent_radius_m: 0.1,
            threads: 2,
        }
    }
}

impl GenerateOptions {
    /// Houses of every split.
    pub fn total_houses(&self) -> usize {
        self.train_houses + self.val_unseen_houses + self.test_houses + self.val_select_houses
    }

    /// Every house to build: its index (seed and scene id) and its split, in index order of the
    /// splits: train, val_unseen, test, val_select.
    fn house_jobs(&self) -> Result<Vec<(usize, &'static str)>> {
        let base = self.train_houses.min(EVAL_AFTER_TRAIN_HOUSES);
        if base + self.val_unseen_houses + self.test_houses > VAL_SELECT_FIRST_INDEX
            || self.val_select_houses > EXTRA_TRAIN_FIRST_INDEX - VAL_SELECT_FIRST_INDEX
        {
            return Err(SceneError::Generation(format!(
                "val_unseen_houses + test_houses = {} and val_select_houses = {} must stay under {} and {}",
                self.val_unseen_houses + self.test_houses,
                self.val_select_houses,
                VAL_SELECT_FIRST_INDEX - base,
                EXTRA_TRAIN_FIRST_INDEX - VAL_SELECT_FIRST_INDEX
            )));
        }
        let mut jobs = Vec::with_capacity(self.total_houses());
        for k in 0..self.train_houses {
            let index = if k < EVAL_AFTER_TRAIN_HOUSES {
                k
            } else {
                EXTRA_TRAIN_FIRST_INDEX + k - EVAL_AFTER_TRAIN_HOUSES
            };
            jobs.push((index, "train"));
        }
        for j in 0..self.val_unseen_houses {
            jobs.push((base + j, "val_unseen"));
        }
        for j in 0..self.test_houses {
            jobs.push((base + self.val_unseen_houses + j, "test"));
        }
        for j in 0..self.val_select_houses {
            jobs.push((VAL_SELECT_FIRST_INDEX + j, VAL_SELECT));
        }
        Ok(jobs)
    }
}

/// `data/MANIFEST.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub generator_version: u32,
    pub options: GenerateOptions,
    pub splits: Vec<SplitCount>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SplitCount {
    pub split: String,
    pub houses: usize,
    pub trajectories: usize,
    pub episodes: usize,
    /// Distinct start poses (scene, position, heading) of the split's paths.
    #[serde(default)]
    pub start_poses: usize,
    /// Start poses that lead to two goals or more.
    #[serde(default)]
    pub shared_start_poses: usize,
}

/// Where a scene lives under a data directory.
pub fn scene_dir(data: &Path, scene_id: &str) -> PathBuf {
    data.join("scenes").join(scene_id)
}

pub fn episodes_dir(data: &Path) -> PathBuf {
    data.join("episodes")
}

pub fn manifest_path(data: &Path) -> PathBuf {
    data.join("MANIFEST.json")
}

/// Reads the manifest of a data directory, if there is one.
pub fn read_manifest(data: &Path) -> Option<Manifest> {
    crate::episodes::read_json(&manifest_path(data)).ok()
}

#[derive(Clone)]
struct PathSample {
    vps: Vec<usize>,
    heading: f64,
    geodesic: f64,
}

struct HouseOut {
    index: usize,
    house: House,
    graph: ViewpointGraph,
    /// Paths per split name.
    paths: Vec<SplitPaths>,
    /// Train's paths as the original path stream draws them (the same as `paths`' train when
    /// starts are not shared): how many, and their phrasings, which fix val_seen / val_unseen /
    /// test's trajectory ids and word vocabulary.
    original_train: (usize, Vec<Vec<String>>),
}

/// One split's reference paths in a house: the samples, their phrasings and dense ground truth.
type SplitPaths = (
    &'static str,
    Vec<PathSample>,
    Vec<Vec<String>>,
    Vec<GroundTruthDraft>,
);

struct GroundTruthDraft {
    locations: Vec<[f64; 3]>,
    actions: Vec<i64>,
}

fn house_seed(seed: u64, index: usize) -> u64 {
    // splitmix64
    let mut z = seed.wrapping_add((index as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Samples up to `n` distinct reference paths (4–7 viewpoints, geodesic 5–20 m, ending in another
/// room), avoiding the start/goal pairs in `taken`.
fn sample_paths(
    house: &House,
    graph: &ViewpointGraph,
    grid: &mut NavGrid,
    n: usize,
    taken: &mut Vec<(usize, usize)>,
    rng: &mut ChaCha8Rng,
) -> Vec<PathSample> {
    let nv = graph.viewpoints.len();
    let mut out = vec![];
    if nv < 4 {
        return out;
    }
    for _ in 0..n * 60 {
        if out.len() >= n {
            break;
        }
        let s = rng.gen_range(0..nv);
        let t = rng.gen_range(0..nv);
        if s == t || taken.contains(&(s, t)) || taken.contains(&(t, s)) {
            continue;
        }
        if graph.viewpoints[s].door || graph.viewpoints[t].door {
            continue;
        }
        let (ps, pt) = (graph.p2(s), graph.p2(t));
        if house.room_at(ps) == house.room_at(pt) {
            continue;
        }
        let Some(vps) = graph.shortest_path(s, t) else {
            continue;
        };
        if !(4..=7).contains(&vps.len()) {
            continue;
        }
        let geodesic = grid.geodesic_distance(ps, pt);
        if !(5.0..=20.0).contains(&geodesic) {
            continue;
        }
        taken.push((s, t));
        let heading = wrap_angle(rng.gen_range(-std::f64::consts::PI..std::f64::consts::PI));
        out.push(PathSample {
            vps,
            heading: r4(heading),
            geodesic: r4(geodesic),
        });
    }
    out
}

/// A goal viewpoint, the shortest path to it (viewpoints) and its geodesic length.
type GoalPath = (usize, Vec<usize>, f64);

/// The phrasings of each of a split's paths.
type Phrasings = Vec<Vec<String>>;

/// Up to `want` goals for paths from viewpoint `s`: not a doorway, in a room of their own (not
/// the start's, not one of `ends`'), more than [`SHARED_GOAL_SEPARATION_M`] from every goal in
/// `ends`, with the shortest path's constraints of [`sample_paths`], and not a pair in `taken`.
/// Candidates are tried in a random order. Returns `(goal, viewpoints, geodesic)` each.
#[allow(clippy::too_many_arguments)] // the sampler's state, passed as sample_paths passes it
fn goals_from(
    house: &House,
    graph: &ViewpointGraph,
    grid: &mut NavGrid,
    s: usize,
    want: usize,
    ends: &[usize],
    taken: &[(usize, usize)],
    rng: &mut ChaCha8Rng,
) -> Vec<GoalPath> {
    let nv = graph.viewpoints.len();
    let mut order: Vec<usize> = (0..nv).collect();
    order.shuffle(rng);
    let ps = graph.p2(s);
    let start_room = house.room_at(ps);
    let mut rooms: Vec<Option<usize>> = ends.iter().map(|&t| house.room_at(graph.p2(t))).collect();
    let mut ends = ends.to_vec();
    let mut out = vec![];
    for t in order {
        if out.len() >= want {
            break;
        }
        if t == s || graph.viewpoints[t].door || taken.contains(&(s, t)) || taken.contains(&(t, s))
        {
            continue;
        }
        let pt = graph.p2(t);
        let room = house.room_at(pt);
        if room == start_room || rooms.contains(&room) {
            continue;
        }
        if ends
            .iter()
            .any(|&e| (graph.p2(e) - pt).norm() <= SHARED_GOAL_SEPARATION_M)
        {
            continue;
        }
        let Some(vps) = graph.shortest_path(s, t) else {
            continue;
        };
        if !(4..=7).contains(&vps.len()) {
            continue;
        }
        let geodesic = grid.geodesic_distance(ps, pt);
        if !(5.0..=20.0).contains(&geodesic) {
            continue;
        }
        rooms.push(room);
        ends.push(t);
        out.push((t, vps, r4(geodesic)));
    }
    out
}

/// Samples up to `n` reference paths (the constraints of [`sample_paths`]) in groups that share
/// a start pose, position and heading: each group is one start viewpoint and 2–4 goals in
/// different rooms, more than the success radius apart, so that from the same first panorama
/// only the instruction says where to go. A start with fewer than two goals is redrawn; only
/// when a house offers no more groups (or one path is left over and no group can take it) does
/// a start get a single goal. Groups are consecutive in the result.
fn sample_shared_paths(
    house: &House,
    graph: &ViewpointGraph,
    grid: &mut NavGrid,
    n: usize,
    taken: &mut Vec<(usize, usize)>,
    rng: &mut ChaCha8Rng,
) -> Vec<PathSample> {
    let nv = graph.viewpoints.len();
    // (start, heading, goals with their paths)
    let mut groups: Vec<(usize, f64, Vec<GoalPath>)> = vec![];
    if nv < 4 || n == 0 {
        return vec![];
    }
    let mut count = 0;
    let attempts = n * 30;
    for attempt in 0..attempts {
        let remaining = n - count;
        if remaining == 0 {
            break;
        }
        if remaining == 1 {
            // one path left: a goal more for a group that has room for it
            let mut placed = false;
            for g in groups.iter_mut().filter(|g| g.2.len() < SHARED_GOALS.1) {
                let ends: Vec<usize> = g.2.iter().map(|e| e.0).collect();
                if let Some(e) = goals_from(house, graph, grid, g.0, 1, &ends, taken, rng).pop() {
                    taken.push((g.0, e.0));
                    g.2.push(e);
                    placed = true;
                    break;
                }
            }
            if placed {
                count += 1;
                continue;
            }
        }
        let s = rng.gen_range(0..nv);
        if graph.viewpoints[s].door || groups.iter().any(|g| g.0 == s) {
            continue;
        }
        let want = rng
            .gen_range(SHARED_GOALS.0..=SHARED_GOALS.1)
            .min(remaining);
        // singles only in the last third of the attempts, or for the one path left over
        let least = if remaining == 1 || attempt >= attempts * 2 / 3 {
            1
        } else {
            SHARED_GOALS.0
        };
        let goals = goals_from(house, graph, grid, s, want, &[], taken, rng);
        if goals.len() < least {
            continue;
        }
        let heading = r4(wrap_angle(
            rng.gen_range(-std::f64::consts::PI..std::f64::consts::PI),
        ));
        for g in &goals {
            taken.push((s, g.0));
        }
        count += goals.len();
        groups.push((s, heading, goals));
    }
    groups
        .into_iter()
        .flat_map(|(_, heading, goals)| {
            goals.into_iter().map(move |(_, vps, geodesic)| PathSample {
                vps,
                heading,
                geodesic,
            })
        })
        .collect()
}

/// `per_path` phrasings of each sample, drawn from `rng`.
fn phrase(
    house: &House,
    graph: &ViewpointGraph,
    samples: &[PathSample],
    per_path: usize,
    rng: &mut ChaCha8Rng,
) -> Vec<Vec<String>> {
    samples
        .iter()
        .map(|s| {
            let pts: Vec<P2> = s.vps.iter().map(|&v| graph.p2(v)).collect();
            instructions::generate(house, &pts, s.heading, per_path, rng)
        })
        .collect()
}

/// Dense low-level ground truth: the follower walks the reference path viewpoint by viewpoint
/// on the grid, recording every position (start included) and action, STOP last.
pub fn dense_ground_truth(
    grid: &mut NavGrid,
    points: &[P2],
    heading: f64,
) -> (Vec<[f64; 3]>, Vec<i64>) {
    let turn = 15f64.to_radians();
    let mut p = points[0];
    let mut h = heading;
    let mut locations = vec![[r4(p.x), 0.0, r4(p.y)]];
    let mut actions = vec![];
    'outer: for (k, &sub) in points.iter().enumerate().skip(1) {
        let last = k == points.len() - 1;
        let mut guard = 0;
        loop {
            guard += 1;
            if actions.len() >= 499 || guard > 300 {
                break 'outer;
            }
            let a = grid.next_action(p, h, sub, turn, if last { 0.2 } else { 0.35 });
            match a {
                Action::Stop => break,
                Action::TurnLeft => h = wrap_angle(h + turn),
                Action::TurnRight => h = wrap_angle(h - turn),
                Action::Forward => p = grid.kinematic_forward(p, h, 0.25).0,
            }
            actions.push(a.code() as i64);
            locations.push([r4(p.x), 0.0, r4(p.y)]);
        }
    }
    actions.push(Action::Stop.code() as i64);
    locations.push([r4(p.x), 0.0, r4(p.y)]);
    (locations, actions)
}

fn build_house(opts: &GenerateOptions, index: usize, split_of_house: &'static str) -> HouseOut {
    let seed = house_seed(opts.seed, index);
    let scene_id = format!("house_{index:04}");
    let mut house = House::generate(&scene_id, seed);
    let train = split_of_house == "train";
    if train && opts.train_appearance {
        house.draw_appearance(&mut ChaCha8Rng::seed_from_u64(seed ^ LOOK_STREAM));
    }
    let mut grid = NavGrid::rasterize(
        house.footprint,
        &house.obstacles(),
        opts.cell_size_m,
        opts.agent_radius_m,
        0.25,
    );
    let graph = ViewpointGraph::build(&house, &grid, seed);
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ PATH_STREAM);
    let mut taken = vec![];
    let per = opts.instructions_per_path;
    let mut drawn: Vec<(&'static str, Vec<PathSample>, Phrasings)> = vec![];
    let mut original_train = (0, vec![]);
    if train {
        // The original stream: train's paths, then val_seen's, then (without shared starts)
        // train_aug's, as generator version 1 drew them.
        let first = sample_paths(
            &house,
            &graph,
            &mut grid,
            opts.train_paths_per_house,
            &mut taken,
            &mut rng,
        );
        let first_texts = phrase(&house, &graph, &first, per, &mut rng);
        let seen = sample_paths(
            &house,
            &graph,
            &mut grid,
            opts.val_seen_paths_per_house,
            &mut taken,
            &mut rng,
        );
        let seen_texts = phrase(&house, &graph, &seen, per, &mut rng);
        original_train = (first.len(), first_texts.clone());
        if opts.shared_starts {
            // train and train_aug from the shared-start stream, avoiding val_seen's pairs
            let mut srng = ChaCha8Rng::seed_from_u64(seed ^ SHARED_STREAM);
            let mut shared_taken: Vec<(usize, usize)> = seen
                .iter()
                .filter_map(|p| Some((*p.vps.first()?, *p.vps.last()?)))
                .collect();
            let tr = sample_shared_paths(
                &house,
                &graph,
                &mut grid,
                opts.train_paths_per_house,
                &mut shared_taken,
                &mut srng,
            );
            let tr_texts = phrase(&house, &graph, &tr, per, &mut srng);
            let aug = sample_shared_paths(
                &house,
                &graph,
                &mut grid,
                opts.aug_paths_per_house,
                &mut shared_taken,
                &mut srng,
            );
            let aug_texts = phrase(&house, &graph, &aug, per, &mut srng);
            drawn.push(("train", tr, tr_texts));
            drawn.push(("val_seen", seen, seen_texts));
            drawn.push((TRAIN_AUG, aug, aug_texts));
        } else {
            let aug = sample_paths(
                &house,
                &graph,
                &mut grid,
                opts.aug_paths_per_house,
                &mut taken,
                &mut rng,
            );
            let aug_texts = phrase(&house, &graph, &aug, per, &mut rng);
            drawn.push(("train", first, first_texts));
            drawn.push(("val_seen", seen, seen_texts));
            drawn.push((TRAIN_AUG, aug, aug_texts));
        }
    } else {
        let n = if split_of_house == VAL_SELECT {
            opts.val_select_paths_per_house
        } else {
            opts.eval_paths_per_house
        };
        let samples = sample_paths(&house, &graph, &mut grid, n, &mut taken, &mut rng);
        let texts = phrase(&house, &graph, &samples, per, &mut rng);
        drawn.push((split_of_house, samples, texts));
    }
    let paths = drawn
        .into_iter()
        .map(|(split, samples, texts)| {
            let gts = samples
                .iter()
                .map(|s| {
                    let pts: Vec<P2> = s.vps.iter().map(|&v| graph.p2(v)).collect();
                    let (locations, actions) = dense_ground_truth(&mut grid, &pts, s.heading);
                    GroundTruthDraft { locations, actions }
                })
                .collect();
            (split, samples, texts, gts)
        })
        .collect();
    HouseOut {
        index,
        house,
        graph,
        paths,
        original_train,
    }
}

fn write_scene(data: &Path, h: &HouseOut, opts: &GenerateOptions) -> Result<()> {
    let dir = scene_dir(data, &h.house.scene_id);
    std::fs::create_dir_all(&dir).map_err(|e| SceneError::io(&dir, e))?;
    write_atomic(&dir.join("house.xml"), house_mjcf(&h.house).as_bytes())?;
    write_json(&dir.join("house.json"), &h.house)?;
    write_json(&dir.join("viewpoints.json"), &h.graph)?;
    let grid = NavGrid::rasterize(
        h.house.footprint,
        &h.house.obstacles(),
        opts.cell_size_m,
        opts.agent_radius_m,
        0.25,
    );
    grid.save(&dir)
}

/// Generates the whole data set into `data`, returning its manifest.
pub fn generate(
    data: &Path,
    opts: &GenerateOptions,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<Manifest> {
    let jobs = opts.house_jobs()?;
    let total = jobs.len();
    if total == 0 {
        return Err(SceneError::Generation("no houses requested".into()));
    }
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let mut outs: Vec<HouseOut> = Vec::with_capacity(total);
    let results: Vec<Result<Vec<HouseOut>>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..opts.threads.max(1))
            .map(|_| {
                scope.spawn(|| -> Result<Vec<HouseOut>> {
                    let mut mine = vec![];
                    loop {
                        let i = next.fetch_add(1, Ordering::SeqCst);
                        let Some(&(index, split)) = jobs.get(i) else {
                            break;
                        };
                        let h = build_house(opts, index, split);
                        write_scene(data, &h, opts)?;
                        mine.push(h);
                        progress(done.fetch_add(1, Ordering::SeqCst) + 1, total);
                    }
                    Ok(mine)
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(SceneError::Generation("a worker panicked".into())))
            })
            .collect()
    });
    for r in results {
        outs.extend(r?);
    }
    // the job order: train, val_unseen, test, val_select (not the index order: extra train
    // houses have the highest indices)
    let rank: std::collections::HashMap<usize, usize> = jobs
        .iter()
        .enumerate()
        .map(|(rank, &(index, _))| (index, rank))
        .collect();
    outs.sort_by_key(|h| rank.get(&h.index).copied().unwrap_or(usize::MAX));

    // The word vocabulary of val_seen, val_unseen and test: over the instructions of train as the
    // original stream draws it and of those three splits (version 1's vocabulary, so that their
    // files keep every byte). Train, train_aug and val_select use it with train's own words that
    // it lacks appended, every other word keeping its id: R2R's convention of a vocabulary from
    // the training data, words outside it `<UNK>`.
    let mut words: Vec<String> = vec![];
    let mut train_words: Vec<String> = vec![];
    for h in &outs {
        for t in h.original_train.1.iter().flatten() {
            words.extend(tokenize(t));
        }
        for (split, _, texts, _) in &h.paths {
            let into = match *split {
                "val_seen" | "val_unseen" | "test" => &mut words,
                "train" => &mut train_words,
                _ => continue,
            };
            for t in texts.iter().flatten() {
                into.extend(tokenize(t));
            }
        }
    }
    let vocab = Vocab::build(words.iter().map(String::as_str));
    let train_vocab = vocab.extended(train_words.iter().map(String::as_str));

    // Trajectory ids, one sequence over the splits: the original stream's train paths (the ids of
    // train when starts are not shared), val_seen, val_unseen and test as in version 1, then
    // val_select, then train's paths when they share starts, then train_aug. So val_select's ids
    // depend on neither train nor train_aug, and train's not on train_aug.
    let count_of = |split: &str| -> usize {
        outs.iter()
            .flat_map(|h| h.paths.iter())
            .filter(|p| p.0 == split)
            .map(|p| p.1.len())
            .sum()
    };
    let original_train: usize = outs.iter().map(|h| h.original_train.0).sum();
    let mut first_id = std::collections::HashMap::new();
    first_id.insert("train", 0);
    let mut next_id = original_train as i64;
    for split in [
        "val_seen",
        "val_unseen",
        "test",
        VAL_SELECT,
        "train",
        TRAIN_AUG,
    ] {
        if split == "train" && !opts.shared_starts {
            continue;
        }
        first_id.insert(split, next_id);
        next_id += count_of(split) as i64;
    }

    let mut counts = vec![];
    for split in SPLITS {
        let split_vocab = match split {
            "val_seen" | "val_unseen" | "test" => &vocab,
            _ => &train_vocab,
        };
        let mut trajectory_id = first_id.get(split).copied().unwrap_or(0);
        let mut episodes = vec![];
        let mut gt = std::collections::BTreeMap::new();
        let mut houses = 0;
        let mut trajectories = 0;
        // (scene, start viewpoint, heading bits) -> distinct goal viewpoints
        let mut starts: std::collections::BTreeMap<(String, usize, u64), Vec<usize>> =
            std::collections::BTreeMap::new();
        for h in &outs {
            let mut used = false;
            for (s, samples, texts, gts) in &h.paths {
                if *s != split {
                    continue;
                }
                for ((sample, phrasings), g) in samples.iter().zip(texts).zip(gts) {
                    used = true;
                    trajectory_id += 1;
                    trajectories += 1;
                    let (Some(&first), Some(&last)) = (sample.vps.first(), sample.vps.last())
                    else {
                        continue; // paths have ≥ 4 viewpoints
                    };
                    let goals = starts
                        .entry((h.house.scene_id.clone(), first, sample.heading.to_bits()))
                        .or_default();
                    if !goals.contains(&last) {
                        goals.push(last);
                    }
                    let reference_path: Vec<[f64; 3]> = sample
                        .vps
                        .iter()
                        .map(|&v| h.graph.viewpoints[v].position)
                        .collect();
                    let goal = h.graph.viewpoints[last].position;
                    for text in phrasings {
                        let episode_id = episodes.len() as i64 + 1;
                        episodes.push(Episode {
                            episode_id: Id::Int(episode_id),
                            trajectory_id: Id::Int(trajectory_id),
                            scene_id: h.house.scene_id.clone(),
                            start_position: reference_path[0],
                            start_rotation: heading_to_quat(sample.heading).map(r4_rot),
                            info: EpisodeInfo {
                                geodesic_distance: sample.geodesic,
                            },
                            goals: vec![Goal {
                                position: goal,
                                radius: Some(3.0),
                            }],
                            instruction: Instruction {
                                instruction_text: text.clone(),
                                instruction_tokens: split_vocab.encode(text, 200),
                            },
                            reference_path: reference_path.clone(),
                        });
                        gt.insert(
                            episode_id.to_string(),
                            GroundTruth {
                                locations: g.locations.clone(),
                                actions: g.actions.clone(),
                                forward_steps: g
                                    .actions
                                    .iter()
                                    .filter(|&&a| a == Action::Forward.code() as i64)
                                    .count(),
                            },
                        );
                    }
                }
            }
            houses += used as usize;
        }
        let (ep_path, gt_path) = split_paths(&episodes_dir(data), split);
        counts.push(SplitCount {
            split: split.to_string(),
            houses,
            trajectories,
            episodes: episodes.len(),
            start_poses: starts.len(),
            shared_start_poses: starts.values().filter(|g| g.len() >= 2).count(),
        });
        write_json(
            &ep_path,
            &EpisodeFile {
                episodes,
                instruction_vocab: Some(split_vocab.clone()),
            },
        )?;
        write_json(&gt_path, &gt)?;
    }
    let manifest = Manifest {
        generator_version: GENERATOR_VERSION,
        options: opts.clone(),
        splits: counts,
    };
    let text = serde_json::to_string_pretty(&manifest)
        .map_err(|e| SceneError::Generation(e.to_string()))?;
    write_atomic(&manifest_path(data), (text + "\n").as_bytes())?;
    Ok(manifest)
}

/// Quaternion components rounded to 8 decimals (unit norm kept to 1e-8).
fn r4_rot(v: f64) -> f64 {
    (v * 1e8).round() / 1e8
}
