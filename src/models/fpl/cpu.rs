//! FPL's weights (random, load, save as safetensors) and the CPU reference
//! forward, on the ops' references (f64 accumulation).

use std::collections::HashMap;
use std::path::Path;

use rand::{Rng, SeedableRng};

use super::{
    check_inputs, conv_shape, out_channels, FplForward, FplLayer, FplNet, FplStream, FplStreams,
    FplTarget, FPL_BN_EPS, FPL_OUT, FPL_PRED,
};
use crate::error::{quote, Error, Result};
use crate::models::weights::{save_with_metadata, SaveDtype, Weights};
use crate::ops::concat::concat_channels_ref;
use crate::ops::conv::conv2d::conv2d_ref;
use crate::ops::conv::deconv2d::deconv2d_ref;
use crate::ops::nn::activation::activation_ref;
use crate::ops::nn::batch_norm::{batch_norm_ref, BatchNorm};
use crate::ops::Activation;
use crate::tensor::Tensor;

/// A Conv1d held as a conv2d of height 1: weight `[Cout, Cin, 1, k]`, bias `[Cout]`.
#[derive(Clone, Debug)]
pub struct Conv1d {
    pub weight: Tensor,
    pub bias: Tensor,
}

/// A ConvTranspose1d (stride 1, padding 0) held as a 2-D one of height 1:
/// weight `[Cin, Cout, 1, k]`, bias `[Cout]`.
#[derive(Clone, Debug)]
pub struct ConvT1d {
    pub weight: Tensor,
    pub bias: Tensor,
}

/// Per-channel mean and standard deviation.
#[derive(Clone, Debug, PartialEq)]
pub struct Stats {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

impl Stats {
    /// Mean 0, std 1 over `c` channels.
    pub fn identity(c: usize) -> Self {
        Stats {
            mean: vec![0.0; c],
            std: vec![1.0; c],
        }
    }
}

/// How the data side normalised the inputs and the target when the network
/// was trained, kept with the weights for inference: per stream, per
/// feature, and per target channel (x, y). The network does not apply
/// them.
#[derive(Clone, Debug, PartialEq)]
pub struct FplNorm {
    /// One entry per stream of the network, in its order.
    pub streams: Vec<(FplStream, Stats)>,
    pub target: Stats,
}

impl FplNorm {
    /// Mean 0, std 1 everywhere.
    pub fn identity(streams: &FplStreams) -> Self {
        FplNorm {
            streams: streams
                .iter()
                .map(|s| (s, Stats::identity(s.dim())))
                .collect(),
            target: Stats::identity(FPL_OUT),
        }
    }

    pub fn stream(&self, s: FplStream) -> Option<&Stats> {
        self.streams.iter().find(|(k, _)| *k == s).map(|(_, v)| v)
    }

    /// `(name, values)` of every norm tensor: `norm.<stream>.mean`,
    /// `norm.<stream>.std`, `norm.target.mean`, `norm.target.std`.
    fn tensors(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::new();
        let all = self
            .streams
            .iter()
            .map(|(s, st)| (s.name(), st))
            .chain([("target", &self.target)]);
        for (name, st) in all {
            for (leaf, v) in [("mean", &st.mean), ("std", &st.std)] {
                let t = Tensor::new(vec![v.len()], v.clone()).expect("a 1-D tensor");
                out.push((format!("norm.{name}.{leaf}"), t));
            }
        }
        out
    }
}

/// An FPL weights file: the network, what its outputs mean and the
/// normalisation it was trained with.
#[derive(Clone, Debug)]
pub struct Fpl {
    pub net: FplNet<Conv1d, BatchNorm, ConvT1d>,
    pub target: FplTarget,
    pub norm: FplNorm,
}

/// `[N, C, T]` as `[N, C, 1, T]`: how 1-D layers see a sequence.
pub fn input_4d(t: &Tensor) -> Result<Tensor> {
    let s = t.shape();
    t.clone().reshape(&[s[0], s[1], 1, s[2]])
}

impl Fpl {
    pub fn streams(&self) -> &FplStreams {
        &self.net.streams
    }

