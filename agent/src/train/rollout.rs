//! The teacher (SPEC §4), the GAHP target's next reference waypoint, and pretraining's data:
//! teacher-forced rollouts of train episodes whose encoder outputs are cached on disk once.
//!
//! The cache lives under `cache_dir/<encoder key>/`: the key hashes the encoders' config, the
//! simulator's camera config and the weights of every frozen encoder that feeds the features (the
//! depth encoder and the waypoint predictor, which `train-waypoints` trains first), so a retrained
//! depth encoder never reads stale features. `features/<scene>/<pose>.safetensors` holds one
//! panorama's encoded observation (pose quantised to 1 mm and 10⁻⁴ rad), `rollouts/<split>.jsonl`
//! one line per episode (its decisions: pose, the predictor's candidates, the teacher's choice, the
//! next reference waypoint), appended as each episode is recorded, so an interrupted build resumes.
//! Several processes (MPI ranks) build one cache at once by houses ([`build_rollouts_part`]), each
//! appending to its own `rollouts/v2/<split>.part<rank>.jsonl` until one merges them.
//! The last decision of a rollout cut by the decision cap keeps the teacher's choice as its label
//! (the agent is still made to stop, as DUET forces only the executed action); rollouts recorded
//! before that rule, which labelled it STOP, live in `rollouts/<split>.jsonl` and are not read:
//! this format's files are `rollouts/v2/<split>.jsonl`.

use std::collections::{BTreeMap, HashSet};
use std::io::Write;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};
use stbooster_scenes::episodes::Episode;
use stbooster_simbridge::{Panorama, Pose, Simulator};

use super::state::{Result, TrainError};
use crate::episode::{
    add_to_map, drive, teacher_choice, CandidateSource, DecisionPoint, EpisodeError, Limits,
    Navigator, ViewpointGraphs,
};
use crate::model::agent::Agent;
use crate::model::booster::Observation;
use crate::model::topo_map::{NodeId, TopoMap};
use crate::model::waypoint::{heatmap_probs, nms, Candidate};

/// The GAHP target's point: the reference point after the one nearest `pos` (the last point
/// when the nearest is the last).
pub fn next_reference_waypoint(reference: &[[f64; 3]], pos: [f64; 3]) -> Option<[f64; 3]> {
    let d = |q: &[f64; 3]| (q[0] - pos[0]).hypot(q[2] - pos[2]);
    let k = (0..reference.len()).min_by(|&a, &b| d(&reference[a]).total_cmp(&d(&reference[b])))?;
    Some(reference[(k + 1).min(reference.len() - 1)])
}

/// One recorded decision of a teacher-forced rollout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RolloutStep {
    pub position: [f64; 3],
    pub heading: f64,
    /// The predictor's candidates at this pose.
    pub candidates: Vec<Candidate>,
    /// The teacher's ghost (a node id of the map the rollout builds), `None` = STOP; at the
    /// last decision of a capped rollout the label the teacher would give (the agent stopped).
    pub teacher: Option<NodeId>,
    /// The next reference waypoint (GAHP).
    pub next_reference: [f64; 3],
}

impl RolloutStep {
    pub fn pose(&self) -> Pose {
        Pose {
            position: self.position,
            heading: self.heading,
        }
    }
}

/// One episode's teacher-forced rollout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Rollout {
    /// The split the episode comes from (episode ids repeat across splits); not stored in the
    /// cache's `rollouts/<split>.jsonl`, whose name says it.
    #[serde(skip)]
    pub split: String,
    pub episode_id: String,
    pub scene_id: String,
    pub instruction: String,
    pub steps: Vec<RolloutStep>,
}

pub use crate::model::checkpoint::fnv;

