//! Goal-room prediction (`train.pretrain.goal_room`, with `model.goal_room = true`; not in the
//! paper): an auxiliary task of pretraining's HSAP iterations. At every decision of the teacher's
//! rollout, each visited and ghost node of the fused graph `G̃^f` (TCMT's output, after the
//! cross-attention to the instruction) predicts whether it lies in a room of the kind the episode
//! ends in, which the instruction names ("… and wait in the kitchen"), by a linear head and a
//! binary cross-entropy. The labels come from the house layout (`data/scenes/<id>/house.json`):
//! room *kinds*, which are the same words in every house, so what the head asks of the
//! cross-modal layers (match the named room to what a node's views show) holds in houses never
//! seen, where the policy's own use of the room names does not (docs/RESULTS.md §7).

use candle_core::Tensor;
use stbooster_scenes::catalogue::RoomKind;
use stbooster_scenes::layout::House;
use stbooster_scenes::P2;

use crate::model::booster::PassOutput;
pub use crate::model::heads::NodeHead;
use crate::model::topo_map::{NodeId, NodeKind, TopoMap};

/// The room kind at a habitat-frame position (`None` outside every room's rectangle).
pub fn kind_at(house: &House, position: [f64; 3]) -> Option<RoomKind> {
    house
        .room_at(P2::new(position[0], position[2]))
        .map(|r| house.rooms[r].kind)
}

/// Per token of a pass (`PassOutput::tokens`): `Some(true)` for a visited or ghost node in a
/// room of `goal`'s kind, `Some(false)` in another room, `None` for the stop node and a node
/// outside every room.
pub fn labels(
    house: &House,
    goal: RoomKind,
    topo: &TopoMap,
    tokens: &[NodeId],
) -> Vec<Option<bool>> {
    node_labels(topo, tokens, |p| kind_at(house, p).map(|k| k == goal))
}

/// Per token: `label` of the node's position (habitat frame) for a visited or ghost node,
/// `None` for the stop node.
pub fn node_labels(
    topo: &TopoMap,
    tokens: &[NodeId],
    label: impl Fn([f64; 3]) -> Option<bool>,
) -> Vec<Option<bool>> {
    tokens
        .iter()
        .map(|&id| {
            let n = topo.node(id)?;
            if n.kind == NodeKind::Stop {
                return None;
            }
            label(n.position)
        })
        .collect()
}

/// Element-wise binary cross-entropy of logits `x` against targets `y` ∈ {0, 1}, in the stable
/// form `max(x, 0) − x·y + log(1 + e^{−|x|})`.
pub fn bce_with_logits(x: &Tensor, y: &Tensor) -> candle_core::Result<Tensor> {
    x.relu()? - (x * y)? + x.abs()?.neg()?.exp()?.affine(1.0, 1.0)?.log()?
}

/// What one pass gave: the mean binary cross-entropy over its labelled tokens, and how many of
/// them the head got right (logit > 0 ⇔ in the goal's kind of room).
pub struct GoalRoomTerm {
    pub loss: Tensor,
    pub correct: usize,
    pub labelled: usize,
}

