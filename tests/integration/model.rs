//! The agent (real encoders with their pretrained weights, ST-Booster) on panoramas rendered by
//! the real bridge.

use candle_core::Device;
use stbooster::config::Config;
use stbooster::model::agent::Agent;
use stbooster::model::booster::Choice;
use stbooster_scenes::episodes::load_split;
use stbooster_scenes::generate::episodes_dir;
use stbooster_scenes::Action;
use stbooster_simbridge::{BridgeSimulator, Panorama, Simulator};

use crate::common::{repo, small_data};

fn tiny() -> Config {
    Config::load(&repo().join("configs/tiny.toml")).unwrap()
}

#[test]
fn the_agent_decides_on_rendered_panoramas() {
    let cfg = tiny();
    let agent = Agent::new(&cfg.model, &cfg.encoders, &Device::Cpu).unwrap();
    let data = small_data();
    let eps = load_split(&episodes_dir(data), "val_unseen").unwrap();
    let ep = &eps.episodes[0];
    let mut sim = BridgeSimulator::new(&cfg.sim, data).unwrap();
    let pose = sim.reset(ep).unwrap();
    let mut pano = Panorama::new(&cfg.sim);
    sim.panorama(&mut pano).unwrap();
    let (mut mem, text) = agent.start(&ep.instruction.instruction_text).unwrap();
    let (d1, out) = agent.decide(&mut mem, &text, &pano, pose, true).unwrap();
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
        .decide(&mut mem, &text, &pano, sim.pose().unwrap(), true)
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
    let data = small_data();
    let eps = load_split(&episodes_dir(data), "val_unseen").unwrap();
    let ep = &eps.episodes[1];
    let mut sim = BridgeSimulator::new(&cfg.sim, data).unwrap();
    let pose = sim.reset(ep).unwrap();
    let mut pano = Panorama::new(&cfg.sim);
    sim.panorama(&mut pano).unwrap();
    let run = |agent: &Agent| {
        let (mut mem, text) = agent.start(&ep.instruction.instruction_text).unwrap();
        let (_, out) = agent.decide(&mut mem, &text, &pano, pose, true).unwrap();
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
