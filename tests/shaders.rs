//! Every WGSL file parses and validates with naga, and every uniform struct
//! has the size of the Rust struct that fills it.

use dtp::engine::Shader;

fn module(shader: Shader) -> naga::Module {
    let module = naga::front::wgsl::parse_str(shader.source()).unwrap_or_else(|e| {
        panic!(
            "{}: {}",
            shader.file_name(),
            e.emit_to_string(shader.source())
        )
    });
    naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::empty(),
    )
    .validate(&module)
    .unwrap_or_else(|e| {
        panic!(
            "{}: {}",
            shader.file_name(),
            e.emit_to_string(shader.source())
        )
    });
    module
}

#[test]
fn every_shader_validates() {
    for shader in Shader::ALL {
        module(shader);
    }
}

#[test]
fn every_shader_file_is_known() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders");
    for entry in std::fs::read_dir(dir).unwrap() {
        let name = entry.unwrap().file_name().into_string().unwrap();
        assert!(
            Shader::ALL.iter().any(|s| s.file_name() == name),
            "shaders/{name} is not listed in Shader::ALL"
        );
    }
}

#[test]
fn uniform_structs_match_rust() {
    use dtp::ops::*;
    use std::mem::size_of;
    let expected = [
        (Shader::Conv2d, size_of::<conv2d::Conv2dParams>()),
        (Shader::BatchNorm, size_of::<batch_norm::BatchNormParams>()),
        (
            Shader::Activation,
            size_of::<activation::ActivationParams>(),
        ),
        (Shader::Binary, size_of::<add::BinaryParams>()),
        (Shader::Pool, size_of::<pool::PoolParams>()),
        (Shader::Linear, size_of::<linear::LinearParams>()),
        (Shader::Matmul, size_of::<matmul::MatmulParams>()),
        (Shader::Crop, size_of::<crop::CropParams>()),
        (Shader::Head, size_of::<cv_head::HeadParams>()),
        (Shader::Hog, size_of::<hog::HogParams>()),
        (Shader::HogScores, size_of::<hog::HogScoreParams>()),
        (Shader::Farneback, size_of::<farneback::FbParams>()),
        (Shader::FarnebackBox, size_of::<farneback::FbBoxParams>()),
        (Shader::Deconv2d, size_of::<deconv2d::Deconv2dParams>()),
        (
            Shader::Correlation,
            size_of::<correlation::CorrelationParams>(),
        ),
        (Shader::Warp, size_of::<warp::WarpParams>()),
        (Shader::Resample, size_of::<resample::ResampleParams>()),
        (Shader::Normalize, size_of::<normalize::NormalizeParams>()),
        (Shader::Yolo, size_of::<yolo::YoloParams>()),
        (Shader::Conv2dGrad, size_of::<conv2d_grad::ConvGradParams>()),
        (
            Shader::BatchNormTrain,
            size_of::<batch_norm::BatchNormTrainParams>(),
        ),
        (Shader::Loss, size_of::<loss::LossParams>()),
        (Shader::Adam, size_of::<adam::AdamParams>()),
    ];
    assert_eq!(
        expected.len(),
        Shader::ALL.len(),
        "a shader is missing from this test"
    );
    for (shader, rust_size) in expected {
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
            shader.file_name()
        );
        let wgsl_size = layouter[uniforms[0].1.ty].size as usize;
        assert_eq!(
            wgsl_size,
            rust_size,
            "{}: WGSL params struct is {wgsl_size} bytes, Rust {rust_size}",
            shader.file_name()
        );
    }
}
