//! Every WGSL file parses and validates with naga, and every uniform struct
//! has the size of the Rust struct that fills it, and its members the names,
//! byte offsets and scalar types of the Rust fields (padding left out).

use dtp::engine::Shader;
use dtp::ops;

#[path = "../tools/unrolled_wgsl.rs"]
mod unrolled_wgsl;

fn module(shader: &Shader) -> naga::Module {
    let module = naga::front::wgsl::parse_str(shader.source)
        .unwrap_or_else(|e| panic!("{}: {}", shader.file, e.emit_to_string(shader.source)));
    naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::empty(),
    )
    .validate(&module)
    .unwrap_or_else(|e| panic!("{}: {}", shader.file, e.emit_to_string(shader.source)));
    module
}

#[test]
fn every_shader_validates() {
    for shader in ops::shaders() {
        module(shader);
    }
}

/// `ops::all_kernels` (what `Gpu::prepare` and `dtp bench compile` walk)
/// names every compute entry point of every shader once, each in its own
/// file.
#[test]
fn all_kernels_is_every_entry_point() {
    let mut listed: Vec<(&str, &str)> = ops::all_kernels()
        .iter()
        .map(|k| (k.shader.file, k.entry))
        .collect();
    listed.sort();
    let before = listed.len();
    listed.dedup();
    assert_eq!(
        listed.len(),
        before,
        "ops::all_kernels lists a kernel twice"
    );
    let mut found = Vec::new();
    for shader in ops::shaders() {
        for ep in module(shader).entry_points {
            found.push((shader.file, ep.name.clone()));
        }
    }
    found.sort();
    let found: Vec<(&str, &str)> = found.iter().map(|(f, e)| (*f, e.as_str())).collect();
    assert_eq!(
        listed, found,
        "ops::all_kernels against the shaders' entry points"
    );
}

#[test]
fn every_shader_file_is_known() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders");
    for entry in std::fs::read_dir(dir).unwrap() {
        let name = entry.unwrap().file_name().into_string().unwrap();
        assert!(
            ops::shaders().iter().any(|s| s.file == name),
            "shaders/{name} has no kernel in ops::all_kernels"
        );
    }
}

/// The generated regions of the conv, deconv, conv-gradient and Winograd
/// shaders are what tools/unrolled_wgsl.rs writes; `DTP_REGENERATE_WGSL=1`
/// rewrites them.
#[test]
fn generated_wgsl_is_up_to_date() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders");
    for file in [
        "conv2d.wgsl",
        "deconv2d.wgsl",
        "conv2d_grad.wgsl",
        "winograd.wgsl",
    ] {
        let path = dir.join(file);
        let text = std::fs::read_to_string(&path).unwrap();
        let fresh = unrolled_wgsl::regenerate(file, &text);
        if std::env::var_os("DTP_REGENERATE_WGSL").is_some() {
            std::fs::write(&path, fresh).unwrap();
        } else {
            assert!(
                fresh == text,
                "shaders/{file} is not what tools/unrolled_wgsl.rs writes; regenerate with \
                 DTP_REGENERATE_WGSL=1 cargo test --release --test shaders generated"
            );
        }
    }
}

/// A Rust params struct as the test sees it: its size, and the name, byte
/// offset and scalar type of each field that is not padding.
#[derive(Clone)]
struct RustLayout {
    size: usize,
    fields: Vec<(&'static str, usize, &'static str)>,
}

/// The scalar a field is made of: `u32` for `u32`, `f32` for `[f32; 16]`.
fn scalar_of<S, T>(_: fn(&S) -> &T) -> &'static str {
    let name = std::any::type_name::<T>();
    name.trim_start_matches('[').split(';').next().unwrap()
}

/// `layout!(Type { a, b })`: the `RustLayout` of `Type` with fields `a`, `b`;
/// `layout!(Type { geom, a })` puts the members of its `geom:
/// conv::GeomParams` first.
macro_rules! layout {
    ($t:ty { geom, $($f:ident),* $(,)? }) => {{
        let mut own = layout!($t { $($f),* });
        let base = std::mem::offset_of!($t, geom);
        let geom = layout!(conv::GeomParams {
            n, cin, h, w, cout, ho, wo, kh, kw, stride_h, stride_w, pad_h, pad_w
        });
        own.fields.splice(
            0..0,
            geom.fields.into_iter().map(|(name, offset, ty)| (name, base + offset, ty)),
        );
        own
    }};
    ($t:ty { $($f:ident),* $(,)? }) => {
        RustLayout {
            size: std::mem::size_of::<$t>(),
            fields: vec![$((
                stringify!($f),
                std::mem::offset_of!($t, $f),
                scalar_of(|p: &$t| &p.$f),
            )),*],
        }
    };
}

