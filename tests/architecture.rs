//! The walls of ARCHITECTURE.md's code map, checked (in the spirit of rust-analyzer's tidy
//! tests): `cargo metadata` against each crate's row, and key strings against `keys.rs`.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("the workspace root")
        .to_path_buf()
}

/// A crate's row: what it may and must never depend on, as written.
#[derive(Debug)]
struct Row {
    may: Vec<String>,
    never: Vec<String>,
}

/// Splits a cell at commas outside parentheses and backticks, dropping each item's
/// parenthesised remark ("avery-protocol (for `Level`)" is "avery-protocol").
fn items(cell: &str) -> Vec<String> {
    let (mut out, mut item, mut depth, mut tick) = (Vec::new(), String::new(), 0i32, false);
    for c in cell.chars() {
        match c {
            '`' => tick = !tick,
            '(' if !tick => depth += 1,
            ')' if !tick => depth -= 1,
            ',' if depth == 0 && !tick => out.push(std::mem::take(&mut item)),
            _ if depth == 0 => item.push(c),
            _ => {}
        }
    }
    out.push(item);
    out.into_iter()
        .map(|i| i.trim().to_string())
        .filter(|i| !i.is_empty())
        .collect()
}

/// The code map: package name → row. A row's first cell is "`dir/`" (the package is named
/// after its folder) or "`dir/` (`package`)" / "`dir/` (`package` binary)".
fn code_map() -> BTreeMap<String, Row> {
    let text = std::fs::read_to_string(root().join("ARCHITECTURE.md")).expect("ARCHITECTURE.md");
    let table = text
        .split("## Code map")
        .nth(1)
        .expect("a Code map section");
    let mut rows = BTreeMap::new();
    for line in table
        .lines()
        .skip_while(|l| !l.starts_with('|'))
        .take_while(|l| l.starts_with('|'))
    {
        let cells: Vec<&str> = line.trim_matches('|').split(" | ").map(str::trim).collect();
        if cells.len() != 4 || cells[0] == "crate" || cells[0].starts_with("---") {
            continue;
        }
        let names: Vec<&str> = cells[0].split('`').skip(1).step_by(2).collect();
        let package = match names.as_slice() {
            [dir] => dir
                .trim_end_matches('/')
                .rsplit('/')
                .next()
                .unwrap_or(dir)
                .to_string(),
            [_, package, ..] => package.to_string(),
            _ => panic!("a code map row names no crate: {line}"),
        };
        rows.insert(
            package,
            Row {
                may: items(cells[2]),
                never: items(cells[3]),
            },
        );
    }
    rows
}

/// What a "must never depend on" item means in crates, or `None` for a rule no metadata can
/// check (they are listed here so that a new phrase is a decision, not a silent pass).
fn never_means(item: &str, workspace: &BTreeSet<String>) -> Option<Vec<String>> {
    let crates = |names: &[&str]| Some(names.iter().map(|n| n.to_string()).collect());
    match item {
        "candle" => crates(&["candle-core", "candle-nn", "candle-transformers"]),
        "the model" => crates(&["avery-model"]),
        "the agent" => crates(&["avery-agent"]),
        "the worker" => crates(&["avery-worker"]),
        "the dashboard" => crates(&["avery-dashboard"]),
        "the LUT" => crates(&["avery-lut"]),
        "anything networked" => crates(&["zenoh", "axum", "tokio", "hyper", "reqwest"]),
        "every other crate of the workspace" | "any crate of this workspace" => {
            Some(workspace.iter().cloned().collect())
        }
        "logic of its own" | "hand-typed numbers" | "hand edits to a generated file" | "—"
        | "any file I/O other than weights files" => None,
        // "everything else": checked as "no dependency at all" by the caller.
        "everything else" => Some(vec![]),
        name if !name.contains(' ') => crates(&[name]),
        other => panic!("ARCHITECTURE.md's code map says \"must never depend on {other}\": teach tests/architecture.rs what that means"),
    }
}

struct Metadata {
    workspace: BTreeSet<String>,
    /// package → its normal (not dev, not build) dependencies, by package name.
    deps: BTreeMap<String, BTreeSet<String>>,
    id_to_name: BTreeMap<String, String>,
    /// Workspace member → its folder.
    dirs: BTreeMap<String, PathBuf>,
}