/// The cache key of an agent's frozen encoders on a simulator config.
pub fn encoder_key(agent: &Agent, sim: &stbooster_simbridge::SimConfig) -> Result<String> {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    let enc = serde_json::to_string(&agent.encoders_cfg.rgb).unwrap_or_default()
        + &serde_json::to_string(&agent.encoders_cfg.depth).unwrap_or_default()
        + &sim.bridge_json()
        + &serde_json::to_string(&agent.model_cfg.waypoint).unwrap_or_default();
    h = fnv(h, enc.as_bytes());
    let data = agent.vars.data().lock().unwrap_or_else(|e| e.into_inner());
    let mut names: Vec<&String> = data
        .keys()
        .filter(|n| n.starts_with("depth.") || n.starts_with("booster.waypoint."))
        .collect();
    names.sort();
    for n in names {
        h = fnv(h, n.as_bytes());
        let v: Vec<f32> = data[n].as_tensor().flatten_all()?.to_vec1()?;
        for x in v {
            h = fnv(h, &x.to_le_bytes());
        }
    }
    Ok(format!("{h:016x}"))
}

/// The on-disk feature cache and rollouts of one encoder key.
#[derive(Debug, Clone)]
pub struct FeatureCache {
    pub root: PathBuf,
    /// The dtype new features are written in (`train.cache_dtype`); reading takes each file's own.
    dtype: CacheDtype,
}

pub use super::config::CacheDtype;

fn pose_key(p: &Pose) -> String {
    format!(
        "{}_{}_{}",
        (p.position[0] * 1000.0).round() as i64,
        (p.position[2] * 1000.0).round() as i64,
        (p.heading * 1e4).round() as i64
    )
}

impl FeatureCache {
    /// The f32 cache of `key` under `cache_dir`.
    pub fn new(cache_dir: &Path, key: &str) -> FeatureCache {
        FeatureCache::with_dtype(cache_dir, key, CacheDtype::F32)
    }

    /// The cache of `key` storing `dtype`: an f16 cache is its own directory (`<key>-f16`), so
    /// the two never mix and a run reads the values it always read.
    pub fn with_dtype(cache_dir: &Path, key: &str, dtype: CacheDtype) -> FeatureCache {
        let dir = match dtype {
            CacheDtype::F32 => key.to_string(),
            CacheDtype::F16 => format!("{key}-f16"),
        };
        FeatureCache {
            root: cache_dir.join(dir),
            dtype,
        }
    }

    fn feature_path(&self, scene: &str, pose: &Pose) -> PathBuf {
        self.root
            .join("features")
            .join(scene)
            .join(format!("{}.safetensors", pose_key(pose)))
    }

    pub fn rollouts_path(&self, split: &str) -> PathBuf {
        self.root
            .join("rollouts")
            .join("v2")
            .join(format!("{split}.jsonl"))
    }

    /// Stores an observation (atomically).
    pub fn put(&self, scene: &str, obs: &Observation) -> Result<()> {
        let path = self.feature_path(scene, &obs.pose);
        let p = obs.patch_grid;
        let (v, dp) = (12, obs.rgb_patches.len() / (12 * p * p).max(1));
        let t = |x: candle_core::Result<Tensor>| x.map_err(TrainError::from);
        let tensors: Vec<(String, Tensor)> = vec![
            ("rgb_global".into(), obs.rgb_global.clone()),
            (
                "rgb_patches".into(),
                t(Tensor::from_slice(
                    &obs.rgb_patches,
                    (v, p, p, dp),
                    &Device::Cpu,
                ))?,
            ),
            ("depth".into(), obs.depth.clone()),
            (
                "pooled_depth".into(),
                t(Tensor::from_slice(
                    &obs.pooled_depth,
                    (v, p, p),
                    &Device::Cpu,
                ))?,
            ),
        ];
        let mut owned = vec![];
        for (n, t) in tensors {
            let vals: Vec<f32> = t.flatten_all()?.to_vec1()?;
            let bytes: Vec<u8> = match self.dtype {
                CacheDtype::F32 => vals.iter().flat_map(|x| x.to_le_bytes()).collect(),
                CacheDtype::F16 => vals
                    .iter()
                    .flat_map(|x| half::f16::from_f32(*x).to_le_bytes())
                    .collect(),
            };
            owned.push((n, t.dims().to_vec(), bytes));
        }
        let dtype = match self.dtype {
            CacheDtype::F32 => safetensors::Dtype::F32,
            CacheDtype::F16 => safetensors::Dtype::F16,
        };
        let views: Vec<(String, safetensors::tensor::TensorView)> = owned
            .iter()
            .map(|(n, s, b)| {
                safetensors::tensor::TensorView::new(dtype, s.clone(), b)
                    .map(|v| (n.clone(), v))
                    .map_err(|e| TrainError::Invalid(format!("{}: {e}", path.display())))
            })
            .collect::<Result<_>>()?;
        let bytes = safetensors::serialize(views, None)
            .map_err(|e| TrainError::Invalid(format!("{}: {e}", path.display())))?;
        stbooster_scenes::atomic::write_atomic(&path, &bytes)
            .map_err(|e| TrainError::Invalid(format!("{}: {e}", path.display())))
    }

