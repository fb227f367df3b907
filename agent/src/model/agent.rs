//! The agent: encoders + ST-Booster, raw panoramas in, decisions out. It owns the trainable
//! variables (ST-Booster, the text encoder, the depth encoder) in one `VarMap`, which is what a
//! checkpoint holds; the RGB encoder is frozen and loaded from its own pretrained file.
//! Still no I/O beyond loading weights: episodes and simulators live elsewhere.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use serde::{Deserialize, Serialize};
use stbooster_sim::{Panorama, Pose};

use super::booster::{Decision, EncodedText, Memory, Observation, PassOutput, StBooster};
use super::checkpoint::{self, CheckpointError};
use super::encoders::depth::{DepthEncoder, DepthEncoderConfig};
use super::encoders::text::{BertConfig, KeyLayout, TextEncoder, TextTokenizer};
use super::encoders::{load_rgb_encoder, EncoderError, RgbEncoder, RgbEncoderConfig};
use super::grid_map::avg_pool_depth;
use super::heads::{MlmHead, NodeHead};
use super::ModelConfig;

/// Which text encoder (`[encoders.text]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TextEncoderConfig {
    /// `model.safetensors` of a BERT-family encoder (MiniLM, BERT-base, LXMERT).
    pub weights: PathBuf,
    /// Its `config.json` (Hugging Face).
    pub config: PathBuf,
    /// Its `tokenizer.json`.
    pub tokenizer: PathBuf,
    /// Key prefix in the weights (`""`, `bert.`, `lxmert.encoder.`); detected when absent.
    #[serde(default)]
    pub key_prefix: Option<String>,
    /// Use only the first `layers` layers (the paper: 9 of LXMERT's); all when absent.
    #[serde(default)]
    pub layers: Option<usize>,
    /// Instruction tokens kept (the paper: 80).
    pub max_tokens: usize,
}

/// The encoders (`[encoders]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncodersConfig {
    pub rgb: RgbEncoderConfig,
    pub depth: DepthEncoderConfig,
    pub text: TextEncoderConfig,
}

impl EncodersConfig {
    /// The encoders' sizes that building them relies on, naming the field (the sizes that
    /// depend on the weights' files are checked against them when the agent is built).
    pub fn validate(&self) -> std::result::Result<(), String> {
        let d = &self.depth;
        if d.stem_patch == 0 || d.out_dim == 0 || d.channels.is_empty() || d.channels.contains(&0) {
            return Err(format!(
                "`encoders.depth`: stem_patch = {}, channels = {:?}, out_dim = {}: each must be at least 1, channels non-empty",
                d.stem_patch, d.channels, d.out_dim
            ));
        }
        if self.text.max_tokens == 0 || self.text.layers == Some(0) {
            return Err(format!(
                "`encoders.text`: max_tokens = {}, layers = {:?}: each must be at least 1",
                self.text.max_tokens, self.text.layers
            ));
        }
        Ok(())
    }
}

