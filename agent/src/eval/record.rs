//! The stable output formats of `stbooster eval` (documented in the README):
//! `metrics.json` ([`Summary`]) and `episodes.jsonl` (one [`EpisodeRecord`] per line, appended
//! and flushed as each episode ends, so a killed run loses at most the episode in flight).

use serde::{Deserialize, Serialize};

use super::metrics::EpisodeMetrics;

/// A candidate waypoint as recorded: ego polar coordinates and its heat.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RecordedCandidate {
    /// Ego angle, radians counter-clockwise from the agent's heading.
    pub angle_rad: f64,
    pub distance_m: f64,
    pub score: f32,
    /// Habitat-frame position.
    pub position: [f64; 3],
}

/// One decision of an episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DecisionRecord {
    pub step: usize,
    /// Agent position when deciding.
    pub position: [f64; 3],
    /// Candidates before GAH fusion.
    pub candidates: Vec<RecordedCandidate>,
    /// Candidates after GAH fusion (equal to `candidates` when the GAH is off or for
    /// model-free agents).
    pub fused_candidates: Vec<RecordedCandidate>,
    /// `"stop"`, or the position of the chosen ghost.
    pub chosen: Option<[f64; 3]>,
    /// The gate γ (the model only).
    pub gamma: Option<f32>,
    /// Probability of stopping (the model only).
    pub stop_prob: Option<f32>,
    /// Positions of the graph's nodes at this decision: visited, then ghosts.
    pub visited_nodes: Vec<[f64; 3]>,
    pub ghost_nodes: Vec<[f64; 3]>,
    /// The GAH `[55 · 55]` (row-major, docs/DESIGN.md conventions) when it was computed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gah: Option<Vec<f32>>,
    /// Agent heading when deciding (radians, habitat).
    pub heading: f64,
    /// Whether the graph expert's and the grid expert's best actions agree (the model only;
    /// the report's GEL).
    #[serde(default)]
    pub experts_agree: Option<bool>,
    /// The room channel's probabilities for the place the agent stands (the mean of its 12
    /// views'; one per room kind, in `RoomKind::ALL` order: living room, kitchen, bedroom,
    /// bathroom, dining room, office, hallway), for a model with the room channel.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub room_here: Option<Vec<f32>>,
}

/// One line of `episodes.jsonl`. Its metrics stay top-level fields, with `success` (a bool)
/// where [`Summary`] has the rate `SR`; [`EpisodeRecord::metrics`] is the one conversion. A
/// `#[serde(flatten)]` here would make every read buffer the record's trajectory and decisions
/// whole before filling it, the price [`Summary`] (a few numbers) pays for its flattened means.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[allow(non_snake_case)] // the benchmark's metric names
pub struct EpisodeRecord {
    pub episode_id: String,
    pub scene_id: String,
    pub instruction: String,
    pub stopped: bool,
    pub success: bool,
    pub TL: f64,
    pub NE: f64,
    pub OSR: f64,
    pub SPL: f64,
    pub nDTW: f64,
    pub SDTW: f64,
    pub geodesic_start: f64,
    /// Every low-level position, `[x, y, z]` in the episode frame, start included.
    pub trajectory: Vec<[f64; 3]>,
    /// Low-level action codes (VLN-CE's: 0 STOP, 1 FORWARD, 2 LEFT, 3 RIGHT).
    pub actions: Vec<u8>,
    pub decisions: Vec<DecisionRecord>,
    /// `null`, or why the episode could not be run.
    pub error: Option<String>,
}

impl EpisodeRecord {
    /// A record of an episode that did not run (or not yet), with `error` set when given.
    pub fn empty(ep: &stbooster_scenes::episodes::Episode, error: Option<String>) -> EpisodeRecord {
        EpisodeRecord {
            episode_id: ep.episode_id.to_string(),
            scene_id: ep.scene_id.clone(),
            instruction: ep.instruction.instruction_text.clone(),
            stopped: false,
            success: false,
            TL: 0.0,
            NE: 0.0,
            OSR: 0.0,
            SPL: 0.0,
            nDTW: 0.0,
            SDTW: 0.0,
            geodesic_start: ep.info.geodesic_distance,
            trajectory: vec![],
            actions: vec![],
            decisions: vec![],
            error,
        }
    }

