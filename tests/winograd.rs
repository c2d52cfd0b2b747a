//! Winograd F(4x4, 3x3) on the GPU against the direct CPU reference
//! (`conv2d_ref`, f64 accumulation): odd map sizes, channel counts that are
//! not multiples of any tile, channel slices, the epilogue, and every 3x3
//! stride-1 layer shape class of ResNet-18, YOLOv3 and FlowNet2-CSS on
//! small maps; and the device weight transform against `transform_weights`.
//! Outputs are poisoned with NaN.

mod common;

use common::{assert_close, gpu, seed};
use dtp::engine::AdapterChoice;
use dtp::ops::channels::Channels;
use dtp::ops::concat::slice_channels_ref;
use dtp::ops::conv::conv2d::{conv2d_ref, Residual};
use dtp::ops::conv::policy::{ConvShape, KernelPolicy};
use dtp::ops::conv::winograd::{transform_weights, Filters, WinogradWeights};
use dtp::ops::nn::activation::activation_ref;
use dtp::ops::nn::add::add_ref;
use dtp::ops::{Activation, ConvAlgo, GpuConv2d};
use dtp::tensor::compare;
use dtp::Tensor;

const TOL: f64 = 1e-4;

/// Winograd's result and the reference's on random x in `x_range`, weights
/// scaled as He initialisation would (so outputs stay O(|x|)).
fn run(
    input: [usize; 4],
    cout: usize,
    pad: usize,
    x_range: (f32, f32),
    salt: u64,
) -> (Tensor, Tensor) {
    let gpu = gpu();
    let s = seed(salt);
    let cin = input[1];
    let x = Tensor::random(&input, s, x_range.0, x_range.1);
    let bound = (6.0 / (9 * cin) as f32).sqrt();
    let w = Tensor::random(&[cout, cin, 3, 3], s + 1, -bound, bound);
    let b = Tensor::random(&[cout], s + 2, -0.5, 0.5);
    let expect = conv2d_ref(&x, &w, Some(&b), (1, 1), (pad, pad)).unwrap();
    let conv = GpuConv2d::new(gpu, &w, Some(&b), (1, 1), (pad, pad)).unwrap();
    let gx = gpu.upload(&x).unwrap();
    let mut pass = gpu.pass();
    let y = conv
        .record(&mut pass, &gx, None, Activation::None, ConvAlgo::Winograd)
        .unwrap();
    let got = pass.finish(&[&y]).unwrap().remove(0);
    assert_eq!(got.shape(), expect.shape());
    (got, expect)
}

fn check(what: &str, input: [usize; 4], cout: usize, pad: usize, salt: u64) {
    let (got, expect) = run(input, cout, pad, (-1.0, 1.0), salt);
    assert_close(
        &format!("winograd {what} {input:?} -> {cout}"),
        got.data(),
        expect.data(),
        TOL,
    );
}

#[test]
fn odd_sizes_match_the_direct_reference() {
    check("odd", [1, 5, 13, 17], 7, 1, 1);
    check("odd, batch", [2, 19, 9, 11], 37, 1, 2);
    check("no padding", [1, 6, 10, 13], 70, 0, 3);
    check("one pixel", [1, 3, 1, 1], 1, 1, 4);
    check("map under a tile", [3, 17, 3, 2], 33, 1, 5);
}

#[test]
fn resnet18_layer_shapes() {
    check("resnet layer1", [1, 64, 14, 15], 64, 1, 10);
    check("resnet layer2", [2, 128, 7, 9], 128, 1, 11);
    check("resnet layer3", [1, 256, 7, 7], 256, 1, 12);
    check("resnet layer4", [2, 512, 4, 5], 512, 1, 13);
}

#[test]
fn yolov3_layer_shapes() {
    check("yolo conv 0", [1, 3, 13, 17], 32, 1, 20);
    check("yolo 32->64", [1, 32, 11, 13], 64, 1, 21);
    check("yolo 64->128", [1, 64, 9, 10], 128, 1, 22);
    check("yolo 128->256", [1, 128, 8, 9], 256, 1, 23);
    check("yolo 256->512", [1, 256, 5, 7], 512, 1, 24);
    check("yolo 512->1024", [1, 512, 3, 5], 1024, 1, 25);
}