/// An error building or running the agent.
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    #[error(transparent)]
    Encoder(#[from] EncoderError),
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    #[error("config: `{field}` = {value}, but {message}")]
    Mismatch {
        field: String,
        value: usize,
        message: String,
    },
    #[error("model: {0}")]
    Candle(#[from] candle_core::Error),
}

type Result<T> = std::result::Result<T, AgentError>;

/// The seed of the untrained weights (see [`super::init`]).
pub const INIT_SEED: u64 = 0x57B0_0573;

/// An input path from a config or the command line (weights, tokenizer, a checkpoint), by one
/// rule: absolute as given; else relative to the working directory when it exists there; else
/// relative to the nearest ancestor directory of the executable that holds it (a binary under
/// `target/` finds its repository's `models/`, an installed one its prefix's); else relative to
/// the repository the binary was built from, when it is still there; else as given, so the error
/// that follows names the path the user wrote. Outputs (`train.cache_dir`, `--out`) are never
/// resolved: they are relative to the working directory.
pub fn resolve(p: &Path) -> PathBuf {
    if p.is_absolute() || p.exists() {
        return p.to_path_buf();
    }
    let beside_exe = std::env::current_exe().ok().and_then(|exe| {
        exe.ancestors()
            .skip(1)
            .map(|a| a.join(p))
            .find(|c| c.exists())
    });
    beside_exe
        .or_else(|| {
            let built = Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(p);
            built.exists().then_some(built)
        })
        .unwrap_or_else(|| p.to_path_buf())
}

/// A pretraining node head under `prefix` when `on`.
fn node_head(
    vb: &VarBuilder,
    model: &ModelConfig,
    on: bool,
    prefix: &str,
) -> candle_core::Result<Option<NodeHead>> {
    on.then(|| NodeHead::new(vb.pp(prefix), model.hidden))
        .transpose()
}

/// Encoders and network.
pub struct Agent {
    pub vars: VarMap,
    pub net: StBooster,
    pub rgb: Box<dyn RgbEncoder>,
    pub depth: DepthEncoder,
    pub text: TextEncoder,
    pub tokenizer: TextTokenizer,
    /// Pretraining's MLM head (tied to the text encoder's word embeddings).
    pub mlm: MlmHead,
    /// Pretraining's goal-room head (`model.goal_room`).
    pub goal_room: Option<NodeHead>,
    /// Pretraining's landmark head (`model.landmark`).
    pub landmark: Option<NodeHead>,
    pub model_cfg: ModelConfig,
    pub encoders_cfg: EncodersConfig,
    pub device: Device,
}

impl std::fmt::Debug for Agent {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Agent")
            .field("model", &self.model_cfg)
            .finish()
    }
}

impl Agent {
    /// Builds the agent, loading the pretrained encoders; the rest starts from its
    /// initialisation (a checkpoint can then be loaded with [`Agent::load_checkpoint`]).
    pub fn new(model: &ModelConfig, enc: &EncodersConfig, device: &Device) -> Result<Agent> {
        let rgb_cfg = match &enc.rgb {
            RgbEncoderConfig::EfficientnetLite0 {
                weights,
                patch_stage,
            } => RgbEncoderConfig::EfficientnetLite0 {
                weights: resolve(weights),
                patch_stage: *patch_stage,
            },
            RgbEncoderConfig::Clip {
                weights,
                key_prefix,
                config,
            } => RgbEncoderConfig::Clip {
                weights: resolve(weights),
                key_prefix: key_prefix.clone(),
                config: config.clone(),
            },
        };
        let rgb = load_rgb_encoder(&rgb_cfg, device)?;
        let dims = rgb.dims();
        let check = |field: &str, value: usize, want: usize, what: &str| -> Result<()> {
            if value != want {
                return Err(AgentError::Mismatch {
                    field: field.into(),
                    value,
                    message: format!("{what} gives {want}"),
                });
            }
            Ok(())
        };
        check(
            "model.rgb_global_dim",
            model.rgb_global_dim,
            dims.global,
            "the RGB encoder",
        )?;
        check(
            "model.rgb_patch_dim",
            model.rgb_patch_dim,
            dims.patch,
            "the RGB encoder",
        )?;
        check(
            "model.depth_dim",
            model.depth_dim,
            enc.depth.out_dim,
            "encoders.depth.out_dim",
        )?;
        let vars = VarMap::new();
        let vb = super::init::seeded_builder(&vars, INIT_SEED, DType::F32, device);
        let mut bert = BertConfig::from_file(&resolve(&enc.text.config))?;
        if let Some(l) = enc.text.layers {
            bert.num_hidden_layers = l.min(bert.num_hidden_layers);
        }
        check(
            "model.text_dim",
            model.text_dim,
            bert.hidden_size,
            "the text encoder",
        )?;
        let weights = resolve(&enc.text.weights);
        let layout = match &enc.text.key_prefix {
            Some(p) => KeyLayout::with_prefix(p),
            None => KeyLayout::detect(&weights)?,
        };
        let text = TextEncoder::new(vb.pp("text"), &bert)
            .map_err(|e| EncoderError::candle(&weights, e))?;
        TextEncoder::load_weights(&vars, "text", &weights, &layout)?;
        let tokenizer =
            TextTokenizer::from_file(&resolve(&enc.text.tokenizer), enc.text.max_tokens)?;
        let depth = DepthEncoder::new(vb.pp("depth"), &enc.depth)?;
        let net = StBooster::new(vb.pp("booster"), model)?;
        let mlm = MlmHead::new(vb.pp("mlm"), &bert, model, net.dropout())?;
        let goal_room = node_head(&vb, model, model.goal_room, "goal_room")?;
        let landmark = node_head(&vb, model, model.landmark, "landmark")?;
        Ok(Agent {
            mlm,
            goal_room,
            landmark,
            vars,
            net,
            rgb,
            depth,
            text,
            tokenizer,
            model_cfg: model.clone(),
            encoders_cfg: enc.clone(),
            device: device.clone(),
        })
    }

