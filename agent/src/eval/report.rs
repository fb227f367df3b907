//! `DIR/report.md` (issue "Eval episodes end to end"): the VLN-CE metrics table with 95 %
//! confidence intervals, the episodes that failed with an error, and the paper's analysis
//! breakdowns (SPEC §5): results by instruction complexity — words, spatial terms, landmark nouns
//! and numerals, each split into low / mid / high buckets by fixed thresholds — and expert
//! agreement (LSR, GSR, GEL). Pure: records in, Markdown out; [`write_report`] is the only I/O.
//!
//! Confidence intervals use the normal approximation on the per-episode values:
//! `mean ± 1.96 · s / √n`, `s` the sample standard deviation (`n − 1` in the denominator), over
//! the episodes without an error, clipped to the metric's range (rates to [0, 100] %, lengths to
//! ≥ 0). With fewer than two episodes there is no interval ("—").

use crate::model::policy::Expert;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use stbooster_scenes::atomic::write_atomic;

use super::record::{EpisodeRecord, Summary};
use super::EvalError;

/// The normal quantile of a two-sided 95 % interval.
pub const Z_95: f64 = 1.959_963_984_540_054;

/// Spatial terms counted in an instruction (whole lower-case words).
pub const SPATIAL_TERMS: &[&str] = &[
    "left", "right", "turn", "turns", "turning", "turned", "straight", "around", "forward",
    "ahead", "past", "into", "through", "behind", "front", "next", "near", "beside",
];

/// Landmark nouns: furniture and rooms (whole words; a plural `-s` / `-es` is stripped). Heads of
/// compounds count once: "dining table" is one `table`, "living room" one `room`.
pub const LANDMARK_NOUNS: &[&str] = &[
    "bed",
    "sofa",
    "couch",
    "table",
    "chair",
    "desk",
    "fridge",
    "refrigerator",
    "counter",
    "stove",
    "oven",
    "toilet",
    "sink",
    "bathtub",
    "tub",
    "shelf",
    "shelves",
    "bookshelf",
    "bookcase",
    "plant",
    "lamp",
    "tv",
    "television",
    "rug",
    "carpet",
    "cabinet",
    "sideboard",
    "wardrobe",
    "closet",
    "bench",
    "nightstand",
    "armchair",
    "kitchen",
    "bedroom",
    "bathroom",
    "washroom",
    "hallway",
    "hall",
    "corridor",
    "office",
    "study",
    "lounge",
    "room",
    "door",
    "doorway",
    "stairs",
    "staircase",
    "window",
];

/// Number words counted as numerals (besides words starting with a digit: "3", "2nd").
pub const NUMBER_WORDS: &[&str] = &[
    "one", "two", "three", "four", "five", "six", "seven", "eight", "nine", "ten",
];

/// Complexity counts of one instruction.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct InstructionCounts {
    pub words: usize,
    pub spatial: usize,
    pub landmarks: usize,
    pub numerals: usize,
}

/// Counts words (maximal runs of ASCII letters and digits, lower-cased), spatial terms, landmark
/// nouns and numerals in `text`.
pub fn instruction_counts(text: &str) -> InstructionCounts {
    let lower = text.to_ascii_lowercase();
    let mut n = InstructionCounts::default();
    for w in lower
        .split(|c: char| !c.is_ascii_alphanumeric())
        .filter(|w| !w.is_empty())
    {
        n.words += 1;
        n.spatial += SPATIAL_TERMS.contains(&w) as usize;
        n.landmarks += is_landmark(w) as usize;
        let numeral = w.starts_with(|c: char| c.is_ascii_digit()) || NUMBER_WORDS.contains(&w);
        n.numerals += numeral as usize;
    }
    n
}

fn is_landmark(w: &str) -> bool {
    let known = |s: &str| LANDMARK_NOUNS.contains(&s);
    known(w) || w.strip_suffix("es").is_some_and(known) || w.strip_suffix('s').is_some_and(known)
}

/// One way of bucketing instructions: a count and two thresholds — low is `≤ low_max`, mid is
/// `low_max + 1 ..= mid_max`, high is `> mid_max`.
#[derive(Debug, Clone, Copy)]
pub struct Bucketing {
    pub name: &'static str,
    pub count: fn(&InstructionCounts) -> usize,
    pub low_max: usize,
    pub mid_max: usize,
}

