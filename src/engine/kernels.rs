//! Every WGSL source and entry point the engine knows. A pipeline is keyed by
//! `Kernel`, so each compiles once per device, whatever the input sizes.

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Shader {
    Conv2d,
    BatchNorm,
    Activation,
    Binary,
    Pool,
    Linear,
    Matmul,
    Crop,
    Head,
    Hog,
    HogScores,
    Farneback,
    FarnebackBox,
    Deconv2d,
    Correlation,
    Warp,
    Resample,
    Normalize,
    Yolo,
    Conv2dGrad,
    BatchNormTrain,
    Loss,
    Adam,
    Winograd,
    Boxes,
    Nms,
    RoiAlign,
}

impl Shader {
    pub const ALL: [Shader; 27] = [
        Shader::Conv2d,
        Shader::BatchNorm,
        Shader::Activation,
        Shader::Binary,
        Shader::Pool,
        Shader::Linear,
        Shader::Matmul,
        Shader::Crop,
        Shader::Head,
        Shader::Hog,
        Shader::HogScores,
        Shader::Farneback,
        Shader::FarnebackBox,
        Shader::Deconv2d,
        Shader::Correlation,
        Shader::Warp,
        Shader::Resample,
        Shader::Normalize,
        Shader::Yolo,
        Shader::Conv2dGrad,
        Shader::BatchNormTrain,
        Shader::Loss,
        Shader::Adam,
        Shader::Winograd,
        Shader::Boxes,
        Shader::Nms,
        Shader::RoiAlign,
    ];

