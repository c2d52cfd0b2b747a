//! The device model: every layer uploaded, the activations in one
//! workspace per run size, the whole forward pass recorded into one `Pass`.
//! Concatenations are channel slices of one tensor, their widths taken
//! from the layers that write and read them.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Mutex;

use super::arch::{AsSpec, Decoder, FlowNet2Css, FlowNetS, LayerKind, LayerSpec};
use super::{
    check_input, run_size, Layer, CORR_CHANNELS, CORR_STRIDE, DIV_FLOW, LEAKY, MAX_DISPLACEMENT,
    PREFIXES, RGB_MAX,
};
use crate::engine::{Gpu, GpuTensor, MemoryStats, Pass, StepTime};
use crate::error::{Error, Result};
use crate::models::weights::Weights;
use crate::ops::image::correlation::correlation_into;
use crate::ops::image::normalize::{channel_means_into, normalize_into};
use crate::ops::image::resample::{resize_into, Filter, FlowScale};
use crate::ops::image::warp::stage_input_into;
use crate::ops::KernelPolicy;
use crate::ops::{Channels, GpuConv2d, GpuDeconv2d};
use crate::tensor::Tensor;

/// The layer on the device.
enum GpuOp {
    Conv(GpuConv2d),
    Deconv(GpuDeconv2d),
}

/// A layer on the device.
pub struct GpuLayer {
    /// The module path, which also labels its dispatches in profiles.
    pub name: String,
    pub spec: LayerSpec,
    op: GpuOp,
}

impl AsSpec for GpuLayer {
    fn spec(&self) -> &LayerSpec {
        &self.spec
    }
}

impl GpuLayer {
    pub fn new(
        gpu: &Gpu,
        name: &str,
        spec: LayerSpec,
        weight: &Tensor,
        bias: Option<&Tensor>,
    ) -> Result<Self> {
        let (s, p) = (spec.stride(), spec.pad());
        let op = match spec.kind {
            LayerKind::Conv { .. } => {
                GpuOp::Conv(GpuConv2d::new(gpu, weight, bias, (s, s), (p, p))?)
            }
            LayerKind::Deconv => {
                GpuOp::Deconv(GpuDeconv2d::new(gpu, weight, bias, (s, s), (p, p))?)
            }
        };
        Ok(GpuLayer {
            name: name.to_string(),
            spec,
            op,
        })
    }

    fn record(
        &self,
        pass: &mut Pass,
        x: Channels,
        out: Channels,
        kernels: KernelPolicy,
    ) -> Result<()> {
        pass.set_label(&self.name);
        match &self.op {
            GpuOp::Conv(c) => {
                let algo = c.choose(&kernels, &x.tensor.shape)?;
                c.record_into(pass, x, out, None, self.spec.act, algo)
            }
            GpuOp::Deconv(d) => d.record_into(pass, x, out, self.spec.act, kernels.deconv()),
        }
    }
}

/// A tensor whose channels are the concatenation of parts of `widths`.
struct Concat {
    t: GpuTensor,
    widths: Vec<usize>,
}

impl Concat {
    fn new(alloc: impl Fn(usize) -> Result<GpuTensor>, widths: Vec<usize>) -> Result<Self> {
        Ok(Concat {
            t: alloc(widths.iter().sum())?,
            widths,
        })
    }

    fn part(&self, i: usize) -> Channels<'_> {
        Channels::range(&self.t, self.widths[..i].iter().sum(), self.widths[i])
    }

    fn all(&self) -> Channels<'_> {
        Channels::all(&self.t)
    }
}

/// Every activation buffer of one forward pass at one run size, allocated
/// once and shared by the three networks (FlowNetS 1 and 2 have the same
/// shapes as FlowNetC from conv3_1 on; the pass orders the reuse).
struct Workspace {
    key: (usize, usize, usize),
    /// The frames resized to the run size, when it differs from the input's.
    resized: GpuTensor,
    means: GpuTensor,
    /// Normalised `[x0, x1]`.
    x: Concat,
    /// The FlowNetS input `[x0 and x1, warped x1 + flow / 20 + norm]`.
    stage: Concat,
    /// The upsampled flow in pixels `[N, 2, H, W]`.
    flow: GpuTensor,
    c1: GpuTensor,
    c1b: GpuTensor,
    c2b: GpuTensor,
    c3: GpuTensor,
    c3b: GpuTensor,
    /// `[conv_redir, correlation]`.
    in3_1: Concat,
    c4: GpuTensor,
    c5: GpuTensor,
    c6: GpuTensor,
    c6_1: GpuTensor,
    /// `[encoder skip, deconv, upsampled flow]` at levels 2..5.
    cat2: Concat,
    cat3: Concat,
    cat4: Concat,
    cat5: Concat,
    flow6: GpuTensor,
    flow5: GpuTensor,
    flow4: GpuTensor,
    flow3: GpuTensor,
    flow2: GpuTensor,
}

