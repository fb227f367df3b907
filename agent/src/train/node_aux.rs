//! The node-labelling auxiliary tasks (not in the paper): goal-room prediction
//! ([`super::goal_room`]) and landmark grounding ([`super::landmark`]). At every HSAP decision —
//! of pretraining's teacher-forced rollouts and of fine-tuning's online episodes alike — each
//! task labels the visited and ghost tokens of the fused graph `G̃^f` from the house layout,
//! scores them with its [`NodeHead`], and adds its weighted mean binary cross-entropy over the
//! episode to the loss.

use std::collections::HashMap;
use std::path::Path;

use stbooster_scenes::catalogue::RoomKind;
use stbooster_scenes::layout::House;

use super::goal_room::{self, NodeHead};
use super::landmark::{self, Mention};
use super::losses;
use super::state::{Result, TrainError};
use crate::model::agent::Agent;
use crate::model::booster::{Observation, PassOutput};
use crate::model::semantic::{self, RoomHead};
use crate::model::topo_map::TopoMap;

/// The tasks of one episode: its house, and each task's head and weight (`None`: off).
#[derive(Debug, Clone, Copy)]
pub struct NodeAux<'a> {
    pub house: &'a House,
    pub goal_room: Option<(&'a NodeHead, f64)>,
    pub landmark: Option<(&'a NodeHead, f64)>,
    /// The room channel's view head ([`crate::model::semantic`]) on the simulator's labels.
    pub rooms: Option<(&'a RoomHead, f64)>,
}

impl<'a> NodeAux<'a> {
    /// The tasks with a positive weight (and their head: [`check_heads`]); `None` when neither.
    /// `rooms`: the room channel's head weight (`train.pretrain.semantic_rooms`).
    pub fn of(
        agent: &'a Agent,
        house: &'a House,
        goal_room: f64,
        landmark: f64,
        rooms: f64,
    ) -> Option<Self> {
        fn on<H>(head: Option<&H>, w: f64) -> Option<(&H, f64)> {
            head.filter(|_| w > 0.0).map(|h| (h, w))
        }
        let a = NodeAux {
            house,
            goal_room: on(agent.goal_room.as_ref(), goal_room),
            landmark: on(agent.landmark.as_ref(), landmark),
            rooms: on(agent.net.semantic_room.as_ref(), rooms),
        };
        (a.goal_room.is_some() || a.landmark.is_some() || a.rooms.is_some()).then_some(a)
    }
}

/// Refuses a weight without its head, naming `train.<stage>.<task>` and the switch; refuses a
/// negative or non-finite weight.
pub fn check_heads(agent: &Agent, stage: &str, goal_room: f64, landmark: f64) -> Result<()> {
    for (name, weight, head) in [
        ("goal_room", goal_room, &agent.goal_room),
        ("landmark", landmark, &agent.landmark),
    ] {
        if !(weight >= 0.0 && weight.is_finite()) {
            return Err(TrainError::Invalid(format!(
                "train.{stage}.{name} = {weight} must be ≥ 0"
            )));
        }
        if weight > 0.0 && head.is_none() {
            return Err(TrainError::Invalid(format!(
                "train.{stage}.{name} = {weight} needs the {name} head: set model.{name} = true"
            )));
        }
    }
    Ok(())
}

/// Refuses the room channel's training settings (`train.pretrain.semantic_rooms`,
/// `semantic_rooms_fit`) on a model without the channel, naming the switch.
pub fn check_room_channel(agent: &Agent, pc: &super::config::PretrainConfig) -> Result<()> {
    if agent.net.semantic_room.is_none() && (pc.semantic_rooms > 0.0 || pc.semantic_rooms_fit > 0) {
        return Err(TrainError::Invalid(format!(
            "train.pretrain.semantic_rooms = {}, semantic_rooms_fit = {} need the room channel: set model.semantic_rooms = true",
            pc.semantic_rooms, pc.semantic_rooms_fit
        )));
    }
    Ok(())
}

/// The houses of `scenes`, read once each from `data/scenes/<id>/house.json` into `houses`.
pub fn load_houses<'s>(
    houses: &mut HashMap<String, House>,
    data: &Path,
    scenes: impl IntoIterator<Item = &'s str>,
) -> Result<()> {
    for s in scenes {
        if houses.contains_key(s) {
            continue;
        }
        let path = data.join("scenes").join(s).join("house.json");
        let bytes = std::fs::read(&path)
            .map_err(|e| TrainError::Invalid(format!("{}: {e}", path.display())))?;
        let house: House = serde_json::from_slice(&bytes)
            .map_err(|e| TrainError::Invalid(format!("{}: {e}", path.display())))?;
        houses.insert(s.to_string(), house);
    }
    Ok(())
}

/// One task's mean binary cross-entropy over an episode and its counts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AuxRecord {
    pub bce: f64,
    pub correct: usize,
    pub labelled: usize,
}

