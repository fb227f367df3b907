//! Sharded evaluation: `eval --shard K/N` runs the K-th of N disjoint, deterministic slices of
//! the selected episodes (the selection grouped by scene, then cut into N runs of consecutive
//! episodes, so that a shard loads few scenes) into its own run directory, and [`merge`]
//! (`stbooster merge OUT SHARD_DIR...`) checks that the shards make up one run and writes the
//! ordinary run directory: `run.json`, `episodes.jsonl`, `metrics.json`, `report.md` and the
//! pictures, equal to an unsharded run's.
//!
//! The shard index may come from the scheduler: Slurm job arrays (`SLURM_ARRAY_TASK_ID`, less
//! `SLURM_ARRAY_TASK_MIN`, of `SLURM_ARRAY_TASK_COUNT`) or Kubernetes Indexed Jobs
//! (`JOB_COMPLETION_INDEX`, the count given as `--shard N`). docs/CLUSTER.md has the scripts.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use stbooster_scenes::atomic::write_atomic;
use stbooster_scenes::episodes::{group_by_scene, Episode};

use super::output::{RunDir, RunIdentity};
use super::record::{EpisodeRecord, Summary};
use super::EvalError;

/// One shard of a run: `index` of `count` (0-based).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

/// What is wrong with a `--shard` or with the shards given to `merge`.
#[derive(Debug, thiserror::Error)]
pub enum ShardError {
    #[error("--shard {spec}: {why}")]
    Spec { spec: String, why: String },
    #[error("--shard {shard}: {episodes} selected episodes cannot fill {} shards (each needs one at least)", shard.count)]
    TooFew { shard: Shard, episodes: usize },
    #[error("{}: {why}", dir.display())]
    NotAShard { dir: PathBuf, why: String },
    #[error("{} and {} are shards of different runs: their `{field}` differs ({a} vs {b})", first.display(), other.display())]
    OtherRun {
        first: PathBuf,
        other: PathBuf,
        field: String,
        a: String,
        b: String,
    },
    #[error("{} and {} are both shard {shard}", first.display(), other.display())]
    Twice {
        first: PathBuf,
        other: PathBuf,
        shard: Shard,
    },
    #[error("shard {index}/{count} is missing: give all {count} shard directories")]
    Missing { index: usize, count: usize },
    #[error("episode {episode} has a record in {} and in {}: the shards overlap", first.display(), other.display())]
    Overlap {
        episode: String,
        first: PathBuf,
        other: PathBuf,
    },
    #[error("{} (shard {shard}) is partial: {missing} of its episodes have no record (first: {first}); rerun that shard with the same arguments to finish it", dir.display())]
    Partial {
        dir: PathBuf,
        shard: Shard,
        missing: usize,
        first: String,
    },
    #[error("{}: episode {episode} is not in the run's selection", dir.display())]
    Foreign { dir: PathBuf, episode: String },
    #[error("merge needs one shard directory at least")]
    NoShards,
    #[error(transparent)]
    Eval(#[from] EvalError),
}

/// The scheduler variables a shard index is read from.
pub const SLURM_ID: &str = "SLURM_ARRAY_TASK_ID";
pub const SLURM_MIN: &str = "SLURM_ARRAY_TASK_MIN";
pub const SLURM_COUNT: &str = "SLURM_ARRAY_TASK_COUNT";
pub const K8S_INDEX: &str = "JOB_COMPLETION_INDEX";

impl Shard {
    /// `--shard SPEC`: `K/N` (shard K of N), `N` (N shards, the index from a Slurm job array
    /// or a Kubernetes Indexed Job) or `auto` (both from a Slurm job array). `env` reads a
    /// variable (`std::env::var` in the binary; the tests set their own).
    pub fn resolve(spec: &str, env: &dyn Fn(&str) -> Option<String>) -> Result<Shard, ShardError> {
        let bad = |why: String| ShardError::Spec {
            spec: spec.to_string(),
            why,
        };
        let number = |what: &str, v: &str| {
            v.trim()
                .parse::<usize>()
                .map_err(|_| bad(format!("{what} `{v}` is not a whole number")))
        };
        let var = |name: &str| -> Result<Option<usize>, ShardError> {
            env(name)
                .filter(|v| !v.trim().is_empty())
                .map(|v| {
                    v.trim().parse::<usize>().map_err(|_| {
                        bad(format!(
                            "the environment's {name} = `{v}` is not a whole number"
                        ))
                    })
                })
                .transpose()
        };
        // the index a scheduler gives this task
        let from_env = || -> Result<usize, ShardError> {
            if let Some(id) = var(SLURM_ID)? {
                let min = var(SLURM_MIN)?.unwrap_or(0);
                return id
                    .checked_sub(min)
                    .ok_or_else(|| bad(format!("{SLURM_ID} = {id} is below {SLURM_MIN} = {min}")));
            }
            var(K8S_INDEX)?.ok_or_else(|| {
                bad(format!(
                    "no shard index in the environment: neither {SLURM_ID} (a Slurm job array) nor {K8S_INDEX} (a Kubernetes Indexed Job) is set; give it as --shard K/N"
                ))
            })
        };
        let shard = if let Some((k, n)) = spec.split_once('/') {
            Shard {
                index: number("the index", k)?,
                count: number("the count", n)?,
            }
        } else if spec.trim() == "auto" {
            let count = var(SLURM_COUNT)?.ok_or_else(|| {
                bad(format!(
                    "`auto` reads {SLURM_ID} and {SLURM_COUNT} of a Slurm job array, and {SLURM_COUNT} is not set; elsewhere give the count (--shard N) or both (--shard K/N)"
                ))
            })?;
            Shard {
                index: from_env()?,
                count,
            }
        } else {
            let count = number("the count", spec)?;
            if let Some(slurm) = var(SLURM_COUNT)?.filter(|_| env(SLURM_ID).is_some()) {
                if slurm != count {
                    return Err(bad(format!(
                        "the Slurm job array has {SLURM_COUNT} = {slurm} tasks, not {count}"
                    )));
                }
            }
            Shard {
                index: from_env()?,
                count,
            }
        };
        if shard.count == 0 {
            return Err(bad("the count must be 1 or more".into()));
        }
        if shard.index >= shard.count {
            return Err(bad(format!(
                "the index {} must be below the count {} (indices start at 0; a Slurm array must be contiguous: --array=0-{} or 1-{})",
                shard.index,
                shard.count,
                shard.count - 1,
                shard.count
            )));
        }
        Ok(shard)
    }

