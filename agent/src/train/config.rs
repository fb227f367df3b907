//! `[train]` in a config: the three training commands' settings (SPEC §4). Every table rejects
//! unknown keys; every field has a default, so a config without `[train]` still trains.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

/// `train.cache_dtype`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CacheDtype {
    #[default]
    F32,
    F16,
}

/// `[train]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Gradient-norm clip (SPEC §4: 5).
    pub clip_norm: f64,
    /// AdamW weight decay (SPEC §4: 0.01).
    pub weight_decay: f64,
    /// Where `pretrain` caches encoder features (keyed by encoder, scene and pose).
    pub cache_dir: PathBuf,
    /// The dtype of the cached features: `f32` (the default, what every run so far read) or
    /// `f16` (half the disk, for training sets of hundreds of houses; its own cache directory).
    pub cache_dtype: CacheDtype,
    /// Dropout on the RGB features in pretraining and fine-tuning (DUET/ETPNav: 0.4; 0: off).
    pub feat_dropout: f64,
    /// EnvDrop's environmental dropout (`train::dropout::EnvDrop`): the probability of each RGB
    /// feature channel being dropped in every view of one episode (0: off, the default; not in
    /// the paper).
    pub env_dropout: f64,
    /// Weight of the experts' own cross-entropies added to HSAP's fused one (0: the fused loss
    /// alone, as SPEC §4 states HSAP; DUET's pretraining sums all three).
    pub expert_loss: f64,
    /// Polyak averaging of the trained weights in `pretrain` and `finetune`: the decay of their
    /// exponential moving average, written beside the raw weights as `ema.safetensors` (and
    /// kept in the training checkpoint, so a resumed run continues it exactly); 0 (the default)
    /// keeps none; left out of a config's JSON when 0, so the runs made before it resume. Not
    /// in the paper (docs/DESIGN.md "Training").
    #[serde(skip_serializing_if = "is_zero")]
    pub ema_decay: f64,
    pub waypoints: WaypointTrainConfig,
    pub pretrain: PretrainConfig,
    pub finetune: FinetuneConfig,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            clip_norm: 5.0,
            weight_decay: 0.01,
            cache_dir: PathBuf::from("cache"),
            cache_dtype: CacheDtype::F32,
            feat_dropout: 0.0,
            env_dropout: 0.0,
            expert_loss: 0.0,
            ema_decay: 0.0,
            waypoints: WaypointTrainConfig::default(),
            pretrain: PretrainConfig::default(),
            finetune: FinetuneConfig::default(),
        }
    }
}

impl TrainConfig {
    /// The shared settings' ranges, as an error naming the field.
    pub fn check(&self) -> Result<(), String> {
        if !(0.0..1.0).contains(&self.feat_dropout) {
            return Err(format!(
                "train.feat_dropout = {} must be in [0, 1)",
                self.feat_dropout
            ));
        }
        if !(0.0..1.0).contains(&self.env_dropout) {
            return Err(format!(
                "train.env_dropout = {} must be in [0, 1)",
                self.env_dropout
            ));
        }
        if !(0.0..1.0).contains(&self.ema_decay) {
            return Err(format!(
                "train.ema_decay = {} must be in [0, 1) (0: no moving average)",
                self.ema_decay
            ));
        }
        if !(self.expert_loss >= 0.0 && self.expert_loss.is_finite()) {
            return Err(format!(
                "train.expert_loss = {} must be ≥ 0",
                self.expert_loss
            ));
        }
        for (f, b) in [
            ("pretrain.batch", self.pretrain.batch),
            ("finetune.batch", self.finetune.batch),
        ] {
            if !(1..=4096).contains(&b) {
                return Err(format!(
                    "train.{f} = {b} must be in 1..=4096 rollouts per step"
                ));
            }
        }
        let v = &self.finetune.val_split;
        if REPORTED_SPLITS.contains(&v.as_str()) || PRETRAIN_SPLITS.contains(&v.as_str()) {
            return Err(format!(
                "train.finetune.val_split = {v:?}: checkpoints are chosen on a split that is neither trained on nor reported ({REPORTED_SPLITS:?} are reported): use \"val_select\""
            ));
        }
        let w = self.pretrain.gahp_with_hsap;
        if !(w >= 0.0 && w.is_finite()) {
            return Err(format!("train.pretrain.gahp_with_hsap = {w} must be ≥ 0"));
        }
        let (w, p, f) = (&self.waypoints, &self.pretrain, &self.finetune);
        let rates = [
            ("train.waypoints.lr", w.lr),
            ("train.pretrain.lr", p.lr),
            ("train.finetune.lr", f.lr),
            ("train.clip_norm", self.clip_norm),
            ("train.waypoints.match_radius_m", w.match_radius_m),
        ];
        if let Some((field, v)) = rates.iter().find(|(_, v)| !(v.is_finite() && *v > 0.0)) {
            return Err(format!("`{field}` = {v}: must be a finite number > 0"));
        }
        let weights = [
            ("train.weight_decay", self.weight_decay),
            ("train.pretrain.mlm", p.mlm),
            ("train.pretrain.hsap", p.hsap),
            ("train.pretrain.gahp", p.gahp),
            ("train.pretrain.contrast", p.contrast),
            ("train.pretrain.goal_room", p.goal_room),
            ("train.pretrain.landmark", p.landmark),
            ("train.pretrain.semantic_rooms", p.semantic_rooms),
            ("train.finetune.goal_room", f.goal_room),
            ("train.finetune.landmark", f.landmark),
        ];
        if let Some((field, v)) = weights.iter().find(|(_, v)| !(v.is_finite() && *v >= 0.0)) {
            return Err(format!("`{field}` = {v}: must be a finite number ≥ 0"));
        }
        if w.batch == 0 {
            return Err("`train.waypoints.batch` = 0: must be at least 1".into());
        }
        let splits = &self.pretrain.splits;
        if splits.is_empty() {
            return Err("train.pretrain.splits is empty: name train and/or train_aug".into());
        }
        for (i, s) in splits.iter().enumerate() {
            if !PRETRAIN_SPLITS.contains(&s.as_str()) || splits[..i].contains(s) {
                return Err(format!(
                    "train.pretrain.splits = {splits:?}: {s:?} is {} (the splits are {PRETRAIN_SPLITS:?})",
                    if PRETRAIN_SPLITS.contains(&s.as_str()) { "repeated" } else { "not a training split" }
                ));
            }
        }
        Ok(())
    }
}

