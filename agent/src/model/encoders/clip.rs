//! The CLIP vision tower (Radford et al., "Learning Transferable Visual Models From Natural
//! Language Supervision", 2021), the paper's RGB encoder (ViT-B/16), loaded from a user's Hugging
//! Face safetensors (`CLIPModel` or `CLIPVisionModel`). Frozen.
//!
//! Pre-norm ViT: patch embedding (a p×p/p conv without bias), a class token, learned position
//! embeddings, `pre_layrnorm`, `num_hidden_layers` × (LN → MHA → residual, LN → MLP with
//! quick-GELU → residual), `post_layernorm`. Global feature = `post_layernorm(CLS)` (768 for
//! ViT-B/16, HF's `pooler_output`, before the text-aligned projection); patches = the
//! `post_layernorm`ed patch tokens as a `G×G` grid (14×14 at 224² with p = 16). Inputs of another
//! size get bilinearly interpolated position embeddings (the side must be a multiple of p).
//!
//! Keys under `vision_model.`: `embeddings.patch_embedding.weight`, `embeddings.class_embedding`,
//! `embeddings.position_embedding.weight`, `pre_layrnorm.{weight,bias}` (sic),
//! `encoder.layers.{i}.self_attn.{q_proj,k_proj,v_proj,out_proj}.{weight,bias}`,
//! `encoder.layers.{i}.layer_norm{1,2}.{weight,bias}`, `encoder.layers.{i}.mlp.{fc1,fc2}.*`,
//! `post_layernorm.{weight,bias}`.

use std::path::Path;

use candle_core::{Module, Result, Tensor};
use candle_nn::{layer_norm, LayerNorm, VarBuilder};

use crate::model::nn::{linear, Linear};
use serde::{Deserialize, Serialize};

use super::{build_frozen, EncoderError, Normalisation, RgbDims, RgbEncoder, RgbFeatures};

/// The key prefix of the vision tower in HF's CLIP checkpoints.
pub const DEFAULT_PREFIX: &str = "vision_model";

/// Sizes of a CLIP vision tower (HF's `vision_config`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClipVisionConfig {
    pub hidden_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub intermediate_size: usize,
    /// patch side in pixels
    pub patch_size: usize,
    /// training resolution (the position-embedding grid is `image_size / patch_size`)
    pub image_size: usize,
    pub layer_norm_eps: f64,
}

impl ClipVisionConfig {
    /// ViT-B/16 at 224² (`openai/clip-vit-base-patch16`).
    pub fn vit_b16() -> Self {
        ClipVisionConfig {
            hidden_size: 768,
            num_hidden_layers: 12,
            num_attention_heads: 12,
            intermediate_size: 3072,
            patch_size: 16,
            image_size: 224,
            layer_norm_eps: 1e-5,
        }
    }

    fn grid(&self) -> usize {
        self.image_size / self.patch_size
    }
}

fn quick_gelu(x: &Tensor) -> Result<Tensor> {
    x * candle_nn::ops::sigmoid(&(x * 1.702)?)?
}

#[derive(Debug, Clone)]
struct ClipLayer {
    q: Linear,
    k: Linear,
    v: Linear,
    out: Linear,
    ln1: LayerNorm,
    ln2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    heads: usize,
}

impl ClipLayer {
    fn new(vb: VarBuilder, c: &ClipVisionConfig) -> Result<Self> {
        let h = c.hidden_size;
        let a = vb.pp("self_attn");
        Ok(ClipLayer {
            q: linear(h, h, a.pp("q_proj"))?,
            k: linear(h, h, a.pp("k_proj"))?,
            v: linear(h, h, a.pp("v_proj"))?,
            out: linear(h, h, a.pp("out_proj"))?,
            ln1: layer_norm(h, c.layer_norm_eps, vb.pp("layer_norm1"))?,
            ln2: layer_norm(h, c.layer_norm_eps, vb.pp("layer_norm2"))?,
            fc1: linear(h, c.intermediate_size, vb.pp("mlp").pp("fc1"))?,
            fc2: linear(c.intermediate_size, h, vb.pp("mlp").pp("fc2"))?,
            heads: c.num_attention_heads,
        })
    }