    /// Features are stored by scene id and pose, and another data set (another seed, a
    /// regenerated set) reuses the same scene ids for other houses: each scene's features carry
    /// the FNV-1a of its scene files (`features/<scene>/scene.fnv`, written by the first check)
    /// and a cache built from other files with that id is refused, naming both. A scene
    /// without files under `data/scenes/` (habitat's Matterport3D) is not checked; a directory
    /// written before the mark existed takes the current files' mark.
    pub fn check_scene(&self, data: &Path, scene: &str) -> Result<()> {
        let dir = stbooster_scenes::generate::scene_dir(data, scene);
        let Ok(entries) = std::fs::read_dir(&dir) else {
            return Ok(());
        };
        let mut files: Vec<PathBuf> = entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_file())
            .collect();
        files.sort();
        let mut h = 0xcbf2_9ce4_8422_2325u64;
        for f in &files {
            let bytes = std::fs::read(f).map_err(|source| TrainError::Io {
                path: f.clone(),
                source,
            })?;
            h = fnv(h, f.file_name().map_or(&[][..], |n| n.as_encoded_bytes()));
            h = fnv(h, &bytes);
        }
        let mark = format!("{h:016x}");
        let path = self.root.join("features").join(scene).join("scene.fnv");
        match std::fs::read_to_string(&path) {
            Ok(old) if old.trim() == mark => Ok(()),
            Ok(old) => Err(TrainError::Invalid(format!(
                "feature cache {}: scene {scene} was cached from other scene files (mark {}) than {} has (mark {mark}): another data set reuses the id; use another train.cache_dir for it, or delete {}",
                self.root.display(),
                old.trim(),
                dir.display(),
                path.parent().map_or(path.clone(), Path::to_path_buf).display()
            ))),
            Err(_) => {
                if let Some(d) = path.parent() {
                    std::fs::create_dir_all(d).map_err(|source| TrainError::Io {
                        path: d.to_path_buf(),
                        source,
                    })?;
                }
                stbooster_scenes::atomic::write_atomic(&path, format!("{mark}\n").as_bytes())
                    .map_err(|e| TrainError::Invalid(format!("{}: {e}", path.display())))
            }
        }
    }

    pub fn has(&self, scene: &str, pose: &Pose) -> bool {
        self.feature_path(scene, pose).is_file()
    }

    /// Reads an observation back; a missing or damaged file is named.
    pub fn get(&self, scene: &str, pose: Pose, device: &Device) -> Result<Observation> {
        let path = self.feature_path(scene, &pose);
        let bytes = std::fs::read(&path).map_err(|source| TrainError::Io {
            path: path.clone(),
            source,
        })?;
        let st = safetensors::SafeTensors::deserialize(&bytes)
            .map_err(|e| TrainError::Invalid(format!("{}: {e}", path.display())))?;
        let read = |name: &str| -> Result<(Vec<f32>, Vec<usize>)> {
            let v = st.tensor(name).map_err(|_| {
                TrainError::Invalid(format!("{}: tensor `{name}` is missing", path.display()))
            })?;
            let vals = match v.dtype() {
                safetensors::Dtype::F32 => v
                    .data()
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect(),
                safetensors::Dtype::F16 => v
                    .data()
                    .chunks_exact(2)
                    .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                    .collect(),
                d => {
                    return Err(TrainError::Invalid(format!(
                        "{}: tensor `{name}` is {d:?}, not F32 or F16",
                        path.display()
                    )))
                }
            };
            Ok((vals, v.shape().to_vec()))
        };
        let (g, gs) = read("rgb_global")?;
        let (patches, ps) = read("rgb_patches")?;
        let (d, ds) = read("depth")?;
        let (pooled, _) = read("pooled_depth")?;
        Ok(Observation {
            pose,
            rgb_global: Tensor::from_vec(g, gs, device)?,
            rgb_patches: patches,
            patch_grid: ps.get(1).copied().unwrap_or(1),
            depth: Tensor::from_vec(d, ds, device)?,
            pooled_depth: pooled,
            rooms: None,
        })
    }

    /// The file rank `rank` of a parallel build appends `split`'s rollouts to
    /// (`rollouts/v2/<split>.part<rank>.jsonl`), until [`FeatureCache::merge_parts`].
    pub fn part_path(&self, split: &str, rank: usize) -> PathBuf {
        self.rollouts_path(split)
            .with_file_name(format!("{split}.part{rank}.jsonl"))
    }

    /// The part files of `split` left by a parallel build, in rank order.
    fn part_paths(&self, split: &str) -> Vec<PathBuf> {
        let main = self.rollouts_path(split);
        let Some(dir) = main.parent() else {
            return vec![];
        };
        let prefix = format!("{split}.part");
        let mut parts: Vec<(usize, PathBuf)> = std::fs::read_dir(dir)
            .into_iter()
            .flatten()
            .flatten()
            .filter_map(|e| {
                let name = e.file_name().to_string_lossy().into_owned();
                let rank = name.strip_prefix(&prefix)?.strip_suffix(".jsonl")?;
                Some((rank.parse().ok()?, e.path()))
            })
            .collect();
        parts.sort();
        parts.into_iter().map(|(_, p)| p).collect()
    }

    /// The rollouts recorded so far for `split`, by episode id: the split's file, then the
    /// part files of a parallel build not yet merged (a later line wins).
    pub fn rollouts(&self, split: &str) -> Result<BTreeMap<String, Rollout>> {
        let mut out = BTreeMap::new();
        for path in std::iter::once(self.rollouts_path(split)).chain(self.part_paths(split)) {
            let Ok(text) = std::fs::read_to_string(&path) else {
                continue;
            };
            // a torn last line (a killed build) is dropped and recorded again
            out.extend(
                text.lines()
                    .filter_map(|l| serde_json::from_str::<Rollout>(l).ok())
                    .map(|r| (r.episode_id.clone(), r)),
            );
        }
        Ok(out)
    }

    /// Appends the part files of a parallel build to `split`'s file (whole lines; a torn last
    /// line is dropped) and removes them. Run by one process after every rank finished its
    /// part; a merge cut short leaves the part files, whose lines the next merge appends again
    /// (a repeated line changes nothing: the later wins and is the same).
    pub fn merge_parts(&self, split: &str) -> Result<usize> {
        let mut merged = 0;
        for part in self.part_paths(split) {
            let text = std::fs::read_to_string(&part).map_err(|source| TrainError::Io {
                path: part.clone(),
                source,
            })?;
            let lines: Vec<&str> = text
                .lines()
                .filter(|l| serde_json::from_str::<Rollout>(l).is_ok())
                .collect();
            self.append_lines(&self.rollouts_path(split), &lines)?;
            merged += lines.len();
            std::fs::remove_file(&part).map_err(|source| TrainError::Io {
                path: part.clone(),
                source,
            })?;
        }
        Ok(merged)
    }

    fn append(&self, path: &Path, r: &Rollout) -> Result<()> {
        let line = serde_json::to_string(r)
            .map_err(|e| TrainError::Invalid(format!("rollout {}: {e}", r.episode_id)))?;
        self.append_lines(path, &[&line])
    }

    fn append_lines(&self, path: &Path, lines: &[&str]) -> Result<()> {
        use std::io::{Read, Seek, SeekFrom};
        if let Some(d) = path.parent() {
            std::fs::create_dir_all(d).map_err(|source| TrainError::Io {
                path: d.to_path_buf(),
                source,
            })?;
        }
        // make sure a torn line from a killed build does not glue onto this one (its last byte)
        let torn = std::fs::File::open(path)
            .and_then(|mut f| {
                if f.seek(SeekFrom::End(0))? == 0 {
                    return Ok(false);
                }
                f.seek(SeekFrom::End(-1))?;
                let mut b = [0u8];
                f.read_exact(&mut b)?;
                Ok(b[0] != b'\n')
            })
            .unwrap_or(false);
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(|source| TrainError::Io {
                path: path.to_path_buf(),
                source,
            })?;
        let io = |source| TrainError::Io {
            path: path.to_path_buf(),
            source,
        };
        let mut text = String::new();
        if torn {
            text.push('\n');
        }
        for l in lines {
            text.push_str(l);
            text.push('\n');
        }
        f.write_all(text.as_bytes()).map_err(io)?;
        f.flush().map_err(io)
    }
}