    /// Fresh weights as Chainer initialises FPL's links (its defaults): every
    /// weight LeCun normal (std `1/sqrt(fan_in)`, fan_in = `shape[1] * k`, so
    /// `Cin * k` for a convolution and `Cout * k` for a transposed one, as
    /// Chainer and PyTorch count them), biases zero, batch norms gamma 1,
    /// beta 0, running mean 0 and variance 1. One ChaCha8 generator seeded
    /// with `seed` draws the weights in weights-file order.
    pub fn random(streams: &FplStreams, target: FplTarget, seed: u64) -> Self {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut lecun = |shape: [usize; 4]| {
            let std = (1.0 / (shape[1] * shape[2] * shape[3]) as f64).sqrt();
            // Box-Muller: two uniforms per normal, the second of the pair unused.
            Tensor::from_fn(&shape, |_| {
                let u1: f64 = 1.0 - rng.gen::<f64>();
                let u2: f64 = rng.gen();
                ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos() * std) as f32
            })
        };
        let net = FplNet::build(
            streams,
            &mut lecun,
            |init, l| {
                let s = conv_shape(l, streams);
                Ok(Conv1d {
                    weight: init(s),
                    bias: Tensor::zeros(&[s[0]]),
                })
            },
            |init, l| {
                let s = conv_shape(l, streams);
                Ok(ConvT1d {
                    weight: init(s),
                    bias: Tensor::zeros(&[s[1]]),
                })
            },
            |_, l| {
                let c = out_channels(l, streams);
                Ok(BatchNorm {
                    mean: Tensor::zeros(&[c]),
                    var: Tensor::from_fn(&[c], |_| 1.0),
                    gamma: Tensor::from_fn(&[c], |_| 1.0),
                    beta: Tensor::zeros(&[c]),
                    eps: FPL_BN_EPS,
                })
            },
        )
        .expect("random weights cannot fail");
        Fpl {
            net,
            target,
            norm: FplNorm::identity(streams),
        }
    }

    /// Every tensor under its weights-file name, 1-D layers in PyTorch's
    /// 3-D shapes: per layer `weight`, `bias`, then its norm's `weight`,
    /// `bias`, `running_mean`, `running_var`; then the norm tensors.
    pub fn named_tensors(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::new();
        let squeeze = |t: &Tensor| {
            let s = t.shape();
            t.clone()
                .reshape(&[s[0], s[1], s[3]])
                .expect("a height-1 weight")
        };
        for (name, t) in self.layer_tensors() {
            let t = if t.shape().len() == 4 {
                squeeze(t)
            } else {
                t.clone()
            };
            out.push((name, t));
        }
        out.extend(self.norm.tensors());
        out
    }

    /// The network's tensors (not the norm's) in slot order, weights in
    /// their 4-D height-1 shapes: what training updates.
    pub fn layer_tensors(&self) -> Vec<(String, &Tensor)> {
        let mut out: Vec<(String, &Tensor)> = Vec::new();
        let _ = self.net.map(
            &mut out,
            |out, l, c| {
                let p = l.layer_path();
                out.push((format!("{p}.weight"), &c.weight));
                out.push((format!("{p}.bias"), &c.bias));
                Ok(())
            },
            |out, l, d| {
                let p = l.layer_path();
                out.push((format!("{p}.weight"), &d.weight));
                out.push((format!("{p}.bias"), &d.bias));
                Ok(())
            },
            |out, l, n| {
                let p = l.norm_path();
                out.push((format!("{p}.weight"), &n.gamma));
                out.push((format!("{p}.bias"), &n.beta));
                out.push((format!("{p}.running_mean"), &n.mean));
                out.push((format!("{p}.running_var"), &n.var));
                Ok(())
            },
        );
        out
    }