    /// `[n, L, h]` → `[n, L, h]`
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (n, l, h) = x.dims3()?;
        let hd = h / self.heads;
        let y = self.ln1.forward(x)?;
        let split = |t: Tensor| -> Result<Tensor> {
            t.reshape((n, l, self.heads, hd))?
                .transpose(1, 2)?
                .contiguous()
        };
        let q = split((self.q.forward(&y)? * (hd as f64).powf(-0.5))?)?;
        let k = split(self.k.forward(&y)?)?;
        let v = split(self.v.forward(&y)?)?;
        let att = candle_nn::ops::softmax_last_dim(&q.matmul(&k.t()?)?)?;
        let o = att.matmul(&v)?.transpose(1, 2)?.reshape((n, l, h))?;
        let x = (x + self.out.forward(&o)?)?;
        let y = self
            .fc2
            .forward(&quick_gelu(&self.fc1.forward(&self.ln2.forward(&x)?)?)?)?;
        x + y
    }
}

/// The CLIP vision tower, frozen.
#[derive(Debug, Clone)]
pub struct ClipVision {
    /// `[3·p·p, hidden]`: the patch conv as a matrix over (channel, row, column) patches
    patch_w: Tensor,
    class: Tensor,
    /// `[1 + G², hidden]`
    pos: Tensor,
    pre_ln: LayerNorm,
    layers: Vec<ClipLayer>,
    post_ln: LayerNorm,
    cfg: ClipVisionConfig,
}

impl ClipVision {
    /// Builds the tower from a `VarBuilder` positioned at the tower (`vision_model`).
    pub fn new(vb: VarBuilder, cfg: &ClipVisionConfig) -> Result<Self> {
        let (h, p) = (cfg.hidden_size, cfg.patch_size);
        if !h.is_multiple_of(cfg.num_attention_heads) || !cfg.image_size.is_multiple_of(p) {
            candle_core::bail!("inconsistent CLIP config {cfg:?}");
        }
        let e = vb.pp("embeddings");
        let conv = e.get((h, 3, p, p), "patch_embedding.weight")?;
        let patch_w = conv.reshape((h, 3 * p * p))?.t()?.contiguous()?;
        let g = cfg.grid();
        let layers = (0..cfg.num_hidden_layers)
            .map(|i| ClipLayer::new(vb.pp(format!("encoder.layers.{i}")), cfg))
            .collect::<Result<Vec<_>>>()?;
        Ok(ClipVision {
            patch_w,
            class: e.get(h, "class_embedding")?,
            pos: e.get((g * g + 1, h), "position_embedding.weight")?,
            pre_ln: layer_norm(h, cfg.layer_norm_eps, vb.pp("pre_layrnorm"))?,
            layers,
            post_ln: layer_norm(h, cfg.layer_norm_eps, vb.pp("post_layernorm"))?,
            cfg: cfg.clone(),
        })
    }

    /// Loads the tower from `file` with keys under `prefix` (usually [`DEFAULT_PREFIX`]).
    pub fn load(
        file: &Path,
        cfg: &ClipVisionConfig,
        prefix: &str,
        dev: &candle_core::Device,
    ) -> std::result::Result<Self, EncoderError> {
        build_frozen(file, dev, |vb| {
            let vb = if prefix.is_empty() { vb } else { vb.pp(prefix) };
            Self::new(vb, cfg)
        })
    }

    pub fn config(&self) -> &ClipVisionConfig {
        &self.cfg
    }

    /// Position embeddings of the patch tokens for a `gh × gw` grid: `[gh·gw, hidden]`.
    fn patch_positions(&self, gh: usize, gw: usize) -> Result<Tensor> {
        let (g, h) = (self.cfg.grid(), self.cfg.hidden_size);
        let grid = self.pos.narrow(0, 1, g * g)?;
        if (gh, gw) == (g, g) {
            return Ok(grid);
        }
        grid.reshape((1, g, g, h))?
            .permute((0, 3, 1, 2))?
            .upsample_bilinear2d(gh, gw, false)?
            .permute((0, 2, 3, 1))?
            .reshape((gh * gw, h))
    }

    /// Patch embedding: `[n, 3, H, W]` → `[n, gh·gw, hidden]`.
    fn embed_patches(&self, images: &Tensor) -> Result<Tensor> {
        let (n, c, hh, ww) = images.dims4()?;
        let p = self.cfg.patch_size;
        if c != 3 || hh % p != 0 || ww % p != 0 {
            candle_core::bail!(
                "CLIP input must be [n, 3, H, W] with H, W multiples of {p}, got {:?}",
                images.dims()
            );
        }
        let (gh, gw) = (hh / p, ww / p);
        images
            .reshape((n, 3, gh, p, gw, p))?
            .permute((0, 2, 4, 1, 3, 5))?
            .reshape((n * gh * gw, 3 * p * p))?
            .matmul(&self.patch_w)?
            .reshape((n, gh * gw, ()))
    }
}

