//! ST-Booster end to end (paper Algorithm 1, SPEC §3): the network [`StBooster`] and its step
//! loop [`StBooster::decide`]. A decision takes one panorama's encoded observation and the
//! episode's [`Memory`] (topological map, grid map) and returns a [`Decision`]; it does no I/O.
//!
//! Algorithm 1: encode → WP → candidates `w` → `Update(G_{t−1}, M_{t−1}, w)` → ST-Booster → GAH →
//! `Ĥ = δ·H + P` → re-sampled candidates `ŵ` → `Update(G_{t−1}, M_{t−1}, ŵ)` (from the *previous*
//! maps) → ST-Booster → action. With the GAH off, stage 1 is skipped and `ŵ = w`.

use std::collections::HashMap;

use candle_core::{Module, Result, Tensor, D};
use candle_nn::VarBuilder;

use crate::model::nn::{linear, Linear};
use serde::{Deserialize, Serialize};
use stbooster_sim::Pose;

use super::cell2node::CellSource;
use super::frame::{ego_to_world, world_to_ego};
use super::gah::{fuse, polar_resample, GahGrid, Hffn};
use super::grid_map::GridMap;
use super::mgaf::{Mgaf, MgafInputs, MgafOutputs, TextKeys};
use super::nn::{additive_mask, softmax, BertLayer, Dropout, LinearLn};
use super::node2cell::node_to_cell_weights;
use super::pano::PanoEncoder;
use super::policy::{ActionLayout, ActionLogits, NodeKind as TokenKind, Policy};
use super::policy::{Expert, TrainedExpert};
use super::semantic::{self, RoomHead, RoomMention};
use super::topo_map::{NodeId, NodeKind, TopoMap, STOP};
use super::waypoint::{heatmap_probs, nms, Candidate, WaypointPredictor};
use super::ModelConfig;

/// A change applied to a decision's final candidates (the robustness study's waypoint
/// disturbance).
pub type Perturb<'a> = &'a mut dyn FnMut(&mut Vec<Candidate>);

/// How [`StBooster::decide_with`] decides.
#[derive(Default)]
pub struct DecideOptions<'a> {
    /// What the decision does with the GAH (stage 1).
    pub gah: GahMode,
    /// Candidates from outside (oracle waypoints) instead of the predictor's.
    pub given: Option<&'a [Candidate]>,
    /// Applied to the final candidates before they enter the map.
    pub perturb: Option<Perturb<'a>>,
    /// Which expert decides (the paper's rule over both by default).
    pub expert: super::policy::Expert,
    /// Taken from the stop action's logits before the decision (`eval.stop_margin`; not in
    /// the paper; 0 by default): the agent stops only where stop wins by this margin.
    pub stop_margin: f32,
}

/// What one decision does with the goal-aware heatmap: the one form of the GAH switch that
/// Algorithm 1 reads. [`GahUse`] (when training runs it) and `eval --gah` resolve to it; the
/// fusion weight δ is always `model.gah.delta`. Candidates given from outside (oracle
/// waypoints) skip stage 1 whatever the mode: there is no predictor heatmap to fuse with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum GahMode {
    /// Stage 1 skipped: the predictor's candidates as they are (`ŵ = w`).
    #[default]
    Off,
    /// Stage 1, then `Ĥ = δ·H + P` and the second pass on its waypoints (Algorithm 1).
    Fused,
    /// As `Fused` with the GAH's values shuffled over its cells by this seed before fusion: a
    /// noise map of the same magnitude (the GAH analysis' control).
    Noise(u64),
    /// As `Fused`, then the top waypoint of `Ĥ` is chosen instead of the policy (analysis).
    Only,
}

/// Where the GAH is used (SPEC §3 config switches).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum GahUse {
    /// Never: one ST-Booster pass on the predictor's candidates.
    Off,
    /// At evaluation only (the paper's best).
    #[default]
    EvalOnly,
    /// Also during fine-tuning.
    AlsoFinetune,
}

/// One panorama, encoded (the encoders run outside: they are frozen, or trained separately).
#[derive(Debug, Clone)]
pub struct Observation {
    pub pose: Pose,
    /// Global RGB feature per view `[12, Dg]`.
    pub rgb_global: Tensor,
    /// Patch RGB features `[12, P, P, Dp]`, row-major.
    pub rgb_patches: Vec<f32>,
    /// `P`.
    pub patch_grid: usize,
    /// Depth feature per view `[12, Dd]`.
    pub depth: Tensor,
    /// Depth average-pooled to the patch grid `[12, P, P]`, metres.
    pub pooled_depth: Vec<f32>,
    /// The room channel's view probabilities (`12 × semantic::KINDS`) when they were computed
    /// before training's feature dropout ([`StBooster::with_room_probs`]); `None`: from
    /// `rgb_global` at the update.
    pub rooms: Option<Vec<f32>>,
}

/// The instruction, encoded: `[1, L, text_dim]` and its 0/1 mask `[1, L]`.
#[derive(Debug, Clone)]
pub struct EncodedText {
    pub tokens: Tensor,
    pub mask: Tensor,
    /// The rooms the instruction names (the room channel, [`semantic`]).
    pub rooms: Vec<RoomMention>,
}

/// An episode's memory: the maps of Algorithm 1.
#[derive(Debug, Clone)]
pub struct Memory {
    pub topo: TopoMap,
    pub grid: GridMap,
    /// Decisions taken so far.
    pub step: usize,
    /// Cell2Node's `n'` of each visited node, kept from the step it was made.
    pub cell_features: HashMap<NodeId, Vec<f32>>,
    /// The instructions' tokens after the trainable text layers, computed at the episode's
    /// first pass under each instruction ([`StBooster::encode_text`]) and read by every later
    /// pass of the episode, as DUET and ETPNav encode the instruction once per episode.
    text: TextCache,
}

/// [`Memory`]'s encoded instructions, by the identity of the [`EncodedText`]'s token tensor
/// (its clones share it; a tensor's id is never reused). An episode's weights do not change
/// before its last pass (training steps the optimiser after whole episodes), so an entry stays
/// the value the pass would compute, and in training one graph node that every decision's loss
/// reaches.
#[derive(Debug, Clone, Default)]
struct TextCache(Vec<(candle_core::TensorId, InstructionEncoding)>);

/// An instruction as every pass reads it: its tokens after the trainable text layers
/// ([`StBooster::encode_text`]), their additive mask, and their keys and values in each of
/// TCMT's and GCMT's cross-attention layers.
#[derive(Debug, Clone)]
pub struct InstructionEncoding {
    pub tokens: Tensor,
    pub mask: Tensor,
    pub keys: TextKeys,
}

/// What a decision chose.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Choice {
    Stop,
    /// Go to ghost `node` at `position` (habitat frame).
    Ghost {
        node: NodeId,
        position: [f64; 3],
    },
}

/// One decision, with what the records and pictures need.
#[derive(Debug, Clone)]
pub struct Decision {
    pub step: usize,
    /// The visited node the agent stood on.
    pub node: NodeId,
    /// The predictor's candidates `w` (before GAH fusion).
    pub candidates: Vec<Candidate>,
    /// The candidates `ŵ` after fusion (equal to `w` with the GAH off).
    pub fused_candidates: Vec<Candidate>,
    pub choice: Choice,
    /// The gate γ.
    pub gamma: f32,
    /// Probability of stopping under the fused logits.
    pub stop_prob: f32,
    /// The predicted GAH `[55 · 55]` of stage 1, when it ran.
    pub gah: Option<Vec<f32>>,
    /// The room channel's probabilities for the node the agent stands on (the mean of its 12
    /// views', [`semantic::KINDS`] values in `RoomKind::ALL` order), with `model.semantic_rooms`.
    pub room_here: Option<Vec<f32>>,
}

/// The ghosts one decision's candidates made or merged into (`current`, in the order they were
/// first reached, no repeats) and, for each, the candidates that reached it (indices into the
/// decision's candidate list). A candidate that lands on a visited node reaches no ghost, and
/// several candidates of one step may merge into one ghost, so a ghost's position in `nodes` is
/// not its candidate's index.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct CurrentGhosts {
    pub nodes: Vec<NodeId>,
    pub candidates: Vec<Vec<usize>>,
}

impl CurrentGhosts {
    /// Records that candidate `k` reached ghost `id`.
    fn push(&mut self, id: NodeId, k: usize) {
        match self.nodes.iter().position(|&n| n == id) {
            Some(i) => self.candidates[i].push(k),
            None => {
                self.nodes.push(id);
                self.candidates.push(vec![k]);
            }
        }
    }

    /// The candidates that reached ghost `id` this step (empty for any other node).
    pub fn candidates_of(&self, id: NodeId) -> &[usize] {
        self.nodes
            .iter()
            .position(|&n| n == id)
            .map_or(&[], |i| self.candidates[i].as_slice())
    }
}

/// The tensors of one ST-Booster pass, kept for losses.
#[derive(Debug, Clone)]
pub struct PassOutput {
    pub mgaf: MgafOutputs,
    pub logits: ActionLogits,
    pub layout: ActionLayout,
    /// Node id of each token.
    pub tokens: Vec<NodeId>,
    /// The GAH predicted from this pass's grid, `[1, 55, 55]`.
    pub gah: Tensor,
}

/// The inputs of one pass ([`StBooster::pass_inputs`]): [`MgafInputs`] without the text, owned,
/// and the action layout.
#[derive(Debug, Clone)]
pub struct PassInputs {
    pub nodes: Tensor,
    pub sources: Vec<CellSource>,
    pub steps: Vec<u32>,
    pub positions: Tensor,
    pub distances: Tensor,
    pub cells: Tensor,
    pub nonempty: Vec<bool>,
    pub cell_positions: Tensor,
    pub nav: Vec<u32>,
    pub node_to_cell: Tensor,
    pub layout: ActionLayout,
    /// The graph's tokens in order (stop, visited, ghosts).
    pub tokens: Vec<NodeId>,
    /// The room channel's probabilities per token, `n × semantic::KINDS` row-major (stop:
    /// zeros); empty without `model.semantic_rooms`.
    pub room_probs: Vec<f32>,
}

/// One item of [`StBooster::pass_batch`]: a pass's inputs, its instruction and that
/// instruction's encoding.
#[derive(Debug, Clone)]
pub struct PassItem<'a> {
    pub inp: PassInputs,
    pub text: &'a EncodedText,
    pub encoded: &'a InstructionEncoding,
}

/// `model.stop_room`: the stop token's room probabilities (`probs`, `s` per token in `tokens`'
/// order) become those of `cur`, the node the agent stands on; nothing changes when either
/// token is missing.
fn stop_reads_the_room(tokens: &[NodeId], cur: NodeId, probs: &mut [f32], s: usize) {
    let at = |id: NodeId| tokens.iter().position(|&t| t == id);
    if let (Some(stop), Some(here)) = (at(STOP), at(cur)) {
        if probs.len() >= tokens.len() * s {
            let src: Vec<f32> = probs[here * s..(here + 1) * s].to_vec();
            probs[stop * s..(stop + 1) * s].copy_from_slice(&src);
        }
    }
}

