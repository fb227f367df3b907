//! `stbooster`: the command-line front end. A thin `main` around `run() -> Result<ExitCode>`.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use image::Rgb;
use indicatif::{ProgressBar, ProgressStyle};
use stbooster::config::{default_data_dir, Config};
use stbooster::io;
use stbooster_scenes::episodes::{load_split, EpisodeFile};
use stbooster_scenes::generate::{
    self, episodes_dir, read_manifest, GenerateOptions, GENERATOR_VERSION,
};
use stbooster_scenes::Action;
use stbooster_simbridge::{BridgeSimulator, Panorama, SimConfig, Simulator};

mod train_cli;

#[derive(Parser, Debug)]
#[command(
    name = "stbooster",
    version,
    about = "ST-Booster: vision-and-language navigation in continuous environments"
)]
struct Cli {
    /// Log filter (also RUST_LOG), e.g. `info`, `debug`, `stbooster=debug`.
    #[arg(long, global = true, default_value = "info")]
    log: String,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Procedural houses and episodes.
    #[command(subcommand)]
    Scenes(ScenesCommand),
    /// Render what the agent sees at an episode's start: 12 views, depth, a stitched panorama,
    /// and a top-down picture of the house.
    Panorama(PanoramaArgs),
    /// Check config files (typed; unknown keys rejected).
    Validate {
        #[arg(required = true)]
        configs: Vec<PathBuf>,
    },
    /// Measure render, step, bridge and geodesic costs (docs/PERFORMANCE.md).
    Bench(BenchArgs),
    /// Measure the model: encoders, one decision (both stages), one training step.
    BenchModel(BenchModelArgs),
    /// Run evaluation episodes: metrics.json, episodes.jsonl (resumable).
    Eval(EvalArgs),
    /// Run a regression suite against its golden metrics; non-zero exit on a regression.
    Regress(RegressArgs),
    /// Write a checkpoint of the untrained model (pretrained encoders, freshly initialised
    /// ST-Booster): the starting point of training, and a way to exercise the full loop.
    InitCheckpoint {
        /// Config file (default: configs/cpu.toml).
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long)]
        out: PathBuf,
    },
    /// Train the waypoint predictor and the depth encoder on the train houses' viewpoint graphs
    /// (CWP targets); reports the matched fraction of ground-truth neighbours on val_unseen.
    TrainWaypoints(train_cli::TrainArgs),
    /// Offline pretraining (MLM, HSAP, GAHP) on cached teacher-forced rollouts of train episodes.
    Pretrain(train_cli::TrainArgs),
    /// Online fine-tuning in the simulator: HSAP against the teacher, teacher → student forcing.
    Finetune(train_cli::TrainArgs),
    /// The grounding probe: how much a checkpoint's policy reads the instruction, on
    /// teacher-forced rollouts of a split under its own and another path's instruction.
    ProbeInstruction(train_cli::ProbeArgs),
    /// Write a compact checkpoint for shipping: F16, without the parts equal to the pretrained
    /// encoder files they were loaded from (a frozen text encoder).
    ExportCheckpoint {
        /// Config file (default: configs/cpu.toml).
        #[arg(long)]
        config: Option<PathBuf>,
        /// A model or training checkpoint of that config.
        #[arg(long)]
        from: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
    /// Redraw a training run's plots (`DIR/plots/*.png`) from its `train.jsonl` (a run that was
    /// stopped draws none itself).
    Plot {
        #[arg(long)]
        run: PathBuf,
    },
    /// (internal) One evaluation worker: episode ids on stdin, records on the pipe that was its
    /// stdout (taken over at start; fd 1 then goes to stderr).
    #[command(hide = true)]
    EvalWorker(EvalArgs),
}

#[derive(Subcommand, Debug)]
enum ScenesCommand {
    /// Generate houses, navigation grids, viewpoint graphs and R2R-CE episodes.
    Generate(GenerateArgs),
}

