//! The training commands' front end: `train-waypoints`, `pretrain`, `finetune`,
//! `probe-instruction`, and the checkpoint commands `init-checkpoint`, `export-checkpoint`,
//! `average-checkpoints`, `plot`.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use clap::Args;
use indicatif::ProgressBar;
use stbooster::config::{default_data_dir, Config};
use stbooster::model::agent::{resolve, Agent};
use stbooster::train::collective::Collective;
use stbooster::train::plot::write_plots;
use stbooster::train::pretrain::{export_weights, take_episodes};
use stbooster::train::state::{Session, CHECKPOINT};
use stbooster_scenes::episodes::{load_ground_truth, load_split, Episode, EpisodeFile};
use stbooster_scenes::generate::episodes_dir;
use stbooster_simbridge::BridgeSimulator;

use super::load_agent;

#[derive(Args, Debug, Clone)]
pub struct TrainArgs {
    /// Config file (default: configs/cpu.toml).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Run directory (default: runs/<command>); it must not hold a run yet.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Continue the run in DIR exactly where its last checkpoint left it.
    #[arg(long, conflicts_with = "out")]
    pub resume: Option<PathBuf>,
    /// Start from these weights (a model or training checkpoint made with the same config).
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Read only the variables under this name prefix from --init (repeatable), e.g.
    /// `--init-only depth. --init-only booster.waypoint.`: a fresh policy over the trained
    /// waypoint predictor of a shipped checkpoint.
    #[arg(long = "init-only", value_name = "PREFIX", requires = "init")]
    pub init_only: Vec<String>,
    /// Data directory (default: the `data/` that ./scripts/setup generates).
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Iterations (overrides the config's).
    #[arg(long)]
    pub iterations: Option<u64>,
    /// End this session after iteration N (checkpointed) on the learning-rate schedule of the
    /// whole run; `--resume` continues it exactly, e.g. a long run over several sittings.
    #[arg(long, value_name = "N")]
    pub stop_at: Option<u64>,
    /// Use N train episodes spread over the split, 0 for all (overrides the config's; pretrain and finetune).
    #[arg(long)]
    pub episodes: Option<usize>,
    /// Override a config value (repeatable): `--set model.ablation.expert=graph`,
    /// `--set model.gah_use=also_finetune`, `--set train.pretrain.gahp=0`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Data-parallel ranks as threads of this process, one core each (pretrain and finetune):
    /// what `mpirun -np R` runs, without MPI; the step's rollouts split over them, the
    /// gradients summed. Needs `rollout_streams = true`. Not recorded with the run: a run may
    /// resume on another number of ranks (the weights then differ in the order of the sums).
    #[arg(long, value_name = "R", default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=64))]
    pub ranks: u16,
}

struct Setup {
    cfg: Config,
    data: PathBuf,
    dir: PathBuf,
    session: Session,
    agent: Agent,
}

fn setup(a: &TrainArgs, stage: &str) -> Result<Setup> {
    setup_rank(a, stage, false)
}

/// [`setup`] for a data-parallel rank: a `replica` (a rank other than 0) reads the run and
/// writes nothing.
fn setup_rank(a: &TrainArgs, stage: &str, replica: bool) -> Result<Setup> {
    let cfg = Config::load_with(a.config.as_deref(), &a.set)?;
    let data = a.data.clone().unwrap_or_else(default_data_dir);
    let (dir, resume) = match (&a.resume, &a.out) {
        (Some(d), _) => (d.clone(), true),
        (None, Some(d)) => (d.clone(), false),
        (None, None) => (PathBuf::from("runs").join(stage), false),
    };
    // refused before anything is built (a feature cache takes minutes)
    if resume && !dir.join(CHECKPOINT).is_file() {
        bail!(
            "--resume {}: no {CHECKPOINT} there, nothing to resume (a run writes it every `checkpoint_every` iterations); start a run with --out",
            dir.display()
        );
    }
    if resume {
        check_run_args(&dir, stage, a)?;
    }
    if resume && !replica {
        // a checkpoint write that a kill interrupted
        let n = stbooster_scenes::atomic::remove_stale_temps(&dir)?;
        if n > 0 {
            tracing::info!(
                "removed {n} unfinished temporary files from {}",
                dir.display()
            );
        }
    }
    let agent = Agent::new(&cfg.model, &cfg.encoders, &candle_core::Device::Cpu)?;
    if resume {
        // the run's own weights before anything reads them: the feature cache's key and the
        // teacher rollouts' candidates come from the frozen predictor, which a fresh build
        // would have at its seeded initialisation (a resumed run then built a new cache with
        // random candidates)
        let ckpt = dir.join(CHECKPOINT);
        agent
            .init_from(&ckpt, &[])
            .with_context(|| format!("--resume {}", ckpt.display()))?;
    }
    if let (Some(init), false) = (&a.init, resume) {
        let init = resolve(init);
        agent
            .init_from(&init, &a.init_only)
            .with_context(|| format!("--init {}", init.display()))?;
        tracing::info!("initialised from {}", init.display());
    }
    Ok(Setup {
        cfg,
        data,
        dir,
        session: Session {
            resume,
            stop_at: a.stop_at,
            replica,
        },
        agent,
    })
}

/// The closing line of a session that `--stop-at` ended before the run's end.
fn say_stopped(s: &Setup, iteration: u64, total: u64) {
    if iteration < total {
        println!(
            "stopped at iteration {iteration} of {total} (--stop-at); continue with --resume {}",
            s.dir.display()
        );
    }
}

fn split(data: &Path, name: &str) -> Result<EpisodeFile> {
    load_split(&episodes_dir(data), name)
        .with_context(|| format!("loading split {name} from {}", data.display()))
}

fn scenes_of(file: &EpisodeFile) -> Vec<String> {
    let s: BTreeSet<String> = file.episodes.iter().map(|e| e.scene_id.clone()).collect();
    s.into_iter().collect()
}

fn bar(len: u64, what: &str, done: u64) -> ProgressBar {
    let pb = super::progress_bar(len, what);
    pb.set_position(done);
    pb
}

/// Off a terminal the bar is hidden: a log line every 5% of `n` with the rate and the time
/// left, both from the episodes done since the previous line (a resumed build passes its
/// cached episodes at once, and a rate over them promises an end that never comes).
struct EstimateLog {
    what: String,
    n: usize,
    last: (usize, std::time::Instant),
}

impl EstimateLog {
    fn new(what: &str, n: usize) -> EstimateLog {
        EstimateLog {
            what: what.to_string(),
            n,
            last: (0, std::time::Instant::now()),
        }
    }