/// The ST-Booster network.
#[derive(Debug, Clone)]
pub struct StBooster {
    pub pano: PanoEncoder,
    pub waypoint: WaypointPredictor,
    grid_in: LinearLn,
    text_proj: Option<Linear>,
    /// `model.text_layers` trainable layers over the text encoder's tokens.
    text_layers: Vec<BertLayer>,
    /// The room channel's view head (`model.semantic_rooms`).
    pub semantic_room: Option<RoomHead>,
    pub mgaf: Mgaf,
    pub hffn: Hffn,
    pub policy: Policy,
    gah_grid: GahGrid,
    dropout: Dropout,
    cfg: ModelConfig,
}

impl StBooster {
    pub fn new(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        if cfg.waypoint.input_dim != cfg.depth_dim {
            candle_core::bail!(
                "model.waypoint.input_dim = {} must equal model.depth_dim = {}",
                cfg.waypoint.input_dim,
                cfg.depth_dim
            );
        }
        let h = cfg.hidden;
        if !(0.0..1.0).contains(&cfg.dropout) {
            candle_core::bail!("model.dropout = {} must be in [0, 1)", cfg.dropout);
        }
        let dropout = Dropout::new(cfg.dropout);
        Ok(StBooster {
            pano: PanoEncoder::new(vb.pp("pano"), cfg, &dropout)?,
            waypoint: WaypointPredictor::new(vb.pp("waypoint"), &cfg.waypoint, &dropout)?,
            grid_in: LinearLn::new(vb.pp("grid_in"), cfg.rgb_patch_dim, h, cfg.layer_norm_eps)?,
            text_proj: if cfg.text_dim != h {
                Some(linear(cfg.text_dim, h, vb.pp("text_proj"))?)
            } else {
                None
            },
            text_layers: (0..cfg.text_layers)
                .map(|i| {
                    BertLayer::new(
                        vb.pp("text_layers").pp(i),
                        h,
                        cfg.heads,
                        cfg.ffn,
                        cfg.layer_norm_eps,
                        &dropout,
                    )
                })
                .collect::<Result<_>>()?,
            semantic_room: if cfg.semantic_rooms {
                Some(RoomHead::new(vb.pp("semantic_room"), cfg.rgb_global_dim)?)
            } else {
                None
            },
            mgaf: Mgaf::new(vb.pp("mgaf"), cfg, &dropout)?,
            hffn: Hffn::new(vb.pp("hffn"), h, &cfg.grid, &cfg.gah)?,
            policy: Policy::new(vb.pp("policy"), cfg)?,
            gah_grid: GahGrid::new(&cfg.grid, &cfg.gah),
            dropout,
            cfg: cfg.clone(),
        })
    }

    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    /// The dropout switch of every transformer layer of the network (`model.dropout`): off
    /// unless a training pass holds [`Dropout::train`]'s guard.
    pub fn dropout(&self) -> &Dropout {
        &self.dropout
    }

    /// A fresh episode memory.
    pub fn memory(&self) -> Memory {
        Memory {
            topo: TopoMap::new(self.cfg.hidden + self.room_kinds()),
            grid: GridMap::new(self.cfg.grid.clone(), self.cfg.rgb_patch_dim),
            step: 0,
            cell_features: HashMap::new(),
            text: TextCache::default(),
        }
    }

    /// The room channel's width in the map's node features: [`semantic::KINDS`] with
    /// `model.semantic_rooms`, else 0.
    fn room_kinds(&self) -> usize {
        if self.semantic_room.is_some() {
            semantic::KINDS
        } else {
            0
        }
    }

    /// `obs` with the room channel's view probabilities computed from its features as they
    /// are, so that training's feature dropout afterwards leaves them as evaluation sees them
    /// (the head names rooms from the undropped features, as a detector reads the image); `obs`
    /// unchanged without the channel.
    pub fn with_room_probs(&self, mut obs: Observation) -> Result<Observation> {
        if let Some(head) = &self.semantic_room {
            obs.rooms = Some(head.probs(&obs.rgb_global)?);
        }
        Ok(obs)
    }

    /// Stage 0 of a decision: view embeddings `[12, h]` and the predictor's heatmap `P` (1440).
    pub fn perceive(&self, obs: &Observation) -> Result<(Tensor, Tensor)> {
        let views = self
            .pano
            .forward(&obs.rgb_global.unsqueeze(0)?, &obs.depth.unsqueeze(0)?)?
            .squeeze(0)?;
        let logits = self.waypoint.forward(&obs.depth.unsqueeze(0)?)?;
        let p = heatmap_probs(&logits)?.flatten_all()?;
        Ok((views, p))
    }

    /// `Update(G, M, w)`: a visited node at the agent, candidates as ghosts, the panorama into the
    /// grid. Returns the current node and the ghosts the candidates made or merged into, each
    /// with the candidates that reached it.
    pub fn update(
        &self,
        topo: &mut TopoMap,
        grid: &mut GridMap,
        obs: &Observation,
        views: &[f32],
        candidates: &[Candidate],
        step: usize,
    ) -> Result<(NodeId, CurrentGhosts)> {
        let h = self.cfg.hidden;
        // the room channel's probabilities ride in the node features after the embedding
        let (s, probs) = match &self.semantic_room {
            Some(head) => (
                semantic::KINDS,
                match &obs.rooms {
                    Some(p) => p.clone(),
                    None => head.probs(&obs.rgb_global)?,
                },
            ),
            None => (0, vec![]),
        };
        let mut mean = vec![0f32; h + s];
        for v in 0..12 {
            let row = views[v * h..(v + 1) * h]
                .iter()
                .chain(&probs[v * s..(v + 1) * s]);
            for (m, x) in mean.iter_mut().zip(row) {
                *m += x / 12.0;
            }
        }
        let cur = topo.add_visited(obs.pose.position, step, mean)?;
        let mut current = CurrentGhosts::default();
        let mut feat = Vec::with_capacity(h + s);
        for (k, c) in candidates.iter().enumerate() {
            let (fwd, left) = c.ego();
            let pos = ego_to_world(obs.pose.position, obs.pose.heading, fwd, left);
            let view = view_of_angle(c.angle_rad);
            feat.clear();
            feat.extend_from_slice(&views[view * h..(view + 1) * h]);
            feat.extend_from_slice(&probs[view * s..(view + 1) * s]);
            let id = topo.add_candidate(cur, pos, &feat)?;
            if topo.node(id).is_some_and(|n| n.kind == NodeKind::Ghost) {
                current.push(id, k);
            }
        }
        grid.update(
            &obs.pose,
            &obs.rgb_patches,
            &obs.pooled_depth,
            obs.patch_grid,
            step,
        )?;
        Ok((cur, current))
    }

    /// The instruction's tokens at `hidden` (projected when the text encoder's size differs) and
    /// their additive mask.
    pub fn encode_text(&self, text: &EncodedText) -> Result<(Tensor, Tensor)> {
        let mut t = match &self.text_proj {
            Some(p) => p.forward(&text.tokens)?,
            None => text.tokens.clone(),
        };
        let mask = additive_mask(&text.mask)?;
        for layer in &self.text_layers {
            t = layer.forward(&t, Some(&mask))?;
        }
        Ok((t, mask))
    }

    /// `text` as a pass reads it ([`InstructionEncoding`]).
    pub fn encode_instruction(&self, text: &EncodedText) -> Result<InstructionEncoding> {
        let (tokens, mask) = self.encode_text(text)?;
        let keys = self.mgaf.text_keys(&tokens)?;
        Ok(InstructionEncoding { tokens, mask, keys })
    }

    /// `text` as a pass reads it, from `mem` when an earlier pass of the episode encoded it,
    /// else encoded now and kept there.
    pub fn episode_text(
        &self,
        mem: &mut Memory,
        text: &EncodedText,
    ) -> Result<InstructionEncoding> {
        let id = text.tokens.id();
        if let Some((_, e)) = mem.text.0.iter().find(|(i, _)| *i == id) {
            return Ok(e.clone());
        }
        let e = self.encode_instruction(text)?;
        mem.text.0.push((id, e.clone()));
        Ok(e)
    }

    /// One ST-Booster call on the inputs [`StBooster::pass_inputs`] built from the maps, the
    /// instruction encoded for this pass alone.
    pub fn pass(&self, inp: PassInputs, text: &EncodedText) -> Result<PassOutput> {
        let encoded = self.encode_instruction(text)?;
        self.pass_encoded(inp, text, &encoded)
    }

    /// [`StBooster::pass`] on `text` already encoded (`encoded`: [`StBooster::encode_instruction`]'s
    /// or [`StBooster::episode_text`]'s).
    pub fn pass_encoded(
        &self,
        inp: PassInputs,
        text: &EncodedText,
        encoded: &InstructionEncoding,
    ) -> Result<PassOutput> {
        let mut outs = self.pass_batch(vec![PassItem { inp, text, encoded }])?;
        outs.pop()
            .ok_or_else(|| candle_core::Error::Msg("pass: a batch of one gave no output".into()))
    }