/// The predictor's candidates for an observation (no gradient).
pub fn predict_candidates(agent: &Agent, obs: &Observation) -> Result<Vec<Candidate>> {
    let logits = agent.net.waypoint.forward(&obs.depth.unsqueeze(0)?)?;
    let p: Vec<f32> = heatmap_probs(&logits)?.flatten_all()?.to_vec1()?;
    Ok(nms(&p, &agent.model_cfg.waypoint)?)
}

/// What rollouts to record.
#[derive(Debug, Clone)]
pub struct RolloutSpec<'a> {
    pub split: &'a str,
    /// Candidates from the (frozen) predictor or the viewpoint graph.
    pub source: CandidateSource,
    /// The data directory (viewpoint graphs for oracle candidates).
    pub data: &'a Path,
    pub max_decisions: usize,
    pub max_actions: usize,
    pub teacher_stop_m: f64,
}

impl RolloutSpec<'_> {
    pub fn file(&self) -> String {
        match self.source {
            CandidateSource::Predictor => self.split.to_string(),
            CandidateSource::Oracle => format!("{}-oracle", self.split),
        }
    }
}

/// Records the teacher-forced rollouts of `episodes` that the cache lacks (rendering and encoding
/// each decision's panorama once); `progress` is called after each episode. Returns the rollouts
/// of all `episodes`, in their order.
pub fn build_rollouts(
    cache: &FeatureCache,
    spec: &RolloutSpec,
    episodes: &[&Episode],
    agent: &Agent,
    sim: &mut dyn Simulator,
    progress: impl FnMut(usize),
) -> Result<Vec<Rollout>> {
    let file = spec.file();
    let mut have = record_missing(
        cache,
        spec,
        episodes,
        agent,
        sim,
        &cache.rollouts_path(&file),
        progress,
    )?;
    let wanted: HashSet<String> = episodes.iter().map(|e| e.episode_id.to_string()).collect();
    let mut out: Vec<Rollout> = vec![];
    for ep in episodes {
        let id = ep.episode_id.to_string();
        if let Some(mut r) = have.remove(&id).filter(|_| wanted.contains(&id)) {
            r.split = spec.split.to_string();
            out.push(r);
        }
    }
    Ok(out)
}

