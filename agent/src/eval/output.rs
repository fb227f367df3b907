//! The run directory: `episodes.jsonl` appended and flushed per episode (a killed run loses at
//! most the episode in flight; a torn last line is dropped on resume), `metrics.json` written
//! atomically from all finished episodes, in the split's episode order; `run.json` says what
//! the run is, so that a rerun into the directory resumes only the same run.

use std::collections::HashSet;
use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};

use serde::Serialize;
use stbooster_scenes::atomic::write_atomic;

use super::record::{EpisodeRecord, Summary};
use super::EvalError;

type Result<T, E = EvalError> = std::result::Result<T, E>;

/// What a run is (`run.json`): its split, agent, checkpoint (path and content) and config. A
/// rerun into the same directory must be the same run to resume it: a retrained checkpoint at
/// the same path, another agent or another config is refused.
#[derive(Debug, Clone, PartialEq)]
pub struct RunIdentity {
    value: serde_json::Value,
}

impl RunIdentity {
    /// The fields of `run.json`, compared in this order (the first that differs is named).
    const FIELDS: [&'static str; 6] = [
        "split",
        "agent",
        "checkpoint",
        "checkpoint_fnv",
        "config",
        "shard",
    ];

    /// `checkpoint_fnv`: FNV-1a of the checkpoint file's bytes when the run reads it; `config`:
    /// the resolved config, whose `[train]` table is left out (an evaluation reads none of it).
    pub fn new(
        split: &str,
        agent: &str,
        checkpoint: Option<&Path>,
        checkpoint_fnv: Option<&str>,
        config: &impl Serialize,
    ) -> Result<RunIdentity> {
        let mut config =
            serde_json::to_value(config).map_err(|e| EvalError::serialise("the config", e))?;
        if let Some(m) = config.as_object_mut() {
            m.remove("train");
        }
        Ok(RunIdentity {
            value: serde_json::json!({
                "split": split,
                "agent": agent,
                "checkpoint": checkpoint,
                "checkpoint_fnv": checkpoint_fnv,
                "config": config,
            }),
        })
    }

    /// This run's shard `shard` (`eval --shard`): `run.json` gains `shard`, with the whole
    /// run's `selection` (episode ids in its order), which `merge` checks the shards cover.
    pub fn sharded(mut self, shard: super::shard::Shard, selection: &[String]) -> RunIdentity {
        if let Some(m) = self.value.as_object_mut() {
            let info = super::shard::ShardInfo {
                index: shard.index,
                count: shard.count,
                selection: selection.to_vec(),
            };
            m.insert(
                "shard".into(),
                serde_json::to_value(info).unwrap_or_default(),
            );
        }
        self
    }

    /// The identity a `run.json` holds (`merge`: the shards' without their `shard`).
    pub(crate) fn from_value(value: serde_json::Value) -> RunIdentity {
        RunIdentity { value }
    }

    /// Claims `dir` for this run: writes `dir/run.json` when there is none (a new run), and
    /// refuses a directory whose `run.json` describes another run, naming the first field that
    /// differs and both values.
    pub fn claim(&self, dir: &Path) -> Result<()> {
        let id_path = dir.join("run.json");
        if id_path.is_file() {
            let text = std::fs::read_to_string(&id_path)
                .map_err(|e| EvalError::io("reading", &id_path, e))?;
            let old: serde_json::Value =
                serde_json::from_str(&text).map_err(|error| EvalError::RunDescription {
                    path: id_path.clone(),
                    error,
                })?;
            if old != self.value {
                let field = Self::FIELDS
                    .into_iter()
                    .find(|k| old.get(k) != self.value.get(k))
                    .unwrap_or("config");
                let shown = |v: &serde_json::Value| {
                    v.get(field)
                        .map(|v| v.to_string())
                        .unwrap_or_default()
                        .chars()
                        .take(120)
                        .collect::<String>()
                };
                return Err(EvalError::AnotherRun {
                    dir: dir.to_path_buf(),
                    field,
                    old: shown(&old),
                    new: shown(&self.value),
                });
            }
        } else {
            std::fs::create_dir_all(dir).map_err(|e| EvalError::io("creating", dir, e))?;
            let text = serde_json::to_string_pretty(&self.value)
                .map_err(|e| EvalError::serialise("run.json", e))?;
            write_atomic(&id_path, (text + "\n").as_bytes())?;
        }
        // what a killed run left half-written
        for d in [dir.to_path_buf(), dir.join("pictures")] {
            let n = stbooster_scenes::atomic::remove_stale_temps(&d)?;
            if n > 0 {
                tracing::info!(
                    "removed {n} unfinished temporary files from {}",
                    d.display()
                );
            }
        }
        Ok(())
    }
}

