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
    #[arg(long, default_value_t = GenerateOptions::default().instructions_per_path)]
    instructions_per_path: usize,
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
        instructions_per_path: a.instructions_per_path,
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
    let total = (opts.train_houses + opts.val_unseen_houses + opts.test_houses) as u64;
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