#[test]
fn flownet2css_layer_shapes() {
    check("flownetc conv3_1", [1, 473, 6, 8], 256, 1, 30);
    check("flownets conv3_1", [1, 256, 6, 8], 256, 1, 31);
    check("conv4_1 / conv5_1", [1, 512, 5, 4], 512, 1, 32);
    check("conv6_1", [1, 1024, 2, 3], 1024, 1, 33);
    check("predict_flow6", [1, 1024, 2, 3], 2, 1, 34);
    check("predict_flow2", [1, 194, 9, 13], 2, 1, 35);
}

/// The float32 error Winograd adds grows with the channel count and with
/// inputs of one sign (post-ReLU maps: the transforms' large coefficients
/// cancel less); it is scale-free otherwise. Printed as a table
/// (`--nocapture`), and each must still meet the tolerance.
#[test]
fn error_against_magnitude_and_channels() {
    let mut rows = Vec::new();
    for (i, &cin) in [16usize, 128, 512, 1024].iter().enumerate() {
        for (j, range) in [(-1.0f32, 1.0f32), (0.0, 1.0), (0.0, 100.0)]
            .into_iter()
            .enumerate()
        {
            let (got, expect) = run([1, cin, 8, 8], 32, 1, range, 40 + (i * 3 + j) as u64);
            let c = compare(got.data(), expect.data());
            rows.push((cin, range, c.rel_l2));
            assert!(c.rel_l2 < TOL, "cin {cin}, x in {range:?}: {c}");
        }
    }
    eprintln!("{:>6} {:>14} {:>12}", "cin", "x range", "rel L2");
    for (cin, r, e) in rows {
        eprintln!("{cin:>6} {:>14} {e:>12.2e}", format!("{:?}", r));
    }
}

#[test]
fn epilogue_and_channel_slices() {
    // leaky(conv(x) + b) + r with x from channels 2..8 of 11, r from channels
    // 4..15 of 17, the result into channels 1..12 of 13; then a ReLU block
    // with the residual before the activation.
    let gpu = gpu();
    let s = seed(50);
    let xbig = Tensor::random(&[2, 11, 9, 10], s, -1.0, 1.0);
    let x = slice_channels_ref(&xbig, 2, 6).unwrap();
    let w = Tensor::random(&[11, 6, 3, 3], s + 1, -0.5, 0.5);
    let b = Tensor::random(&[11], s + 2, -1.0, 1.0);
    let big = Tensor::random(&[2, 17, 9, 10], s + 3, -1.0, 1.0);
    let r = slice_channels_ref(&big, 4, 11).unwrap();
    let conv = GpuConv2d::new(gpu, &w, Some(&b), (1, 1), (1, 1)).unwrap();
    let (gx, gbig) = (gpu.upload(&xbig).unwrap(), gpu.upload(&big).unwrap());
    let base = conv2d_ref(&x, &w, Some(&b), (1, 1), (1, 1)).unwrap();
    let act = Activation::LeakyRelu(0.1);
    let expect = add_ref(&activation_ref(&base, act), &r).unwrap();
    let out = gpu.alloc(&[2, 13, 9, 10]).unwrap();
    let mut pass = gpu.pass();
    conv.record_into(
        &mut pass,
        Channels::range(&gx, 2, 6),
        Channels::range(&out, 1, 11),
        Some(Residual::AfterActivation(Channels::range(&gbig, 4, 11))),
        act,
        ConvAlgo::Winograd,
    )
    .unwrap();
    let got = pass.finish(&[&out]).unwrap().remove(0);
    let got = slice_channels_ref(&got, 1, 11).unwrap();
    assert_close(
        "winograd leaky + residual slice",
        got.data(),
        expect.data(),
        TOL,
    );

    let gr = gpu.upload(&r).unwrap();
    let gx = gpu.upload(&x).unwrap();
    let expect = activation_ref(&add_ref(&base, &r).unwrap(), Activation::Relu);
    let mut pass = gpu.pass();
    let y = conv
        .record(
            &mut pass,
            &gx,
            Some(&gr),
            Activation::Relu,
            ConvAlgo::Winograd,
        )
        .unwrap();
    let got = pass.finish(&[&y]).unwrap().remove(0);
    assert_close("winograd residual + relu", got.data(), expect.data(), TOL);
}

