//! The FlowNet2 ops on the GPU against their CPU references (random inputs,
//! awkward sizes, NaN-poisoned outputs), and the references against
//! identities that do not share their code.

mod common;

use common::{gpu, seed};
use dtp::ops::concat::{concat_channels_ref, slice_channels_ref};
use dtp::ops::conv::conv2d::conv2d_ref;
use dtp::ops::conv::deconv2d::deconv2d_ref;
use dtp::ops::image::correlation::{correlation, correlation_into, correlation_ref};
use dtp::ops::image::normalize::{channel_means, normalize_into, normalize_ref};
use dtp::ops::image::resample::{resize, resize_into, resize_ref, Filter, FlowScale};
use dtp::ops::image::warp::{
    channel_norm, channel_norm_into, channel_norm_ref, stage_input_into, stage_input_ref, warp,
    warp_into, warp_ref,
};
use dtp::ops::nn::activation::activation_ref;
use dtp::ops::{Activation, Channels, DeconvAlgo, GpuConv2d, GpuDeconv2d, KernelPolicy};
use dtp::Tensor;

const TOL: f64 = 1e-4;

/// `common::assert_close`, printing the error so `--nocapture` lists them.
fn assert_close(what: &str, actual: &[f32], reference: &[f32], tol: f64) {
    eprintln!("{what}: {}", dtp::tensor::compare(actual, reference));
    common::assert_close(what, actual, reference, tol);
}

/// Channels `offset..offset + count` of a downloaded tensor, and a check
/// that every other channel still holds the NaN poison.
fn slice_and_untouched(t: &Tensor, offset: usize, count: usize) -> Tensor {
    let c = t.shape()[1];
    let rest: Vec<usize> = (0..c)
        .filter(|i| *i < offset || *i >= offset + count)
        .collect();
    for &r in &rest {
        let s = slice_channels_ref(t, r, 1).unwrap();
        assert!(
            s.data().iter().all(|v| v.is_nan()),
            "channel {r} outside the slice {offset}..{} was written",
            offset + count
        );
    }
    slice_channels_ref(t, offset, count).unwrap()
}

struct DeconvCase {
    input: [usize; 4],
    cout: usize,
    k: (usize, usize),
    stride: (usize, usize),
    pad: (usize, usize),
    bias: bool,
}

fn deconv_cases() -> Vec<DeconvCase> {
    let c = |input, cout, k, stride, pad, bias| DeconvCase {
        input,
        cout,
        k,
        stride,
        pad,
        bias,
    };
    vec![
        // FlowNet's two kinds: features with bias, and 2 -> 2 flow upsampling.
        c([1, 5, 6, 7], 9, (4, 4), (2, 2), (1, 1), true),
        c([2, 2, 5, 4], 2, (4, 4), (2, 2), (1, 1), false),
        c([1, 2, 1, 1], 2, (4, 4), (2, 2), (1, 1), true),
        c([1, 70, 3, 5], 33, (4, 4), (2, 2), (1, 1), true),
        // Awkward: unequal strides and padding, a stride above the kernel
        // (phases with no taps at all: bias only), stride 1.
        c([1, 4, 7, 5], 17, (3, 2), (2, 3), (1, 0), true),
        c([2, 3, 4, 4], 5, (2, 2), (3, 3), (0, 0), true),
        c([1, 6, 5, 6], 4, (3, 3), (1, 1), (1, 1), false),
        // Padding above the phase (first_q > 0 for several phases).
        c([1, 3, 5, 6], 6, (5, 5), (2, 2), (2, 2), true),
        c([2, 2, 4, 7], 3, (4, 5), (3, 3), (2, 3), false),
    ]
}

