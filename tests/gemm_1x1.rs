//! The 1x1 GEMM convolution kernels (`ConvAlgo::Gemm1x1`, `Gemm1x1Scalar`)
//! against the CPU reference: pixel counts that leave part of a block, output
//! channels that are not a multiple of 32, channel slices in and out, the
//! epilogue, NaN-poisoned outputs; and the refusal of shapes they do not cover.

mod common;

use common::{assert_close, gpu, seed};
use dtp::engine::AdapterChoice;
use dtp::ops::channels::Channels;
use dtp::ops::concat::slice_channels_ref;
use dtp::ops::conv::conv2d::{conv2d_ref, Residual};
use dtp::ops::conv::policy::{ConvShape, KernelPolicy};
use dtp::ops::nn::activation::activation_ref;
use dtp::ops::nn::add::add_ref;
use dtp::ops::{Activation, ConvAlgo, GpuConv2d};
use dtp::Tensor;

const TOL: f64 = 1e-4;
const GEMMS: [ConvAlgo; 2] = [ConvAlgo::Gemm1x1, ConvAlgo::Gemm1x1Scalar];

#[test]
fn gemm_1x1_matches_reference() {
    let gpu = gpu();
    // [n, cin, h, w], cout: 60 pixels (3.75 blocks of 16), 16 (one
    // block), 4 (a quarter block), 676 (YOLOv3's 26x26) with a single input
    // channel, enough input channels to run the K loop long; and, for the
    // scalar kernel only, 169 (YOLOv3's 13x13) and 15.
    let cases = [
        ([2, 37, 6, 10], 45, true),
        ([1, 64, 4, 4], 70, false),
        ([3, 5, 2, 2], 33, true),
        ([1, 1, 26, 26], 32, true),
        ([1, 300, 3, 12], 7, true),
        ([2, 19, 13, 13], 40, true),
        ([3, 6, 3, 5], 33, false),
    ];
    for (i, (input, cout, has_bias)) in cases.into_iter().enumerate() {
        let s = seed(100 + i as u64);
        let x = Tensor::random(&input, s, -1.0, 1.0);
        let w = Tensor::random(&[cout, input[1], 1, 1], s + 1, -0.5, 0.5);
        let b = has_bias.then(|| Tensor::random(&[cout], s + 2, -1.0, 1.0));
        let expect = conv2d_ref(&x, &w, b.as_ref(), (1, 1), (0, 0)).unwrap();
        let conv = GpuConv2d::new(gpu, &w, b.as_ref(), (1, 1), (0, 0)).unwrap();
        let gx = gpu.upload(&x).unwrap();
        let algos = if (input[2] * input[3]) % 4 == 0 {
            &GEMMS[..]
        } else {
            &GEMMS[1..]
        };
        for &algo in algos {
            let mut pass = gpu.pass();
            let y = conv
                .record(&mut pass, &gx, None, Activation::None, algo)
                .unwrap();
            let got = pass.finish(&[&y]).unwrap().remove(0);
            assert_eq!(got.shape(), expect.shape());
            assert_close(
                &format!("{algo:?} case {i} {input:?} -> {cout}"),
                got.data(),
                expect.data(),
                TOL,
            );
        }
    }
}

