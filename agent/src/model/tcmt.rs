//! TCMT, the topology-based cross-modal transformer (paper Eq. TCMT; ETPNav's graph-aware
//! self-attention): `G̃^f = TCMT(NE(G^f), I)`. Per layer: cross-attention to the instruction,
//! self-attention over nodes whose logits get the graph bias `w·D_ij/30 + b` (D: shortest-path
//! distances on the graph; w, b learnable scalars shared by every layer and head), FFN.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Embedding, VarBuilder};

use super::nn::{
    bert_embedding, cross_modal_stack, stack_text_keys, CrossModalLayer, Dropout, Keys, LinearLn,
};
use super::ModelConfig;

/// NE: node embedding = features + step embedding + LN(Linear(7-d position feature)).
#[derive(Debug, Clone)]
pub struct NodeEmbedding {
    step: Embedding,
    pos: LinearLn,
    /// `LN(Linear(room channel → h))` (`model.semantic_rooms`).
    semantic: Option<LinearLn>,
    max_step: usize,
}

impl NodeEmbedding {
    pub fn new(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        Ok(NodeEmbedding {
            step: bert_embedding(cfg.max_step_embeddings, cfg.hidden, vb.pp("step"))?,
            pos: LinearLn::new(vb.pp("position"), 7, cfg.hidden, cfg.layer_norm_eps)?,
            semantic: if cfg.semantic_rooms {
                Some(LinearLn::new(
                    vb.pp("semantic"),
                    super::semantic::FEATURES,
                    cfg.hidden,
                    cfg.layer_norm_eps,
                )?)
            } else {
                None
            },
            max_step: cfg.max_step_embeddings,
        })
    }

    /// `x: [b, N, h]`, `steps: [b · N]` row-major (clamped to the table), `pos: [b, N, 7]`,
    /// `semantic`: the room channel's `[b, N, FEATURES]` (added when the model has the channel).
    pub fn forward(
        &self,
        x: &Tensor,
        steps: &[u32],
        pos: &Tensor,
        semantic: Option<&Tensor>,
    ) -> Result<Tensor> {
        let ids: Vec<u32> = steps
            .iter()
            .map(|&s| s.min(self.max_step as u32 - 1))
            .collect();
        let (b, n, _) = x.dims3()?;
        if ids.len() != b * n {
            candle_core::bail!("node embedding: {} step ids for {b} × {n} nodes", ids.len());
        }
        let s = self
            .step
            .forward(&Tensor::from_vec(ids, (b, n), x.device())?)?;
        let mut e = ((x + s)? + self.pos.forward(pos)?)?;
        if let (Some(l), Some(z)) = (&self.semantic, semantic) {
            e = (e + l.forward(z)?)?;
        }
        e.contiguous()
    }
}

#[derive(Debug, Clone)]
pub struct Tcmt {
    layers: Vec<CrossModalLayer>,
    dist_w: Tensor,
    dist_b: Tensor,
}

impl Tcmt {
    pub fn new(vb: VarBuilder, cfg: &ModelConfig, dropout: &Dropout) -> Result<Self> {
        let layers = (0..cfg.tcmt_layers)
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
            .collect::<Result<_>>()?;
        Ok(Tcmt {
            layers,
            dist_w: vb.get_with_hints(1, "distance_weight", candle_nn::Init::Const(-1.0))?,
            dist_b: vb.get_with_hints(1, "distance_bias", candle_nn::Init::Const(0.0))?,
        })
    }

    pub fn layers(&self) -> &[CrossModalLayer] {
        &self.layers
    }

    /// The graph bias `w·D/30 + b`, `dist: [b, N, N]` → `[b, 1, N, N]`.
    pub fn graph_bias(&self, dist: &Tensor) -> Result<Tensor> {
        (dist / 30.0)?
            .broadcast_mul(&self.dist_w)?
            .broadcast_add(&self.dist_b)?
            .unsqueeze(1)
    }

    /// Every layer's cross-attention keys and values of `text: [b, L, h]`.
    pub fn text_keys(&self, text: &Tensor) -> Result<Vec<Keys>> {
        stack_text_keys(&self.layers, text)
    }

    /// `nodes: [b, N, h]` (after NE), `text: [b, L, h]`, `text_mask` additive `[b, 1, 1, L]`,
    /// `dist: [b, N, N]`, `node_mask` additive `[b, 1, 1, N]` → `[b, N, h]`. `keys`: the text's
    /// keys and values per layer ([`Tcmt::text_keys`] of `text`), else projected here.
    pub fn forward(
        &self,
        nodes: &Tensor,
        text: &Tensor,
        text_mask: Option<&Tensor>,
        dist: &Tensor,
        node_mask: Option<&Tensor>,
        keys: Option<&[Keys]>,
    ) -> Result<Tensor> {
        let mut bias = self.graph_bias(dist)?;
        if let Some(m) = node_mask {
            bias = bias.broadcast_add(m)?;
        }
        cross_modal_stack(
            "tcmt",
            &self.layers,
            nodes,
            text,
            text_mask,
            keys,
            Some(&bias),
        )
    }
}
