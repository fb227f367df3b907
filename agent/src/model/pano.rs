//! The panorama encoder (ETPNav): per view `LN(Linear(rgb)) + LN(Linear(depth)) +
//! LN(Linear(angle))`, then a small transformer across the 12 views, giving the view embeddings
//! that the topological map's nodes are made of (visited node: their mean; ghost: the view
//! facing it).

use candle_core::{Device, Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::nn::{BertLayer, Dropout, LinearLn};
use super::ModelConfig;

/// Per-view angle feature `[sin θ, cos θ, sin φ, cos φ]` (heading θ = 30°·i counter-clockwise,
/// elevation φ = 0), `[12, 4]`.
pub fn view_angle_features(device: &Device) -> Result<Tensor> {
    let mut v = Vec::with_capacity(48);
    for i in 0..12 {
        let t = (30.0 * i as f32).to_radians();
        v.extend_from_slice(&[t.sin(), t.cos(), 0.0, 1.0]);
    }
    Tensor::from_vec(v, (12, 4), device)
}

#[derive(Debug, Clone)]
pub struct PanoEncoder {
    rgb: LinearLn,
    depth: LinearLn,
    angle: LinearLn,
    layers: Vec<BertLayer>,
}

impl PanoEncoder {
    pub fn new(vb: VarBuilder, cfg: &ModelConfig, dropout: &Dropout) -> Result<Self> {
        let h = cfg.hidden;
        let eps = cfg.layer_norm_eps;
        Ok(PanoEncoder {
            rgb: LinearLn::new(vb.pp("rgb"), cfg.rgb_global_dim, h, eps)?,
            depth: LinearLn::new(vb.pp("depth"), cfg.depth_dim, h, eps)?,
            angle: LinearLn::new(vb.pp("angle"), 4, h, eps)?,
            layers: (0..cfg.pano_layers)
                .map(|i| BertLayer::new(vb.pp("layer").pp(i), h, cfg.heads, cfg.ffn, eps, dropout))
                .collect::<Result<_>>()?,
        })
    }

    /// `rgb: [b, 12, Dg]`, `depth: [b, 12, Dd]` → view embeddings `[b, 12, h]`.
    pub fn forward(&self, rgb: &Tensor, depth: &Tensor) -> Result<Tensor> {
        let (b, v, _) = rgb.dims3()?;
        let ang = view_angle_features(rgb.device())?
            .unsqueeze(0)?
            .expand((b, v, 4))?;
        let mut x =
            ((self.rgb.forward(rgb)? + self.depth.forward(depth)?)? + self.angle.forward(&ang)?)?;
        for l in &self.layers {
            x = l.forward(&x, None)?;
        }
        Ok(x)
    }
}