/// An open run directory.
#[derive(Debug)]
pub struct RunDir {
    pub dir: PathBuf,
    file: File,
    pub done: Vec<EpisodeRecord>,
}

impl RunDir {
    /// Opens (or creates) `dir`, reading the episodes already finished there.
    pub fn open(dir: &Path) -> Result<RunDir> {
        std::fs::create_dir_all(dir).map_err(|e| EvalError::io("creating", dir, e))?;
        let path = dir.join("episodes.jsonl");
        let mut done = vec![];
        let mut good_len = 0u64;
        if path.exists() {
            let f = File::open(&path).map_err(|e| EvalError::io("reading", &path, e))?;
            let mut reader = BufReader::new(f);
            let mut line = String::new();
            let mut n = 0;
            loop {
                line.clear();
                let read = reader
                    .read_line(&mut line)
                    .map_err(|e| EvalError::io("reading", &path, e))?;
                if read == 0 {
                    break;
                }
                n += 1;
                if !line.ends_with('\n') {
                    tracing::warn!(file = %path.display(), line = n, "dropping a torn last line (the run was killed while writing it)");
                    break;
                }
                let rec: EpisodeRecord =
                    serde_json::from_str(&line).map_err(|error| EvalError::Record {
                        path: path.clone(),
                        line: n,
                        error,
                    })?;
                done.push(rec);
                good_len += read as u64;
            }
        }
        let file = OpenOptions::new()
            .create(true)
            .append(false)
            .write(true)
            .truncate(false)
            .open(&path)
            .map_err(|e| EvalError::io("opening", &path, e))?;
        file.set_len(good_len)
            .map_err(|e| EvalError::io("truncating", &path, e))?;
        let mut file = file;
        std::io::Seek::seek(&mut file, std::io::SeekFrom::End(0))
            .map_err(|e| EvalError::io("seeking", &path, e))?;
        Ok(RunDir {
            dir: dir.to_path_buf(),
            file,
            done,
        })
    }

    pub fn finished_ids(&self) -> HashSet<String> {
        self.done.iter().map(|r| r.episode_id.clone()).collect()
    }

    /// Appends one record and flushes it to disk.
    pub fn append(&mut self, rec: EpisodeRecord) -> Result<()> {
        let mut line = serde_json::to_string(&rec)
            .map_err(|e| EvalError::serialise(format!("episode {}'s record", rec.episode_id), e))?;
        line.push('\n');
        let path = self.dir.join("episodes.jsonl");
        let io = |e| EvalError::io("appending to", &path, e);
        self.file.write_all(line.as_bytes()).map_err(io)?;
        self.file.flush().map_err(io)?;
        self.file.sync_data().map_err(io)?;
        self.done.push(rec);
        Ok(())
    }