    fn at(&mut self, i: usize) {
        let step = (self.n / 20).max(1);
        if !i.is_multiple_of(step) || i >= self.n {
            return;
        }
        let secs = self.last.1.elapsed().as_secs_f64().max(1e-9);
        let rate = (i - self.last.0.min(i)) as f64 / secs;
        self.last = (i, std::time::Instant::now());
        if rate > 100.0 {
            // read from the cache, not recorded: no estimate yet
            tracing::info!("{}: {i}/{} episodes (cached)", self.what, self.n);
            return;
        }
        let left = (self.n - i) as f64 / rate.max(1e-9);
        tracing::info!(
            "{}: {i}/{} episodes, {rate:.2}/s, about {:.0} min left",
            self.what,
            self.n,
            (left / 60.0).ceil()
        );
    }
}

/// Progress: the bar on a terminal, a log line every `every` iterations otherwise.
fn reporter<'a>(
    pb: &'a ProgressBar,
    every: u64,
    keys: &'a [&'a str],
) -> impl FnMut(u64, &serde_json::Value) + 'a {
    move |it, rec| {
        let msg: Vec<String> = keys
            .iter()
            .filter_map(|k| {
                rec.get(*k)
                    .and_then(|v| v.as_f64())
                    .map(|v| format!("{k} {v:.4}"))
            })
            .collect();
        pb.set_position(it);
        pb.set_message(msg.join(" "));
        if pb.is_hidden() && it % every.max(1) == 0 {
            tracing::info!("iteration {it}: {}", msg.join(", "));
        }
    }
}

fn finish(agent: &Agent, dir: &Path, tr: &stbooster::train::state::Trainer) -> Result<()> {
    let model = export_weights(agent, dir)?;
    let ema = tr.export_ema(&agent.vars)?;
    let plots = write_plots(dir)?;
    println!(
        "wrote {}{} (weights), {} (weights + optimiser + RNG: --resume {}), {} plots in {}",
        model.display(),
        ema.map_or(String::new(), |p| format!(
            ", {} (their moving average)",
            p.display()
        )),
        dir.join(CHECKPOINT).display(),
        dir.display(),
        plots.len(),
        dir.join("plots").display()
    );
    Ok(())
}