/// `[train.waypoints]`: the waypoint predictor and the depth encoder, on the train houses'
/// viewpoint graphs (CWP).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WaypointTrainConfig {
    pub iterations: u64,
    /// Panoramas per iteration.
    pub batch: usize,
    pub lr: f64,
    pub warmup: u64,
    pub checkpoint_every: u64,
    pub log_every: u64,
    /// Viewpoints of the val_unseen houses the final report scores (0: all).
    pub val_viewpoints: usize,
    /// A ground-truth neighbour counts as matched when a candidate lies within this distance.
    pub match_radius_m: f64,
    pub seed: u64,
}

impl Default for WaypointTrainConfig {
    fn default() -> Self {
        WaypointTrainConfig {
            iterations: 1500,
            batch: 4,
            lr: 5e-4,
            warmup: 100,
            checkpoint_every: 250,
            log_every: 10,
            val_viewpoints: 200,
            match_radius_m: 1.0,
            seed: 0,
        }
    }
}

/// `[train.pretrain]`: offline, on teacher-forced rollouts of train episodes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PretrainConfig {
    /// Iterations; one iteration is one episode's rollout (all its decisions) on one task.
    pub iterations: u64,
    pub lr: f64,
    pub warmup: u64,
    pub checkpoint_every: u64,
    pub log_every: u64,
    /// Train episodes used (N spread over each split; 0: all).
    pub episodes: usize,
    /// The splits whose episodes are rolled out: `train`, and the generator's `train_aug` (more
    /// sampled paths and instructions in the train houses, as R2R's augmented data).
    #[serde(skip_serializing_if = "is_train_only")]
    pub splits: Vec<String>,
    /// Task sampling weights (SPEC §4).
    pub mlm: f64,
    pub hsap: f64,
    pub gahp: f64,
    /// Instruction contrast: HSAP on the rollout plus the cross-entropy of telling its
    /// instruction from another path's in the same house by the policy's likelihood of the
    /// teacher's actions under each (`P(path | I)` compared by Bayes' rule); not in the paper
    /// (docs/DESIGN.md "Training"). 0 by default.
    pub contrast: f64,
    /// Goal-room prediction: the weight of an auxiliary term added to every HSAP iteration,
    /// the binary cross-entropy of each visited and ghost node of `G̃^f` telling whether it lies
    /// in a room of the kind the episode ends in (labels from the house layouts; needs
    /// `model.goal_room = true`); not in the paper (docs/DESIGN.md "Training"). 0 by default.
    pub goal_room: f64,
    /// Landmark grounding: the weight of an auxiliary term added to every HSAP iteration, the
    /// binary cross-entropy of each visited and ghost node of `G̃^f` telling whether a piece of
    /// furniture the instruction names (kind and colour) stands within 1.5 m of it (needs
    /// `model.landmark = true`); not in the paper (docs/DESIGN.md "Training"). 0 by default.
    pub landmark: f64,
    /// The room channel's view head (`model.semantic_rooms`): the weight of its cross-entropy
    /// on the kind of room each view of every HSAP decision looks into (the simulator's labels,
    /// from the house layouts); not in the paper (docs/DESIGN.md "The room channel"). 0 by
    /// default.
    #[serde(default)]
    pub semantic_rooms: f64,
    /// Full-batch Adam iterations fitting the room channel's head on the rollouts' labelled
    /// views before a fresh run's first iteration ([`super::room_head`]); 0 (the default) fits
    /// none.
    #[serde(default)]
    pub semantic_rooms_fit: u64,
    /// Train the text encoder (else it is frozen, and MLM needs `model.mlm_context = "maps"`).
    pub train_text: bool,
    /// Variable-name prefixes: when given, only the trainable variables under them train (e.g.
    /// `["mlm."]` warms a fresh MLM head and its language-to-vision layers up on a pretrained
    /// model before the tasks train together, so that its first, large gradients do not reach
    /// the navigation layers).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub train_only: Vec<String>,
    /// Rollouts per optimiser step (their losses' gradients averaged, each rollout drawing its
    /// own task); one iteration is one step.
    pub batch: usize,
    /// GAHP from the HSAP pass: the weight of the GAH's MSE against the next reference
    /// waypoint added to every HSAP rollout (the pass computes the GAH anyway), so that GAHP
    /// needs no iterations of its own (`gahp = 0` then); 0 by default.
    pub gahp_with_hsap: f64,
    /// Each rollout of a step draws from its own streams (its episode, task, masks, feature
    /// dropout, and the transformer dropout), seeded by the run's seed, the iteration and its
    /// slot in the batch, rather than all of a step's rollouts from the run's one RNG in turn: a
    /// step's rollouts then no longer depend on each other, so data-parallel ranks can share
    /// them ([`super::collective`]; needed for `mpirun -np R` with R > 1). Off by default (the
    /// runs made before it keep their draws); left out of a config's JSON when off.
    #[serde(skip_serializing_if = "is_false")]
    pub rollout_streams: bool,
    /// An HSAP or GAHP rollout's passes as one batch ([`crate::model::booster::StBooster::pass_batch`]):
    /// teacher forcing fixes the maps of every step before any pass, so the rollout's decisions
    /// run as one `B`-row forward and backward (issue 17 item 6; a configs/cpu.toml iteration
    /// 1.4–1.6× faster on 2 cores, docs/PERFORMANCE.md). The same losses up to the products'
    /// rounding, but the transformer dropout draws its masks in another order, so a run made
    /// without it continues exactly only without it: off by default (on in configs/cpu.toml),
    /// left out of a config's JSON when off.
    #[serde(skip_serializing_if = "is_false")]
    pub batch_passes: bool,
    pub seed: u64,
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

