//! Each GPU kernel against its CPU reference on random inputs with awkward
//! sizes, on outputs poisoned with NaN.

mod common;

use common::{assert_close, gpu, seed};
use dtp::ops::channels::Channels;
use dtp::ops::concat::slice_channels_ref;
use dtp::ops::conv::conv2d::{conv2d_ref, Residual};
use dtp::ops::nn::activation::{activation, activation_ref};
use dtp::ops::nn::add::{add, add_ref};
use dtp::ops::nn::batch_norm::{batch_norm_ref, BatchNorm, GpuBatchNorm};
use dtp::ops::nn::linear::{linear_ref, GpuLinear};
use dtp::ops::nn::matmul::{matmul, matmul_ref, transpose};
use dtp::ops::nn::pool::{global_avg_pool, global_avg_pool_ref, max_pool2d, max_pool2d_ref};
use dtp::ops::{Activation, ConvAlgo, GpuConv2d};
use dtp::Tensor;

const TOL: f64 = 1e-4;

struct ConvCase {
    input: [usize; 4],
    cout: usize,
    k: (usize, usize),
    stride: (usize, usize),
    pad: (usize, usize),
    bias: bool,
}

fn conv_cases() -> Vec<ConvCase> {
    let c = |input, cout, k, stride, pad, bias| ConvCase {
        input,
        cout,
        k,
        stride,
        pad,
        bias,
    };
    vec![
        c([1, 3, 13, 17], 5, (3, 3), (1, 1), (1, 1), true),
        c([2, 18, 23, 19], 64, (7, 7), (2, 2), (3, 3), true),
        c([3, 7, 9, 11], 13, (1, 1), (2, 2), (0, 0), false),
        c([1, 4, 10, 7], 9, (2, 3), (2, 3), (0, 1), true),
        c([2, 16, 5, 6], 70, (3, 3), (1, 1), (1, 1), false),
        c([1, 1, 1, 1], 1, (1, 1), (1, 1), (0, 0), true),
        c([1, 2, 3, 3], 3, (5, 5), (1, 1), (2, 2), true),
        // Rows of a multiple of 4 pixels (the only ones BlockedWide takes),
        // not of its 16-pixel blocks, over more than one channel block.
        c([1, 5, 7, 20], 37, (3, 3), (1, 1), (1, 1), true),
        c([2, 3, 9, 24], 33, (3, 5), (2, 1), (1, 2), false),
    ]
}

fn run_conv(algo: ConvAlgo, salt: u64) {
    let gpu = gpu();
    for (i, case) in conv_cases().iter().enumerate() {
        let s = seed(salt + i as u64);
        let x = Tensor::random(&case.input, s, -1.0, 1.0);
        let w = Tensor::random(
            &[case.cout, case.input[1], case.k.0, case.k.1],
            s + 1,
            -0.5,
            0.5,
        );
        let b = case
            .bias
            .then(|| Tensor::random(&[case.cout], s + 2, -1.0, 1.0));
        let expect = conv2d_ref(&x, &w, b.as_ref(), case.stride, case.pad).unwrap();
        let conv = GpuConv2d::new(gpu, &w, b.as_ref(), case.stride, case.pad).unwrap();
        let gx = gpu.upload(&x).unwrap();
        let mut pass = gpu.pass();
        let y = conv.record(&mut pass, &gx, None, Activation::None, algo);
        if !algo.applies(&conv.shape(x.shape()).unwrap()) {
            let err = y.unwrap_err().to_string();
            assert!(err.contains(&format!("{algo:?} needs")), "{err}");
            continue;
        }
        let y = y.unwrap();
        let got = pass.finish(&[&y]).unwrap().remove(0);
        assert_eq!(got.shape(), expect.shape());
        assert_close(
            &format!("conv2d {algo:?} case {i}"),
            got.data(),
            expect.data(),
            TOL,
        );
    }
}

#[test]
fn conv2d_direct_matches_reference() {
    run_conv(ConvAlgo::Direct, 10);
}

#[test]
fn conv2d_register_tiled_matches_reference() {
    run_conv(ConvAlgo::RegisterTiled, 20);
}

#[test]
fn conv2d_workgroup_tiled_matches_reference() {
    run_conv(ConvAlgo::WorkgroupTiled, 30);
}

#[test]
fn conv2d_blocked_matches_reference() {
    run_conv(ConvAlgo::Blocked, 33);
}