impl Workspace {
    /// Sized from FlowNetC's layers, which the FlowNetS stages match.
    fn new(
        gpu: &Gpu,
        net: &FlowNet2Css<GpuLayer>,
        key: (usize, usize, usize),
        resize: bool,
    ) -> Result<Self> {
        let (n, h, w) = key;
        let a = |c: usize, d: usize| gpu.alloc(&[n, c, h >> d, w >> d]);
        let out = |l: &GpuLayer, d: usize| a(l.spec.cout, d);
        let (c, dec) = (&net.flownetc, &net.flownetc.decoder);
        let frame = c.conv1.spec.cin;
        let cat = |d: usize, widths: [usize; 3]| Concat::new(|c| a(c, d), widths.to_vec());
        Ok(Workspace {
            key,
            resized: if resize {
                a(2 * frame, 0)?
            } else {
                gpu.alloc(&[1])?
            },
            means: gpu.alloc(&[n * frame])?,
            x: Concat::new(|c| a(c, 0), vec![frame, frame])?,
            stage: Concat::new(
                |c| a(c, 0),
                vec![2 * frame, net.flownets_1.conv1.spec.cin - 2 * frame],
            )?,
            flow: out(&dec.predict_flow2, 0)?,
            c1: out(&c.conv1, 1)?,
            c1b: out(&c.conv1, 1)?,
            c2b: out(&c.conv2, 2)?,
            c3: out(&c.conv3, 3)?,
            c3b: out(&c.conv3, 3)?,
            in3_1: Concat::new(|c| a(c, 3), vec![c.conv_redir.spec.cout, CORR_CHANNELS])?,
            c4: out(&c.conv4, 4)?,
            c5: out(&c.conv5, 5)?,
            c6: out(&c.conv6, 6)?,
            c6_1: out(&c.conv6_1, 6)?,
            cat2: cat(
                2,
                dec.concat(&dec.predict_flow2, &dec.deconv2, &dec.upsampled_flow3_to_2),
            )?,
            cat3: cat(
                3,
                dec.concat(&dec.predict_flow3, &dec.deconv3, &dec.upsampled_flow4_to_3),
            )?,
            cat4: cat(
                4,
                dec.concat(&dec.predict_flow4, &dec.deconv4, &dec.upsampled_flow5_to_4),
            )?,
            cat5: cat(
                5,
                dec.concat(&dec.predict_flow5, &dec.deconv5, &dec.upsampled_flow6_to_5),
            )?,
            flow6: out(&dec.predict_flow6, 6)?,
            flow5: out(&dec.predict_flow5, 5)?,
            flow4: out(&dec.predict_flow4, 4)?,
            flow3: out(&dec.predict_flow3, 3)?,
            flow2: out(&dec.predict_flow2, 2)?,
        })
    }
}

/// FlowNet2-CSS on the device: weights in one buffer per tensor.
pub struct GpuFlowNet2Css {
    net: FlowNet2Css<GpuLayer>,
    kernels: KernelPolicy,
    workspace: Mutex<Option<Workspace>>,
    weight_bytes: u64,
}

/// Device memory of one forward pass.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FlowMemory {
    /// Bytes held by the weights (as uploaded, padded for the kernels).
    pub weight_bytes: u64,
    /// The engine's peak during the last `forward` (weights included).
    pub peak_bytes: u64,
}

impl GpuFlowNet2Css {
    /// Load straight from a checkpoint: each tensor is read, converted,
    /// uploaded into its own buffer and dropped, so the host never holds
    /// the whole model as f32.
    pub fn load(gpu: &Gpu, path: impl AsRef<Path>) -> Result<Self> {
        let before = gpu.memory().live_bytes;
        let (net, _) = Weights::load(path, &PREFIXES, |w| {
            FlowNet2Css::build(&mut |name, spec| {
                let l = Layer::load(w, name, spec)?;
                GpuLayer::new(gpu, name, spec, &l.weight, l.bias.as_ref())
            })
        })?;
        Self::with_net(gpu, net, before)
    }

