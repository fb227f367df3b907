//! `eval` (a run directory: resumable, with workers, sweeps) and its worker, `eval-worker`.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Args;
use stbooster::config::{default_data_dir, Config};
use stbooster_scenes::episodes::{load_split, EpisodeFile};
use stbooster_scenes::generate::episodes_dir;
use stbooster_simbridge::{BridgeSimulator, Simulator};

use super::progress_bar;

#[derive(Args, Debug, Clone)]
pub struct EvalArgs {
    /// Config file (default: configs/cpu.toml).
    #[arg(long)]
    pub config: Option<PathBuf>,
    #[arg(long, default_value = "val_unseen")]
    pub split: String,
    /// Episodes: a count (the first N; 0 for all, as for pretrain and finetune) or
    /// comma-separated episode ids; all when absent.
    #[arg(long)]
    pub episodes: Option<String>,
    /// Trained weights (needed by the model and by predictor candidates).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    #[arg(long, value_enum, default_value = "stbooster")]
    pub agent: stbooster::eval::run::AgentKind,
    /// Candidate waypoints (overrides `[eval] candidates`).
    #[arg(long, value_enum)]
    pub candidates: Option<stbooster::eval::run::CandidateSource>,
    /// Which expert decides (overrides `[eval] expert`): the expert ablation, LSR / GSR.
    #[arg(long, value_enum)]
    pub expert: Option<stbooster::model::policy::Expert>,
    /// The GAH at evaluation (overrides `[eval] gah`): model, off, on, only, noise.
    #[arg(long, value_enum)]
    pub gah: Option<stbooster::eval::run::GahEval>,
    /// The instruction given (overrides `[eval] instruction`): given, empty, other (another
    /// episode's), or the own with one class of words changed (directions: left ↔ right; rooms;
    /// objects: furniture names and colours): the language ablation.
    #[arg(long, value_enum)]
    pub instruction: Option<stbooster::eval::run::InstructionEval>,
    #[arg(long, default_value = "out/eval")]
    pub out: PathBuf,
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Seed of the random agent (overrides `[eval] seed`).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Worker processes (each with its own Python and simulator); 0 runs in this process.
    #[arg(long, default_value_t = 0)]
    pub workers: usize,
    /// A worker silent for longer than this on one episode is killed and restarted.
    #[arg(long, default_value_t = 900)]
    pub episode_timeout_s: u64,
    /// Override a config value (repeatable): `--set disturb.noise_level=0.3`,
    /// `--set model.gah.delta=1e-4` (the GAH-weight analysis), `--set model.ablation.expert=graph`
    /// (an ablation variant): any key of the config.
    #[arg(long = "set")]
    pub set: Vec<String>,
    /// Sweep a disturbance: `--sweep disturb.waypoint_ratio=0,0.1,0.2`; a run per level under
    /// `--out`, then `sweep.json` and `sweep.png` there.
    #[arg(long)]
    pub sweep: Option<String>,
    /// Run one shard of the selected episodes into `--out`: `K/N` (the K-th of N, from 0),
    /// `N` (the index from a Slurm job array's `SLURM_ARRAY_TASK_ID` or a Kubernetes Indexed
    /// Job's `JOB_COMPLETION_INDEX`) or `auto` (index and count from the Slurm job array).
    /// The slices are grouped by scene; `stbooster merge` joins the shards (docs/CLUSTER.md).
    #[arg(long)]
    pub shard: Option<String>,
}

/// `stbooster merge`: the shards of one `eval --shard` run joined into one run directory.
#[derive(Args, Debug, Clone)]
pub struct MergeArgs {
    /// The merged run directory (`run.json`, `episodes.jsonl`, `metrics.json`, `report.md`,
    /// `pictures/`, as an unsharded run writes them).
    pub out: PathBuf,
    /// The shard directories, all N of them, in any order.
    #[arg(required = true)]
    pub shards: Vec<PathBuf>,
}

pub fn merge(a: MergeArgs) -> Result<ExitCode> {
    let (s, recs, identity) = stbooster::eval::shard::merge(&a.out, &a.shards)?;
    let expert: stbooster::model::policy::Expert =
        serde_json::from_value(identity["config"]["eval"]["expert"].clone()).unwrap_or_default();
    stbooster::eval::report::write_report(&a.out, &s, &recs, expert)?;
    println!(
        "merged {} shards: {} on {} ({} episodes): SR {:.1}%, SPL {:.1}%\nwrote {}/{{run.json, metrics.json, episodes.jsonl, report.md}}",
        a.shards.len(),
        s.agent,
        s.split,
        s.episodes,
        s.mean.SR * 100.0,
        s.mean.SPL * 100.0,
        a.out.display()
    );
    if let Some(problem) = s.problem() {
        bail!("{}: {problem}", a.out.display());
    }
    Ok(ExitCode::SUCCESS)
}