fn run_deconv(algo: DeconvAlgo, salt: u64) {
    let gpu = gpu();
    for (i, case) in deconv_cases().iter().enumerate() {
        let s = seed(salt + i as u64);
        let x = Tensor::random(&case.input, s, -1.0, 1.0);
        let w = Tensor::random(
            &[case.input[1], case.cout, case.k.0, case.k.1],
            s + 1,
            -0.5,
            0.5,
        );
        let b = case
            .bias
            .then(|| Tensor::random(&[case.cout], s + 2, -1.0, 1.0));
        let expect = deconv2d_ref(&x, &w, b.as_ref(), case.stride, case.pad).unwrap();
        let d = GpuDeconv2d::new(gpu, &w, b.as_ref(), case.stride, case.pad).unwrap();
        let gx = gpu.upload(&x).unwrap();
        for act in [Activation::None, Activation::LeakyRelu(0.1)] {
            let mut pass = gpu.pass();
            let y = d.record(&mut pass, &gx, act, algo).unwrap();
            let got = pass.finish(&[&y]).unwrap().remove(0);
            assert_eq!(got.shape(), expect.shape(), "case {i}");
            assert_close(
                &format!("deconv2d {algo:?} case {i} {act:?}"),
                got.data(),
                activation_ref(&expect, act).data(),
                TOL,
            );
        }
    }
}

#[test]
fn deconv2d_direct_matches_reference() {
    run_deconv(DeconvAlgo::Direct, 200);
}

#[test]
fn deconv2d_register_tiled_matches_reference() {
    run_deconv(DeconvAlgo::RegisterTiled, 210);
}

#[test]
fn deconv2d_blocked_matches_reference() {
    run_deconv(DeconvAlgo::Blocked, 215);
}

/// ConvTranspose2d(stride s, pad p) = Conv2d over the input dilated by s
/// with (k - 1 - p) zero padding and the kernel flipped and transposed.
#[test]
fn deconv2d_reference_is_a_dilated_convolution() {
    let s = seed(220);
    let (cin, cout, k, stride, pad) = (3, 4, 4, 2, 1);
    let x = Tensor::random(&[1, cin, 5, 6], s, -1.0, 1.0);
    let w = Tensor::random(&[cin, cout, k, k], s + 1, -1.0, 1.0);
    let (h, wd) = (5, 6);
    let (dh, dw) = ((h - 1) * stride + 1, (wd - 1) * stride + 1);
    let mut dil = Tensor::zeros(&[1, cin, dh, dw]);
    for c in 0..cin {
        for y in 0..h {
            for xx in 0..wd {
                dil.data_mut()[(c * dh + y * stride) * dw + xx * stride] =
                    x.data()[(c * h + y) * wd + xx];
            }
        }
    }
    let flipped = Tensor::from_fn(&[cout, cin, k, k], |i| {
        let (co, ci, ky, kx) = (i / (cin * k * k), (i / (k * k)) % cin, (i / k) % k, i % k);
        w.data()[((ci * cout + co) * k + (k - 1 - ky)) * k + (k - 1 - kx)]
    });
    let q = k - 1 - pad;
    let expect = conv2d_ref(&dil, &flipped, None, (1, 1), (q, q)).unwrap();
    let got = deconv2d_ref(&x, &w, None, (stride, stride), (pad, pad)).unwrap();
    assert_eq!(got.shape(), [1, cout, 10, 12]);
    assert_close("deconv as dilated conv", got.data(), expect.data(), 1e-6);
}