    /// The same model with the network's tensors replaced by `values`, in
    /// `layer_tensors` order and shapes.
    pub fn with_layer_tensors(&self, values: Vec<Tensor>) -> Result<Fpl> {
        let want = self.layer_tensors().len();
        if values.len() != want {
            return Err(Error::Invalid(format!(
                "FPL has {want} tensors, {} values given",
                values.len()
            )));
        }
        let next = |it: &mut std::vec::IntoIter<Tensor>| it.next().expect("counted");
        let net = self.net.map(
            &mut values.into_iter(),
            |it, _, _| {
                Ok(Conv1d {
                    weight: next(it),
                    bias: next(it),
                })
            },
            |it, _, _| {
                Ok(ConvT1d {
                    weight: next(it),
                    bias: next(it),
                })
            },
            |it, _, _| {
                Ok(BatchNorm {
                    gamma: next(it),
                    beta: next(it),
                    mean: next(it),
                    var: next(it),
                    eps: FPL_BN_EPS,
                })
            },
        );
        Ok(Fpl {
            net: net?,
            target: self.target,
            norm: self.norm.clone(),
        })
    }

    /// The metadata `save` writes and `load` requires.
    pub fn metadata(&self) -> HashMap<String, String> {
        HashMap::from([
            ("model".to_string(), "fpl".to_string()),
            ("streams".to_string(), self.streams().to_string()),
            ("target".to_string(), self.target.name().to_string()),
        ])
    }

    /// Write as safetensors (F32, atomically), with `metadata` and `extra`.
    pub fn save(&self, path: &Path) -> Result<()> {
        self.save_with(path, &[])
    }

    /// `save` with extra metadata entries.
    pub fn save_with(&self, path: &Path, extra: &[(&str, String)]) -> Result<()> {
        let mut meta = self.metadata();
        for (k, v) in extra {
            meta.insert(k.to_string(), v.clone());
        }
        let tensors = self.named_tensors();
        let refs: Vec<(String, &Tensor)> = tensors.iter().map(|(n, t)| (n.clone(), t)).collect();
        crate::models::weights::check_finite(path, &refs)?;
        save_with_metadata(path, &refs, SaveDtype::F32, Some(meta))
    }

    /// Read an FPL weights file (`save`'s): metadata `model=fpl`, `streams`
    /// and `target`, every tensor with its shape, nothing left over.
    pub fn load(path: &Path) -> Result<Fpl> {
        let w = Weights::open(path)?;
        let fpl = Self::from_weights(&w)?;
        w.finish()?;
        Ok(fpl)
    }

    /// `load` from an open file, leaving the check for unused tensors to the
    /// caller (a training state holds Adam's moments beside them).
    pub fn from_weights(w: &Weights) -> Result<Fpl> {
        let path = w.path();
        let meta = w.metadata();
        match meta.get("model").map(String::as_str) {
            Some("fpl") => {}
            Some("dtp") => return Err(dtp_file(path)),
            Some(other) => {
                return Err(Error::file(
                    path,
                    format!(
                        "metadata `model` is `{}`, not `fpl`: not an FPL weights file",
                        quote(other)
                    ),
                ))
            }
            None if meta.contains_key("input") || w.contains("conv1.weight") => {
                return Err(dtp_file(path))
            }
            None => {
                return Err(Error::file(
                    path,
                    "no metadata `model=fpl`: not an FPL weights file (dtp writes FPL weights \
                     with `model`, `streams` and `target` metadata)",
                ))
            }
        }
        let key = |k: &str| {
            meta.get(k)
                .ok_or_else(|| Error::file(path, format!("FPL weights without metadata `{k}`")))
        };
        let bad = |k: &str, msg: String| Error::file(path, format!("metadata `{k}`: {msg}"));
        let streams: FplStreams = key("streams")?.parse().map_err(|e| bad("streams", e))?;
        let target: FplTarget = key("target")?.parse().map_err(|e| bad("target", e))?;
        let root = w.root();
        let conv = |l: FplLayer, bias_len: usize| -> Result<(Tensor, Tensor)> {
            let s = conv_shape(l, &streams);
            let sc = root.pp(l.layer_path());
            let weight = sc.tensor("weight", &[s[0], s[1], s[3]])?.reshape(&s)?;
            Ok((weight, sc.tensor("bias", &[bias_len])?))
        };
        let net = FplNet::build(
            &streams,
            &mut (),
            |_, l| {
                let (weight, bias) = conv(l, conv_shape(l, &streams)[0])?;
                Ok(Conv1d { weight, bias })
            },
            |_, l| {
                let (weight, bias) = conv(l, conv_shape(l, &streams)[1])?;
                Ok(ConvT1d { weight, bias })
            },
            |_, l| {
                crate::models::load_batch_norm(
                    &root.pp(l.norm_path()),
                    out_channels(l, &streams),
                    FPL_BN_EPS,
                )
            },
        )?;
        let stats = |name: &str, c: usize| -> Result<Stats> {
            let sc = root.pp("norm").pp(name);
            let std = sc.tensor("std", &[c])?;
            if let Some(i) = std.data().iter().position(|v| !(*v > 0.0 && v.is_finite())) {
                return Err(Error::tensor(
                    path,
                    sc.name("std"),
                    format!("element {i} is {}: a std must be positive", std.data()[i]),
                ));
            }
            Ok(Stats {
                mean: sc.tensor("mean", &[c])?.into_data(),
                std: std.into_data(),
            })
        };
        let norm = FplNorm {
            streams: streams
                .iter()
                .map(|s| Ok((s, stats(s.name(), s.dim())?)))
                .collect::<Result<_>>()?,
            target: stats("target", FPL_OUT)?,
        };
        Ok(Fpl { net, target, norm })
    }

