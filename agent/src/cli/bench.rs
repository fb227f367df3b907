//! The benchmarks: `bench` (render, step, bridge and geodesic costs) and `bench-model` (where
//! the time of one decision goes, and one training step's forward + backward, on a panorama
//! rendered by the real bridge).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, Result};
use candle_core::{Device, Tensor, D};
use clap::Args;
use stbooster::config::{default_data_dir, Config};
use stbooster::model::agent::Agent;
use stbooster::model::encoders::text::BertConfig;
use stbooster::model::gah::{gah_loss, gah_target, GahGrid};
use stbooster::model::nn::log_softmax;
use stbooster::model::waypoint::{heatmap_probs, nms, waypoint_loss, waypoint_targets};
use stbooster_scenes::episodes::load_split;
use stbooster_scenes::generate::episodes_dir;
use stbooster_scenes::Action;
use stbooster_simbridge::{BridgeSimulator, Panorama, SimConfig, Simulator};

#[derive(Args, Debug)]
pub struct BenchArgs {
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
pub struct BenchModelArgs {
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
    /// Leave out the table of fused kernels against the forms they replace (for a profile of
    /// the model's rows alone).
    #[arg(long)]
    no_kernel_table: bool,
    /// Also time one pass batched over each of these batch sizes (issue 17 item 6), e.g.
    /// `--batches 1,2,4,8`: forward alone, and forward + backward of HSAP on every item.
    #[arg(long, value_delimiter = ',')]
    batches: Vec<usize>,
    /// Also run the pretraining iteration 2N + 2 more times, the spare thread of the weight
    /// products (kernels::param_grads) on in even iterations and off in odd ones, and print
    /// the median of the N (on ÷ off) ratios of neighbouring iterations after a warm-up pair,
    /// with how often "on" was faster: an A/B inside one process, for a change of a few
    /// percent on a machine whose speed drifts more than that between runs.
    #[arg(long, default_value_t = 0)]
    pairs: usize,
}

fn ms(t: Instant, n: usize) -> f64 {
    t.elapsed().as_secs_f64() * 1e3 / n as f64
}

pub fn bench(a: BenchArgs) -> Result<ExitCode> {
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

/// `bench-model`: [`bench_model`] over each config (default: configs/cpu.toml).
pub fn bench_models(a: BenchModelArgs) -> Result<ExitCode> {
    let data = a.data.clone().unwrap_or_else(default_data_dir);
    let configs = if a.configs.is_empty() {
        vec![PathBuf::from("configs/cpu.toml")]
    } else {
        a.configs.clone()
    };
    for c in &configs {
        let cfg = Config::load(c)?;
        bench_model(
            &cfg,
            &c.display().to_string(),
            &data,
            a.untrained,
            a.iters,
            &a.batches,
            a.pairs,
        )?;
    }
    if !a.no_kernel_table {
        bench_kernels(4 * a.iters.max(1), 5, 8_000_000)?;
    }
    Ok(ExitCode::SUCCESS)
}

/// Mean milliseconds of `f` over `iters` runs after one warm-up.
fn time<T>(iters: usize, mut f: impl FnMut() -> Result<T>) -> Result<f64> {
    f()?;
    let t = Instant::now();
    for _ in 0..iters {
        f()?;
    }
    Ok(t.elapsed().as_secs_f64() * 1e3 / iters.max(1) as f64)
}

/// The fused kernels against the forms they replace, in this process, interleaved over
/// `rounds` rounds of `iters` runs each (medians, and the median of the rounds' ratios): GELU
/// and the softmax forward + backward at the transformer layers' sizes, and one AdamW step over
/// `params` parameters in BERT-sized matrices.
fn bench_kernels(iters: usize, rounds: usize, params: usize) -> Result<()> {
    use candle_core::Var;
    use stbooster::model::kernels::{
        gelu_erf, layer_norm, layer_norm_ops, softmax_last_dim, softmax_last_dim_ops,
    };
    use stbooster::train::optim::{AdamW, AdamWConfig};
    let dev = Device::Cpu;
    let ramp = |n: usize, s: f32| -> Vec<f32> {
        (0..n)
            .map(|i| ((i * 7919 % 1009) as f32 / 504.5 - 1.0) * s)
            .collect()
    };
    let gx = Var::from_vec(ramp(121 * 1536, 3.0), (121, 1536), &dev)?;
    let sx = Var::from_vec(ramp(12 * 121 * 121, 8.0), (12, 121, 121), &dev)?;
    let lx = Var::from_vec(ramp(121 * 384, 3.0), (121, 384), &dev)?;
    let lw = Var::from_vec(ramp(384, 0.5), 384, &dev)?;
    let lb = Var::from_vec(ramp(384, 0.1), 384, &dev)?;
    let fwd_bwd = |y: Tensor| -> Result<()> {
        let _ = y.sum_all()?.backward()?;
        Ok(())
    };
    let shapes = (params / (384 * 1536)).max(1);
    let make = || -> Result<Vec<(String, Var)>> {
        (0..shapes)
            .map(|k| {
                Ok((
                    format!("w{k:03}.weight"),
                    Var::from_vec(ramp(384 * 1536, 0.1), (384, 1536), &dev)?,
                ))
            })
            .collect()
    };
    let (va, vb) = (make()?, make()?);
    let mut fused = AdamW::new(va.clone(), AdamWConfig::default())?;
    let mut ops = AdamW::new(vb.clone(), AdamWConfig::default())?;
    let grads = |vars: &[(String, Var)]| -> Result<candle_core::backprop::GradStore> {
        let mut total = vars[0].1.as_tensor().sum_all()?;
        for (_, v) in &vars[1..] {
            total = (total + v.as_tensor().sum_all()?)?;
        }
        Ok(total.backward()?)
    };
    let (ga, gb) = (grads(&va)?, grads(&vb)?);
    type Case<'a> = (
        String,
        Box<dyn FnMut() -> Result<()> + 'a>,
        Box<dyn FnMut() -> Result<()> + 'a>,
    );
    let mut cases: Vec<Case> = vec![
        (
            "GELU (erf) forward + backward, 121×1536".into(),
            Box::new(|| fwd_bwd(gelu_erf(gx.as_tensor())?)),
            Box::new(|| fwd_bwd(gx.as_tensor().gelu_erf()?)),
        ),
        (
            "softmax forward + backward, 12×121×121".into(),
            Box::new(|| fwd_bwd(softmax_last_dim(sx.as_tensor())?.context("not fused")?)),
            Box::new(|| fwd_bwd(softmax_last_dim_ops(sx.as_tensor())?)),
        ),
        (
            "LayerNorm forward + backward, 121×384".into(),
            Box::new(|| {
                fwd_bwd(
                    layer_norm(lx.as_tensor(), lw.as_tensor(), lb.as_tensor(), 1e-12)?
                        .context("not fused")?,
                )
            }),
            Box::new(|| {
                fwd_bwd(layer_norm_ops(
                    lx.as_tensor(),
                    lw.as_tensor(),
                    lb.as_tensor(),
                    1e-12,
                )?)
            }),
        ),
        (
            format!(
                "AdamW step, {:.1} M parameters",
                (shapes * 384 * 1536) as f64 / 1e6
            ),
            Box::new(|| Ok(fused.step(&ga, 1e-4)?)),
            Box::new(|| Ok(ops.step_ops(&gb, 1e-4)?)),
        ),
    ];
    println!("\n| kernel (ms; {rounds} interleaved rounds of {iters}) | fused | replaced form | fused ÷ replaced |");
    println!("| --- | ---: | ---: | ---: |");
    for (name, a, b) in &mut cases {
        let (mut ta, mut tb, mut r) = (Vec::new(), Vec::new(), Vec::new());
        for _ in 0..rounds {
            let x = time(iters, &mut *a)?;
            let y = time(iters, &mut *b)?;
            ta.push(x);
            tb.push(y);
            r.push(x / y);
        }
        println!(
            "| {name} | {:.3} | {:.3} | {:.2} |",
            median(&mut ta),
            median(&mut tb),
            median(&mut r)
        );
    }
    Ok(())
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Measures `cfg` (its encoders untrained when `untrained`, for weights that are not here) and
/// prints a Markdown table.
pub fn bench_model(
    cfg: &Config,
    name: &str,
    data: &std::path::Path,
    untrained: bool,
    iters: usize,
    batches: &[usize],
    pairs: usize,
) -> Result<()> {
    let dev = Device::Cpu;
    let agent = if untrained {
        let tok =
            stbooster::model::agent::resolve(std::path::Path::new("models/minilm/tokenizer.json"));
        let bert = if cfg.model.text_dim == 768 {
            BertConfig::lxmert_language()
        } else {
            BertConfig::minilm_l6()
        };
        Agent::untrained(&cfg.model, &cfg.encoders, &bert, &tok, &dev)?
    } else {
        Agent::new(&cfg.model, &cfg.encoders, &dev)?
    };
    let file = load_split(&episodes_dir(data), "val_unseen")?;
    let ep = file.episodes.first().context("val_unseen is empty")?;
    let mut sim = BridgeSimulator::new(&cfg.sim, data)?;
    let pose = sim.reset(ep)?;
    let mut pano = Panorama::new(&cfg.sim);
    sim.panorama(&mut pano)?;
    let text_ms = time(iters, || {
        Ok(agent.encode_instruction(&ep.instruction.instruction_text)?)
    })?;
    let text = agent.encode_instruction(&ep.instruction.instruction_text)?;
    let (v, h, w, _) = pano.rgb.dim();
    let rgb = Tensor::from_vec(
        pano.rgb.iter().copied().collect::<Vec<u8>>(),
        (v, h, w, 3),
        &dev,
    )?;
    let rgb_ms = time(iters, || Ok(agent.rgb.encode_u8(&rgb)?))?;
    let (_, dh, dw) = pano.depth.dim();
    let depth = Tensor::from_vec(
        pano.depth.iter().copied().collect::<Vec<f32>>(),
        (v, dh, dw),
        &dev,
    )?;
    let depth_ms = time(iters, || Ok(agent.depth.encode_metres(&depth)?))?;
    let render_ms = time(iters, || Ok(sim.panorama(&mut pano)?))?;
    let step_ms = time(iters * 20, || {
        sim.step(stbooster_scenes::Action::TurnLeft)?;
        Ok(())
    })?;
    let obs = agent.observe(&pano, pose)?;
    // a decision after three earlier ones, so the maps are not empty
    let mut mem = agent.net.memory();
    for _ in 0..3 {
        agent.net.decide(
            &mut mem,
            &text,
            &obs,
            stbooster::model::booster::GahMode::Fused,
        )?;
    }
    let both_ms = time(iters, || {
        Ok(agent.net.decide(
            &mut mem.clone(),
            &text,
            &obs,
            stbooster::model::booster::GahMode::Fused,
        )?)
    })?;
    let one_ms = time(iters, || {
        Ok(agent.net.decide(
            &mut mem.clone(),
            &text,
            &obs,
            stbooster::model::booster::GahMode::Off,
        )?)
    })?;
    // the maps alone: Update(G, M, w) with the predictor's candidates
    let (views0, p0) = agent.net.perceive(&obs)?;
    let views_v0: Vec<f32> = views0.flatten_all()?.to_vec1()?;
    let cands0 = nms(&p0.to_vec1::<f32>()?, &cfg.model.waypoint)?;
    let maps_ms = time(iters, || {
        let (mut t, mut g) = (mem.topo.clone(), mem.grid.clone());
        let (cur, _) = agent
            .net
            .update(&mut t, &mut g, &obs, &views_v0, &cands0, mem.step)?;
        let _ = (t.shortest_paths(), g.cells(&obs.pose), cur);
        Ok(())
    })?;
    // one training step: forward with the text encoder, HSAP + GAHP + waypoint losses, backward
    let gg = GahGrid::new(&cfg.model.grid, &cfg.model.gah);
    let gah_t = Tensor::from_vec(
        gah_target((2.0, 0.5), &gg, &cfg.model.gah),
        (1, gg.rows, gg.cols),
        &dev,
    )?;
    let wp_t = Tensor::from_vec(
        waypoint_targets(&[(0.4, 1.5), (2.5, 2.2)], &cfg.model.waypoint),
        (
            1,
            cfg.model.waypoint.angle_bins,
            cfg.model.waypoint.distance_bins,
        ),
        &dev,
    )?;
    let train_ms = time(iters, || {
        let text = agent.encode_instruction(&ep.instruction.instruction_text)?;
        let (views, _) = agent.net.perceive(&obs)?;
        let views_v: Vec<f32> = views.flatten_all()?.to_vec1()?;
        let logits = agent.net.waypoint.forward(&obs.depth.unsqueeze(0)?)?;
        let p: Vec<f32> = heatmap_probs(&logits)?.flatten_all()?.to_vec1()?;
        let cands = nms(&p, &cfg.model.waypoint)?;
        let (mut topo, mut grid) = (mem.topo.clone(), mem.grid.clone());
        let (cur, current) = agent
            .net
            .update(&mut topo, &mut grid, &obs, &views_v, &cands, mem.step)?;
        let out = agent.net.pass(
            agent.net.pass_inputs(
                &topo,
                &grid,
                &mem.cell_features,
                cur,
                &current,
                &cands,
                &obs.pose,
                &views,
            )?,
            &text,
        )?;
        let target = out.tokens.len() - 1;
        let hsap = log_softmax(&out.logits.fused, D::Minus1)?
            .get(target)?
            .neg()?;
        let loss = ((hsap + gah_loss(&out.gah, &gah_t)?)? + waypoint_loss(&logits, &wp_t)?)?;
        // as training runs it (train::state)
        Ok(stbooster::model::kernels::backward(&loss)?)
    })?;
    let pretrain = |iters: usize, alternate: bool| {
        bench_pretrain_iteration(
            &agent,
            cfg,
            &mem,
            &obs,
            &ep.instruction.instruction_text,
            &cands0,
            &gah_t,
            iters,
            alternate,
        )
    };
    let pre = pretrain(iters, false)?;
    let params: usize = agent.vars.all_vars().iter().map(|v| v.elem_count()).sum();
    println!(
        "\n### {name}: hidden {}, TCMT {} / GCMT {} layers, RGB {h}², depth {dh}²{}",
        cfg.model.hidden,
        cfg.model.tcmt_layers,
        cfg.model.gcmt_layers,
        if untrained {
            " (encoders untrained: timing only)"
        } else {
            ""
        }
    );
    println!("| measurement | ms |\n| --- | --- |");
    println!("| text encoder (one instruction) | {text_ms:.1} |");
    println!("| RGB encoder (12 views) | {rgb_ms:.1} |");
    println!("| depth encoder (12 views) | {depth_ms:.1} |");
    println!("| ST-Booster decision, both stages of Algorithm 1 (GAH on) | {both_ms:.1} |");
    println!("| ST-Booster decision, one stage (GAH off) | {one_ms:.1} |");
    println!(
        "| full decision: encoders + both stages | {:.1} |",
        rgb_ms + depth_ms + both_ms
    );
    println!(
        "| of which: maps update (topological + grid, all-pairs paths, cells) | {maps_ms:.1} |"
    );
    println!("| render the panorama (bridge, EGL) | {render_ms:.1} |");
    println!("| one low-level action through the bridge (controller step) | {step_ms:.3} |");
    println!("| training step forward + backward (text encoder, one pass, HSAP + GAHP + waypoint) | {train_ms:.1} |");
    println!(
        "| pretraining iteration: one cached rollout of 7 decisions (views and passes batched, HSAP + GAHP), backward, clipping + AdamW | {:.1} |",
        pre.total_ms
    );
    println!(
        "| of which: the iteration's backward | {:.1} |",
        pre.backward_ms
    );
    println!(
        "| of which: the iteration's clipping + AdamW | {:.1} |",
        pre.optim_ms
    );
    println!(
        "| pretraining's trainable parameters | {:.1} M |",
        pre.params as f64 / 1e6
    );
    println!("| trainable parameters | {:.1} M |", params as f64 / 1e6);
    if !batches.is_empty() {
        bench_batches(&agent, &mem, &obs, &text, &cands0, batches, iters)?;
    }
    if pairs > 0 {
        let runs = pairs
            .checked_mul(2)
            .and_then(|r| r.checked_add(2))
            .with_context(|| format!("--pairs {pairs}: too many iterations"))?;
        let alt = pretrain(runs, true)?;
        stbooster::model::kernels::set_spare_products(true);
        println!(
            "\n| the spare weight-product thread, on ÷ off, neighbouring iterations ({pairs} pairs) | median ratio | on faster in |"
        );
        println!("| --- | ---: | ---: |");
        for (label, part) in [("backward", 0usize), ("whole iteration", 1)] {
            // `each[2j]` ran with the thread, `each[2j + 1]` without; pair 0 is the warm-up
            let t: Vec<f64> = alt.each.iter().map(|e| [e.0, e.1][part]).collect();
            let mut r: Vec<f64> = (1..=pairs).map(|j| t[2 * j] / t[2 * j + 1]).collect();
            let wins = r.iter().filter(|&&x| x < 1.0).count();
            println!("| {label} | {:.3} | {wins} of {pairs} |", median(&mut r));
        }
    }
    Ok(())
}

/// The decisions of the pretraining iteration's rollout: the issue's table's "one cached
/// rollout, ≈ 6.9 decisions" (the mean of configs/cpu.toml's teacher rollouts); the row's
/// label says 7, and scripts/bench_torch.py's replica reads it from there.
const PRETRAIN_DECISIONS: usize = 7;

/// What one pretraining iteration took, each part the mean of the timed iterations.
struct PretrainTimes {
    total_ms: f64,
    backward_ms: f64,
    optim_ms: f64,
    /// Each timed iteration's backward and whole time, ms.
    each: Vec<(f64, f64)>,
    /// The variables AdamW steps.
    params: usize,
}

/// One pretraining iteration as `stbooster pretrain --config configs/cpu.toml` runs a rollout
/// (train::pretrain::rollout_loss with `train.pretrain.batch_passes`, one rollout a step): the
/// instruction through the frozen text encoder, the cached features of
/// [`PRETRAIN_DECISIONS`] teacher-forced decisions (here the bench's observation at one pose,
/// its features cut from the depth encoder's graph as the cache's are) with their views as one
/// batch, the maps step by step, the passes as one batch, HSAP on the last token and GAHP
/// (`train.pretrain.gahp_with_hsap`), the backward, then clipping (`train.clip_norm`) and one
/// AdamW step over pretraining's variables ([`policy_vars`]). The auxiliary node heads are left
/// out (small heads on the same passes). It steps the agent's weights: run it last.
#[allow(clippy::too_many_arguments)]
fn bench_pretrain_iteration(
    agent: &Agent,
    cfg: &Config,
    mem: &stbooster::model::booster::Memory,
    obs: &stbooster::model::booster::Observation,
    instruction: &str,
    cands: &[stbooster::model::waypoint::Candidate],
    gah_t: &Tensor,
    iters: usize,
    alternate: bool,
) -> Result<PretrainTimes> {
    use stbooster::model::booster::{Observation, PassItem};
    use stbooster::train::optim::{clip_scale, grad_norm, AdamW, AdamWConfig};
    use stbooster::train::pretrain::{encode_text, policy_vars};
    let net = &agent.net;
    let cached = Observation {
        rgb_global: obs.rgb_global.detach(),
        depth: obs.depth.detach(),
        ..obs.clone()
    };
    let cached = net.with_room_probs(cached)?;
    let observed = vec![cached; PRETRAIN_DECISIONS];
    let vars = policy_vars(agent, false);
    let params = vars.iter().map(|(_, v)| v.elem_count()).sum();
    let mut opt = AdamW::new(
        vars.clone(),
        AdamWConfig {
            weight_decay: cfg.train.weight_decay,
            ..AdamWConfig::default()
        },
    )?;
    let lr = cfg.train.pretrain.lr;
    let gahp_w = cfg.train.pretrain.gahp_with_hsap;
    let (mut total, mut backward, mut optim) = (0.0, 0.0, 0.0);
    let mut each = Vec::with_capacity(iters);
    // one warm-up iteration, then `iters` timed ones
    for i in 0..=iters {
        if alternate {
            // timed iteration 1 on, 2 off, 3 on, …
            stbooster::model::kernels::set_spare_products(i % 2 == 1);
        }
        let t0 = Instant::now();
        let text = encode_text(agent, instruction, false)?;
        let mut m = mem.clone();
        let views = net.views_batch(&observed)?;
        let mut inputs = Vec::with_capacity(observed.len());
        for (t, o) in observed.iter().enumerate() {
            inputs.push(net.step_inputs(&mut m, o, &views.get(t)?, cands)?);
        }
        let encoded = net.episode_text(&mut m, &text)?;
        let outs = net.pass_batch(
            inputs
                .into_iter()
                .map(|inp| PassItem {
                    inp,
                    text: &text,
                    encoded: &encoded,
                })
                .collect(),
        )?;
        let (mut hsap, mut gahp) = (vec![], vec![]);
        for out in &outs {
            hsap.push(
                log_softmax(&out.logits.fused, D::Minus1)?
                    .get(out.tokens.len() - 1)?
                    .neg()?,
            );
            gahp.push(gah_loss(&out.gah, gah_t)?);
        }
        let k = outs.len() as f64;
        let loss = ((Tensor::stack(&hsap, 0)?.sum_all()? / k)?
            + ((Tensor::stack(&gahp, 0)?.sum_all()? / k)? * gahp_w)?)?;
        let t1 = Instant::now();
        let grads = stbooster::model::kernels::backward(&loss)?;
        let t2 = Instant::now();
        let norm = grad_norm(&grads, &vars)?;
        anyhow::ensure!(
            norm.is_finite(),
            "pretraining iteration: gradient norm {norm}"
        );
        opt.step_scaled(&grads, lr, clip_scale(norm, cfg.train.clip_norm))?;
        let t3 = Instant::now();
        if i > 0 {
            each.push(((t2 - t1).as_secs_f64() * 1e3, (t3 - t0).as_secs_f64() * 1e3));
            total += (t3 - t0).as_secs_f64();
            backward += (t2 - t1).as_secs_f64();
            optim += (t3 - t2).as_secs_f64();
        }
    }
    let n = iters.max(1) as f64;
    Ok(PretrainTimes {
        total_ms: total * 1e3 / n,
        backward_ms: backward * 1e3 / n,
        optim_ms: optim * 1e3 / n,
        each,
        params,
    })
}

/// One ST-Booster pass (the maps after three decisions, the predictor's candidates) batched `B`
/// times for each `B` of `batches`: the forward, and the forward + backward of HSAP on every
/// item, each per pass and as passes per second, with the speed-up over `B = 1`.
fn bench_batches(
    agent: &Agent,
    mem: &stbooster::model::booster::Memory,
    obs: &stbooster::model::booster::Observation,
    text: &stbooster::model::booster::EncodedText,
    cands: &[stbooster::model::waypoint::Candidate],
    batches: &[usize],
    iters: usize,
) -> Result<()> {
    use stbooster::model::booster::PassItem;
    let net = &agent.net;
    let (views, _) = net.perceive(obs)?;
    let views_v: Vec<f32> = views.flatten_all()?.to_vec1()?;
    let (mut topo, mut grid) = (mem.topo.clone(), mem.grid.clone());
    let (cur, current) = net.update(&mut topo, &mut grid, obs, &views_v, cands, mem.step)?;
    let inp = net.pass_inputs(
        &topo,
        &grid,
        &mem.cell_features,
        cur,
        &current,
        cands,
        &obs.pose,
        &views,
    )?;
    let encoded = net.encode_instruction(text)?;
    let items = |b: usize| -> Vec<PassItem> {
        (0..b)
            .map(|_| PassItem {
                inp: inp.clone(),
                text,
                encoded: &encoded,
            })
            .collect()
    };
    println!(
        "\n#### one pass batched ({} tokens, {} cells; the encoders already batch the 12 views)",
        inp.tokens.len(),
        agent.model_cfg.grid.num_cells()
    );
    println!("| B | forward ms / pass | passes / s | × B = 1 | forward + backward ms / pass | passes / s | × B = 1 |");
    println!("| --- | --- | --- | --- | --- | --- | --- |");
    let mut base = None;
    for &b in batches.iter().filter(|&&b| b > 0) {
        let fwd = time(iters, || Ok(net.pass_batch(items(b))?))? / b as f64;
        let train = time(iters, || {
            let outs = net.pass_batch(items(b))?;
            let mut loss = None;
            for out in &outs {
                let l = log_softmax(&out.logits.fused, D::Minus1)?
                    .get(out.tokens.len() - 1)?
                    .neg()?;
                loss = Some(match loss {
                    Some(s) => (s + l)?,
                    None => l,
                });
            }
            match loss {
                Some(l) => Ok(Some(stbooster::model::kernels::backward(&l)?)),
                None => Ok(None),
            }
        })? / b as f64;
        let (f1, t1) = *base.get_or_insert((fwd, train));
        println!(
            "| {b} | {fwd:.1} | {:.1} | {:.2} | {train:.1} | {:.1} | {:.2} |",
            1e3 / fwd,
            f1 / fwd,
            1e3 / train,
            t1 / train
        );
    }
    Ok(())
}
