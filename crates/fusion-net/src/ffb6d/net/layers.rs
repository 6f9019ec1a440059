//! The layers FFB6D is built from: BatchNorm, 1×1 and k×k convolutions, ResNet basic
//! blocks, PSP up-sampling, RandLA-Net blocks, heads and the fusion pairs.

use super::{Rec, B, BN_EPS, RANDLA_BN_EPS, RANDLA_LEAKY};
use crate::ffb6d::weights::ParamKind;
use crate::ffb6d::{bn, conv, ops};
use crate::NetError;
use candle_core::{DType, Result, Tensor, Var};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

#[derive(Debug)]
pub(in crate::ffb6d) struct Bn {
    pub(in crate::ffb6d) g: Var,
    pub(in crate::ffb6d) b: Var,
    pub(in crate::ffb6d) rm: Var,
    pub(in crate::ffb6d) rv: Var,
    pub(in crate::ffb6d) eps: f64,
    /// PyTorch's BatchNorm momentum as f64 bits, shared by all BatchNorms of the net.
    pub(in crate::ffb6d) momentum: Arc<AtomicU64>,
}

impl Bn {
    pub(in crate::ffb6d) fn new(
        bld: B,
        prefix: &str,
        c: usize,
        eps: f64,
    ) -> std::result::Result<Self, NetError> {
        let g = bld.param(&format!("{prefix}.weight"), &[c], ParamKind::AffineWeight)?;
        let b = bld.param(&format!("{prefix}.bias"), &[c], ParamKind::Bias)?;
        let rm = bld.buffer(&format!("{prefix}.running_mean"), c, ParamKind::RunningMean)?;
        let rv = bld.buffer(&format!("{prefix}.running_var"), c, ParamKind::RunningVar)?;
        bld.counter(&format!("{prefix}.num_batches_tracked"));
        Ok(Self { g, b, rm, rv, eps, momentum: bld.bn_momentum.clone() })
    }

    /// PyTorch's running-statistics update with momentum `m`:
    /// `r ← (1 − m)·r + m·batch` (unbiased batch variance).
    pub(in crate::ffb6d) fn update_running(&self, st: &[(f64, f64)], n: usize) -> Result<()> {
        let m = f64::from_bits(self.momentum.load(Ordering::Relaxed));
        if m <= 0.0 || st.is_empty() {
            return Ok(());
        }
        let unbias = if n > 1 { n as f64 / (n as f64 - 1.0) } else { 1.0 };
        let upd = |r: &Var, batch: Vec<f64>| -> Result<()> {
            let old = r.as_tensor().to_dtype(DType::F64)?.to_vec1::<f64>()?;
            let new: Vec<f64> =
                old.iter().zip(&batch).map(|(o, b)| (1.0 - m) * o + m * b).collect();
            let t = Tensor::from_vec(new, old.len(), r.device())?.to_dtype(r.dtype())?;
            r.set(&t)
        };
        upd(&self.rm, st.iter().map(|s| s.0).collect())?;
        upd(&self.rv, st.iter().map(|s| s.1 * unbias).collect())
    }

    /// `x` `[B, C, …]`; train: batch statistics over all but C (biased variance).
    pub(in crate::ffb6d) fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.forward_act(x, train, Act::None)
    }

    /// [`Bn::forward`] then `act`; in training one op (normalisation and activation in
    /// one pass, the same arithmetic as the two ops).
    pub(in crate::ffb6d) fn forward_act(
        &self,
        x: &Tensor,
        train: bool,
        act: Act,
    ) -> Result<Tensor> {
        let slope = match act {
            Act::None => None,
            Act::Relu => Some(0.0),
            Act::Leaky => Some(RANDLA_LEAKY),
        };
        if !train {
            let _s = crate::ffb6d::prof::scope("op.bn.eval");
            return self.forward_eval(x, slope);
        }
        let dims = x.dims();
        let n: usize = dims.iter().product::<usize>() / dims.get(1).copied().unwrap_or(1).max(1);
        // One custom op on `x` as it is (no reshape nodes in the graph): statistics in
        // f64 (PyTorch's CPU BatchNorm accumulates float32 statistics in double),
        // analytic backward.
        let (y, st) =
            bn::batch_norm_train_stats(x, self.g.as_tensor(), self.b.as_tensor(), self.eps, slope)?;
        self.update_running(&st, n)?;
        Ok(y)
    }

    /// Eval mode: the running statistics folded into `α = γ/√(var + eps)`,
    /// `β = b − mean·α` (`[C]`), then one op `act(x·α + β)` (`act`: LeakyReLU slope,
    /// 0 = ReLU).
    pub(in crate::ffb6d) fn forward_eval(&self, x: &Tensor, act: Option<f64>) -> Result<Tensor> {
        let inv = (self.rv.as_tensor() + self.eps)?.sqrt()?.recip()?;
        let alpha = self.g.as_tensor().mul(&inv)?;
        let beta = self.b.as_tensor().sub(&self.rm.as_tensor().mul(&alpha)?)?;
        bn::batch_norm_eval(x, &alpha, &beta, act)
    }
}