#[test]
fn deconv2d_writes_channel_slices() {
    let gpu = gpu();
    let s = seed(230);
    let x = Tensor::random(&[2, 9, 3, 4], s, -1.0, 1.0);
    let w = Tensor::random(&[5, 6, 4, 4], s + 1, -0.5, 0.5);
    let b = Tensor::random(&[6], s + 2, -0.5, 0.5);
    let d = GpuDeconv2d::new(gpu, &w, Some(&b), (2, 2), (1, 1)).unwrap();
    let xs = slice_channels_ref(&x, 3, 5).unwrap();
    let expect = activation_ref(
        &deconv2d_ref(&xs, &w, Some(&b), (2, 2), (1, 1)).unwrap(),
        Activation::LeakyRelu(0.1),
    );
    let gx = gpu.upload(&x).unwrap();
    for algo in [
        DeconvAlgo::Direct,
        DeconvAlgo::RegisterTiled,
        DeconvAlgo::Blocked,
    ] {
        let out = gpu.alloc(&[2, 10, 6, 8]).unwrap();
        let mut pass = gpu.pass();
        d.record_into(
            &mut pass,
            Channels::range(&gx, 3, 5),
            Channels::range(&out, 2, 6),
            Activation::LeakyRelu(0.1),
            algo,
        )
        .unwrap();
        let got = pass.finish(&[&out]).unwrap().remove(0);
        let got = slice_and_untouched(&got, 2, 6);
        assert_close(
            &format!("deconv2d slice {algo:?}"),
            got.data(),
            expect.data(),
            TOL,
        );
    }
    // A slice that does not fit is an error, not a stray write.
    let out = gpu.alloc(&[2, 10, 6, 8]).unwrap();
    let e = d
        .record_into(
            &mut gpu.pass(),
            Channels::range(&gx, 3, 5),
            Channels::range(&out, 6, 6),
            Activation::None,
            DeconvAlgo::Direct,
        )
        .unwrap_err();
    assert!(e.to_string().contains("cannot hold"), "{e}");
}

/// FlowNet's concatenations: a convolution, a deconvolution and a flow
/// upsampling writing into one tensor equal `torch.cat` of the three.
#[test]
fn concatenation_by_slices_matches_cat() {
    let gpu = gpu();
    let s = seed(240);
    let feat = Tensor::random(&[1, 8, 6, 4], s, -1.0, 1.0);
    let coarse = Tensor::random(&[1, 16, 3, 2], s + 1, -1.0, 1.0);
    let flow = Tensor::random(&[1, 2, 3, 2], s + 2, -1.0, 1.0);
    let wc = Tensor::random(&[5, 8, 3, 3], s + 3, -0.5, 0.5);
    let wd = Tensor::random(&[16, 4, 4, 4], s + 4, -0.5, 0.5);
    let wf = Tensor::random(&[2, 2, 4, 4], s + 5, -0.5, 0.5);
    let leaky = Activation::LeakyRelu(0.1);
    let a = activation_ref(
        &conv2d_ref(&feat, &wc, None, (1, 1), (1, 1)).unwrap(),
        leaky,
    );
    let b = activation_ref(
        &deconv2d_ref(&coarse, &wd, None, (2, 2), (1, 1)).unwrap(),
        leaky,
    );
    let c = deconv2d_ref(&flow, &wf, None, (2, 2), (1, 1)).unwrap();
    let expect = concat_channels_ref(&[&a, &b, &c]).unwrap();
    let out = gpu.alloc(&[1, 11, 6, 4]).unwrap();
    let conv = GpuConv2d::new(gpu, &wc, None, (1, 1), (1, 1)).unwrap();
    let dec = GpuDeconv2d::new(gpu, &wd, None, (2, 2), (1, 1)).unwrap();
    let up = GpuDeconv2d::new(gpu, &wf, None, (2, 2), (1, 1)).unwrap();
    let (gf, gc, gfl) = (
        gpu.upload(&feat).unwrap(),
        gpu.upload(&coarse).unwrap(),
        gpu.upload(&flow).unwrap(),
    );
    let mut pass = gpu.pass();
    let algo = conv
        .choose(&KernelPolicy::for_gpu(gpu).unwrap(), &gf.shape)
        .unwrap();
    conv.record_into(
        &mut pass,
        Channels::all(&gf),
        Channels::range(&out, 0, 5),
        None,
        leaky,
        algo,
    )
    .unwrap();
    let dalgo = KernelPolicy::for_gpu(gpu).unwrap().deconv();
    dec.record_into(
        &mut pass,
        Channels::all(&gc),
        Channels::range(&out, 5, 4),
        leaky,
        dalgo,
    )
    .unwrap();
    up.record_into(
        &mut pass,
        Channels::all(&gfl),
        Channels::range(&out, 9, 2),
        Activation::None,
        dalgo,
    )
    .unwrap();
    let got = pass.finish(&[&out]).unwrap().remove(0);
    assert_close("concatenation by slices", got.data(), expect.data(), TOL);
}

