//! The ST-Booster network (SPEC §3), one module per concept of the paper.

pub mod agent;
pub mod booster;
pub mod cell2node;
pub mod checkpoint;
pub mod conv;
pub mod gcmt;
pub mod init;
pub mod kernels;
pub mod mgaf;
pub mod nn;
pub mod pano;
pub mod policy;
pub mod semantic;
pub mod tcmt;

use serde::{Deserialize, Serialize};

/// Sizes of the network (`[model]` in a config). Presets: `configs/paper.toml` (the paper's:
/// hidden 768, 12 heads, FFN 3072, panorama 2 layers, TCMT 4, GCMT 4), `configs/cpu.toml`,
/// `configs/tiny.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    pub hidden: usize,
    pub heads: usize,
    pub ffn: usize,
    pub layer_norm_eps: f64,
    pub pano_layers: usize,
    pub tcmt_layers: usize,
    pub gcmt_layers: usize,
    /// MGAF passes per ST-Booster call (SPEC §3: default 1).
    pub mgaf_passes: usize,
    /// Size of the step-embedding table (steps beyond it share the last entry).
    pub max_step_embeddings: usize,
    /// Global RGB feature size per view (from the RGB encoder).
    pub rgb_global_dim: usize,
    /// Patch RGB feature size (grid map input).
    pub rgb_patch_dim: usize,
    /// Depth feature size per view.
    pub depth_dim: usize,
    /// Text encoder output size (projected to `hidden` when different).
    pub text_dim: usize,
    /// The waypoint predictor (CWP).
    #[serde(default)]
    pub waypoint: waypoint::WaypointConfig,
    /// The local grid map.
    #[serde(default)]
    pub grid: grid_map::GridConfig,
    /// VGWG: the GAH's geometry, target and fusion weight δ.
    #[serde(default)]
    pub gah: gah::GahConfig,
    /// Where the GAH is used.
    #[serde(default)]
    pub gah_use: booster::GahUse,
    /// The paper's trained ablation (its "MGAF × VGWG × expert" table): which expert acts and
    /// whether MGAF fuses the two maps. Left out of a checkpoint's config at its default, so
    /// the full model's checkpoints read the same as before the switches existed.
    #[serde(default, skip_serializing_if = "Ablation::is_full")]
    pub ablation: Ablation,
    /// What MLM predicts a masked word from (paper Eq. MLM): `text` (the text encoder alone, which
    /// must then train) or `maps` (the paper's `P(I_mask | I_\mask, G̃^f, M̃^f)`: the masked
    /// instruction's tokens cross-attend to the fused graph and grid of the teacher's rollout
    /// through TCMT's and GCMT's cross-attention, DUET's language-to-vision pass). `maps` adds the
    /// language side's self-attention and FFN per layer (and, when `hidden` differs from the text
    /// encoder's size, a projection back to it) under `mlm.`; left out of a checkpoint's
    /// config at `text`, so checkpoints from before the switch read the same.
    #[serde(default, skip_serializing_if = "MlmContext::is_text")]
    pub mlm_context: MlmContext,
    /// The goal-room head of pretraining's auxiliary task (`train.pretrain.goal_room`;
    /// `goal_room.*`, a linear layer on `G̃^f`'s tokens; navigation never reads it). Left out
    /// of a checkpoint's config at `false`, so checkpoints from before it read the same.
    #[serde(default, skip_serializing_if = "is_false")]
    pub goal_room: bool,
    /// Dropout in the from-scratch transformer layers (attention probabilities, attention and
    /// FFN outputs before the residual), in training passes only (SPEC §3: 0.1, the default).
    /// Changes no weight, so it is left out of a checkpoint's config at its default and not
    /// compared when a checkpoint loads.
    #[serde(
        default = "default_dropout",
        skip_serializing_if = "is_default_dropout"
    )]
    pub dropout: f64,
    /// The landmark head of pretraining's landmark grounding (`train.pretrain.landmark`;
    /// `landmark.*`, a linear layer on `G̃^f`'s tokens; navigation never reads it). Left out
    /// of a checkpoint's config at `false`, as `goal_room`.
    #[serde(default, skip_serializing_if = "is_false")]
    pub landmark: bool,
    /// The visited nodes' step-embedding ids. `from_one` (DUET's and ETPNav's `t + 1`) keeps
    /// them apart from the ghosts' and the stop node's 0; `legacy` (the first decision's node at
    /// 0 too) is what checkpoints before the fix were trained with, and is left out of a
    /// checkpoint's config so theirs compare equal: a legacy checkpoint is refused under
    /// `from_one`, since its step embeddings learnt the other ids.
    #[serde(default, skip_serializing_if = "StepIds::is_legacy")]
    pub step_ids: StepIds,
    /// Trainable transformer layers (`text_layers.*`, BERT-initialised, `model.dropout`) over the
    /// frozen text encoder's tokens, before the cross-modal layers read them: with the text
    /// encoder frozen, the only place the policy can learn which words matter for navigating
    /// (which mentioned room is the goal, how far along the instruction it is); not in the paper,
    /// whose text encoder trains. 0 (the default) adds none and is left out of a checkpoint's
    /// config, so checkpoints from before it read the same.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub text_layers: usize,
    /// The room channel ([`semantic`]; not in the paper): a view head naming room kinds,
    /// trained on the simulator's labels, whose probabilities meet the rooms the instruction
    /// names in each node's embedding. Left out of a checkpoint's config at `false`, so
    /// checkpoints from before it read the same.
    #[serde(default, skip_serializing_if = "is_false")]
    pub semantic_rooms: bool,
    /// With the room channel: the stop token gets the room features of the node the agent
    /// stands on (how likely it lies in the last-named room, …), where it has none otherwise
    /// (the stop node has no views), so the stop logit reads whether the agent is in the
    /// instruction's last room directly (not in the paper; docs/RESULTS.md §10, session 23: the
    /// short stops in rooms the instruction never names). No weight depends on it. Left out of
    /// a checkpoint's config at `false`, so checkpoints from before it read the same.
    #[serde(default, skip_serializing_if = "is_false")]
    pub stop_room: bool,
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