    /// The same architecture with every encoder freshly initialised instead of loaded: for timing
    /// configs whose pretrained weights are not on this machine (the paper's CLIP and LXMERT).
    /// `tokenizer` is any BERT-style `tokenizer.json`; `text` the text encoder's sizes.
    pub fn untrained(
        model: &ModelConfig,
        enc: &EncodersConfig,
        text: &BertConfig,
        tokenizer: &Path,
        device: &Device,
    ) -> Result<Agent> {
        use super::encoders::clip::ClipVision;
        use super::encoders::efficientnet::EfficientNetLite0;
        let frozen = VarMap::new();
        let fvb = VarBuilder::from_varmap(&frozen, DType::F32, device);
        let rgb: Box<dyn RgbEncoder> = match &enc.rgb {
            RgbEncoderConfig::EfficientnetLite0 { patch_stage, .. } => {
                Box::new(EfficientNetLite0::new(fvb, *patch_stage)?)
            }
            RgbEncoderConfig::Clip { config, .. } => Box::new(ClipVision::new(fvb, config)?),
        };
        let vars = VarMap::new();
        let vb = super::init::seeded_builder(&vars, INIT_SEED, DType::F32, device);
        let mut bert = text.clone();
        if let Some(l) = enc.text.layers {
            bert.num_hidden_layers = l.min(bert.num_hidden_layers);
        }
        // variables are drawn by name (seeded_builder), so the order of building does not matter
        let net = StBooster::new(vb.pp("booster"), model)?;
        Ok(Agent {
            mlm: MlmHead::new(vb.pp("mlm"), &bert, model, net.dropout())?,
            goal_room: node_head(&vb, model, model.goal_room, "goal_room")?,
            landmark: node_head(&vb, model, model.landmark, "landmark")?,
            text: TextEncoder::new(vb.pp("text"), &bert)?,
            tokenizer: TextTokenizer::from_file(tokenizer, enc.text.max_tokens)?,
            depth: DepthEncoder::new(vb.pp("depth"), &enc.depth)?,
            net,
            vars,
            rgb,
            model_cfg: model.clone(),
            encoders_cfg: enc.clone(),
            device: device.clone(),
        })
    }

    /// The config a checkpoint of this agent records.
    pub fn config_json(&self) -> String {
        serde_json::json!({ "model": self.model_cfg, "encoders": {
            "rgb": self.encoders_cfg.rgb, "depth": self.encoders_cfg.depth,
            "text_layers": self.encoders_cfg.text.layers, "text_max_tokens": self.encoders_cfg.text.max_tokens,
        }})
        .to_string()
    }

    pub fn save_checkpoint(&self, path: &Path) -> Result<()> {
        Ok(checkpoint::save(&self.vars, &self.config_json(), path)?)
    }

    /// Loads trained weights; refuses a checkpoint made with another config. `model.gah_use`
    /// is not compared: it says whether fine-tuning ran the GAH, and evaluation uses it either
    /// way (`eval --gah` decides); nor is `model.gah.delta`, the fusion weight (no weight
    /// depends on it: the GAH-weight analysis sets it at evaluation); nor is `model.mlm_context`, a pretraining task's input that
    /// navigation never reads (the language-to-vision layers it adds are left unread); nor
    /// `model.goal_room` and `model.landmark`, pretraining heads navigation never reads; nor
    /// `model.dropout`, which acts in training passes only and changes no weight.
    pub fn load_checkpoint(&self, path: &Path) -> Result<()> {
        Ok(checkpoint::load_starting(
            &self.vars,
            path,
            Some(&self.config_json()),
            &[
                "model.gah_use",
                "model.gah.delta",
                "model.mlm_context",
                "model.goal_room",
                "model.landmark",
                "model.dropout",
            ],
            &["goal_room.", "landmark."],
            &[],
        )?)
    }