    /// This shard's episodes: `selected` (indices into `episodes`) grouped by scene in order of
    /// first appearance, cut into `count` runs of consecutive episodes of near-equal length
    /// (the first `n·k/N` to `n·(k+1)/N`), this shard's run. The same selection always gives
    /// the same slices, and the slices of all shards partition it.
    pub fn slice(
        &self,
        selected: &[usize],
        episodes: &[Episode],
    ) -> Result<Vec<usize>, ShardError> {
        let n = selected.len();
        if n < self.count {
            return Err(ShardError::TooFew {
                shard: *self,
                episodes: n,
            });
        }
        let mut grouped = selected.to_vec();
        group_by_scene(&mut grouped, episodes);
        Ok(grouped[n * self.index / self.count..n * (self.index + 1) / self.count].to_vec())
    }
}

/// A shard's part of `run.json`: which shard, and the whole run's selection (episode ids in
/// the unsharded run's order), so that `merge` can check the shards cover it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShardInfo {
    pub index: usize,
    pub count: usize,
    pub selection: Vec<String>,
}

/// One shard directory, read.
struct ShardDir {
    dir: PathBuf,
    info: ShardInfo,
    /// `run.json` without its `shard`: the unsharded run's identity.
    identity: serde_json::Value,
    /// `episodes.jsonl`'s lines as written, with their records.
    lines: Vec<(String, EpisodeRecord)>,
    ndtw_reference: Option<String>,
}

