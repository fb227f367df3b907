//! The agent (real encoders with their pretrained weights, ST-Booster) on panoramas rendered by
//! the real bridge.

use candle_core::Device;
use stbooster::config::Config;
use stbooster::model::agent::Agent;
use stbooster::model::booster::{Choice, GahMode};
use stbooster_scenes::episodes::load_split;
use stbooster_scenes::generate::episodes_dir;
use stbooster_scenes::Action;
use stbooster_simbridge::{BridgeSimulator, Panorama, Simulator};

use crate::common::{repo, small_data};

fn tiny() -> Config {
    Config::load(&repo().join("configs/tiny.toml")).unwrap()
}

/// The small set's val_unseen episode `i`, its simulator reset to the start, and the first
/// panorama.
fn start_of(
    cfg: &Config,
    i: usize,
) -> (
    stbooster_scenes::episodes::Episode,
    BridgeSimulator,
    Panorama,
    stbooster_simbridge::Pose,
) {
    let data = small_data();
    let eps = load_split(&episodes_dir(data), "val_unseen").unwrap();
    let ep = eps.episodes[i].clone();
    let mut sim = BridgeSimulator::new(&cfg.sim, data).unwrap();
    let pose = sim.reset(&ep).unwrap();
    let mut pano = Panorama::new(&cfg.sim);
    sim.panorama(&mut pano).unwrap();
    (ep, sim, pano, pose)
}

#[test]
fn the_agent_decides_on_rendered_panoramas() {
    let cfg = tiny();
    let agent = Agent::new(&cfg.model, &cfg.encoders, &Device::Cpu).unwrap();
    let (ep, mut sim, mut pano, pose) = start_of(&cfg, 0);
    let ep = &ep;
    let (mut mem, text) = agent.start(&ep.instruction.instruction_text).unwrap();
    let (d1, out) = agent
        .decide(&mut mem, &text, &pano, pose, GahMode::Fused)
        .unwrap();
    assert!(d1.candidates.len() <= 5 && d1.fused_candidates.len() <= 5);
    assert!(
        !d1.candidates.is_empty(),
        "the predictor proposes candidates on a real panorama"
    );
    assert_eq!(d1.gah.as_ref().map(Vec::len), Some(55 * 55));
    assert!(out
        .logits
        .fused
        .to_vec1::<f32>()
        .unwrap()
        .iter()
        .all(|v| v.is_finite()));
    // walk a little toward the goal and decide again: the maps grow
    for _ in 0..6 {
        let a = sim.next_action(ep.goals[0].position).unwrap();
        if a == Action::Stop {
            break;
        }
        sim.step(a).unwrap();
    }
    sim.panorama(&mut pano).unwrap();
    let (d2, _) = agent
        .decide(&mut mem, &text, &pano, sim.pose().unwrap(), GahMode::Fused)
        .unwrap();
    assert_eq!(d2.step, 1);
    assert!(!mem.topo.visited().is_empty());
    match d2.choice {
        Choice::Stop => {}
        Choice::Ghost { node, .. } => assert!(mem.topo.ghosts().contains(&node)),
    }
}

#[test]
fn checkpoints_round_trip_bit_identically_and_refuse_other_configs() {
    let cfg = tiny();
    let dir = tempfile::tempdir().unwrap();
    let (ep, _, pano, pose) = start_of(&cfg, 1);
    let ep = &ep;
    let run = |agent: &Agent| {
        let (mut mem, text) = agent.start(&ep.instruction.instruction_text).unwrap();
        let (_, out) = agent
            .decide(&mut mem, &text, &pano, pose, GahMode::Fused)
            .unwrap();
        out.logits.fused.to_vec1::<f32>().unwrap()
    };
    let a = Agent::new(&cfg.model, &cfg.encoders, &Device::Cpu).unwrap();
    let p1 = dir.path().join("a.safetensors");
    a.save_checkpoint(&p1).unwrap();
    let b = Agent::new(&cfg.model, &cfg.encoders, &Device::Cpu).unwrap();
    b.load_checkpoint(&p1).unwrap();
    assert_eq!(run(&a), run(&b));
    let p2 = dir.path().join("b.safetensors");
    b.save_checkpoint(&p2).unwrap();
    assert_eq!(std::fs::read(&p1).unwrap(), std::fs::read(&p2).unwrap());
    // a checkpoint of another config is refused, naming what differs
    let mut other = cfg.model.clone();
    other.gcmt_layers = 2;
    let c = Agent::new(&other, &cfg.encoders, &Device::Cpu).unwrap();
    let err = c.load_checkpoint(&p1).unwrap_err().to_string();
    assert!(
        err.contains("a.safetensors") && err.contains("gcmt_layers"),
        "{err}"
    );
}