pub fn eval(a: EvalArgs) -> Result<ExitCode> {
    if let Some(sweep) = &a.sweep {
        use stbooster::eval::sweep::{write_sweep, SweepRow};
        let (key, values) = sweep
            .split_once('=')
            .with_context(|| format!("--sweep {sweep}: expected KEY=V1,V2,…"))?;
        let levels: Vec<f64> = values
            .split(',')
            .map(|v| {
                v.trim()
                    .parse::<f64>()
                    .with_context(|| format!("--sweep {sweep}: `{v}` is not a number"))
            })
            .collect::<Result<_>>()?;
        let label = match &a.checkpoint {
            Some(c) => format!(
                "{} {}",
                a.agent.name(),
                c.file_stem()
                    .map(|s| s.to_string_lossy().into_owned())
                    .unwrap_or_default()
            ),
            None => a.agent.name().to_string(),
        };
        let mut rows = vec![];
        for level in levels {
            let mut one = a.clone();
            one.sweep = None;
            one.set.push(format!("{key}={level}"));
            one.out = a
                .out
                .join(format!("{}-{key}={level}", label.replace(' ', "_")));
            let s = run_eval(&one)?;
            println!(
                "{key} = {level}: SR {:.1}%, SPL {:.1}% ({} episodes)",
                s.mean.SR * 100.0,
                s.mean.SPL * 100.0,
                s.episodes
            );
            rows.push(SweepRow {
                label: label.clone(),
                key: key.to_string(),
                level,
                summary: s,
            });
        }
        write_sweep(&a.out, key, &rows)?;
        println!("wrote {}/{{sweep.json, sweep.png}}", a.out.display());
        return Ok(ExitCode::SUCCESS);
    }
    let s = run_eval(&a)?;
    println!(
        "{} on {} ({} episodes): TL {:.2} m, NE {:.2} m, OSR {:.1}%, SR {:.1}%, SPL {:.1}%, nDTW {:.1}%, SDTW {:.1}%\nwrote {}/{{metrics.json, episodes.jsonl}}",
        s.agent, s.split, s.episodes, s.mean.TL, s.mean.NE, s.mean.OSR * 100.0, s.mean.SR * 100.0, s.mean.SPL * 100.0, s.mean.nDTW * 100.0, s.mean.SDTW * 100.0,
        a.out.display()
    );
    Ok(ExitCode::SUCCESS)
}

/// Everything an evaluation needs, resolved from its arguments.
struct Prepared {
    cfg: Config,
    data: PathBuf,
    file: EpisodeFile,
    gt: Option<std::collections::BTreeMap<String, stbooster_scenes::episodes::GroundTruth>>,
    /// Indices into `file.episodes` of the selected episodes, in split order (grouped by scene
    /// for the habitat backend).
    selected: Vec<usize>,
    agent: Option<stbooster::model::agent::Agent>,
    /// FNV-1a of the checkpoint file when the run uses it.
    checkpoint_fnv: Option<String>,
    /// `--shard`: this run's shard, and the whole selection's episode ids in order.
    shard: Option<(stbooster::eval::shard::Shard, Vec<String>)>,
}

impl Prepared {
    fn reference(&self, id: &str) -> Vec<[f64; 3]> {
        self.gt
            .as_ref()
            .and_then(|g| g.get(id))
            .map(|g| g.locations.clone())
            .unwrap_or_default()
    }

    /// What nDTW / SDTW of the episodes `ids` are measured against (`metrics.json`'s
    /// `ndtw_reference`): the dense ground truth when it holds them all, else (loudly) the
    /// sparse `reference_path`.
    fn ndtw_reference(&self, ids: &[String]) -> &'static str {
        use stbooster::eval::record::{DENSE_REFERENCE, SPARSE_REFERENCE};
        let have = self
            .gt
            .as_ref()
            .map_or(0, |g| ids.iter().filter(|id| g.contains_key(*id)).count());
        if have == ids.len() {
            return DENSE_REFERENCE;
        }
        tracing::warn!(
            "nDTW and SDTW of {} of {} episodes are measured against their sparse `reference_path`, not the benchmark's dense ground truth (`{{split}}_gt.json.gz` {}): they are not comparable with published numbers",
            ids.len() - have,
            ids.len(),
            if self.gt.is_some() { "lacks them" } else { "is missing" }
        );
        if have == 0 {
            SPARSE_REFERENCE
        } else {
            "mixed"
        }
    }
}

