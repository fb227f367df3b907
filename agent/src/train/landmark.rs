//! Landmark grounding (`train.pretrain.landmark`, with `model.landmark = true`; not in the
//! paper): an auxiliary task of pretraining's HSAP iterations, beside goal-room prediction
//! ([`super::goal_room`]). At every decision of the teacher's rollout, each visited and ghost
//! node of the fused graph `G̃^f` predicts, by a linear head ([`super::goal_room::NodeHead`]) and a binary
//! cross-entropy, whether a piece of furniture the instruction names ("walk past the red sofa",
//! "stop by the white bed") stands within [`RADIUS_M`] of it. The names are read off the text
//! (furniture names, whole words, longest first, with the palette colour before them when there
//! is one) and matched to the house layout (`data/scenes/<id>/house.json`) by kind and colour.
//! Furniture kinds and colours are the same words in every house, so the task asks the
//! cross-modal layers to match a named object to what a node's views show, which the policy's own
//! use of those words does not do in houses never seen (docs/RESULTS.md §7: wrong objects *raise*
//! its teacher agreement there).

use stbooster_scenes::catalogue::{FurnitureKind, PALETTE};
use stbooster_scenes::layout::House;
use stbooster_scenes::P2;

use super::goal_room::node_labels;
use crate::model::semantic::{name_hits, words};
use crate::model::topo_map::{NodeId, TopoMap};

/// How near a node a named piece must stand (metres, from the node to the piece's footprint):
/// the instructions name a passed landmark within 1.2 m of a reference viewpoint and the stopping
/// one within 2 m of the goal (`stbooster_scenes::instructions`).
pub const RADIUS_M: f64 = 1.5;

/// One landmark the instruction names: the furniture kinds its name fits (`table` fits more than
/// one) and its colour when the text gives one.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Mention {
    pub kinds: Vec<FurnitureKind>,
    pub colour: Option<&'static str>,
}

impl Mention {
    fn fits(&self, kind: FurnitureKind, colour: &str) -> bool {
        self.kinds.contains(&kind) && self.colour.is_none_or(|c| c == colour)
    }
}

/// The landmarks `text` names, in order: every furniture name (whole words, the longest name at
/// a position first, so `coffee table` is one mention, not a `table`), with the palette colour
/// of the word before it.
pub fn mentions(text: &str) -> Vec<Mention> {
    let names: Vec<(Vec<String>, FurnitureKind)> = FurnitureKind::ALL
        .iter()
        .flat_map(|&k| k.names().iter().map(move |n| (words(n), k)))
        .collect();
    let w = words(text);
    name_hits(&w, &names)
        .into_iter()
        .map(|(i, k)| {
            let name = &names[k].0;
            let kinds: Vec<FurnitureKind> = names
                .iter()
                .filter(|(n, _)| n == name)
                .map(|(_, k)| *k)
                .collect();
            let colour = i
                .checked_sub(1)
                .and_then(|j| PALETTE.iter().find(|(c, _)| *c == w[j]))
                .map(|(c, _)| *c);
            Mention { kinds, colour }
        })
        .collect()
}

/// Per token of a pass (`PassOutput::tokens`): `Some(true)` for a visited or ghost node with a
/// piece that fits a mention within [`RADIUS_M`], `Some(false)` for one without, `None` for the
/// stop node, and `None` everywhere when the instruction names no landmark.
pub fn labels(
    house: &House,
    mentions: &[Mention],
    topo: &TopoMap,
    tokens: &[NodeId],
) -> Vec<Option<bool>> {
    if mentions.is_empty() {
        return vec![None; tokens.len()];
    }
    node_labels(topo, tokens, |p| {
        let p = P2::new(p[0], p[2]);
        Some(house.furniture.iter().any(|f| {
            mentions.iter().any(|m| m.fits(f.kind, &f.colour)) && f.bounds.distance(p) <= RADIUS_M
        }))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mentions_read_names_whole_and_longest_first_with_their_colour() {
        let m = mentions(
            "Walk past the red sofa, then go into the bedroom. Stop beside the Brown Coffee \
             Table near the table.",
        );
        let kinds_of = |name: &str| -> Vec<FurnitureKind> {
            FurnitureKind::ALL
                .iter()
                .copied()
                .filter(|k| k.names().contains(&name))
                .collect()
        };
        assert_eq!(m.len(), 3, "{m:?}");
        assert!(m[0].kinds.contains(&FurnitureKind::Sofa) && m[0].colour == Some("red"));
        assert_eq!(m[1].kinds, kinds_of("coffee table"));
        assert_eq!(m[1].colour, Some("brown"));
        // a name several kinds share fits them all; no colour before it
        assert_eq!(m[2].kinds, kinds_of("table"));
        assert!(m[2].kinds.len() >= 2, "{:?}", m[2].kinds);
        assert_eq!(m[2].colour, None);
        // room words are not furniture ("bedroom" is not "bed")
        assert!(mentions("Leave the bedroom and wait in the bathroom.").is_empty());
    }

    #[test]
    fn labels_mark_nodes_near_a_named_piece_of_its_colour() {
        let house: House = serde_json::from_str(
            r#"{"scene_id":"h","seed":0,"wall_height_m":2.5,"footprint":{"x0":0,"z0":0,"x1":8,"z1":4},
               "rooms":[],"doors":[],"walls":[],"furniture":[
                 {"index":0,"kind":"sofa","colour":"red","room":0,"centre":[1.0,1.0],"front":[0.0,1.0],
                  "bounds":{"x0":0.5,"z0":0.5,"x1":1.5,"z1":1.5},"prims":[]},
                 {"index":1,"kind":"sofa","colour":"blue","room":0,"centre":[7.0,1.0],"front":[0.0,1.0],
                  "bounds":{"x0":6.5,"z0":0.5,"x1":7.5,"z1":1.5},"prims":[]}]}"#,
        )
        .unwrap();
        let mut topo = TopoMap::new(2);
        // habitat frame [x, y, z]: the red sofa's footprint is 1 m from v, the blue one 1.5 m
        // from g_blue, and g_far is 2.5 m from both
        let v = topo.add_visited([2.5, 0.0, 1.0], 0, vec![0.0; 2]).unwrap();
        let g_blue = topo.add_candidate(v, [5.0, 0.0, 1.0], &[0.0; 2]).unwrap();
        let g_far = topo.add_candidate(v, [4.0, 0.0, 1.0], &[0.0; 2]).unwrap();
        let tokens = [crate::model::topo_map::STOP, v, g_blue, g_far];
        let red = mentions("walk past the red sofa");
        assert_eq!(
            labels(&house, &red, &topo, &tokens),
            [None, Some(true), Some(false), Some(false)]
        );
        let any = mentions("stop by the sofa");
        assert_eq!(
            labels(&house, &any, &topo, &tokens),
            [None, Some(true), Some(true), Some(false)]
        );
        assert_eq!(labels(&house, &[], &topo, &tokens), [None; 4]);
    }
}