/// `average-checkpoints`: the mean of two checkpoints' weights, variable by variable; the
/// mean of a file with itself is that file, byte for byte; a missing file is named.
#[test]
fn averaged_checkpoints_are_the_mean_of_their_weights() {
    let cfg = tiny();
    let dir = tempfile::tempdir().unwrap();
    let a = Agent::new(&cfg.model, &cfg.encoders, &Device::Cpu).unwrap();
    let p1 = dir.path().join("a.safetensors");
    a.save_checkpoint(&p1).unwrap();
    let values = |agent: &Agent| -> std::collections::BTreeMap<String, Vec<f32>> {
        let data = agent.vars.data().lock().unwrap();
        data.iter()
            .map(|(n, v)| {
                let t = v.as_tensor().flatten_all().unwrap();
                (n.clone(), t.to_vec1::<f32>().unwrap())
            })
            .collect()
    };
    let before = values(&a);
    {
        // the policy's weights moved by +1, the text encoder's left as they were
        let data = a.vars.data().lock().unwrap();
        for (n, v) in data.iter().filter(|(n, _)| n.starts_with("booster.")) {
            let moved = (v.as_tensor() + 1.0).unwrap();
            v.set(&moved).unwrap_or_else(|e| panic!("{n}: {e}"));
        }
    }
    let p2 = dir.path().join("b.safetensors");
    a.save_checkpoint(&p2).unwrap();
    let c = Agent::new(&cfg.model, &cfg.encoders, &Device::Cpu).unwrap();
    c.load_average(&[p1.clone(), p2.clone()]).unwrap();
    let mean = values(&c);
    let mut policy = 0;
    for (n, v0) in &before {
        let m = &mean[n];
        if n.starts_with("booster.") {
            policy += 1;
            for (x, y) in v0.iter().zip(m) {
                assert!(
                    (y - (x + 0.5)).abs() <= 1e-6 * (1.0 + x.abs()),
                    "{n}: {x} -> {y}"
                );
            }
        } else {
            assert_eq!(v0, m, "{n}: equal in both files, so unchanged");
        }
    }
    assert!(policy > 10, "{policy} policy variables");
    // a file averaged with itself is that file
    c.load_average(&[p1.clone(), p1.clone()]).unwrap();
    let p3 = dir.path().join("c.safetensors");
    c.save_checkpoint(&p3).unwrap();
    assert_eq!(std::fs::read(&p1).unwrap(), std::fs::read(&p3).unwrap());
    let missing = dir.path().join("missing.safetensors");
    let err = c.load_average(&[p1, missing]).unwrap_err().to_string();
    assert!(err.contains("missing.safetensors"), "{err}");
}

