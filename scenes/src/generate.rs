//! `stbooster scenes generate`: the embedded default data set. Houses, navigation grids and
//! viewpoint graphs per scene; reference paths, instructions, R2R-CE episode files and dense
//! ground truth per split. Everything derives from one seed, houses are built in parallel and
//! gathered in index order, and files are written with stable formatting, so the same seed gives
//! byte-identical files.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::episodes::{
    split_paths, tokenize, write_atomic, write_json, Episode, EpisodeFile, EpisodeInfo, Goal,
    GroundTruth, Id, Instruction, Vocab,
};
use crate::error::{Result, SceneError};
use crate::geometry::{heading_to_quat, r4, wrap_angle, P2};
use crate::instructions;
use crate::layout::House;
use crate::mjcf::house_mjcf;
use crate::navgrid::{Action, NavGrid};
use crate::viewpoints::ViewpointGraph;

/// Version of the generator; part of the manifest so stale data is regenerated.
pub const GENERATOR_VERSION: u32 = 1;

/// The splits, in R2R-CE's names, then `train_aug`: further sampled paths and instructions in the
/// train houses, the role R2R's augmented data (PREVALENT) plays in pretraining. It comes last
/// and draws after the other splits, so adding it changes none of them.
pub const SPLITS: [&str; 5] = ["train", "val_seen", "val_unseen", "test", "train_aug"];

/// The augmentation split of [`SPLITS`].
pub const TRAIN_AUG: &str = "train_aug";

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
            cell_size_m: 0.05,
            agent_radius_m: 0.1,
            threads: 2,
        }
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
    let house = House::generate(&scene_id, seed);
    let mut grid = NavGrid::rasterize(
        house.footprint,
        &house.obstacles(),
        opts.cell_size_m,
        opts.agent_radius_m,
        0.25,
    );
    let graph = ViewpointGraph::build(&house, &grid, seed);
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xA11CE);
    let mut taken = vec![];
    let plan: Vec<(&'static str, usize)> = if split_of_house == "train" {
        vec![
            ("train", opts.train_paths_per_house),
            ("val_seen", opts.val_seen_paths_per_house),
            (TRAIN_AUG, opts.aug_paths_per_house),
        ]
    } else {
        vec![(split_of_house, opts.eval_paths_per_house)]
    };
    let mut paths = vec![];
    for (split, n) in plan {
        let samples = sample_paths(&house, &graph, &mut grid, n, &mut taken, &mut rng);
        let mut texts = vec![];
        let mut gts = vec![];
        for s in &samples {
            let pts: Vec<P2> = s.vps.iter().map(|&v| graph.p2(v)).collect();
            texts.push(instructions::generate(
                &house,
                &pts,
                s.heading,
                opts.instructions_per_path,
                &mut rng,
            ));
            let (locations, actions) = dense_ground_truth(&mut grid, &pts, s.heading);
            gts.push(GroundTruthDraft { locations, actions });
        }
        paths.push((split, samples, texts, gts));
    }
    HouseOut {
        index,
        house,
        graph,
        paths,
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
    let total = opts.train_houses + opts.val_unseen_houses + opts.test_houses;
    if total == 0 {
        return Err(SceneError::Generation("no houses requested".into()));
    }
    let split_of = |i: usize| -> &'static str {
        if i < opts.train_houses {
            "train"
        } else if i < opts.train_houses + opts.val_unseen_houses {
            "val_unseen"
        } else {
            "test"
        }
    };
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
                        if i >= total {
                            break;
                        }
                        let h = build_house(opts, i, split_of(i));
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
    outs.sort_by_key(|h| h.index);

    // Vocabulary over every instruction of every split but the augmentation (so that adding it
    // changes no token of the others; its words are the same templates' anyway).
    let mut words: Vec<String> = vec![];
    for h in &outs {
        for (_, _, texts, _) in h.paths.iter().filter(|p| p.0 != TRAIN_AUG) {
            for t in texts.iter().flatten() {
                words.extend(tokenize(t));
            }
        }
    }
    let vocab = Vocab::build(words.iter().map(String::as_str));

    let mut counts = vec![];
    let mut trajectory_id = 0i64;
    for split in SPLITS {
        let mut episodes = vec![];
        let mut gt = std::collections::BTreeMap::new();
        let mut houses = 0;
        let mut trajectories = 0;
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
                    let reference_path: Vec<[f64; 3]> = sample
                        .vps
                        .iter()
                        .map(|&v| h.graph.viewpoints[v].position)
                        .collect();
                    let goal = *reference_path.last().expect("paths have ≥ 4 viewpoints");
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
                                instruction_tokens: vocab.encode(text, 200),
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
        });
        write_json(
            &ep_path,
            &EpisodeFile {
                episodes,
                instruction_vocab: Some(vocab.clone()),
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
