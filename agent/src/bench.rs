//! Model benchmarks (`stbooster bench-model`): where the time of one decision goes, and one
//! training step's forward + backward, on a panorama rendered by the real bridge.

use std::time::Instant;

use anyhow::{Context, Result};
use candle_core::{Device, Tensor, D};

use crate::config::Config;
use crate::model::agent::Agent;
use crate::model::encoders::text::BertConfig;
use crate::model::gah::{gah_loss, gah_target, GahGrid};
use crate::model::nn::log_softmax;
use crate::model::waypoint::{heatmap_probs, nms, waypoint_loss, waypoint_targets};
use stbooster_scenes::episodes::load_split;
use stbooster_scenes::generate::episodes_dir;
use stbooster_simbridge::{BridgeSimulator, Panorama, Simulator};

/// Mean milliseconds of `f` over `iters` runs after one warm-up.
fn time<T>(iters: usize, mut f: impl FnMut() -> Result<T>) -> Result<f64> {
    f()?;
    let t = Instant::now();
    for _ in 0..iters {
        f()?;
    }
    Ok(t.elapsed().as_secs_f64() * 1e3 / iters.max(1) as f64)
}

/// Measures `cfg` (its encoders untrained when `untrained`, for weights that are not here) and
/// prints a Markdown table.
pub fn bench_model(
    cfg: &Config,
    name: &str,
    data: &std::path::Path,
    untrained: bool,
    iters: usize,
) -> Result<()> {
    let dev = Device::Cpu;
    let agent = if untrained {
        let tok =
            crate::model::agent::resolve(std::path::Path::new("models/minilm/tokenizer.json"));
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
        agent.net.decide(&mut mem, &text, &obs, true, false)?;
    }
    let both_ms = time(iters, || {
        Ok(agent
            .net
            .decide(&mut mem.clone(), &text, &obs, true, false)?)
    })?;
    let one_ms = time(iters, || {
        Ok(agent
            .net
            .decide(&mut mem.clone(), &text, &obs, false, false)?)
    })?;
    // the maps alone: Update(G, M, w) with the predictor's candidates
    let (views0, p0) = agent.net.perceive(&obs)?;
    let views_v0: Vec<f32> = views0.flatten_all()?.to_vec1()?;
    let cands0 = nms(&p0.to_vec1::<f32>()?, &cfg.model.waypoint);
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
        let cands = nms(&p, &cfg.model.waypoint);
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
        Ok(loss.backward()?)
    })?;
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
    println!("| trainable parameters | {:.1} M |", params as f64 / 1e6);
    Ok(())
}