#[test]
fn conv2d_blocked_deep_matches_reference() {
    run_conv(ConvAlgo::BlockedDeep, 36);
}

#[test]
fn conv2d_blocked_wide_matches_reference() {
    run_conv(ConvAlgo::BlockedWide, 39);
}

#[test]
fn conv2d_im2col_gemm_matches_reference() {
    run_conv(ConvAlgo::Im2colGemm, 42);
}

#[test]
fn conv2d_im2col_gemm_in_chunks_of_images() {
    // Five images, the column matrix capped at two images' worth: chunks
    // of 2, 2 and 1, each written to its own images of the output, with a
    // residual read from a channel slice.
    // Output rows of 6 pixels (maps of 30: the GEMM with scalar stores) and
    // of 8 (maps of 40: the vec4 one).
    let gpu = gpu();
    let s = seed(43);
    let w = Tensor::random(&[37, 6, 3, 3], s + 1, -0.5, 0.5);
    let b = Tensor::random(&[37], s + 2, -1.0, 1.0);
    let act = Activation::LeakyRelu(0.1);
    for (in_w, out_w) in [(11, 6), (15, 8)] {
        let x = Tensor::random(&[5, 6, 9, in_w], s + in_w as u64, -1.0, 1.0);
        let big = Tensor::random(&[5, 40, 5, out_w], s + 3, -1.0, 1.0);
        let r = slice_channels_ref(&big, 3, 37).unwrap();
        let mut conv = GpuConv2d::new(gpu, &w, Some(&b), (2, 2), (1, 1)).unwrap();
        // Two images' column matrices: 6 * 9 rows of the map padded to vec4s.
        conv.limit_im2col_bytes((2 * 6 * 9 * (5 * out_w).next_multiple_of(4) * 4) as u64);
        let base = conv2d_ref(&x, &w, Some(&b), (2, 2), (1, 1)).unwrap();
        let expect = activation_ref(&add_ref(&base, &r).unwrap(), act);
        let (gx, gbig) = (gpu.upload(&x).unwrap(), gpu.upload(&big).unwrap());
        let mut pass = gpu.pass();
        let out = gpu.alloc(&[5, 37, 5, out_w]).unwrap();
        conv.record_into(
            &mut pass,
            Channels::all(&gx),
            Channels::all(&out),
            Some(Residual::BeforeActivation(Channels::range(&gbig, 3, 37))),
            act,
            ConvAlgo::Im2colGemm,
        )
        .unwrap();
        let got = pass.finish(&[&out]).unwrap().remove(0);
        assert_close(
            &format!("im2col in chunks, rows of {out_w}"),
            got.data(),
            expect.data(),
            TOL,
        );
    }
    let x = Tensor::random(&[5, 6, 9, 11], s, -1.0, 1.0);
    let gx = gpu.upload(&x).unwrap();
    let mut conv = GpuConv2d::new(gpu, &w, Some(&b), (2, 2), (1, 1)).unwrap();
    // Under one image's worth it is refused, and the policy does not pick it.
    conv.limit_im2col_bytes(1000);
    let policy = dtp::ops::KernelPolicy {
        conv: Some(ConvAlgo::Im2colGemm),
        ..dtp::ops::KernelPolicy::for_gpu(gpu).unwrap()
    };
    assert_ne!(
        conv.choose(&policy, x.shape()).unwrap(),
        ConvAlgo::Im2colGemm
    );
    let mut pass = gpu.pass();
    let err = conv
        .record(&mut pass, &gx, None, act, ConvAlgo::Im2colGemm)
        .unwrap_err();
    assert!(err.to_string().contains("column matrix"), "{err}");
}

