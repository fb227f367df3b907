//! The run directory: `episodes.jsonl` appended and flushed per episode (a killed run loses at
//! most the episode in flight; a torn last line is dropped on resume), `metrics.json` written
//! atomically from all finished episodes, in the split's episode order.

use std::collections::HashSet;
use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use stbooster_scenes::episodes::write_atomic;

use super::record::{EpisodeRecord, Summary};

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
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let path = dir.join("episodes.jsonl");
        let mut done = vec![];
        let mut good_len = 0u64;
        if path.exists() {
            let f = File::open(&path).with_context(|| format!("reading {}", path.display()))?;
            let mut reader = BufReader::new(f);
            let mut line = String::new();
            let mut n = 0;
            loop {
                line.clear();
                let read = reader
                    .read_line(&mut line)
                    .with_context(|| format!("reading {}", path.display()))?;
                if read == 0 {
                    break;
                }
                n += 1;
                if !line.ends_with('\n') {
                    tracing::warn!(file = %path.display(), line = n, "dropping a torn last line (the run was killed while writing it)");
                    break;
                }
                let rec: EpisodeRecord = serde_json::from_str(&line).with_context(|| {
                    format!("{}: line {n} is not an episode record", path.display())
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
            .with_context(|| format!("opening {}", path.display()))?;
        file.set_len(good_len)
            .with_context(|| format!("truncating {}", path.display()))?;
        let mut file = file;
        std::io::Seek::seek(&mut file, std::io::SeekFrom::End(0))?;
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
        let mut line = serde_json::to_string(&rec)?;
        line.push('\n');
        self.file.write_all(line.as_bytes())?;
        self.file.flush()?;
        self.file.sync_data()?;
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
            text.push_str(&serde_json::to_string(r)?);
            text.push('\n');
        }
        let path = self.dir.join("episodes.jsonl");
        write_atomic(&path, text.as_bytes())?;
        self.file = OpenOptions::new()
            .append(true)
            .open(&path)
            .with_context(|| format!("opening {}", path.display()))?;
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
        let text = serde_json::to_string_pretty(&summary)? + "\n";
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
        assert_eq!(s.SR.to_string(), "0");

        // records of episodes outside the selection (an earlier, larger run) are left out
        let (s, recs) = run
            .write_metrics("val", "teacher", &[], "gt_locations")
            .unwrap();
        assert_eq!((s.episodes_total, recs.len(), s.complete), (0, 0, true));
    }
}