/// `model.mlm_context = "maps"` (the paper's Eq. MLM): the masked words are predicted from the
/// fused graph and grid. The prediction changes with the maps, MLM's gradient reaches the
/// cross-attention that navigation uses (shared, LXMERT's design), a checkpoint trained without
/// the language-to-vision layers starts such a run, and navigation reads a checkpoint made with
/// them under either setting.
#[test]
fn mlm_over_the_maps_reads_the_graph_and_the_grid() {
    use rand::SeedableRng;
    use stbooster::model::MlmContext;
    use stbooster::train::mlm::{mask_instruction, masked_word_loss};
    let cfg = tiny();
    let mut maps_cfg = cfg.model.clone();
    maps_cfg.mlm_context = MlmContext::Maps;
    let agent = Agent::new(&maps_cfg, &cfg.encoders, &Device::Cpu).unwrap();
    let (ep, _, pano, pose) = start_of(&cfg, 0);
    let ep = &ep;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let m = (0..20)
        .find_map(|_| mask_instruction(&agent, &ep.instruction.instruction_text, &mut rng).unwrap())
        .expect("a word is masked within 20 draws");
    let text = stbooster::model::booster::EncodedText {
        tokens: agent.text.forward(&m.ids, None, &m.mask).unwrap(),
        mask: m.mask.clone(),
        rooms: vec![],
    };
    let mut mem = agent.net.memory();
    let (_, out) = agent
        .decide(&mut mem, &text, &pano, pose, GahMode::Off)
        .unwrap();
    let (t, t_mask) = agent.net.encode_text(&text).unwrap();
    let hidden = |graph: &candle_core::Tensor, grid: &candle_core::Tensor| {
        agent
            .mlm
            .language_to_maps(&agent.net.mgaf, &t, Some(&t_mask), graph, grid)
            .unwrap()
    };
    let (g, c) = (&out.mgaf.graph, &out.mgaf.grid);
    let base = hidden(g, c);
    let diff = |a: &candle_core::Tensor, b: &candle_core::Tensor| {
        let d: Vec<f32> = (a - b).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        d.iter().fold(0f32, |m, v| m.max(v.abs()))
    };
    let g2 = (g * 0.5).unwrap();
    let c2 = (c * -1.0).unwrap();
    assert!(diff(&base, &hidden(&g2, c)) > 1e-4, "the graph is read");
    assert!(diff(&base, &hidden(g, &c2)) > 1e-4, "the grid is read");
    let (loss, _) = masked_word_loss(&agent, &base.squeeze(0).unwrap(), &m.picked).unwrap();
    let grads = loss.backward().unwrap();
    let vars = agent.vars.data().lock().unwrap();
    let norm = |name: &str| {
        let v = vars
            .get(name)
            .unwrap_or_else(|| panic!("{name} is a variable"));
        grads
            .get(v.as_tensor())
            .map(|g| {
                g.sqr()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
            })
            .unwrap_or(0.0)
    };
    for name in [
        "booster.mgaf.tcmt.layer.0.cross_attention.self.query.weight",
        "booster.mgaf.gcmt.layer.0.cross_attention.self.value.weight",
        "mlm.graph.0.attention.self.query.weight",
        "mlm.grid.0.intermediate.dense.weight",
    ] {
        assert!(norm(name) > 0.0, "MLM's gradient reaches {name}");
    }
    drop(vars);
    // a checkpoint without the language-to-vision layers starts a maps run (they start fresh);
    // navigation loads a maps checkpoint under the default setting
    let dir = tempfile::tempdir().unwrap();
    let text_agent = Agent::new(&cfg.model, &cfg.encoders, &Device::Cpu).unwrap();
    let p_text = dir.path().join("text.safetensors");
    text_agent.save_checkpoint(&p_text).unwrap();
    agent.init_from(&p_text, &[]).unwrap();
    let err = agent.load_checkpoint(&p_text).unwrap_err().to_string();
    assert!(err.contains("mlm.graph.0"), "{err}");
    let p_maps = dir.path().join("maps.safetensors");
    agent.save_checkpoint(&p_maps).unwrap();
    text_agent.load_checkpoint(&p_maps).unwrap();
}

/// Three decisions a metre apart along the teacher's walk of the small set's val_unseen episode
/// `i`: each observation with the predictor's candidates there, and the episode's instruction.
fn walk_steps(
    agent: &Agent,
    cfg: &Config,
    i: usize,
) -> (
    Vec<(
        stbooster::model::booster::Observation,
        Vec<stbooster::model::waypoint::Candidate>,
    )>,
    String,
) {
    use stbooster::model::booster::DecideOptions;
    let (ep, mut sim, mut pano, mut pose) = start_of(cfg, i);
    let text = agent
        .encode_instruction(&ep.instruction.instruction_text)
        .unwrap();
    let mut steps = vec![];
    for _ in 0..3 {
        let obs = agent.observe(&pano, pose).unwrap();
        let mut probe = agent.net.memory();
        let (d, _) = agent
            .net
            .decide_with(&mut probe, &text, &obs, DecideOptions::default())
            .unwrap();
        assert!(!d.candidates.is_empty());
        steps.push((obs, d.candidates));
        // on to a new place (a visited node of its own): ≥ 1 m on
        let from = pose.position;
        for _ in 0..60 {
            let p = sim.pose().unwrap().position;
            if (p[0] - from[0]).hypot(p[2] - from[2]) >= 1.0 {
                break;
            }
            let a = sim.next_action(ep.goals[0].position).unwrap();
            if a == Action::Stop {
                break;
            }
            sim.step(a).unwrap();
        }
        sim.panorama(&mut pano).unwrap();
        pose = sim.pose().unwrap();
    }
    (steps, ep.instruction.instruction_text.clone())
}