pub fn train_waypoints(a: TrainArgs) -> Result<ExitCode> {
    use stbooster::train::waypoints::{evaluate, load_graphs, train_waypoints};
    one_process_only("train-waypoints")?;
    if a.ranks > 1 {
        bail!(
            "train-waypoints --ranks {}: only pretrain and finetune share their steps among ranks",
            a.ranks
        );
    }
    let mut s = setup(&a, "waypoints")?;
    if let Some(n) = a.iterations {
        s.cfg.train.waypoints.iterations = n;
    }
    let wc = s.cfg.train.waypoints.clone();
    record_run_args(&s.dir, "waypoints", &a, s.session.resume)?;
    let train = load_graphs(&s.data, &scenes_of(&split(&s.data, "train")?))?;
    let val = load_graphs(&s.data, &scenes_of(&split(&s.data, "val_unseen")?))?;
    let mut sim = BridgeSimulator::new(&s.cfg.sim, &s.data)?;
    let before = evaluate(
        &s.agent,
        &mut sim,
        &val,
        wc.val_viewpoints,
        wc.match_radius_m,
    )?;
    let pb = bar(wc.iterations, "train-waypoints", 0);
    let keys = ["loss", "lr"];
    let tr = train_waypoints(
        &s.agent,
        &s.cfg.train,
        &mut sim,
        &train,
        &s.dir,
        s.session,
        reporter(&pb, wc.log_every, &keys),
    )?;
    pb.finish_and_clear();
    let after = evaluate(
        &s.agent,
        &mut sim,
        &val,
        wc.val_viewpoints,
        wc.match_radius_m,
    )?;
    let report = serde_json::json!({
        "split": "val_unseen", "iterations": tr.iteration, "wall_s": tr.elapsed_s(),
        "at_start": before, "trained": after,
    });
    stbooster_scenes::atomic::write_atomic(
        &s.dir.join("waypoints.json"),
        (serde_json::to_string_pretty(&report)? + "\n").as_bytes(),
    )?;
    println!(
        "val_unseen ({} viewpoints): ground-truth neighbours matched within {} m: {:.1}% (at the start of this run: {:.1}%), candidate precision {:.1}%, {:.2} candidates per viewpoint",
        after.viewpoints,
        after.match_radius_m,
        100.0 * after.matched,
        100.0 * before.matched,
        100.0 * after.precision,
        after.candidates_per_viewpoint
    );
    say_stopped(&s, tr.iteration, s.cfg.train.waypoints.iterations);
    finish(&s.agent, &s.dir, &tr)?;
    Ok(ExitCode::SUCCESS)
}

/// The arguments that make a training run what it is, kept in its directory: a resume with
/// another `--config`, `--set` or `--episodes` would mix two runs (`--iterations` may change:
/// it says how far to go).
pub const RUN_ARGS: &str = "train_run.json";

fn run_args(stage: &str, a: &TrainArgs) -> serde_json::Value {
    serde_json::json!({
        "stage": stage,
        "config": a.config.as_ref().map(|c| c.display().to_string()),
        "set": a.set,
        "episodes": a.episodes,
    })
}

/// On `--resume`: refuses arguments that differ from those in `dir/train_run.json`, naming
/// the argument. A run from before the file existed resumes with a warning (and gets the file).
fn check_run_args(dir: &Path, stage: &str, a: &TrainArgs) -> Result<()> {
    let path = dir.join(RUN_ARGS);
    let now = run_args(stage, a);
    if path.is_file() {
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("reading {}", path.display()))?;
        let old: serde_json::Value = serde_json::from_str(&text)
            .with_context(|| format!("{}: not a run description", path.display()))?;
        if let Some(key) = ["stage", "config", "set", "episodes"]
            .into_iter()
            .find(|k| old.get(k) != now.get(k))
        {
            if key == "stage" {
                bail!(
                    "{}: a `{}` run, not `{stage}`",
                    path.display(),
                    old["stage"].as_str().unwrap_or("?")
                );
            }
            let show = |v: &serde_json::Value| match v.get(key) {
                Some(serde_json::Value::Null) | None => "(none)".to_string(),
                Some(x) => x.to_string(),
            };
            bail!(
                "--resume {}: the run was started with --{key} {}, this command gives {}: resume with the arguments it started with ({}), or start a new run with --out",
                dir.display(),
                show(&old),
                show(&now),
                path.display()
            );
        }
        return Ok(());
    }
    tracing::warn!(dir = %dir.display(), "this run predates {RUN_ARGS}: its --set / --episodes cannot be checked against the ones it started with");
    record_run_args(dir, stage, a, false)
}

/// Writes `dir/train_run.json` when a run starts, after every refusal (a refused run leaves
/// no directory); nothing for a directory that already holds a run (the trainer refuses it).
fn record_run_args(dir: &Path, stage: &str, a: &TrainArgs, resume: bool) -> Result<()> {
    let path = dir.join(RUN_ARGS);
    if resume || dir.join(CHECKPOINT).exists() {
        return Ok(());
    }
    let now = run_args(stage, a);
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    stbooster_scenes::atomic::write_atomic(
        &path,
        (serde_json::to_string_pretty(&now)? + "\n").as_bytes(),
    )
    .with_context(|| format!("writing {}", path.display()))
}