/// A 1×1 convolution (Conv1d or Conv2d with kernel 1) as a matmul over channels.
#[derive(Debug)]
pub(in crate::ffb6d) struct Pw {
    pub(in crate::ffb6d) w: Var,
    pub(in crate::ffb6d) b: Option<Var>,
    pub(in crate::ffb6d) c: usize,
}

impl Pw {
    pub(in crate::ffb6d) fn new(
        bld: B,
        prefix: &str,
        c: usize,
        o: usize,
        conv2d: bool,
        bias: bool,
    ) -> std::result::Result<Self, NetError> {
        let shape: Vec<usize> = if conv2d { vec![o, c, 1, 1] } else { vec![o, c, 1] };
        let w = bld.param(&format!("{prefix}.weight"), &shape, ParamKind::ConvWeight)?;
        let b = if bias {
            Some(bld.param(&format!("{prefix}.bias"), &[o], ParamKind::Bias)?)
        } else {
            None
        };
        Ok(Self { w, b, c })
    }

    pub(in crate::ffb6d) fn alias(
        bld: B,
        prefix: &str,
        of: &str,
        c: usize,
        o: usize,
    ) -> std::result::Result<Self, NetError> {
        let w = bld.alias(&format!("{prefix}.weight"), &format!("{of}.weight"))?;
        let b = bld.alias(&format!("{prefix}.bias"), &format!("{of}.bias"))?;
        if w.dims().first() != Some(&o) || w.dims().get(1) != Some(&c) {
            return Err(NetError::Config(format!(
                "{prefix}: aliased weight {of} is {:?}, expected {o} × {c}",
                w.dims()
            )));
        }
        Ok(Self { w, b: Some(b), c })
    }

    /// `x` `[B, C, …]` → `[B, O, …]`.
    pub(in crate::ffb6d) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let _p = crate::ffb6d::prof::scope("fwd.pw1x1");
        if x.dims().get(1) != Some(&self.c) {
            candle_core::bail!("1×1 conv: input {:?}, expected {} channels", x.dims(), self.c);
        }
        crate::ffb6d::gemm::pointwise(x, self.w.as_tensor(), self.b.as_ref().map(Var::as_tensor))
    }
}

/// A k×k Conv2d (no bias unless given), stride 1 or 2.
#[derive(Debug)]
pub(in crate::ffb6d) struct Conv {
    pub(in crate::ffb6d) w: Var,
    pub(in crate::ffb6d) b: Option<Var>,
    pub(in crate::ffb6d) stride: usize,
    pub(in crate::ffb6d) pad: usize,
}

impl Conv {
    pub(in crate::ffb6d) fn new(
        bld: B,
        name: &str,
        c: usize,
        o: usize,
        k: usize,
        stride: usize,
        pad: usize,
        bias: bool,
    ) -> std::result::Result<Self, NetError> {
        let w = bld.param(&format!("{name}.weight"), &[o, c, k, k], ParamKind::ConvWeight)?;
        let b = if bias {
            Some(bld.param(&format!("{name}.bias"), &[o], ParamKind::Bias)?)
        } else {
            None
        };
        Ok(Self { w, b, stride, pad })
    }