/// `model.step_ids`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StepIds {
    /// A visited node's id is its creation step (0 at the first decision, as ghosts and stop).
    #[default]
    Legacy,
    /// A visited node's id is its creation step + 1.
    FromOne,
}

impl StepIds {
    fn is_legacy(&self) -> bool {
        *self == StepIds::Legacy
    }

    /// The id of the first decision's visited node.
    pub fn first(self) -> usize {
        match self {
            StepIds::Legacy => 0,
            StepIds::FromOne => 1,
        }
    }
}

fn is_false(b: &bool) -> bool {
    !*b
}

/// SPEC §3's transformer dropout.
pub const DEFAULT_DROPOUT: f64 = 0.1;

fn default_dropout() -> f64 {
    DEFAULT_DROPOUT
}

fn is_default_dropout(p: &f64) -> bool {
    *p == DEFAULT_DROPOUT
}

/// `model.mlm_context`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MlmContext {
    #[default]
    Text,
    Maps,
}

impl MlmContext {
    pub fn is_text(&self) -> bool {
        *self == MlmContext::Text
    }
}

/// `[model.ablation]`: switches that change what runs, not which weights exist.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Ablation {
    /// The expert that acts, in training and at inference: `hybrid` (both, fused by the gate),
    /// `graph` (the gate fixed at γ = 1: topological-only) or `grid` (γ = 0: grid-only, the
    /// backtrack logit standing for far ghosts).
    pub expert: policy::TrainedExpert,
    /// MGAF's fusion of the two granularities; `false`: no Cell2Node into the nodes and no
    /// Node2Cell into the grid (TCMT and GCMT see only their own map).
    pub mgaf: bool,
}

impl Default for Ablation {
    fn default() -> Self {
        Ablation {
            expert: policy::TrainedExpert::Hybrid,
            mgaf: true,
        }
    }
}

impl Ablation {
    /// The full model (every part on).
    pub fn is_full(&self) -> bool {
        *self == Ablation::default()
    }
}

