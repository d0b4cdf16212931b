//! Qwen2.5-VL's patch layout (`flashvla::model::windows`) against HF transformers' own
//! `get_window_index` and `rot_pos_emb` (tests/fixtures/lingbot/qwen_windows.json, made by
//! tools/make_qwen_window_fixture.py), on 224² views and grids whose sides are not multiples of
//! the window.

use flashvla::model::windows::WindowLayout;

#[test]
fn window_layout_is_hf_qwen25_vl() {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/lingbot/qwen_windows.json"
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let cases = v["cases"].as_array().unwrap();
    assert!(cases.len() >= 5);
    let u32s = |x: &serde_json::Value| -> Vec<u32> {
        x.as_array()
            .unwrap()
            .iter()
            .map(|n| n.as_u64().unwrap() as u32)
            .collect()
    };
    for c in cases {
        let grid = u32s(&c["grid"]);
        let (h, w) = (grid[0] as usize, grid[1] as usize);
        // 112-px windows of 14-px patches merged 2 × 2: 4 × 4 units.
        let l = WindowLayout::new(h, w, 2, 4).unwrap();
        assert_eq!(l.units, u32s(&c["window_index"]), "{h}×{w} window order");
        assert_eq!(
            l.window_starts,
            u32s(&c["cu_window_seqlens"]),
            "{h}×{w} windows"
        );
        let pos: Vec<[u32; 2]> = c["pos"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| {
                let p = u32s(p);
                [p[0], p[1]]
            })
            .collect();
        assert_eq!(l.positions, pos, "{h}×{w} RoPE ids");
        // Restoring puts window order back into merge order.
        let back = l.restore();
        assert!((0..l.units.len()).all(|u| l.units[back[u] as usize] == u as u32));
        assert_eq!(l.window_lens().iter().sum::<usize>(), h * w);
    }
    // 224² views: four equal windows of 64 patches.
    assert_eq!(
        WindowLayout::new(16, 16, 2, 4).unwrap().window_lens(),
        vec![64; 4]
    );
    // Grids the merge does not divide, and empty sizes, are refused.
    assert!(WindowLayout::new(15, 16, 2, 4).is_err());
    assert!(WindowLayout::new(16, 16, 2, 0).is_err());
}