/// `--iterations` and `--episodes` over the stage's config.
fn overrides(a: &TrainArgs, iterations: &mut u64, episodes: &mut usize) {
    if let Some(n) = a.iterations {
        *iterations = n;
    }
    if let Some(n) = a.episodes {
        *episodes = n;
    }
}

fn selected(file: &EpisodeFile, n: usize) -> Vec<&Episode> {
    take_episodes(&file.episodes, n)
}

/// The ranks of this pretraining: an MPI job's (`mpirun -np R`, with the `mpi` feature), else
/// this process alone.
pub fn pretrain(a: TrainArgs) -> Result<ExitCode> {
    #[cfg(feature = "mpi")]
    {
        if let Some(mpi) = stbooster::train::collective::Mpi::init() {
            if mpi.size() > 1 || a.ranks <= 1 {
                not_both(&a, mpi.size())?;
                return ranked(&mpi, || pretrain_ranked(a, &mpi));
            }
        }
    }
    thread_ranks(a, pretrain_ranked)
}

/// `--ranks R` inside an MPI job of several ranks: refused (one or the other).
#[cfg(feature = "mpi")]
fn not_both(a: &TrainArgs, mpi_ranks: usize) -> Result<()> {
    if a.ranks > 1 && mpi_ranks > 1 {
        bail!(
            "--ranks {} inside an MPI job of {mpi_ranks} ranks: use one or the other (`mpirun -np R` or `--ranks R`)",
            a.ranks
        );
    }
    Ok(())
}

/// Runs `body` as `--ranks` ranks ([`Threads`]), each a thread with a one-thread pool of its
/// own, or in this thread alone ([`Local`]) for 1. An error or a panic on any rank of several
/// ends the process (the others would wait in the next sum); rank 0's result is the command's.
fn thread_ranks(
    a: TrainArgs,
    body: fn(TrainArgs, &dyn Collective) -> Result<ExitCode>,
) -> Result<ExitCode> {
    use stbooster::train::collective::{Local, Threads};
    if a.ranks <= 1 {
        return body(a, &Local);
    }
    // candle's matrix products split over RAYON_NUM_THREADS threads: one, as each rank is one
    // (set before any other thread of this process reads the environment: the command's pool
    // threads exist by now, main.rs `on_a_pool_thread`, but they only wait for work)
    std::env::set_var("RAYON_NUM_THREADS", "1");
    // and numpy's OpenBLAS no pool of its own, whatever the user set: a pool started from a
    // rank's thread raced its exit (main.rs, `one_blas_thread`)
    std::env::set_var("OPENBLAS_NUM_THREADS", "1");
    let ranks = Threads::group(a.ranks as usize);
    let results: Vec<Result<ExitCode>> = std::thread::scope(|s| {
        let handles: Vec<_> = ranks
            .iter()
            .map(|c| {
                let a = a.clone();
                std::thread::Builder::new()
                    .name(format!("rank-{}", c.rank()))
                    .spawn_scoped(s, move || one_rank(a, c, body))
            })
            .collect::<std::io::Result<_>>()
            .unwrap_or_else(|e| {
                eprintln!("error: starting the rank threads: {e}");
                std::process::exit(1)
            });
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("a rank thread panicked")))
            })
            .collect()
    });
    results
        .into_iter()
        .next()
        .unwrap_or_else(|| Err(anyhow::anyhow!("no ranks")))
}

/// One thread rank: `body` in a one-thread pool; its error or panic ends every rank.
fn one_rank(
    a: TrainArgs,
    c: &stbooster::train::collective::Threads,
    body: fn(TrainArgs, &dyn Collective) -> Result<ExitCode>,
) -> Result<ExitCode> {
    let rank = c.rank();
    let run = || -> Result<ExitCode> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .thread_name(move |_| format!("rank-{rank}-pool"))
            .build()
            .context("a rank's thread pool")?;
        pool.install(|| body(a, c))
    };
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(run)) {
        Ok(Ok(code)) => Ok(code),
        Ok(Err(e)) => {
            eprintln!("error (rank {rank}): {}", super::error_chain(&e));
            c.abort(1)
        }
        Err(_) => {
            eprintln!("error (rank {rank}): the rank panicked");
            c.abort(101)
        }
    }
}