/// The episodes of `episodes` that fall to rank `rank` of `size` in a parallel cache build:
/// whole houses (numbered in their order of first appearance), house h to rank h mod size, so
/// no two ranks ever render or write one scene's features.
pub fn part_of<'a>(episodes: &[&'a Episode], rank: usize, size: usize) -> Vec<&'a Episode> {
    let mut houses: BTreeMap<&str, usize> = BTreeMap::new();
    episodes
        .iter()
        .filter(|e| {
            let next = houses.len();
            let h = *houses.entry(e.scene_id.as_str()).or_insert(next);
            h % size.max(1) == rank
        })
        .copied()
        .collect()
}

/// Rank `rank` of `size` records the rollouts the cache lacks of its houses' episodes
/// ([`part_of`]), each with its own simulator, into its part file
/// ([`FeatureCache::part_path`]); once every rank has finished, one process calls
/// [`FeatureCache::merge_parts`] and [`build_rollouts`] then reads them all. The rollouts are
/// the ones one process records: each is a function of its episode alone. Returns how many of
/// this rank's episodes it covered; `progress` counts them.
pub fn build_rollouts_part(
    cache: &FeatureCache,
    spec: &RolloutSpec,
    episodes: &[&Episode],
    agent: &Agent,
    sim: &mut dyn Simulator,
    (rank, size): (usize, usize),
    progress: impl FnMut(usize),
) -> Result<usize> {
    let mine = part_of(episodes, rank, size);
    let path = cache.part_path(&spec.file(), rank);
    record_missing(cache, spec, &mine, agent, sim, &path, progress)?;
    Ok(mine.len())
}

