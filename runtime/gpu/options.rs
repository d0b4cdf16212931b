//! Typed device options. [`GpuOptions::from_env`] is the one place the library reads environment
//! variables; everything below it takes these fields.

use super::tensor::WeightStorage;
use crate::error::{Error, Result};

/// A wgpu backend (graphics API) to restrict adapter choice to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Api {
    /// Vulkan (Linux, Windows, Android; lavapipe without a GPU).
    Vulkan,
    /// Metal (macOS, iOS).
    Metal,
    /// Direct3D 12 (Windows).
    Dx12,
    /// OpenGL / GLES.
    Gl,
}

impl Api {
    /// The wgpu backend bit.
    pub(crate) fn backends(self) -> wgpu::Backends {
        match self {
            Api::Vulkan => wgpu::Backends::VULKAN,
            Api::Metal => wgpu::Backends::METAL,
            Api::Dx12 => wgpu::Backends::DX12,
            Api::Gl => wgpu::Backends::GL,
        }
    }
}

impl std::str::FromStr for Api {
    type Err = Error;
    fn from_str(s: &str) -> Result<Api> {
        match s.to_ascii_lowercase().as_str() {
            "vulkan" | "vk" => Ok(Api::Vulkan),
            "metal" => Ok(Api::Metal),
            "dx12" | "d3d12" => Ok(Api::Dx12),
            "gl" | "gles" | "opengl" => Ok(Api::Gl),
            other => Err(Error::NoAdapter(format!(
                "FLASHVLA_BACKEND={other} is not one of vulkan, metal, dx12, gl"
            ))),
        }
    }
}

/// How a streamer's steady ticks reach the GPU.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum ReplayPath {
    /// Recorded once into Vulkan command buffers and replayed (`gpu::native`) where the device
    /// is on Vulkan; re-encoded through wgpu elsewhere.
    #[default]
    Native,
    /// Re-encoded through wgpu every tick, on every backend (for comparison and debugging).
    Wgpu,
}

/// Kernel variant overrides, for A/B timing: each set field replaces its part of the device's
/// [`super::Tuning`] ([`super::Tuning::with_knobs`]), on any adapter; `None` keeps it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct KernelKnobs {
    /// Rows per block of the tiled GEMM (1–16).
    pub linear_rows: Option<usize>,
    /// The tiled GEMM's epilogue works 4 columns at a time where N allows.
    pub linear_out4: Option<bool>,
    /// Subgroup-shared x in the tiled GEMM (where subgroups have one fixed size).
    pub linear_sgx: Option<bool>,
    /// With texture weights, the tiled GEMM stages x in a texture first (`pack_x`).
    pub linear_x_staging: Option<bool>,
    /// Caps the workgroup memory the attention kernel tiles for (bytes). 16 KiB gives the tiling
    /// a WebGPU device with only the guaranteed minimum gets, on any device.
    pub attention_workgroup_bytes: Option<u32>,
    /// The fused attention kernel shares K/V rows through subgroup shuffles (`true`) or
    /// workgroup-memory tiles (`false`).
    pub attention_sg: Option<bool>,
    /// Query slots per attention lane (1, 2 or 4).
    pub attention_slots: Option<usize>,
    /// Attention as GEMM-shaped passes over staged textures (`true`), or the fused kernel
    /// (`false`).
    pub attention_gemm: Option<bool>,
}

/// How to pick and configure a device.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct GpuOptions {
    /// Case-insensitive substring of the adapter name that must match.
    pub adapter: Option<String>,
    /// Restrict to one graphics API.
    pub api: Option<Api>,
    /// Where weight matrices go (default: the device's [`super::Tuning`]).
    pub weights: Option<WeightStorage>,
    /// How streaming ticks are submitted.
    pub replay: ReplayPath,
    /// Kernel variant overrides.
    pub kernels: KernelKnobs,
    /// Whether [`crate::Device`] measures the kernel variants when it opens this device
    /// (`FLASHVLA_TUNE`).
    pub tune: super::TuneMode,
}

impl GpuOptions {
    /// Options from `FLASHVLA_ADAPTER`, `FLASHVLA_BACKEND` (vulkan, metal, dx12, gl),
    /// `FLASHVLA_WEIGHTS` (buffer, texture), `FLASHVLA_REPLAY` (`wgpu` forces per-tick encoding)
    /// and the A/B knobs over the device's tuning: `FLASHVLA_LINEAR_ROWS` (1–16),
    /// `FLASHVLA_LINEAR_OUT4`, `FLASHVLA_LINEAR_SGX`, `FLASHVLA_LINEAR_XSTAGE`,
    /// `FLASHVLA_ATTENTION_SG` (`1` turns each on, `0` off, on any adapter),
    /// `FLASHVLA_ATTENTION_SLOTS` (1, 2, 4) and `FLASHVLA_ATTENTION_GEMM` (`1` the GEMM-shaped
    /// attention passes where they can run, `0` the fused kernel). An unset or empty variable
    /// keeps the tuning's choice; a bad value is an error naming it.
    pub fn from_env() -> Result<GpuOptions> {
        GpuOptions::from_vars(|name| std::env::var(name).ok())
    }

