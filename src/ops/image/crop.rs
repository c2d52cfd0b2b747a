//! Flow crops, clipping and scaling, and the ring of the last m crops per
//! pedestrian from which the ResNet-18 stacks are assembled (SPEC.md "Flow input").

use crate::engine::{GpuTensor, Kernel, Pass, Shader};
use crate::error::{Error, Result};
use crate::ops::dispatch_linear;
use crate::tensor::Tensor;

pub const SHADER: Shader = Shader::new("crop.wgsl", include_str!("../../../shaders/crop.wgsl"));
pub const CROP_FLOW: Kernel = Kernel::new(&SHADER, "crop_flow");
pub const ASSEMBLE_STACKS: Kernel = Kernel::new(&SHADER, "assemble_stacks");
/// Every kernel above, for `ops::all_kernels`.
pub const KERNELS: &[Kernel] = &[CROP_FLOW, ASSEMBLE_STACKS];

/// Side of a crop, as the ResNet-18 expects.
pub const CROP: usize = 224;
/// Flow values are clipped to +-50 px before scaling to 0..1.
pub const CLIP: f32 = 50.0;

/// Integer crop region `[xa, xb) x [ya, yb)` of a box in an image of
/// `w x h`: floor/ceil of the box, clamped to the image. `None` when empty or
/// when a coordinate is not finite; the sample is then skipped.
pub fn crop_region(b: [f32; 4], w: usize, h: usize) -> Option<[usize; 4]> {
    if b.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let clamp = |v: f32, hi: usize| v.max(0.0).min(hi as f32) as usize;
    let (xa, ya) = (clamp(b[0].floor(), w), clamp(b[1].floor(), h));
    let (xb, yb) = (clamp(b[2].ceil(), w), clamp(b[3].ceil(), h));
    (xb > xa && yb > ya).then_some([xa, ya, xb, yb])
}

/// The two source indices and the weight of the second for output `dst`
/// of PyTorch's bilinear resize with `align_corners=False`: half-pixel
/// centres, the coordinate clamped at 0, the indices at the last sample.
fn taps(dst: usize, in_len: usize, out_len: usize) -> (usize, usize, f64) {
    let s = ((dst as f64 + 0.5) * (in_len as f64 / out_len as f64) - 0.5).max(0.0);
    let i0 = (s.floor() as usize).min(in_len - 1);
    (i0, (i0 + 1).min(in_len - 1), s - i0 as f64)
}

/// CPU reference: the crop of `region` from `flow` (`[2, H, W]`), resized to
/// `size x size`, clipped and scaled: `[2, size, size]`.
pub fn crop_flow_ref(flow: &Tensor, region: [usize; 4], size: usize, clip: f32) -> Result<Tensor> {
    let (h, w) = match flow.shape() {
        [2, h, w] => (*h, *w),
        s => {
            return Err(Error::op(
                "crop_flow",
                format!("flow must be [2, H, W], got {s:?}"),
            ))
        }
    };
    let [xa, ya, xb, yb] = region;
    if xb <= xa || yb <= ya || xb > w || yb > h {
        return Err(Error::op(
            "crop_flow",
            format!("region {region:?} is empty or outside {w}x{h}"),
        ));
    }
    let (in_w, in_h) = (xb - xa, yb - ya);
    let mut out = Tensor::zeros(&[2, size, size]);
    for c in 0..2 {
        for oy in 0..size {
            let (y0, y1, ly) = taps(oy, in_h, size);
            for ox in 0..size {
                let (x0, x1, lx) = taps(ox, in_w, size);
                let at = |y: usize, x: usize| flow.data()[(c * h + ya + y) * w + xa + x] as f64;
                let top = at(y0, x0) * (1.0 - lx) + at(y0, x1) * lx;
                let bottom = at(y1, x0) * (1.0 - lx) + at(y1, x1) * lx;
                let d = top * (1.0 - ly) + bottom * ly;
                let clip = clip as f64;
                out.data_mut()[(c * size + oy) * size + ox] =
                    ((d.clamp(-clip, clip) + clip) / (2.0 * clip)) as f32;
            }
        }
    }
    Ok(out)
}

/// The RGB crop of `region` from `frame`, resized like the flow crops
/// (bilinear, half-pixel centres, no antialiasing), scaled to 0..1 and
/// normalised per channel, `(v / 255 - mean[c]) / std[c]`: `[3, size, size]`.
/// The RGB input variant's only crop per step, so it is made on the CPU,
/// for training and inference alike.
pub fn crop_rgb(
    frame: &image::RgbImage,
    region: [usize; 4],
    size: usize,
    mean: [f32; 3],
    std: [f32; 3],
) -> Result<Tensor> {
    let (w, h) = (frame.width() as usize, frame.height() as usize);
    let [xa, ya, xb, yb] = region;
    if xb <= xa || yb <= ya || xb > w || yb > h || size == 0 {
        return Err(Error::op(
            "crop_rgb",
            format!("region {region:?} is empty or outside {w}x{h} (crop size {size})"),
        ));
    }
    let (in_w, in_h) = (xb - xa, yb - ya);
    let px = frame.as_raw();
    let mut out = Tensor::zeros(&[3, size, size]);
    for oy in 0..size {
        let (y0, y1, ly) = taps(oy, in_h, size);
        for ox in 0..size {
            let (x0, x1, lx) = taps(ox, in_w, size);
            for c in 0..3 {
                let at = |y: usize, x: usize| px[((ya + y) * w + xa + x) * 3 + c] as f64;
                let top = at(y0, x0) * (1.0 - lx) + at(y0, x1) * lx;
                let bottom = at(y1, x0) * (1.0 - lx) + at(y1, x1) * lx;
                let v = (top * (1.0 - ly) + bottom * ly) / 255.0;
                out.data_mut()[(c * size + oy) * size + ox] =
                    ((v - mean[c] as f64) / std[c] as f64) as f32;
            }
        }
    }
    Ok(out)
}