#[test]
fn correlation_matches_reference() {
    let gpu = gpu();
    for (i, (shape, max_disp, stride2)) in [
        ([1, 16, 9, 13], 4, 1),
        ([2, 32, 8, 6], 20, 2),
        ([1, 256, 6, 11], 20, 2),
        ([1, 3, 1, 1], 2, 2),
    ]
    .into_iter()
    .enumerate()
    {
        let s = seed(300 + i as u64);
        let a = Tensor::random(&shape, s, -1.0, 1.0);
        let b = Tensor::random(&shape, s + 1, -1.0, 1.0);
        let expect = correlation_ref(&a, &b, max_disp, stride2).unwrap();
        let (ga, gb) = (gpu.upload(&a).unwrap(), gpu.upload(&b).unwrap());
        let mut pass = gpu.pass();
        let y = correlation(&mut pass, &ga, &gb, max_disp, stride2, Activation::None).unwrap();
        let got = pass.finish(&[&y]).unwrap().remove(0);
        assert_eq!(got.shape(), expect.shape());
        assert_close(
            &format!("correlation {shape:?}"),
            got.data(),
            expect.data(),
            TOL,
        );
    }
}

/// FlowNetC's use: 441 channels with LeakyReLU after conv_redir's 32.
#[test]
fn correlation_into_slice_with_leaky_relu() {
    let gpu = gpu();
    let s = seed(310);
    let a = Tensor::random(&[1, 40, 5, 7], s, -1.0, 1.0);
    let b = Tensor::random(&[1, 40, 5, 7], s + 1, -1.0, 1.0);
    let leaky = Activation::LeakyRelu(0.1);
    let expect = activation_ref(&correlation_ref(&a, &b, 20, 2).unwrap(), leaky);
    assert_eq!(expect.shape(), [1, 441, 5, 7]);
    let out = gpu.alloc(&[1, 473, 5, 7]).unwrap();
    let (ga, gb) = (gpu.upload(&a).unwrap(), gpu.upload(&b).unwrap());
    let mut pass = gpu.pass();
    correlation_into(
        &mut pass,
        &ga,
        &gb,
        Channels::range(&out, 32, 441),
        20,
        2,
        leaky,
    )
    .unwrap();
    let got = slice_and_untouched(&pass.finish(&[&out]).unwrap()[0], 32, 441);
    assert_close("correlation slice", got.data(), expect.data(), TOL);
}

/// Channel order is dy outer, dx inner; each value is the channel mean.
#[test]
fn correlation_reference_layout() {
    let (c, h, w) = (4, 5, 6);
    let a = Tensor::random(&[1, c, h, w], seed(320), -1.0, 1.0);
    let b = Tensor::random(&[1, c, h, w], seed(321), -1.0, 1.0);
    let out = correlation_ref(&a, &b, 2, 1).unwrap();
    assert_eq!(out.shape(), [1, 25, h, w]);
    let at = |t: &Tensor, ch: usize, y: usize, x: usize| t.data()[(ch * h + y) * w + x];
    // dy = -1, dx = +2 is channel (1) * 5 + (4).
    let (y, x) = (3, 1);
    let want: f32 = (0..c)
        .map(|ch| at(&a, ch, y, x) * at(&b, ch, y - 1, x + 2))
        .sum::<f32>()
        / c as f32;
    assert!((at(&out, 5 + 4, y, x) - want).abs() < 1e-6);
    // Displacements off the map read zeros.
    assert_eq!(at(&out, 0, 0, 0), 0.0);
}