    /// One ST-Booster call on several items at once (agents' maps, each under its instruction):
    /// the graphs padded to the largest (their extra nodes masked out of TCMT's self-attention
    /// and given no Node2Cell weight), the instructions to the longest (masked), so that MGAF
    /// and the GAH head run as `B`-row products; the policy scores each item on its own tokens.
    /// Each output is the item's [`StBooster::pass_encoded`] up to the rounding of the larger
    /// products; a batch of one is that pass, bit for bit.
    pub fn pass_batch(&self, items: Vec<PassItem>) -> Result<Vec<PassOutput>> {
        let b = items.len();
        let Some(first) = items.first() else {
            return Ok(vec![]);
        };
        let dev = first.inp.nodes.device().clone();
        let n = items
            .iter()
            .map(|it| it.inp.tokens.len())
            .max()
            .unwrap_or(0);
        let l = items
            .iter()
            .map(|it| it.encoded.tokens.dim(1))
            .collect::<Result<Vec<_>>>()?;
        let l_max = l.iter().copied().max().unwrap_or(0);
        let c = self.cfg.grid.num_cells();
        let mut nodes = Vec::with_capacity(b);
        let mut positions = Vec::with_capacity(b);
        let mut distances = Vec::with_capacity(b);
        let mut cells = Vec::with_capacity(b);
        let mut node_to_cell = Vec::with_capacity(b);
        let mut texts = Vec::with_capacity(b);
        let mut text_masks = Vec::with_capacity(b);
        let mut semantic = Vec::with_capacity(b);
        let (mut steps, mut nav, mut node_mask) = (vec![], vec![], vec![]);
        for (it, &li) in items.iter().zip(&l) {
            let inp = &it.inp;
            let ni = inp.tokens.len();
            let pad = n - ni;
            if inp.steps.len() != ni || inp.nav.len() != c {
                candle_core::bail!(
                    "pass: an item of {ni} tokens has {} step ids and {} navigability types for {c} cells",
                    inp.steps.len(),
                    inp.nav.len()
                );
            }
            nodes.push(inp.nodes.pad_with_zeros(1, 0, pad)?);
            positions.push(inp.positions.pad_with_zeros(1, 0, pad)?);
            distances.push(
                inp.distances
                    .pad_with_zeros(1, 0, pad)?
                    .pad_with_zeros(2, 0, pad)?,
            );
            cells.push(inp.cells.clone());
            node_to_cell.push(inp.node_to_cell.pad_with_zeros(1, 0, pad)?.unsqueeze(0)?);
            steps.extend(inp.steps.iter().copied().chain(std::iter::repeat_n(0, pad)));
            nav.extend_from_slice(&inp.nav);
            node_mask.extend((0..n).map(|j| if j < ni { 0f32 } else { -1e4 }));
            texts.push(it.encoded.tokens.pad_with_zeros(1, 0, l_max - li)?);
            text_masks.push(if li < l_max {
                Tensor::cat(
                    &[
                        it.encoded.mask.clone(),
                        Tensor::full(-1e4f32, (1, 1, 1, l_max - li), &dev)?,
                    ],
                    3,
                )?
            } else {
                it.encoded.mask.clone()
            });
            if self.semantic_room.is_some() {
                let z: Vec<f32> = inp
                    .room_probs
                    .chunks(semantic::KINDS)
                    .flat_map(|p| semantic::node_features(p, &it.text.rooms))
                    .collect();
                semantic.push(
                    Tensor::from_vec(z, (1, ni, semantic::FEATURES), &dev)?
                        .pad_with_zeros(1, 0, pad)?,
                );
            }
        }
        let padded = items.iter().any(|it| it.inp.tokens.len() < n);
        let keys = TextKeys::batch(
            &items.iter().map(|it| &it.encoded.keys).collect::<Vec<_>>(),
            l_max,
        )?;
        let batch = self.mgaf.forward(&MgafInputs {
            semantic: if semantic.is_empty() {
                None
            } else {
                Some(Tensor::cat(&semantic, 0)?)
            },
            nodes: Tensor::cat(&nodes, 0)?,
            sources: items.iter().map(|it| it.inp.sources.as_slice()).collect(),
            steps,
            positions: Tensor::cat(&positions, 0)?,
            distances: Tensor::cat(&distances, 0)?,
            node_mask: if padded {
                Some(Tensor::from_vec(node_mask, (b, 1, 1, n), &dev)?)
            } else {
                None
            },
            cells: Tensor::cat(&cells, 0)?,
            nonempty: items.iter().map(|it| it.inp.nonempty.as_slice()).collect(),
            cell_positions: first.inp.cell_positions.clone(),
            nav,
            node_to_cell: Tensor::cat(&node_to_cell, 0)?,
            text: Tensor::cat(&texts, 0)?,
            text_mask: Some(Tensor::cat(&text_masks, 0)?),
            text_keys: Some(&keys),
        })?;
        let gah = self.hffn.forward(&batch.grid)?;
        items
            .into_iter()
            .enumerate()
            .map(|(i, it)| {
                let mgaf = batch.item(i, it.inp.tokens.len())?;
                let logits = self
                    .policy
                    .forward(&mgaf.graph, &mgaf.grid, &it.inp.layout)?;
                Ok(PassOutput {
                    mgaf,
                    logits,
                    layout: it.inp.layout,
                    tokens: it.inp.tokens,
                    gah: gah.narrow(0, i, 1)?,
                })
            })
            .collect()
    }

    /// What one pass reads, built from the maps `(topo, grid)` seen from `pose`; `live` are this
    /// step's view embeddings (`[12, h]`, with their graph) so that gradients reach the panorama
    /// encoder: each current ghost's through the views of the `candidates` that reached it
    /// (`current`, from [`StBooster::update`] on the same `candidates`). MGAF's inputs (node features with this step's
    /// live gradients, their cell sources, step ids, positions and distances, the grid's cells,
    /// Node2Cell's weights) and the action layout the policy scores.
    #[allow(clippy::too_many_arguments)] // the maps, the step's ids and the live features
    pub fn pass_inputs(
        &self,
        topo: &TopoMap,
        grid: &GridMap,
        memory_cells: &HashMap<NodeId, Vec<f32>>,
        cur: NodeId,
        current_ghosts: &CurrentGhosts,
        candidates: &[Candidate],
        pose: &Pose,
        live: &Tensor,
    ) -> Result<PassInputs> {
        let current = current_ghosts.nodes.as_slice();
        let dev = live.device();
        let h = self.cfg.hidden;
        let g = &self.cfg.grid;
        let n_cells = g.num_cells();
        let tokens = topo.token_order();
        let n = tokens.len();
        // node features: stored values; this step's nodes carry the live embeddings' gradient
        let s = self.room_kinds();
        let (stored, room_probs) = if s == 0 {
            (topo.token_features(), vec![])
        } else {
            let all = topo.token_features();
            let mut emb = Vec::with_capacity(n * h);
            let mut probs = Vec::with_capacity(n * s);
            for row in all.chunks(h + s) {
                emb.extend_from_slice(&row[..h]);
                probs.extend_from_slice(&row[h..]);
            }
            if self.cfg.stop_room {
                stop_reads_the_room(&tokens, cur, &mut probs, s);
            }
            (emb, probs)
        };
        let stored = Tensor::from_vec(stored, (n, h), dev)?;
        let mut rows = Vec::with_capacity(n);
        let live_mean = live.mean(0)?;
        for (i, &id) in tokens.iter().enumerate() {
            let row = stored.get(i)?;
            let node = topo.node(id);
            let row = if id == cur {
                (&row + (&live_mean - live_mean.detach())?)?
            } else if current.contains(&id) {
                // the stored value is the running mean over the ghost's k observations; each of
                // this step's candidates that reached it carries its view's gradient, share 1/k
                let merged = node.map_or(1, |n| n.positions.len().max(1)) as f64;
                let mut row = row;
                for &k in current_ghosts.candidates_of(id) {
                    let Some(c) = candidates.get(k) else {
                        continue;
                    };
                    let l = live.get(view_of_angle(c.angle_rad))?;
                    row = (&row + ((&l - l.detach())? / merged)?)?;
                }
                row
            } else {
                row
            };
            rows.push(row);
        }
        let nodes = Tensor::stack(&rows, 0)?.unsqueeze(0)?;
        let cell_of = |q: [f64; 3]| {
            let (fwd, left) = world_to_ego(pose.position, pose.heading, q);
            g.cell_of_ego(fwd, left).map(|(r, c)| r * g.cols + c)
        };
        let sources: Vec<CellSource> = tokens
            .iter()
            .map(|&id| match topo.node(id).map(|n| n.kind) {
                Some(NodeKind::Stop) | None => CellSource::Stop,
                Some(NodeKind::Visited) if id == cur => CellSource::CurrentVisited,
                Some(NodeKind::Visited) => CellSource::Stored(
                    memory_cells
                        .get(&id)
                        .cloned()
                        .unwrap_or_else(|| vec![0.0; h]),
                ),
                Some(NodeKind::Ghost) => {
                    CellSource::Ghost(topo.node(id).and_then(|n| cell_of(n.position)))
                }
            })
            .collect();
        let steps: Vec<u32> = topo
            .step_ids(self.cfg.step_ids.first())
            .into_iter()
            .map(|s| s as u32)
            .collect();
        let pos: Vec<f32> = topo
            .position_features(cur, pose)
            .into_iter()
            .flatten()
            .collect();
        let positions = Tensor::from_vec(pos, (1, n, 7), dev)?;
        let distances = Tensor::from_vec(topo.pair_distances(), (1, n, n), dev)?;
        let (cells, counts) = grid.cells(pose);
        let cells = Tensor::from_vec(cells, (n_cells, self.cfg.rgb_patch_dim), dev)?;
        let cells = self.grid_in.forward(&cells)?.unsqueeze(0)?;
        let nonempty: Vec<bool> = counts.iter().map(|&c| c > 0).collect();
        let cell_positions: Vec<f32> = g.cell_position_features().into_iter().flatten().collect();
        let cell_positions = Tensor::from_vec(cell_positions, (n_cells, 3), dev)?;
        let current_cells: Vec<(usize, usize)> = current
            .iter()
            .filter_map(|&id| {
                let t = tokens.iter().position(|&x| x == id)?;
                Some((t, cell_of(topo.node(id)?.position)?))
            })
            .collect();
        let mut nav = vec![0u32; n_cells];
        for &(_, c) in &current_cells {
            nav[c] = 1;
        }
        // Node2Cell: visited nodes within U_b, their discount matrices as columns
        let visited: Vec<(usize, [f64; 3])> = tokens
            .iter()
            .enumerate()
            .filter(|(_, &id)| topo.node(id).is_some_and(|n| n.kind == NodeKind::Visited))
            .filter_map(|(t, &id)| Some((t, topo.node(id)?.position)))
            .collect();
        let w = node_to_cell_weights(&visited, n, pose, g);
        let node_to_cell = Tensor::from_vec(w, (n_cells, n), dev)?;
        let centre = (g.rows / 2) * g.cols + g.cols / 2;
        let visited_cells: Vec<usize> = visited
            .iter()
            .filter(|(t, _)| tokens[*t] != cur)
            .filter_map(|(_, p)| cell_of(*p))
            .filter(|&c| c != centre)
            .collect();
        let kinds: Vec<TokenKind> = tokens
            .iter()
            .map(|&id| match topo.node(id).map(|n| n.kind) {
                Some(NodeKind::Visited) => TokenKind::Visited,
                Some(NodeKind::Ghost) => TokenKind::Ghost,
                _ => TokenKind::Stop,
            })
            .collect();
        let layout = ActionLayout {
            kinds,
            current: current_cells,
            visited_cells,
            centre_cell: centre,
        };
        Ok(PassInputs {
            nodes,
            sources,
            steps,
            positions,
            distances,
            cells,
            nonempty,
            cell_positions,
            nav,
            node_to_cell,
            layout,
            tokens,
            room_probs,
        })
    }