#[test]
fn refused_where_it_does_not_apply() {
    let gpu = gpu();
    let x = gpu.upload(&Tensor::zeros(&[1, 4, 8, 8])).unwrap();
    let w = Tensor::zeros(&[5, 4, 3, 3]);
    let strided = GpuConv2d::new(gpu, &w, None, (2, 2), (1, 1)).unwrap();
    let mut pass = gpu.pass();
    let Err(e) = strided.record(&mut pass, &x, None, Activation::None, ConvAlgo::Winograd) else {
        panic!("stride 2 was not refused");
    };
    let e = e.to_string();
    assert!(
        e.contains("3x3 stride-1") && e.contains("stride (2, 2)"),
        "{e}"
    );
}

#[test]
fn policy_chooses_winograd_on_deep_3x3_stride_1_layers_only() {
    let cpu = KernelPolicy {
        adapter: AdapterChoice::Cpu,
        conv: None,
        winograd: true,
        deconv: None,
        weight_grad: None,
    };
    let shape = |cin, cout, k, stride, ready| ConvShape {
        n: 1,
        cin,
        cout,
        ho: 28,
        wo: 28,
        kh: k,
        kw: k,
        stride: (stride, stride),
        pad: (k / 2, k / 2),
        im2col_fits: true,
        winograd_weights: ready,
    };
    assert_eq!(cpu.conv(&shape(64, 64, 3, 1, true)), ConvAlgo::Winograd);
    // No transformed weights (the trainer's), stride 2, 1x1, two outputs.
    assert_ne!(cpu.conv(&shape(64, 64, 3, 1, false)), ConvAlgo::Winograd);
    assert_ne!(cpu.conv(&shape(64, 64, 3, 2, true)), ConvAlgo::Winograd);
    assert_ne!(cpu.conv(&shape(64, 64, 1, 1, true)), ConvAlgo::Winograd);
    assert_ne!(cpu.conv(&shape(1024, 2, 3, 1, true)), ConvAlgo::Winograd);
    // DTP_WINOGRAD=off, and a forced kernel.
    let off = KernelPolicy {
        winograd: false,
        ..cpu
    };
    assert_eq!(off.conv(&shape(64, 64, 3, 1, true)), ConvAlgo::BlockedDeep);
    let forced = KernelPolicy {
        conv: Some(ConvAlgo::Winograd),
        ..cpu
    };
    assert_eq!(forced.conv(&shape(1024, 2, 3, 1, true)), ConvAlgo::Winograd);
    // Where it does not apply, the table's own choice.
    assert_eq!(
        forced.conv(&shape(64, 64, 3, 2, true)),
        cpu.conv(&shape(64, 64, 3, 2, true))
    );
}

/// `W'[ci][co][ky][kx] = W[co][ci][2 - ky][2 - kx]` of `w` `[cout, cin, 3, 3]`.
fn flipped_transposed(w: &Tensor) -> Tensor {
    let (cout, cin) = (w.shape()[0], w.shape()[1]);
    let mut t = Tensor::zeros(&[cin, cout, 3, 3]);
    for co in 0..cout {
        for ci in 0..cin {
            for k in 0..9 {
                t.data_mut()[(ci * cout + co) * 9 + k] = w.data()[(co * cin + ci) * 9 + 8 - k];
            }
        }
    }
    t
}

/// The device transform of master `w` against `transform_weights` of the
/// filters it is asked for, all chunks read back in point order.
fn check_device_transform(w: &Tensor, filters: Filters, salt: u64) {
    let gpu = gpu();
    let filters_of = match filters {
        Filters::Forward => w.clone(),
        Filters::FlippedTransposed => flipped_transposed(w),
    };
    let (cout, cin) = (filters_of.shape()[0], filters_of.shape()[1]);
    let u = WinogradWeights::on_device(gpu, cin, cout).unwrap();
    let master = gpu.upload(w).unwrap();
    let mut pass = gpu.pass();
    u.record_transform(&mut pass, &master, filters).unwrap();
    let chunks: Vec<_> = u.chunks().iter().map(|(_, c)| c).collect();
    let got: Vec<f32> = pass
        .finish(&chunks)
        .unwrap()
        .iter()
        .flat_map(|t| t.data().to_vec())
        .collect();
    let want = transform_weights(&filters_of).unwrap();
    eprintln!("{filters:?} of {:?}: {} chunks", w.shape(), chunks.len());
    assert_close(
        &format!(
            "device weight transform {filters:?} of {:?} ({} chunks, salt {salt})",
            w.shape(),
            chunks.len()
        ),
        &got,
        &want,
        TOL,
    );
}