    /// Random weights (as `FlowNet2Css::random`) made layer by layer on the
    /// host and uploaded, for benchmarks.
    pub fn random(gpu: &Gpu, seed: u64) -> Result<Self> {
        let before = gpu.memory().live_bytes;
        let mut i = 0u64;
        let net = FlowNet2Css::build(&mut |name, spec| {
            i += 1;
            let l = Layer::random(spec, Layer::random_seed(seed, i));
            GpuLayer::new(gpu, name, spec, &l.weight, l.bias.as_ref())
        })?;
        Self::with_net(gpu, net, before)
    }

    /// Upload a host model.
    pub fn new(gpu: &Gpu, model: &FlowNet2Css<Layer>) -> Result<Self> {
        let by_name: HashMap<String, &Layer> = model.layers().into_iter().collect();
        let before = gpu.memory().live_bytes;
        let net = FlowNet2Css::build(&mut |name, spec| {
            let l = by_name
                .get(name)
                .ok_or_else(|| Error::Invalid(format!("host model has no layer {name}")))?;
            GpuLayer::new(gpu, name, spec, &l.weight, l.bias.as_ref())
        })?;
        Self::with_net(gpu, net, before)
    }

    fn with_net(gpu: &Gpu, net: FlowNet2Css<GpuLayer>, before: u64) -> Result<Self> {
        Ok(GpuFlowNet2Css {
            net,
            kernels: KernelPolicy::for_gpu(gpu)?,
            workspace: Mutex::new(None),
            weight_bytes: gpu.memory().live_bytes.saturating_sub(before),
        })
    }

    /// Choose the kernels by `kernels` instead of `KernelPolicy::for_gpu`'s.
    pub fn set_kernels(&mut self, kernels: KernelPolicy) {
        self.kernels = kernels;
    }

    pub fn parameters(&self) -> usize {
        self.net.parameters()
    }

    pub fn weight_bytes(&self) -> u64 {
        self.weight_bytes
    }

    /// Run on `[N, 3, 2, H, W]` RGB 0..255 and return `[N, 2, H, W]` flow in
    /// pixels, with the device's peak memory during the run.
    pub fn forward_with_memory(&self, gpu: &Gpu, input: &Tensor) -> Result<(Tensor, MemoryStats)> {
        let y = self.run(gpu, input, true, |pass, out| {
            Ok(pass.finish(&[out])?.remove(0))
        })?;
        Ok((y, gpu.memory()))
    }

    /// Run on `[N, 3, 2, H, W]` and leave the `[N, 2, H, W]` flow on the
    /// device: submitted, not waited for, nothing read back (the pipeline
    /// crops from it). Does not reset the engine's peak memory.
    pub fn forward_on_device(&self, gpu: &Gpu, input: &Tensor) -> Result<GpuTensor> {
        self.run(gpu, input, false, |pass, out| {
            pass.submit()?;
            Ok(out.clone())
        })
    }

    /// Check the input, make the workspace for its size, record the network
    /// and hand the pass and the output tensor to `finish`.
    fn run<T>(
        &self,
        gpu: &Gpu,
        input: &Tensor,
        reset_peak: bool,
        finish: impl FnOnce(Pass, &GpuTensor) -> Result<T>,
    ) -> Result<T> {
        let [n, h, w] = check_input(input.shape(), Some(input))?;
        let (h64, w64) = run_size(h, w);
        let mut guard = self.workspace.lock().unwrap_or_else(|e| e.into_inner());
        if guard.as_ref().map(|ws| ws.key) != Some((n, h64, w64)) {
            // Free the old workspace before allocating the new one.
            *guard = None;
            let resize = (h64, w64) != (h, w);
            *guard = Some(Workspace::new(gpu, &self.net, (n, h64, w64), resize)?);
        }
        let ws = guard.as_ref().expect("just created");
        if reset_peak {
            gpu.reset_peak();
        }
        let frames = gpu.upload(input)?;
        let out = gpu.alloc(&[n, 2, h, w])?;
        let mut pass = gpu.pass();
        self.record(&mut pass, ws, &frames, &out)?;
        finish(pass, &out)
    }

    pub fn forward(&self, gpu: &Gpu, input: &Tensor) -> Result<Tensor> {
        self.forward_with_memory(gpu, input).map(|r| r.0)
    }