/// Runs one rank's `body`; an error on a rank of several ends the whole job (the other ranks
/// would wait in the next sum).
#[cfg(feature = "mpi")]
fn ranked(comm: &dyn Collective, body: impl FnOnce() -> Result<ExitCode>) -> Result<ExitCode> {
    match body() {
        Err(e) if comm.size() > 1 => {
            eprintln!("error (rank {}): {}", comm.rank(), super::error_chain(&e));
            comm.abort(1)
        }
        r => r,
    }
}

fn pretrain_ranked(a: TrainArgs, comm: &dyn Collective) -> Result<ExitCode> {
    use stbooster::train::pretrain::{pretrain, PretrainRun};
    use stbooster::train::rollout::{build_rollouts, encoder_key, FeatureCache, RolloutSpec};
    let mut s = setup_rank(&a, "pretrain", !comm.writes())?;
    if comm.size() > 1 {
        tracing::info!(
            "rank {} of {}: slots b of each step's batch with b mod {} = {}",
            comm.rank(),
            comm.size(),
            comm.size(),
            comm.rank()
        );
    }
    let t = &mut s.cfg.train.pretrain;
    overrides(&a, &mut t.iterations, &mut t.episodes);
    if a.init.is_none() && !s.session.resume {
        tracing::warn!("no --init: the waypoint predictor is untrained (run train-waypoints first and pass its model.safetensors)");
    }
    let pc = s.cfg.train.pretrain.clone();
    if let Err(e) = s.cfg.train.check() {
        let file = a
            .config
            .as_ref()
            .map_or("configs/cpu.toml".into(), |p| p.display().to_string());
        anyhow::bail!("{file}: {e}");
    }
    stbooster::train::node_aux::check_heads(&s.agent, "pretrain", pc.goal_room, pc.landmark)?;
    stbooster::train::node_aux::check_room_channel(&s.agent, &pc)?;
    if comm.writes() {
        record_run_args(&s.dir, "pretrain", &a, s.session.resume)?;
    }
    let mut sim = BridgeSimulator::new(&s.cfg.sim, &s.data)?;
    let key = encoder_key(&s.agent, &s.cfg.sim)?;
    let cache = FeatureCache::with_dtype(&s.cfg.train.cache_dir, &key, s.cfg.train.cache_dtype);
    tracing::info!("feature cache {}", cache.root.display());
    let mut splits = vec![];
    for name in &pc.splits {
        let file = split(&s.data, name)?;
        let spec = RolloutSpec {
            split: name,
            source: s.cfg.eval.candidates,
            data: &s.data,
            max_decisions: s.cfg.eval.max_decisions,
            max_actions: s.cfg.eval.max_actions,
            teacher_stop_m: s.cfg.eval.teacher_stop_m,
        };
        splits.push((file, spec));
    }
    if comm.size() > 1 {
        // every rank records the rollouts of its houses into its part file; then rank 0 merges
        // the parts and every rank reads the whole cache
        for (file, spec) in &splits {
            let eps = selected(file, pc.episodes);
            let mine = stbooster::train::rollout::part_of(&eps, comm.rank(), comm.size()).len();
            let what = format!(
                "{}: teacher rollouts (cached once), rank {} of {}",
                spec.split,
                comm.rank(),
                comm.size()
            );
            let pb = bar(mine as u64, &what, 0);
            let mut log = EstimateLog::new(&what, mine);
            stbooster::train::rollout::build_rollouts_part(
                &cache,
                spec,
                &eps,
                &s.agent,
                &mut sim,
                (comm.rank(), comm.size()),
                |i| {
                    pb.set_position(i as u64);
                    if pb.is_hidden() && comm.writes() {
                        log.at(i);
                    }
                },
            )?;
            pb.finish_and_clear();
        }
        comm.barrier();
        if comm.writes() {
            for (_, spec) in &splits {
                let n = cache.merge_parts(&spec.file())?;
                tracing::info!("{}: {n} rollouts of the ranks' parts merged", spec.split);
            }
        }
        comm.barrier();
    }
    let mut rollouts = vec![];
    for (file, spec) in &splits {
        let eps = selected(file, pc.episodes);
        let what = format!("{}: teacher rollouts (cached once)", spec.split);
        let pb = bar(eps.len() as u64, &what, 0);
        let mut log = EstimateLog::new(&what, eps.len());
        rollouts.extend(build_rollouts(
            &cache,
            spec,
            &eps,
            &s.agent,
            &mut sim,
            |i| {
                pb.set_position(i as u64);
                if pb.is_hidden() {
                    log.at(i);
                }
            },
        )?);
        pb.finish_and_clear();
    }
    let decisions: usize = rollouts.iter().map(|r| r.steps.len()).sum();
    tracing::info!("{} rollouts, {decisions} decisions", rollouts.len());
    let pb = if comm.writes() {
        bar(pc.iterations, "pretrain", 0)
    } else {
        ProgressBar::hidden()
    };
    let keys = [
        "loss_mlm",
        "loss_hsap",
        "loss_gahp",
        "loss_contrast",
        "hsap_acc",
        "mlm_acc",
        "contrast_acc",
        "goal_room_acc",
        "landmark_acc",
    ];
    let mut report = reporter(&pb, pc.log_every, &keys);
    let tr = pretrain(
        &s.agent,
        &s.cfg.train,
        &cache,
        &rollouts,
        &PretrainRun {
            dir: s.dir.clone(),
            session: s.session,
            data: s.data.clone(),
        },
        comm,
        |it: u64, rec: &serde_json::Value| {
            if comm.writes() {
                report(it, rec)
            }
        },
    )?;
    pb.finish_and_clear();
    if !comm.writes() {
        return Ok(ExitCode::SUCCESS);
    }
    println!(
        "pretrain: {} iterations in {:.0} s this session",
        tr.iteration,
        tr.elapsed_s()
    );
    say_stopped(&s, tr.iteration, s.cfg.train.pretrain.iterations);
    finish(&s.agent, &s.dir, &tr)?;
    Ok(ExitCode::SUCCESS)
}