    pub fn metrics(&self) -> EpisodeMetrics {
        EpisodeMetrics {
            TL: self.TL,
            NE: self.NE,
            OSR: self.OSR,
            SR: self.success as u8 as f64,
            SPL: self.SPL,
            nDTW: self.nDTW,
            SDTW: self.SDTW,
        }
    }
}

/// `metrics.json`: means over the episodes that ran (rates in [0, 1], lengths in metres), and
/// what the means stand for: how many episodes were selected (`episodes_total`), how many of
/// them failed (`episodes_failed`, left out of the means), whether every selected episode has
/// a record (`complete`: `false` after Ctrl-C), and what nDTW/SDTW measured against
/// (`ndtw_reference`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[allow(non_snake_case)]
pub struct Summary {
    pub split: String,
    pub agent: String,
    /// Episodes that ran without an error (the means are over these).
    pub episodes: usize,
    /// The metrics' means over those episodes (`TL` … `SDTW` at the top level of the file).
    #[serde(flatten)]
    pub mean: EpisodeMetrics,
    /// Episodes selected for the run (finished or not).
    #[serde(default)]
    pub episodes_total: usize,
    /// Selected episodes whose record carries an error.
    #[serde(default)]
    pub episodes_failed: usize,
    /// Every selected episode has a record (files written before these fields: `true`).
    #[serde(default = "yes")]
    pub complete: bool,
    /// The reference nDTW and SDTW compare with: [`DENSE_REFERENCE`] (R2R-CE's
    /// `{split}_gt.json.gz` locations, what the benchmark uses), [`SPARSE_REFERENCE`] (the
    /// episodes' `reference_path` viewpoints, when the ground-truth file is missing), or
    /// `mixed` (the ground truth lacks some episodes). Empty when not known.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub ndtw_reference: String,
}

/// `ndtw_reference` when every episode was measured against the dense ground truth.
pub const DENSE_REFERENCE: &str = "gt_locations";
/// `ndtw_reference` when every episode was measured against its sparse `reference_path`.
pub const SPARSE_REFERENCE: &str = "reference_path";

fn yes() -> bool {
    true
}

impl Summary {
    /// Means over the records without an error; every record counts as selected.
    pub fn of(split: &str, agent: &str, records: &[EpisodeRecord]) -> Summary {
        let ok: Vec<&EpisodeRecord> = records.iter().filter(|r| r.error.is_none()).collect();
        Summary {
            split: split.to_string(),
            agent: agent.to_string(),
            episodes: ok.len(),
            mean: EpisodeMetrics::mean(ok.iter().map(|r| r.metrics())),
            episodes_total: records.len(),
            episodes_failed: records.len() - ok.len(),
            complete: true,
            ndtw_reference: String::new(),
        }
    }

    /// [`Summary::of`] for a run of `selected` episodes of which `records` finished, measured
    /// against `ndtw_reference`.
    pub fn of_run(
        split: &str,
        agent: &str,
        records: &[EpisodeRecord],
        selected: usize,
        ndtw_reference: &str,
    ) -> Summary {
        Summary {
            episodes_total: selected,
            complete: records.len() >= selected,
            ndtw_reference: ndtw_reference.to_string(),
            ..Summary::of(split, agent, records)
        }
    }

    /// Why the run's numbers do not stand for the selection, if they do not: it was
    /// interrupted, or every episode failed. Such a run exits non-zero.
    pub fn problem(&self) -> Option<String> {
        if !self.complete {
            return Some(format!(
                "incomplete: {} of the {} selected episodes have a record (interrupted); metrics.json covers those and says `\"complete\": false`; rerun the same command to finish",
                self.episodes + self.episodes_failed,
                self.episodes_total
            ));
        }
        if self.episodes_total > 0 && self.episodes_failed == self.episodes_total {
            return Some(format!(
                "every one of the {} episodes failed (their errors are in episodes.jsonl and report.md)",
                self.episodes_total
            ));
        }
        None
    }
}