    /// [`GpuOptions::from_env`] over any variable lookup (tests, config files).
    pub fn from_vars(var: impl Fn(&str) -> Option<String>) -> Result<GpuOptions> {
        let get = |name: &str| var(name).filter(|v| !v.is_empty());
        let switch = |name: &str| -> Result<Option<bool>> {
            match get(name).as_deref() {
                None => Ok(None),
                Some("1") => Ok(Some(true)),
                Some("0") => Ok(Some(false)),
                Some(v) => Err(Error::Device(format!(
                    "{name}={v:?}: expected 1 (on) or 0 (off)"
                ))),
            }
        };
        let weights = match get("FLASHVLA_WEIGHTS") {
            Some(w) => Some(WeightStorage::parse(&w).ok_or_else(|| {
                Error::Device(format!(
                    "FLASHVLA_WEIGHTS={w} is not one of buffer, texture"
                ))
            })?),
            None => None,
        };
        let linear_rows = match get("FLASHVLA_LINEAR_ROWS") {
            Some(v) => match v.parse::<usize>() {
                Ok(r @ 1..=16) => Some(r),
                _ => {
                    return Err(Error::Device(format!(
                        "FLASHVLA_LINEAR_ROWS={v:?}: expected a row count from 1 to 16"
                    )))
                }
            },
            None => None,
        };
        let attention_slots = match get("FLASHVLA_ATTENTION_SLOTS") {
            Some(v) => match v.parse::<usize>() {
                Ok(r @ (1 | 2 | 4)) => Some(r),
                _ => {
                    return Err(Error::Device(format!(
                        "FLASHVLA_ATTENTION_SLOTS={v:?}: expected 1, 2 or 4 query slots per lane"
                    )))
                }
            },
            None => None,
        };
        let attention_gemm = switch("FLASHVLA_ATTENTION_GEMM")?;
        let replay = match get("FLASHVLA_REPLAY").as_deref() {
            None | Some("native") | Some("vulkan-native") => ReplayPath::Native,
            Some("wgpu") => ReplayPath::Wgpu,
            Some(other) => {
                return Err(Error::Device(format!(
                    "FLASHVLA_REPLAY={other} is not one of native, wgpu"
                )))
            }
        };
        let tune = match get("FLASHVLA_TUNE") {
            Some(v) => super::TuneMode::parse(&v)?,
            None => super::TuneMode::default(),
        };
        Ok(GpuOptions {
            tune,
            adapter: get("FLASHVLA_ADAPTER"),
            api: get("FLASHVLA_BACKEND").map(|b| b.parse()).transpose()?,
            weights,
            replay,
            kernels: KernelKnobs {
                linear_rows,
                linear_out4: switch("FLASHVLA_LINEAR_OUT4")?,
                linear_sgx: switch("FLASHVLA_LINEAR_SGX")?,
                linear_x_staging: switch("FLASHVLA_LINEAR_XSTAGE")?,
                attention_workgroup_bytes: None,
                attention_sg: switch("FLASHVLA_ATTENTION_SG")?,
                attention_slots,
                attention_gemm,
            },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn variables_map_onto_typed_fields() {
        let vars = |pairs: &'static [(&'static str, &'static str)]| {
            move |k: &str| {
                pairs
                    .iter()
                    .find(|(n, _)| *n == k)
                    .map(|(_, v)| v.to_string())
            }
        };
        assert_eq!(
            GpuOptions::from_vars(|_| None).unwrap(),
            GpuOptions::default()
        );
        let o = GpuOptions::from_vars(vars(&[
            ("FLASHVLA_BACKEND", "VK"),
            ("FLASHVLA_WEIGHTS", "buffer"),
            ("FLASHVLA_REPLAY", "wgpu"),
            ("FLASHVLA_LINEAR_ROWS", "8"),
            ("FLASHVLA_LINEAR_SGX", "0"),
            ("FLASHVLA_ATTENTION_SG", "0"),
            ("FLASHVLA_ATTENTION_SLOTS", "2"),
            ("FLASHVLA_ATTENTION_GEMM", "0"),
            ("FLASHVLA_ADAPTER", ""),
        ]))
        .unwrap();
        assert_eq!(o.api, Some(Api::Vulkan));
        assert_eq!(o.weights, Some(WeightStorage::Buffer));
        assert_eq!(o.replay, ReplayPath::Wgpu);
        assert_eq!(o.kernels.linear_rows, Some(8));
        assert_eq!(o.kernels.linear_sgx, Some(false));
        assert_eq!(o.kernels.linear_out4, None);
        assert_eq!(o.kernels.attention_sg, Some(false));
        assert_eq!(o.kernels.attention_slots, Some(2));
        assert_eq!(o.kernels.attention_gemm, Some(false));
        assert_eq!(o.adapter, None);
        for (k, v) in [
            ("FLASHVLA_LINEAR_ROWS", "17"),
            ("FLASHVLA_REPLAY", "tape"),
            ("FLASHVLA_BACKEND", "glide"),
            ("FLASHVLA_ATTENTION_SLOTS", "3"),
            ("FLASHVLA_ATTENTION_GEMM", "yes"),
            ("FLASHVLA_LINEAR_SGX", "on"),
            ("FLASHVLA_TUNE", "sometimes"),
        ] {
            let e = GpuOptions::from_vars(|n| (n == k).then(|| v.to_string()))
                .unwrap_err()
                .to_string();
            assert!(e.contains(k) && e.contains(v), "{e}");
        }
    }
}