/// The four bucketings of the report. The thresholds are fixed (so reports of different runs and
/// agents compare bucket for bucket), set near the tertiles of the generated train split's
/// instructions (about 40 words, 7 spatial terms, 5 landmarks; numerals are rare, so their
/// buckets are 0 / 1 / ≥ 2).
pub const BUCKETINGS: [Bucketing; 4] = [
    Bucketing {
        name: "words",
        count: |c| c.words,
        low_max: 32,
        mid_max: 45,
    },
    Bucketing {
        name: "spatial terms",
        count: |c| c.spatial,
        low_max: 6,
        mid_max: 9,
    },
    Bucketing {
        name: "landmark nouns",
        count: |c| c.landmarks,
        low_max: 4,
        mid_max: 6,
    },
    Bucketing {
        name: "numerals",
        count: |c| c.numerals,
        low_max: 0,
        mid_max: 1,
    },
];

impl Bucketing {
    /// 0 (low), 1 (mid) or 2 (high).
    pub fn bucket(&self, counts: &InstructionCounts) -> usize {
        let n = (self.count)(counts);
        if n <= self.low_max {
            0
        } else if n <= self.mid_max {
            1
        } else {
            2
        }
    }

    /// The buckets' ranges as text: `≤ 32`, `33–45`, `≥ 46`.
    pub fn ranges(&self) -> [String; 3] {
        let mid = if self.low_max + 1 == self.mid_max {
            format!("{}", self.mid_max)
        } else {
            format!("{}–{}", self.low_max + 1, self.mid_max)
        };
        let low = if self.low_max == 0 {
            "0".to_string()
        } else {
            format!("≤ {}", self.low_max)
        };
        [low, mid, format!("≥ {}", self.mid_max + 1)]
    }
}

/// Per-bucket results: episodes, SR and SPL (fractions; `None` for an empty bucket).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct BucketStats {
    pub episodes: usize,
    pub sr: Option<f64>,
    pub spl: Option<f64>,
}

/// The low / mid / high results of `bucketing` over the error-free `records`.
pub fn bucket_stats(bucketing: &Bucketing, records: &[EpisodeRecord]) -> [BucketStats; 3] {
    let mut sums = [(0usize, 0.0f64, 0.0f64); 3];
    for r in records.iter().filter(|r| r.error.is_none()) {
        let b = bucketing.bucket(&instruction_counts(&r.instruction));
        sums[b].0 += 1;
        sums[b].1 += r.success as u8 as f64;
        sums[b].2 += r.SPL;
    }
    sums.map(|(n, sr, spl)| BucketStats {
        episodes: n,
        sr: (n > 0).then(|| sr / n as f64),
        spl: (n > 0).then(|| spl / n as f64),
    })
}

/// Mean and 95 % normal-approximation interval `(mean, lo, hi)` of `values`; `None` with fewer
/// than two values. Not clipped.
pub fn mean_ci95(values: &[f64]) -> Option<(f64, f64, f64)> {
    let n = values.len();
    if n < 2 {
        return None;
    }
    let mean = values.iter().sum::<f64>() / n as f64;
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
    let half = Z_95 * var.sqrt() / (n as f64).sqrt();
    Some((mean, mean - half, mean + half))
}

/// GEL: the fraction of decisions whose experts agree, among those where both experts chose
/// (`experts_agree` is `Some`), over the error-free `records`; with the number of such decisions.
pub fn expert_agreement(records: &[EpisodeRecord]) -> (Option<f64>, usize) {
    let known: Vec<bool> = records
        .iter()
        .filter(|r| r.error.is_none())
        .flat_map(|r| r.decisions.iter().filter_map(|d| d.experts_agree))
        .collect();
    let agree = known.iter().filter(|&&a| a).count();
    let gel = (!known.is_empty()).then(|| agree as f64 / known.len() as f64);
    (gel, known.len())
}

/// A metric of the table: its name, whether it is a rate (shown in %), how to read it.
struct Metric {
    name: &'static str,
    rate: bool,
    value: fn(&Summary) -> f64,
    of: fn(&EpisodeRecord) -> f64,
}