#[test]
fn conv2d_epilogue_residual_and_activations() {
    let gpu = gpu();
    let s = seed(40);
    let x = Tensor::random(&[2, 6, 9, 12], s, -1.0, 1.0);
    let w = Tensor::random(&[11, 6, 3, 3], s + 1, -0.5, 0.5);
    let b = Tensor::random(&[11], s + 2, -1.0, 1.0);
    let r = Tensor::random(&[2, 11, 9, 12], s + 3, -1.0, 1.0);
    let conv = GpuConv2d::new(gpu, &w, Some(&b), (1, 1), (1, 1)).unwrap();
    let (gx, gr) = (gpu.upload(&x).unwrap(), gpu.upload(&r).unwrap());
    for act in [Activation::Relu, Activation::LeakyRelu(0.1)] {
        let base = conv2d_ref(&x, &w, Some(&b), (1, 1), (1, 1)).unwrap();
        let expect = activation_ref(&add_ref(&base, &r).unwrap(), act);
        for algo in [
            ConvAlgo::Direct,
            ConvAlgo::RegisterTiled,
            ConvAlgo::WorkgroupTiled,
            ConvAlgo::Blocked,
            ConvAlgo::BlockedDeep,
            ConvAlgo::BlockedWide,
            ConvAlgo::Im2colGemm,
        ] {
            let mut pass = gpu.pass();
            let y = conv.record(&mut pass, &gx, Some(&gr), act, algo).unwrap();
            let got = pass.finish(&[&y]).unwrap().remove(0);
            assert_close(
                &format!("conv2d {algo:?} + residual + {act:?}"),
                got.data(),
                expect.data(),
                TOL,
            );
        }
    }
}

#[test]
fn conv2d_residual_after_activation_from_a_channel_slice() {
    // Darknet's shortcut: leaky(conv(x) + b) + r, r read from channels 4..15
    // of a 17-channel tensor, the result written to channels 1..12 of 13.
    let gpu = gpu();
    let s = seed(45);
    let x = Tensor::random(&[2, 6, 9, 12], s, -1.0, 1.0);
    let w = Tensor::random(&[11, 6, 3, 3], s + 1, -0.5, 0.5);
    let b = Tensor::random(&[11], s + 2, -1.0, 1.0);
    let big = Tensor::random(&[2, 17, 9, 12], s + 3, -1.0, 1.0);
    let r = slice_channels_ref(&big, 4, 11).unwrap();
    let conv = GpuConv2d::new(gpu, &w, Some(&b), (1, 1), (1, 1)).unwrap();
    let (gx, gbig) = (gpu.upload(&x).unwrap(), gpu.upload(&big).unwrap());
    let act = Activation::LeakyRelu(0.1);
    let base = conv2d_ref(&x, &w, Some(&b), (1, 1), (1, 1)).unwrap();
    let expect = add_ref(&activation_ref(&base, act), &r).unwrap();
    for algo in ALL_ALGOS {
        let out = gpu.alloc(&[2, 13, 9, 12]).unwrap();
        let mut pass = gpu.pass();
        conv.record_into(
            &mut pass,
            Channels::all(&gx),
            Channels::range(&out, 1, 11),
            Some(Residual::AfterActivation(Channels::range(&gbig, 4, 11))),
            act,
            algo,
        )
        .unwrap();
        let got = pass.finish(&[&out]).unwrap().remove(0);
        let got = slice_channels_ref(&got, 1, 11).unwrap();
        assert_close(
            &format!("conv2d {algo:?} + leaky + residual slice"),
            got.data(),
            expect.data(),
            TOL,
        );
    }
    // The residual may not alias the output.
    let out = gpu.alloc(&[2, 22, 9, 12]).unwrap();
    let mut pass = gpu.pass();
    let err = conv
        .record_into(
            &mut pass,
            Channels::all(&gx),
            Channels::range(&out, 0, 11),
            Some(Residual::AfterActivation(Channels::range(&out, 11, 11))),
            act,
            ConvAlgo::Direct,
        )
        .unwrap_err();
    assert!(err.to_string().contains("residual"), "{err}");
}

const ALL_ALGOS: [ConvAlgo; 7] = [
    ConvAlgo::Direct,
    ConvAlgo::RegisterTiled,
    ConvAlgo::WorkgroupTiled,
    ConvAlgo::Blocked,
    ConvAlgo::BlockedDeep,
    ConvAlgo::BlockedWide,
    ConvAlgo::Im2colGemm,
];