/// This machine's target triple, so `cargo metadata` resolves only what builds here (and needs
/// no download).
fn host() -> String {
    let rustc = std::env::var("RUSTC").unwrap_or_else(|_| "rustc".into());
    let out = std::process::Command::new(rustc)
        .arg("-vV")
        .output()
        .expect("rustc -vV runs");
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    text.lines()
        .find_map(|l| l.strip_prefix("host: "))
        .expect("rustc -vV names the host")
        .to_string()
}

fn metadata() -> Metadata {
    let out = std::process::Command::new(env!("CARGO"))
        .args(["metadata", "--format-version", "1", "--offline", "--locked"])
        .args(["--filter-platform", &host()])
        .current_dir(root())
        .output()
        .expect("cargo metadata runs");
    assert!(
        out.status.success(),
        "cargo metadata: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("cargo metadata's JSON");
    let id_to_name: BTreeMap<String, String> = v["packages"]
        .as_array()
        .expect("packages")
        .iter()
        .map(|p| {
            (
                p["id"].as_str().unwrap().to_string(),
                p["name"].as_str().unwrap().to_string(),
            )
        })
        .collect();
    let dirs: BTreeMap<String, PathBuf> = v["packages"]
        .as_array()
        .expect("packages")
        .iter()
        .filter_map(|p| {
            let manifest = Path::new(p["manifest_path"].as_str()?);
            Some((
                p["name"].as_str()?.to_string(),
                manifest.parent()?.to_path_buf(),
            ))
        })
        .collect();
    let workspace = v["workspace_members"]
        .as_array()
        .expect("workspace_members")
        .iter()
        .map(|id| id_to_name[id.as_str().unwrap()].clone())
        .collect();
    let mut deps = BTreeMap::new();
    for node in v["resolve"]["nodes"].as_array().expect("a resolve graph") {
        let name = id_to_name[node["id"].as_str().unwrap()].clone();
        let normal: BTreeSet<String> = node["deps"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|d| {
                d["dep_kinds"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .any(|k| k["kind"].is_null())
            })
            .map(|d| id_to_name[d["pkg"].as_str().unwrap()].clone())
            .collect();
        deps.entry(name)
            .or_insert_with(BTreeSet::new)
            .extend(normal);
    }
    Metadata {
        workspace,
        deps,
        id_to_name,
        dirs,
    }
}

fn transitive(m: &Metadata, from: &str) -> BTreeSet<String> {
    let (mut seen, mut todo) = (BTreeSet::new(), vec![from.to_string()]);
    while let Some(p) = todo.pop() {
        for d in m.deps.get(&p).into_iter().flatten() {
            if seen.insert(d.clone()) {
                todo.push(d.clone());
            }
        }
    }
    seen
}

#[test]
fn every_crate_keeps_to_its_row_of_the_code_map() {
    let (rows, m) = (code_map(), metadata());
    assert!(!m.id_to_name.is_empty());
    let mut broken = Vec::new();
    for member in &m.workspace {
        let Some(row) = rows.get(member) else {
            broken.push(format!("{member} has no row in ARCHITECTURE.md's code map"));
            continue;
        };
        let direct = m.deps.get(member).cloned().unwrap_or_default();
        // Workspace crates it uses must be named in "may depend on" ("-x" is short for
        // "avery-x"; "every crate" and "every library crate" allow them all).
        let anything = row
            .may
            .iter()
            .any(|i| i == "every crate" || i == "every library crate");
        let may: BTreeSet<String> = row
            .may
            .iter()
            .map(|i| match i.strip_prefix('-') {
                Some(short) => format!("avery-{short}"),
                None => i.clone(),
            })
            .collect();
        for dep in direct.iter().filter(|d| m.workspace.contains(*d)) {
            if !anything && !may.contains(dep) {
                broken.push(format!(
                    "{member} depends on {dep}, which its row does not allow"
                ));
            }
        }
        let all = transitive(&m, member);
        for item in &row.never {
            if item == "everything else" && !direct.is_empty() {
                broken.push(format!(
                    "{member} may depend on nothing, but depends on {direct:?}"
                ));
            }
            for banned in never_means(item, &m.workspace).unwrap_or_default() {
                if banned != *member && all.contains(&banned) {
                    broken.push(format!(
                        "{member} depends on {banned} (\"must never depend on {item}\")"
                    ));
                }
            }
        }
    }
    for package in rows.keys() {
        let in_tree = root().join(package).join("Cargo.toml").exists();
        assert!(
            m.workspace.contains(package) || !in_tree,
            "{package} has a row but is not a workspace member"
        );
    }
    assert!(
        broken.is_empty(),
        "the code map's walls are broken:\n{}",
        broken.join("\n")
    );
}

/// Each workspace member and its folder.
fn member_dirs(m: &Metadata) -> Vec<(String, PathBuf)> {
    m.workspace
        .iter()
        .map(|member| (member.clone(), m.dirs[member].clone()))
        .collect()
}

/// `file:line: code` for each line of code (not a comment) in `file` that `hit` matches; with
/// `skip_unit_tests`, up to its `#[cfg(test)]` only.
fn code_lines(file: &Path, skip_unit_tests: bool, hit: impl Fn(&str) -> bool) -> Vec<String> {
    let text = std::fs::read_to_string(file).unwrap();
    let end = if skip_unit_tests {
        text.find("#[cfg(test)]").unwrap_or(text.len())
    } else {
        text.len()
    };
    text[..end]
        .lines()
        .enumerate()
        .map(|(n, line)| (n, line.trim_start()))
        .filter(|(_, code)| !code.starts_with("//") && hit(code))
        .map(|(n, code)| format!("{}:{}: {}", file.display(), n + 1, code))
        .collect()
}

fn rust_sources(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let path = entry.path();
        if path.is_dir() {
            rust_sources(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// `protocol/src/keys.rs` is the only place a key is spelled: no other crate's code (tests may
/// feed raw keys to the parsers) writes `avery/v1` or builds on `keys::ROOT`.
#[test]
fn key_strings_are_spelled_only_in_keys_rs() {
    let m = metadata();
    let keys_rs = root().join("protocol/src/keys.rs");
    let mut spelled = Vec::new();
    for (_, dir) in member_dirs(&m) {
        let mut files = Vec::new();
        rust_sources(&dir.join("src"), &mut files);
        // A crate's unit tests in their own file (`tests.rs`, `store_tests.rs`) are tests too.
        let is_tests = |f: &Path| {
            f.file_stem()
                .is_some_and(|s| s == "tests" || s.to_string_lossy().ends_with("_tests"))
        };
        for file in files.into_iter().filter(|f| *f != keys_rs && !is_tests(f)) {
            spelled.extend(code_lines(&file, true, |code| {
                code.contains("avery/v1") || code.contains("keys::ROOT")
            }));
        }
    }
    assert!(
        spelled.is_empty(),
        "key strings outside protocol/src/keys.rs:\n{}",
        spelled.join("\n")
    );
}

/// `avery-mesh` owns the Zenoh session: no other crate depends on zenoh or names it in code
/// (tests included: they go through the mesh's types too).
#[test]
fn only_the_mesh_names_zenoh() {
    let m = metadata();
    let mut named = Vec::new();
    for member in m.workspace.iter().filter(|c| *c != "avery-mesh") {
        if m.deps
            .get(member)
            .is_some_and(|d| d.iter().any(|d| d.starts_with("zenoh")))
        {
            named.push(format!("{member} depends on zenoh"));
        }
    }
    for (_, dir) in member_dirs(&m)
        .into_iter()
        .filter(|(c, _)| c != "avery-mesh")
    {
        let mut files = Vec::new();
        rust_sources(&dir, &mut files);
        for file in files {
            named.extend(code_lines(&file, false, |code| {
                code.contains("zenoh::") || code.contains("use zenoh")
            }));
        }
    }
    // This file names it in strings only.
    named.retain(|n| !n.contains("architecture.rs"));
    assert!(
        named.is_empty(),
        "zenoh outside avery-mesh:\n{}",
        named.join("\n")
    );
}

/// The checker itself: a row's cells split as meant.
#[test]
fn cells_split_at_top_level_commas() {
    assert_eq!(
        items("avery-protocol (for `Level`), rust-stemmers, avery-model, -packets"),
        ["avery-protocol", "rust-stemmers", "avery-model", "-packets"]
    );
    assert_eq!(
        items("zenoh, avery-protocol (keys, ids), `a, b`"),
        ["zenoh", "avery-protocol", "a, b"]
    );
}
