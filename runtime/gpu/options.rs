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

/// Kernel variant overrides, for A/B timing. The defaults are what the launchers pick.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct KernelKnobs {
    /// Rows per block of the tiled GEMM (1–16; `None`: chosen per M and adapter).
    pub linear_rows: Option<usize>,
    /// The tiled GEMM's epilogue works 4 columns at a time where N allows.
    pub linear_out4: bool,
    /// Subgroup-shared x in the tiled GEMM on CPU adapters.
    pub linear_sgx: bool,
    /// With texture weights, the tiled GEMM stages x in a texture first (`pack_x`).
    pub linear_x_staging: bool,
    /// Caps the workgroup memory the attention kernel tiles for (bytes; `None`: the device's). 16
    /// KiB gives the tiling a WebGPU device with only the guaranteed minimum gets, on any device.
    pub attention_workgroup_bytes: Option<u32>,
    /// On CPU adapters with a fixed subgroup size, attention shares K/V rows through subgroup
    /// shuffles instead of workgroup-memory tiles.
    pub attention_sg: bool,
    /// Query slots per attention lane (1, 2 or 4; `None`: chosen per launch).
    pub attention_slots: Option<usize>,
    /// Attention as GEMM-shaped passes over staged textures (`Some(true)`), or always the fused
    /// kernel (`Some(false)`); `None`: chosen per launch (`kernels::attention::Path`).
    pub attention_gemm: Option<bool>,
}

impl Default for KernelKnobs {
    fn default() -> Self {
        KernelKnobs {
            linear_rows: None,
            linear_out4: true,
            linear_sgx: true,
            linear_x_staging: true,
            attention_workgroup_bytes: None,
            attention_sg: true,
            attention_slots: None,
            attention_gemm: None,
        }
    }
}

/// How to pick and configure a device.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct GpuOptions {
    /// Case-insensitive substring of the adapter name that must match.
    pub adapter: Option<String>,
    /// Restrict to one graphics API.
    pub api: Option<Api>,
    /// Where weight matrices go (default: textures on CPU adapters, see [`WeightStorage`]).
    pub weights: Option<WeightStorage>,
    /// How streaming ticks are submitted.
    pub replay: ReplayPath,
    /// Kernel variant overrides.
    pub kernels: KernelKnobs,
}

impl GpuOptions {
    /// Options from `FLASHVLA_ADAPTER`, `FLASHVLA_BACKEND` (vulkan, metal, dx12, gl),
    /// `FLASHVLA_WEIGHTS` (buffer, texture), `FLASHVLA_REPLAY` (`wgpu` forces per-tick encoding)
    /// and the A/B knobs `FLASHVLA_LINEAR_ROWS` (1–16), `FLASHVLA_LINEAR_OUT4`,
    /// `FLASHVLA_LINEAR_SGX`, `FLASHVLA_LINEAR_XSTAGE`, `FLASHVLA_ATTENTION_SG` (`0` turns each
    /// off), `FLASHVLA_ATTENTION_SLOTS` (1, 2, 4) and `FLASHVLA_ATTENTION_GEMM` (`1` forces the
    /// GEMM-shaped attention passes where they can run, `0` the fused kernel). An unset or empty
    /// variable keeps the default; a bad value is an error naming it.
    pub fn from_env() -> Result<GpuOptions> {
        GpuOptions::from_vars(|name| std::env::var(name).ok())
    }

    /// [`GpuOptions::from_env`] over any variable lookup (tests, config files).
    pub fn from_vars(var: impl Fn(&str) -> Option<String>) -> Result<GpuOptions> {
        let get = |name: &str| var(name).filter(|v| !v.is_empty());
        let off = |name: &str| get(name).is_some_and(|v| v == "0");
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
        let attention_gemm = match get("FLASHVLA_ATTENTION_GEMM").as_deref() {
            None => None,
            Some("1") => Some(true),
            Some("0") => Some(false),
            Some(v) => {
                return Err(Error::Device(format!(
                    "FLASHVLA_ATTENTION_GEMM={v:?}: expected 1 (GEMM-shaped passes) or 0 (fused)"
                )))
            }
        };
        let replay = match get("FLASHVLA_REPLAY").as_deref() {
            None | Some("native") | Some("vulkan-native") => ReplayPath::Native,
            Some("wgpu") => ReplayPath::Wgpu,
            Some(other) => {
                return Err(Error::Device(format!(
                    "FLASHVLA_REPLAY={other} is not one of native, wgpu"
                )))
            }
        };
        Ok(GpuOptions {
            adapter: get("FLASHVLA_ADAPTER"),
            api: get("FLASHVLA_BACKEND").map(|b| b.parse()).transpose()?,
            weights,
            replay,
            kernels: KernelKnobs {
                linear_rows,
                linear_out4: !off("FLASHVLA_LINEAR_OUT4"),
                linear_sgx: !off("FLASHVLA_LINEAR_SGX"),
                linear_x_staging: !off("FLASHVLA_LINEAR_XSTAGE"),
                attention_workgroup_bytes: None,
                attention_sg: !off("FLASHVLA_ATTENTION_SG"),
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
        assert!(!o.kernels.linear_sgx && o.kernels.linear_out4);
        assert!(!o.kernels.attention_sg);
        assert_eq!(o.kernels.attention_slots, Some(2));
        assert_eq!(o.kernels.attention_gemm, Some(false));
        assert_eq!(o.adapter, None);
        for (k, v) in [
            ("FLASHVLA_LINEAR_ROWS", "17"),
            ("FLASHVLA_REPLAY", "tape"),
            ("FLASHVLA_BACKEND", "glide"),
            ("FLASHVLA_ATTENTION_SLOTS", "3"),
            ("FLASHVLA_ATTENTION_GEMM", "yes"),
        ] {
            let e = GpuOptions::from_vars(|n| (n == k).then(|| v.to_string()))
                .unwrap_err()
                .to_string();
            assert!(e.contains(k) && e.contains(v), "{e}");
        }
    }
}
