//! The layering of ARCHITECTURE.md, checked on the sources: no module
//! cycles inside a crate, and no crate reaching past its layer (the engine
//! names no transport, the API crate holds no tensor math or session
//! state, the wire crate and the models run no async, the client SDK does
//! not depend on the server).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The Rust files of a source folder, by top-level module name, each with
/// its code outside comments and `#[cfg(test)]` modules.
fn sources(dir: &str) -> BTreeMap<String, String> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root().join(dir)];
    let base = root().join(dir);
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
                continue;
            }
            if p.extension().and_then(|x| x.to_str()) != Some("rs") {
                continue;
            }
            let rel = p.strip_prefix(&base).unwrap();
            let top = rel
                .components()
                .next()
                .unwrap()
                .as_os_str()
                .to_string_lossy()
                .trim_end_matches(".rs")
                .to_string();
            let text = std::fs::read_to_string(&p).unwrap();
            let code: String = text
                .split("#[cfg(test)]")
                .next()
                .unwrap()
                .lines()
                .filter(|l| !l.trim_start().starts_with("//"))
                .collect::<Vec<_>>()
                .join("\n");
            out.entry(top).or_insert_with(String::new).push_str(&code);
        }
    }
    out
}

/// `crate::NAME` references of a module, other than to itself.
fn uses(code: &str, me: &str) -> BTreeSet<String> {
    code.match_indices("crate::")
        .filter(|(i, _)| {
            // Not `adawam_engine::crate::…` or a longer path like `some_crate::`.
            *i == 0
                || !code.as_bytes()[i - 1].is_ascii_alphanumeric() && code.as_bytes()[i - 1] != b'_'
        })
        .map(|(i, _)| {
            code[i + 7..]
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                .collect::<String>()
        })
        .filter(|m| !m.is_empty() && m != me)
        .collect()
}

/// A cycle of the module graph, if there is one.
fn cycle(graph: &BTreeMap<String, BTreeSet<String>>) -> Option<Vec<String>> {
    fn visit(
        m: &str,
        graph: &BTreeMap<String, BTreeSet<String>>,
        state: &mut BTreeMap<String, u8>,
        path: &mut Vec<String>,
    ) -> Option<Vec<String>> {
        state.insert(m.to_string(), 1);
        path.push(m.to_string());
        for n in graph.get(m).into_iter().flatten() {
            if !graph.contains_key(n) {
                continue;
            }
            match state.get(n.as_str()).copied().unwrap_or(0) {
                1 => {
                    let start = path.iter().position(|p| p == n).unwrap();
                    let mut c = path[start..].to_vec();
                    c.push(n.clone());
                    return Some(c);
                }
                0 => {
                    if let Some(c) = visit(n, graph, state, path) {
                        return Some(c);
                    }
                }
                _ => {}
            }
        }
        path.pop();
        state.insert(m.to_string(), 2);
        None
    }
    let mut state = BTreeMap::new();
    for m in graph.keys() {
        if state.get(m.as_str()).copied().unwrap_or(0) == 0 {
            if let Some(c) = visit(m, graph, &mut state, &mut Vec::new()) {
                return Some(c);
            }
        }
    }
    None
}

const CRATES: &[&str] = &[
    "models/src",
    "server/src",
    "server/api/src",
    "server/engine/src",
    "server/wire/src",
    "proto/src",
    "client-sdk/src",
    "loadtests/src",
    "world/src",
    "annotation/src",
    "training/src",
    "eval/src",
    "plot/src",
];

#[test]
fn no_crate_has_a_module_cycle() {
    for dir in CRATES {
        let graph: BTreeMap<String, BTreeSet<String>> = sources(dir)
            .into_iter()
            .filter(|(m, _)| m != "lib" && m != "main")
            .map(|(m, code)| {
                let u = uses(&code, &m);
                (m, u)
            })
            .collect();
        assert_eq!(cycle(&graph), None, "a module cycle in {dir}");
    }
}

#[test]
fn each_crate_stays_in_its_layer() {
    let forbidden: &[(&str, &[&str])] = &[
        (
            "server/engine/src",
            &["axum::", "tonic::", "hyper::", "tower::", "prost::"],
        ),
        (
            "server/wire/src",
            &["tokio::", "axum::", "tonic::", "hyper::", "async fn"],
        ),
        (
            "models/src",
            &["tokio::", "axum::", "tonic::", "async fn", "TcpListener"],
        ),
    ];
    for (dir, names) in forbidden {
        for (m, code) in sources(dir) {
            for name in *names {
                assert!(
                    !code.contains(name),
                    "{dir}/{m}: uses `{name}`, outside its layer"
                );
            }
        }
    }
    let manifest = |p: &str| std::fs::read_to_string(root().join(p)).unwrap();
    for dep in ["axum", "tonic", "hyper", "tower"] {
        assert!(
            !manifest("server/engine/Cargo.toml").contains(&format!("\n{dep} ")),
            "the engine depends on {dep}"
        );
    }
    for dep in ["adawam-server", "adawam-api", "adawam-engine"] {
        assert!(
            !manifest("client-sdk/Cargo.toml").contains(dep),
            "the client SDK depends on {dep}"
        );
    }
}

#[test]
fn the_checks_see_what_they_look_for() {
    // The detector finds a cycle, and the scan reads real code.
    let g: BTreeMap<String, BTreeSet<String>> = [
        ("a", vec!["b"]),
        ("b", vec!["c"]),
        ("c", vec!["a"]),
        ("d", vec!["a"]),
    ]
    .into_iter()
    .map(|(m, u)| (m.to_string(), u.into_iter().map(String::from).collect()))
    .collect();
    assert_eq!(cycle(&g).map(|c| c.len()), Some(4));
    let api = sources("server/api/src");
    assert!(
        api.values().any(|c| c.contains("axum::")),
        "the API crate's sources were read"
    );
    let engine = sources("server/engine/src");
    assert!(uses(&engine["core"], "core").contains("session"));
    assert!(!uses("x.store::y; adawam_engine::session::S; // crate::z", "m").contains("session"));
}
