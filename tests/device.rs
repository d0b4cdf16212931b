//! Device bring-up, the roofline probes against their CPU twins, and the `flashvla check` table.

mod common;
use common::gpu;
use flashvla::check::run_checks;
use flashvla::kernels::roofline;
use flashvla::util::assert_close;
use flashvla::{Error, Gpu, GpuOptions};

#[test]
fn unknown_adapter_name_is_a_clear_error() {
    let e = Gpu::new(&GpuOptions {
        adapter: Some("no-such-gpu-7731".into()),
        ..Default::default()
    })
    .err()
    .expect("must not match");
    assert!(matches!(e, Error::NoAdapter(_)), "{e}");
    let msg = e.to_string();
    assert!(
        msg.contains("no-such-gpu-7731") && msg.contains("adapters seen"),
        "{msg}"
    );
}

#[test]
fn unknown_backend_is_a_clear_error() {
    let e = GpuOptions::from_vars(|k| (k == "FLASHVLA_BACKEND").then(|| "glide".into()))
        .and_then(|o| Gpu::new(&o))
        .err()
        .expect("bad backend");
    assert!(e.to_string().contains("vulkan, metal, dx12, gl"), "{e}");
}

#[test]
fn weight_storage_is_chosen_and_checked() {
    let e = GpuOptions::from_vars(|k| (k == "FLASHVLA_WEIGHTS").then(|| "tapes".into()))
        .and_then(|o| Gpu::new(&o))
        .err()
        .expect("bad storage");
    assert!(e.to_string().contains("FLASHVLA_WEIGHTS=tapes"), "{e}");
    // CPU adapters keep weight matrices in textures unless told otherwise.
    let g = gpu();
    if g.caps().is_cpu && std::env::var("FLASHVLA_WEIGHTS").is_err() {
        assert_eq!(g.weight_storage(), flashvla::WeightStorage::Texture);
    }
    // A texture-backed weight is refused, by name, where a kernel reads buffers, and by read().
    let w = g
        .upload_weight_as(
            &[1.0; 24],
            &[3, 8],
            flashvla::DType::Bf16,
            flashvla::WeightStorage::Texture,
        )
        .unwrap();
    assert!(w.texture.is_some() && w.bytes() >= 3 * 8 * 2);
    let e = g.read(&w).unwrap_err().to_string();
    assert!(e.contains("texture"), "{e}");
    let dst = g.zeros(&[24]).unwrap();
    let e = roofline::copy(g, &w, &dst)
        .err()
        .expect("texture as buffer")
        .to_string();
    assert!(
        e.contains("roofline") && e.contains("[3, 8]") && e.contains("texture"),
        "{e}"
    );
    // And the device stays usable.
    let src = g.upload(&[2.0; 24], &[24]).unwrap();
    g.run(&[&roofline::copy(g, &src, &dst).unwrap()]).unwrap();
    assert_eq!(g.read(&dst).unwrap(), vec![2.0; 24]);
}

#[test]
fn caps_reflect_the_adapter() {
    let g = gpu();
    assert!(g.caps().max_storage_binding >= 128 << 20, "{:?}", g.caps());
    assert!(g.caps().max_workgroups_per_dim >= 65535);
    if g.caps().subgroup {
        assert!(
            g.caps().subgroup_min_size >= 1
                && g.caps().subgroup_min_size <= g.caps().subgroup_max_size
        );
    }
    // lavapipe in CI: a CPU device with every optional feature flashvla uses.
    if g.info().name.contains("llvmpipe") {
        assert!(
            g.caps().is_cpu && g.caps().f16 && g.caps().subgroup && g.caps().timestamp,
            "{:?}",
            g.caps()
        );
    }
}

#[test]
fn roofline_probes_match_their_twins() {
    let g = gpu();
    let src_vals = [0.5f32, 0.25, 0.125, 0.0625];
    let src = g.upload(&src_vals, &[4]).unwrap();
    let odd = roofline::FmaShape {
        chains: 8,
        unroll: 3,
    };
    for shape in roofline::FMA_SHAPES.into_iter().chain([odd]) {
        let inv = 128;
        let dst = g.zeros(&[inv * 4]).unwrap();
        let d = roofline::fma_peak(g, &src, &dst, inv, 37, shape).unwrap();
        g.run(&[&d]).unwrap();
        let got = g.read(&dst).unwrap();
        let want = roofline::fma_peak_ref(src_vals, inv, 37, shape);
        assert_close(&format!("fma_peak {shape:?}"), &got, &want, 1e-4, 1e-4);
    }
    let data: Vec<f32> = (0..4096).map(|i| i as f32 * 0.5 - 7.0).collect();
    let a = g.upload(&data, &[4096]).unwrap();
    let b = g.zeros(&[4096]).unwrap();
    g.run(&[&roofline::copy(g, &a, &b).unwrap()]).unwrap();
    assert_eq!(g.read(&b).unwrap(), data);
    assert!(roofline::copy(g, &a, &g.zeros(&[8]).unwrap()).is_err());
    let inv = 64;
    let bad = roofline::FmaShape {
        chains: 3,
        unroll: 8,
    };
    assert!(roofline::fma_peak(g, &src, &g.zeros(&[inv * 4]).unwrap(), inv, 1, bad).is_err());
}

#[test]
fn check_table_passes_on_this_adapter() {
    let rows = run_checks(gpu());
    assert!(rows.len() >= 25, "only {} check cases", rows.len());
    for r in &rows {
        assert!(
            r.pass,
            "{} {}: max abs {:e}, max rel {:e}, error {:?}",
            r.kernel, r.shape, r.max_abs, r.max_rel, r.error
        );
    }
}