fn is_false(b: &bool) -> bool {
    !*b
}

impl Default for PretrainConfig {
    fn default() -> Self {
        PretrainConfig {
            iterations: 3000,
            lr: 1e-4,
            warmup: 100,
            checkpoint_every: 250,
            log_every: 10,
            episodes: 0,
            splits: vec!["train".into()],
            mlm: 1.0,
            hsap: 1.0,
            gahp: 1.0,
            contrast: 0.0,
            goal_room: 0.0,
            landmark: 0.0,
            semantic_rooms: 0.0,
            semantic_rooms_fit: 0,
            train_text: true,
            train_only: vec![],
            batch: 1,
            gahp_with_hsap: 0.0,
            rollout_streams: false,
            batch_passes: false,
            seed: 0,
        }
    }
}

/// The default [`PretrainConfig::splits`], left out of a checkpoint's config (so that those of
/// checkpoints written before the field existed compare equal).
fn is_train_only(s: &[String]) -> bool {
    s.len() == 1 && s[0] == "train"
}

/// The splits whose results are reported (docs/RESULTS.md): never used to choose a checkpoint.
pub const REPORTED_SPLITS: [&str; 3] = ["val_seen", "val_unseen", "test"];

/// The splits pretraining may read: never an evaluation split.
pub const PRETRAIN_SPLITS: [&str; 2] = ["train", "train_aug"];