const METRICS: [Metric; 7] = [
    Metric {
        name: "TL (m)",
        rate: false,
        value: |s| s.mean.TL,
        of: |r| r.TL,
    },
    Metric {
        name: "NE (m)",
        rate: false,
        value: |s| s.mean.NE,
        of: |r| r.NE,
    },
    Metric {
        name: "OSR (%)",
        rate: true,
        value: |s| s.mean.OSR,
        of: |r| r.OSR,
    },
    Metric {
        name: "SR (%)",
        rate: true,
        value: |s| s.mean.SR,
        of: |r| r.success as u8 as f64,
    },
    Metric {
        name: "SPL (%)",
        rate: true,
        value: |s| s.mean.SPL,
        of: |r| r.SPL,
    },
    Metric {
        name: "nDTW (%)",
        rate: true,
        value: |s| s.mean.nDTW,
        of: |r| r.nDTW,
    },
    Metric {
        name: "SDTW (%)",
        rate: true,
        value: |s| s.mean.SDTW,
        of: |r| r.SDTW,
    },
];

/// A metric's value as shown: rates in percent with one decimal, lengths in metres with two.
fn shown(v: f64, rate: bool) -> String {
    if rate {
        format!("{:.1}", 100.0 * v)
    } else {
        format!("{v:.2}")
    }
}

fn shown_opt(v: Option<f64>, rate: bool) -> String {
    v.map_or_else(|| "—".to_string(), |v| shown(v, rate))
}

/// `report.md`: the metrics of `summary` with confidence intervals over the error-free
/// `records`, the episodes with errors, and the analysis breakdowns.
pub fn render_report(summary: &Summary, records: &[EpisodeRecord]) -> String {
    render_report_expert(summary, records, Expert::Hybrid)
}

