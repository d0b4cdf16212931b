fn main() {
    let gpu = flashvla::Gpu::from_env().unwrap();
    println!("{}", gpu.describe());
}