/// The scalar a WGSL type is made of (through vectors, matrices and arrays).
fn wgsl_scalar(types: &naga::UniqueArena<naga::Type>, ty: naga::Handle<naga::Type>) -> String {
    let s = types[ty]
        .inner
        .scalar_for_conversions(types)
        .expect("a params member of scalars");
    let kind = match s.kind {
        naga::ScalarKind::Uint => "u",
        naga::ScalarKind::Sint => "i",
        naga::ScalarKind::Float => "f",
        k => panic!("{k:?} in a params struct"),
    };
    format!("{kind}{}", 8 * s.width)
}

/// The uniform struct of `shader`: its size and its members that are not
/// padding (names starting with `_`), as (name, offset, scalar).
fn wgsl_layout(shader: &Shader) -> (usize, Vec<(String, usize, String)>) {
    let m = module(shader);
    let mut layouter = naga::proc::Layouter::default();
    layouter.update(m.to_ctx()).unwrap();
    let uniforms: Vec<_> = m
        .global_variables
        .iter()
        .filter(|(_, v)| v.space == naga::AddressSpace::Uniform)
        .collect();
    assert_eq!(
        uniforms.len(),
        1,
        "{}: one uniform struct expected",
        shader.file
    );
    let ty = uniforms[0].1.ty;
    let naga::TypeInner::Struct { members, .. } = &m.types[ty].inner else {
        panic!("{}: the uniform is not a struct", shader.file);
    };
    let named = members
        .iter()
        .filter_map(|mem| {
            let name = mem.name.clone().unwrap();
            (!name.starts_with('_'))
                .then(|| (name, mem.offset as usize, wgsl_scalar(&m.types, mem.ty)))
        })
        .collect();
    (layouter[ty].size as usize, named)
}