/// The term of one pass, `None` when no token is labelled.
pub fn term(
    head: &NodeHead,
    out: &PassOutput,
    labels: &[Option<bool>],
) -> candle_core::Result<Option<GoalRoomTerm>> {
    let idx: Vec<u32> = (0..labels.len() as u32)
        .filter(|&i| labels[i as usize].is_some())
        .collect();
    if idx.is_empty() {
        return Ok(None);
    }
    let target: Vec<f32> = idx
        .iter()
        .map(|&i| {
            if labels[i as usize] == Some(true) {
                1.0
            } else {
                0.0
            }
        })
        .collect();
    let dev = out.mgaf.graph.device();
    let logits = head
        .forward(&out.mgaf.graph)?
        .index_select(&Tensor::new(idx.as_slice(), dev)?, 0)?;
    let y = Tensor::new(target.as_slice(), dev)?;
    let loss = bce_with_logits(&logits, &y)?.mean_all()?;
    let x: Vec<f32> = logits.to_vec1()?;
    let correct = x
        .iter()
        .zip(&target)
        .filter(|(x, y)| (**x > 0.0) == (**y > 0.5))
        .count();
    Ok(Some(GoalRoomTerm {
        loss,
        correct,
        labelled: idx.len(),
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use stbooster_scenes::layout::Room;

    #[test]
    fn the_stable_bce_is_the_textbook_one() {
        let dev = candle_core::Device::Cpu;
        let x = [-30.0f32, -1.5, 0.0, 0.7, 25.0];
        for y in [0.0f32, 1.0] {
            let l: Vec<f32> = bce_with_logits(
                &Tensor::new(&x, &dev).unwrap(),
                &Tensor::new(&[y; 5], &dev).unwrap(),
            )
            .unwrap()
            .to_vec1()
            .unwrap();
            for (&xi, &li) in x.iter().zip(&l) {
                // −log σ(x) for y = 1, −log(1 − σ(x)) = −log σ(−x) for y = 0
                let z = if y > 0.5 { xi as f64 } else { -(xi as f64) };
                let want = (1.0 + (-z).exp()).ln();
                assert!(
                    (li as f64 - want).abs() < 1e-4 * want.max(1.0),
                    "x {xi} y {y}: {li} vs {want}"
                );
            }
        }
    }

    #[test]
    fn kinds_come_from_the_rooms_rectangles() {
        let mut house: House = serde_json::from_str(
            r#"{"scene_id":"h","seed":0,"wall_height_m":2.5,"footprint":{"x0":0,"z0":0,"x1":8,"z1":4},
               "rooms":[],"doors":[],"walls":[],"furniture":[]}"#,
        )
        .unwrap();
        let rect = |x0: f64, x1: f64| stbooster_scenes::geometry::Rect {
            x0,
            z0: 0.0,
            x1,
            z1: 4.0,
        };
        house.rooms = vec![
            Room {
                index: 0,
                kind: RoomKind::Kitchen,
                rect: rect(0.0, 4.0),
            },
            Room {
                index: 1,
                kind: RoomKind::Bedroom,
                rect: rect(4.0, 8.0),
            },
        ];
        // habitat frame [x, y, z]: x and z on the floor plan, y up
        assert_eq!(kind_at(&house, [1.0, 0.0, 3.0]), Some(RoomKind::Kitchen));
        assert_eq!(kind_at(&house, [6.0, 1.2, 0.5]), Some(RoomKind::Bedroom));
        assert_eq!(kind_at(&house, [9.0, 0.0, 1.0]), None);
        assert_eq!(kind_at(&house, [1.0, 0.0, 5.0]), None);
        // the tokens of a map: stop, a visited node in the kitchen, ghosts in the bedroom, the
        // kitchen and outside the house
        let mut topo = TopoMap::new(2);
        let v = topo.add_visited([1.0, 0.0, 1.0], 0, vec![0.0; 2]).unwrap();
        let g_bed = topo.add_candidate(v, [6.0, 0.0, 1.0], &[0.0; 2]).unwrap();
        let g_kit = topo.add_candidate(v, [3.0, 0.0, 3.0], &[0.0; 2]).unwrap();
        let g_out = topo.add_candidate(v, [1.0, 0.0, 6.0], &[0.0; 2]).unwrap();
        let tokens = [crate::model::topo_map::STOP, v, g_bed, g_kit, g_out];
        assert_eq!(
            labels(&house, RoomKind::Bedroom, &topo, &tokens),
            [None, Some(false), Some(true), Some(false), None]
        );
        assert_eq!(
            labels(&house, RoomKind::Kitchen, &topo, &tokens),
            [None, Some(true), Some(false), Some(true), None]
        );
    }
}