    /// Compile every kernel a forward of a `[N, 3, 2, H, W]` input of
    /// `shape` dispatches, now rather than in the first forward; returns the
    /// wall time. The forward is recorded on zero frames and never
    /// submitted (the workspace for that size stays, as after a forward).
    pub fn prepare(&self, gpu: &Gpu, shape: &[usize]) -> Result<std::time::Duration> {
        let zeros = Tensor::new(shape.to_vec(), vec![0.0; shape.iter().product()])?;
        self.run(gpu, &zeros, false, |pass, _| pass.compile())
    }

    /// Run with every dispatch submitted and timed on its own, for finding
    /// hot spots: the wall time of each, labelled by layer.
    pub fn forward_profiled(&self, gpu: &Gpu, input: &Tensor) -> Result<(Tensor, Vec<StepTime>)> {
        self.run(gpu, input, false, |pass, out| {
            let (mut y, times) = pass.finish_profiled(&[out])?;
            Ok((y.remove(0), times))
        })
    }

    fn record(
        &self,
        pass: &mut Pass,
        ws: &Workspace,
        frames: &GpuTensor,
        out: &GpuTensor,
    ) -> Result<()> {
        let (n, h64, w64) = ws.key;
        let (h, w) = (frames.shape[3], frames.shape[4]);
        let resized = (h64, w64) != (h, w);
        pass.set_label("resize frames");
        let src = if resized {
            // [N, 3, 2, H, W] is [N, 6, H, W] with channel c * 2 + f.
            let planes = frames.view(&[n, 6, h, w])?;
            resize_into(
                pass,
                Channels::all(&planes),
                Channels::all(&ws.resized),
                Filter::Bilinear,
                FlowScale::NONE,
            )?;
            &ws.resized
        } else {
            frames
        };
        pass.set_label("normalize");
        channel_means_into(pass, src, &ws.means)?;
        normalize_into(pass, src, &ws.means, ws.x.all(), RGB_MAX)?;
        normalize_into(pass, src, &ws.means, ws.stage.part(0), RGB_MAX)?;

        self.record_flownetc(pass, ws)?;
        self.record_upsample(pass, ws, Filter::Bilinear, Channels::all(&ws.flow))?;
        self.record_stage_input(pass, ws)?;
        self.record_flownets(pass, ws, &self.net.flownets_1)?;
        self.record_upsample(pass, ws, Filter::Bilinear, Channels::all(&ws.flow))?;
        self.record_stage_input(pass, ws)?;
        self.record_flownets(pass, ws, &self.net.flownets_2)?;
        if !resized {
            return self.record_upsample(pass, ws, Filter::Nearest, Channels::all(out));
        }
        self.record_upsample(pass, ws, Filter::Nearest, Channels::all(&ws.flow))?;
        pass.set_label("resize flow");
        let scale = FlowScale(w as f32 / w64 as f32, h as f32 / h64 as f32);
        resize_into(
            pass,
            Channels::all(&ws.flow),
            Channels::all(out),
            Filter::Bilinear,
            scale,
        )
    }

    fn record_upsample(
        &self,
        pass: &mut Pass,
        ws: &Workspace,
        filter: Filter,
        out: Channels,
    ) -> Result<()> {
        pass.set_label("upsample flow");
        let scale = FlowScale(DIV_FLOW, DIV_FLOW);
        resize_into(pass, Channels::all(&ws.flow2), out, filter, scale)
    }

    fn record_stage_input(&self, pass: &mut Pass, ws: &Workspace) -> Result<()> {
        pass.set_label("warp + norm");
        stage_input_into(
            pass,
            ws.x.all(),
            Channels::all(&ws.flow),
            ws.stage.part(1),
            DIV_FLOW,
        )
    }