    /// Inference with running statistics on the CPU references: one
    /// `[N, D, FPL_OBS]` tensor per stream (normalised, in the network's
    /// stream order) to `[N, FPL_OUT, FPL_PRED]`.
    pub fn forward(&self, inputs: &[Tensor]) -> Result<Tensor> {
        let n = prepare_inputs(self.streams(), inputs)?;
        let xs = inputs.iter().map(input_4d).collect::<Result<Vec<_>>>()?;
        let y = self.net.forward(&mut Host, &xs)?;
        y.reshape(&[n, FPL_OUT, FPL_PRED])
    }
}

fn dtp_file(path: &Path) -> Error {
    Error::file(
        path,
        "this is a DTP weights file (a ResNet-18), not an FPL one: load it as DTP (`dtp forecast \
         --dtp-weights`), or give the FPL weights `dtp train --model fpl` wrote",
    )
}

/// The forward on the CPU references.
struct Host;

impl FplForward for Host {
    type T = Tensor;
    type Conv = Conv1d;
    type Norm = BatchNorm;
    type Deconv = ConvT1d;

    fn conv_norm_relu(
        &mut self,
        _: FplLayer,
        c: &Conv1d,
        n: &BatchNorm,
        x: &Tensor,
    ) -> Result<Tensor> {
        let y = conv2d_ref(x, &c.weight, Some(&c.bias), (1, 1), (0, 0))?;
        Ok(activation_ref(&batch_norm_ref(&y, n)?, Activation::Relu))
    }

    fn deconv_norm_relu(
        &mut self,
        _: FplLayer,
        d: &ConvT1d,
        n: &BatchNorm,
        x: &Tensor,
    ) -> Result<Tensor> {
        let y = deconv2d_ref(x, &d.weight, Some(&d.bias), (1, 1), (0, 0))?;
        Ok(activation_ref(&batch_norm_ref(&y, n)?, Activation::Relu))
    }

    fn concat(&mut self, parts: &[Tensor]) -> Result<Tensor> {
        concat_channels_ref(&parts.iter().collect::<Vec<_>>())
    }

    fn head(&mut self, c: &Conv1d, x: &Tensor) -> Result<Tensor> {
        conv2d_ref(x, &c.weight, Some(&c.bias), (1, 1), (0, 0))
    }
}

/// The inputs' checks (shapes against `streams`, finite values), shared
/// with the device forward and training: N.
pub fn prepare_inputs(streams: &FplStreams, inputs: &[Tensor]) -> Result<usize> {
    let shapes: Vec<&[usize]> = inputs.iter().map(|t| t.shape()).collect();
    let n = check_inputs(streams, &shapes)?;
    for (s, t) in streams.iter().zip(inputs) {
        crate::models::check_finite(&format!("FPL `{s}`"), t)?;
    }
    Ok(n)
}
