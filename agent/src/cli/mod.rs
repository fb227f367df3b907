//! The command line's bodies, one module per group of commands (`main.rs` parses the arguments
//! and dispatches here): scenes and panoramas, benchmarks, evaluation, regression suites and the
//! training commands; the few helpers they share are here.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Result};
use indicatif::{ProgressBar, ProgressStyle};
use stbooster::config::Config;

pub mod bench;
pub mod eval;
pub mod regress;
pub mod scenes;
pub mod train;

pub fn load_config(path: Option<&Path>) -> Result<Config> {
    match path {
        Some(p) => Ok(Config::load(p)?),
        None => Ok(Config::cpu_default()),
    }
}

/// The agent of a config (default: the CPU default), with its pretrained encoders.
pub fn load_agent(config: Option<&Path>) -> Result<stbooster::model::agent::Agent> {
    let cfg = load_config(config)?;
    Ok(stbooster::model::agent::Agent::new(
        &cfg.model,
        &cfg.encoders,
        &candle_core::Device::Cpu,
    )?)
}

pub fn progress_bar(len: u64, what: &str) -> ProgressBar {
    let pb = if std::io::IsTerminal::is_terminal(&std::io::stderr()) {
        ProgressBar::new(len)
    } else {
        ProgressBar::hidden()
    };
    pb.set_style(
        ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} {per_sec} eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    pb
}

pub fn validate(configs: &[PathBuf]) -> Result<ExitCode> {
    let mut failed = 0;
    for p in configs {
        // a regression suite (top-level `[[case]]` tables) is checked as a suite
        let is_suite = std::fs::read_to_string(p)
            .ok()
            .and_then(|t| t.parse::<toml::Table>().ok())
            .is_some_and(|t| t.contains_key("case"));
        if is_suite {
            match stbooster::eval::regress::Suite::load(p) {
                Ok(_) => println!("ok: {} (regression suite)", p.display()),
                Err(e) => {
                    failed += 1;
                    println!("invalid: {e}");
                }
            }
            continue;
        }
        match Config::load(p) {
            Ok(_) => println!("ok: {}", p.display()),
            Err(e) => {
                failed += 1;
                println!("invalid: {e}");
            }
        }
    }
    if failed > 0 {
        bail!("{failed} of {} config files are invalid", configs.len());
    }
    Ok(ExitCode::SUCCESS)
}

/// An error and its causes on one line, `a: b: c`, each cause left out when the message before it
/// already ends with it (an error type that prints its source and also returns it from
/// `source()` would otherwise name the OS error twice).
pub fn error_chain(e: &anyhow::Error) -> String {
    let mut msg = e.to_string();
    for cause in e.chain().skip(1) {
        let c = cause.to_string();
        if !msg.ends_with(&c) {
            msg.push_str(": ");
            msg.push_str(&c);
        }
    }
    msg
}

#[cfg(test)]
mod tests {
    use super::error_chain;

    #[test]
    fn a_cause_already_in_the_message_is_not_repeated() {
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "No such file");
        let e = anyhow::Error::new(io)
            .context("x/house.xml: No such file")
            .context("generating into x");
        assert_eq!(
            error_chain(&e),
            "generating into x: x/house.xml: No such file"
        );
        let e = anyhow::anyhow!("inner").context("outer");
        assert_eq!(error_chain(&e), "outer: inner");
    }
}