    pub(in crate::ffb6d) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        // Custom op (im2col + GEMM forward and backward): faster than candle's conv2d
        // and its conv_transpose2d input gradient, and exact for stride 2 with output
        // sizes of different parity, where candle's backward is wrong.
        let b = self.b.as_ref().map(Var::as_tensor);
        conv::conv2d_bias(x, self.w.as_tensor(), b, self.pad, self.stride)
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub(in crate::ffb6d) enum Act {
    None,
    Relu,
    Leaky,
}

/// conv 1×1 (no bias) → BN → activation. `randla`: names `conv`, `bn.bn`, eps 1e-6,
/// LeakyReLU(0.2) by default; else FFB6D's `conv`, `normlayer.bn`, eps 1e-5, ReLU.
#[derive(Debug)]
pub(in crate::ffb6d) struct ConvBnAct {
    pub(in crate::ffb6d) pw: Pw,
    pub(in crate::ffb6d) bn: Bn,
    pub(in crate::ffb6d) act: Act,
}

impl ConvBnAct {
    pub(in crate::ffb6d) fn new(
        bld: B,
        prefix: &str,
        c: usize,
        o: usize,
        conv2d: bool,
        randla: bool,
        act: Act,
    ) -> std::result::Result<Self, NetError> {
        let pw = Pw::new(bld, &format!("{prefix}.conv"), c, o, conv2d, false)?;
        let (bn_name, eps) = if randla {
            (format!("{prefix}.bn.bn"), RANDLA_BN_EPS)
        } else {
            (format!("{prefix}.normlayer.bn"), BN_EPS)
        };
        let bn = Bn::new(bld, &bn_name, o, eps)?;
        Ok(Self { pw, bn, act })
    }

    pub(in crate::ffb6d) fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.bn.forward_act(&self.pw.forward(x)?, train, self.act)
    }
}

#[derive(Debug)]
pub(in crate::ffb6d) struct BasicBlock {
    pub(in crate::ffb6d) conv1: Conv,
    pub(in crate::ffb6d) bn1: Bn,
    pub(in crate::ffb6d) conv2: Conv,
    pub(in crate::ffb6d) bn2: Bn,
    pub(in crate::ffb6d) down: Option<(Pw, Bn, usize)>,
}

impl BasicBlock {
    pub(in crate::ffb6d) fn new(
        bld: B,
        p: &str,
        c: usize,
        o: usize,
        stride: usize,
    ) -> std::result::Result<Self, NetError> {
        let conv1 = Conv::new(bld, &format!("{p}.conv1"), c, o, 3, stride, 1, false)?;
        let bn1 = Bn::new(bld, &format!("{p}.bn1"), o, BN_EPS)?;
        let conv2 = Conv::new(bld, &format!("{p}.conv2"), o, o, 3, 1, 1, false)?;
        let bn2 = Bn::new(bld, &format!("{p}.bn2"), o, BN_EPS)?;
        let down = if stride != 1 || c != o {
            let pw = Pw::new(bld, &format!("{p}.downsample.0"), c, o, true, false)?;
            let bn = Bn::new(bld, &format!("{p}.downsample.1"), o, BN_EPS)?;
            Some((pw, bn, stride))
        } else {
            None
        };
        Ok(Self { conv1, bn1, conv2, bn2, down })
    }

    pub(in crate::ffb6d) fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let _p = crate::ffb6d::prof::scope("fwd.resnet_block");
        let y = self.bn1.forward_act(&self.conv1.forward(x)?, train, Act::Relu)?;
        let y = self.bn2.forward(&self.conv2.forward(&y)?, train)?;
        let r = match &self.down {
            Some((pw, bn, s)) => {
                let xs = if *s == 1 { x.clone() } else { ops::subsample(x, *s)? };
                bn.forward(&pw.forward(&xs)?, train)?
            }
            None => x.clone(),
        };
        ops::relu(&y.add(&r)?)
    }
}

pub(in crate::ffb6d) fn layer(
    bld: B,
    p: &str,
    c: usize,
    o: usize,
    n: usize,
    stride: usize,
) -> std::result::Result<Vec<BasicBlock>, NetError> {
    let mut v = vec![BasicBlock::new(bld, &format!("{p}.0"), c, o, stride)?];
    for i in 1..n {
        v.push(BasicBlock::new(bld, &format!("{p}.{i}"), o, o, 1)?);
    }
    Ok(v)
}