/// The run's config: the file, its `--set` overrides and the flags that override `[eval]`.
fn resolve_config(a: &EvalArgs) -> Result<Config> {
    let mut cfg = Config::load_with(a.config.as_deref(), &a.set)?;
    if let Some(seed) = a.seed {
        cfg.eval.seed = seed;
    }
    if let Some(c) = a.candidates {
        cfg.eval.candidates = c;
    }
    if let Some(e) = a.expert {
        cfg.eval.expert = e;
    }
    if let Some(g) = a.gah {
        cfg.eval.gah = g;
    }
    if let Some(i) = a.instruction {
        cfg.eval.instruction = i;
    }
    Ok(cfg)
}

/// The split's episodes with the run's instruction applied, and the dense ground truth nDTW is
/// measured against (a file that is there must load).
fn load_episodes(
    cfg: &Config,
    data: &Path,
    split: &str,
) -> Result<(
    EpisodeFile,
    Option<std::collections::BTreeMap<String, stbooster_scenes::episodes::GroundTruth>>,
)> {
    let mut file = load_split(&episodes_dir(data), split)
        .with_context(|| format!("loading split {split} from {}", data.display()))?;
    cfg.eval
        .instruction
        .apply(&mut file.episodes)
        .with_context(|| format!("split {split} of {}", data.display()))?;
    let (_, gt_path) = stbooster_scenes::episodes::split_paths(&episodes_dir(data), split);
    let gt = if gt_path.is_file() {
        Some(stbooster_scenes::episodes::load_ground_truth(
            &episodes_dir(data),
            split,
        )?)
    } else {
        None
    };
    Ok((file, gt))
}

/// Whether the run needs trained weights: the model agent, and any agent but shortest-path
/// with predictor candidates.
fn needs_model(cfg: &Config, agent: stbooster::eval::run::AgentKind) -> bool {
    use stbooster::eval::run::{AgentKind, CandidateSource};
    agent == AgentKind::Stbooster
        || (agent != AgentKind::ShortestPath && cfg.eval.candidates == CandidateSource::Predictor)
}

/// The checkpoint path a run reads (`checkpoints/cpu.safetensors` unless given).
fn checkpoint_path(checkpoint: Option<&Path>) -> PathBuf {
    stbooster::model::agent::resolve(checkpoint.unwrap_or(Path::new("checkpoints/cpu.safetensors")))
}

/// The agent with its weights loaded, or a clear error when the checkpoint is missing.
fn load_agent(
    cfg: &Config,
    agent: stbooster::eval::run::AgentKind,
    checkpoint: Option<&Path>,
) -> Result<stbooster::model::agent::Agent> {
    let ck = checkpoint_path(checkpoint);
    if !ck.is_file() {
        bail!(
            "no checkpoint at {}: the `{}` agent with `{:?}` candidates needs trained weights (pass --checkpoint), \
             or run a model-free agent: --agent teacher|random --candidates oracle, or --agent shortest-path",
            ck.display(),
            agent.name(),
            cfg.eval.candidates
        );
    }
    let model =
        stbooster::model::agent::Agent::new(&cfg.model, &cfg.encoders, &candle_core::Device::Cpu)?;
    model.load_checkpoint(&ck)?;
    Ok(model)
}

