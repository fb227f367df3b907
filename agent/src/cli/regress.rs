//! `regress`: a suite's cases evaluated and compared with (or blessed into) its golden metrics.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::Args;

use super::eval::{run_eval, EvalArgs};

#[derive(Args, Debug)]
pub struct RegressArgs {
    #[arg(long, default_value = "configs/regress.toml")]
    suite: PathBuf,
    /// Rewrite the golden file with this run's metrics.
    #[arg(long)]
    bless: bool,
    /// Run only the cases whose name contains this.
    #[arg(long)]
    only: Option<String>,
    #[arg(long)]
    data: Option<PathBuf>,
}

pub fn regress(a: RegressArgs) -> Result<ExitCode> {
    use stbooster::eval::regress::{compare, metrics_of, table, Golden, Suite};
    use stbooster::model::agent::resolve;
    let suite = Suite::load(&a.suite)?;
    let golden_path = a
        .suite
        .parent()
        .unwrap_or(Path::new("."))
        .join(&suite.golden);
    let golden: Golden = if golden_path.is_file() {
        serde_json::from_str(&std::fs::read_to_string(&golden_path)?)
            .with_context(|| format!("{}: not a golden metrics file", golden_path.display()))?
    } else {
        Golden::new()
    };
    let tmp = tempfile::tempdir()?;
    let mut now = Golden::new();
    for case in suite
        .cases
        .iter()
        .filter(|c| a.only.as_ref().is_none_or(|o| c.name.contains(o.as_str())))
    {
        let args = EvalArgs {
            config: Some(resolve(&case.config)),
            split: case.split.clone(),
            episodes: Some(case.episodes.to_string()),
            checkpoint: case.checkpoint.as_ref().map(|c| resolve(c)),
            agent: case.agent,
            candidates: case.candidates,
            expert: None,
            gah: None,
            instruction: None,
            out: tmp.path().join(&case.name),
            data: a.data.clone(),
            seed: Some(case.seed),
            workers: 0,
            episode_timeout_s: 900,
            set: vec![],
            sweep: None,
            shard: None,
        };
        tracing::info!(case = %case.name, "running");
        let s = run_eval(&args).with_context(|| format!("regression case {}", case.name))?;
        now.insert(case.name.clone(), metrics_of(&s));
    }
    if a.bless {
        let mut merged = golden.clone();
        merged.extend(now.clone());
        let text = serde_json::to_string_pretty(&merged)? + "\n";
        stbooster_scenes::atomic::write_atomic(&golden_path, text.as_bytes())?;
        println!("blessed {} cases into {}", now.len(), golden_path.display());
        return Ok(ExitCode::SUCCESS);
    }
    let rows = compare(&golden, &now, &suite.tolerance);
    let bad = rows.iter().filter(|r| r.regressed).count();
    print!("{}", table(&rows, false));
    if bad > 0 {
        println!(
            "{bad} metric(s) regressed against {}",
            golden_path.display()
        );
        return Ok(ExitCode::FAILURE);
    }
    println!(
        "no regression: {} cases, {} metrics match {}",
        now.len(),
        rows.len(),
        golden_path.display()
    );
    Ok(ExitCode::SUCCESS)
}