    /// The memory update of one decision on `candidates` without its pass: what
    /// [`StBooster::decide_with`] with those candidates given leaves in `mem`, bit for bit. The maps
    /// `G_t`, `M_t` and the `n'` a visited node keeps do not depend on the instruction, so a
    /// replay that needs only the last step's pass (MLM over the maps) skips the others.
    pub fn remember(
        &self,
        mem: &mut Memory,
        obs: &Observation,
        candidates: &[Candidate],
    ) -> Result<()> {
        let views = self
            .pano
            .forward(&obs.rgb_global.unsqueeze(0)?, &obs.depth.unsqueeze(0)?)?
            .squeeze(0)?;
        let views_v: Vec<f32> = views.flatten_all()?.to_vec1()?;
        let (cur, _) = self.update(
            &mut mem.topo,
            &mut mem.grid,
            obs,
            &views_v,
            candidates,
            mem.step,
        )?;
        // Cell2Node's n' of the node the agent stands on, as the pass computes it
        let (cells, counts) = mem.grid.cells(&obs.pose);
        let n_cells = self.cfg.grid.num_cells();
        let cells = Tensor::from_vec(cells, (n_cells, self.cfg.rgb_patch_dim), views.device())?;
        let cells = self.grid_in.forward(&cells)?;
        let nonempty: Vec<bool> = counts.iter().map(|&c| c > 0).collect();
        let (_, current) =
            self.mgaf
                .cell2node()
                .forward(&cells, &nonempty, &[CellSource::CurrentVisited])?;
        if let Some(c) = current {
            mem.cell_features.insert(cur, c.to_vec1()?);
        }
        mem.step += 1;
        Ok(())
    }

    /// The view embeddings of several observations at once, `[T, 12, h]` (the panorama
    /// encoder over a batch of `T` panoramas): each row is [`StBooster::perceive`]'s views of
    /// that observation up to the larger products' rounding, and the same for one.
    pub fn views_batch(&self, obs: &[Observation]) -> Result<Tensor> {
        if obs.is_empty() {
            candle_core::bail!("views: an empty batch of observations");
        }
        let rgb: Vec<&Tensor> = obs.iter().map(|o| &o.rgb_global).collect();
        let depth: Vec<&Tensor> = obs.iter().map(|o| &o.depth).collect();
        self.pano
            .forward(&Tensor::stack(&rgb, 0)?, &Tensor::stack(&depth, 0)?)
    }

    /// One decision's memory update on given candidates with the inputs of its pass, the pass
    /// itself left to the caller: with `views` those of [`StBooster::perceive`], `mem` after it
    /// is what [`StBooster::decide_with`] with those candidates given leaves, bit for bit (the
    /// current node's `n'` is Cell2Node's on the inputs, as the pass computes it), and the
    /// inputs are the ones that call's pass reads. A teacher-forced rollout prepares every step
    /// this way, its views from one [`StBooster::views_batch`], and runs their passes as one
    /// batch ([`StBooster::pass_batch`]): the maps never depend on the instruction or the passes.
    /// `views`: the observation's view embeddings `[12, h]` (a row of [`StBooster::views_batch`]).
    pub fn step_inputs(
        &self,
        mem: &mut Memory,
        obs: &Observation,
        views: &Tensor,
        candidates: &[Candidate],
    ) -> Result<PassInputs> {
        let views_v: Vec<f32> = views.flatten_all()?.to_vec1()?;
        let (cur, _, inp) = self.update_inputs(mem, obs, views, &views_v, candidates)?;
        let (_, current) = self.mgaf.cell2node().forward(
            &inp.cells.squeeze(0)?,
            &inp.nonempty,
            &[CellSource::CurrentVisited],
        )?;
        if let Some(c) = current {
            mem.cell_features.insert(cur, c.to_vec1()?);
        }
        mem.step += 1;
        Ok(inp)
    }

    /// One decision on given candidates (no GAH stage), its pass run once per instruction in
    /// `texts` on the same updated maps: the memory update does not depend on the instruction,
    /// so `texts[0]`'s pass and the memory after are those of [`StBooster::decide_with`] with
    /// `given` candidates. Instruction contrast compares the policy under two instructions.
    pub fn decide_each(
        &self,
        mem: &mut Memory,
        texts: &[&EncodedText],
        obs: &Observation,
        candidates: &[Candidate],
    ) -> Result<Vec<PassOutput>> {
        let (views, _) = self.perceive(obs)?;
        let views_v: Vec<f32> = views.flatten_all()?.to_vec1()?;
        let (_, _, outs) = self.update_and_pass(mem, texts, obs, &views, &views_v, candidates)?;
        Ok(outs)
    }

    /// `Update(G, M, w)` on `mem`'s maps with `candidates`, and the inputs of the pass on the
    /// updated maps: the current node, the candidates' node ids and the inputs.
    fn update_inputs(
        &self,
        mem: &mut Memory,
        obs: &Observation,
        views: &Tensor,
        views_v: &[f32],
        candidates: &[Candidate],
    ) -> Result<(NodeId, CurrentGhosts, PassInputs)> {
        let (cur, cands) = self.update(
            &mut mem.topo,
            &mut mem.grid,
            obs,
            views_v,
            candidates,
            mem.step,
        )?;
        let inp = self.pass_inputs(
            &mem.topo,
            &mem.grid,
            &mem.cell_features,
            cur,
            &cands,
            candidates,
            &obs.pose,
            views,
        )?;
        Ok((cur, cands, inp))
    }

    /// A decision's memory update with `candidates`, then the pass under each of `texts` on the
    /// updated maps; the current node's `n'` (from the first pass) is stored and the step
    /// counted. Returns the current node, the candidates' node ids and the passes.
    fn update_and_pass(
        &self,
        mem: &mut Memory,
        texts: &[&EncodedText],
        obs: &Observation,
        views: &Tensor,
        views_v: &[f32],
        candidates: &[Candidate],
    ) -> Result<(NodeId, CurrentGhosts, Vec<PassOutput>)> {
        // the maps' inputs once, every instruction's pass on them, as one batch
        let (cur, cands, inp) = self.update_inputs(mem, obs, views, views_v, candidates)?;
        let encoded = texts
            .iter()
            .map(|text| self.episode_text(mem, text))
            .collect::<Result<Vec<_>>>()?;
        let outs = self.pass_batch(
            texts
                .iter()
                .zip(&encoded)
                .map(|(&text, encoded)| PassItem {
                    inp: inp.clone(),
                    text,
                    encoded,
                })
                .collect(),
        )?;
        if let Some(c) = outs
            .first()
            .and_then(|o| o.mgaf.current_cell_feature.as_ref())
        {
            mem.cell_features.insert(cur, c.to_vec1()?);
        }
        mem.step += 1;
        Ok((cur, cands, outs))
    }

    /// Algorithm 1 for one decision, the GAH used as `gah` says.
    pub fn decide(
        &self,
        mem: &mut Memory,
        text: &EncodedText,
        obs: &Observation,
        gah: GahMode,
    ) -> Result<(Decision, PassOutput)> {
        self.decide_with(
            mem,
            text,
            obs,
            DecideOptions {
                gah,
                ..Default::default()
            },
        )
    }

    /// [`StBooster::decide`] with [`DecideOptions`]: candidates given from outside (oracle
    /// waypoints: the viewpoint graph's neighbours) instead of the predictor's — the GAH stage
    /// is then skipped, since there is no predictor heatmap to fuse with — and a perturbation of
    /// the final candidates.
    pub fn decide_with(
        &self,
        mem: &mut Memory,
        text: &EncodedText,
        obs: &Observation,
        opts: DecideOptions,
    ) -> Result<(Decision, PassOutput)> {
        let DecideOptions {
            gah,
            given,
            perturb,
            expert,
            stop_margin,
        } = opts;
        let (views, p) = self.perceive(obs)?;
        let views_v: Vec<f32> = views.flatten_all()?.to_vec1()?;
        let p_v: Vec<f32> = p.to_vec1()?;
        let w = match given {
            Some(c) => c.to_vec(),
            None => nms(&p_v, &self.cfg.waypoint)?,
        };
        let gah = if given.is_some() { GahMode::Off } else { gah };
        let step = mem.step;
        let (fused, gah_map) = if gah != GahMode::Off {
            let (mut t1, mut g1) = (mem.topo.clone(), mem.grid.clone());
            let (cur1, cands1) = self.update(&mut t1, &mut g1, obs, &views_v, &w, step)?;
            let encoded = self.episode_text(mem, text)?;
            let s1 = self.pass_encoded(
                self.pass_inputs(
                    &t1,
                    &g1,
                    &mem.cell_features,
                    cur1,
                    &cands1,
                    &w,
                    &obs.pose,
                    &views,
                )?,
                text,
                &encoded,
            )?;
            let mut h: Vec<f32> = s1.gah.flatten_all()?.to_vec1()?;
            if let GahMode::Noise(seed) = gah {
                use rand::seq::SliceRandom;
                use rand::SeedableRng;
                h.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(seed));
            }
            let polar = polar_resample(&h, &self.gah_grid, &self.cfg.waypoint)?;
            let hat = fuse(&polar, &p_v, self.cfg.gah.delta)?;
            (nms(&hat, &self.cfg.waypoint)?, Some(h))
        } else {
            (w.clone(), None)
        };
        // the robustness study's waypoint disturbance acts on the candidates that enter the map
        let mut fused = fused;
        if let Some(f) = perturb {
            f(&mut fused);
        }
        let (cur, cands, mut outs) =
            self.update_and_pass(mem, &[text], obs, &views, &views_v, &fused)?;
        let out = outs.remove(0);
        let chosen = if gah == GahMode::Only {
            cands
                .nodes
                .first()
                .map(|&id| out.tokens.iter().position(|&t| t == id).unwrap_or(0))
                .unwrap_or(0)
        } else {
            // a model trained with one expert acts by the fused logits it was trained on
            // (γ fixed: they are that expert's), unless another expert is asked for
            let expert = match (self.cfg.ablation.expert, expert) {
                (TrainedExpert::Hybrid, e) | (_, e @ (Expert::Graph | Expert::Grid)) => e,
                _ => Expert::Fused,
            };
            super::policy::decide_with_margin(&out.logits, &out.layout, expert, stop_margin)?
        };
        let choice = match out.tokens[chosen] {
            STOP => Choice::Stop,
            id => Choice::Ghost {
                node: id,
                position: mem.topo.node(id).map_or(obs.pose.position, |n| n.position),
            },
        };
        let stop_prob = softmax(&out.logits.fused, D::Minus1)?
            .get(0)?
            .to_scalar::<f32>()?;
        let gamma = out.logits.gamma.get(0)?.to_scalar::<f32>()?;
        // the node's feature is its views' mean with the room probabilities' mean at its end
        let room_here = self.semantic_room.as_ref().and_then(|_| {
            let f = &mem.topo.node(cur)?.feature;
            f.get(f.len().checked_sub(semantic::KINDS)?..)
                .map(<[f32]>::to_vec)
        });
        Ok((
            Decision {
                step,
                node: cur,
                candidates: w,
                fused_candidates: fused,
                choice,
                gamma,
                stop_prob,
                gah: gah_map,
                room_here,
            },
            out,
        ))
    }
}