#[derive(Args, Debug)]
struct GenerateArgs {
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = GenerateOptions::default().seed)]
    seed: u64,
    #[arg(long, default_value_t = GenerateOptions::default().train_houses)]
    train_houses: usize,
    #[arg(long, default_value_t = GenerateOptions::default().val_unseen_houses)]
    val_unseen_houses: usize,
    #[arg(long, default_value_t = GenerateOptions::default().test_houses)]
    test_houses: usize,
    #[arg(long, default_value_t = GenerateOptions::default().train_paths_per_house)]
    train_paths_per_house: usize,
    #[arg(long, default_value_t = GenerateOptions::default().val_seen_paths_per_house)]
    val_seen_paths_per_house: usize,
    #[arg(long, default_value_t = GenerateOptions::default().eval_paths_per_house)]
    eval_paths_per_house: usize,
    /// Further paths per train house for the `train_aug` split (pretraining's augmentation).
    #[arg(long, default_value_t = GenerateOptions::default().aug_paths_per_house)]
    aug_paths_per_house: usize,
    #[arg(long, default_value_t = GenerateOptions::default().instructions_per_path)]
    instructions_per_path: usize,
    /// Train / train_aug start poses shared by 2-4 goals (`false`: one path per start).
    #[arg(long, default_value_t = GenerateOptions::default().shared_starts, action = clap::ArgAction::Set)]
    shared_starts: bool,
    /// Per-house floor and wall looks in the train houses (`false`: every kind's canonical look).
    #[arg(long, default_value_t = GenerateOptions::default().train_appearance, action = clap::ArgAction::Set)]
    train_appearance: bool,
    /// Houses of the `val_select` split (checkpoint selection, never reported).
    #[arg(long, default_value_t = GenerateOptions::default().val_select_houses)]
    val_select_houses: usize,
    #[arg(long, default_value_t = GenerateOptions::default().val_select_paths_per_house)]
    val_select_paths_per_house: usize,
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Skip generation when DIR already holds a set made with the same options and generator.
    #[arg(long)]
    if_changed: bool,
}

#[derive(Args, Debug)]
struct PanoramaArgs {
    #[arg(long)]
    split: String,
    #[arg(long)]
    episode: String,
    #[arg(long)]
    out: PathBuf,
    /// Data directory (default: the `data/` that ./scripts/setup generates).
    #[arg(long)]
    data: Option<PathBuf>,
    /// Config file (default: configs/cpu.toml).
    #[arg(long)]
    config: Option<PathBuf>,
}

#[derive(Args, Debug)]
struct BenchArgs {
    #[arg(long)]
    data: Option<PathBuf>,
    /// Episodes of val_unseen to measure on.
    #[arg(long, default_value_t = 3)]
    episodes: usize,
    /// Repetitions per measurement.
    #[arg(long, default_value_t = 20)]
    iters: usize,
}

#[derive(Args, Debug, Clone)]
struct EvalArgs {
    /// Config file (default: configs/cpu.toml).
    #[arg(long)]
    config: Option<PathBuf>,
    #[arg(long, default_value = "val_unseen")]
    split: String,
    /// Episodes: a count (the first N; 0 for all, as for pretrain and finetune) or
    /// comma-separated episode ids; all when absent.
    #[arg(long)]
    episodes: Option<String>,
    /// Trained weights (needed by the model and by predictor candidates).
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    #[arg(long, value_enum, default_value = "stbooster")]
    agent: stbooster::eval::run::AgentKind,
    /// Candidate waypoints: `predictor` or `oracle` (overrides `[eval] candidates`).
    #[arg(long)]
    candidates: Option<String>,
    /// Which expert decides (overrides `[eval] expert`): the expert ablation, LSR / GSR.
    #[arg(long, value_enum)]
    expert: Option<stbooster::model::policy::Expert>,
    /// The GAH at evaluation (overrides `[eval] gah`): model, off, on, only, noise.
    #[arg(long, value_enum)]
    gah: Option<stbooster::eval::run::GahEval>,
    /// The instruction given (overrides `[eval] instruction`): given, empty, other (another
    /// episode's), or the own with one class of words changed (directions: left ↔ right; rooms;
    /// objects: furniture names and colours): the language ablation.
    #[arg(long, value_enum)]
    instruction: Option<stbooster::eval::run::InstructionEval>,
    #[arg(long, default_value = "out/eval")]
    out: PathBuf,
    #[arg(long)]
    data: Option<PathBuf>,
    /// Seed of the random agent (overrides `[eval] seed`).
    #[arg(long)]
    seed: Option<u64>,
    /// Worker processes (each with its own Python and simulator); 0 runs in this process.
    #[arg(long, default_value_t = 0)]
    workers: usize,
    /// A worker silent for longer than this on one episode is killed and restarted.
    #[arg(long, default_value_t = 900)]
    episode_timeout_s: u64,
    /// Override a config value (repeatable): `--set disturb.noise_level=0.3`,
    /// `--set eval.gah_delta=1e-4`, `--set model.ablation.expert=graph` (an ablation variant).
    #[arg(long = "set")]
    set: Vec<String>,
    /// Sweep a disturbance: `--sweep disturb.waypoint_ratio=0,0.1,0.2`; a run per level under
    /// `--out`, then `sweep.json` and `sweep.png` there.
    #[arg(long)]
    sweep: Option<String>,
}