    /// Loads the uniform mean of several checkpoints' weights, variable by variable (each file
    /// checked as [`Self::load_checkpoint`] checks one), summed in f64 in the order given and
    /// rounded once to f32: the stops of one run averaged, as fairseq's
    /// `average_checkpoints.py` does, to smooth the swings between them. A variable equal in
    /// every file (a frozen encoder) keeps its value bit for bit. Needs at least one path.
    pub fn load_average(&self, paths: &[PathBuf]) -> Result<()> {
        if paths.is_empty() {
            return Err(AgentError::Mismatch {
                field: "checkpoints".into(),
                value: 0,
                message: "averaging needs at least one".into(),
            });
        }
        let snapshot = || -> Result<Vec<(String, Vec<f32>)>> {
            let data = self.vars.data().lock().map_err(|_| {
                AgentError::Candle(candle_core::Error::Msg("the variables' lock".into()))
            })?;
            let mut v: Vec<(String, Vec<f32>)> = vec![];
            for (n, t) in data.iter() {
                v.push((n.clone(), t.as_tensor().flatten_all()?.to_vec1()?));
            }
            v.sort_by(|a, b| a.0.cmp(&b.0));
            Ok(v)
        };
        let mut sums: Vec<(String, Vec<f64>)> = vec![];
        for (i, path) in paths.iter().enumerate() {
            self.load_checkpoint(path)?;
            let snap = snapshot()?;
            if i == 0 {
                sums = snap
                    .into_iter()
                    .map(|(n, v)| (n, v.into_iter().map(f64::from).collect()))
                    .collect();
            } else {
                for ((_, acc), (_, v)) in sums.iter_mut().zip(snap) {
                    for (a, x) in acc.iter_mut().zip(v) {
                        *a += f64::from(x);
                    }
                }
            }
        }
        let n = paths.len() as f64;
        let data = self.vars.data().lock().map_err(|_| {
            AgentError::Candle(candle_core::Error::Msg("the variables' lock".into()))
        })?;
        for (name, acc) in sums {
            let Some(var) = data.get(&name) else {
                continue;
            };
            let mean: Vec<f32> = acc.into_iter().map(|s| (s / n) as f32).collect();
            let t = Tensor::from_vec(mean, var.as_tensor().shape(), &self.device)?;
            var.set(&t)?;
        }
        Ok(())
    }

    /// Loads the weights a training run starts from (`--init`): as [`Self::load_checkpoint`],
    /// and the ablation switches (`model.ablation`) may differ too, so that every variant of the
    /// ablation starts from the same trained waypoint predictor or pretraining; so may
    /// `model.mlm_context`, and MLM's language-to-vision layers (`mlm.graph.*`, `mlm.grid.*`,
    /// `mlm.to_text.*`) start fresh when the file has none; so may `model.goal_room` and
    /// `model.landmark`, whose heads (`goal_room.*`, `landmark.*`) start fresh the same way; so
    /// may `model.dropout`, and `model.step_ids` (a legacy-id checkpoint can start a run under
    /// the fixed ids: its step embeddings then learn them); so may `encoders.text.max_tokens`
    /// (no weight depends on it: MiniLM has 512 positions); so may `model.text_layers`, whose
    /// layers (`booster.text_layers.*`) start fresh when the file has none; so may
    /// `model.semantic_rooms`, whose room head and NE input start fresh the same way; so may
    /// `model.stop_room` (no weight depends on it). With `only` non-empty, only the
    /// variables under those prefixes are read (`--init-only booster.waypoint.`: a fresh policy
    /// over a trained waypoint predictor); the rest keep their built values.
    pub fn init_from(&self, path: &Path, only: &[String]) -> Result<()> {
        Ok(checkpoint::load_starting(
            &self.vars,
            path,
            Some(&self.config_json()),
            &[
                "model.gah_use",
                "model.gah.delta",
                "model.ablation",
                "model.mlm_context",
                "model.goal_room",
                "model.landmark",
                "model.dropout",
                "model.step_ids",
                "encoders.text_max_tokens",
                "model.text_layers",
                "model.semantic_rooms",
                "model.stop_room",
            ],
            &[
                "mlm.graph.",
                "mlm.grid.",
                "mlm.to_text.",
                "goal_room.",
                "landmark.",
                "booster.text_layers.",
                "booster.semantic_room.",
                "booster.mgaf.node_embedding.semantic.",
            ],
            only,
        )?)
    }