/// The panorama view facing an ego angle (radians, counter-clockwise).
pub fn view_of_angle(angle: f64) -> usize {
    ((angle.to_degrees() / 30.0).round() as i64).rem_euclid(12) as usize
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::gah::{gah_loss, gah_target};
    use crate::model::grid_map::avg_pool_depth;
    use crate::model::nn::log_softmax;
    use crate::model::waypoint::{waypoint_loss, waypoint_targets};
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    fn obs(x: f64, z: f64, heading: f64, seed: u64, cfg: &ModelConfig) -> Observation {
        let dev = Device::Cpu;
        let p = 4;
        // a room: every view sees a wall 2.5 m away (z-depth), a little noise per seed
        let (h, w) = (16, 16);
        let depth: Vec<f32> = (0..12 * h * w)
            .map(|i| 2.5 + ((i as u64 * 7 + seed) % 5) as f32 * 0.01)
            .collect();
        let pooled = avg_pool_depth(&depth, h, w, p).unwrap();
        let r = |n: usize, salt: u64| -> Vec<f32> {
            (0..n)
                .map(|i| (((i as u64 * 2654435761 + salt * 97 + seed) % 1000) as f32 / 500.0) - 1.0)
                .collect()
        };
        Observation {
            pose: Pose {
                position: [x, 0.0, z],
                heading,
            },
            rgb_global: Tensor::from_vec(
                r(12 * cfg.rgb_global_dim, 1),
                (12, cfg.rgb_global_dim),
                &dev,
            )
            .unwrap(),
            rgb_patches: r(12 * p * p * cfg.rgb_patch_dim, 2),
            patch_grid: p,
            depth: Tensor::from_vec(r(12 * cfg.depth_dim, 3), (12, cfg.depth_dim), &dev).unwrap(),
            pooled_depth: pooled,
            rooms: None,
        }
    }

    fn text(cfg: &ModelConfig) -> EncodedText {
        let dev = Device::Cpu;
        EncodedText {
            tokens: Tensor::randn(0f32, 1.0, (1, 5, cfg.text_dim), &dev).unwrap(),
            mask: Tensor::new(&[[1f32, 1., 1., 1., 0.]], &dev).unwrap(),
            rooms: vec![],
        }
    }

    #[test]
    fn two_decisions_with_the_gah_run_through_every_module() {
        let cfg = ModelConfig::tiny();
        let vm = VarMap::new();
        let net =
            StBooster::new(VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu), &cfg).unwrap();
        let mut mem = net.memory();
        let t = text(&cfg);
        let (d1, out1) = net
            .decide(&mut mem, &t, &obs(0.0, 0.0, 0.0, 1, &cfg), GahMode::Fused)
            .unwrap();
        assert_eq!(d1.step, 0);
        assert!(!d1.candidates.is_empty() && d1.candidates.len() <= 5);
        assert_eq!(d1.gah.as_ref().unwrap().len(), 55 * 55);
        assert!((0.0..=1.0).contains(&d1.gamma) && (0.0..=1.0).contains(&d1.stop_prob));
        assert_eq!(d1.room_here, None, "no room channel, no room probabilities");
        let n = out1.tokens.len();
        assert_eq!(out1.logits.fused.dims(), &[n]);
        assert_eq!(out1.mgaf.grid.dims(), &[1, 121, cfg.hidden]);
        assert_eq!(out1.gah.dims(), &[1, 55, 55]);
        // only the stop node and ghosts are choosable
        if let Choice::Ghost { node, .. } = d1.choice {
            assert_eq!(mem.topo.node(node).unwrap().kind, NodeKind::Ghost);
        }
        let (d2, _) = net
            .decide(&mut mem, &t, &obs(0.0, -1.5, 0.3, 2, &cfg), GahMode::Fused)
            .unwrap();
        assert_eq!(d2.step, 1);
        assert_eq!(mem.topo.visited().len(), 2);
        assert!(mem.cell_features.len() == 2);
        // δ = 0 reproduces the predictor's candidates
        let mut c0 = cfg.clone();
        c0.gah.delta = 0.0;
        let net0 =
            StBooster::new(VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu), &c0).unwrap();
        let mut m0 = net0.memory();
        let (d, _) = net0
            .decide(&mut m0, &t, &obs(0.0, 0.0, 0.0, 1, &c0), GahMode::Fused)
            .unwrap();
        assert_eq!(d.candidates, d.fused_candidates);
    }

    /// The trained ablation's switches: a fixed gate makes the fused logits one expert's, and
    /// without MGAF no gradient reaches GF or MF (the maps are not fused).
    #[test]
    fn the_ablation_switches_fix_the_gate_and_cut_the_fusion() {
        use crate::model::policy::TrainedExpert;
        let run = |expert: TrainedExpert, mgaf: bool| {
            let mut cfg = ModelConfig::tiny();
            cfg.ablation = crate::model::Ablation { expert, mgaf };
            let vm = VarMap::new();
            let vb = crate::model::init::seeded_builder(&vm, 3, DType::F32, &Device::Cpu);
            let net = StBooster::new(vb, &cfg).unwrap();
            let mut mem = net.memory();
            let t = text(&cfg);
            net.decide(&mut mem, &t, &obs(0.0, 0.0, 0.0, 1, &cfg), GahMode::Off)
                .unwrap();
            let (d, out) = net
                .decide(&mut mem, &t, &obs(0.0, -1.0, 0.2, 2, &cfg), GahMode::Off)
                .unwrap();
            let grads = out.logits.fused.sum_all().unwrap().backward().unwrap();
            let reached = |part: &str| {
                vm.data()
                    .lock()
                    .unwrap()
                    .iter()
                    .filter(|(n, _)| n.contains(part))
                    .any(|(_, v)| grads.get(v.as_tensor()).is_some())
            };
            (d, out, reached("mgaf.gf."), reached("mgaf.mf."))
        };
        let (d, out, gf, mf) = run(TrainedExpert::Graph, true);
        assert_eq!(d.gamma, 1.0);
        assert_eq!(
            out.logits.fused.to_vec1::<f32>().unwrap(),
            out.logits.graph.to_vec1::<f32>().unwrap()
        );
        assert!(gf && mf, "with MGAF both fusions are trained");
        let (d, out, _, _) = run(TrainedExpert::Grid, true);
        assert_eq!(d.gamma, 0.0);
        let fused: Vec<f32> = out.logits.fused.to_vec1().unwrap();
        let grid: Vec<f32> = out.logits.grid.to_vec1().unwrap();
        assert_eq!(fused[0], grid[out.layout.centre_cell]);
        let (_, _, gf, mf) = run(TrainedExpert::Hybrid, false);
        assert!(!gf && !mf, "without MGAF neither GF nor MF takes part");
    }

    /// The room channel: the named rooms change the pass (another instruction's rooms give
    /// other logits, the same tokens otherwise), the head's probabilities ride in the map's node
    /// features, and no navigation gradient reaches the head (it learns from its labels only).
    #[test]
    fn the_room_channel_reads_the_named_rooms_and_keeps_the_head_out_of_the_policy_loss() {
        let mut cfg = ModelConfig::tiny();
        cfg.semantic_rooms = true;
        let vm = VarMap::new();
        let vb = crate::model::init::seeded_builder(&vm, 5, DType::F32, &Device::Cpu);
        let net = StBooster::new(vb, &cfg).unwrap();
        let base = text(&cfg);
        let with = |words: &str| EncodedText {
            rooms: semantic::room_mentions(words),
            ..base.clone()
        };
        let (kitchen, bedroom) = (with("wait in the kitchen"), with("wait in the bedroom"));
        let mut mem = net.memory();
        let o = obs(0.0, 0.0, 0.0, 1, &cfg);
        let outs = net
            .decide_each(&mut mem, &[&kitchen, &bedroom, &kitchen], &o, &[])
            .unwrap();
        let logits = |i: usize| outs[i].logits.fused.to_vec1::<f32>().unwrap();
        assert_eq!(logits(0), logits(2));
        assert_ne!(
            logits(0),
            logits(1),
            "the named room changes the decision's logits"
        );
        // the visited node keeps the mean of its views' probabilities after its embedding
        let cur = mem.topo.current().unwrap();
        let f = &mem.topo.node(cur).unwrap().feature;
        assert_eq!(f.len(), cfg.hidden + semantic::KINDS);
        let p: f32 = f[cfg.hidden..].iter().sum();
        assert!((p - 1.0).abs() < 1e-5, "probabilities sum to {p}");
        // a decision reports them for the node it stands on
        let mut m2 = net.memory();
        let (d, _) = net.decide(&mut m2, &kitchen, &o, GahMode::Off).unwrap();
        let here = &m2.topo.node(d.node).unwrap().feature[cfg.hidden..];
        assert_eq!(d.room_here.as_deref(), Some(here));
        // `model.stop_room`: the same weights, the stop token given the node's room features,
        // move the logits
        let mut m3 = net.memory();
        let (_, off) = net.decide(&mut m3, &kitchen, &o, GahMode::Off).unwrap();
        let stop_cfg = ModelConfig {
            stop_room: true,
            ..cfg.clone()
        };
        let vb = crate::model::init::seeded_builder(&vm, 5, DType::F32, &Device::Cpu);
        let with_stop = StBooster::new(vb, &stop_cfg).unwrap();
        let mut m4 = with_stop.memory();
        let (_, on) = with_stop
            .decide(&mut m4, &kitchen, &o, GahMode::Off)
            .unwrap();
        assert_eq!(off.tokens, on.tokens);
        assert_ne!(
            off.logits.fused.to_vec1::<f32>().unwrap(),
            on.logits.fused.to_vec1::<f32>().unwrap(),
            "the stop token's room features reach the logits"
        );
        let grads = outs[0].logits.fused.sum_all().unwrap().backward().unwrap();
        let data = vm.data().lock().unwrap();
        let reached = |part: &str| {
            data.iter()
                .filter(|(n, _)| n.starts_with(part))
                .any(|(_, v)| grads.get(v.as_tensor()).is_some())
        };
        assert!(reached("mgaf.node_embedding.semantic."));
        assert!(
            !reached("semantic_room."),
            "the policy's loss must not train the head"
        );
    }

    /// `model.stop_room`'s copy: the stop row takes the current node's row, the others stay.
    #[test]
    fn the_stop_token_reads_the_room_of_the_node_it_stands_on() {
        let tokens = [STOP, 4, 7];
        let mut p = vec![0.0, 0.0, 0.2, 0.8, 0.6, 0.4];
        stop_reads_the_room(&tokens, 7, &mut p, 2);
        assert_eq!(p, vec![0.6, 0.4, 0.2, 0.8, 0.6, 0.4]);
        // no such node, or rows missing: unchanged
        let mut q = vec![0.0, 0.0, 0.2, 0.8, 0.6, 0.4];
        stop_reads_the_room(&tokens, 9, &mut q, 2);
        stop_reads_the_room(&tokens, 7, &mut q[..4], 2);
        assert_eq!(q, vec![0.0, 0.0, 0.2, 0.8, 0.6, 0.4]);
        // the switch needs the room channel
        let c = ModelConfig {
            stop_room: true,
            ..ModelConfig::tiny()
        };
        let e = c.validate().unwrap_err();
        assert!(e.contains("`model.stop_room`"), "{e}");
        assert!(ModelConfig {
            semantic_rooms: true,
            ..c
        }
        .validate()
        .is_ok());
    }

    #[test]
    fn decisions_are_deterministic() {
        let cfg = ModelConfig::tiny();
        let run = || {
            let vm = VarMap::new();
            let net = StBooster::new(VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu), &cfg)
                .unwrap();
            // same weights: set every variable from a fixed pattern
            for (name, var) in vm.data().lock().unwrap().iter() {
                let n = var.elem_count();
                let salt = name.bytes().map(|b| b as u64).sum::<u64>();
                let v: Vec<f32> = (0..n)
                    .map(|i| (((i as u64 * 31 + salt) % 17) as f32 - 8.0) / 40.0)
                    .collect();
                var.set(&Tensor::from_vec(v, var.dims(), &Device::Cpu).unwrap())
                    .unwrap();
            }
            let t = EncodedText {
                tokens: Tensor::ones((1, 5, cfg.text_dim), DType::F32, &Device::Cpu).unwrap(),
                mask: Tensor::ones((1, 5), DType::F32, &Device::Cpu).unwrap(),
                rooms: vec![],
            };
            let mut mem = net.memory();
            let (d, out) = net
                .decide(&mut mem, &t, &obs(1.0, 2.0, 0.5, 3, &cfg), GahMode::Fused)
                .unwrap();
            (
                format!("{:?} {:?} {}", d.choice, d.fused_candidates, d.gamma),
                out.logits.fused.to_vec1::<f32>().unwrap(),
            )
        };
        assert_eq!(run(), run());
    }

    /// A candidate that adds no ghost (it lands on the visited node the agent stands on) does not
    /// shift the next candidates' view embeddings: each current ghost's gradient reaches the view
    /// of the candidate that made it, and a view no current ghost faces gets only the current
    /// node's share (the mean over the 12 views), as every other unused view does.
    #[test]
    fn a_skipped_candidate_leaves_each_ghost_its_own_view_gradient() {
        let cfg = ModelConfig::tiny();
        let vm = VarMap::new();
        let vb = crate::model::init::seeded_builder(&vm, 4, DType::F32, &Device::Cpu);
        let net = StBooster::new(vb, &cfg).unwrap();
        let o = obs(0.0, 0.0, 0.0, 1, &cfg);
        let (views, _) = net.perceive(&o).unwrap();
        let views_v: Vec<f32> = views.flatten_all().unwrap().to_vec1().unwrap();
        let live = candle_core::Var::from_tensor(&views.detach()).unwrap();
        let cand = |angle_bin: usize, distance_bin: usize| Candidate {
            angle_bin,
            distance_bin,
            angle_rad: cfg.waypoint.bin_angle_rad(angle_bin),
            distance_m: cfg.waypoint.bin_distance_m(distance_bin),
            score: 1.0,
        };
        // 90°, 0.25 m: on the current node (skipped); 180°, 2 m: a ghost
        let w = vec![cand(30, 0), cand(60, 7)];
        let (skipped, made) = (view_of_angle(w[0].angle_rad), view_of_angle(w[1].angle_rad));
        let unused = (0..12).find(|v| *v != skipped && *v != made).unwrap();
        let mut mem = net.memory();
        let (cur, cands) = net
            .update(&mut mem.topo, &mut mem.grid, &o, &views_v, &w, 0)
            .unwrap();
        assert_eq!(
            cands.nodes.len(),
            1,
            "one ghost: the first candidate lands on the visited node"
        );
        assert_eq!(cands.candidates, vec![vec![1]]);
        let t = text(&cfg);
        let out = net
            .pass(
                net.pass_inputs(
                    &mem.topo,
                    &mem.grid,
                    &mem.cell_features,
                    cur,
                    &cands,
                    &w,
                    &o.pose,
                    live.as_tensor(),
                )
                .unwrap(),
                &t,
            )
            .unwrap();
        let g = out.logits.fused.sum_all().unwrap().backward().unwrap();
        let g = g.get(live.as_tensor()).unwrap();
        let row = |v: usize| g.get(v).unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(
            row(skipped),
            row(unused),
            "the skipped candidate's view got a ghost's gradient"
        );
        assert_ne!(
            row(made),
            row(unused),
            "the ghost's own view got no gradient"
        );
        // two candidates of one step merging into one ghost (0° and 3°, 2 m: 0.1 m apart), then a
        // third one at 180°: the third ghost is reached by candidate 2, not 1
        let w = vec![cand(0, 7), cand(1, 7), cand(60, 7)];
        let mut mem = net.memory();
        let (cur, cands) = net
            .update(&mut mem.topo, &mut mem.grid, &o, &views_v, &w, 0)
            .unwrap();
        assert_eq!(cands.candidates, vec![vec![0, 1], vec![2]]);
        let out = net
            .pass(
                net.pass_inputs(
                    &mem.topo,
                    &mem.grid,
                    &mem.cell_features,
                    cur,
                    &cands,
                    &w,
                    &o.pose,
                    live.as_tensor(),
                )
                .unwrap(),
                &t,
            )
            .unwrap();
        let g = out.logits.fused.sum_all().unwrap().backward().unwrap();
        let g = g.get(live.as_tensor()).unwrap();
        let row = |v: usize| g.get(v).unwrap().to_vec1::<f32>().unwrap();
        let third = view_of_angle(w[2].angle_rad);
        let faced: Vec<usize> = w.iter().map(|c| view_of_angle(c.angle_rad)).collect();
        let unused = (0..12).find(|v| !faced.contains(v)).unwrap();
        assert_ne!(
            row(third),
            row(unused),
            "the third ghost's view got no gradient"
        );
    }

    /// BERT's init for every from-scratch transformer layer and embedding table: the linear maps
    /// of attention (Q/K/V, output) and of the FFN normal with σ 0.02 and zero biases, LayerNorm
    /// gain 1 and bias 0, the step and navigability embeddings σ 0.02 (candle's default is N(0, 1)).
    #[test]
    fn from_scratch_transformer_layers_and_embeddings_start_as_berts() {
        let mut cfg = ModelConfig::tiny();
        // big enough layers for a σ estimate to within a few per cent
        (cfg.hidden, cfg.ffn, cfg.text_dim) = (64, 128, 64);
        cfg.text_layers = 1;
        let vm = VarMap::new();
        let vb = crate::model::init::seeded_builder(&vm, 11, DType::F32, &Device::Cpu);
        StBooster::new(vb, &cfg).unwrap();
        let data = vm.data().lock().unwrap();
        assert!(data.contains_key("text_layers.0.attention.self.query.weight"));
        let transformer = |n: &str| {
            n.contains(".attention.")
                || n.contains(".cross_attention.")
                || n.contains(".output.")
                || n.contains(".intermediate.")
        };
        let mut checked = 0;
        for (name, var) in data.iter() {
            let v: Vec<f32> = var.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
            let std = (v.iter().map(|x| (*x as f64).powi(2)).sum::<f64>() / v.len() as f64).sqrt();
            let embedding = name.ends_with("step.weight") || name.ends_with("nav_type.weight");
            if name.contains("LayerNorm") && transformer(name) {
                let want = if name.ends_with("weight") { 1.0 } else { 0.0 };
                assert!(v.iter().all(|x| *x == want), "{name}");
            } else if transformer(name) && name.ends_with(".bias") {
                assert!(v.iter().all(|x| *x == 0.0), "{name}: a bias starts at 0");
            } else if (transformer(name) && name.ends_with(".weight")) || embedding {
                assert!((std - 0.02).abs() < 0.003, "{name}: σ = {std}");
            } else {
                continue;
            }
            checked += 1;
        }
        // per layer: Q, K, V, output and FFN up / down (weight and bias), 2 LayerNorms
        assert!(checked >= 16 * 6, "{checked} variables checked");
    }

    /// `model.text_layers`: the layers read the instruction's tokens under its mask (a padded
    /// token changes nothing) and change what the cross-modal layers see; 0 is the identity.
    #[test]
    fn an_episode_encodes_each_instruction_once_and_decides_as_if_every_pass_encoded_it() {
        let dev = Device::Cpu;
        let mut cfg = ModelConfig::tiny();
        cfg.text_layers = 1;
        let vm = VarMap::new();
        let net = StBooster::new(
            crate::model::init::seeded_builder(&vm, 3, DType::F32, &dev),
            &cfg,
        )
        .unwrap();
        let t = text(&cfg);
        let other = text(&cfg);
        let poses = [(0.0, 0.0, 0.0), (0.0, -1.5, 0.3), (0.4, -2.5, 0.6)];
        // each decision under `texts(k)`, the losses summed: the fused logits, the cache's
        // entries and the text layer's gradient
        let run = |texts: &dyn Fn(usize) -> EncodedText| {
            let mut mem = net.memory();
            let mut logits = vec![];
            let mut loss = Tensor::zeros((), DType::F32, &dev).unwrap();
            for (k, &(x, z, h)) in poses.iter().enumerate() {
                let (_, out) = net
                    .decide(
                        &mut mem,
                        &texts(k),
                        &obs(x, z, h, k as u64, &cfg),
                        GahMode::Fused,
                    )
                    .unwrap();
                logits.push(out.logits.fused.to_vec1::<f32>().unwrap());
                loss = (loss + out.logits.fused.sqr().unwrap().sum_all().unwrap()).unwrap();
            }
            let grads = loss.backward().unwrap();
            let data = vm.data().lock().unwrap();
            let w = data
                .iter()
                .filter(|(n, _)| n.starts_with("text_layers.0."))
                .map(|(n, v)| {
                    let g = grads.get(v.as_tensor()).expect(n);
                    (
                        n.clone(),
                        g.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                    )
                })
                .collect::<std::collections::BTreeMap<_, _>>();
            (logits, mem.text.0.len(), w)
        };
        // one instruction tensor for the episode: encoded at the first pass, then read
        let (cached, entries, g_cached) = run(&|_| t.clone());
        assert_eq!(entries, 1);
        // a copy per decision (a new tensor, so never found): every pass encodes afresh
        let (fresh, entries, g_fresh) = run(&|_| EncodedText {
            tokens: t.tokens.copy().unwrap(),
            ..t.clone()
        });
        assert_eq!(entries, 3, "each copy is its own entry");
        assert_eq!(cached, fresh, "the same logits, bit for bit");
        assert!(!g_cached.is_empty());
        for (n, a) in &g_cached {
            let b = &g_fresh[n];
            let scale = b.iter().fold(1e-6f32, |m, x| m.max(x.abs()));
            let w = worst(a, b);
            assert!(w <= 1e-5 * scale, "{n}: {w} against {scale}");
        }
        // another instruction in the same episode is its own entry, not the first's
        let mut mem = net.memory();
        let o = obs(0.0, 0.0, 0.0, 0, &cfg);
        let outs = net.decide_each(&mut mem, &[&t, &other], &o, &[]).unwrap();
        assert_eq!(mem.text.0.len(), 2);
        let mut solo = net.memory();
        let alone = net.decide_each(&mut solo, &[&other], &o, &[]).unwrap();
        // the two instructions' passes ran as one batch: the same up to the products' rounding
        let (a, b) = (
            outs[1].logits.fused.to_vec1::<f32>().unwrap(),
            alone[0].logits.fused.to_vec1::<f32>().unwrap(),
        );
        assert!(worst(&a, &b) <= 1e-5, "{a:?} vs {b:?}");
    }

    /// The tiny network from seeded weights, its variables and its config.
    fn tiny_net(seed: u64) -> (StBooster, VarMap, ModelConfig) {
        let cfg = ModelConfig::tiny();
        let vm = VarMap::new();
        let vb = crate::model::init::seeded_builder(&vm, seed, DType::F32, &Device::Cpu);
        (StBooster::new(vb, &cfg).unwrap(), vm, cfg)
    }

    /// The largest absolute difference of two equally long slices.
    fn worst(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs()))
    }

    /// `items` maps, each after its own number of decisions (graphs of different sizes), with
    /// instructions of different lengths: their passes one by one and as one batch.
    fn batch_items(
        net: &StBooster,
        cfg: &ModelConfig,
        items: usize,
    ) -> Vec<(PassInputs, EncodedText, InstructionEncoding)> {
        let dev = Device::Cpu;
        let poses = [
            (0.0, 0.0, 0.0),
            (0.0, -1.5, 0.3),
            (0.4, -2.5, 0.6),
            (1.0, -3.0, 1.2),
        ];
        (0..items)
            .map(|i| {
                let len = 3 + 2 * i;
                let mut mask = vec![1f32; len];
                mask[len - 1] = 0.0;
                let t = EncodedText {
                    tokens: Tensor::randn(0f32, 1.0, (1, len, cfg.text_dim), &dev).unwrap(),
                    mask: Tensor::from_vec(mask, (1, len), &dev).unwrap(),
                    rooms: vec![],
                };
                let mut mem = net.memory();
                for (k, &(x, z, h)) in poses.iter().take(i).enumerate() {
                    let o = obs(x, z, h, (10 * i + k) as u64, cfg);
                    net.decide(&mut mem, &t, &o, GahMode::Off).unwrap();
                }
                let (x, z, h) = poses[i];
                let o = obs(x + 0.2, z, h, 99 + i as u64, cfg);
                let (views, p) = net.perceive(&o).unwrap();
                let w = nms(&p.to_vec1::<f32>().unwrap(), &cfg.waypoint).unwrap();
                let inp = net.step_inputs(&mut mem, &o, &views, &w).unwrap();
                let e = net.encode_instruction(&t).unwrap();
                (inp, t, e)
            })
            .collect()
    }

    /// A rollout prepared step by step ([`StBooster::step_inputs`]) and its passes run later
    /// leaves the memory and gives the passes of deciding step by step, bit for bit; the views
    /// of a batch of panoramas are each panorama's.
    #[test]
    fn prepared_steps_are_the_decisions_memory_and_passes() {
        let (net, _, cfg) = tiny_net(11);
        let t = text(&cfg);
        let observed: Vec<Observation> = [(0.0, 0.0, 0.0), (0.0, -1.5, 0.3), (0.4, -2.5, 0.6)]
            .iter()
            .enumerate()
            .map(|(k, &(x, z, h))| obs(x, z, h, k as u64, &cfg))
            .collect();
        let cands = |k: usize| {
            vec![Candidate {
                angle_bin: 3 * k,
                distance_bin: 4,
                angle_rad: 0.3 * k as f64,
                distance_m: 1.5,
                score: 1.0,
            }]
        };
        let (mut a, mut b) = (net.memory(), net.memory());
        let mut stepwise = vec![];
        for (k, o) in observed.iter().enumerate() {
            let given = cands(k);
            let opts = DecideOptions {
                given: Some(&given),
                ..Default::default()
            };
            stepwise.push(net.decide_with(&mut a, &t, o, opts).unwrap().1);
            let (views, _) = net.perceive(o).unwrap();
            let inp = net.step_inputs(&mut b, o, &views, &given).unwrap();
            let e = net.episode_text(&mut b, &t).unwrap();
            let out = net.pass_encoded(inp, &t, &e).unwrap();
            let (x, y) = (&stepwise[k].logits.fused, &out.logits.fused);
            assert_eq!(x.to_vec1::<f32>().unwrap(), y.to_vec1::<f32>().unwrap());
            assert_eq!(a.step, b.step);
            assert_eq!(a.topo.token_order(), b.topo.token_order());
            let keys = |m: &Memory| {
                let mut v: Vec<_> = m
                    .cell_features
                    .iter()
                    .map(|(k, v)| (*k, v.clone()))
                    .collect();
                v.sort_by_key(|x| x.0);
                v
            };
            assert_eq!(keys(&a), keys(&b), "the n' each visited node keeps");
        }
        let batch = net.views_batch(&observed).unwrap();
        assert_eq!(batch.dims(), &[3, 12, cfg.hidden]);
        for (k, o) in observed.iter().enumerate() {
            let (one, _) = net.perceive(o).unwrap();
            let (x, y) = (
                one.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                batch
                    .get(k)
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap(),
            );
            let w = worst(&x, &y);
            assert!(w <= 1e-5, "panorama {k}: {w}");
        }
        assert!(net.views_batch(&[]).is_err());
    }

    /// A loss that reads every output of a pass: the fused logits, γ, both experts' scores,
    /// the graph, the grid and the GAH, each against fixed weights.
    fn pass_loss(out: &PassOutput) -> Tensor {
        let weigh = |t: &Tensor, salt: usize| {
            let n = t.elem_count();
            let w: Vec<f32> = (0..n)
                .map(|i| ((i * 37 + salt * 11) % 17) as f32 / 17.0 - 0.5)
                .collect();
            let w = Tensor::from_vec(w, t.shape(), t.device()).unwrap();
            (t * w).unwrap().sum_all().unwrap()
        };
        let l = &out.logits;
        [
            weigh(&l.fused, 1),
            weigh(&l.gamma, 2),
            weigh(&out.mgaf.graph, 3),
            weigh(&out.mgaf.grid, 4),
            weigh(&out.gah, 5),
        ]
        .into_iter()
        .reduce(|a, b| (a + b).unwrap())
        .unwrap()
    }

    /// Issue 17 item 6: a batch of B = 1..4 passes over graphs of different sizes and
    /// instructions of different lengths gives each item's own pass (outputs and every
    /// parameter's gradient to 1e-5 of the largest); a batch of one is the pass bit for bit.
    #[test]
    fn a_batched_pass_is_each_items_pass_in_values_and_gradients() {
        let (net, vm, cfg) = tiny_net(7);
        let all = batch_items(&net, &cfg, 4);
        let sizes: Vec<usize> = all.iter().map(|(i, _, _)| i.tokens.len()).collect();
        assert!(
            sizes.windows(2).any(|w| w[0] != w[1]),
            "the items' graphs differ in size: {sizes:?}"
        );
        let grads_of = |loss: Tensor| {
            let g = loss.backward().unwrap();
            let data = vm.data().lock().unwrap();
            data.iter()
                .filter_map(|(n, v)| {
                    let t = g.get(v.as_tensor())?;
                    Some((
                        n.clone(),
                        t.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                    ))
                })
                .collect::<std::collections::BTreeMap<_, _>>()
        };
        let flat = |o: &PassOutput| -> Vec<f32> {
            let l = &o.logits;
            [&l.fused, &l.gamma, &o.mgaf.graph, &o.mgaf.grid, &o.gah]
                .iter()
                .flat_map(|t| t.flatten_all().unwrap().to_vec1::<f32>().unwrap())
                .collect()
        };
        for b in 1..=4 {
            let items = &all[..b];
            let single: Vec<PassOutput> = items
                .iter()
                .map(|(i, t, e)| net.pass_encoded(i.clone(), t, e).unwrap())
                .collect();
            let batched = net
                .pass_batch(
                    items
                        .iter()
                        .map(|(inp, text, encoded)| PassItem {
                            inp: inp.clone(),
                            text,
                            encoded,
                        })
                        .collect(),
                )
                .unwrap();
            assert_eq!(batched.len(), b);
            for (k, (s, t)) in single.iter().zip(&batched).enumerate() {
                assert_eq!(s.tokens, t.tokens);
                assert_eq!(s.mgaf.graph.dims(), t.mgaf.graph.dims(), "item {k} of {b}");
                assert_eq!(s.gah.dims(), t.gah.dims());
                let (x, y) = (flat(s), flat(t));
                if b == 1 {
                    assert_eq!(x, y, "a batch of one is the pass itself");
                } else {
                    let w = worst(&x, &y);
                    assert!(w <= 1e-5, "item {k} of {b}: outputs differ by {w}");
                }
                assert_eq!(
                    s.mgaf
                        .current_cell_feature
                        .as_ref()
                        .map(|c| c.to_vec1::<f32>().unwrap()),
                    t.mgaf
                        .current_cell_feature
                        .as_ref()
                        .map(|c| c.to_vec1::<f32>().unwrap()),
                );
            }
            let sum = |outs: &[PassOutput]| {
                outs.iter()
                    .map(pass_loss)
                    .reduce(|a, c| (a + c).unwrap())
                    .unwrap()
            };
            let (g1, g2) = (grads_of(sum(&single)), grads_of(sum(&batched)));
            assert_eq!(
                g1.keys().collect::<Vec<_>>(),
                g2.keys().collect::<Vec<_>>(),
                "the same parameters get gradients"
            );
            assert!(g1.len() > 50, "{} parameters with a gradient", g1.len());
            for (n, a) in &g1 {
                let c = &g2[n];
                let scale = a.iter().fold(1e-3f32, |m, x| m.max(x.abs()));
                if b == 1 {
                    assert_eq!(a, c, "{n}: a batch of one has the pass's gradient");
                } else {
                    let w = worst(a, c);
                    assert!(w <= 1e-5 * scale, "B = {b}, {n}: {w} against {scale}");
                }
            }
        }
        assert!(net.pass_batch(vec![]).unwrap().is_empty());
    }

    #[test]
    fn text_layers_transform_the_tokens_under_the_mask() {
        let dev = Device::Cpu;
        let mut cfg = ModelConfig::tiny();
        let net = |cfg: &ModelConfig| {
            let vm = VarMap::new();
            let vb = crate::model::init::seeded_builder(&vm, 5, DType::F32, &dev);
            (StBooster::new(vb, cfg).unwrap(), vm)
        };

        let tokens = Tensor::randn(0f32, 1.0, (1, 4, cfg.text_dim), &dev).unwrap();
        let text = |tokens: &Tensor, mask: &[u32]| EncodedText {
            tokens: tokens.clone(),
            mask: Tensor::new(mask, &dev).unwrap().unsqueeze(0).unwrap(),
            rooms: vec![],
        };
        let (plain, _) = net(&cfg);
        let (t0, _) = plain.encode_text(&text(&tokens, &[1, 1, 1, 0])).unwrap();
        assert_eq!(
            t0.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            tokens.flatten_all().unwrap().to_vec1::<f32>().unwrap()
        );
        cfg.text_layers = 2;
        let (deep, vm) = net(&cfg);
        assert_eq!(
            vm.data()
                .lock()
                .unwrap()
                .keys()
                .filter(|n| n.starts_with("text_layers."))
                .count(),
            2 * 16
        );
        let (t1, _) = deep.encode_text(&text(&tokens, &[1, 1, 1, 0])).unwrap();
        assert_ne!(
            t1.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            t0.flatten_all().unwrap().to_vec1::<f32>().unwrap()
        );
        // the padded last token does not reach the others
        let other = Tensor::cat(
            &[
                tokens.narrow(1, 0, 3).unwrap(),
                Tensor::randn(0f32, 1.0, (1, 1, cfg.text_dim), &dev).unwrap(),
            ],
            1,
        )
        .unwrap();
        let (t2, _) = deep.encode_text(&text(&other, &[1, 1, 1, 0])).unwrap();
        let first3 = |t: &Tensor| {
            t.narrow(1, 0, 3)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        let (a, b) = (first3(&t1), first3(&t2));
        assert!(a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-5));
    }

    /// Dropout acts in training passes only: two identical short trainings (dropout 0.1, its
    /// masks seeded by the run's seed and iteration) end with bit-identical weights, which differ
    /// from those of the same training without dropout; outside a training pass the network's
    /// outputs are those of the same weights with dropout 0.
    #[test]
    fn dropout_acts_in_training_passes_only_and_two_trainings_are_bit_identical() {
        use crate::train::optim::LrSchedule;
        use crate::train::state::{select_vars, RunSpec, Trainer};
        let fixed_text = |cfg: &ModelConfig| {
            let v: Vec<f32> = (0..5 * cfg.text_dim)
                .map(|i| ((i * 37 % 11) as f32 - 5.0) / 5.0)
                .collect();
            EncodedText {
                tokens: Tensor::from_vec(v, (1, 5, cfg.text_dim), &Device::Cpu).unwrap(),
                mask: Tensor::ones((1, 5), DType::F32, &Device::Cpu).unwrap(),
                rooms: vec![],
            }
        };
        let far = |cfg: &ModelConfig| -> Vec<Candidate> {
            [(0usize, 7usize), (40, 9), (80, 5)]
                .iter()
                .map(|&(a, d)| Candidate {
                    angle_bin: a,
                    distance_bin: d,
                    angle_rad: cfg.waypoint.bin_angle_rad(a),
                    distance_m: cfg.waypoint.bin_distance_m(d),
                    score: 1.0,
                })
                .collect()
        };
        let fused = |net: &StBooster, cfg: &ModelConfig| -> Vec<f32> {
            let mut mem = net.memory();
            let w = far(cfg);
            let opts = DecideOptions {
                given: Some(&w),
                ..Default::default()
            };
            let o = obs(0.0, 0.0, 0.0, 1, cfg);
            let (_, out) = net
                .decide_with(&mut mem, &fixed_text(cfg), &o, opts)
                .unwrap();
            out.logits.fused.to_vec1().unwrap()
        };
        let train = |p: f64| {
            let mut cfg = ModelConfig::tiny();
            cfg.dropout = p;
            let vm = VarMap::new();
            let vb = crate::model::init::seeded_builder(&vm, 2, DType::F32, &Device::Cpu);
            let net = StBooster::new(vb, &cfg).unwrap();
            let dir = tempfile::tempdir().unwrap();
            let spec = RunSpec {
                stage: "test",
                dir: dir.path(),
                session: Default::default(),
                schedule: LrSchedule {
                    peak: 1e-2,
                    warmup: 0,
                    total: 3,
                    floor: 1.0,
                },
                clip: 5.0,
                weight_decay: 0.01,
                seed: 7,
                config_json: "{}",
            };
            let mut tr = Trainer::open(spec, &vm, select_vars(&vm, &[""], &[])).unwrap();
            while tr.iteration < 3 {
                let guard = net.dropout().train(tr.dropout_seed());
                assert!(net.dropout().is_training());
                let mut mem = net.memory();
                let w = far(&cfg);
                let opts = DecideOptions {
                    given: Some(&w),
                    ..Default::default()
                };
                let o = obs(0.0, 0.0, 0.0, 1, &cfg);
                let (_, out) = net
                    .decide_with(&mut mem, &fixed_text(&cfg), &o, opts)
                    .unwrap();
                let last = out.tokens.len() - 1;
                let loss = log_softmax(&out.logits.fused, D::Minus1)
                    .unwrap()
                    .get(last)
                    .unwrap()
                    .neg()
                    .unwrap();
                drop(guard);
                tr.step(&loss, "test").unwrap();
            }
            assert!(!net.dropout().is_training());
            // outside a training pass: the outputs of the same weights with dropout 0
            let mut c0 = cfg.clone();
            c0.dropout = 0.0;
            let net0 = StBooster::new(VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu), &c0)
                .unwrap();
            let eval = fused(&net, &cfg);
            assert_eq!(
                eval,
                fused(&net0, &c0),
                "dropout {p} acted outside training"
            );
            let guard = net.dropout().train(1);
            let in_training = fused(&net, &cfg);
            drop(guard);
            assert_eq!(
                in_training == eval,
                p == 0.0,
                "dropout {p} in a training pass"
            );
            let data = vm.data().lock().unwrap();
            let mut names: Vec<&String> = data.keys().collect();
            names.sort();
            let weights: Vec<f32> = names
                .iter()
                .flat_map(|n| {
                    data[*n]
                        .as_tensor()
                        .flatten_all()
                        .unwrap()
                        .to_vec1::<f32>()
                        .unwrap()
                })
                .collect();
            weights
        };
        let a = train(0.1);
        assert!(a == train(0.1), "two identical trainings differ");
        assert!(a != train(0.0), "dropout 0.1 trained as dropout 0 did");
    }

    /// Every trainable variable of the network receives a non-zero gradient from the training
    /// losses (HSAP on the fused logits, GAHP, the waypoint loss) over two steps.
    #[test]
    fn every_trainable_variable_receives_a_gradient() {
        let cfg = ModelConfig::tiny();
        let vm = VarMap::new();
        let net =
            StBooster::new(VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu), &cfg).unwrap();
        let mut mem = net.memory();
        let t = text(&cfg);
        // step 1 far away, with ghosts 2–3 m ahead, so that they are off the grid at step 2
        // (Cell2Node's "not on grid" vector) whatever the random weights predict
        let o1 = obs(0.0, 9.0, 0.0, 1, &cfg);
        let (v1, _) = net.perceive(&o1).unwrap();
        let v1: Vec<f32> = v1.flatten_all().unwrap().to_vec1().unwrap();
        let far: Vec<Candidate> = [(0usize, 11usize), (10, 7)]
            .iter()
            .map(|&(a, d)| Candidate {
                angle_bin: a,
                distance_bin: d,
                angle_rad: cfg.waypoint.bin_angle_rad(a),
                distance_m: cfg.waypoint.bin_distance_m(d),
                score: 1.0,
            })
            .collect();
        let (c1, _) = net
            .update(&mut mem.topo, &mut mem.grid, &o1, &v1, &far, 0)
            .unwrap();
        mem.cell_features.insert(c1, vec![0.5; cfg.hidden]);
        mem.step = 1;
        assert_eq!(mem.topo.ghosts().len(), 2);
        let o = obs(0.0, 0.0, 0.0, 2, &cfg);
        let (views, _) = net.perceive(&o).unwrap();
        let views_v: Vec<f32> = views.flatten_all().unwrap().to_vec1().unwrap();
        let logits = net
            .waypoint
            .forward(&o.depth.unsqueeze(0).unwrap())
            .unwrap();
        let p: Vec<f32> = heatmap_probs(&logits)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let w = nms(&p, &cfg.waypoint).unwrap();
        let (mut topo, mut grid) = (mem.topo.clone(), mem.grid.clone());
        let (cur, cands) = net
            .update(&mut topo, &mut grid, &o, &views_v, &w, 1)
            .unwrap();
        let out = net
            .pass(
                net.pass_inputs(
                    &topo,
                    &grid,
                    &mem.cell_features,
                    cur,
                    &cands,
                    &w,
                    &o.pose,
                    &views,
                )
                .unwrap(),
                &t,
            )
            .unwrap();
        // HSAP: cross-entropy toward the last ghost
        let target = out.tokens.len() - 1;
        let hsap = log_softmax(&out.logits.fused, D::Minus1)
            .unwrap()
            .get(target)
            .unwrap()
            .neg()
            .unwrap();
        // GAHP toward a point 2 m ahead; the predictor toward two neighbours
        let gah_t = gah_target((2.0, 0.0), &GahGrid::new(&cfg.grid, &cfg.gah), &cfg.gah);
        let gah_t = Tensor::from_vec(gah_t, (1, 55, 55), &Device::Cpu).unwrap();
        let gahp = gah_loss(&out.gah, &gah_t).unwrap();
        let wp_t = waypoint_targets(&[(0.5, 1.5), (3.0, 2.0)], &cfg.waypoint);
        let wp_t = Tensor::from_vec(wp_t, (1, 120, 12), &Device::Cpu).unwrap();
        let wpl = waypoint_loss(&logits, &wp_t).unwrap();
        // the gate: its graph runs only through the fused logits
        let loss = ((hsap + gahp).unwrap() + wpl).unwrap();
        let grads = loss.backward().unwrap();
        // Exempt: parameters that shift every logit of a softmax by the same amount, whose
        // gradient is therefore zero in exact arithmetic (only round-off makes it non-zero): the
        // graph expert's last bias and its LayerNorm's bias (followed by a shared linear map), and
        // TCMT's distance bias b (added to every attention logit; SPEC's `w·D/30 + b`).
        let exempt = [
            "policy.graph_expert.3.bias",
            "policy.graph_expert.2.bias",
            "mgaf.tcmt.distance_bias",
        ];
        let mut zero = vec![];
        for (name, var) in vm.data().lock().unwrap().iter() {
            if exempt.contains(&name.as_str()) {
                continue;
            }
            let s = grads
                .get(var.as_tensor())
                .map(|g| {
                    g.abs()
                        .unwrap()
                        .sum_all()
                        .unwrap()
                        .to_scalar::<f32>()
                        .unwrap()
                })
                .unwrap_or(0.0);
            if s.is_nan() || s <= 0.0 {
                zero.push(name.clone());
            }
        }
        zero.sort();
        assert!(zero.is_empty(), "no gradient for: {zero:?}");
    }
}