fn flow_field(shape: [usize; 4], s: u64) -> Tensor {
    // Mostly small fractional motion, some vectors far outside the image,
    // some exact integers (where floor and the fraction meet).
    let mut f = Tensor::random(&shape, s, -6.0, 6.0);
    for (i, v) in f.data_mut().iter_mut().enumerate() {
        match i % 17 {
            3 => *v *= 100.0,
            7 => *v = v.round(),
            11 => *v = -1e6,
            _ => {}
        }
    }
    f
}

#[test]
fn warp_matches_reference() {
    let gpu = gpu();
    for (i, shape) in [[2, 3, 11, 13], [1, 5, 1, 9], [1, 1, 64, 3]]
        .into_iter()
        .enumerate()
    {
        let s = seed(400 + i as u64);
        let img = Tensor::random(&shape, s, -1.0, 1.0);
        let flow = flow_field([shape[0], 2, shape[2], shape[3]], s + 1);
        let expect = warp_ref(&img, &flow).unwrap();
        let (gi, gf) = (gpu.upload(&img).unwrap(), gpu.upload(&flow).unwrap());
        let mut pass = gpu.pass();
        let y = warp(&mut pass, &gi, &gf).unwrap();
        let got = pass.finish(&[&y]).unwrap().remove(0);
        assert_close(&format!("warp {shape:?}"), got.data(), expect.data(), TOL);
    }
}

/// Integer flow is a shift with the border repeated; half-pixel flow is
/// the mean of two neighbours.
#[test]
fn warp_reference_shifts_and_clamps() {
    let img = Tensor::from_fn(&[1, 1, 3, 4], |i| i as f32);
    let mut flow = Tensor::zeros(&[1, 2, 3, 4]);
    flow.data_mut()[..12].iter_mut().for_each(|v| *v = 2.0);
    let out = warp_ref(&img, &flow).unwrap();
    assert_eq!(&out.data()[..4], &[2.0, 3.0, 3.0, 3.0]);
    flow.data_mut()[..12].iter_mut().for_each(|v| *v = -0.5);
    let out = warp_ref(&img, &flow).unwrap();
    assert_eq!(&out.data()[4..8], &[4.0, 4.5, 5.5, 6.5]);
}

#[test]
fn warp_into_slices() {
    let gpu = gpu();
    let s = seed(410);
    let big = Tensor::random(&[2, 7, 6, 5], s, -1.0, 1.0);
    let flows = Tensor::random(&[2, 4, 6, 5], s + 1, -3.0, 3.0);
    let img = slice_channels_ref(&big, 2, 3).unwrap();
    let flow = slice_channels_ref(&flows, 1, 2).unwrap();
    let expect = warp_ref(&img, &flow).unwrap();
    let (gb, gf) = (gpu.upload(&big).unwrap(), gpu.upload(&flows).unwrap());
    let out = gpu.alloc(&[2, 9, 6, 5]).unwrap();
    let mut pass = gpu.pass();
    warp_into(
        &mut pass,
        Channels::range(&gb, 2, 3),
        Channels::range(&gf, 1, 2),
        Channels::range(&out, 4, 3),
        1.0,
    )
    .unwrap();
    let got = slice_and_untouched(&pass.finish(&[&out]).unwrap()[0], 4, 3);
    assert_close("warp slices", got.data(), expect.data(), TOL);
    // Reading and writing one tensor through two bindings is refused.
    let e = warp_into(
        &mut gpu.pass(),
        Channels::range(&gb, 0, 3),
        Channels::range(&gf, 0, 2),
        Channels::range(&gb, 3, 3),
        1.0,
    )
    .unwrap_err();
    assert!(e.to_string().contains("different tensor"), "{e}");
}

