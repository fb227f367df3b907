//! Regression suites (`stbooster regress --suite configs/regress.toml`): a fixed list of cases
//! (config, checkpoint, agent, candidates, split, episodes, seed), each run and compared metric by
//! metric with a committed golden file within per-metric tolerances. On CPU a suite is
//! bit-identical run to run, so the default tolerances are zero.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::record::Summary;

/// The metrics a suite compares, in table order.
pub const METRICS: [&str; 7] = ["TL", "NE", "OSR", "SR", "SPL", "nDTW", "SDTW"];

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Suite {
    /// The golden file, relative to the suite file.
    pub golden: PathBuf,
    /// Absolute tolerance per metric (missing: 0).
    #[serde(default)]
    pub tolerance: BTreeMap<String, f64>,
    #[serde(rename = "case")]
    pub cases: Vec<Case>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Case {
    pub name: String,
    pub config: PathBuf,
    #[serde(default)]
    pub checkpoint: Option<PathBuf>,
    pub agent: super::run::AgentKind,
    #[serde(default)]
    pub candidates: Option<super::run::CandidateSource>,
    pub split: String,
    /// The first N episodes of the split.
    pub episodes: usize,
    #[serde(default)]
    pub seed: u64,
}

/// `golden.json`: case name → metric → value.
pub type Golden = BTreeMap<String, BTreeMap<String, f64>>;

#[derive(Debug, thiserror::Error)]
pub enum RegressError {
    #[error("{path}: {message}")]
    Read { path: PathBuf, message: String },
}

impl Suite {
    pub fn load(path: &Path) -> Result<Suite, RegressError> {
        let text = std::fs::read_to_string(path).map_err(|e| RegressError::Read {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        let suite: Suite = toml::from_str(&text).map_err(|e| RegressError::Read {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        for k in suite.tolerance.keys() {
            if !METRICS.contains(&k.as_str()) {
                return Err(RegressError::Read {
                    path: path.to_path_buf(),
                    message: format!("field `tolerance.{k}`: not a metric (one of {METRICS:?})"),
                });
            }
        }
        Ok(suite)
    }
}

/// A summary's metrics by name.
pub fn metrics_of(s: &Summary) -> BTreeMap<String, f64> {
    [
        ("TL", s.mean.TL),
        ("NE", s.mean.NE),
        ("OSR", s.mean.OSR),
        ("SR", s.mean.SR),
        ("SPL", s.mean.SPL),
        ("nDTW", s.mean.nDTW),
        ("SDTW", s.mean.SDTW),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect()
}

/// One row of the comparison.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    pub case: String,
    pub metric: String,
    pub golden: Option<f64>,
    pub now: f64,
    pub regressed: bool,
}

/// Compares `now` (case → metrics) with `golden`; a metric regresses when it moved by more
/// than its tolerance, or when the case has no golden values.
pub fn compare(golden: &Golden, now: &Golden, tolerance: &BTreeMap<String, f64>) -> Vec<Row> {
    let mut rows = vec![];
    for (case, metrics) in now {
        for m in METRICS {
            let v = metrics.get(m).copied().unwrap_or(f64::NAN);
            let g = golden.get(case).and_then(|c| c.get(m)).copied();
            let tol = tolerance.get(m).copied().unwrap_or(0.0);
            let regressed = match g {
                Some(g) => v.is_nan() || (v - g).abs() > tol + 1e-12,
                None => true,
            };
            rows.push(Row {
                case: case.clone(),
                metric: m.to_string(),
                golden: g,
                now: v,
                regressed,
            });
        }
    }
    rows
}

/// The table `stbooster regress` prints: every metric that moved, or all when `all`.
pub fn table(rows: &[Row], all: bool) -> String {
    let mut s = String::from(
        "| case | metric | golden | now | Δ | status |\n| --- | --- | --- | --- | --- | --- |\n",
    );
    for r in rows
        .iter()
        .filter(|r| all || r.regressed || r.golden != Some(r.now))
    {
        let (g, d) = match r.golden {
            Some(g) => (format!("{g:.4}"), format!("{:+.4}", r.now - g)),
            None => ("—".into(), "—".into()),
        };
        s.push_str(&format!(
            "| {} | {} | {g} | {:.4} | {d} | {} |\n",
            r.case,
            r.metric,
            r.now,
            if r.regressed { "REGRESSED" } else { "ok" }
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn g(case: &str, sr: f64, tl: f64) -> Golden {
        let mut m: BTreeMap<String, f64> = METRICS.iter().map(|k| (k.to_string(), 0.5)).collect();
        m.insert("SR".into(), sr);
        m.insert("TL".into(), tl);
        [(case.to_string(), m)].into()
    }

    #[test]
    fn moves_beyond_the_tolerance_regress() {
        let tol: BTreeMap<String, f64> = [("TL".to_string(), 0.1)].into();
        let rows = compare(&g("a", 0.9, 10.0), &g("a", 0.9, 10.05), &tol);
        assert!(rows.iter().all(|r| !r.regressed), "within tolerance");
        let rows = compare(&g("a", 0.9, 10.0), &g("a", 0.8, 10.0), &tol);
        let bad: Vec<&Row> = rows.iter().filter(|r| r.regressed).collect();
        assert_eq!(bad.len(), 1);
        assert_eq!(bad[0].metric, "SR");
        assert!(table(&rows, false).contains("REGRESSED"));
        // a case without golden values regresses (bless it first)
        let rows = compare(&Golden::new(), &g("b", 0.9, 1.0), &tol);
        assert!(rows.iter().all(|r| r.regressed));
    }

    #[test]
    fn the_shipped_suite_parses() {
        let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/regress.toml");
        let s = Suite::load(&p).unwrap();
        assert!(!s.cases.is_empty());
    }
}