/// [`render_report`] for a run whose decisions `expert` made: a grid-expert run's SR is the LSR,
/// a graph-expert run's the GSR.
pub fn render_report_expert(
    summary: &Summary,
    records: &[EpisodeRecord],
    expert: Expert,
) -> String {
    let ok: Vec<&EpisodeRecord> = records.iter().filter(|r| r.error.is_none()).collect();
    let failed: Vec<&EpisodeRecord> = records.iter().filter(|r| r.error.is_some()).collect();
    let mut out = String::new();
    // Writing to a String cannot fail; `let _ =` keeps that in one place per line.
    let _ = writeln!(out, "# Evaluation report\n");
    let _ = writeln!(
        out,
        "Split `{}`, agent `{}`: {} episodes evaluated, {} with errors (excluded from every \
         figure below).\n",
        summary.split,
        summary.agent,
        summary.episodes,
        failed.len()
    );

    let _ = writeln!(out, "## Metrics\n");
    let header: Vec<&str> = METRICS.iter().map(|m| m.name).collect();
    let _ = writeln!(out, "| | {} |", header.join(" | "));
    let _ = writeln!(out, "|---|{}", "---:|".repeat(METRICS.len()));
    let means: Vec<String> = METRICS
        .iter()
        .map(|m| shown((m.value)(summary), m.rate))
        .collect();
    let _ = writeln!(out, "| mean | {} |", means.join(" | "));
    let cis: Vec<String> = METRICS
        .iter()
        .map(|m| {
            let values: Vec<f64> = ok.iter().map(|r| (m.of)(r)).collect();
            match mean_ci95(&values) {
                Some((_, lo, hi)) => {
                    let (lo, hi) = if m.rate {
                        (lo.clamp(0.0, 1.0), hi.clamp(0.0, 1.0))
                    } else {
                        (lo.max(0.0), hi.max(0.0))
                    };
                    format!("{} – {}", shown(lo, m.rate), shown(hi, m.rate))
                }
                None => "—".to_string(),
            }
        })
        .collect();
    let _ = writeln!(out, "| 95% CI | {} |\n", cis.join(" | "));
    let _ = writeln!(
        out,
        "Rates in percent, lengths in metres; means over episodes (`metrics.json`). 95% \
         confidence intervals: normal approximation on the per-episode values, mean ± 1.96·s/√n \
         (s the sample standard deviation), clipped to the metric's range; \"—\" with fewer than \
         two episodes."
    );
    if summary.episodes != ok.len() {
        let _ = writeln!(
            out,
            "\n**Note:** `metrics.json` counts {} episodes but {} error-free records were given; \
             the intervals are over the records.",
            summary.episodes,
            ok.len()
        );
    }

    let _ = writeln!(out, "\n## Episodes with errors\n");
    if failed.is_empty() {
        let _ = writeln!(out, "None.");
    } else {
        let _ = writeln!(out, "{} episodes could not be run:\n", failed.len());
        for r in &failed {
            let msg = r.error.as_deref().unwrap_or_default();
            let msg = msg.split_whitespace().collect::<Vec<_>>().join(" ");
            let _ = writeln!(
                out,
                "- episode `{}` (scene `{}`): {}",
                r.episode_id, r.scene_id, msg
            );
        }
    }

    let _ = writeln!(out, "\n## Instruction complexity\n");
    let _ = writeln!(
        out,
        "SR and SPL (%) by the number of words, spatial terms, landmark nouns and numerals in the \
         instruction, each in three buckets by fixed thresholds (the same in every report). \
         Spatial terms: {}. Landmark nouns (plural -s/-es stripped): {}. Numerals: words \
         starting with a digit, and {}.\n",
        SPATIAL_TERMS.join(", "),
        LANDMARK_NOUNS.join(", "),
        NUMBER_WORDS.join(", ")
    );
    let _ = writeln!(
        out,
        "| count | bucket | range | episodes | SR (%) | SPL (%) |"
    );
    let _ = writeln!(out, "|---|---|---|---:|---:|---:|");
    for b in &BUCKETINGS {
        let stats = bucket_stats(b, records);
        for ((label, range), s) in ["low", "mid", "high"].iter().zip(b.ranges()).zip(stats) {
            let _ = writeln!(
                out,
                "| {} | {} | {} | {} | {} | {} |",
                b.name,
                label,
                range,
                s.episodes,
                shown_opt(s.sr, true),
                shown_opt(s.spl, true)
            );
        }
    }

    let _ = writeln!(out, "\n## Expert agreement\n");
    let (gel, n) = expert_agreement(records);
    let _ = writeln!(out, "| LSR (%) | GSR (%) | GEL (%) |");
    let _ = writeln!(out, "|---:|---:|---:|");
    let lsr = (expert == Expert::Grid).then_some(summary.mean.SR);
    let gsr = (expert == Expert::Graph).then_some(summary.mean.SR);
    let _ = writeln!(
        out,
        "| {} | {} | {} |\n",
        shown_opt(lsr, true),
        shown_opt(gsr, true),
        shown_opt(gel, true)
    );
    let _ = writeln!(
        out,
        "GEL: the fraction of decisions at which the graph expert's and the grid expert's best \
         actions agree, over the {n} decisions where both chose (none for model-free agents). \
         LSR / GSR (success of the grid / graph expert alone) come from runs with that expert \
         forced (`eval --expert grid|graph`); \"—\" where this run did not force it."
    );
    out
}