/// Records the rollouts of `episodes` the cache lacks, appending each to `path`; returns every
/// rollout the cache holds for the split afterwards.
fn record_missing(
    cache: &FeatureCache,
    spec: &RolloutSpec,
    episodes: &[&Episode],
    agent: &Agent,
    sim: &mut dyn Simulator,
    path: &Path,
    mut progress: impl FnMut(usize),
) -> Result<BTreeMap<String, Rollout>> {
    let mut have = cache.rollouts(&spec.file())?;
    let mut pano = Panorama::new(sim.config());
    let mut graphs = ViewpointGraphs::new(spec.data);
    let mut checked: HashSet<String> = HashSet::new();
    let mut stale = 0usize;
    for (i, ep) in episodes.iter().enumerate() {
        let id = ep.episode_id.to_string();
        if checked.insert(ep.scene_id.clone()) {
            cache.check_scene(spec.data, &ep.scene_id)?;
        }
        // a rollout recorded for another episode under this id (another data set) is recorded
        // again; the later line wins when the file is read
        match have.get(&id) {
            Some(r)
                if r.scene_id == ep.scene_id
                    && r.instruction == ep.instruction.instruction_text =>
            {
                progress(i + 1);
                continue;
            }
            Some(_) => stale += 1,
            None => {}
        }
        let r = record_rollout(cache, spec, ep, agent, sim, &mut pano, &mut graphs)
            .map_err(|e| TrainError::Invalid(format!("episode {id}: {e}")))?;
        cache.append(path, &r)?;
        have.insert(id, r);
        progress(i + 1);
    }
    if stale > 0 {
        tracing::warn!(
            "{stale} cached rollouts of split {} were recorded for other episodes with the same ids (another data set): recorded again",
            spec.split
        );
    }
    Ok(have)
}

fn record_rollout(
    cache: &FeatureCache,
    spec: &RolloutSpec,
    ep: &Episode,
    agent: &Agent,
    sim: &mut dyn Simulator,
    pano: &mut Panorama,
    graphs: &mut ViewpointGraphs,
) -> std::result::Result<Rollout, EpisodeError> {
    let goal = ep.goals.first().ok_or("the episode has no goal")?.position;
    sim.reset(ep)?;
    let mut nav = TeacherRecorder {
        cache,
        agent,
        pano,
        graphs: (spec.source == CandidateSource::Oracle).then_some(graphs),
        ep,
        goal,
        stop_m: spec.teacher_stop_m,
        topo: TopoMap::new(1),
        steps: vec![],
    };
    let limits = Limits {
        max_decisions: spec.max_decisions,
        max_actions: spec.max_actions,
        stop_when_spent: false,
    };
    drive(sim, &mut nav, limits)?;
    Ok(Rollout {
        split: spec.split.to_string(),
        episode_id: ep.episode_id.to_string(),
        scene_id: ep.scene_id.clone(),
        instruction: ep.instruction.instruction_text.clone(),
        steps: nav.steps,
    })
}

/// The teacher on a feature-less map, recording each decision and caching its encoded panorama.
struct TeacherRecorder<'r> {
    cache: &'r FeatureCache,
    agent: &'r Agent,
    pano: &'r mut Panorama,
    /// Oracle candidates' graphs; `None` for the predictor's.
    graphs: Option<&'r mut ViewpointGraphs>,
    ep: &'r Episode,
    goal: [f64; 3],
    stop_m: f64,
    topo: TopoMap,
    steps: Vec<RolloutStep>,
}

