//! Inference-only CPU kernels for the extractor (issue #8): NHWC f32 convolution — 3×3/1 convs
//! as Winograd F(2×2, 3×3) (`conv_winograd`), the others on our own AVX-512 or AVX2 kernel
//! (`conv_direct`), else as GEMM (`conv`) — and bf16 on AMX (`conv_bf16`), with
//! the bias (folded BN), residual add and ReLU fused per tile, the CBS depthwise kernel (fused
//! with its bf16 conv in row bands, `conv_smoothed`), and the two poolings (the ImageNet stem's
//! max-pool fused with its bf16 conv in row bands, `conv_pooled`). Activations stay in one
//! padded NHWC layout from the first conv to the last, so no stage copies or re-pads its input.
//! Checked against candle's conv2d in `tests/fast_kernels.rs`; training keeps the candle path
//! (it needs autograd).

pub mod amx;
pub(crate) mod buffers;
pub mod conv;
pub mod conv_bf16;
pub mod conv_direct;
pub mod conv_winograd;
#[cfg(target_arch = "x86_64")]
mod conv_direct_asm;
pub mod conv_pooled;
pub mod conv_smoothed;
pub mod depthwise;
pub mod epilogue;
pub mod nhwc;
pub mod pool;
mod segments;
pub mod threads;
pub mod simd;

pub use conv::ConvWeights;
pub use threads::in_pool;
pub use conv_bf16::{Bf16Map, Bf16Outputs};
pub use depthwise::DepthwiseWeights;
pub use epilogue::{Epilogue, Residual};
pub use nhwc::PaddedNhwc;