#[test]
fn channel_norm_matches_reference() {
    let gpu = gpu();
    let s = seed(420);
    let x = Tensor::random(&[2, 3, 9, 10], s, -2.0, 2.0);
    let y = Tensor::random(&[2, 3, 9, 10], s + 1, -2.0, 2.0);
    let (gx, gy) = (gpu.upload(&x).unwrap(), gpu.upload(&y).unwrap());
    let mut pass = gpu.pass();
    let n = channel_norm(&mut pass, &gx).unwrap();
    let out = gpu.alloc(&[2, 4, 9, 10]).unwrap();
    channel_norm_into(
        &mut pass,
        Channels::all(&gx),
        Some(Channels::all(&gy)),
        Channels::range(&out, 1, 1),
    )
    .unwrap();
    let got = pass.finish(&[&n, &out]).unwrap();
    assert_close(
        "channel_norm",
        got[0].data(),
        channel_norm_ref(&x).unwrap().data(),
        TOL,
    );
    let mut diff = x.clone();
    diff.data_mut()
        .iter_mut()
        .zip(y.data())
        .for_each(|(a, b)| *a -= b);
    assert_close(
        "channel_norm of a difference",
        slice_and_untouched(&got[1], 1, 1).data(),
        channel_norm_ref(&diff).unwrap().data(),
        TOL,
    );
}

/// The fused warp + flow / 20 + norm kernel equals the concatenation of
/// the separate references.
#[test]
fn stage_input_matches_reference() {
    let gpu = gpu();
    let s = seed(430);
    let x = Tensor::random(&[2, 6, 10, 12], s, -0.5, 0.5);
    let flow = flow_field([2, 2, 10, 12], s + 1);
    let expect = slice_channels_ref(&stage_input_ref(&x, &flow, 20.0).unwrap(), 6, 6).unwrap();
    let (gx, gf) = (gpu.upload(&x).unwrap(), gpu.upload(&flow).unwrap());
    let out = gpu.alloc(&[2, 12, 10, 12]).unwrap();
    let mut pass = gpu.pass();
    stage_input_into(
        &mut pass,
        Channels::all(&gx),
        Channels::all(&gf),
        Channels::range(&out, 6, 6),
        20.0,
    )
    .unwrap();
    let got = slice_and_untouched(&pass.finish(&[&out]).unwrap()[0], 6, 6);
    assert_close("stage input", got.data(), expect.data(), TOL);
}

#[test]
fn resize_matches_reference() {
    let gpu = gpu();
    let cases = [
        // FlowNet's x4 upsamplings of flow (times 20).
        (
            [1, 2, 4, 5],
            (16, 20),
            Filter::Bilinear,
            FlowScale(20.0, 20.0),
        ),
        (
            [2, 2, 3, 4],
            (12, 16),
            Filter::Nearest,
            FlowScale(20.0, 20.0),
        ),
        // To and from multiples of 64, frames and flows.
        ([1, 6, 23, 17], (16, 12), Filter::Bilinear, FlowScale::NONE),
        (
            [1, 2, 16, 12],
            (23, 17),
            Filter::Bilinear,
            FlowScale(17.0 / 12.0, 23.0 / 16.0),
        ),
        ([2, 3, 5, 7], (9, 13), Filter::Nearest, FlowScale::NONE),
        ([1, 1, 1, 1], (3, 2), Filter::Bilinear, FlowScale::NONE),
    ];
    for (i, (shape, (ho, wo), filter, scale)) in cases.into_iter().enumerate() {
        let x = Tensor::random(&shape, seed(500 + i as u64), -1.0, 1.0);
        let expect = resize_ref(&x, ho, wo, filter, scale).unwrap();
        let gx = gpu.upload(&x).unwrap();
        let mut pass = gpu.pass();
        let y = resize(&mut pass, &gx, ho, wo, filter, scale).unwrap();
        let got = pass.finish(&[&y]).unwrap().remove(0);
        assert_close(
            &format!("resize {filter:?} {shape:?} -> {ho}x{wo}"),
            got.data(),
            expect.data(),
            TOL,
        );
    }
}