#[test]
fn gemm_1x1_slices_and_epilogue() {
    // Darknet's shortcut and route: leaky(conv(x) + b) + r, x read from
    // channels 3..12 of a 14-channel tensor (the last image's reads run to
    // the buffer's end), r from channels 4..44 of a 50-channel tensor, the
    // result written to channels 2..42 of 43; then relu(conv + r).
    let gpu = gpu();
    let s = seed(120);
    let big_x = Tensor::random(&[2, 14, 5, 4], s, -1.0, 1.0);
    // (20 pixels: both kernels.)
    let x = slice_channels_ref(&big_x, 3, 11).unwrap();
    let w = Tensor::random(&[40, 11, 1, 1], s + 1, -0.5, 0.5);
    let b = Tensor::random(&[40], s + 2, -1.0, 1.0);
    let big_r = Tensor::random(&[2, 50, 5, 4], s + 3, -1.0, 1.0);
    let r = slice_channels_ref(&big_r, 4, 40).unwrap();
    let conv = GpuConv2d::new(gpu, &w, Some(&b), (1, 1), (0, 0)).unwrap();
    let (gx, gr) = (gpu.upload(&big_x).unwrap(), gpu.upload(&big_r).unwrap());
    let base = conv2d_ref(&x, &w, Some(&b), (1, 1), (0, 0)).unwrap();
    let leaky = Activation::LeakyRelu(0.1);
    let cases = [
        (
            leaky,
            Residual::AfterActivation(Channels::range(&gr, 4, 40)),
            add_ref(&activation_ref(&base, leaky), &r).unwrap(),
        ),
        (
            Activation::Relu,
            Residual::BeforeActivation(Channels::range(&gr, 4, 40)),
            activation_ref(&add_ref(&base, &r).unwrap(), Activation::Relu),
        ),
    ];
    for (act, residual, expect) in cases {
        for algo in GEMMS {
            let out = gpu.alloc(&[2, 43, 5, 4]).unwrap();
            let mut pass = gpu.pass();
            conv.record_into(
                &mut pass,
                Channels::range(&gx, 3, 11),
                Channels::range(&out, 2, 40),
                Some(residual),
                act,
                algo,
            )
            .unwrap();
            let got = pass.finish(&[&out]).unwrap().remove(0);
            assert_close(
                &format!("{algo:?} slices + {act:?}"),
                slice_channels_ref(&got, 2, 40).unwrap().data(),
                expect.data(),
                TOL,
            );
            // Channels outside the slice keep the NaN poison.
            let hw = 20;
            for img in 0..2 {
                let at = |c: usize| &got.data()[(img * 43 + c) * hw..][..hw];
                assert!(
                    [0, 1, 42].iter().all(|&c| at(c).iter().all(|v| v.is_nan())),
                    "{algo:?} wrote outside its slice"
                );
            }
        }
    }
}

#[test]
fn gemm_1x1_refuses_what_it_does_not_cover() {
    let gpu = gpu();
    let s = seed(130);
    let x5 = gpu
        .upload(&Tensor::random(&[1, 8, 5, 5], s, -1.0, 1.0))
        .unwrap();
    let x4 = gpu
        .upload(&Tensor::random(&[1, 8, 4, 4], s, -1.0, 1.0))
        .unwrap();
    let w1 = Tensor::random(&[32, 8, 1, 1], s + 1, -0.5, 0.5);
    let w3 = Tensor::random(&[32, 8, 3, 3], s + 2, -0.5, 0.5);
    let refusals = [
        // 25 pixels: the rows are not whole vec4s (the scalar kernel's case).
        (GpuConv2d::new(gpu, &w1, None, (1, 1), (0, 0)).unwrap(), &x5),
        (GpuConv2d::new(gpu, &w1, None, (2, 2), (0, 0)).unwrap(), &x4),
        (GpuConv2d::new(gpu, &w1, None, (1, 1), (1, 1)).unwrap(), &x4),
        (GpuConv2d::new(gpu, &w3, None, (1, 1), (1, 1)).unwrap(), &x4),
    ];
    for (i, (conv, x)) in refusals.iter().enumerate() {
        let mut pass = gpu.pass();
        let err = conv
            .record(&mut pass, x, None, Activation::None, ConvAlgo::Gemm1x1)
            .expect_err("not a vec4 1x1 stride-1 layer");
        assert!(
            err.to_string()
                .contains("1x1 stride-1 unpadded convolution on maps of a multiple of 4"),
            "case {i}: {err}"
        );
        if i > 0 {
            let mut pass = gpu.pass();
            let err = conv
                .record(
                    &mut pass,
                    x,
                    None,
                    Activation::None,
                    ConvAlgo::Gemm1x1Scalar,
                )
                .expect_err("not a 1x1 stride-1 layer");
            assert!(
                err.to_string()
                    .contains("needs a 1x1 stride-1 unpadded convolution;"),
                "case {i}: {err}"
            );
        }
        // The policy never picks it there, even when forced.
        let forced = KernelPolicy {
            adapter: AdapterChoice::Cpu,
            conv: Some(ConvAlgo::Gemm1x1),
            winograd: true,
            deconv: None,
            weight_grad: None,
        };
        let algo = conv.choose(&forced, &x.shape).unwrap();
        assert!(!matches!(algo, ConvAlgo::Gemm1x1), "case {i}: {algo:?}");
    }
}

