//! The house's layering, read from the sources: no runtime stage uses a tool stage, the stages form
//! no circle, and within a stage no two files use each other (directly or around a loop).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// What runs inside a SLAM host (the library's runtime), and the tools around it: stage folders, and
/// the tool modules that are single files (`src/bench.rs`, `src/demo.rs`).
const RUNTIME: [&str; 7] = ["gpu", "net", "keyframe", "optim", "fusion", "mapper", "ffi"];
const TOOLS: [&str; 3] = ["data", "eval", "synth"];
const TOOL_FILES: [&str; 2] = ["bench", "demo"];

fn src() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("src")
}

/// The Rust files under `dir`, recursively.
fn rust_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            out.extend(rust_files(&path));
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
    out.sort();
    out
}

fn is_ident(c: char) -> bool {
    c.is_ascii_alphanumeric() || c == '_'
}

/// The first path segment after each `prefix` in `text` (`prefix{a::x, b}` gives `a` and `b`).
fn segments_after(text: &str, prefix: &str) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    for (i, _) in text.match_indices(prefix) {
        let rest = &text[i + prefix.len()..];
        let items: Vec<&str> = match rest.strip_prefix('{') {
            Some(group) => top_level_items(group),
            None => vec![rest],
        };
        for item in items {
            let name: String = item.trim_start().chars().take_while(|c| is_ident(*c)).collect();
            if !name.is_empty() {
                out.insert(name);
            }
        }
    }
    out
}

/// The comma-separated items of a `{...}` group (given without its `{`), up to its closing brace.
fn top_level_items(group: &str) -> Vec<&str> {
    let (mut items, mut depth, mut start) = (Vec::new(), 0usize, 0usize);
    for (i, c) in group.char_indices() {
        match c {
            '{' => depth += 1,
            '}' if depth == 0 => {
                items.push(&group[start..i]);
                return items;
            }
            '}' => depth -= 1,
            ',' if depth == 0 => {
                items.push(&group[start..i]);
                start = i + 1;
            }
            _ => {}
        }
    }
    items.push(&group[start..]);
    items
}

/// Whether the directed graph has a cycle; returns one when it does.
fn find_cycle(graph: &BTreeMap<String, BTreeSet<String>>) -> Option<Vec<String>> {
    fn visit(n: &str, g: &BTreeMap<String, BTreeSet<String>>, state: &mut BTreeMap<String, u8>, path: &mut Vec<String>) -> Option<Vec<String>> {
        match state.get(n) {
            Some(1) => {
                let start = path.iter().position(|p| p == n).unwrap();
                let mut cycle = path[start..].to_vec();
                cycle.push(n.to_string());
                return Some(cycle);
            }
            Some(2) => return None,
            _ => {}
        }
        state.insert(n.to_string(), 1);
        path.push(n.to_string());
        for m in g.get(n).into_iter().flatten() {
            if let Some(c) = visit(m, g, state, path) {
                return Some(c);
            }
        }
        path.pop();
        state.insert(n.to_string(), 2);
        None
    }
    let mut state = BTreeMap::new();
    graph.keys().find_map(|n| visit(n, graph, &mut state, &mut Vec::new()))
}

#[test]
fn no_runtime_stage_uses_a_tool_stage_and_the_stages_form_no_circle() {
    let stages: Vec<String> = std::fs::read_dir(src())
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_dir())
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    for s in RUNTIME.iter().chain(&TOOLS) {
        assert!(stages.iter().any(|x| x == s), "src/{s}/ is listed here but missing");
    }
    let mut graph: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    let mut upward = Vec::new();
    for stage in &stages {
        let uses = graph.entry(stage.clone()).or_default();
        for file in rust_files(&src().join(stage)) {
            let text = std::fs::read_to_string(&file).unwrap();
            for other in segments_after(&text, "crate::").into_iter().filter(|o| o != stage) {
                let tool = TOOLS.contains(&other.as_str()) || TOOL_FILES.contains(&other.as_str());
                if RUNTIME.contains(&stage.as_str()) && tool {
                    upward.push(format!("{} uses crate::{other}", file.display()));
                }
                if stages.contains(&other) {
                    uses.insert(other);
                }
            }
        }
    }
    assert!(upward.is_empty(), "runtime stages use tool stages:\n{}", upward.join("\n"));
    assert_eq!(find_cycle(&graph), None, "stages in a circle ({graph:?})");
}

#[test]
fn no_two_files_of_a_stage_use_each_other() {
    let mut circles = Vec::new();
    for stage in RUNTIME.iter().chain(&TOOLS) {
        let dir = src().join(stage);
        let siblings: BTreeSet<String> = rust_files(&dir)
            .iter()
            .filter(|f| f.parent() == Some(dir.as_path()) && f.file_stem().unwrap() != "mod")
            .map(|f| f.file_stem().unwrap().to_string_lossy().into_owned())
            .collect();
        let mut graph: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
        for name in &siblings {
            let text = std::fs::read_to_string(dir.join(format!("{name}.rs"))).unwrap();
            let mut uses = segments_after(&text, "super::");
            uses.extend(segments_after(&text, &format!("crate::{stage}::")));
            uses.retain(|u| u != name && siblings.contains(u));
            graph.insert(name.clone(), uses);
        }
        if let Some(cycle) = find_cycle(&graph) {
            circles.push(format!("src/{stage}/: {}", cycle.join(" -> ")));
        }
    }
    assert!(circles.is_empty(), "files that use each other:\n{}", circles.join("\n"));
}

#[test]
fn the_cycle_finder_finds_cycles() {
    // The checks above pass on an acyclic graph; this one shows they can fail.
    let g = |edges: &[(&str, &str)]| {
        let mut m: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
        for (a, b) in edges {
            m.entry(a.to_string()).or_default().insert(b.to_string());
            m.entry(b.to_string()).or_default();
        }
        m
    };
    assert_eq!(find_cycle(&g(&[("a", "b"), ("b", "c")])), None);
    assert_eq!(find_cycle(&g(&[("a", "b"), ("b", "c"), ("c", "a")])), Some(vec!["a".into(), "b".into(), "c".into(), "a".into()]));
    assert_eq!(segments_after("use super::{geometric::x, warp::{a, b}};", "super::"), ["geometric", "warp"].map(String::from).into());
}