#[test]
fn resize_into_slices() {
    let gpu = gpu();
    let x = Tensor::random(&[1, 5, 4, 6], seed(510), -1.0, 1.0);
    let expect = resize_ref(
        &slice_channels_ref(&x, 1, 2).unwrap(),
        16,
        24,
        Filter::Bilinear,
        FlowScale(2.0, 3.0),
    )
    .unwrap();
    let gx = gpu.upload(&x).unwrap();
    let out = gpu.alloc(&[1, 4, 16, 24]).unwrap();
    let mut pass = gpu.pass();
    resize_into(
        &mut pass,
        Channels::range(&gx, 1, 2),
        Channels::range(&out, 2, 2),
        Filter::Bilinear,
        FlowScale(2.0, 3.0),
    )
    .unwrap();
    let got = slice_and_untouched(&pass.finish(&[&out]).unwrap()[0], 2, 2);
    assert_close("resize slices", got.data(), expect.data(), TOL);
}

/// Half-pixel bilinear x2 of [0, 1] is [0, 0.25, 0.75, 1]; nearest repeats.
#[test]
fn resize_reference_values() {
    let x = Tensor::new(vec![1, 1, 1, 2], vec![0.0, 1.0]).unwrap();
    let b = resize_ref(&x, 1, 4, Filter::Bilinear, FlowScale::NONE).unwrap();
    assert_eq!(b.data(), &[0.0, 0.25, 0.75, 1.0]);
    let n = resize_ref(&x, 1, 4, Filter::Nearest, FlowScale(2.0, 1.0)).unwrap();
    assert_eq!(n.data(), &[0.0, 0.0, 2.0, 2.0]);
    // Downsampling by 2 averages pairs (no antialiasing beyond that).
    let x = Tensor::new(vec![1, 1, 1, 4], vec![0.0, 2.0, 4.0, 6.0]).unwrap();
    let d = resize_ref(&x, 1, 2, Filter::Bilinear, FlowScale::NONE).unwrap();
    assert_eq!(d.data(), &[1.0, 5.0]);
}

#[test]
fn normalize_matches_reference() {
    let gpu = gpu();
    for (i, shape) in [[2, 3, 2, 9, 11], [1, 3, 2, 64, 128]]
        .into_iter()
        .enumerate()
    {
        let x = Tensor::random(&shape, seed(600 + i as u64), 0.0, 255.0);
        let expect = normalize_ref(&x, 255.0).unwrap();
        let (n, h, w) = (shape[0], shape[3], shape[4]);
        let gx = gpu.upload(&x).unwrap();
        let out = gpu.alloc(&[n, 12, h, w]).unwrap();
        let mut pass = gpu.pass();
        let means = channel_means(&mut pass, &gx, n).unwrap();
        normalize_into(&mut pass, &gx, &means, Channels::range(&out, 0, 6), 255.0).unwrap();
        let got = pass.finish(&[&out, &means]).unwrap();
        assert_close(
            &format!("normalize {shape:?}"),
            slice_and_untouched(&got[0], 0, 6).data(),
            expect.data(),
            TOL,
        );
        // The means themselves, against f64 sums.
        let hw2 = 2 * h * w;
        let want: Vec<f32> = (0..n * 3)
            .map(|p| {
                (x.data()[p * hw2..][..hw2]
                    .iter()
                    .map(|&v| v as f64)
                    .sum::<f64>()
                    / hw2 as f64) as f32
            })
            .collect();
        assert_close("channel means", got[1].data(), &want, 1e-6);
    }
}

#[test]
fn normalize_reference_layout() {
    // Sample 0: channel c, frame f holds 10 * c + f everywhere.
    let x = Tensor::from_fn(&[1, 3, 2, 2, 2], |i| (10 * (i / 8) + (i / 4) % 2) as f32);
    let y = normalize_ref(&x, 255.0).unwrap();
    for f in 0..2 {
        for c in 0..3 {
            let v = y.data()[(f * 3 + c) * 4];
            let want = (f as f32 - 0.5) / 255.0;
            assert!((v - want).abs() < 1e-7, "frame {f} channel {c}: {v}");
        }
    }
}

