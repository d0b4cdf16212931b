//! The crate's shape, held by a test: no import cycles between the top-level modules nor between
//! the submodules of one module, and no source file over 800 lines. Read from the sources, so a
//! new `use` that closes a cycle fails here with the cycle named.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

const MAX_LINES: usize = 800;

fn sources(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            sources(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// `runtime/gpu/pipeline.rs` → `["gpu", "pipeline"]`, `runtime/plan/mod.rs` → `["plan"]`.
fn module_of(root: &Path, file: &Path) -> Vec<String> {
    let rel = file.strip_prefix(root).unwrap();
    let mut parts: Vec<String> = rel
        .iter()
        .map(|c| c.to_string_lossy().trim_end_matches(".rs").to_string())
        .collect();
    if parts.last().is_some_and(|p| p == "mod" || p == "lib") {
        parts.pop();
    }
    parts
}

/// The modules `src` names through `crate::…` and `super::…` paths, as absolute paths.
fn references(
    module: &[String],
    src: &str,
    root_items: &BTreeMap<String, String>,
) -> BTreeSet<Vec<String>> {
    let mut out = BTreeSet::new();
    // Unit-test modules may reach anywhere (fixtures, demo policies): they are not the library.
    let src = src.split("#[cfg(test)]\nmod tests").next().unwrap_or(src);
    let code: String = src
        .lines()
        .filter(|l| !l.trim_start().starts_with("//"))
        .collect::<Vec<_>>()
        .join("\n");
    let ident = |s: &str| -> String {
        s.chars()
            .take_while(|c| c.is_alphanumeric() || *c == '_')
            .collect()
    };
    // The names after a path prefix: `p::a::b`, or each of `p::{a, b::c}`.
    let heads = |rest: &str| -> Vec<(String, Option<String>)> {
        if let Some(list) = rest.strip_prefix('{') {
            let inner = &list[..list.find('}').unwrap_or(list.len())];
            inner
                .split(',')
                .map(|x| {
                    let x = x.trim();
                    let a = ident(x);
                    let b = x
                        .strip_prefix(&a)
                        .and_then(|r| r.strip_prefix("::"))
                        .map(ident);
                    (a, b)
                })
                .filter(|(a, _)| !a.is_empty())
                .collect()
        } else {
            let a = ident(rest);
            let b = rest
                .strip_prefix(&a)
                .and_then(|r| r.strip_prefix("::"))
                .map(ident);
            vec![(a, b)]
        }
    };
    for (i, _) in code.match_indices("crate::") {
        for (a, b) in heads(&code[i + 7..]) {
            let top = root_items.get(&a).cloned().unwrap_or(a);
            let mut path = vec![top];
            path.extend(b.filter(|b| !b.is_empty() && b.chars().next().unwrap().is_lowercase()));
            out.insert(path);
        }
    }
    // `super::` is the module's parent (for a `mod.rs`, the parent of its directory).
    let parent: Vec<String> = module[..module.len().saturating_sub(1)].to_vec();
    for (i, _) in code.match_indices("super::") {
        if code[..i].ends_with("super::") {
            continue; // `super::super::` is not used in this crate
        }
        for (a, _) in heads(&code[i + 7..]) {
            let mut path = parent.clone();
            if a.chars().next().is_some_and(|c| c.is_lowercase()) {
                path.push(a);
            }
            out.insert(path);
        }
    }
    out
}

fn find_cycle(edges: &BTreeMap<String, BTreeSet<String>>) -> Option<Vec<String>> {
    fn visit(
        n: &str,
        edges: &BTreeMap<String, BTreeSet<String>>,
        stack: &mut Vec<String>,
        done: &mut BTreeSet<String>,
    ) -> Option<Vec<String>> {
        if let Some(i) = stack.iter().position(|s| s == n) {
            let mut c = stack[i..].to_vec();
            c.push(n.to_string());
            return Some(c);
        }
        if done.contains(n) {
            return None;
        }
        stack.push(n.to_string());
        for m in edges.get(n).into_iter().flatten() {
            if let Some(c) = visit(m, edges, stack, done) {
                return Some(c);
            }
        }
        stack.pop();
        done.insert(n.to_string());
        None
    }
    let mut done = BTreeSet::new();
    for n in edges.keys() {
        if let Some(c) = visit(n, edges, &mut Vec::new(), &mut done) {
            return Some(c);
        }
    }
    None
}

#[test]
fn no_import_cycles_and_no_long_files() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("runtime");
    let mut files = Vec::new();
    sources(&root, &mut files);
    files.sort();
    // The crate root's re-exports (`pub use stream::{Policy, …}`) name the module each item is in.
    let lib = std::fs::read_to_string(root.join("lib.rs")).unwrap();
    let mut root_items = BTreeMap::new();
    for stmt in lib.split("pub use ").skip(1) {
        let stmt = &stmt[..stmt.find(';').unwrap_or(stmt.len())];
        let Some((module, items)) = stmt.split_once("::") else {
            continue;
        };
        for item in items.trim_matches(|c| c == '{' || c == '}').split(',') {
            let name = item.trim().rsplit("::").next().unwrap_or("").trim();
            if !name.is_empty() {
                root_items.insert(name.to_string(), module.trim().to_string());
            }
        }
    }
    let mut long = Vec::new();
    let mut top: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    let mut siblings: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for f in &files {
        let src = std::fs::read_to_string(f).unwrap();
        let n = src.lines().count();
        if n > MAX_LINES {
            long.push(format!("{} ({n} lines)", f.display()));
        }
        let module = module_of(&root, f);
        if module.is_empty() || module[0] == "bin" {
            continue;
        }
        for r in references(&module, &src, &root_items) {
            if r.is_empty() {
                continue;
            }
            if r[0] != module[0] {
                top.entry(module[0].clone())
                    .or_default()
                    .insert(r[0].clone());
            } else if module.len() >= 2 && r.len() >= 2 && r[1] != module[1] {
                let key = |m: &[String]| format!("{}::{}", m[0], m[1]);
                siblings.entry(key(&module)).or_default().insert(key(&r));
            }
        }
    }
    assert!(
        long.is_empty(),
        "source files over {MAX_LINES} lines: {long:?}"
    );
    assert!(top.len() >= 8, "module graph looks wrong: {top:?}");
    if let Some(c) = find_cycle(&top) {
        panic!("import cycle between modules: {}", c.join(" -> "));
    }
    if let Some(c) = find_cycle(&siblings) {
        panic!("import cycle between submodules: {}", c.join(" -> "));
    }
}

/// Whether `line` names the policy `Family` enum's path (not `ShaderFamily::…`).
fn names_family_path(line: &str) -> bool {
    line.match_indices("Family::").any(|(i, _)| {
        !line[..i]
            .chars()
            .next_back()
            .is_some_and(|c| c.is_alphanumeric() || c == '_')
    })
}

/// A family's particulars live in its module under `runtime/families/`; everything else chooses
/// by capability. So no `Family` is matched, compared or `matches!`-tested anywhere else in the
/// library (naming one to build a config, as the demo policies do, is fine).
#[test]
fn families_are_matched_only_in_their_modules() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("runtime");
    let mut files = Vec::new();
    sources(&root, &mut files);
    let mut found = Vec::new();
    for f in &files {
        if f.starts_with(root.join("families")) {
            continue;
        }
        let src = std::fs::read_to_string(f).unwrap();
        for (n, line) in src.lines().enumerate() {
            let code = line.split("//").next().unwrap_or("");
            let matched = names_family_path(code)
                && (code.contains("=>")
                    || code.contains("==")
                    || code.contains("!=")
                    || code.contains("matches!")
                    || code.contains("if let"));
            let on_family = code.contains("match ") && code.trim_end().ends_with(".family {");
            if matched || on_family {
                found.push(format!("{}:{}: {}", f.display(), n + 1, line.trim()));
            }
        }
    }
    assert!(
        files.iter().any(|f| f.starts_with(root.join("families"))),
        "runtime/families/ is missing"
    );
    assert!(
        found.is_empty(),
        "Family matched outside runtime/families/ (ask the family module instead):\n{}",
        found.join("\n")
    );
}

#[test]
fn the_family_check_sees_what_it_looks_for() {
    assert!(names_family_path("Family::Pi05 => h,"));
    assert!(names_family_path(
        "if cfg.family == crate::config::Family::Smolvla {"
    ));
    assert!(!names_family_path("ShaderFamily::Linear => \"linear\","));
}