/// Refuses to run `stage` as several ranks of an MPI job (only pretraining and fine-tuning
/// share their steps): the ranks would write one run directory at once.
fn one_process_only(stage: &str) -> Result<()> {
    #[cfg(feature = "mpi")]
    {
        if let Some(mpi) = stbooster::train::collective::Mpi::init() {
            if mpi.size() > 1 {
                if mpi.writes() {
                    eprintln!("error: `stbooster {stage}` does not run over MPI ({} ranks): run it as one process; only `pretrain` and `finetune` share their steps among ranks", mpi.size());
                }
                mpi.abort(2);
            }
        }
    }
    let _ = stage;
    Ok(())
}

/// The ranks of this fine-tuning: an MPI job's (`mpirun -np R`, with the `mpi` feature), else
/// this process alone.
pub fn finetune(a: TrainArgs) -> Result<ExitCode> {
    #[cfg(feature = "mpi")]
    {
        if let Some(mpi) = stbooster::train::collective::Mpi::init() {
            if mpi.size() > 1 || a.ranks <= 1 {
                not_both(&a, mpi.size())?;
                return ranked(&mpi, || finetune_ranked(a, &mpi));
            }
        }
    }
    thread_ranks(a, finetune_ranked)
}

fn finetune_ranked(a: TrainArgs, comm: &dyn Collective) -> Result<ExitCode> {
    use stbooster::eval::run::{AgentKind, Runner};
    use stbooster::train::finetune::{finetune, Validation};
    let mut s = setup_rank(&a, "finetune", !comm.writes())?;
    let t = &mut s.cfg.train.finetune;
    overrides(&a, &mut t.iterations, &mut t.episodes);
    let fc = s.cfg.train.finetune.clone();
    if a.init.is_none() && !s.session.resume {
        tracing::warn!("no --init: fine-tuning from the untrained model");
    }
    stbooster::train::node_aux::check_heads(&s.agent, "finetune", fc.goal_room, fc.landmark)?;
    if comm.writes() {
        record_run_args(&s.dir, "finetune", &a, s.session.resume)?;
    }
    let file = split(&s.data, "train")?;
    let eps = selected(&file, fc.episodes);
    let val_file;
    let gt;
    // rank 0 alone validates
    let val = if comm.writes() && fc.val_every > 0 && fc.val_episodes > 0 {
        let vs = fc.val_split.as_str();
        val_file = split(&s.data, vs).with_context(|| {
            format!("train.finetune.val_split = {vs:?}: the data set has no such split (scene sets generated before it existed lack val_select: regenerate with `stbooster scenes generate`, or set train.finetune.val_every = 0)")
        })?;
        gt = load_ground_truth(&episodes_dir(&s.data), vs).ok();
        let vsim = BridgeSimulator::new(&s.cfg.sim, &s.data)?;
        let mut ecfg = s.cfg.eval.clone();
        ecfg.seed = fc.seed;
        let runner = Runner::new(vsim, Some(&s.agent), AgentKind::Stbooster, ecfg, &s.data)?;
        let episodes = take_episodes(&val_file.episodes, fc.val_episodes)
            .into_iter()
            .map(|e| {
                let id = e.episode_id.to_string();
                let r = gt
                    .as_ref()
                    .and_then(|g| g.get(&id))
                    .map(|g| g.locations.clone())
                    .unwrap_or_default();
                (e, r)
            })
            .collect();
        Some(Validation {
            runner,
            episodes,
            split: vs.to_string(),
        })
    } else {
        None
    };
    let mut sim = BridgeSimulator::new(&s.cfg.sim, &s.data)?;
    let pb = if comm.writes() {
        bar(fc.iterations, "finetune", 0)
    } else {
        ProgressBar::hidden()
    };
    let keys = ["loss_hsap", "teacher_ratio", "val_SR"];
    let mut report = reporter(&pb, fc.log_every, &keys);
    let tr = finetune(
        &s.agent,
        &s.cfg.train,
        &s.cfg.eval,
        &mut sim,
        &eps,
        &stbooster::train::finetune::FinetuneRun {
            dir: s.dir.clone(),
            session: s.session,
            data: s.data.clone(),
        },
        val,
        comm,
        |it: u64, rec: &serde_json::Value| {
            if comm.writes() {
                report(it, rec)
            }
        },
    )?;
    pb.finish_and_clear();
    if !comm.writes() {
        return Ok(ExitCode::SUCCESS);
    }
    println!(
        "finetune: {} iterations in {:.0} s this session; best val SR {}",
        tr.iteration,
        tr.elapsed_s(),
        tr.extra
            .get("best_SR")
            .map_or("—".to_string(), |v| v.to_string())
    );
    say_stopped(&s, tr.iteration, s.cfg.train.finetune.iterations);
    finish(&s.agent, &s.dir, &tr)?;
    if tr.iteration == 0 {
        bail!("finetune: no iteration ran");
    }
    Ok(ExitCode::SUCCESS)
}