    pub fn file_name(self) -> &'static str {
        match self {
            Shader::Conv2d => "conv2d.wgsl",
            Shader::BatchNorm => "batch_norm.wgsl",
            Shader::Activation => "activation.wgsl",
            Shader::Binary => "binary.wgsl",
            Shader::Pool => "pool.wgsl",
            Shader::Linear => "linear.wgsl",
            Shader::Matmul => "matmul.wgsl",
            Shader::Crop => "crop.wgsl",
            Shader::Head => "head.wgsl",
            Shader::Hog => "hog.wgsl",
            Shader::HogScores => "hog_scores.wgsl",
            Shader::Farneback => "farneback.wgsl",
            Shader::FarnebackBox => "farneback_box.wgsl",
            Shader::Deconv2d => "deconv2d.wgsl",
            Shader::Correlation => "correlation.wgsl",
            Shader::Warp => "warp.wgsl",
            Shader::Resample => "resample.wgsl",
            Shader::Normalize => "normalize.wgsl",
            Shader::Yolo => "yolo.wgsl",
            Shader::Conv2dGrad => "conv2d_grad.wgsl",
            Shader::BatchNormTrain => "batch_norm_train.wgsl",
            Shader::Loss => "loss.wgsl",
            Shader::Adam => "adam.wgsl",
            Shader::Winograd => "winograd.wgsl",
            Shader::Boxes => "boxes.wgsl",
            Shader::Nms => "nms.wgsl",
            Shader::RoiAlign => "roi_align.wgsl",
        }
    }

    pub fn source(self) -> &'static str {
        match self {
            Shader::Conv2d => include_str!("../../shaders/conv2d.wgsl"),
            Shader::BatchNorm => include_str!("../../shaders/batch_norm.wgsl"),
            Shader::Activation => include_str!("../../shaders/activation.wgsl"),
            Shader::Binary => include_str!("../../shaders/binary.wgsl"),
            Shader::Pool => include_str!("../../shaders/pool.wgsl"),
            Shader::Linear => include_str!("../../shaders/linear.wgsl"),
            Shader::Matmul => include_str!("../../shaders/matmul.wgsl"),
            Shader::Crop => include_str!("../../shaders/crop.wgsl"),
            Shader::Head => include_str!("../../shaders/head.wgsl"),
            Shader::Hog => include_str!("../../shaders/hog.wgsl"),
            Shader::HogScores => include_str!("../../shaders/hog_scores.wgsl"),
            Shader::Farneback => include_str!("../../shaders/farneback.wgsl"),
            Shader::FarnebackBox => include_str!("../../shaders/farneback_box.wgsl"),
            Shader::Deconv2d => include_str!("../../shaders/deconv2d.wgsl"),
            Shader::Correlation => include_str!("../../shaders/correlation.wgsl"),
            Shader::Warp => include_str!("../../shaders/warp.wgsl"),
            Shader::Resample => include_str!("../../shaders/resample.wgsl"),
            Shader::Normalize => include_str!("../../shaders/normalize.wgsl"),
            Shader::Yolo => include_str!("../../shaders/yolo.wgsl"),
            Shader::Conv2dGrad => include_str!("../../shaders/conv2d_grad.wgsl"),
            Shader::BatchNormTrain => include_str!("../../shaders/batch_norm_train.wgsl"),
            Shader::Loss => include_str!("../../shaders/loss.wgsl"),
            Shader::Adam => include_str!("../../shaders/adam.wgsl"),
            Shader::Winograd => include_str!("../../shaders/winograd.wgsl"),
            Shader::Boxes => include_str!("../../shaders/boxes.wgsl"),
            Shader::Nms => include_str!("../../shaders/nms.wgsl"),
            Shader::RoiAlign => include_str!("../../shaders/roi_align.wgsl"),
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Kernel {
    /// One invocation per output element; the reference GPU convolution.
    Conv2dDirect,
    /// One pixel per invocation, 16 channels per workgroup (CPU adapters).
    Conv2dRegisterTiled,
    /// Workgroup shared-memory tiles: what discrete GPUs want.
    Conv2dWorkgroupTiled,
    /// 8 channels x 8 pixels per invocation (CPU adapters, few channels).
    Conv2dBlocked,
    /// 32 channels x 8 pixels per invocation (CPU adapters).
    Conv2dBlockedDeep,
    /// 32 channels x 16 pixels per invocation (CPU adapters, wide maps).
    Conv2dBlockedWide,
    /// 1x1 stride-1 convolution as a GEMM: 32 channels x 8 pixels per invocation.
    Conv2dGemm1x1,
    /// 1x1 GEMM with scalar input loads (maps of any size).
    Conv2dGemm1x1Scalar,
    /// The zero-padded im2col column matrix of a chunk of images.
    Conv2dIm2col,
    /// Winograd F(4x4, 3x3): 6x6 input tiles to the 36 transform points.
    WinogradInput,
    /// Winograd: one [tiles x cin] x [cin x cout] GEMM per transform point.
    WinogradGemm,
    /// Winograd's GEMM with 4 tiles per invocation, for layers of few tiles.
    WinogradGemmSmall,
    /// Winograd: 4x4 output tiles from the GEMM products, with the epilogue.
    WinogradOutput,
    /// Transpose and zero-pad a master conv weight into a packed layout.
    TransposePad,
    /// Weight gradient as a split-K GEMM, 8 channels x 8 taps per invocation.
    Conv2dWeightGrad,
    /// Adds the split-K partial weight gradients in split order.
    ConvGradSumSplits,
    BatchNorm,
    /// One workgroup per channel, fixed-order tree reduction (means, bias grads).
    BnChannelSum,
    BnVariance,
    BnDgamma,
    BnTrainDx,
    /// Running mean or variance, in place.
    BnRunningUpdate,
    Relu,
    LeakyRelu,
    /// dx = dy where the ReLU output is positive.
    ReluBackward,
    Add,
    MaxPool2d,
    GlobalAvgPool,
    /// Gather form: each input element sums the dy of the windows it wins.
    MaxPool2dBackward,
    GlobalAvgPoolBackward,
    Linear,
    LinearBackwardInput,
    LinearBackwardWeight,
    LinearBackwardBias,
    /// One workgroup reduces the squared errors in a fixed order.
    MseLoss,
    MseLossGrad,
    /// One Adam step, in place on the parameter and both moments.
    Adam,
    MatmulRegisterTiled,
    MatmulSmallTile,
    CropFlow,
    AssembleStacks,
    CvHead,
    HogResize,
    HogGradient,
    HogBlocks,
    HogBlockDots,
    HogScores,
    FbBlurHorz,
    FbBlurVert,
    FbBlurHorzCols,
    FbBlurVertResize,
    FbResize,
    FbPolyVert,
    FbPolyHorz,
    FbUpdateMatrices,
    FbBoxVert,
    FbBoxHorzSolve,
    FbPlanar,
    /// ConvTranspose2d, one invocation per output element (the reference).
    Deconv2dDirect,
    /// ConvTranspose2d split by output phase, 16 channels per workgroup.
    Deconv2dRegisterTiled,
    /// ConvTranspose2d split by phase, 32 channels x 8 pixels per invocation.
    Deconv2dBlocked,
    Correlation,
    Warp,
    ChannelNorm,
    /// Warp, scaled flow and difference norm: the FlowNetS input.
    StageInput,
    ResizeBilinear,
    UpsampleNearest,
    ChannelMean,
    NormalizeFrames,
    /// Sigmoid offsets, anchor-scaled sizes and probabilities of a YOLO head.
    YoloDecode,
    /// BoxCoder.decode fused with clipping (detection heads).
    BoxDecode,
    /// NMS suppression bitmask of score-sorted boxes.
    NmsMask,
    /// RoIAlign of one pyramid level's boxes.
    RoiAlign,
}

impl Kernel {
    /// Every kernel, in declaration order (`dtp bench compile`, `Gpu::prepare`).
    pub const ALL: [Kernel; 73] = [
        Kernel::Conv2dDirect,
        Kernel::Conv2dRegisterTiled,
        Kernel::Conv2dWorkgroupTiled,
        Kernel::Conv2dBlocked,
        Kernel::Conv2dBlockedDeep,
        Kernel::Conv2dBlockedWide,
        Kernel::Conv2dGemm1x1,
        Kernel::Conv2dGemm1x1Scalar,
        Kernel::Conv2dIm2col,
        Kernel::WinogradInput,
        Kernel::WinogradGemm,
        Kernel::WinogradGemmSmall,
        Kernel::WinogradOutput,
        Kernel::TransposePad,
        Kernel::Conv2dWeightGrad,
        Kernel::ConvGradSumSplits,
        Kernel::BatchNorm,
        Kernel::BnChannelSum,
        Kernel::BnVariance,
        Kernel::BnDgamma,
        Kernel::BnTrainDx,
        Kernel::BnRunningUpdate,
        Kernel::Relu,
        Kernel::LeakyRelu,
        Kernel::ReluBackward,
        Kernel::Add,
        Kernel::MaxPool2d,
        Kernel::GlobalAvgPool,
        Kernel::MaxPool2dBackward,
        Kernel::GlobalAvgPoolBackward,
        Kernel::Linear,
        Kernel::LinearBackwardInput,
        Kernel::LinearBackwardWeight,
        Kernel::LinearBackwardBias,
        Kernel::MseLoss,
        Kernel::MseLossGrad,
        Kernel::Adam,
        Kernel::MatmulRegisterTiled,
        Kernel::MatmulSmallTile,
        Kernel::CropFlow,
        Kernel::AssembleStacks,
        Kernel::CvHead,
        Kernel::HogResize,
        Kernel::HogGradient,
        Kernel::HogBlocks,
        Kernel::HogBlockDots,
        Kernel::HogScores,
        Kernel::FbBlurHorz,
        Kernel::FbBlurVert,
        Kernel::FbBlurHorzCols,
        Kernel::FbBlurVertResize,
        Kernel::FbResize,
        Kernel::FbPolyVert,
        Kernel::FbPolyHorz,
        Kernel::FbUpdateMatrices,
        Kernel::FbBoxVert,
        Kernel::FbBoxHorzSolve,
        Kernel::FbPlanar,
        Kernel::Deconv2dDirect,
        Kernel::Deconv2dRegisterTiled,
        Kernel::Deconv2dBlocked,
        Kernel::Correlation,
        Kernel::Warp,
        Kernel::ChannelNorm,
        Kernel::StageInput,
        Kernel::ResizeBilinear,
        Kernel::UpsampleNearest,
        Kernel::ChannelMean,
        Kernel::NormalizeFrames,
        Kernel::YoloDecode,
        Kernel::BoxDecode,
        Kernel::NmsMask,
        Kernel::RoiAlign,
    ];

    pub fn shader(self) -> Shader {
        match self {
            Kernel::Conv2dDirect
            | Kernel::Conv2dRegisterTiled
            | Kernel::Conv2dWorkgroupTiled
            | Kernel::Conv2dBlocked
            | Kernel::Conv2dBlockedDeep
            | Kernel::Conv2dBlockedWide
            | Kernel::Conv2dGemm1x1
            | Kernel::Conv2dGemm1x1Scalar
            | Kernel::Conv2dIm2col => Shader::Conv2d,
            Kernel::WinogradInput
            | Kernel::WinogradGemm
            | Kernel::WinogradGemmSmall
            | Kernel::WinogradOutput => Shader::Winograd,
            Kernel::BatchNorm => Shader::BatchNorm,
            Kernel::TransposePad | Kernel::Conv2dWeightGrad | Kernel::ConvGradSumSplits => {
                Shader::Conv2dGrad
            }
            Kernel::BnChannelSum
            | Kernel::BnVariance
            | Kernel::BnDgamma
            | Kernel::BnTrainDx
            | Kernel::BnRunningUpdate => Shader::BatchNormTrain,
            Kernel::Relu | Kernel::LeakyRelu | Kernel::ReluBackward => Shader::Activation,
            Kernel::Add => Shader::Binary,
            Kernel::MaxPool2d
            | Kernel::GlobalAvgPool
            | Kernel::MaxPool2dBackward
            | Kernel::GlobalAvgPoolBackward => Shader::Pool,
            Kernel::Linear
            | Kernel::LinearBackwardInput
            | Kernel::LinearBackwardWeight
            | Kernel::LinearBackwardBias => Shader::Linear,
            Kernel::MseLoss | Kernel::MseLossGrad => Shader::Loss,
            Kernel::Adam => Shader::Adam,
            Kernel::MatmulRegisterTiled | Kernel::MatmulSmallTile => Shader::Matmul,
            Kernel::CropFlow | Kernel::AssembleStacks => Shader::Crop,
            Kernel::CvHead => Shader::Head,
            Kernel::HogResize | Kernel::HogGradient | Kernel::HogBlocks => Shader::Hog,
            Kernel::HogBlockDots | Kernel::HogScores => Shader::HogScores,
            Kernel::FbBlurHorz
            | Kernel::FbBlurVert
            | Kernel::FbBlurHorzCols
            | Kernel::FbBlurVertResize
            | Kernel::FbResize
            | Kernel::FbPolyVert
            | Kernel::FbPolyHorz
            | Kernel::FbUpdateMatrices
            | Kernel::FbPlanar => Shader::Farneback,
            Kernel::FbBoxVert | Kernel::FbBoxHorzSolve => Shader::FarnebackBox,
            Kernel::Deconv2dDirect | Kernel::Deconv2dRegisterTiled | Kernel::Deconv2dBlocked => {
                Shader::Deconv2d
            }
            Kernel::Correlation => Shader::Correlation,
            Kernel::Warp | Kernel::ChannelNorm | Kernel::StageInput => Shader::Warp,
            Kernel::ResizeBilinear | Kernel::UpsampleNearest => Shader::Resample,
            Kernel::ChannelMean | Kernel::NormalizeFrames => Shader::Normalize,
            Kernel::YoloDecode => Shader::Yolo,
            Kernel::BoxDecode => Shader::Boxes,
            Kernel::NmsMask => Shader::Nms,
            Kernel::RoiAlign => Shader::RoiAlign,
        }
    }

    pub fn entry_point(self) -> &'static str {
        match self {
            Kernel::Conv2dDirect => "conv2d_direct",
            Kernel::Conv2dRegisterTiled => "conv2d_register_tiled",
            Kernel::Conv2dWorkgroupTiled => "conv2d_workgroup_tiled",
            Kernel::Conv2dBlocked => "conv2d_blocked",
            Kernel::Conv2dBlockedDeep => "conv2d_blocked_deep",
            Kernel::Conv2dBlockedWide => "conv2d_blocked_wide",
            Kernel::Conv2dGemm1x1 => "conv2d_gemm_1x1",
            Kernel::Conv2dGemm1x1Scalar => "conv2d_gemm_1x1_scalar",
            Kernel::Conv2dIm2col => "conv2d_im2col",
            Kernel::WinogradInput => "winograd_input",
            Kernel::WinogradGemm => "winograd_gemm",
            Kernel::WinogradGemmSmall => "winograd_gemm_small",
            Kernel::WinogradOutput => "winograd_output",
            Kernel::BatchNorm => "batch_norm",
            Kernel::TransposePad => "transpose_pad",
            Kernel::Conv2dWeightGrad => "conv2d_weight_grad",
            Kernel::ConvGradSumSplits => "conv_grad_sum_splits",
            Kernel::BnChannelSum => "bn_channel_sum",
            Kernel::BnVariance => "bn_variance",
            Kernel::BnDgamma => "bn_dgamma",
            Kernel::BnTrainDx => "bn_train_dx",
            Kernel::BnRunningUpdate => "bn_running_update",
            Kernel::Relu => "relu",
            Kernel::LeakyRelu => "leaky_relu",
            Kernel::ReluBackward => "relu_backward",
            Kernel::Add => "add",
            Kernel::MaxPool2d => "max_pool2d",
            Kernel::GlobalAvgPool => "global_avg_pool",
            Kernel::MaxPool2dBackward => "max_pool2d_backward",
            Kernel::GlobalAvgPoolBackward => "global_avg_pool_backward",
            Kernel::Linear => "linear",
            Kernel::LinearBackwardInput => "linear_backward_input",
            Kernel::LinearBackwardWeight => "linear_backward_weight",
            Kernel::LinearBackwardBias => "linear_backward_bias",
            Kernel::MseLoss => "mse_loss",
            Kernel::MseLossGrad => "mse_loss_grad",
            Kernel::Adam => "adam",
            Kernel::MatmulRegisterTiled => "matmul_register_tiled",
            Kernel::MatmulSmallTile => "matmul_small_tile",
            Kernel::CropFlow => "crop_flow",
            Kernel::AssembleStacks => "assemble_stacks",
            Kernel::CvHead => "cv_head",
            Kernel::HogResize => "hog_resize",
            Kernel::HogGradient => "hog_gradient",
            Kernel::HogBlocks => "hog_blocks",
            Kernel::HogBlockDots => "hog_block_dots",
            Kernel::HogScores => "hog_scores",
            Kernel::FbBlurHorz => "fb_blur_horz",
            Kernel::FbBlurVert => "fb_blur_vert",
            Kernel::FbBlurHorzCols => "fb_blur_horz_cols",
            Kernel::FbBlurVertResize => "fb_blur_vert_resize",
            Kernel::FbResize => "fb_resize",
            Kernel::FbPolyVert => "fb_poly_vert",
            Kernel::FbPolyHorz => "fb_poly_horz",
            Kernel::FbUpdateMatrices => "fb_update_matrices",
            Kernel::FbBoxVert => "fb_box_vert",
            Kernel::FbBoxHorzSolve => "fb_box_horz_solve",
            Kernel::FbPlanar => "fb_planar",
            Kernel::Deconv2dDirect => "deconv2d_direct",
            Kernel::Deconv2dRegisterTiled => "deconv2d_register_tiled",
            Kernel::Deconv2dBlocked => "deconv2d_blocked",
            Kernel::Correlation => "correlation",
            Kernel::Warp => "warp",
            Kernel::ChannelNorm => "channel_norm",
            Kernel::StageInput => "stage_input",
            Kernel::ResizeBilinear => "resize_bilinear",
            Kernel::UpsampleNearest => "upsample_nearest",
            Kernel::ChannelMean => "channel_mean",
            Kernel::NormalizeFrames => "normalize_frames",
            Kernel::YoloDecode => "yolo_decode",
            Kernel::BoxDecode => "box_decode",
            Kernel::NmsMask => "nms_mask",
            Kernel::RoiAlign => "roi_align",
        }
    }
}