fn prepare(a: &EvalArgs, load_model: bool) -> Result<Prepared> {
    use stbooster::eval::run::{AgentKind, CandidateSource};
    let cfg = resolve_config(a)?;
    let data = a.data.clone().unwrap_or_else(default_data_dir);
    let (file, gt) = load_episodes(&cfg, &data, &a.split)?;
    let mut selected: Vec<usize> = (0..file.episodes.len()).collect();
    if let Some(sel) = &a.episodes {
        if let Ok(n) = sel.parse::<usize>() {
            if n > 0 {
                selected.truncate(n);
            }
        } else {
            let ids: Vec<&str> = sel.split(',').map(str::trim).collect();
            for id in &ids {
                if !file
                    .episodes
                    .iter()
                    .any(|e| e.episode_id.to_string() == *id)
                {
                    bail!("--episodes: split {} has no episode {id}", a.split);
                }
            }
            selected.retain(|&i| ids.contains(&file.episodes[i].episode_id.to_string().as_str()));
        }
    }
    if selected.is_empty() {
        bail!(
            "split {} of {} has no episodes: nothing to evaluate",
            a.split,
            data.display()
        );
    }
    if cfg.sim.backend == stbooster_simbridge::BackendKind::Habitat {
        // habitat-sim loads a scene's .glb on every scene change: each scene's episodes together
        stbooster_scenes::episodes::group_by_scene(&mut selected, &file.episodes);
    }
    let shard = match &a.shard {
        Some(spec) => {
            let shard = stbooster::eval::shard::Shard::resolve(spec, &|k| std::env::var(k).ok())?;
            let ids = selected
                .iter()
                .map(|&i| file.episodes[i].episode_id.to_string())
                .collect();
            selected = shard.slice(&selected, &file.episodes)?;
            tracing::info!(%shard, episodes = selected.len(), "shard");
            Some((shard, ids))
        }
        None => None,
    };
    if cfg.sim.backend == stbooster_simbridge::BackendKind::Habitat
        && cfg.eval.candidates == CandidateSource::Oracle
        && a.agent != AgentKind::ShortestPath
    {
        // oracle candidates come from each scene's viewpoint graph, which a Matterport3D scene
        // does not come with: say so now, not once per episode
        let mut scenes: Vec<&str> = selected
            .iter()
            .map(|&i| file.episodes[i].scene_id.as_str())
            .collect();
        scenes.sort_unstable();
        scenes.dedup();
        let missing: Vec<PathBuf> = scenes
            .iter()
            .map(|s| stbooster_scenes::generate::scene_dir(&data, s).join("viewpoints.json"))
            .filter(|p| !p.is_file())
            .collect();
        if let Some(first) = missing.first() {
            bail!(
                "--candidates oracle reads each scene's viewpoint graph, and {} of the {} scenes of split {} have none ({} does not exist): the habitat backend's Matterport3D scenes come without one; use --candidates predictor",
                missing.len(),
                scenes.len(),
                a.split,
                first.display()
            );
        }
    }
    let needs_model = needs_model(&cfg, a.agent);
    // the weights' content, so that a rerun into a run directory with a retrained checkpoint at
    // the same path is refused instead of resuming the old weights' episodes
    let checkpoint_fnv = if needs_model {
        std::fs::read(checkpoint_path(a.checkpoint.as_deref()))
            .ok()
            .map(|b| {
                format!(
                    "{:016x}",
                    stbooster::train::rollout::fnv(0xcbf2_9ce4_8422_2325, &b)
                )
            })
    } else {
        None
    };
    let agent = if needs_model && load_model {
        Some(load_agent(&cfg, a.agent, a.checkpoint.as_deref())?)
    } else {
        None
    };
    Ok(Prepared {
        cfg,
        data,
        file,
        gt,
        selected,
        agent,
        checkpoint_fnv,
        shard,
    })
}

static STOP: std::sync::OnceLock<std::sync::Arc<std::sync::atomic::AtomicBool>> =
    std::sync::OnceLock::new();

/// The Ctrl-C flag (the handler is installed once per process).
fn stop_flag() -> std::sync::Arc<std::sync::atomic::AtomicBool> {
    STOP.get_or_init(|| {
        let flag = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let f = flag.clone();
        let _ = ctrlc::set_handler(move || {
            if f.swap(true, std::sync::atomic::Ordering::SeqCst) {
                std::process::exit(130);
            }
            eprintln!("stopping after the episodes in flight (everything finished is on disk; Ctrl-C or SIGTERM again to abort)");
        });
        flag
    })
    .clone()
}