impl RgbEncoder for ClipVision {
    fn forward(&self, images: &Tensor) -> Result<RgbFeatures> {
        let (n, _, hh, ww) = images.dims4()?;
        let p = self.cfg.patch_size;
        let (gh, gw) = (hh / p, ww / p);
        let h = self.cfg.hidden_size;
        let patches = self
            .embed_patches(images)?
            .broadcast_add(&self.patch_positions(gh, gw)?)?;
        let cls = (&self.class + self.pos.get(0)?)?
            .reshape((1, 1, h))?
            .repeat((n, 1, 1))?;
        let mut x = self.pre_ln.forward(&Tensor::cat(&[cls, patches], 1)?)?;
        for layer in &self.layers {
            x = layer.forward(&x)?;
        }
        let x = self.post_ln.forward(&x)?;
        Ok(RgbFeatures {
            global: x.narrow(1, 0, 1)?.squeeze(1)?,
            patches: x.narrow(1, 1, gh * gw)?.reshape((n, gh, gw, h))?,
        })
    }

    fn dims(&self) -> RgbDims {
        RgbDims {
            global: self.cfg.hidden_size,
            patch: self.cfg.hidden_size,
        }
    }

    fn patch_grid(&self, h: usize, w: usize) -> (usize, usize) {
        (h / self.cfg.patch_size, w / self.cfg.patch_size)
    }

    fn normalisation(&self) -> Normalisation {
        Normalisation::CLIP
    }
}

#[cfg(test)]
mod tests {
    use super::super::test_util::*;
    use super::*;
    use candle_core::{DType, Device};
    use std::collections::HashMap;

    fn tiny() -> ClipVisionConfig {
        ClipVisionConfig {
            hidden_size: 16,
            num_hidden_layers: 2,
            num_attention_heads: 4,
            intermediate_size: 32,
            patch_size: 4,
            image_size: 16,
            layer_norm_eps: 1e-5,
        }
    }

    /// A random tiny CLIPModel checkpoint in HF's key layout (with a text tower beside it).
    fn checkpoint(dev: &Device) -> HashMap<String, Tensor> {
        let c = tiny();
        let (h, f) = (c.hidden_size, c.intermediate_size);
        let mut t = HashMap::new();
        let mut put = |k: &str, shape: &[usize]| {
            t.insert(
                format!("vision_model.{k}"),
                Tensor::randn(0f32, 0.2, shape, dev).unwrap(),
            );
        };
        put("embeddings.patch_embedding.weight", &[h, 3, 4, 4]);
        put("embeddings.class_embedding", &[h]);
        put("embeddings.position_embedding.weight", &[17, h]);
        for ln in ["pre_layrnorm", "post_layernorm"] {
            put(&format!("{ln}.weight"), &[h]);
            put(&format!("{ln}.bias"), &[h]);
        }
        for i in 0..c.num_hidden_layers {
            let l = format!("encoder.layers.{i}");
            for proj in ["q_proj", "k_proj", "v_proj", "out_proj"] {
                put(&format!("{l}.self_attn.{proj}.weight"), &[h, h]);
                put(&format!("{l}.self_attn.{proj}.bias"), &[h]);
            }
            for ln in ["layer_norm1", "layer_norm2"] {
                put(&format!("{l}.{ln}.weight"), &[h]);
                put(&format!("{l}.{ln}.bias"), &[h]);
            }
            put(&format!("{l}.mlp.fc1.weight"), &[f, h]);
            put(&format!("{l}.mlp.fc1.bias"), &[f]);
            put(&format!("{l}.mlp.fc2.weight"), &[h, f]);
            put(&format!("{l}.mlp.fc2.bias"), &[h]);
        }
        t.insert(
            "text_model.embeddings.token_embedding.weight".into(),
            Tensor::zeros((10, 8), DType::F32, dev).unwrap(),
        );
        t.insert(
            "visual_projection.weight".into(),
            Tensor::zeros((8, h), DType::F32, dev).unwrap(),
        );
        t
    }