    fn record_flownetc(&self, pass: &mut Pass, ws: &Workspace) -> Result<()> {
        let c = &self.net.flownetc;
        let a = self.kernels;
        let all = Channels::all;
        // Frame 0: conv2's output is also the decoder's level-2 skip.
        c.conv1.record(pass, ws.x.part(0), all(&ws.c1), a)?;
        c.conv2.record(pass, all(&ws.c1), ws.cat2.part(0), a)?;
        c.conv3.record(pass, ws.cat2.part(0), all(&ws.c3), a)?;
        c.conv1.record(pass, ws.x.part(1), all(&ws.c1b), a)?;
        c.conv2.record(pass, all(&ws.c1b), all(&ws.c2b), a)?;
        c.conv3.record(pass, all(&ws.c2b), all(&ws.c3b), a)?;
        pass.set_label("flownetc.corr");
        correlation_into(
            pass,
            &ws.c3,
            &ws.c3b,
            ws.in3_1.part(1),
            MAX_DISPLACEMENT,
            CORR_STRIDE,
            LEAKY,
        )?;
        c.conv_redir
            .record(pass, all(&ws.c3), ws.in3_1.part(0), a)?;
        c.conv3_1.record(pass, ws.in3_1.all(), ws.cat3.part(0), a)?;
        self.record_tail(
            pass,
            ws,
            [
                &c.conv4, &c.conv4_1, &c.conv5, &c.conv5_1, &c.conv6, &c.conv6_1,
            ],
        )?;
        self.record_decoder(pass, ws, &c.decoder)
    }

    fn record_flownets(
        &self,
        pass: &mut Pass,
        ws: &Workspace,
        s: &FlowNetS<GpuLayer>,
    ) -> Result<()> {
        let a = self.kernels;
        let all = Channels::all;
        s.conv1.record(pass, ws.stage.all(), all(&ws.c1), a)?;
        s.conv2.record(pass, all(&ws.c1), ws.cat2.part(0), a)?;
        s.conv3.record(pass, ws.cat2.part(0), all(&ws.c3), a)?;
        s.conv3_1.record(pass, all(&ws.c3), ws.cat3.part(0), a)?;
        self.record_tail(
            pass,
            ws,
            [
                &s.conv4, &s.conv4_1, &s.conv5, &s.conv5_1, &s.conv6, &s.conv6_1,
            ],
        )?;
        self.record_decoder(pass, ws, &s.decoder)
    }

    /// conv4 .. conv6_1, from conv3_1's output in `cat3`; conv4_1 and
    /// conv5_1 write into their concatenations.
    fn record_tail(&self, pass: &mut Pass, ws: &Workspace, l: [&GpuLayer; 6]) -> Result<()> {
        let a = self.kernels;
        let all = Channels::all;
        l[0].record(pass, ws.cat3.part(0), all(&ws.c4), a)?;
        l[1].record(pass, all(&ws.c4), ws.cat4.part(0), a)?;
        l[2].record(pass, ws.cat4.part(0), all(&ws.c5), a)?;
        l[3].record(pass, all(&ws.c5), ws.cat5.part(0), a)?;
        l[4].record(pass, ws.cat5.part(0), all(&ws.c6), a)?;
        l[5].record(pass, all(&ws.c6), all(&ws.c6_1), a)
    }

    /// Each level: the flow prediction, its upsampling and the deconvolution
    /// into the next level's concatenation (parts 2 and 1).
    fn record_decoder(&self, pass: &mut Pass, ws: &Workspace, d: &Decoder<GpuLayer>) -> Result<()> {
        let a = self.kernels;
        let all = Channels::all;
        d.predict_flow6
            .record(pass, all(&ws.c6_1), all(&ws.flow6), a)?;
        d.upsampled_flow6_to_5
            .record(pass, all(&ws.flow6), ws.cat5.part(2), a)?;
        d.deconv5.record(pass, all(&ws.c6_1), ws.cat5.part(1), a)?;
        d.predict_flow5
            .record(pass, ws.cat5.all(), all(&ws.flow5), a)?;
        d.upsampled_flow5_to_4
            .record(pass, all(&ws.flow5), ws.cat4.part(2), a)?;
        d.deconv4.record(pass, ws.cat5.all(), ws.cat4.part(1), a)?;
        d.predict_flow4
            .record(pass, ws.cat4.all(), all(&ws.flow4), a)?;
        d.upsampled_flow4_to_3
            .record(pass, all(&ws.flow4), ws.cat3.part(2), a)?;
        d.deconv3.record(pass, ws.cat4.all(), ws.cat3.part(1), a)?;
        d.predict_flow3
            .record(pass, ws.cat3.all(), all(&ws.flow3), a)?;
        d.upsampled_flow3_to_2
            .record(pass, all(&ws.flow3), ws.cat2.part(2), a)?;
        d.deconv2.record(pass, ws.cat3.all(), ws.cat2.part(1), a)?;
        d.predict_flow2
            .record(pass, ws.cat2.all(), all(&ws.flow2), a)
    }
}
