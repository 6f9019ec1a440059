//! Per-point heads: shared MLPs feat_dim → hidden → hidden → out.

use candle_core::{Result, Tensor};

use crate::compact::layers::{add_bias, MixBnRelu, ParamBuilder};

/// Two Linear + BN + ReLU layers and an output Linear with bias,
/// (B·N, feat_dim) → (B·N, out).
#[derive(Debug, Clone)]
pub(crate) struct Head {
    l1: MixBnRelu,
    l2: MixBnRelu,
    out_w: Tensor,
    out_b: Tensor,
}

impl Head {
    pub(crate) fn new(
        p: &mut ParamBuilder,
        name: &str,
        din: usize,
        hidden: usize,
        dout: usize,
    ) -> Result<Self> {
        Ok(Self {
            l1: MixBnRelu::new(p, &format!("{name}.l1"), &[din], hidden)?,
            l2: MixBnRelu::new(p, &format!("{name}.l2"), &[hidden], hidden)?,
            out_w: p.weight(&format!("{name}.out"), hidden, dout, hidden)?,
            out_b: p.bias(&format!("{name}.out"), dout, hidden)?,
        })
    }

    pub(crate) fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let h = self.l2.forward_t(&[&self.l1.forward_t(&[x], train)?], train)?;
        add_bias(&h.matmul(&self.out_w.t()?)?, &self.out_b)
    }
}
