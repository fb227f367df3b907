//! `scenes generate` (procedural houses, grids, viewpoint graphs, episodes) and `panorama`
//! (what the agent sees at an episode's start).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use image::Rgb;
use stbooster::config::default_data_dir;
use stbooster::io;
use stbooster_scenes::episodes::{load_split, EpisodeFile};
use stbooster_scenes::generate::{
    self, episodes_dir, read_manifest, GenerateOptions, GENERATOR_VERSION,
};
use stbooster_simbridge::{BridgeSimulator, Panorama, Simulator};

use super::{load_config, progress_bar};

#[derive(Subcommand, Debug)]
pub enum ScenesCommand {
    /// Generate houses, navigation grids, viewpoint graphs and R2R-CE episodes.
    Generate(GenerateArgs),
}

#[derive(Args, Debug)]
pub struct GenerateArgs {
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
pub struct PanoramaArgs {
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

pub fn scenes_generate(a: GenerateArgs) -> Result<ExitCode> {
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

pub fn panorama(a: PanoramaArgs) -> Result<ExitCode> {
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