#[test]
fn policy_takes_the_1x1_gemm_on_cpu_adapters_where_it_applies() {
    let cpu = KernelPolicy {
        adapter: AdapterChoice::Cpu,
        conv: None,
        winograd: true,
        deconv: None,
        weight_grad: None,
    };
    let shape = |cout, side, stride, pad| ConvShape {
        n: 1,
        cin: 256,
        cout,
        ho: side,
        wo: side,
        kh: 1,
        kw: 1,
        stride: (stride, stride),
        pad: (pad, pad),
        im2col_fits: true,
        winograd_weights: false,
    };
    assert_eq!(cpu.conv(&shape(128, 52, 1, 0)), ConvAlgo::Gemm1x1);
    assert_eq!(cpu.conv(&shape(512, 26, 1, 0)), ConvAlgo::Gemm1x1);
    // 13x13 is 169 pixels: scalar loads.
    assert_eq!(cpu.conv(&shape(512, 13, 1, 0)), ConvAlgo::Gemm1x1Scalar);
    // Stride 2 (ResNet's downsample); padding; a flow prediction's two
    // outputs.
    assert_ne!(cpu.conv(&shape(128, 28, 2, 0)), ConvAlgo::Gemm1x1);
    assert_ne!(cpu.conv(&shape(128, 52, 1, 1)), ConvAlgo::Gemm1x1);
    assert_ne!(cpu.conv(&shape(2, 52, 1, 0)), ConvAlgo::Gemm1x1);
    let gpu = KernelPolicy {
        adapter: AdapterChoice::Gpu,
        ..cpu
    };
    assert_eq!(gpu.conv(&shape(128, 52, 1, 0)), ConvAlgo::WorkgroupTiled);
}

#[test]
fn policy_takes_im2col_on_strided_layers_where_it_measured_faster() {
    let cpu = KernelPolicy {
        adapter: AdapterChoice::Cpu,
        conv: None,
        winograd: true,
        deconv: None,
        weight_grad: None,
    };
    let shape = |cin, cout, k, side, fits| ConvShape {
        n: 1,
        cin,
        cout,
        ho: side,
        wo: side,
        kh: k,
        kw: k,
        stride: (2, 2),
        pad: (k / 2, k / 2),
        im2col_fits: fits,
        winograd_weights: false,
    };
    // ResNet's layer2.0.conv1, Darknet's 416 -> 52 downsampling, FlowNet's conv3.
    assert_eq!(cpu.conv(&shape(64, 128, 3, 28, true)), ConvAlgo::Im2colGemm);
    assert_eq!(
        cpu.conv(&shape(128, 256, 3, 52, true)),
        ConvAlgo::Im2colGemm
    );
    assert_eq!(
        cpu.conv(&shape(128, 256, 5, 48, true)),
        ConvAlgo::Im2colGemm
    );
    // ResNet's conv1 (7x7, 64 outputs) and layer4.0.conv1 (a 7x7 map),
    // FlowNet's conv2 (5x5, 128 outputs), a matrix that does not fit.
    assert_ne!(cpu.conv(&shape(18, 64, 7, 112, true)), ConvAlgo::Im2colGemm);
    assert_ne!(cpu.conv(&shape(256, 512, 3, 7, true)), ConvAlgo::Im2colGemm);
    assert_ne!(cpu.conv(&shape(64, 128, 5, 96, true)), ConvAlgo::Im2colGemm);
    assert_ne!(
        cpu.conv(&shape(64, 128, 3, 28, false)),
        ConvAlgo::Im2colGemm
    );
    let gpu = KernelPolicy {
        adapter: AdapterChoice::Gpu,
        ..cpu
    };
    assert_eq!(
        gpu.conv(&shape(64, 128, 3, 28, true)),
        ConvAlgo::WorkgroupTiled
    );
}