pub fn run_eval(a: &EvalArgs) -> Result<stbooster::eval::record::Summary> {
    use stbooster::eval::output::{RunDir, RunIdentity};
    use stbooster::eval::record::EpisodeRecord;
    use stbooster::eval::run::Runner;
    use stbooster::eval::workers::{run_parallel, Outcome, WorkerCommand};
    use std::sync::atomic::Ordering;
    let p = prepare(a, a.workers == 0)?;
    let stop = stop_flag();
    let eps: Vec<&stbooster_scenes::episodes::Episode> =
        p.selected.iter().map(|&i| &p.file.episodes[i]).collect();
    let order: Vec<String> = eps.iter().map(|e| e.episode_id.to_string()).collect();
    // said before the run starts (a warning when it is not the benchmark's reference)
    let ndtw_reference = p.ndtw_reference(&order);
    let sim = BridgeSimulator::new(&p.cfg.sim, &p.data)?;
    let mut runner = Runner::new(sim, p.agent.as_ref(), a.agent, p.cfg.eval.clone(), &p.data)?;
    runner.set_disturb(p.cfg.disturb.clone());
    // what this run is: a rerun into the same directory must be the same run to resume it
    let mut identity = RunIdentity::new(
        &a.split,
        a.agent.name(),
        a.checkpoint.as_deref(),
        p.checkpoint_fnv.as_deref(),
        &p.cfg,
    )?;
    if let Some((shard, ids)) = &p.shard {
        identity = identity.sharded(*shard, ids);
    }
    identity.claim(&a.out)?;
    let mut run = RunDir::open(&a.out)?;
    let done = run.finished_ids();
    let todo: Vec<_> = eps
        .iter()
        .filter(|e| !done.contains(&e.episode_id.to_string()))
        .collect();
    if !done.is_empty() {
        tracing::info!(finished = done.len(), remaining = todo.len(), "resuming");
    }
    let pb = progress_bar(todo.len() as u64, "episodes");
    let plain = pb.is_hidden();
    let start = Instant::now();
    let (mut ok, mut succ, mut k) = (0usize, 0usize, 0usize);
    let total = todo.len();
    let mut record = |run: &mut RunDir, rec: EpisodeRecord| -> Result<()> {
        if let Some(e) = &rec.error {
            tracing::warn!(episode = %rec.episode_id, error = %e, "episode failed");
        } else {
            ok += 1;
            succ += rec.success as usize;
        }
        run.append(rec)?;
        k += 1;
        let sr = succ as f64 / ok.max(1) as f64;
        let per_min = k as f64 / start.elapsed().as_secs_f64().max(1e-9) * 60.0;
        pb.set_message(format!(
            "episodes (SR {:.1}%, {per_min:.1}/min)",
            sr * 100.0
        ));
        pb.inc(1);
        if plain && (k % 10 == 0 || k == total) {
            tracing::info!(
                "{k}/{total} episodes, SR so far {:.1}%, {per_min:.1} episodes/min",
                sr * 100.0
            );
        }
        Ok(())
    };
    if a.workers == 0 {
        for ep in &todo {
            if stop.load(Ordering::SeqCst) {
                break;
            }
            let rec = runner.run_episode(ep, &p.reference(&ep.episode_id.to_string()));
            record(&mut run, rec)?;
        }
    } else {
        // the worker gets the resolved config, not the flags: it cannot read a config file
        // that changed since, nor apply an override differently
        let job = WorkerJob {
            config: p.cfg.clone(),
            split: a.split.clone(),
            agent: a.agent,
            checkpoint: a.checkpoint.clone(),
            data: p.data.clone(),
        };
        let cmd = WorkerCommand {
            program: std::env::current_exe()?,
            args: ["eval-worker", "--log", "warn"].map(String::from).to_vec(),
            job: Some(serde_json::to_string(&job)?),
            threads: stbooster::eval::workers::threads_per_worker(a.workers),
        };
        let ids: Vec<String> = todo.iter().map(|e| e.episode_id.to_string()).collect();
        let timeout = std::time::Duration::from_secs(a.episode_timeout_s);
        run_parallel(&cmd, ids, a.workers, timeout, stop.clone(), |o| {
            let rec = match o {
                Outcome::Record(r) => *r,
                Outcome::Failed { episode_id, error } => {
                    let ep = eps
                        .iter()
                        .find(|e| e.episode_id.to_string() == episode_id)
                        .context("a worker answered for an unknown episode")?;
                    EpisodeRecord::empty(ep, Some(error))
                }
            };
            record(&mut run, rec)
        })?;
    }
    pb.finish_and_clear();
    run.rewrite_in_order(&order)?;
    let (s, recs) = run.write_metrics(&a.split, a.agent.name(), &order, ndtw_reference)?;
    stbooster::eval::report::write_report(&a.out, &s, &recs, p.cfg.eval.expert)?;
    // pictures: one top-down render per scene
    let mut tops: std::collections::HashMap<String, stbooster_simbridge::TopDown> =
        Default::default();
    for rec in &recs {
        let Some(ep) = eps
            .iter()
            .find(|e| e.episode_id.to_string() == rec.episode_id)
        else {
            continue;
        };
        if !tops.contains_key(&rec.scene_id) {
            if runner.sim_mut().load_scene(&rec.scene_id).is_err() {
                continue; // a missing scene is already this episode's error
            }
            tops.insert(rec.scene_id.clone(), runner.sim_mut().topdown(600)?);
        }
        let goal = ep
            .goals
            .first()
            .map(|g| (g.position, g.radius.unwrap_or(3.0)));
        if let (Some(td), Some((goal, radius))) = (tops.get(&rec.scene_id), goal) {
            stbooster::eval::pictures::write_episode_picture(
                &a.out,
                td,
                &ep.reference_path,
                goal,
                radius,
                rec,
            )?;
        }
    }
    if let Some(problem) = s.problem() {
        bail!("{}: {problem}", a.out.display());
    }
    Ok(s)
}