    /// Tokenises and encodes an instruction.
    pub fn encode_instruction(&self, instruction: &str) -> Result<EncodedText> {
        let batch = self.tokenizer.batch(&[instruction], &self.device)?;
        let tokens = self
            .text
            .forward(&batch.ids, Some(&batch.type_ids), &batch.mask)?;
        Ok(EncodedText {
            tokens,
            mask: batch.mask,
            rooms: super::semantic::room_mentions(instruction),
        })
    }

    /// Runs the encoders on a panorama seen at `pose`.
    pub fn observe(&self, pano: &Panorama, pose: Pose) -> Result<Observation> {
        let (v, h, w, _) = pano.rgb.dim();
        // the panorama buffer is contiguous (Panorama::new); copy element-wise only if not
        let rgb = match pano.rgb.as_slice() {
            Some(px) => Tensor::from_slice(px, (v, h, w, 3), &self.device)?,
            None => Tensor::from_vec(
                pano.rgb.iter().copied().collect::<Vec<u8>>(),
                (v, h, w, 3),
                &self.device,
            )?,
        };
        let feats = self.rgb.encode_u8(&rgb)?;
        let (_, p, _, _) = feats.patches.dims4()?;
        let (_, dh, dw) = pano.depth.dim();
        let depth_v: Vec<f32> = pano.depth.iter().copied().collect();
        let depth_t = Tensor::from_slice(&depth_v, (v, dh, dw), &self.device)?;
        let d = self.depth.encode_metres(&depth_t)?;
        Ok(Observation {
            pose,
            rgb_global: feats.global,
            rgb_patches: feats.patches.flatten_all()?.to_vec1()?,
            patch_grid: p,
            depth: d.global,
            pooled_depth: avg_pool_depth(&depth_v, dh, dw, p)?,
            rooms: None,
        })
    }

    /// The depth features `[12, depth_dim]` of a panorama (the waypoint predictor's input).
    pub fn observe_depth(&self, pano: &Panorama) -> Result<Tensor> {
        let (v, dh, dw) = pano.depth.dim();
        let depth_v: Vec<f32> = pano.depth.iter().copied().collect();
        let depth_t = Tensor::from_vec(depth_v, (v, dh, dw), &self.device)?;
        Ok(self.depth.encode_metres(&depth_t)?.global)
    }

    /// A new episode: empty maps and the encoded instruction.
    pub fn start(&self, instruction: &str) -> Result<(Memory, EncodedText)> {
        Ok((self.net.memory(), self.encode_instruction(instruction)?))
    }

    /// One decision on a rendered panorama with [`super::booster::DecideOptions`] (oracle
    /// candidates, a perturbation of the candidates).
    pub fn decide_with(
        &self,
        mem: &mut Memory,
        text: &EncodedText,
        pano: &Panorama,
        pose: Pose,
        opts: super::booster::DecideOptions,
    ) -> Result<(Decision, PassOutput)> {
        let obs = self.observe(pano, pose)?;
        Ok(self.net.decide_with(mem, text, &obs, opts)?)
    }

    /// One decision of Algorithm 1 on a rendered panorama.
    pub fn decide(
        &self,
        mem: &mut Memory,
        text: &EncodedText,
        pano: &Panorama,
        pose: Pose,
        gah: super::booster::GahMode,
    ) -> Result<(Decision, PassOutput)> {
        let obs = self.observe(pano, pose)?;
        Ok(self.net.decide(mem, text, &obs, gah)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Inputs resolve by one rule and a missing one stays as the user wrote it.
    #[test]
    fn an_input_path_resolves_by_one_rule_and_a_missing_one_is_kept_as_given() {
        // the repository's models/ from any working directory (the test binary is under target/)
        let r = resolve(Path::new("configs/cpu.toml"));
        assert!(r.is_file(), "{}", r.display());
        let missing = Path::new("no/such/file.safetensors");
        assert_eq!(resolve(missing), missing);
        let abs = Path::new("/no/such/abs");
        assert_eq!(resolve(abs), abs);
    }
}