#[test]
fn uniform_structs_match_rust() {
    use dtp::ops::*;
    // conv2d.wgsl and deconv2d.wgsl share one params struct.
    let conv_params = layout!(conv::conv2d::ConvParams {
        geom,
        cout_pad,
        in_c_offset,
        in_c_total,
        out_c_offset,
        out_c_total,
        has_bias,
        has_residual,
        activation,
        alpha,
        res_c_offset,
        res_c_total,
        qh,
        qw,
        img0,
        col_pitch,
    });
    let expected = [
        (&conv::conv2d::SHADER, conv_params.clone()),
        (
            &nn::batch_norm::SHADER,
            layout!(nn::batch_norm::BatchNormParams {
                len,
                channels,
                hw,
                eps,
                flags
            }),
        ),
        (
            &nn::activation::SHADER,
            layout!(nn::activation::ActivationParams { len, alpha }),
        ),
        (&nn::add::SHADER, layout!(nn::add::BinaryParams { len })),
        (
            &dtp::ops::concat::SHADER,
            layout!(dtp::ops::concat::CopyChannelsParams {
                len,
                count,
                hw,
                src_channels,
                src_offset,
                dst_channels,
                dst_offset
            }),
        ),
        (
            &nn::pool::SHADER,
            layout!(nn::pool::PoolParams {
                n,
                c,
                h,
                w,
                ho,
                wo,
                kernel,
                stride,
                pad
            }),
        ),
        (
            &nn::linear::SHADER,
            layout!(nn::linear::LinearParams {
                n,
                in_features,
                out_features,
                has_bias
            }),
        ),
        (
            &nn::matmul::SHADER,
            layout!(nn::matmul::MatmulParams { m, n, k }),
        ),
        (
            &image::crop::SHADER,
            layout!(image::crop::CropParams {
                flow_h,
                flow_w,
                jobs,
                size,
                slots,
                clip,
                m
            }),
        ),
        (
            &nn::cv_head::SHADER,
            layout!(nn::cv_head::HeadParams {
                n,
                cv_steps,
                add_cv
            }),
        ),
        (
            &image::hog::SHADER,
            layout!(image::hog::HogParams {
                src_w,
                src_h,
                w,
                h,
                nbx,
                nby
            }),
        ),
        (
            &image::hog::SCORES_SHADER,
            layout!(image::hog::HogScoreParams {
                nbx,
                nby,
                nwx,
                nwy,
                out_offset
            }),
        ),
        (
            &image::farneback::SHADER,
            layout!(image::farneback::FbParams {
                src_w,
                src_h,
                w,
                h,
                radius,
                channels,
                mul
            }),
        ),
        (
            &image::farneback::BOX_SHADER,
            layout!(image::farneback::FbBoxParams {
                w,
                h,
                radius,
                block
            }),
        ),
        (&conv::deconv2d::SHADER, conv_params),
        (
            &image::correlation::SHADER,
            layout!(image::correlation::CorrelationParams {
                n,
                c,
                h,
                w,
                grid,
                stride2,
                radius,
                out_c_offset,
                out_c_total,
                activation,
                alpha
            }),
        ),
        (
            &image::warp::SHADER,
            layout!(image::warp::WarpParams {
                n,
                c,
                h,
                w,
                src_c_offset,
                src_c_total,
                aux_c_offset,
                aux_c_total,
                out_c_offset,
                out_c_total,
                flow_scale,
                has_aux,
                flow_div
            }),
        ),
        (
            &image::resample::SHADER,
            layout!(image::resample::ResampleParams {
                n,
                c,
                h,
                w,
                ho,
                wo,
                in_c_offset,
                in_c_total,
                out_c_offset,
                out_c_total,
                scale_y,
                scale_x,
                u_scale,
                v_scale
            }),
        ),
        (
            &image::normalize::SHADER,
            layout!(image::normalize::NormalizeParams {
                n,
                h,
                w,
                out_c_offset,
                out_c_total,
                rgb_max
            }),
        ),
        (
            &detect::yolo::SHADER,
            layout!(detect::yolo::YoloParams {
                n,
                anchors,
                classes,
                h,
                w,
                stride_x,
                stride_y,
                anchor_wh
            }),
        ),
        (
            &conv::weight_grad::SHADER,
            layout!(conv::weight_grad::ConvGradParams {
                geom,
                k,
                splits,
                pixels_per_split,
                batches,
                rows,
                cols,
                rows_pad,
                split0,
                k_pitch,
                cout_pad,
                accumulate,
            }),
        ),
        (
            &train::batch_norm::SHADER,
            layout!(train::batch_norm::BatchNormTrainParams {
                n,
                channels,
                hw,
                eps,
                scale,
                momentum
            }),
        ),
        (
            &train::loss::SHADER,
            layout!(train::loss::LossParams { len, count }),
        ),
        (
            &train::adam::SHADER,
            layout!(train::adam::AdamParams {
                len,
                beta1,
                beta2,
                one_minus_beta1,
                one_minus_beta2,
                weight_decay,
                eps,
                step_size,
                bc2_sqrt
            }),
        ),
        (
            &conv::winograd::SHADER,
            layout!(conv::winograd::WinogradParams {
                geom,
                cout_pad,
                in_c_offset,
                in_c_total,
                out_c_offset,
                out_c_total,
                has_bias,
                has_residual,
                activation,
                alpha,
                res_c_offset,
                res_c_total,
                tiles_h,
                tiles_w,
                tiles,
                tiles_pad,
                point0,
                points,
                flip,
                row_pitch,
                splits,
            }),
        ),
        (
            &detect::boxes::SHADER,
            layout!(detect::boxes::BoxDecodeParams {
                n,
                classes,
                head_anchors,
                head_h,
                head_w,
                clip,
                clip_h,
                clip_w,
                wx,
                wy,
                ww,
                wh,
                clamp
            }),
        ),
        (
            &detect::nms::SHADER,
            layout!(detect::nms::NmsParams {
                n,
                words,
                iou_threshold
            }),
        ),
        (
            &detect::roi_align::SHADER,
            layout!(detect::roi_align::RoiAlignParams {
                count,
                c,
                h,
                w,
                pooled,
                sampling_ratio,
                aligned,
                spatial_scale,
                total,
                channel_major
            }),
        ),
    ];
    assert_eq!(
        expected.len(),
        ops::shaders().len(),
        "a shader is missing from this test"
    );
    for (shader, rust) in expected {
        let file = shader.file;
        let (wgsl_size, wgsl) = wgsl_layout(shader);
        assert_eq!(
            wgsl_size, rust.size,
            "{file}: WGSL params struct is {wgsl_size} bytes, Rust {}",
            rust.size
        );
        let rust: Vec<_> = rust
            .fields
            .iter()
            .map(|&(name, offset, ty)| (name.to_string(), offset, ty.to_string()))
            .collect();
        // The first member that differs, so a swap names both fields.
        if let Some((w, r)) = wgsl.iter().zip(&rust).find(|(w, r)| w != r) {
            panic!("{file}: WGSL has {w:?} where Rust has {r:?} (name, byte offset, scalar)");
        }
        assert_eq!(
            wgsl, rust,
            "{file}: WGSL members and Rust fields (name, byte offset, scalar)"
        );
    }
}
