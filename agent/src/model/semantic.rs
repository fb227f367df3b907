//! The room channel (`model.semantic_rooms`; not in the paper, docs/DESIGN.md "The room
//! channel"): where the words and the views meet in one vocabulary, the simulator's room kinds.
//!
//! - **Views.** A linear head on each view's global RGB feature ([`RoomHead`],
//!   `booster.semantic_room.*`) names the kind of room the view looks into, trained on the
//!   simulator's labels (the room 1.5 m along the view's centre ray, [`view_labels`]) by its own
//!   cross-entropy (`train.pretrain.semantic_rooms`). Its probabilities enter the maps as plain
//!   numbers, so no navigation loss reaches it: it cannot learn a route, only what a room looks
//!   like, which holds in every house (a linear read-out of these features names the room
//!   95% of the time in houses never seen, docs/RESULTS.md §7). A visited node keeps the mean of
//!   its 12 views' probabilities, a ghost the running mean of the views that saw it.
//! - **Words.** The rooms the instruction names, in order, with where in the text each stands
//!   ([`room_mentions`]: the room kinds' names, whole words, longest first).
//! - **Meeting.** Per node, [`node_features`]: how likely it lies in the last-named room (where
//!   episodes end), in a room named in each quarter of the instruction, in any named room, in an
//!   unnamed one. NE adds `LN(Linear(·))` of them to the node's embedding. Another episode's
//!   words change them, so the policy's use of them is a use of the instruction.

use candle_core::{Module, Result, Tensor, D};
use candle_nn::VarBuilder;

use crate::model::nn::{linear, Linear};
use stbooster_scenes::catalogue::RoomKind;

use super::frame::ego_to_world;

/// Room kinds the head names (the simulator's, in declaration order).
pub const KINDS: usize = RoomKind::ALL.len();

/// Size of [`node_features`]' vector.
pub const FEATURES: usize = 7;

/// How far along a view's centre ray its label is read (metres).
pub const REACH_M: f64 = 1.5;

/// Quarters of the instruction that [`node_features`] tells apart.
const BINS: usize = 4;

/// One room the instruction names: its kind (index into [`RoomKind::ALL`]) and where its first
/// word stands, as a fraction of the instruction's words in `[0, 1)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RoomMention {
    pub kind: usize,
    pub at: f32,
}

/// The lower-cased words of `text` (runs of letters and digits).
pub fn words(text: &str) -> Vec<String> {
    text.split(|c: char| !c.is_alphanumeric())
        .filter(|w| !w.is_empty())
        .map(|w| w.to_lowercase())
        .collect()
}

/// Where the `names` (each as its words, with its value) occur in `w` as whole words, in order,
/// the longest name at a position first: `(position, index into names)`, no two overlapping.
pub fn name_hits<K>(w: &[String], names: &[(Vec<String>, K)]) -> Vec<(usize, usize)> {
    let mut order: Vec<usize> = (0..names.len()).collect();
    order.sort_by_key(|&i| std::cmp::Reverse(names[i].0.len()));
    let mut out = vec![];
    let mut i = 0;
    while i < w.len() {
        match order
            .iter()
            .find(|&&k| w.get(i..i + names[k].0.len()) == Some(names[k].0.as_slice()))
        {
            Some(&k) => {
                out.push((i, k));
                i += names[k].0.len();
            }
            None => i += 1,
        }
    }
    out
}

/// The rooms `text` names, in order: every room kind's name ([`RoomKind::names`]) as whole
/// words, the longest name at a position first (`dining room`, not a bare `room`).
pub fn room_mentions(text: &str) -> Vec<RoomMention> {
    let names: Vec<(Vec<String>, usize)> = RoomKind::ALL
        .iter()
        .enumerate()
        .flat_map(|(k, kind)| kind.names().iter().map(move |n| (words(n), k)))
        .collect();
    let w = words(text);
    name_hits(&w, &names)
        .into_iter()
        .map(|(i, k)| RoomMention {
            kind: names[k].1,
            at: i as f32 / w.len() as f32,
        })
        .collect()
}

/// The meeting of a node's room probabilities `p` (`[KINDS]`; all zero for the stop node) with
/// the instruction's `mentions`: `[p(last-named kind), max p(kind named in quarter q) for q in
/// 0..4, max p(any named kind), p(a kind not named)]`, each 0 where nothing is named.
pub fn node_features(p: &[f32], mentions: &[RoomMention]) -> [f32; FEATURES] {
    let mut z = [0f32; FEATURES];
    if let Some(last) = mentions.last() {
        z[0] = p[last.kind];
    }
    let mut named = [false; KINDS];
    for m in mentions {
        let q = ((m.at * BINS as f32) as usize).min(BINS - 1);
        z[1 + q] = z[1 + q].max(p[m.kind]);
        z[1 + BINS] = z[1 + BINS].max(p[m.kind]);
        named[m.kind] = true;
    }
    z[2 + BINS] = p
        .iter()
        .zip(named)
        .filter(|(_, n)| !n)
        .map(|(x, _)| x)
        .sum();
    z
}