    /// Rewrites `episodes.jsonl` atomically in `order` (episode ids): parallel workers append in
    /// completion order; the finished file is in episode order.
    pub fn rewrite_in_order(&mut self, order: &[String]) -> Result<()> {
        let pos = |id: &str| order.iter().position(|o| o == id).unwrap_or(usize::MAX);
        self.done.sort_by_key(|r| pos(&r.episode_id));
        let mut text = String::new();
        for r in &self.done {
            text.push_str(&serde_json::to_string(r).map_err(|e| {
                EvalError::serialise(format!("episode {}'s record", r.episode_id), e)
            })?);
            text.push('\n');
        }
        let path = self.dir.join("episodes.jsonl");
        write_atomic(&path, text.as_bytes())?;
        self.file = OpenOptions::new()
            .append(true)
            .open(&path)
            .map_err(|e| EvalError::io("opening", &path, e))?;
        Ok(())
    }

    /// Writes `metrics.json` from the finished records of the selected episodes `order` (ids,
    /// in split order): the means, how many were selected and failed, whether all of them
    /// finished, and the nDTW reference used.
    pub fn write_metrics(
        &self,
        split: &str,
        agent: &str,
        order: &[String],
        ndtw_reference: &str,
    ) -> Result<(Summary, Vec<EpisodeRecord>)> {
        let pos: std::collections::HashMap<&str, usize> = order
            .iter()
            .enumerate()
            .map(|(i, id)| (id.as_str(), i))
            .collect();
        let mut recs: Vec<EpisodeRecord> = self
            .done
            .iter()
            .filter(|r| pos.contains_key(r.episode_id.as_str()))
            .cloned()
            .collect();
        recs.sort_by_key(|r| pos[r.episode_id.as_str()]);
        let summary = Summary::of_run(split, agent, &recs, order.len(), ndtw_reference);
        let text = serde_json::to_string_pretty(&summary)
            .map_err(|e| EvalError::serialise("metrics.json", e))?
            + "\n";
        write_atomic(&self.dir.join("metrics.json"), text.as_bytes())?;
        Ok((summary, recs))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rec(id: &str, error: Option<&str>) -> EpisodeRecord {
        let ep: stbooster_scenes::episodes::Episode = serde_json::from_value(serde_json::json!({
            "episode_id": id, "trajectory_id": 1, "scene_id": "s",
            "start_position": [0.0, 0.0, 0.0], "start_rotation": [0.0, 0.0, 0.0, 1.0],
            "info": {"geodesic_distance": 1.0}, "goals": [{"position": [1.0, 0.0, 0.0]}],
            "instruction": {"instruction_text": "go"}, "reference_path": [[0.0, 0.0, 0.0]]
        }))
        .unwrap();
        EpisodeRecord::empty(&ep, error.map(String::from))
    }

    fn metrics(dir: &Path) -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(dir.join("metrics.json")).unwrap()).unwrap()
    }

    fn identity(agent: &str, fnv: Option<&str>, config: serde_json::Value) -> RunIdentity {
        RunIdentity::new(
            "val_unseen",
            agent,
            Some(Path::new("checkpoints/cpu.safetensors")),
            fnv,
            &config,
        )
        .unwrap()
    }

    #[test]
    fn a_run_directory_is_claimed_once_and_resumed_by_the_same_run_only() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("run");
        let cfg = serde_json::json!({"eval": {"seed": 1}, "train": {"lr": 0.1}});
        let id = identity("teacher", Some("00ff"), cfg.clone());
        id.claim(&out).unwrap();
        let written: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("run.json")).unwrap()).unwrap();
        assert_eq!(
            written,
            serde_json::json!({
                "split": "val_unseen", "agent": "teacher",
                "checkpoint": "checkpoints/cpu.safetensors", "checkpoint_fnv": "00ff",
                "config": {"eval": {"seed": 1}},
            })
        );
        // the same run resumes, and so does one whose `[train]` alone differs
        id.claim(&out).unwrap();
        let other_train = serde_json::json!({"eval": {"seed": 1}, "train": {"lr": 0.5}});
        identity("teacher", Some("00ff"), other_train)
            .claim(&out)
            .unwrap();
        // another run is refused, its first differing field and both values named
        let err = identity("random", Some("00ff"), cfg.clone())
            .claim(&out)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("another `agent` (\"teacher\" vs \"random\")")
                && err.contains(&out.display().to_string()),
            "{err}"
        );
        let err = identity("teacher", Some("0100"), cfg.clone())
            .claim(&out)
            .unwrap_err()
            .to_string();
        assert!(err.contains("another `checkpoint_fnv`"), "{err}");
        let err = identity(
            "teacher",
            Some("00ff"),
            serde_json::json!({"eval": {"seed": 2}}),
        )
        .claim(&out)
        .unwrap_err()
        .to_string();
        assert!(err.contains("another `config`"), "{err}");
    }

    #[test]
    fn an_unreadable_run_description_is_named() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("run.json"), "{ torn").unwrap();
        let err = identity("teacher", None, serde_json::json!({}))
            .claim(dir.path())
            .unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.contains("run.json: unreadable run description"),
            "{msg}"
        );
    }

    #[test]
    fn a_line_that_is_no_record_names_the_file_and_line() {
        let dir = tempfile::tempdir().unwrap();
        let mut run = RunDir::open(dir.path()).unwrap();
        run.append(rec("1", None)).unwrap();
        drop(run);
        let path = dir.path().join("episodes.jsonl");
        let mut text = std::fs::read_to_string(&path).unwrap();
        text.push_str("{\"episode_id\": 2}\n");
        std::fs::write(&path, text).unwrap();
        let err = RunDir::open(dir.path()).unwrap_err();
        assert!(matches!(err, EvalError::Record { line: 2, .. }), "{err:?}");
        let msg = err.to_string();
        assert!(
            msg.starts_with(&format!(
                "{}: line 2 is not an episode record",
                path.display()
            )),
            "{msg}"
        );
    }

    /// Regression (issue 19): an interrupted run and a run whose every episode failed wrote
    /// `metrics.json` with nothing saying so (and `-0.0` means).
    #[test]
    fn metrics_say_how_many_were_selected_failed_and_whether_the_run_is_complete() {
        let dir = tempfile::tempdir().unwrap();
        let mut run = RunDir::open(dir.path()).unwrap();
        run.append(rec("1", None)).unwrap();
        run.append(rec("2", Some("scene not found"))).unwrap();
        let order: Vec<String> = ["1", "2", "3"].map(String::from).to_vec();
        let (s, recs) = run
            .write_metrics("val", "teacher", &order, "gt_locations")
            .unwrap();
        assert_eq!(recs.len(), 2);
        let m = metrics(dir.path());
        assert_eq!(m["episodes"], 1);
        assert_eq!(m["episodes_total"], 3);
        assert_eq!(m["episodes_failed"], 1);
        assert_eq!(m["complete"], false);
        assert_eq!(m["ndtw_reference"], "gt_locations");
        assert!(s.problem().unwrap().contains("2 of the 3 selected"));

        run.append(rec("3", Some("scene not found"))).unwrap();
        let (s, _) = run
            .write_metrics("val", "teacher", &order, "gt_locations")
            .unwrap();
        assert!(s.complete && s.problem().is_none(), "{s:?}");

        // every episode failed: complete, but a problem; the means are 0, not -0
        let dir = tempfile::tempdir().unwrap();
        let mut run = RunDir::open(dir.path()).unwrap();
        run.append(rec("1", Some("x"))).unwrap();
        let (s, _) = run
            .write_metrics("val", "teacher", &["1".to_string()], "reference_path")
            .unwrap();
        assert!(s
            .problem()
            .unwrap()
            .contains("every one of the 1 episodes failed"));
        assert_eq!(s.mean.SR.to_string(), "0");

        // records of episodes outside the selection (an earlier, larger run) are left out
        let (s, recs) = run
            .write_metrics("val", "teacher", &[], "gt_locations")
            .unwrap();
        assert_eq!((s.episodes_total, recs.len(), s.complete), (0, 0, true));
    }
}