impl Navigator for TeacherRecorder<'_> {
    fn decide(
        &mut self,
        sim: &mut dyn Simulator,
        at: &DecisionPoint,
    ) -> std::result::Result<Option<NodeId>, EpisodeError> {
        let (scene, pose) = (&self.ep.scene_id, at.pose);
        let obs = if self.cache.has(scene, &pose) {
            self.cache
                .get(scene, pose, &self.agent.device)
                .map_err(EpisodeError::other)?
        } else {
            sim.panorama(self.pano)?;
            let o = self.agent.observe(self.pano, pose)?;
            self.cache.put(scene, &o).map_err(EpisodeError::other)?;
            o
        };
        let cands = match self.graphs.as_mut() {
            Some(g) => g.oracle(scene, &pose, &self.agent.model_cfg.waypoint)?,
            None => predict_candidates(self.agent, &obs).map_err(EpisodeError::other)?,
        };
        add_to_map(&mut self.topo, &pose, &cands, at.step)?;
        // the label at the decision cap too: the driver makes the agent stop there anyway
        let teacher = teacher_choice(sim, &self.topo, pose.position, self.goal, self.stop_m)?;
        let next_reference =
            next_reference_waypoint(&self.ep.reference_path, pose.position).unwrap_or(self.goal);
        self.steps.push(RolloutStep {
            position: pose.position,
            heading: pose.heading,
            candidates: cands,
            teacher,
            next_reference,
        });
        Ok(teacher)
    }

    fn map(&mut self) -> &mut TopoMap {
        &mut self.topo
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_next_reference_waypoint_is_the_one_after_the_nearest() {
        let r = [[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [4.0, 0.0, 0.0]];
        assert_eq!(next_reference_waypoint(&r, [0.2, 0.0, 0.1]), Some(r[1]));
        assert_eq!(next_reference_waypoint(&r, [2.4, 0.0, 0.0]), Some(r[2]));
        assert_eq!(next_reference_waypoint(&r, [5.0, 0.0, 0.0]), Some(r[2]));
        assert_eq!(next_reference_waypoint(&[], [0.0; 3]), None);
    }

    /// An f16 cache is its own directory, half the size on disk, and reads back the values
    /// rounded to f16; the f32 cache reads back exactly.
    #[test]
    fn an_f16_cache_stores_half_the_bytes_in_its_own_directory() {
        let dev = Device::Cpu;
        let dir = tempfile::tempdir().unwrap();
        let vals: Vec<f32> = (0..12 * 20)
            .map(|i| (i as f32 * 0.37).sin() * 3.0)
            .collect();
        let obs = Observation {
            pose: Pose {
                position: [1.0, 0.0, -2.5],
                heading: 0.3,
            },
            rgb_global: Tensor::from_vec(vals.clone(), (12, 20), &dev).unwrap(),
            rgb_patches: (0..12 * 2 * 2 * 4).map(|i| i as f32 / 7.0).collect(),
            patch_grid: 2,
            depth: Tensor::from_vec(vals.clone(), (12, 20), &dev).unwrap(),
            pooled_depth: (0..12 * 4).map(|i| i as f32 / 3.0).collect(),
            rooms: None,
        };
        let (a, b) = (
            FeatureCache::new(dir.path(), "k"),
            FeatureCache::with_dtype(dir.path(), "k", CacheDtype::F16),
        );
        assert_ne!(a.root, b.root);
        a.put("s", &obs).unwrap();
        b.put("s", &obs).unwrap();
        let size = |c: &FeatureCache| {
            std::fs::metadata(c.feature_path("s", &obs.pose))
                .unwrap()
                .len()
        };
        assert!(size(&b) * 10 < size(&a) * 6, "{} vs {}", size(&b), size(&a));
        let (ra, rb) = (
            a.get("s", obs.pose, &dev).unwrap(),
            b.get("s", obs.pose, &dev).unwrap(),
        );
        let g = |o: &Observation| {
            o.rgb_global
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        assert_eq!(g(&ra), vals);
        assert_eq!(ra.rgb_patches, obs.rgb_patches);
        let want: Vec<f32> = vals
            .iter()
            .map(|x| half::f16::from_f32(*x).to_f32())
            .collect();
        assert_eq!(g(&rb), want);
        assert_eq!(rb.patch_grid, 2);
        assert!(rb
            .pooled_depth
            .iter()
            .zip(&obs.pooled_depth)
            .all(|(x, y)| (x - y).abs() <= y.abs() * 1e-3));
    }
}