impl ModelConfig {
    /// Every constraint between the sizes that building or running the network relies on
    /// (`hidden` divisible by `heads`, positive sizes and lengths, the waypoint predictor reading
    /// the depth features), checked once when a config is read. The message names the field
    /// (`model.grid.cell_m = -1: …`).
    pub fn validate(&self) -> Result<(), String> {
        let positive = [
            ("model.hidden", self.hidden),
            ("model.heads", self.heads),
            ("model.ffn", self.ffn),
            ("model.max_step_embeddings", self.max_step_embeddings),
            ("model.rgb_global_dim", self.rgb_global_dim),
            ("model.rgb_patch_dim", self.rgb_patch_dim),
            ("model.depth_dim", self.depth_dim),
            ("model.text_dim", self.text_dim),
            ("model.waypoint.input_dim", self.waypoint.input_dim),
            ("model.waypoint.hidden", self.waypoint.hidden),
            ("model.waypoint.heads", self.waypoint.heads),
            ("model.waypoint.ffn", self.waypoint.ffn),
            (
                "model.waypoint.max_candidates",
                self.waypoint.max_candidates,
            ),
            ("model.grid.rows", self.grid.rows),
            ("model.grid.cols", self.grid.cols),
            ("model.gah.sub_cells", self.gah.sub_cells),
        ];
        if let Some((field, v)) = positive.iter().find(|(_, v)| *v == 0) {
            return Err(format!("`{field}` = {v}: must be at least 1"));
        }
        if self.stop_room && !self.semantic_rooms {
            return Err(
                "`model.stop_room` = true needs the room channel: set `model.semantic_rooms` = true"
                    .into(),
            );
        }
        if !self.hidden.is_multiple_of(self.heads) {
            return Err(format!(
                "`model.hidden` = {} must be divisible by `model.heads` = {} (each head takes hidden / heads values)",
                self.hidden, self.heads
            ));
        }
        let lengths = [
            ("model.layer_norm_eps", self.layer_norm_eps),
            ("model.grid.cell_m", self.grid.cell_m),
            ("model.gah.sigma_cells", self.gah.sigma_cells),
            ("model.gah.rho", self.gah.rho),
            (
                "model.waypoint.target_sigma_angle_bins",
                self.waypoint.target_sigma_angle_bins,
            ),
            (
                "model.waypoint.target_sigma_distance_bins",
                self.waypoint.target_sigma_distance_bins,
            ),
            ("model.waypoint.target_peak", self.waypoint.target_peak),
        ];
        if let Some((field, v)) = lengths.iter().find(|(_, v)| !(v.is_finite() && *v > 0.0)) {
            return Err(format!("`{field}` = {v}: must be a finite number > 0"));
        }
        if !(self.gah.delta.is_finite() && self.gah.delta >= 0.0) {
            return Err(format!(
                "`model.gah.delta` = {}: must be a finite number ≥ 0",
                self.gah.delta
            ));
        }
        if !(self.grid.hfov_deg > 0.0 && self.grid.hfov_deg < 180.0) {
            return Err(format!(
                "`model.grid.hfov_deg` = {}: must be in (0, 180) degrees",
                self.grid.hfov_deg
            ));
        }
        if !self.grid.max_height_above_camera_m.is_finite() {
            return Err(format!(
                "`model.grid.max_height_above_camera_m` = {}: must be finite",
                self.grid.max_height_above_camera_m
            ));
        }
        self.waypoint
            .validate()
            .map_err(|message| format!("`model.waypoint`: {message}"))?;
        if self.waypoint.input_dim != self.depth_dim {
            return Err(format!(
                "`model.waypoint.input_dim` = {} must equal `model.depth_dim` = {}",
                self.waypoint.input_dim, self.depth_dim
            ));
        }
        Ok(())
    }

    /// The tiny preset the unit tests use.
    pub fn tiny() -> ModelConfig {
        ModelConfig {
            hidden: 16,
            heads: 2,
            ffn: 32,
            layer_norm_eps: 1e-12,
            pano_layers: 1,
            tcmt_layers: 1,
            gcmt_layers: 1,
            mgaf_passes: 1,
            max_step_embeddings: 16,
            rgb_global_dim: 12,
            rgb_patch_dim: 10,
            depth_dim: 8,
            text_dim: 16,
            waypoint: waypoint::WaypointConfig {
                input_dim: 8,
                hidden: 16,
                heads: 2,
                ffn: 32,
                ..Default::default()
            },
            grid: grid_map::GridConfig::default(),
            gah: gah::GahConfig::default(),
            gah_use: booster::GahUse::EvalOnly,
            ablation: Ablation::default(),
            mlm_context: MlmContext::Text,
            goal_room: false,
            dropout: DEFAULT_DROPOUT,
            landmark: false,
            step_ids: StepIds::FromOne,
            text_layers: 0,
            semantic_rooms: false,
            stop_room: false,
        }
    }
}
pub mod encoders;
pub mod frame;
pub mod gah;
pub mod grid_map;
pub mod heads;
pub mod node2cell;
pub mod topo_map;
pub mod waypoint;
