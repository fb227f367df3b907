//! The heads the agent builds beside the navigation network: BERT's MLM head with the
//! language-to-vision layers of the paper's Eq. MLM ([`MlmHead`], trained by pretraining's MLM,
//! [`crate::train::mlm`]) and the node heads of goal-room prediction and landmark grounding
//! ([`NodeHead`], [`crate::train::goal_room`], [`crate::train::landmark`]). Navigation never
//! reads them; they live in the model layer because [`crate::model::agent::Agent`] builds and
//! checkpoints them, and the training tasks that score them sit above.

use candle_core::{Tensor, D};
use candle_nn::{Module, VarBuilder};

use crate::model::{MlmContext, ModelConfig};

/// The language side of one cross-modal layer (DUET's `forward_lang2visn`): the text attends to
/// the map through the layer's own cross-attention (shared, as in LXMERT), then self-attention
/// over the text and an FFN of its own.
#[derive(Debug, Clone)]
struct LanguageLayer {
    self_attn: crate::model::nn::AttentionBlock,
    ffn: crate::model::nn::FeedForward,
}

impl LanguageLayer {
    fn new(
        vb: candle_nn::VarBuilder,
        cfg: &ModelConfig,
        dropout: &crate::model::nn::Dropout,
    ) -> candle_core::Result<Self> {
        let (h, eps) = (cfg.hidden, cfg.layer_norm_eps);
        Ok(LanguageLayer {
            self_attn: crate::model::nn::AttentionBlock::new(
                vb.pp("attention"),
                h,
                cfg.heads,
                h,
                eps,
                dropout,
            )?,
            ffn: crate::model::nn::FeedForward::new(vb, h, cfg.ffn, eps, dropout)?,
        })
    }

    fn forward(
        &self,
        cross: &crate::model::nn::CrossModalLayer,
        text: &Tensor,
        text_mask: Option<&Tensor>,
        map: &Tensor,
    ) -> candle_core::Result<Tensor> {
        use candle_core::Module;
        let x = cross.cross_attend(text, map, None)?;
        let x = self.self_attn.forward(&x, &x, text_mask)?;
        self.ffn.forward(&x)
    }
}

/// BERT's MLM head: dense + GELU + LayerNorm, then scores against the word embeddings (tied) plus
/// a per-word bias. With `model.mlm_context = "maps"` it first runs the language-to-vision pass:
/// one [`LanguageLayer`] per TCMT layer over `G̃^f` and one per GCMT layer over `M̃^f`, the two
/// results summed (DUET sums its global and local passes).
#[derive(Debug, Clone)]
pub struct MlmHead {
    dense: crate::model::nn::Linear,
    ln: crate::model::nn::LayerNorm,
    bias: Tensor,
    /// `maps` with `model.hidden` ≠ the text encoder's size: back to the word embeddings' size.
    to_text: Option<crate::model::nn::Linear>,
    graph_layers: Vec<LanguageLayer>,
    grid_layers: Vec<LanguageLayer>,
}

impl MlmHead {
    pub fn new(
        vb: candle_nn::VarBuilder,
        bert: &crate::model::encoders::text::BertConfig,
        model: &ModelConfig,
        dropout: &crate::model::nn::Dropout,
    ) -> candle_core::Result<Self> {
        let h = bert.hidden_size;
        let maps = model.mlm_context == MlmContext::Maps;
        let layers = |name: &str, n: usize| -> candle_core::Result<Vec<LanguageLayer>> {
            if !maps {
                return Ok(vec![]);
            }
            (0..n)
                .map(|i| LanguageLayer::new(vb.pp(name).pp(i), model, dropout))
                .collect()
        };
        Ok(MlmHead {
            dense: crate::model::nn::linear(h, h, vb.pp("dense"))?,
            ln: crate::model::nn::LayerNorm::new(vb.pp("ln"), h, bert.layer_norm_eps)?,
            bias: vb.get_with_hints(bert.vocab_size, "bias", candle_nn::Init::Const(0.0))?,
            to_text: if maps && model.hidden != h {
                Some(crate::model::nn::linear(model.hidden, h, vb.pp("to_text"))?)
            } else {
                None
            },
            graph_layers: layers("graph", model.tcmt_layers)?,
            grid_layers: layers("grid", model.gcmt_layers)?,
        })
    }

    /// `hidden: [n, h]` → word scores `[n, vocab]`.
    pub fn forward(&self, hidden: &Tensor, words: &Tensor) -> candle_core::Result<Tensor> {
        use candle_core::Module;
        let x = self
            .ln
            .forward(&super::kernels::gelu_erf(&self.dense.forward(hidden)?)?)?;
        x.matmul(&words.t()?)?.broadcast_add(&self.bias)
    }

    /// The language-to-vision pass of `maps`: `text: [1, L, hidden]` (additive mask
    /// `[1, 1, 1, L]`), `graph` `G̃^f: [1, N, hidden]`, `grid` `M̃^f: [1, C, hidden]` →
    /// `[1, L, h]` at the text encoder's size `h` (what [`Self::forward`] scores).
    pub fn language_to_maps(
        &self,
        mgaf: &crate::model::mgaf::Mgaf,
        text: &Tensor,
        text_mask: Option<&Tensor>,
        graph: &Tensor,
        grid: &Tensor,
    ) -> candle_core::Result<Tensor> {
        let mut g = text.clone();
        for (l, cross) in self.graph_layers.iter().zip(mgaf.tcmt().layers()) {
            g = l.forward(cross, &g, text_mask, graph)?;
        }
        let mut m = text.clone();
        for (l, cross) in self.grid_layers.iter().zip(mgaf.gcmt().layers()) {
            m = l.forward(cross, &m, text_mask, grid)?;
        }
        let x = (g + m)?;
        match &self.to_text {
            Some(p) => candle_core::Module::forward(p, &x),
            None => Ok(x),
        }
    }
}

/// A node head: `G̃^f` token → one logit (goal-room prediction: "in a room of the goal's kind";
/// landmark grounding: "near a landmark the instruction names").
#[derive(Debug, Clone)]
pub struct NodeHead {
    linear: crate::model::nn::Linear,
}

impl NodeHead {
    pub fn new(vb: VarBuilder, hidden: usize) -> candle_core::Result<Self> {
        Ok(NodeHead {
            linear: crate::model::nn::linear(hidden, 1, vb.pp("linear"))?,
        })
    }

    /// `graph: [1, N, h]` → `[N]` logits.
    pub fn forward(&self, graph: &Tensor) -> candle_core::Result<Tensor> {
        self.linear.forward(&graph.squeeze(0)?)?.squeeze(D::Minus1)
    }
}