#[test]
fn ops_reject_mismatched_shapes() {
    let gpu = gpu();
    let a = gpu.upload(&Tensor::zeros(&[1, 4, 5, 5])).unwrap();
    let b = gpu.upload(&Tensor::zeros(&[1, 4, 5, 6])).unwrap();
    let e = correlation(&mut gpu.pass(), &a, &b, 4, 2, Activation::None).unwrap_err();
    assert!(e.to_string().contains("differ in shape"), "{e}");
    let e = correlation(&mut gpu.pass(), &a, &a, 5, 2, Activation::None).unwrap_err();
    assert!(e.to_string().contains("multiple of the stride"), "{e}");
    let flow = gpu.upload(&Tensor::zeros(&[1, 2, 5, 6])).unwrap();
    let e = warp(&mut gpu.pass(), &a, &flow).unwrap_err();
    assert!(e.to_string().contains("warp"), "{e}");
    let w = Tensor::zeros(&[3, 2, 4, 4]);
    let d = GpuDeconv2d::new(gpu, &w, None, (2, 2), (1, 1)).unwrap();
    let e = d
        .record(&mut gpu.pass(), &a, Activation::None, DeconvAlgo::Direct)
        .unwrap_err();
    assert!(e.to_string().contains("weight expects 3"), "{e}");
    assert!(GpuDeconv2d::new(gpu, &w, Some(&Tensor::zeros(&[3])), (2, 2), (1, 1)).is_err());
    let e = channel_norm_into(
        &mut gpu.pass(),
        Channels::all(&a),
        Some(Channels::all(&b)),
        Channels::range(&a, 0, 1),
    )
    .unwrap_err();
    assert!(e.to_string().contains("channel_norm"), "{e}");
}

/// Deep transposed convolutions near llvmpipe's loop limit: every deconv
/// kernel against the reference just below the refusal's bound (4x4 stride
/// 2, FlowNet's shape, and 1x1), and the refusal above it on llvmpipe.
#[test]
fn deep_deconv_matches_reference_and_past_the_limit_is_refused() {
    let gpu = gpu();
    // 2 * cin * (1 + kh + kh * kw) just under 65535.
    for (i, (cin, k, stride, pad)) in [(1560, 4, 2, 1), (10900, 1, 1, 0)].into_iter().enumerate() {
        let s = seed(300 + i as u64);
        let x = Tensor::random(&[1, cin, 3, 5], s, -1.0, 1.0);
        let w = Tensor::random(&[cin, 8, k, k], s + 1, -0.5, 0.5);
        let expect = deconv2d_ref(&x, &w, None, (stride, stride), (pad, pad)).unwrap();
        let d = GpuDeconv2d::new(gpu, &w, None, (stride, stride), (pad, pad)).unwrap();
        let gx = gpu.upload(&x).unwrap();
        for algo in [
            DeconvAlgo::Direct,
            DeconvAlgo::RegisterTiled,
            DeconvAlgo::Blocked,
        ] {
            let mut pass = gpu.pass();
            let y = d.record(&mut pass, &gx, Activation::None, algo).unwrap();
            let got = pass.finish(&[&y]).unwrap().remove(0);
            assert_close(
                &format!("{algo:?} cin {cin} k {k}"),
                got.data(),
                expect.data(),
                1e-4,
            );
        }
    }
    if gpu.loop_limit().is_some() {
        let w = Tensor::zeros(&[11000, 8, 1, 1]);
        let d = GpuDeconv2d::new(gpu, &w, None, (1, 1), (0, 0)).unwrap();
        let x = gpu.alloc(&[1, 11000, 1, 4]).unwrap();
        let mut pass = gpu.pass();
        let e = d
            .record(&mut pass, &x, Activation::None, DeconvAlgo::Blocked)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("11000 input channels") && e.contains("65535"),
            "{e}"
        );
    }
}