pub(in crate::ffb6d) fn run_layer(l: &[BasicBlock], x: &Tensor, train: bool) -> Result<Tensor> {
    let mut y = x.clone();
    for b in l {
        y = b.forward(&y, train)?;
    }
    Ok(y)
}

/// `PSPUpsample`: ×2 bilinear (align_corners) → conv3×3 + bias → BN → PReLU.
#[derive(Debug)]
pub(in crate::ffb6d) struct PspUp {
    pub(in crate::ffb6d) conv: Conv,
    pub(in crate::ffb6d) bn: Bn,
    pub(in crate::ffb6d) a: Var,
}

impl PspUp {
    pub(in crate::ffb6d) fn new(
        bld: B,
        p: &str,
        c: usize,
        o: usize,
    ) -> std::result::Result<Self, NetError> {
        let conv = Conv::new(bld, &format!("{p}.conv.1"), c, o, 3, 1, 1, true)?;
        let bn = Bn::new(bld, &format!("{p}.conv.2"), o, BN_EPS)?;
        let a = bld.param(&format!("{p}.conv.3.weight"), &[1], ParamKind::AffineWeight)?;
        Ok(Self { conv, bn, a })
    }

    pub(in crate::ffb6d) fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let _p = crate::ffb6d::prof::scope("fwd.psp_up");
        let (_, _, h, w) = x.dims4()?;
        let u = ops::bilinear(x, 2 * h, 2 * w, true)?;
        let y = self.bn.forward(&self.conv.forward(&u)?, train)?;
        ops::prelu(&y, self.a.as_tensor())
    }
}

#[derive(Debug)]
pub(in crate::ffb6d) struct Att {
    pub(in crate::ffb6d) fc: Pw,
    pub(in crate::ffb6d) mlp: ConvBnAct,
}

impl Att {
    pub(in crate::ffb6d) fn new(
        bld: B,
        p: &str,
        d_in: usize,
        d_out: usize,
    ) -> std::result::Result<Self, NetError> {
        let fc = Pw::new(bld, &format!("{p}.fc"), d_in, d_in, true, false)?;
        let mlp = ConvBnAct::new(bld, &format!("{p}.mlp"), d_in, d_out, true, true, Act::Leaky)?;
        Ok(Self { fc, mlp })
    }

    /// `x` `[B, d, N, K]` → `[B, d_out, N]`.
    pub(in crate::ffb6d) fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let _p = crate::ffb6d::prof::scope("fwd.att_pool");
        // Σ_k x·softmax_k(fc(x)) as one fused op (exact backward)
        let agg = crate::ffb6d::fused::att_pool(x, &self.fc.forward(x)?)?;
        self.mlp.forward(&agg, train)
    }
}

#[derive(Debug)]
pub(in crate::ffb6d) struct DilatedRes {
    pub(in crate::ffb6d) mlp1: ConvBnAct,
    pub(in crate::ffb6d) lfa_mlp1: ConvBnAct,
    pub(in crate::ffb6d) att1: Att,
    pub(in crate::ffb6d) lfa_mlp2: ConvBnAct,
    pub(in crate::ffb6d) att2: Att,
    pub(in crate::ffb6d) mlp2: ConvBnAct,
    pub(in crate::ffb6d) shortcut: ConvBnAct,
}

impl DilatedRes {
    pub(in crate::ffb6d) fn new(
        bld: B,
        p: &str,
        d_in: usize,
        d_out: usize,
    ) -> std::result::Result<Self, NetError> {
        let h = d_out / 2;
        Ok(Self {
            mlp1: ConvBnAct::new(bld, &format!("{p}.mlp1"), d_in, h, true, true, Act::Leaky)?,
            lfa_mlp1: ConvBnAct::new(bld, &format!("{p}.lfa.mlp1"), 10, h, true, true, Act::Leaky)?,
            att1: Att::new(bld, &format!("{p}.lfa.att_pooling_1"), d_out, h)?,
            lfa_mlp2: ConvBnAct::new(bld, &format!("{p}.lfa.mlp2"), h, h, true, true, Act::Leaky)?,
            att2: Att::new(bld, &format!("{p}.lfa.att_pooling_2"), d_out, d_out)?,
            mlp2: ConvBnAct::new(
                bld,
                &format!("{p}.mlp2"),
                d_out,
                2 * d_out,
                true,
                true,
                Act::None,
            )?,
            shortcut: ConvBnAct::new(
                bld,
                &format!("{p}.shortcut"),
                d_in,
                2 * d_out,
                true,
                true,
                Act::None,
            )?,
        })
    }