#[derive(Args, Debug)]
pub struct ProbeArgs {
    /// Config file (default: configs/cpu.toml).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// The weights to probe (a model or training checkpoint of that config).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Data directory (default: the `data/` that ./scripts/setup generates).
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// The split whose teacher rollouts are probed.
    #[arg(long, default_value = "val_unseen")]
    pub split: String,
    /// N episodes spread over the split, 0 for all.
    #[arg(long, default_value_t = 0)]
    pub episodes: usize,
    /// Seed of the draw of each rollout's other instruction.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// What the own instruction is compared with: another path's in the same house, or the own
    /// with one class of words changed (`directions`: left ↔ right; `rooms`; `objects`:
    /// furniture names and colours).
    #[arg(long, value_enum, default_value = "path")]
    pub other: stbooster::train::grounding::ProbeOther,
    /// The report (JSON), written atomically.
    #[arg(long)]
    pub out: PathBuf,
    /// Override a config value (repeatable), as for `eval`: the checkpoint's model settings,
    /// e.g. `--set encoders.text.max_tokens=112`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
}

/// `stbooster probe-instruction`: the grounding probe ([`stbooster::train::grounding`]).
pub fn probe_instruction(a: ProbeArgs) -> Result<ExitCode> {
    use stbooster::train::grounding::probe;
    use stbooster::train::rollout::{build_rollouts, encoder_key, FeatureCache, RolloutSpec};
    let cfg = Config::load_with(a.config.as_deref(), &a.set)?;
    let data = a.data.clone().unwrap_or_else(default_data_dir);
    let agent = Agent::new(&cfg.model, &cfg.encoders, &candle_core::Device::Cpu)?;
    let ck = resolve(&a.checkpoint);
    agent
        .load_checkpoint(&ck)
        .with_context(|| format!("--checkpoint {}", ck.display()))?;
    let file = split(&data, &a.split)?;
    let eps = selected(&file, a.episodes);
    let mut sim = BridgeSimulator::new(&cfg.sim, &data)?;
    let cache = FeatureCache::with_dtype(
        &cfg.train.cache_dir,
        &encoder_key(&agent, &cfg.sim)?,
        cfg.train.cache_dtype,
    );
    let spec = RolloutSpec {
        split: &a.split,
        source: cfg.eval.candidates,
        data: &data,
        max_decisions: cfg.eval.max_decisions,
        max_actions: cfg.eval.max_actions,
        teacher_stop_m: cfg.eval.teacher_stop_m,
    };
    let pb = bar(
        eps.len() as u64,
        &format!("{}: teacher rollouts (cached once)", a.split),
        0,
    );
    let mut rollouts = build_rollouts(&cache, &spec, &eps, &agent, &mut sim, |i| {
        pb.set_position(i as u64)
    })?;
    pb.finish_and_clear();
    for r in &mut rollouts {
        r.split = a.split.clone();
    }
    let pb = bar(rollouts.len() as u64, "probe", 0);
    let rep = probe(&agent, &cache, &rollouts, &a.split, a.other, a.seed, |i| {
        pb.set_position(i as u64)
    })?;
    pb.finish_and_clear();
    let json = serde_json::to_vec_pretty(&rep)?;
    stbooster_scenes::atomic::write_atomic(&a.out, &json)
        .with_context(|| format!("writing {}", a.out.display()))?;
    println!(
        "probe on {} ({} episodes, {} left out), other = {:?}: log P(path | own) − log P(path | other) = {:.3} [{:.3}, {:.3}] nats; told apart {:.1}% [{:.1}, {:.1}]; teacher agreement {:.1}% own, {:.1}% other; wrote {}",
        rep.split,
        rep.episodes,
        rep.skipped,
        rep.other,
        rep.mean_ratio,
        rep.mean_ratio_ci[0],
        rep.mean_ratio_ci[1],
        100.0 * rep.told_apart,
        100.0 * rep.told_apart_ci[0],
        100.0 * rep.told_apart_ci[1],
        100.0 * rep.agreement_own,
        100.0 * rep.agreement_other,
        a.out.display()
    );
    Ok(ExitCode::SUCCESS)
}