impl AuxRecord {
    pub fn accuracy(&self) -> f64 {
        self.correct as f64 / self.labelled.max(1) as f64
    }

    /// `record` as the 4 numbers a data-parallel step sums over the ranks (present, bce,
    /// correct, labelled; all 0 when absent), for [`AuxRecord::from_numbers`].
    pub fn to_numbers(record: Option<AuxRecord>) -> [f64; 4] {
        record.map_or([0.0; 4], |a| {
            [1.0, a.bce, a.correct as f64, a.labelled as f64]
        })
    }

    /// The record that [`AuxRecord::to_numbers`] wrote, if it was present.
    pub fn from_numbers(n: &[f64]) -> Option<AuxRecord> {
        (n[0] > 0.0).then(|| AuxRecord {
            bce: n[1],
            correct: n[2] as usize,
            labelled: n[3] as usize,
        })
    }
}

/// One task's terms over an episode's decisions.
#[derive(Default)]
struct Terms {
    terms: Vec<candle_core::Tensor>,
    correct: usize,
    labelled: usize,
}

impl Terms {
    fn add(&mut self, head: &NodeHead, out: &PassOutput, labels: &[Option<bool>]) -> Result<()> {
        if let Some(t) = goal_room::term(head, out, labels)? {
            self.terms.push(t.loss);
            self.correct += t.correct;
            self.labelled += t.labelled;
        }
        Ok(())
    }

    fn finish(
        self,
        weight: f64,
        loss: &mut Option<candle_core::Tensor>,
    ) -> Result<Option<AuxRecord>> {
        let Some(g) = losses::mean(&self.terms)? else {
            return Ok(None);
        };
        let rec = AuxRecord {
            bce: g.to_scalar::<f32>()? as f64,
            correct: self.correct,
            labelled: self.labelled,
        };
        let w = (g * weight)?;
        *loss = Some(match loss.take() {
            Some(l) => (l + w)?,
            None => w,
        });
        Ok(Some(rec))
    }
}

/// The tasks over one episode: what they label by (the goal's kind of room, the instruction's
/// landmarks) and their terms so far.
pub struct NodeAuxRun<'a> {
    aux: NodeAux<'a>,
    goal: Option<RoomKind>,
    mentions: Vec<Mention>,
    goal_room: Terms,
    landmark: Terms,
    rooms: Terms,
}

impl<'a> NodeAuxRun<'a> {
    /// `goal`: where the episode ends (habitat frame); `instruction`: its text.
    pub fn new(aux: NodeAux<'a>, goal: [f64; 3], instruction: &str) -> Self {
        NodeAuxRun {
            goal: goal_room::kind_at(aux.house, goal),
            mentions: landmark::mentions(instruction),
            aux,
            goal_room: Terms::default(),
            landmark: Terms::default(),
            rooms: Terms::default(),
        }
    }

    /// One panorama's views for the room channel's head: its cross-entropy against the kind of
    /// room each view looks into.
    pub fn add_views(&mut self, obs: &Observation) -> Result<()> {
        let Some((head, _)) = self.aux.rooms else {
            return Ok(());
        };
        let house = self.aux.house;
        let labels = semantic::view_labels(obs.pose.position, obs.pose.heading, |p| {
            goal_room::kind_at(house, p)
        });
        if let Some((loss, correct, labelled)) =
            semantic::head_loss(head, &obs.rgb_global, &labels)?
        {
            self.rooms.terms.push(loss);
            self.rooms.correct += correct;
            self.rooms.labelled += labelled;
        }
        Ok(())
    }

    /// One decision's pass on the map `topo`.
    pub fn add(&mut self, out: &PassOutput, topo: &TopoMap) -> Result<()> {
        let house = self.aux.house;
        if let (Some((head, _)), Some(kind)) = (self.aux.goal_room, self.goal) {
            let labels = goal_room::labels(house, kind, topo, &out.tokens);
            self.goal_room.add(head, out, &labels)?;
        }
        if let Some((head, _)) = self.aux.landmark {
            let labels = landmark::labels(house, &self.mentions, topo, &out.tokens);
            self.landmark.add(head, out, &labels)?;
        }
        Ok(())
    }

    /// Adds each task's weighted mean term to `loss`; returns (goal room, landmark, room head).
    pub fn finish(
        self,
        loss: &mut Option<candle_core::Tensor>,
    ) -> Result<(Option<AuxRecord>, Option<AuxRecord>, Option<AuxRecord>)> {
        let gr = match self.aux.goal_room {
            Some((_, w)) => self.goal_room.finish(w, loss)?,
            None => None,
        };
        let lm = match self.aux.landmark {
            Some((_, w)) => self.landmark.finish(w, loss)?,
            None => None,
        };
        let rm = match self.aux.rooms {
            Some((_, w)) => self.rooms.finish(w, loss)?,
            None => None,
        };
        Ok((gr, lm, rm))
    }
}
