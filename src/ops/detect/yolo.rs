//! Decoding of a YOLO head (Darknet's `[yolo]` layer at inference): sigmoid
//! offsets within the cell, exponential sizes scaled by the anchors,
//! sigmoid objectness and class probabilities. The layout stays
//! `[N, A * (5 + C), H, W]`; see shaders/yolo.wgsl.

use crate::engine::{GpuTensor, Kernel, Pass, Shader};
use crate::error::{Error, Result};
use crate::ops::dispatch_linear;
use crate::ops::shape::dims4;
use crate::tensor::Tensor;

pub const SHADER: Shader = Shader::new("yolo.wgsl", include_str!("../../../shaders/yolo.wgsl"));
/// Sigmoid offsets, anchor-scaled sizes and probabilities of a YOLO head.
pub const YOLO_DECODE: Kernel = Kernel::new(&SHADER, "yolo_decode");
/// Every kernel above, for `ops::all_kernels`.
pub const KERNELS: &[Kernel] = &[YOLO_DECODE];

/// At most this many anchors per head (YOLOv3 has 3).
pub const MAX_ANCHORS: usize = 8;

/// One head's decoding: its anchors (width, height in network-input pixels),
/// classes, and the network input size the grid divides.
#[derive(Clone, Debug, PartialEq)]
pub struct YoloHead {
    pub anchors: Vec<(f32, f32)>,
    pub classes: usize,
}

impl YoloHead {
    pub fn channels(&self) -> usize {
        self.anchors.len() * (5 + self.classes)
    }

    /// Grid size and pixel strides of `head` for a network input of `net_h x net_w`.
    fn geometry(&self, shape: &[usize], net_h: usize, net_w: usize) -> Result<[usize; 4]> {
        let [n, c, h, w] = dims4("yolo_decode", shape)?;
        if c != self.channels() || h == 0 || w == 0 {
            return Err(Error::op(
                "yolo_decode",
                format!(
                    "head {shape:?}: expected {} channels ({} anchors x (5 + {} classes))",
                    self.channels(),
                    self.anchors.len(),
                    self.classes
                ),
            ));
        }
        if self.anchors.is_empty() || self.anchors.len() > MAX_ANCHORS {
            return Err(Error::op(
                "yolo_decode",
                format!("{} anchors (1 to {MAX_ANCHORS})", self.anchors.len()),
            ));
        }
        if net_h == 0 || net_w == 0 {
            return Err(Error::op("yolo_decode", "empty network input"));
        }
        Ok([n, c, h, w])
    }
}

fn sigmoid(t: f64) -> f64 {
    1.0 / (1.0 + (-t).exp())
}

/// CPU reference (f64 arithmetic).
pub fn yolo_decode_ref(
    head: &Tensor,
    spec: &YoloHead,
    net_h: usize,
    net_w: usize,
) -> Result<Tensor> {
    let [n, c, h, w] = spec.geometry(head.shape(), net_h, net_w)?;
    let per = 5 + spec.classes;
    let (sx, sy) = (net_w as f64 / w as f64, net_h as f64 / h as f64);
    let mut out = Tensor::zeros(head.shape());
    for (i, (o, &t)) in out.data_mut().iter_mut().zip(head.data()).enumerate() {
        let (x, y, ch) = (i % w, (i / w) % h, (i / (w * h)) % c);
        let (a, k) = (ch / per, ch % per);
        let t = t as f64;
        let v = match k {
            0 => (x as f64 + sigmoid(t)) * sx,
            1 => (y as f64 + sigmoid(t)) * sy,
            2 => t.exp() * spec.anchors[a].0 as f64,
            3 => t.exp() * spec.anchors[a].1 as f64,
            _ => sigmoid(t),
        };
        *o = v as f32;
    }
    debug_assert_eq!(out.len(), n * c * h * w);
    Ok(out)
}

/// Mirrors `YoloParams` in shaders/yolo.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct YoloParams {
    pub n: u32,
    pub anchors: u32,
    pub classes: u32,
    pub h: u32,
    pub w: u32,
    pub stride_x: f32,
    pub stride_y: f32,
    pub _pad0: u32,
    pub anchor_wh: [[f32; 4]; MAX_ANCHORS / 2],
}

/// Decode `head` into a new tensor of the same shape.
pub fn yolo_decode(
    pass: &mut Pass,
    head: &GpuTensor,
    spec: &YoloHead,
    net_h: usize,
    net_w: usize,
) -> Result<GpuTensor> {
    let [n, _, h, w] = spec.geometry(&head.shape, net_h, net_w)?;
    let mut anchor_wh = [[0f32; 4]; MAX_ANCHORS / 2];
    for (k, &(aw, ah)) in spec.anchors.iter().enumerate() {
        anchor_wh[k / 2][2 * (k % 2)] = aw;
        anchor_wh[k / 2][2 * (k % 2) + 1] = ah;
    }
    let params = YoloParams {
        n: n as u32,
        anchors: spec.anchors.len() as u32,
        classes: spec.classes as u32,
        h: h as u32,
        w: w as u32,
        stride_x: net_w as f32 / w as f32,
        stride_y: net_h as f32 / h as f32,
        _pad0: 0,
        anchor_wh,
    };
    let out = pass.gpu().alloc(&head.shape)?;
    dispatch_linear(pass, YOLO_DECODE, &params, &[head, &out], head.len())?;
    Ok(out)
}