/// `init-checkpoint`: the untrained model (pretrained encoders, a fresh ST-Booster).
pub fn init_checkpoint(config: Option<PathBuf>, out: &Path) -> Result<ExitCode> {
    let agent = load_agent(config.as_deref())?;
    agent.save_checkpoint(out)?;
    let n: usize = agent.vars.all_vars().iter().map(|v| v.elem_count()).sum();
    println!(
        "wrote {} ({:.1} M trainable values, untrained ST-Booster)",
        out.display(),
        n as f64 / 1e6
    );
    Ok(ExitCode::SUCCESS)
}

/// `average-checkpoints`: the uniform mean of several checkpoints' weights, saved as a full
/// model checkpoint of the config.
pub fn average_checkpoints(
    config: Option<PathBuf>,
    from: &[PathBuf],
    out: &Path,
) -> Result<ExitCode> {
    if from.len() < 2 {
        bail!(
            "--from: averaging needs two checkpoints or more, got {}",
            from.len()
        );
    }
    let agent = load_agent(config.as_deref())?;
    let from: Vec<PathBuf> = from.iter().map(|p| resolve(p)).collect();
    agent
        .load_average(&from)
        .context("average-checkpoints --from")?;
    agent
        .save_checkpoint(out)
        .with_context(|| format!("--out {}", out.display()))?;
    println!(
        "wrote {}: the mean of {} checkpoints ({})",
        out.display(),
        from.len(),
        from.iter()
            .map(|p| p.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(ExitCode::SUCCESS)
}

/// `plot`: a training run's plots redrawn from its `train.jsonl`.
pub fn plot(run: &Path) -> Result<ExitCode> {
    let files = write_plots(run)?;
    println!(
        "wrote {} plots in {}",
        files.len(),
        run.join("plots").display()
    );
    Ok(ExitCode::SUCCESS)
}

/// `export-checkpoint`: F16, leaving out the tensors equal to the pretrained text encoder.
pub fn export_checkpoint(config: Option<PathBuf>, from: &Path, out: &Path) -> Result<ExitCode> {
    let agent = load_agent(config.as_deref())?;
    let snapshot = |prefix: &str| -> Result<Vec<(String, Vec<f32>)>> {
        let data = agent
            .vars
            .data()
            .lock()
            .map_err(|_| anyhow::anyhow!("lock"))?;
        let mut v: Vec<(String, Vec<f32>)> = vec![];
        for (n, t) in data.iter().filter(|(n, _)| n.starts_with(prefix)) {
            v.push((n.clone(), t.as_tensor().flatten_all()?.to_vec1()?));
        }
        v.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(v)
    };
    let pretrained = snapshot("text.")?;
    agent
        .load_checkpoint(from)
        .with_context(|| format!("--from {}", from.display()))?;
    let omit: Vec<String> = if snapshot("text.")? == pretrained {
        vec!["text.".into()]
    } else {
        vec![]
    };
    stbooster::model::checkpoint::save_compact(&agent.vars, &omit, &agent.config_json(), out)?;
    println!(
        "wrote {} ({:.1} MB, F16{})",
        out.display(),
        std::fs::metadata(out)?.len() as f64 / 1e6,
        if omit.is_empty() {
            String::new()
        } else {
            format!(
                "; left out, as equal to the pretrained files: {}",
                omit.join(", ")
            )
        }
    );
    Ok(ExitCode::SUCCESS)
}