#[derive(Args, Debug)]
struct RegressArgs {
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

#[derive(Args, Debug)]
struct BenchModelArgs {
    /// Config files to measure (default: configs/cpu.toml).
    #[arg(long = "config")]
    configs: Vec<PathBuf>,
    #[arg(long)]
    data: Option<PathBuf>,
    /// Build the encoders untrained (for configs whose weights are not on this machine).
    #[arg(long)]
    untrained: bool,
    #[arg(long, default_value_t = 5)]
    iters: usize,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let filter = std::env::var("RUST_LOG").unwrap_or_else(|_| cli.log.clone());
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::new(filter))
        .with_writer(std::io::stderr)
        .with_target(false)
        .init();
    match run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<ExitCode> {
    match cli.command {
        Command::Scenes(ScenesCommand::Generate(a)) => scenes_generate(a),
        Command::Panorama(a) => panorama(a),
        Command::Validate { configs } => validate(&configs),
        Command::Bench(a) => bench(a),
        Command::Eval(a) => eval(a),
        Command::Regress(a) => regress(a),
        Command::InitCheckpoint { config, out } => {
            let agent = load_agent(config.as_deref())?;
            agent.save_checkpoint(&out)?;
            let n: usize = agent.vars.all_vars().iter().map(|v| v.elem_count()).sum();
            println!(
                "wrote {} ({:.1} M trainable values, untrained ST-Booster)",
                out.display(),
                n as f64 / 1e6
            );
            Ok(ExitCode::SUCCESS)
        }
        Command::EvalWorker(a) => eval_worker(a),
        Command::Plot { run } => {
            let files = stbooster::train::plot::write_plots(&run)?;
            println!(
                "wrote {} plots in {}",
                files.len(),
                run.join("plots").display()
            );
            Ok(ExitCode::SUCCESS)
        }
        Command::ExportCheckpoint { config, from, out } => export_checkpoint(config, &from, &out),
        Command::TrainWaypoints(a) => train_cli::train_waypoints(a),
        Command::Pretrain(a) => train_cli::pretrain(a),
        Command::ProbeInstruction(a) => train_cli::probe_instruction(a),
        Command::Finetune(a) => train_cli::finetune(a),
        Command::BenchModel(a) => {
            let data = a.data.clone().unwrap_or_else(default_data_dir);
            let configs = if a.configs.is_empty() {
                vec![PathBuf::from("configs/cpu.toml")]
            } else {
                a.configs.clone()
            };
            for c in &configs {
                let cfg = Config::load(c)?;
                stbooster::bench::bench_model(
                    &cfg,
                    &c.display().to_string(),
                    &data,
                    a.untrained,
                    a.iters,
                )?;
            }
            Ok(ExitCode::SUCCESS)
        }
    }
}

/// `export-checkpoint`: F16, leaving out the tensors equal to the pretrained text encoder.
fn export_checkpoint(config: Option<PathBuf>, from: &Path, out: &Path) -> Result<ExitCode> {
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

/// The agent of a config (default: the CPU default), with its pretrained encoders.
fn load_agent(config: Option<&Path>) -> Result<stbooster::model::agent::Agent> {
    let cfg = load_config(config)?;
    Ok(stbooster::model::agent::Agent::new(
        &cfg.model,
        &cfg.encoders,
        &candle_core::Device::Cpu,
    )?)
}

fn progress_bar(len: u64, what: &str) -> ProgressBar {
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

fn scenes_generate(a: GenerateArgs) -> Result<ExitCode> {
    let opts = GenerateOptions {
        seed: a.seed,
        train_houses: a.train_houses,
        val_unseen_houses: a.val_unseen_houses,
        test_houses: a.test_houses,
        train_paths_per_house: a.train_paths_per_house,
        val_seen_paths_per_house: a.val_seen_paths_per_house,
        eval_paths_per_house: a.eval_paths_per_house,
        aug_paths_per_house: a.aug_paths_per_house,
        instructions_per_path: a.instructions_per_path,
        shared_starts: a.shared_starts,
        train_appearance: a.train_appearance,
        val_select_houses: a.val_select_houses,
        val_select_paths_per_house: a.val_select_paths_per_house,
        threads: a.threads.max(1),
        ..GenerateOptions::default()
    };
    if a.if_changed {
        if let Some(mut m) = read_manifest(&a.out) {
            m.options.threads = opts.threads; // not part of what is generated
            if m.generator_version == GENERATOR_VERSION && m.options == opts {
                tracing::info!(dir = %a.out.display(), "scene set is up to date; not regenerating");
                return Ok(ExitCode::SUCCESS);
            }
        }
    }
    let start = Instant::now();
    let total = opts.total_houses() as u64;
    let pb = progress_bar(total, "houses");
    let plain = pb.is_hidden();
    let manifest = generate::generate(&a.out, &opts, &|done, total| {
        pb.set_position(done as u64);
        if plain && (done % 10 == 0 || done == total) {
            tracing::info!("generated {done}/{total} houses");
        }
    })
    .with_context(|| format!("generating scenes into {}", a.out.display()))?;
    pb.finish_and_clear();
    for s in &manifest.splits {
        tracing::info!(split = %s.split, houses = s.houses, trajectories = s.trajectories, episodes = s.episodes, "split");
    }
    tracing::info!(
        dir = %a.out.display(),
        seconds = format!("{:.1}", start.elapsed().as_secs_f64()),
        "scene set generated"
    );
    Ok(ExitCode::SUCCESS)
}

fn load_config(path: Option<&Path>) -> Result<Config> {
    match path {
        Some(p) => Ok(Config::load(p)?),
        None => Ok(Config::cpu_default()),
    }
}

fn find_episode<'a>(
    file: &'a EpisodeFile,
    split: &str,
    id: &str,
) -> Result<&'a stbooster_scenes::episodes::Episode> {
    file.episodes
        .iter()
        .find(|e| e.episode_id.to_string() == id)
        .with_context(|| {
            format!(
                "split {split}: no episode with episode_id {id} ({} episodes)",
                file.episodes.len()
            )
        })
}

fn panorama(a: PanoramaArgs) -> Result<ExitCode> {
    let cfg = load_config(a.config.as_deref())?;
    let data = a.data.clone().unwrap_or_else(default_data_dir);
    let file = load_split(&episodes_dir(&data), &a.split)
        .with_context(|| format!("loading split {} from {}", a.split, data.display()))?;
    let ep = find_episode(&file, &a.split, &a.episode)?;
    let mut sim = BridgeSimulator::new(&cfg.sim, &data)?;
    let pose = sim.reset(ep)?;
    let mut pano = Panorama::new(&cfg.sim);
    let t = Instant::now();
    sim.panorama(&mut pano)?;
    tracing::info!(
        ms = format!("{:.1}", t.elapsed().as_secs_f64() * 1e3),
        "panorama rendered"
    );
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    for i in 0..stbooster_simbridge::VIEWS {
        io::save_png(
            &a.out.join(format!("rgb_{i:02}.png")),
            &io::view_image(&pano, i),
        )?;
    }
    let (v, h, w) = pano.depth.dim();
    let depth: Vec<f32> = pano.depth.iter().copied().collect();
    io::write_npy_f32(&a.out.join("depth.npy"), &[v, h, w], &depth)?;
    io::save_png(
        &a.out.join("panorama.png"),
        &io::stitched(&pano, cfg.sim.depth_max_m as f32),
    )?;
    // top-down: reference path (blue), start (green) with its heading, goal (red) and its 3 m radius
    let td = sim.topdown(600)?;
    let mut img = io::topdown_image(&td);
    let px = |p: &[f64; 3]| td.to_pixel(p[0], p[2]);
    let scale = 1.0 / td.metres_per_pixel;
    for w2 in ep.reference_path.windows(2) {
        io::line(&mut img, px(&w2[0]), px(&w2[1]), 2.0, Rgb([40, 90, 230]));
    }
    let goal = ep.goals[0].position;
    let g = px(&goal);
    let r = ep.goals[0].radius.unwrap_or(3.0) * scale;
    for k in 0..360 {
        let t = (k as f64).to_radians();
        io::disc(
            &mut img,
            g.0 + r * t.cos(),
            g.1 + r * t.sin(),
            1.0,
            Rgb([220, 40, 40]),
        );
    }
    io::disc(&mut img, g.0, g.1, 6.0, Rgb([220, 40, 40]));
    let s = px(&pose.position);
    let f = pose.forward();
    io::line(
        &mut img,
        s,
        (s.0 + f[0] * 0.6 * scale, s.1 + f[1] * 0.6 * scale),
        2.0,
        Rgb([20, 160, 40]),
    );
    io::disc(&mut img, s.0, s.1, 6.0, Rgb([20, 160, 40]));
    io::save_png(&a.out.join("topdown.png"), &img)?;
    println!(
        "episode {} in {}: \"{}\"\nwrote {}/{{rgb_00..rgb_11.png, depth.npy, panorama.png, topdown.png}}",
        ep.episode_id,
        ep.scene_id,
        ep.instruction.instruction_text,
        a.out.display()
    );
    Ok(ExitCode::SUCCESS)
}

fn validate(configs: &[PathBuf]) -> Result<ExitCode> {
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

fn ms(t: Instant, n: usize) -> f64 {
    t.elapsed().as_secs_f64() * 1e3 / n as f64
}

fn bench(a: BenchArgs) -> Result<ExitCode> {
    let data = a.data.clone().unwrap_or_else(default_data_dir);
    let file = load_split(&episodes_dir(&data), "val_unseen")?;
    let eps: Vec<_> = file
        .episodes
        .iter()
        .step_by(12)
        .take(a.episodes.max(1))
        .collect();
    println!("| measurement | value |\n| --- | --- |");
    let sizes: [(&str, usize, usize); 4] = [
        ("RGB 224², depth 256² (VLN-CE)", 224, 256),
        ("224²", 224, 224),
        ("128² (CPU default)", 128, 128),
        ("64²", 64, 64),
    ];
    for (name, rgb, depth) in sizes {
        let cfg = SimConfig {
            rgb_height: rgb,
            rgb_width: rgb,
            depth_height: depth,
            depth_width: depth,
            ..SimConfig::default()
        };
        let mut sim = BridgeSimulator::new(&cfg, &data)?;
        let mut pano = Panorama::new(&cfg);
        let mut total = 0.0;
        for ep in &eps {
            sim.reset(ep)?;
            sim.panorama(&mut pano)?; // warm-up: textures upload on first render
            let t = Instant::now();
            for _ in 0..a.iters {
                sim.panorama(&mut pano)?;
            }
            total += ms(t, a.iters);
        }
        println!(
            "| panorama (12 views RGB-D) {name} | {:.1} ms |",
            total / eps.len() as f64
        );
    }
    let cfg = Config::cpu_default().sim;
    let mut sim = BridgeSimulator::new(&cfg, &data)?;
    let ep = eps[0];
    sim.reset(ep)?;
    let n = a.iters * 50;
    let t = Instant::now();
    for _ in 0..n {
        sim.read_pose()?;
    }
    println!(
        "| Rust↔Python round trip (get_pose) | {:.1} µs |",
        ms(t, n) * 1e3
    );
    let mut steps = 0;
    let mut step_time = 0.0;
    let mut follow_time = 0.0;
    for ep in &eps {
        sim.reset(ep)?;
        let goal = ep.goals[0].position;
        for _ in 0..500 {
            let t = Instant::now();
            let act = sim.next_action(goal)?;
            follow_time += t.elapsed().as_secs_f64();
            if act == Action::Stop {
                break;
            }
            let t = Instant::now();
            sim.step(act)?;
            step_time += t.elapsed().as_secs_f64();
            steps += 1;
        }
    }
    println!(
        "| low-level action (step + pose read back) | {:.3} ms |",
        step_time * 1e3 / steps as f64
    );
    println!(
        "| shortest-path next action (Rust, grid) | {:.3} ms |",
        follow_time * 1e3 / steps as f64
    );
    // cold: a new goal each query (one Dijkstra field); warm: the same goal from new starts
    let (mut cold, mut warm, mut nc, mut nw) = (0.0, 0.0, 0, 0);
    for ep in &eps {
        sim.reset(ep)?;
        for p in &ep.reference_path {
            let t = Instant::now();
            sim.geodesic_distance(ep.start_position, *p)?;
            cold += t.elapsed().as_secs_f64();
            nc += 1;
        }
        let goal = ep.goals[0].position;
        sim.geodesic_distance(ep.start_position, goal)?;
        for p in &ep.reference_path {
            let t = Instant::now();
            sim.geodesic_distance(*p, goal)?;
            warm += t.elapsed().as_secs_f64();
            nw += 1;
        }
    }
    println!(
        "| geodesic distance, new goal (Rust, grid: Dijkstra + string pulling) | {:.3} ms |",
        cold * 1e3 / nc as f64
    );
    println!(
        "| geodesic distance, cached goal field | {:.3} ms |",
        warm * 1e3 / nw as f64
    );
    Ok(ExitCode::SUCCESS)
}

fn eval(a: EvalArgs) -> Result<ExitCode> {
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
                s.SR * 100.0,
                s.SPL * 100.0,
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
        s.agent, s.split, s.episodes, s.TL, s.NE, s.OSR * 100.0, s.SR * 100.0, s.SPL * 100.0, s.nDTW * 100.0, s.SDTW * 100.0,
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
    /// Indices into `file.episodes` of the selected episodes, in split order.
    selected: Vec<usize>,
    agent: Option<stbooster::model::agent::Agent>,
    /// FNV-1a of the checkpoint file when the run uses it.
    checkpoint_fnv: Option<String>,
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

fn prepare(a: &EvalArgs, load_model: bool) -> Result<Prepared> {
    use stbooster::eval::run::{AgentKind, CandidateSource};
    // disturb.* and eval.gah_delta are checked here; any other key edits the config file's
    // text before validation (e.g. model.ablation.expert=graph for an ablation variant)
    let (special, rest): (Vec<String>, Vec<String>) = a
        .set
        .iter()
        .cloned()
        .partition(|kv| kv.starts_with("disturb.") || kv.starts_with("eval.gah_delta="));
    let mut cfg = Config::load_with(a.config.as_deref(), &rest)?;
    if let Some(seed) = a.seed {
        cfg.eval.seed = seed;
    }
    if let Some(c) = &a.candidates {
        cfg.eval.candidates = match c.as_str() {
            "oracle" => CandidateSource::Oracle,
            "predictor" => CandidateSource::Predictor,
            other => bail!("--candidates {other}: expected `predictor` or `oracle`"),
        };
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
    for kv in &special {
        let (k, v) = kv
            .split_once('=')
            .with_context(|| format!("--set {kv}: expected KEY=VALUE"))?;
        let v: f64 = v
            .parse()
            .with_context(|| format!("--set {kv}: `{v}` is not a number"))?;
        if k == "eval.gah_delta" {
            cfg.eval.gah_delta = Some(v);
            continue;
        }
        let key = k.strip_prefix("disturb.").unwrap_or(k);
        cfg.disturb
            .set(key, v)
            .map_err(|e| anyhow::anyhow!("--set: {e}"))?;
    }
    let data = a.data.clone().unwrap_or_else(default_data_dir);
    let mut file = load_split(&episodes_dir(&data), &a.split)
        .with_context(|| format!("loading split {} from {}", a.split, data.display()))?;
    cfg.eval
        .instruction
        .apply(&mut file.episodes)
        .map_err(|e| anyhow::anyhow!("split {} of {}: {e}", a.split, data.display()))?;
    // the dense ground truth nDTW is measured against; a file that is there must load
    let (_, gt_path) = stbooster_scenes::episodes::split_paths(&episodes_dir(&data), &a.split);
    let gt = if gt_path.is_file() {
        Some(stbooster_scenes::episodes::load_ground_truth(
            &episodes_dir(&data),
            &a.split,
        )?)
    } else {
        None
    };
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
            .map(|s| generate::scene_dir(&data, s).join("viewpoints.json"))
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
    let needs_model = a.agent == AgentKind::Stbooster
        || (a.agent != AgentKind::ShortestPath
            && cfg.eval.candidates == CandidateSource::Predictor);
    // the weights' content, so that a rerun into a run directory with a retrained checkpoint at
    // the same path is refused instead of resuming the old weights' episodes
    let checkpoint_fnv = if needs_model {
        let ck = stbooster::model::agent::resolve(
            a.checkpoint
                .as_deref()
                .unwrap_or(Path::new("checkpoints/cpu.safetensors")),
        );
        std::fs::read(&ck).ok().map(|b| {
            format!(
                "{:016x}",
                stbooster::train::rollout::fnv(0xcbf2_9ce4_8422_2325, &b)
            )
        })
    } else {
        None
    };
    let agent = if needs_model && load_model {
        let ck = a
            .checkpoint
            .clone()
            .unwrap_or_else(|| PathBuf::from("checkpoints/cpu.safetensors"));
        let ck = stbooster::model::agent::resolve(&ck);
        if !ck.is_file() {
            bail!(
                "no checkpoint at {}: the `{}` agent with `{:?}` candidates needs trained weights (pass --checkpoint), \
                 or run a model-free agent: --agent teacher|random --candidates oracle, or --agent shortest-path",
                ck.display(),
                a.agent.name(),
                cfg.eval.candidates
            );
        }
        let agent = stbooster::model::agent::Agent::new(
            &cfg.model,
            &cfg.encoders,
            &candle_core::Device::Cpu,
        )?;
        agent.load_checkpoint(&ck)?;
        Some(agent)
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

fn run_eval(a: &EvalArgs) -> Result<stbooster::eval::record::Summary> {
    use stbooster::eval::output::RunDir;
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
    // (the config without `[train]`, which an evaluation does not read)
    let mut config = serde_json::to_value(&p.cfg)?;
    if let Some(m) = config.as_object_mut() {
        m.remove("train");
    }
    let identity = serde_json::json!({
        "split": a.split,
        "agent": a.agent.name(),
        "checkpoint": a.checkpoint,
        "checkpoint_fnv": p.checkpoint_fnv,
        "config": config,
    });
    let id_path = a.out.join("run.json");
    if id_path.is_file() {
        let old: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&id_path)?)
            .with_context(|| format!("{}: unreadable run description", id_path.display()))?;
        if old != identity {
            let field = ["split", "agent", "checkpoint", "checkpoint_fnv", "config"]
                .into_iter()
                .find(|k| old.get(k) != identity.get(k))
                .unwrap_or("config");
            bail!(
                "{} holds a run with another `{field}` ({} vs {}): use another --out to start a new run, or the same arguments to resume",
                a.out.display(),
                old.get(field).map(|v| v.to_string()).unwrap_or_default().chars().take(120).collect::<String>(),
                identity.get(field).map(|v| v.to_string()).unwrap_or_default().chars().take(120).collect::<String>()
            );
        }
    } else {
        std::fs::create_dir_all(&a.out)?;
        stbooster_scenes::episodes::write_atomic(
            &id_path,
            (serde_json::to_string_pretty(&identity)? + "\n").as_bytes(),
        )?;
    }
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
        let mut args: Vec<String> = [
            "eval-worker",
            "--split",
            &a.split,
            "--agent",
            a.agent.name(),
            "--log",
            "warn",
        ]
        .map(String::from)
        .to_vec();
        let mut opt = |flag: &str, v: Option<String>| {
            if let Some(v) = v {
                args.push(flag.into());
                args.push(v);
            }
        };
        opt(
            "--config",
            a.config.as_ref().map(|c| c.display().to_string()),
        );
        opt(
            "--checkpoint",
            a.checkpoint.as_ref().map(|c| c.display().to_string()),
        );
        opt("--candidates", a.candidates.clone());
        fn value<V: clap::ValueEnum>(v: &Option<V>) -> Option<String> {
            v.as_ref()
                .and_then(|v| v.to_possible_value())
                .map(|p| p.get_name().to_string())
        }
        opt("--expert", value(&a.expert));
        opt("--gah", value(&a.gah));
        opt("--instruction", value(&a.instruction));
        opt("--seed", Some(p.cfg.eval.seed.to_string()));
        opt("--data", Some(p.data.display().to_string()));
        for kv in &a.set {
            opt("--set", Some(kv.clone()));
        }
        let cmd = WorkerCommand {
            program: std::env::current_exe()?,
            args,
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

/// `stbooster eval-worker`: the worker side of `eval --workers N`.
fn eval_worker(a: EvalArgs) -> Result<ExitCode> {
    use stbooster::eval::run::Runner;
    use std::io::{BufRead, Write};
    // first: the protocol gets its own descriptor, and stdout goes to stderr from here on
    let mut out = std::io::BufWriter::new(stbooster::eval::workers::protocol_output()?);
    let p = prepare(&a, true)?;
    let sim = BridgeSimulator::new(&p.cfg.sim, &p.data)?;
    let mut runner = Runner::new(sim, p.agent.as_ref(), a.agent, p.cfg.eval.clone(), &p.data)?;
    runner.set_disturb(p.cfg.disturb.clone());
    writeln!(out, "ready")?;
    out.flush()?;
    for line in std::io::stdin().lock().lines() {
        let id = line?;
        test_hooks(&id);
        let Some(ep) = p
            .file
            .episodes
            .iter()
            .find(|e| e.episode_id.to_string() == id)
        else {
            bail!("worker: no episode {id} in split {}", a.split);
        };
        let rec = runner.run_episode(ep, &p.reference(&id));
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

fn regress(a: RegressArgs) -> Result<ExitCode> {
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
        let agent: stbooster::eval::run::AgentKind = clap::ValueEnum::from_str(&case.agent, true)
            .map_err(|e| {
            anyhow::anyhow!(
                "{}: case {}: agent `{}`: {e}",
                a.suite.display(),
                case.name,
                case.agent
            )
        })?;
        let args = EvalArgs {
            config: Some(resolve(&case.config)),
            split: case.split.clone(),
            episodes: Some(case.episodes.to_string()),
            checkpoint: case.checkpoint.as_ref().map(|c| resolve(c)),
            agent,
            candidates: case.candidates.clone(),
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
        };
        tracing::info!(case = %case.name, "running");
        let s = run_eval(&args).with_context(|| format!("regression case {}", case.name))?;
        now.insert(case.name.clone(), metrics_of(&s));
    }
    if a.bless {
        let mut merged = golden.clone();
        merged.extend(now.clone());
        let text = serde_json::to_string_pretty(&merged)? + "\n";
        stbooster_scenes::episodes::write_atomic(&golden_path, text.as_bytes())?;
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
