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

    /// Writes `metrics.json` from the finished records, ordered as `order` (episode ids).
    pub fn write_metrics(
        &self,
        split: &str,
        agent: &str,
        order: &[String],
    ) -> Result<(Summary, Vec<EpisodeRecord>)> {
        let pos = |id: &str| order.iter().position(|o| o == id).unwrap_or(usize::MAX);
        let mut recs = self.done.clone();
        recs.sort_by_key(|r| pos(&r.episode_id));
        let summary = Summary::of(split, agent, &recs);
        let text = serde_json::to_string_pretty(&summary)? + "\n";
        write_atomic(&self.dir.join("metrics.json"), text.as_bytes())?;
        Ok((summary, recs))
    }
}