fn read_shard(dir: &Path) -> Result<ShardDir, ShardError> {
    let not = |why: String| ShardError::NotAShard {
        dir: dir.to_path_buf(),
        why,
    };
    let id_path = dir.join("run.json");
    let text = std::fs::read_to_string(&id_path).map_err(|e| {
        not(format!(
            "no run.json ({e}): not an evaluation run directory"
        ))
    })?;
    let mut identity: serde_json::Value =
        serde_json::from_str(&text).map_err(|error| EvalError::RunDescription {
            path: id_path.clone(),
            error,
        })?;
    let shard = identity
        .as_object_mut()
        .and_then(|m| m.remove("shard"))
        .ok_or_else(|| not("run.json has no `shard`: this run was not made with --shard".into()))?;
    let info: ShardInfo =
        serde_json::from_value(shard).map_err(|error| EvalError::RunDescription {
            path: id_path.clone(),
            error,
        })?;
    let path = dir.join("episodes.jsonl");
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => String::new(),
        Err(e) => return Err(EvalError::io("reading", &path, e).into()),
    };
    let mut lines = vec![];
    for (n, line) in text.split_inclusive('\n').enumerate() {
        if !line.ends_with('\n') {
            break; // a torn last line: that episode did not finish
        }
        let rec: EpisodeRecord = serde_json::from_str(line).map_err(|error| EvalError::Record {
            path: path.clone(),
            line: n + 1,
            error,
        })?;
        lines.push((line.to_string(), rec));
    }
    let ndtw_reference = std::fs::read_to_string(dir.join("metrics.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<Summary>(&t).ok())
        .map(|s| s.ndtw_reference);
    Ok(ShardDir {
        dir: dir.to_path_buf(),
        info,
        identity,
        lines,
        ndtw_reference,
    })
}

/// The first field of `a` and `b` (run.json without `shard`) that differs, shown.
fn difference(a: &serde_json::Value, b: &serde_json::Value) -> Option<(String, String, String)> {
    let keys: std::collections::BTreeSet<&String> = a
        .as_object()
        .into_iter()
        .chain(b.as_object())
        .flat_map(|m| m.keys())
        .collect();
    let show = |v: Option<&serde_json::Value>| {
        let s = v.map_or("absent".to_string(), |v| v.to_string());
        s.chars().take(120).collect::<String>()
    };
    keys.into_iter()
        .find(|k| a.get(k.as_str()) != b.get(k.as_str()))
        .map(|k| (k.clone(), show(a.get(k.as_str())), show(b.get(k.as_str()))))
}

/// Merges the shard directories `shards` of one run into `out`: checks that they are shards
/// of one run (the same split, agent, checkpoint, config, selection and count, each index once,
/// no episode twice, none missing: the first problem is named), then writes `run.json` (the
/// unsharded run's), `episodes.jsonl` (the shards' lines, in the selection's order),
/// `metrics.json`, `report.md` and the pictures. Returns the summary and the records; a rerun
/// into the same `out` rewrites it.
pub fn merge(
    out: &Path,
    shards: &[PathBuf],
) -> Result<(Summary, Vec<EpisodeRecord>, serde_json::Value), ShardError> {
    let read: Vec<ShardDir> = shards
        .iter()
        .map(|d| read_shard(d))
        .collect::<Result<_, _>>()?;
    let first = read.first().ok_or(ShardError::NoShards)?;
    let count = first.info.count;
    let mut by_index: BTreeMap<usize, &ShardDir> = BTreeMap::new();
    for s in &read {
        let field = if s.info.count != first.info.count {
            Some((
                "shard.count".to_string(),
                first.info.count.to_string(),
                s.info.count.to_string(),
            ))
        } else if s.info.selection != first.info.selection {
            Some((
                "shard.selection".to_string(),
                format!("{} episodes", first.info.selection.len()),
                format!("{} episodes", s.info.selection.len()),
            ))
        } else {
            difference(&first.identity, &s.identity)
        };
        if let Some((field, a, b)) = field {
            return Err(ShardError::OtherRun {
                first: first.dir.clone(),
                other: s.dir.clone(),
                field,
                a,
                b,
            });
        }
        let shard = Shard {
            index: s.info.index,
            count,
        };
        if let Some(other) = by_index.insert(s.info.index, s) {
            return Err(ShardError::Twice {
                first: other.dir.clone(),
                other: s.dir.clone(),
                shard,
            });
        }
    }
    if let Some(index) = (0..count).find(|i| !by_index.contains_key(i)) {
        return Err(ShardError::Missing { index, count });
    }
    let selection = &first.info.selection;
    let wanted: HashMap<&str, usize> = selection
        .iter()
        .enumerate()
        .map(|(i, id)| (id.as_str(), i))
        .collect();
    let mut owner: HashMap<&str, &Path> = HashMap::new();
    let mut lines: Vec<(usize, &str, &EpisodeRecord)> = vec![];
    for s in by_index.values() {
        for (line, rec) in &s.lines {
            let Some(&pos) = wanted.get(rec.episode_id.as_str()) else {
                return Err(ShardError::Foreign {
                    dir: s.dir.clone(),
                    episode: rec.episode_id.clone(),
                });
            };
            if let Some(other) = owner.insert(&rec.episode_id, &s.dir) {
                return Err(ShardError::Overlap {
                    episode: rec.episode_id.clone(),
                    first: other.to_path_buf(),
                    other: s.dir.clone(),
                });
            }
            lines.push((pos, line, rec));
        }
    }
    if lines.len() < selection.len() {
        // name the shard an unfinished episode belongs to: the slices of the selection
        // are not known here without the scenes, so the first shard short of its share
        let missing: Vec<&String> = selection
            .iter()
            .filter(|id| !owner.contains_key(id.as_str()))
            .collect();
        let n = selection.len();
        let short = by_index
            .values()
            .find(|s| {
                let share = n * (s.info.index + 1) / count - n * s.info.index / count;
                s.lines.len() < share
            })
            .unwrap_or(&first);
        return Err(ShardError::Partial {
            dir: short.dir.clone(),
            shard: Shard {
                index: short.info.index,
                count,
            },
            missing: missing.len(),
            first: missing[0].clone(),
        });
    }
    lines.sort_by_key(|(pos, _, _)| *pos);
    // the unsharded run's description: a rerun of `eval` into `out` with the same arguments
    // and no --shard finds its run finished
    RunIdentity::from_value(first.identity.clone()).claim(out)?;
    let text: String = lines.iter().map(|(_, l, _)| *l).collect();
    write_atomic(&out.join("episodes.jsonl"), text.as_bytes()).map_err(EvalError::from)?;
    let refs: Vec<&str> = by_index
        .values()
        .filter_map(|s| s.ndtw_reference.as_deref())
        .collect();
    let ndtw_reference = match refs.first() {
        Some(r) if refs.iter().all(|x| x == r) => r.to_string(),
        Some(_) => "mixed".to_string(),
        None => String::new(),
    };
    let split = first.identity["split"].as_str().unwrap_or_default();
    let agent = first.identity["agent"].as_str().unwrap_or_default();
    let run = RunDir::open(out)?;
    let (summary, recs) = run.write_metrics(split, agent, selection, &ndtw_reference)?;
    // the pictures each shard drew, one per episode
    let pictures = out.join("pictures");
    for s in by_index.values() {
        for (_, rec) in &s.lines {
            let from = super::pictures::picture_path(&s.dir, &rec.episode_id);
            if let Ok(bytes) = std::fs::read(&from) {
                std::fs::create_dir_all(&pictures)
                    .map_err(|e| EvalError::io("creating", &pictures, e))?;
                let to = super::pictures::picture_path(out, &rec.episode_id);
                write_atomic(&to, &bytes).map_err(EvalError::from)?;
            }
        }
    }
    Ok((summary, recs, first.identity.clone()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env(vars: &[(&str, &str)]) -> impl Fn(&str) -> Option<String> {
        let m: HashMap<String, String> = vars
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        move |k: &str| m.get(k).cloned()
    }

    #[test]
    fn a_shard_is_given_or_read_from_slurm_or_kubernetes() {
        let none = env(&[]);
        assert_eq!(
            Shard::resolve("1/3", &none).unwrap(),
            Shard { index: 1, count: 3 }
        );
        let slurm = env(&[(SLURM_ID, "3"), (SLURM_MIN, "1"), (SLURM_COUNT, "4")]);
        assert_eq!(
            Shard::resolve("auto", &slurm).unwrap(),
            Shard { index: 2, count: 4 }
        );
        assert_eq!(
            Shard::resolve("4", &slurm).unwrap(),
            Shard { index: 2, count: 4 }
        );
        let e = Shard::resolve("5", &slurm).unwrap_err().to_string();
        assert!(e.contains("SLURM_ARRAY_TASK_COUNT = 4"), "{e}");
        let k8s = env(&[(K8S_INDEX, "2")]);
        assert_eq!(
            Shard::resolve("3", &k8s).unwrap(),
            Shard { index: 2, count: 3 }
        );
        let e = Shard::resolve("auto", &k8s).unwrap_err().to_string();
        assert!(e.contains("SLURM_ARRAY_TASK_COUNT is not set"), "{e}");
        for (spec, says) in [
            ("3/3", "below the count 3"),
            ("0/0", "1 or more"),
            ("x/2", "`x` is not a whole number"),
            ("2", "no shard index in the environment"),
        ] {
            let e = Shard::resolve(spec, &none).unwrap_err().to_string();
            assert!(
                e.starts_with(&format!("--shard {spec}:")) && e.contains(says),
                "{e}"
            );
        }
        let e = Shard::resolve("2", &env(&[(K8S_INDEX, "one")]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("JOB_COMPLETION_INDEX = `one`"), "{e}");
    }

    #[test]
    fn the_slices_partition_the_selection_by_scene() {
        let ep = |id: u64, scene: &str| -> Episode {
            serde_json::from_value(serde_json::json!({
                "episode_id": id, "trajectory_id": id, "scene_id": scene,
                "start_position": [0.0, 0.0, 0.0], "start_rotation": [0.0, 0.0, 0.0, 1.0],
                "info": {"geodesic_distance": 1.0},
                "goals": [{"position": [1.0, 0.0, 0.0], "radius": 3.0}],
                "instruction": {"instruction_text": "go", "instruction_tokens": [1]},
                "reference_path": [[0.0, 0.0, 0.0]]
            }))
            .unwrap()
        };
        let eps: Vec<Episode> = ["a", "b", "a", "c", "b", "c", "a"]
            .iter()
            .enumerate()
            .map(|(i, s)| ep(i as u64, s))
            .collect();
        let selected: Vec<usize> = (0..eps.len()).collect();
        let slices: Vec<Vec<usize>> = (0..3)
            .map(|k| Shard { index: k, count: 3 }.slice(&selected, &eps).unwrap())
            .collect();
        // grouped: a a a b b c c, cut 2 / 2 / 3
        assert_eq!(slices, vec![vec![0, 2], vec![6, 1], vec![4, 3, 5]]);
        let e = Shard { index: 0, count: 8 }
            .slice(&selected, &eps)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("7 selected episodes cannot fill 8 shards"),
            "{e}"
        );
    }
}