/// CPU reference of a stack: crops oldest first, `[2m, size, size]`.
pub fn stack_ref(crops: &[Tensor]) -> Result<Tensor> {
    let mut data = Vec::new();
    for c in crops {
        data.extend_from_slice(c.data());
    }
    let s = crops.first().map_or(0, |c| c.shape()[1]);
    Tensor::new(vec![2 * crops.len(), s, s], data)
}

/// Mirrors `CropParams` in shaders/crop.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct CropParams {
    pub flow_h: u32,
    pub flow_w: u32,
    pub jobs: u32,
    pub size: u32,
    pub slots: u32,
    pub clip: f32,
    pub m: u32,
    pub _pad: u32,
}

/// One crop to write: the pedestrian's ring row, the slot, and its region.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CropJob {
    pub row: usize,
    pub slot: usize,
    pub region: [usize; 4],
}

/// The device ring: `[rows, slots, 2, size, size]`, one row per tracked pedestrian.
pub struct FlowRing {
    pub ring: GpuTensor,
    pub rows: usize,
    pub slots: usize,
    pub size: usize,
}

impl FlowRing {
    pub fn new(gpu: &crate::engine::Gpu, rows: usize, slots: usize, size: usize) -> Result<Self> {
        Ok(FlowRing {
            ring: gpu.alloc(&[rows, slots, 2, size, size])?,
            rows,
            slots,
            size,
        })
    }

    fn params(&self, flow_h: usize, flow_w: usize, jobs: usize, m: usize) -> CropParams {
        CropParams {
            flow_h: flow_h as u32,
            flow_w: flow_w as u32,
            jobs: jobs as u32,
            size: self.size as u32,
            slots: self.slots as u32,
            clip: CLIP,
            m: m as u32,
            _pad: 0,
        }
    }

    /// Crop every job's region of `flow` (`[2, H, W]`) into its ring slot.
    pub fn record_crops(&self, pass: &mut Pass, flow: &GpuTensor, jobs: &[CropJob]) -> Result<()> {
        let (h, w) = match flow.shape.as_slice() {
            [2, h, w] => (*h, *w),
            s => {
                return Err(Error::op(
                    "crop_flow",
                    format!("flow must be [2, H, W], got {s:?}"),
                ))
            }
        };
        if jobs.is_empty() {
            return Ok(());
        }
        let mut words = Vec::with_capacity(jobs.len() * 8);
        for j in jobs {
            let [xa, ya, xb, yb] = j.region;
            if xb <= xa
                || yb <= ya
                || xb > w
                || yb > h
                || j.row >= self.rows
                || j.slot >= self.slots
            {
                return Err(Error::op(
                    "crop_flow",
                    format!("bad crop job {j:?} for a {w}x{h} flow"),
                ));
            }
            words.extend([xa, ya, xb, yb, j.row, j.slot, 0, 0].map(|v| v as u32));
        }
        let table = upload_words(pass, &words)?;
        let params = self.params(h, w, jobs.len(), 0);
        let n = jobs.len() * 2 * self.size * self.size;
        dispatch_linear(pass, CROP_FLOW, &params, &[&table, flow, &self.ring], n)
    }

    /// The batch `[n, 2m, size, size]` for `(row, newest_slot)` pairs.
    pub fn record_stacks(
        &self,
        pass: &mut Pass,
        stacks: &[(usize, usize)],
        m: usize,
    ) -> Result<GpuTensor> {
        if m == 0 || m > self.slots || stacks.is_empty() {
            return Err(Error::op(
                "assemble_stacks",
                format!(
                    "{} stacks of {m} flows from a ring of {} slots",
                    stacks.len(),
                    self.slots
                ),
            ));
        }
        let mut words = Vec::with_capacity(stacks.len() * 2);
        for &(row, slot) in stacks {
            if row >= self.rows || slot >= self.slots {
                return Err(Error::op(
                    "assemble_stacks",
                    format!("row {row} slot {slot} outside the ring"),
                ));
            }
            words.extend([row as u32, slot as u32]);
        }
        let table = upload_words(pass, &words)?;
        let out = pass
            .gpu()
            .alloc(&[stacks.len(), 2 * m, self.size, self.size])?;
        let params = self.params(0, 0, stacks.len(), m);
        dispatch_linear(
            pass,
            ASSEMBLE_STACKS,
            &params,
            &[&table, &self.ring, &out],
            out.len(),
        )?;
        Ok(out)
    }
}

/// A small u32 table as a storage buffer (the shaders read it as `array<u32>`).
fn upload_words(pass: &Pass, words: &[u32]) -> Result<GpuTensor> {
    let as_f32: Vec<f32> = words.iter().map(|&w| f32::from_bits(w)).collect();
    pass.gpu().upload_slice(&[as_f32.len()], &as_f32)
}
