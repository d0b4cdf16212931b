// `vulkan_replay`: the targets where wgpu-hal compiles its Vulkan backend from wgpu's `vulkan`
// feature (its own build.rs: Windows, Linux, Android, FreeBSD). The native replay
// (runtime/gpu/native.rs) records into wgpu-hal's VkDevice, so it exists only there; on Apple
// targets (Metal) and wasm32 (WebGPU) every tick takes the wgpu path.
fn main() {
    cfg_aliases::cfg_aliases! {
        vulkan_replay: { any(windows, target_os = "linux", target_os = "android", target_os = "freebsd") },
    }
}