/// Very deep 1x1 layers, as Faster R-CNN's fc6 run as a GEMM over the boxes
/// (12544 = 256 x 7 x 7 inputs): every kernel that takes a 1x1 layer, against
/// the reference. Above about 11000 input channels these once returned
/// wrong values (relative L2 0.35 at 12544).
#[test]
fn deep_1x1_matches_reference() {
    let gpu = gpu();
    for (i, (cin, w_px)) in [(12544, 37), (11000, 36), (13001, 5)]
        .into_iter()
        .enumerate()
    {
        let s = seed(140 + i as u64);
        let x = Tensor::random(&[1, cin, 1, w_px], s, -1.0, 1.0);
        let w = Tensor::random(&[64, cin, 1, 1], s + 1, -0.5, 0.5);
        let b = Tensor::random(&[64], s + 2, -1.0, 1.0);
        let expect = conv2d_ref(&x, &w, Some(&b), (1, 1), (0, 0)).unwrap();
        let conv = GpuConv2d::new(gpu, &w, Some(&b), (1, 1), (0, 0)).unwrap();
        let gx = gpu.upload(&x).unwrap();
        let algos = [
            ConvAlgo::Direct,
            ConvAlgo::RegisterTiled,
            ConvAlgo::WorkgroupTiled,
            ConvAlgo::Blocked,
            ConvAlgo::BlockedDeep,
            ConvAlgo::BlockedWide,
            ConvAlgo::Gemm1x1,
            ConvAlgo::Gemm1x1Scalar,
            ConvAlgo::Im2colGemm,
        ];
        for algo in algos {
            if matches!(algo, ConvAlgo::Gemm1x1 | ConvAlgo::BlockedWide) && w_px % 4 != 0 {
                continue;
            }
            let mut pass = gpu.pass();
            let y = conv
                .record(&mut pass, &gx, None, Activation::None, algo)
                .unwrap();
            let got = pass.finish(&[&y]).unwrap().remove(0);
            assert_close(
                &format!("{algo:?} [1, {cin}, 1, {w_px}] -> 64"),
                got.data(),
                expect.data(),
                TOL,
            );
        }
    }
}

/// Where the driver ends loops silently (llvmpipe), a convolution whose K
/// loop would pass that limit is refused with the layer's shape, never run.
#[test]
fn k_past_the_loop_limit_is_refused() {
    let gpu = gpu();
    let Some(limit) = gpu.loop_limit() else {
        common::skip(&format!(
            "{} has no loop limit to refuse past",
            gpu.adapter_name()
        ));
        return;
    };
    let cin = limit as usize;
    let x = gpu.alloc(&[1, cin, 1, 4]).unwrap();
    let w = Tensor::zeros(&[32, cin, 1, 1]);
    let conv = GpuConv2d::new(gpu, &w, None, (1, 1), (0, 0)).unwrap();
    let mut pass = gpu.pass();
    let e = conv
        .record(&mut pass, &x, None, Activation::None, ConvAlgo::Gemm1x1)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains(&format!("{cin} input channels")) && e.contains("65535"),
        "{e}"
    );
}