#[test]
fn device_weight_transform_matches_the_host_one() {
    // Master shapes [cout, cin]: odd counts, and 70 (not a multiple of 4,
    // over 64) as the layer's output channels in either mode.
    for (i, [cout, cin]) in [[7, 5], [70, 9], [9, 70], [1, 3]].into_iter().enumerate() {
        let s = seed(60 + i as u64);
        let w = Tensor::random(&[cout, cin, 3, 3], s, -1.0, 1.0);
        check_device_transform(&w, Filters::Forward, s);
        check_device_transform(&w, Filters::FlippedTransposed, s);
    }
    // FlowNet's conv6_1 size: 151 MB of points, two storage bindings on
    // lavapipe, so the chunks' first points are exercised (the chunking is
    // the same in both modes).
    let s = seed(65);
    let w = Tensor::random(&[1024, 1024, 3, 3], s, -1.0, 1.0);
    check_device_transform(&w, Filters::Forward, s);
}

#[test]
fn device_weight_transform_refuses_a_master_of_another_shape() {
    let gpu = gpu();
    let u = WinogradWeights::on_device(gpu, 5, 7).unwrap();
    let master = gpu.upload(&Tensor::zeros(&[7, 5, 3, 3])).unwrap();
    let mut pass = gpu.pass();
    u.record_transform(&mut pass, &master, Filters::Forward)
        .unwrap();
    let Err(e) = u.record_transform(&mut pass, &master, Filters::FlippedTransposed) else {
        panic!("a [7, 5, 3, 3] master was taken as [5, 7, 3, 3]");
    };
    let e = e.to_string();
    assert!(
        e.contains("[7, 5, 3, 3]") && e.contains("[5, 7, 3, 3]"),
        "{e}"
    );
    assert!(WinogradWeights::on_device(gpu, 0, 7).is_err());
}

/// Layers of one pass share Winograd's tile buffers (`Pass::scratch`): a
/// large layer, a smaller one reusing the buffers' leading part, a larger
/// one growing them, and the first again, all in one pass, each against
/// the reference.
#[test]
fn layers_of_one_pass_share_the_tile_buffers() {
    let gpu = gpu();
    let s = seed(90);
    let layer = |cin: usize, cout: usize, salt: u64| {
        let w = Tensor::random(&[cout, cin, 3, 3], s + salt, -0.2, 0.2);
        let conv = GpuConv2d::new(gpu, &w, None, (1, 1), (1, 1)).unwrap();
        (w, conv)
    };
    let (wa, a) = layer(24, 40, 1);
    let (wb, b) = layer(17, 19, 2);
    let (wc, c) = layer(33, 70, 3);
    let xa = Tensor::random(&[2, 24, 13, 11], s + 4, -1.0, 1.0);
    let xb = Tensor::random(&[1, 17, 6, 9], s + 5, -1.0, 1.0);
    let xc = Tensor::random(&[2, 33, 15, 17], s + 6, -1.0, 1.0);
    let xa2 = Tensor::random(&[2, 24, 13, 11], s + 7, -1.0, 1.0);
    let mut pass = gpu.pass();
    let mut outs = Vec::new();
    for (conv, x) in [(&a, &xa), (&b, &xb), (&c, &xc), (&a, &xa2)] {
        let gx = gpu.upload(x).unwrap();
        outs.push(
            conv.record(&mut pass, &gx, None, Activation::None, ConvAlgo::Winograd)
                .unwrap(),
        );
    }
    let got = pass.finish(&outs.iter().collect::<Vec<_>>()).unwrap();
    for (i, (w, x)) in [(&wa, &xa), (&wb, &xb), (&wc, &xc), (&wa, &xa2)]
        .into_iter()
        .enumerate()
    {
        let want = conv2d_ref(x, w, None, (1, 1), (1, 1)).unwrap();
        assert_close(
            &format!("layer {i} of the pass"),
            got[i].data(),
            want.data(),
            TOL,
        );
    }
}