fn given(
    c: &[stbooster::model::waypoint::Candidate],
) -> stbooster::model::booster::DecideOptions<'_> {
    stbooster::model::booster::DecideOptions {
        given: Some(c),
        ..Default::default()
    }
}

fn values(t: &candle_core::Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

/// `StBooster::remember` leaves the memory a decision with the same candidates leaves, so a
/// replay that remembers its first steps and decides only the last one gives the last pass of
/// deciding every step, bit for bit.
#[test]
fn remembering_the_steps_equals_deciding_them() {
    let cfg = tiny();
    let agent = Agent::new(&cfg.model, &cfg.encoders, &Device::Cpu).unwrap();
    let (steps, instruction) = walk_steps(&agent, &cfg, 2);
    let text = agent.encode_instruction(&instruction).unwrap();
    let (mut a, mut b) = (agent.net.memory(), agent.net.memory());
    let mut last_a = None;
    for (obs, c) in &steps {
        last_a = Some(
            agent
                .net
                .decide_with(&mut a, &text, obs, given(c))
                .unwrap()
                .1,
        );
    }
    for (obs, c) in &steps[..2] {
        agent.net.remember(&mut b, obs, c).unwrap();
    }
    let (obs, c) = &steps[2];
    let (_, last_b) = agent.net.decide_with(&mut b, &text, obs, given(c)).unwrap();
    let last_a = last_a.unwrap();
    let v = values;
    assert_eq!(a.step, b.step);
    assert_eq!(
        a.cell_features.len(),
        3,
        "three visited nodes, each with its n'"
    );
    assert_eq!(a.cell_features, b.cell_features);
    assert_eq!(a.topo.token_features(), b.topo.token_features());
    assert_eq!(v(&last_a.mgaf.graph), v(&last_b.mgaf.graph));
    assert_eq!(v(&last_a.mgaf.grid), v(&last_b.mgaf.grid));
    assert_eq!(v(&last_a.logits.fused), v(&last_b.logits.fused));
}

/// `StBooster::decide_each` (instruction contrast) decides once and runs the pass under each
/// instruction, as one batch: under the first it is `decide_with`'s pass (to the batch's
/// rounding) with the same memory after, bit for bit; under the second it is the pass `decide_with` gives with that instruction on the same
/// maps, and it differs from the first.
#[test]
fn deciding_under_each_instruction_equals_deciding_under_one() {
    let cfg = tiny();
    let agent = Agent::new(&cfg.model, &cfg.encoders, &Device::Cpu).unwrap();
    let (steps, instruction) = walk_steps(&agent, &cfg, 1);
    let own = agent.encode_instruction(&instruction).unwrap();
    let other = agent
        .encode_instruction("turn around and walk into the bathroom, then stop by the sink")
        .unwrap();
    let (mut a, mut b, mut c) = (agent.net.memory(), agent.net.memory(), agent.net.memory());
    for (obs, cands) in &steps {
        let outs = agent
            .net
            .decide_each(&mut a, &[&own, &other], obs, cands)
            .unwrap();
        assert_eq!(outs.len(), 2);
        let (_, one) = agent
            .net
            .decide_with(&mut b, &own, obs, given(cands))
            .unwrap();
        let (_, two) = agent
            .net
            .decide_with(&mut c, &other, obs, given(cands))
            .unwrap();
        // the two passes run as one batch: each is its own up to the products' rounding
        let close = |x: Vec<f32>, y: Vec<f32>| {
            assert_eq!(x.len(), y.len());
            let worst = x
                .iter()
                .zip(&y)
                .fold(0f32, |m, (p, q)| m.max((p - q).abs()));
            assert!(worst <= 1e-5, "{worst}: {x:?} vs {y:?}");
        };
        close(values(&outs[0].logits.fused), values(&one.logits.fused));
        close(values(&outs[0].mgaf.grid), values(&one.mgaf.grid));
        close(values(&outs[1].logits.fused), values(&two.logits.fused));
        assert_ne!(
            values(&outs[0].logits.fused),
            values(&outs[1].logits.fused),
            "the instruction changes the policy"
        );
        assert_eq!(a.step, b.step);
        assert_eq!(a.cell_features, b.cell_features);
        assert_eq!(a.topo.token_features(), b.topo.token_features());
    }
    assert_eq!(a.cell_features.len(), 3);
}