/// What `eval --workers N` sends each worker as the first line on its stdin: the run's
/// resolved config (its file, `--set` words and flags applied) and what to load.
#[derive(Debug, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct WorkerJob {
    config: Config,
    split: String,
    agent: stbooster::eval::run::AgentKind,
    checkpoint: Option<PathBuf>,
    data: PathBuf,
}

/// `stbooster eval-worker`: the worker side of `eval --workers N`. Its job comes on stdin
/// ([`WorkerJob`]), then episode ids, one a line.
pub fn eval_worker() -> Result<ExitCode> {
    use stbooster::eval::run::Runner;
    use std::io::{BufRead, Write};
    // first: the protocol gets its own descriptor, and stdout goes to stderr from here on
    let mut out = std::io::BufWriter::new(stbooster::eval::workers::protocol_output()?);
    let mut lines = std::io::stdin().lock().lines();
    let job = lines
        .next()
        .context("worker: stdin closed before the job")?
        .context("worker: reading the job")?;
    let job: WorkerJob = serde_json::from_str(&job).context("worker: the job line")?;
    // checked as a config file is (the parent checked it too)
    let cfg = job.config.checked(Path::new("the worker's job"))?;
    let (file, gt) = load_episodes(&cfg, &job.data, &job.split)?;
    let agent = if needs_model(&cfg, job.agent) {
        Some(load_agent(&cfg, job.agent, job.checkpoint.as_deref())?)
    } else {
        None
    };
    let reference = |id: &str| {
        gt.as_ref()
            .and_then(|g| g.get(id))
            .map(|g| g.locations.clone())
            .unwrap_or_default()
    };
    let sim = BridgeSimulator::new(&cfg.sim, &job.data)?;
    let mut runner = Runner::new(sim, agent.as_ref(), job.agent, cfg.eval.clone(), &job.data)?;
    runner.set_disturb(cfg.disturb.clone());
    writeln!(out, "ready")?;
    out.flush()?;
    for line in lines {
        let id = line?;
        test_hooks(&id);
        let Some(ep) = file
            .episodes
            .iter()
            .find(|e| e.episode_id.to_string() == id)
        else {
            bail!("worker: no episode {id} in split {}", job.split);
        };
        let rec = runner.run_episode(ep, &reference(&id));
        writeln!(out, "{}", serde_json::to_string(&rec)?)?;
        out.flush()?;
    }
    Ok(ExitCode::SUCCESS)
}

/// Fault injection for the worker tests: `STBOOSTER_TEST_KILL_ONCE=ID:MARKER` makes a worker
/// SIGKILL itself on episode ID (once: the marker file records that it happened), and
/// `STBOOSTER_TEST_HANG_ONCE=ID:MARKER` makes it hang.
fn test_hooks(id: &str) {
    for (var, hang) in [
        ("STBOOSTER_TEST_KILL_ONCE", false),
        ("STBOOSTER_TEST_HANG_ONCE", true),
    ] {
        let Ok(v) = std::env::var(var) else { continue };
        let Some((want, marker)) = v.split_once(':') else {
            continue;
        };
        if want != id || Path::new(marker).exists() {
            continue;
        }
        let _ = std::fs::write(marker, b"");
        if hang {
            std::thread::sleep(std::time::Duration::from_secs(3600));
        } else {
            let _ = std::process::Command::new("kill")
                .args(["-9", &std::process::id().to_string()])
                .status();
            std::thread::sleep(std::time::Duration::from_secs(60));
        }
    }
}