/// The view head: `Linear(rgb_global_dim → KINDS)`.
#[derive(Debug, Clone)]
pub struct RoomHead {
    lin: Linear,
}

impl RoomHead {
    pub fn new(vb: VarBuilder, rgb_global_dim: usize) -> Result<Self> {
        Ok(RoomHead {
            lin: linear(rgb_global_dim, KINDS, vb)?,
        })
    }

    /// Logits `[12, KINDS]` of views `[12, Dg]`.
    pub fn logits(&self, rgb_global: &Tensor) -> Result<Tensor> {
        self.lin.forward(rgb_global)
    }

    /// Probabilities of views `[12, Dg]`, row-major `12 × KINDS`, cut from the graph.
    pub fn probs(&self, rgb_global: &Tensor) -> Result<Vec<f32>> {
        candle_nn::ops::softmax(&self.logits(&rgb_global.detach())?, D::Minus1)?
            .flatten_all()?
            .to_vec1()
    }
}

/// The label of each of the 12 views of a panorama at `position` facing `heading` (view `i`
/// looks `30°·i` counter-clockwise of it): the kind of room ([`RoomKind::ALL`] index) at
/// [`REACH_M`] along its centre ray, from `room_at` (habitat frame → kind), `None` outside every
/// room.
pub fn view_labels(
    position: [f64; 3],
    heading: f64,
    room_at: impl Fn([f64; 3]) -> Option<RoomKind>,
) -> [Option<usize>; 12] {
    std::array::from_fn(|i| {
        let p = ego_to_world(
            position,
            heading + (30.0 * i as f64).to_radians(),
            REACH_M,
            0.0,
        );
        room_at(p).and_then(|k| RoomKind::ALL.iter().position(|&x| x == k))
    })
}

/// The head's mean cross-entropy over the labelled views and how many it names right;
/// `None` when no view is labelled.
pub fn head_loss(
    head: &RoomHead,
    rgb_global: &Tensor,
    labels: &[Option<usize>; 12],
) -> Result<Option<(Tensor, usize, usize)>> {
    let idx: Vec<u32> = (0..12u32)
        .filter(|&i| labels[i as usize].is_some())
        .collect();
    if idx.is_empty() {
        return Ok(None);
    }
    let dev = rgb_global.device();
    let target: Vec<u32> = idx
        .iter()
        .filter_map(|&i| labels[i as usize].map(|k| k as u32))
        .collect();
    let logits = head
        .logits(rgb_global)?
        .index_select(&Tensor::new(idx.as_slice(), dev)?, 0)?;
    let loss = candle_nn::loss::cross_entropy(&logits, &Tensor::new(target.as_slice(), dev)?)?;
    let arg: Vec<u32> = logits.argmax(D::Minus1)?.to_vec1()?;
    let correct = arg.iter().zip(&target).filter(|(a, t)| a == t).count();
    Ok(Some((loss, correct, idx.len())))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mentions_are_whole_words_in_order_longest_first() {
        let m = room_mentions(
            "Exit the sitting room, walk down the hallway into the Dining Room. Wait in the study.",
        );
        let kinds: Vec<RoomKind> = m.iter().map(|x| RoomKind::ALL[x.kind]).collect();
        assert_eq!(
            kinds,
            [
                RoomKind::LivingRoom,
                RoomKind::Hallway,
                RoomKind::DiningRoom,
                RoomKind::Office
            ]
        );
        assert!(m.windows(2).all(|w| w[0].at < w[1].at));
        assert_eq!(m[0].at, 2.0 / 16.0);
        // "room" alone and "halls" name nothing; "hall" does
        assert!(room_mentions("a room with halls").is_empty());
        assert_eq!(room_mentions("the hall").len(), 1);
    }

    #[test]
    fn node_features_read_the_named_rooms() {
        let kitchen = 1;
        let bedroom = 2;
        let mut p = [0f32; KINDS];
        p[kitchen] = 0.75;
        p[bedroom] = 0.25;
        let m = [
            RoomMention {
                kind: bedroom,
                at: 0.1,
            },
            RoomMention {
                kind: kitchen,
                at: 0.9,
            },
        ];
        assert_eq!(
            node_features(&p, &m),
            [0.75, 0.25, 0.0, 0.0, 0.75, 0.75, 0.0]
        );
        // another instruction's rooms give other features
        let other = [RoomMention { kind: 4, at: 0.5 }];
        assert_eq!(
            node_features(&p, &other),
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
        );
        // the stop node's zeros stay zeros
        assert_eq!(node_features(&[0.0; KINDS], &m), [0.0; FEATURES]);
    }

    #[test]
    fn view_labels_follow_the_view_angles() {
        // a kitchen ahead (−z at heading 0), a bedroom to the left (−x)
        let at = |p: [f64; 3]| {
            if p[2] < -1.0 {
                Some(RoomKind::Kitchen)
            } else if p[0] < -1.0 {
                Some(RoomKind::Bedroom)
            } else {
                None
            }
        };
        let l = view_labels([0.0; 3], 0.0, at);
        assert_eq!(l[0], Some(1));
        assert_eq!(l[3], Some(2));
        assert_eq!(l[6], None);
    }
}