#[test]
fn conv2d_reads_and_writes_channel_slices() {
    let gpu = gpu();
    let s = seed(50);
    // Read channels 2..7 of a 9-channel input, write channels 3..8 of a 12-channel output.
    let x = Tensor::random(&[2, 9, 7, 8], s, -1.0, 1.0);
    let w = Tensor::random(&[5, 5, 3, 3], s + 1, -0.5, 0.5);
    let conv = GpuConv2d::new(gpu, &w, None, (1, 1), (1, 1)).unwrap();
    let gx = gpu.upload(&x).unwrap();
    let xs = Tensor::from_fn(&[2, 5, 7, 8], |i| {
        let (img, rest) = (i / (5 * 56), i % (5 * 56));
        x.data()[img * 9 * 56 + 2 * 56 + rest]
    });
    let expect = conv2d_ref(&xs, &w, None, (1, 1), (1, 1)).unwrap();
    for algo in [
        ConvAlgo::Direct,
        ConvAlgo::RegisterTiled,
        ConvAlgo::WorkgroupTiled,
        ConvAlgo::Blocked,
        ConvAlgo::BlockedDeep,
        ConvAlgo::BlockedWide,
        ConvAlgo::Im2colGemm,
    ] {
        let out = gpu.alloc(&[2, 12, 7, 8]).unwrap();
        let mut pass = gpu.pass();
        conv.record_into(
            &mut pass,
            Channels::range(&gx, 2, 5),
            Channels::range(&out, 3, 5),
            None,
            Activation::None,
            algo,
        )
        .unwrap();
        let got = pass.finish(&[&out]).unwrap().remove(0);
        let got_slice: Vec<f32> = (0..2)
            .flat_map(|img| got.data()[img * 12 * 56 + 3 * 56..][..5 * 56].to_vec())
            .collect();
        assert_close(
            &format!("conv2d slice {algo:?}"),
            &got_slice,
            expect.data(),
            TOL,
        );
        // Channels outside the slice were not written: still the NaN poison.
        assert!(
            got.data()[..3 * 56].iter().all(|v| v.is_nan()),
            "{algo:?} wrote outside its slice"
        );
    }
}

#[test]
fn conv2d_rejects_mismatched_input() {
    let gpu = gpu();
    let w = Tensor::zeros(&[4, 3, 3, 3]);
    let conv = GpuConv2d::new(gpu, &w, None, (1, 1), (1, 1)).unwrap();
    let x = gpu.upload(&Tensor::zeros(&[1, 5, 8, 8])).unwrap();
    let mut pass = gpu.pass();
    let err = conv
        .record(&mut pass, &x, None, Activation::None, ConvAlgo::Direct)
        .unwrap_err();
    assert!(err.to_string().contains("5 channels"), "{err}");
}

#[test]
fn batch_norm_matches_reference_and_folds() {
    let gpu = gpu();
    let s = seed(60);
    let c = 13;
    let bn = BatchNorm {
        mean: Tensor::random(&[c], s, -1.0, 1.0),
        var: Tensor::random(&[c], s + 1, 0.1, 2.0),
        gamma: Tensor::random(&[c], s + 2, 0.5, 1.5),
        beta: Tensor::random(&[c], s + 3, -1.0, 1.0),
        eps: 1e-5,
    };
    let x = Tensor::random(&[3, c, 5, 7], s + 4, -2.0, 2.0);
    let expect = batch_norm_ref(&x, &bn).unwrap();
    let g = GpuBatchNorm::new(gpu, &bn).unwrap();
    let gx = gpu.upload(&x).unwrap();
    let mut pass = gpu.pass();
    let y = g.record(&mut pass, &gx).unwrap();
    assert_close(
        "batch_norm",
        pass.finish(&[&y]).unwrap()[0].data(),
        expect.data(),
        TOL,
    );

    // conv then bn equals the folded conv.
    let xin = Tensor::random(&[2, 4, 6, 5], s + 5, -1.0, 1.0);
    let w = Tensor::random(&[c, 4, 3, 3], s + 6, -0.5, 0.5);
    let b = Tensor::random(&[c], s + 7, -0.5, 0.5);
    let unfolded = batch_norm_ref(
        &conv2d_ref(&xin, &w, Some(&b), (1, 1), (1, 1)).unwrap(),
        &bn,
    )
    .unwrap();
    let (fw, fb) = bn.fold_into(&w, Some(&b)).unwrap();
    let folded = conv2d_ref(&xin, &fw, Some(&fb), (1, 1), (1, 1)).unwrap();
    assert_close("folded batch norm", folded.data(), unfolded.data(), 1e-5);
}