    #[test]
    fn loads_a_tiny_checkpoint_and_gives_cls_and_patch_grid() {
        let dir = tempfile::tempdir().unwrap();
        let dev = Device::Cpu;
        let file = write_checkpoint(dir.path(), "clip.safetensors", &checkpoint(&dev));
        let clip = ClipVision::load(&file, &tiny(), DEFAULT_PREFIX, &dev).unwrap();
        let x = Tensor::randn(0f32, 1.0, (3, 3, 16, 16), &dev).unwrap();
        let f = clip.forward(&x).unwrap();
        assert_eq!(f.global.dims(), &[3, 16]);
        assert_eq!(f.patches.dims(), &[3, 4, 4, 16]);
        assert_eq!(clip.patch_grid(224, 224), (56, 56));
        // another input size interpolates the position grid
        let f = clip
            .forward(&Tensor::randn(0f32, 1.0, (1, 3, 8, 12), &dev).unwrap())
            .unwrap();
        assert_eq!(f.patches.dims(), &[1, 2, 3, 16]);
        // views are independent: the batch does not mix them
        let one = clip.forward(&x.narrow(0, 1, 1).unwrap()).unwrap();
        let all = clip.forward(&x).unwrap();
        let d = (one.global - all.global.narrow(0, 1, 1).unwrap())
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap();
        assert!(d.to_scalar::<f32>().unwrap() < 1e-5);
    }

    #[test]
    fn patch_embedding_equals_the_strided_convolution() {
        let dir = tempfile::tempdir().unwrap();
        let dev = Device::Cpu;
        let t = checkpoint(&dev);
        let conv = t["vision_model.embeddings.patch_embedding.weight"].clone();
        let file = write_checkpoint(dir.path(), "clip.safetensors", &t);
        let clip = ClipVision::load(&file, &tiny(), DEFAULT_PREFIX, &dev).unwrap();
        let x = Tensor::randn(0f32, 1.0, (2, 3, 16, 8), &dev).unwrap();
        let ours = clip.embed_patches(&x).unwrap();
        let reference = x
            .conv2d(&conv, 0, 4, 1, 1)
            .unwrap()
            .flatten_from(2)
            .unwrap()
            .transpose(1, 2)
            .unwrap();
        let d = (ours - reference)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap();
        assert!(d.to_scalar::<f32>().unwrap() < 1e-5);
    }

    #[test]
    fn native_size_positions_are_not_interpolated_and_interpolation_is_smooth() {
        let dir = tempfile::tempdir().unwrap();
        let dev = Device::Cpu;
        let t = checkpoint(&dev);
        let pos = t["vision_model.embeddings.position_embedding.weight"].clone();
        let file = write_checkpoint(dir.path(), "clip.safetensors", &t);
        let clip = ClipVision::load(&file, &tiny(), DEFAULT_PREFIX, &dev).unwrap();
        let same = clip.patch_positions(4, 4).unwrap();
        let d = (same - pos.narrow(0, 1, 16).unwrap())
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap();
        assert_eq!(d.to_scalar::<f32>().unwrap(), 0.0);
        // upsampling to 8×8 keeps values within the original range
        let up = clip.patch_positions(8, 8).unwrap();
        let (lo, hi) = (
            pos.min_all().unwrap().to_scalar::<f32>().unwrap(),
            pos.max_all().unwrap().to_scalar::<f32>().unwrap(),
        );
        let (ulo, uhi) = (
            up.min_all().unwrap().to_scalar::<f32>().unwrap(),
            up.max_all().unwrap().to_scalar::<f32>().unwrap(),
        );
        assert!(ulo >= lo - 1e-6 && uhi <= hi + 1e-6);
    }

    #[test]
    fn loader_rejects_missing_and_misshaped_tensors() {
        let dir = tempfile::tempdir().unwrap();
        let dev = Device::Cpu;
        let mut t = checkpoint(&dev);
        t.remove("vision_model.encoder.layers.1.mlp.fc2.bias");
        let file = write_checkpoint(dir.path(), "missing.safetensors", &t);
        let err = ClipVision::load(&file, &tiny(), DEFAULT_PREFIX, &dev).unwrap_err();
        assert_names(err, "vision_model.encoder.layers.1.mlp.fc2.bias", &file);

        let mut t = checkpoint(&dev);
        t.insert(
            "vision_model.embeddings.position_embedding.weight".into(),
            Tensor::zeros((50, 16), DType::F32, &dev).unwrap(),
        );
        let file = write_checkpoint(dir.path(), "misshaped.safetensors", &t);
        let err = ClipVision::load(&file, &tiny(), DEFAULT_PREFIX, &dev).unwrap_err();
        assert!(err.to_string().contains("[17, 16]"), "{err}");
        assert_names(
            err,
            "vision_model.embeddings.position_embedding.weight",
            &file,
        );

        // a wrong prefix is named, with a hint
        let file = write_checkpoint(dir.path(), "ok.safetensors", &checkpoint(&dev));
        let err = ClipVision::load(&file, &tiny(), "clip.vision", &dev).unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.contains("clip.vision.embeddings.patch_embedding.weight") && msg.contains("prefix"),
            "{msg}"
        );
    }
}