    /// `feat` `[B, d_in, N]`, `xyz` `[B, N, 3]`, `nei` `[B, N, K]` → (`lfa` out `[B, d_out, N]`,
    /// block out `[B, 2·d_out, N]`).
    pub(in crate::ffb6d) fn forward(
        &self,
        feat: &Tensor,
        xyz: &Tensor,
        nei: &Tensor,
        train: bool,
    ) -> Result<(Tensor, Tensor)> {
        let _p = crate::ffb6d::prof::scope("fwd.rndla_block");
        let f_pc = self.mlp1.forward(feat, train)?;
        // relative position encoding [B, 10, N, K]: dist, p_i − p_j, p_i, p_j
        let (bs, n, _) = xyz.dims3()?;
        let k = nei.dim(2)?;
        let nb = ops::gather_points(&xyz.transpose(1, 2)?.contiguous()?, nei)?; // [B,N,K,3]
        let tile = xyz.unsqueeze(2)?.broadcast_as((bs, n, k, 3))?;
        let rel = tile.sub(&nb)?;
        let dis = rel.sqr()?.sum_keepdim(3)?.sqrt()?;
        let f_xyz = Tensor::cat(&[&dis, &rel, &tile.contiguous()?, &nb], 3)?
            .permute((0, 3, 1, 2))?
            .contiguous()?;
        let f_xyz = self.lfa_mlp1.forward(&f_xyz, train)?;
        let f_nb = ops::gather_points(&f_pc, nei)?.permute((0, 3, 1, 2))?; // [B,C,N,K]
        let agg = self.att1.forward(&Tensor::cat(&[&f_nb, &f_xyz], 1)?, train)?;
        let f_xyz = self.lfa_mlp2.forward(&f_xyz, train)?;
        let f_nb = ops::gather_points(&agg, nei)?.permute((0, 3, 1, 2))?;
        let lfa = self.att2.forward(&Tensor::cat(&[&f_nb, &f_xyz], 1)?, train)?;
        let y = self.mlp2.forward(&lfa, train)?.add(&self.shortcut.forward(feat, train)?)?;
        Ok((lfa.clone(), ops::leaky_relu(&y, RANDLA_LEAKY)?))
    }
}

#[derive(Debug)]
pub(in crate::ffb6d) struct Head {
    pub(in crate::ffb6d) layers: Vec<ConvBnAct>,
    pub(in crate::ffb6d) out: Pw,
}

impl Head {
    pub(in crate::ffb6d) fn new(
        bld: B,
        p: &str,
        c: usize,
        hidden: usize,
        o: usize,
    ) -> std::result::Result<Self, NetError> {
        let mut layers = Vec::new();
        let mut ci = c;
        for i in 0..3 {
            layers.push(ConvBnAct::new(
                bld,
                &format!("{p}.{i}"),
                ci,
                hidden,
                false,
                false,
                Act::Relu,
            )?);
            ci = hidden;
        }
        let out = Pw::new(bld, &format!("{p}.3.conv"), hidden, o, false, true)?;
        Ok(Self { layers, out })
    }

    pub(in crate::ffb6d) fn forward(
        &self,
        x: &Tensor,
        train: bool,
        name: &str,
        rec: &mut Rec,
    ) -> Result<Tensor> {
        let _p = crate::ffb6d::prof::scope("fwd.head");
        let mut y = x.clone();
        for (i, l) in self.layers.iter().enumerate() {
            y = l.forward(&y, train)?;
            rec.put(&format!("{name}.{i}.out"), &y);
        }
        self.out.forward(&y)
    }
}

/// A fusion stage's four 1×1 conv layers.
#[derive(Debug)]
pub(in crate::ffb6d) struct Fuse {
    pub(in crate::ffb6d) r2p_pre: ConvBnAct,
    pub(in crate::ffb6d) r2p_fuse: ConvBnAct,
    pub(in crate::ffb6d) p2r_pre: ConvBnAct,
    pub(in crate::ffb6d) p2r_fuse: ConvBnAct,
}