/// Writes `dir/report.md` atomically and returns its path.
pub fn write_report(
    dir: &Path,
    summary: &Summary,
    records: &[EpisodeRecord],
    expert: Expert,
) -> Result<PathBuf, EvalError> {
    let path = dir.join("report.md");
    write_atomic(
        &path,
        render_report_expert(summary, records, expert).as_bytes(),
    )?;
    Ok(path)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::record::DecisionRecord;

    fn record(id: &str, instruction: &str, success: bool, spl: f64, tl: f64) -> EpisodeRecord {
        EpisodeRecord {
            episode_id: id.into(),
            scene_id: "house_1".into(),
            instruction: instruction.into(),
            stopped: true,
            success,
            TL: tl,
            NE: if success { 1.0 } else { 5.0 },
            OSR: success as u8 as f64,
            SPL: spl,
            nDTW: 0.5,
            SDTW: 0.5 * success as u8 as f64,
            geodesic_start: 5.0,
            trajectory: vec![],
            actions: vec![],
            decisions: vec![],
            error: None,
        }
    }

    fn agree(a: Option<bool>) -> DecisionRecord {
        DecisionRecord {
            step: 0,
            position: [0.0; 3],
            candidates: vec![],
            fused_candidates: vec![],
            chosen: None,
            gamma: None,
            stop_prob: None,
            visited_nodes: vec![],
            ghost_nodes: vec![],
            gah: None,
            heading: 0.0,
            experts_agree: a,
            room_here: None,
        }
    }

    #[test]
    fn counts_words_spatial_terms_landmarks_and_numerals() {
        let c = instruction_counts(
            "Turn left, walk past the two Sofas into the living room; stop 3 m ahead of the \
             benches, next to the dining table.",
        );
        assert_eq!(
            c,
            InstructionCounts {
                // turn left walk past the two sofas into the living room stop 3 m ahead of the
                // benches next to the dining table
                words: 23,
                // turn left past into ahead next
                spatial: 6,
                // sofas room benches table
                landmarks: 4,
                // two 3
                numerals: 2,
            }
        );
        assert_eq!(instruction_counts(""), InstructionCounts::default());
        // "2nd" is a numeral; "tables" a landmark; "turning" a spatial term; "often" is not "ten".
        let c = instruction_counts("take the 2nd turning often near tables");
        assert_eq!((c.numerals, c.landmarks, c.spatial), (1, 1, 2));
    }

    #[test]
    fn buckets_split_at_the_thresholds() {
        let words = &BUCKETINGS[0];
        let of = |n: usize| {
            words.bucket(&InstructionCounts {
                words: n,
                ..Default::default()
            })
        };
        assert_eq!([of(0), of(32), of(33), of(45), of(46)], [0, 0, 1, 1, 2]);
        assert_eq!(words.ranges(), ["≤ 32", "33–45", "≥ 46"].map(String::from));
        assert_eq!(BUCKETINGS[3].ranges(), ["0", "1", "≥ 2"].map(String::from));
    }

    #[test]
    fn bucket_stats_on_hand_made_records() {
        let numerals = &BUCKETINGS[3];
        let mut failed = record("9", "go two three four", true, 1.0, 1.0);
        failed.error = Some("scene missing".into());
        let records = [
            record("1", "go to the bed", true, 0.8, 1.0),
            record("2", "go to the sofa", false, 0.0, 1.0),
            record("3", "walk 2 metres", true, 0.6, 1.0),
            failed, // would be "high"; errors are left out
        ];
        let [low, mid, high] = bucket_stats(numerals, &records);
        assert_eq!(low.episodes, 2);
        assert_eq!(low.sr, Some(0.5));
        assert!((low.spl.unwrap() - 0.4).abs() < 1e-12);
        assert_eq!((mid.episodes, mid.sr, mid.spl), (1, Some(1.0), Some(0.6)));
        assert_eq!((high.episodes, high.sr, high.spl), (0, None, None));

        let md = render_report(&Summary::of("val_unseen", "teacher", &records), &records);
        assert!(
            md.contains("| numerals | low | 0 | 2 | 50.0 | 40.0 |"),
            "{md}"
        );
        assert!(
            md.contains("| numerals | mid | 1 | 1 | 100.0 | 60.0 |"),
            "{md}"
        );
        assert!(md.contains("| numerals | high | ≥ 2 | 0 | — | — |"), "{md}");
    }

    #[test]
    fn confidence_interval_by_hand() {
        // SR 1, 0, 1, 1: mean 0.75, s = √((3 · 0.0625 + 0.5625) / 3) = 0.5,
        // half-width 1.96 · 0.5 / 2 = 0.49 → [0.26, 1.24], clipped to 100 %.
        // TL 2, 4, 6, 8: mean 5, s = √(20 / 3) = 2.5820, half-width 1.96 · 2.5820 / 2 = 2.5303.
        let records = [
            record("1", "a", true, 1.0, 2.0),
            record("2", "a", false, 0.0, 4.0),
            record("3", "a", true, 1.0, 6.0),
            record("4", "a", true, 1.0, 8.0),
        ];
        let (m, lo, hi) = mean_ci95(&[1.0, 0.0, 1.0, 1.0]).unwrap();
        assert_eq!(m, 0.75);
        assert!(
            (lo - 0.26).abs() < 1e-4 && (hi - 1.24).abs() < 1e-4,
            "{lo} {hi}"
        );
        let (m, lo, hi) = mean_ci95(&[2.0, 4.0, 6.0, 8.0]).unwrap();
        assert_eq!(m, 5.0);
        assert!(
            (lo - 2.4697).abs() < 1e-4 && (hi - 7.5303).abs() < 1e-4,
            "{lo} {hi}"
        );
        assert_eq!(mean_ci95(&[1.0]), None);

        let summary = Summary::of("val_unseen", "stbooster", &records);
        let md = render_report(&summary, &records);
        let table = "| | TL (m) | NE (m) | OSR (%) | SR (%) | SPL (%) | nDTW (%) | SDTW (%) |";
        assert!(md.contains(table), "{md}");
        // TL and SR columns, in order.
        assert!(
            md.contains("| mean | 5.00 | 2.00 | 75.0 | 75.0 | 75.0 | 50.0 | 37.5 |"),
            "{md}"
        );
        assert!(md.contains("| 95% CI | 2.47 – 7.53 | "), "{md}");
        assert!(md.contains(" | 26.0 – 100.0 | 26.0 – 100.0 | 26.0 – 100.0 | 50.0 – 50.0 | "));
        assert!(md.contains("normal approximation"));
    }

    #[test]
    fn one_episode_has_no_interval() {
        let records = [record("1", "a", true, 1.0, 2.0)];
        let md = render_report(&Summary::of("s", "a", &records), &records);
        assert!(
            md.contains("| 95% CI | — | — | — | — | — | — | — |"),
            "{md}"
        );
    }

    #[test]
    fn error_episodes_are_listed_with_their_message() {
        let mut bad = record("17", "a", false, 0.0, 0.0);
        bad.error = Some("scene house_9 missing:\n  run `stbooster data`".into());
        let records = [record("1", "a", true, 1.0, 2.0), bad];
        let md = render_report(&Summary::of("val_unseen", "stbooster", &records), &records);
        assert!(md.contains("1 episodes evaluated, 1 with errors"), "{md}");
        assert!(
            md.contains(
                "- episode `17` (scene `house_1`): scene house_9 missing: run `stbooster data`"
            ),
            "{md}"
        );
        let clean = [record("1", "a", true, 1.0, 2.0)];
        let md = render_report(&Summary::of("s", "a", &clean), &clean);
        assert!(md.contains("## Episodes with errors\n\nNone."), "{md}");
    }

    #[test]
    fn gel_counts_only_decisions_with_both_experts() {
        let mut a = record("1", "a", true, 1.0, 2.0);
        a.decisions = vec![agree(Some(true)), agree(Some(false)), agree(None)];
        let mut b = record("2", "a", true, 1.0, 2.0);
        b.decisions = vec![agree(Some(true)), agree(Some(true))];
        let mut failed = record("3", "a", true, 1.0, 2.0);
        failed.decisions = vec![agree(Some(false))];
        failed.error = Some("crashed".into());
        let records = [a, b, failed];
        assert_eq!(expert_agreement(&records), (Some(0.75), 4));
        let md = render_report(&Summary::of("s", "a", &records), &records);
        assert!(md.contains("| — | — | 75.0 |"), "{md}");
        assert!(md.contains("over the 4 decisions"), "{md}");

        let none = [record("1", "a", true, 1.0, 2.0)];
        assert_eq!(expert_agreement(&none), (None, 0));
        let md = render_report(&Summary::of("s", "a", &none), &none);
        assert!(md.contains("| — | — | — |"), "{md}");
    }

    #[test]
    fn writes_report_md() {
        let dir = tempfile::tempdir().unwrap();
        let records = [record("1", "a", true, 1.0, 2.0)];
        let path = write_report(
            dir.path(),
            &Summary::of("s", "a", &records),
            &records,
            Expert::Hybrid,
        )
        .unwrap();
        let md = render_report_expert(&Summary::of("s", "a", &records), &records, Expert::Grid);
        assert!(md.contains("| LSR (%) | GSR (%) | GEL (%) |"));
        assert_eq!(path, dir.path().join("report.md"));
        let text = std::fs::read_to_string(path).unwrap();
        assert!(text.starts_with("# Evaluation report"));
    }
}