#[test]
fn activations_match_reference() {
    let gpu = gpu();
    let x = Tensor::random(&[3, 5, 7, 11], seed(70), -2.0, 2.0);
    let gx = gpu.upload(&x).unwrap();
    for act in [
        Activation::None,
        Activation::Relu,
        Activation::LeakyRelu(0.1),
    ] {
        let mut pass = gpu.pass();
        let y = activation(&mut pass, &gx, act).unwrap();
        let got = pass.finish(&[&y]).unwrap().remove(0);
        assert_close(
            &format!("{act:?}"),
            got.data(),
            activation_ref(&x, act).data(),
            TOL,
        );
    }
}

#[test]
fn add_matches_reference() {
    let gpu = gpu();
    let s = seed(80);
    let a = Tensor::random(&[2, 3, 17, 13], s, -1.0, 1.0);
    let b = Tensor::random(&[2, 3, 17, 13], s + 1, -1.0, 1.0);
    let (ga, gb) = (gpu.upload(&a).unwrap(), gpu.upload(&b).unwrap());
    let mut pass = gpu.pass();
    let y = add(&mut pass, &ga, &gb).unwrap();
    assert_close(
        "add",
        pass.finish(&[&y]).unwrap()[0].data(),
        add_ref(&a, &b).unwrap().data(),
        TOL,
    );
    let gc = gpu.upload(&Tensor::zeros(&[2, 3])).unwrap();
    assert!(add(&mut gpu.pass(), &ga, &gc).is_err());
}

#[test]
fn pools_match_reference() {
    let gpu = gpu();
    let s = seed(90);
    for (i, shape) in [
        [1, 3, 13, 17],
        [2, 64, 112, 112],
        [3, 5, 2, 3],
        [1, 1, 1, 1],
    ]
    .iter()
    .enumerate()
    {
        let x = Tensor::random(shape, s + i as u64, -1.0, 1.0);
        let gx = gpu.upload(&x).unwrap();
        let mut pass = gpu.pass();
        let m = max_pool2d(&mut pass, &gx, 3, 2, 1).unwrap();
        let a = global_avg_pool(&mut pass, &gx).unwrap();
        let got = pass.finish(&[&m, &a]).unwrap();
        let em = max_pool2d_ref(&x, 3, 2, 1).unwrap();
        assert_eq!(got[0].shape(), em.shape());
        assert_close(
            &format!("max_pool2d {shape:?}"),
            got[0].data(),
            em.data(),
            TOL,
        );
        assert_close(
            &format!("global_avg_pool {shape:?}"),
            got[1].data(),
            global_avg_pool_ref(&x).unwrap().data(),
            TOL,
        );
    }
}

#[test]
fn linear_matches_reference() {
    let gpu = gpu();
    let s = seed(100);
    for (n, k, o, bias) in [(1, 512, 30, true), (5, 37, 3, false), (3, 1, 65, true)] {
        let x = Tensor::random(&[n, k], s, -1.0, 1.0);
        let w = Tensor::random(&[o, k], s + 1, -0.5, 0.5);
        let b = bias.then(|| Tensor::random(&[o], s + 2, -1.0, 1.0));
        let l = GpuLinear::new(gpu, &w, b.as_ref()).unwrap();
        let gx = gpu.upload(&x).unwrap();
        let mut pass = gpu.pass();
        let y = l.record(&mut pass, &gx).unwrap();
        let expect = linear_ref(&x, &w, b.as_ref()).unwrap();
        assert_close(
            &format!("linear {n}x{k}x{o}"),
            pass.finish(&[&y]).unwrap()[0].data(),
            expect.data(),
            TOL,
        );
    }
}

#[test]
fn matmul_matches_reference() {
    let gpu = gpu();
    let s = seed(110);
    for (m, k, n) in [(4, 3, 4), (36, 71, 44), (128, 130, 20)] {
        let a = Tensor::random(&[m, k], s, -1.0, 1.0);
        let b = Tensor::random(&[k, n], s + 1, -1.0, 1.0);
        let (ga, gb) = (
            gpu.upload(&transpose(&a).unwrap()).unwrap(),
            gpu.upload(&b).unwrap(),
        );
        let mut pass = gpu.pass();
        let c = matmul(&mut pass, &ga, &gb).unwrap();
        let expect = matmul_ref(&a, &b).unwrap();
        assert_close(
            &format!("matmul {m}x{k}x{n}"),
            pass.finish(&[&c]).unwrap()[0].data(),
            expect.data(),
            TOL,
        );
    }
}
