//! GCMT, the grid-based cross-modal transformer (paper Eq. GCMT; BEVBert): `M̃ = GCMT(CE(M_t), I)`.
//! CE adds to every cell an embedding of its position `(cos, sin, r/(U/2))` and of its
//! navigability type (holds a current candidate or not); the layers cross-attend to the
//! instruction and self-attend over the cells.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Embedding, VarBuilder};

use super::nn::{
    bert_embedding, cross_modal_stack, stack_text_keys, CrossModalLayer, Dropout, Keys, LinearLn,
};
use super::ModelConfig;

/// CE: cell embedding.
#[derive(Debug, Clone)]
pub struct CellEmbedding {
    pos: LinearLn,
    nav: Embedding,
}

impl CellEmbedding {
    pub fn new(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        Ok(CellEmbedding {
            pos: LinearLn::new(vb.pp("position"), 3, cfg.hidden, cfg.layer_norm_eps)?,
            nav: bert_embedding(2, cfg.hidden, vb.pp("nav_type"))?,
        })
    }

    /// `cells: [b, C, h]`, `pos: [C, 3]`, `nav: [b · C]` row-major (1 = a current candidate's
    /// cell).
    pub fn forward(&self, cells: &Tensor, pos: &Tensor, nav: &[u32]) -> Result<Tensor> {
        let (b, c, _) = cells.dims3()?;
        if nav.len() != b * c {
            candle_core::bail!(
                "cell embedding: {} navigability types for {b} × {c} cells",
                nav.len()
            );
        }
        let t = self
            .nav
            .forward(&Tensor::from_slice(nav, (b, c), cells.device())?)?;
        cells + t.broadcast_add(&self.pos.forward(pos)?)?
    }
}

#[derive(Debug, Clone)]
pub struct Gcmt {
    layers: Vec<CrossModalLayer>,
}

impl Gcmt {
    pub fn new(vb: VarBuilder, cfg: &ModelConfig, dropout: &Dropout) -> Result<Self> {
        Ok(Gcmt {
            layers: (0..cfg.gcmt_layers)
                .map(|i| {
                    CrossModalLayer::new(
                        vb.pp("layer").pp(i),
                        cfg.hidden,
                        cfg.heads,
                        cfg.ffn,
                        cfg.layer_norm_eps,
                        dropout,
                    )
                })
                .collect::<Result<_>>()?,
        })
    }

    pub fn layers(&self) -> &[CrossModalLayer] {
        &self.layers
    }

    /// Every layer's cross-attention keys and values of `text: [b, L, h]`.
    pub fn text_keys(&self, text: &Tensor) -> Result<Vec<Keys>> {
        stack_text_keys(&self.layers, text)
    }

    /// `cells: [b, C, h]` (after CE), `text: [b, L, h]` → `[b, C, h]`. `keys`: the text's keys
    /// and values per layer ([`Gcmt::text_keys`] of `text`), else projected here.
    pub fn forward(
        &self,
        cells: &Tensor,
        text: &Tensor,
        text_mask: Option<&Tensor>,
        keys: Option<&[Keys]>,
    ) -> Result<Tensor> {
        cross_modal_stack("gcmt", &self.layers, cells, text, text_mask, keys, None)
    }
}