/// `[train.finetune]`: online in the simulator, teacher forcing → student forcing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FinetuneConfig {
    /// Iterations; one iteration is one episode in the simulator.
    pub iterations: u64,
    pub lr: f64,
    pub warmup: u64,
    pub checkpoint_every: u64,
    pub log_every: u64,
    /// The sample ratio's interval: r = 0.75^(⌊it / interval⌋ + 1) (ETPNav: 3000).
    pub teacher_interval: u64,
    /// Validate every this many iterations on `val_episodes` of `val_split` (0: never); the best
    /// SR's weights go to `best.safetensors`.
    pub val_every: u64,
    pub val_episodes: usize,
    /// The split that chooses `best.safetensors`: the generator's `val_select` (unseen houses
    /// that no result reports), never a split whose results are reported.
    pub val_split: String,
    /// Train episodes used (0: all).
    pub episodes: usize,
    pub train_text: bool,
    /// Goal-room prediction and landmark grounding at every decision of the online episodes, as
    /// `train.pretrain.goal_room` / `train.pretrain.landmark` (needs the heads); 0 by default.
    pub goal_room: f64,
    pub landmark: f64,
    /// The student's action when the teacher's is not taken.
    pub student: StudentAction,
    /// Episodes per optimiser step (their losses' gradients averaged); one iteration is one step.
    pub batch: usize,
    /// Each episode of a step its own seeded streams, as
    /// [`PretrainConfig::rollout_streams`] (needed for `mpirun -np R` with R > 1); off by
    /// default, left out of a config's JSON when off.
    #[serde(skip_serializing_if = "is_false")]
    pub rollout_streams: bool,
    pub seed: u64,
}

/// `train.finetune.student`: what student forcing executes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum StudentAction {
    /// The action evaluation takes (the paper's graph-first rule over both experts), so that
    /// fine-tuning visits the states the evaluated policy reaches.
    #[default]
    Decide,
    /// A sample of the fused distribution that HSAP trains.
    Sample,
}

impl Default for FinetuneConfig {
    fn default() -> Self {
        FinetuneConfig {
            iterations: 1000,
            lr: 2e-5,
            warmup: 50,
            checkpoint_every: 50,
            log_every: 5,
            teacher_interval: 3000,
            val_every: 200,
            val_episodes: 30,
            val_split: "val_select".into(),
            episodes: 0,
            train_text: true,
            goal_room: 0.0,
            landmark: 0.0,
            student: StudentAction::Decide,
            batch: 1,
            rollout_streams: false,
            seed: 0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::TrainConfig;

    #[test]
    fn out_of_range_regularisers_are_refused_by_name() {
        assert!(TrainConfig::default().check().is_ok());
        let mut c = TrainConfig {
            feat_dropout: 1.0,
            ..Default::default()
        };
        assert!(c.check().unwrap_err().contains("train.feat_dropout = 1"));
        c.feat_dropout = 0.4;
        c.expert_loss = -1.0;
        assert!(c.check().unwrap_err().contains("train.expert_loss = -1"));
        c.expert_loss = 1.0;
        c.pretrain.splits = vec!["train".into(), "val_unseen".into()];
        let e = c.check().unwrap_err();
        assert!(
            e.contains("train.pretrain.splits")
                && e.contains("\"val_unseen\" is not a training split"),
            "{e}"
        );
        c.pretrain.splits = vec!["train_aug".into(), "train_aug".into()];
        assert!(c.check().unwrap_err().contains("\"train_aug\" is repeated"));
        c.pretrain.splits = vec![];
        assert!(c
            .check()
            .unwrap_err()
            .contains("train.pretrain.splits is empty"));
        c.pretrain.splits = vec!["train".into(), "train_aug".into()];
        assert!(c.check().is_ok());
    }

    /// Regression (issue 19): a zero or negative learning rate, loss weight or batch passed.
    #[test]
    fn rates_weights_and_batches_out_of_range_are_refused_by_name() {
        let mut c = TrainConfig::default();
        c.pretrain.lr = -0.5;
        assert!(c
            .check()
            .unwrap_err()
            .contains("`train.pretrain.lr` = -0.5"));
        c.pretrain.lr = 1e-4;
        c.finetune.lr = 0.0;
        assert!(c.check().unwrap_err().contains("`train.finetune.lr` = 0"));
        c.finetune.lr = 1e-5;
        c.pretrain.hsap = -1.0;
        assert!(c
            .check()
            .unwrap_err()
            .contains("`train.pretrain.hsap` = -1"));
        c.pretrain.hsap = 1.0;
        c.waypoints.batch = 0;
        assert!(c
            .check()
            .unwrap_err()
            .contains("`train.waypoints.batch` = 0"));
        c.waypoints.batch = 2;
        c.clip_norm = f64::NAN;
        assert!(c.check().unwrap_err().contains("`train.clip_norm`"));
        c.clip_norm = 1.0;
        assert!(c.check().is_ok());
    }
}
