//! The house keeps its shape: every room of `src/` imports only the rooms below it.
//!
//! [`LAYERS`] is the one table of the crate's layers, bottom to top (`docs/design.md` draws
//! it). A module may name (`crate::room::…`, in a `use` or inline) its own room or any room
//! listed before it; naming a room listed after it is a back-edge, and this test prints every
//! one with its file. Unit tests (`tests.rs`, `tests/` and `#[cfg(test)] mod` blocks) are
//! exempt: a room's tests may build their fixtures with the benchmark's generators.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

/// The rooms, bottom to top. `main.rs` counts as `cli`.
const LAYERS: &[&str] = &[
    "util",
    "data",
    "geometry",
    "harmonize",
    "dataset",
    "model",
    "checkpoint",
    "baselines",
    "eval",
    "train",
    "benchmark",
    "experiment",
    "registry",
    "serve",
    "server",
    "perf",
    "cli",
];

fn rank(room: &str) -> Option<usize> {
    LAYERS.iter().position(|l| *l == room)
}

/// `source` without line comments and without the unit-test module that ends a file.
fn code_of(source: &str) -> String {
    let mut out = String::new();
    let mut lines = source.lines().peekable();
    while let Some(line) = lines.next() {
        let trimmed = line.trim_start();
        let is_module = |next: &&str| {
            let next = next.trim_start();
            ["mod ", "pub mod ", "pub(crate) mod "].iter().any(|m| next.starts_with(m))
        };
        if trimmed.starts_with("#[cfg(test)]") && lines.peek().is_some_and(is_module) {
            break;
        }
        let code = match line.find("//") {
            Some(i) if !line[..i].ends_with(':') => &line[..i],
            _ => line,
        };
        out.push_str(code);
        out.push('\n');
    }
    out
}

/// The top-level rooms `code` names through `crate::`, including those inside
/// `crate::{a::…, b}` groups.
fn rooms_named(code: &str) -> BTreeSet<String> {
    let mut rooms = BTreeSet::new();
    let mut rest = code;
    while let Some(i) = rest.find("crate::") {
        let preceded_by_ident = rest[..i].chars().next_back().is_some_and(|c| c.is_alphanumeric() || c == '_');
        rest = &rest[i + "crate::".len()..];
        if preceded_by_ident {
            continue;
        }
        if let Some(group) = rest.strip_prefix('{') {
            let mut depth = 0usize;
            let mut item_start = true;
            for (j, c) in group.char_indices() {
                match c {
                    '{' => depth += 1,
                    '}' if depth == 0 => {
                        rest = &group[j..];
                        break;
                    }
                    '}' => depth -= 1,
                    ',' if depth == 0 => item_start = true,
                    c if item_start && (c.is_alphabetic() || c == '_') => {
                        rooms.insert(ident_at(&group[j..]));
                        item_start = false;
                    }
                    c if item_start && !c.is_whitespace() => item_start = false,
                    _ => {}
                }
            }
        } else {
            let name = ident_at(rest);
            if !name.is_empty() {
                rooms.insert(name);
            }
        }
    }
    rooms
}

fn ident_at(s: &str) -> String {
    s.chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect()
}

/// The room of a file under `src/`: its first path component (`main.rs` is `cli`).
fn room_of(relative: &Path) -> Option<String> {
    let first = relative.components().next()?.as_os_str().to_str()?;
    match first {
        "lib.rs" => None,
        "main.rs" => Some("cli".to_string()),
        _ => Some(first.trim_end_matches(".rs").to_string()),
    }
}

fn is_unit_test_file(relative: &Path) -> bool {
    relative.file_name().is_some_and(|n| n == "tests.rs") || relative.components().any(|c| c.as_os_str() == "tests")
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// Every back-edge of one file: `(from room, to room)`; unknown rooms are reported as errors.
fn back_edges(room: &str, source: &str) -> Result<Vec<(String, String)>, String> {
    let from = rank(room).ok_or_else(|| format!("room `{room}` is not in LAYERS"))?;
    let mut edges = Vec::new();
    for named in rooms_named(&code_of(source)) {
        if named == room || ["self", "super"].contains(&named.as_str()) {
            continue;
        }
        match rank(&named) {
            None => return Err(format!("`crate::{named}` names no room in LAYERS")),
            Some(to) if to > from => edges.push((room.to_string(), named)),
            Some(_) => {}
        }
    }
    Ok(edges)
}

#[test]
fn no_room_imports_a_room_above_it() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    files.sort();
    let mut problems = Vec::new();
    for file in &files {
        let relative = file.strip_prefix(&src).unwrap();
        let Some(room) = room_of(relative) else { continue };
        if is_unit_test_file(relative) {
            continue;
        }
        match back_edges(&room, &std::fs::read_to_string(file).unwrap()) {
            Ok(edges) => problems.extend(edges.into_iter().map(|(a, b)| format!("{}: {a} imports {b}", relative.display()))),
            Err(e) => problems.push(format!("{}: {e}", relative.display())),
        }
    }
    assert!(files.len() > 100, "read only {} files under {}", files.len(), src.display());
    assert!(problems.is_empty(), "back-edges (a room may import only the rooms listed before it in LAYERS):\n{}", problems.join("\n"));
}

#[test]
fn every_room_of_the_crate_is_placed_in_the_table() {
    let lib = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("src/lib.rs")).unwrap();
    let declared: BTreeSet<&str> = lib.lines().filter_map(|l| l.strip_prefix("pub mod ")).map(|l| l.trim_end_matches(';')).collect();
    let placed: BTreeSet<&str> = LAYERS.iter().copied().collect();
    assert_eq!(declared, placed, "lib.rs's rooms and LAYERS differ");
}

#[test]
fn the_checker_sees_the_back_edges_the_house_once_had() {
    // Each of these was in the tree before the rooms were layered.
    let geometry = "use super::SiteGeometry;\nuse crate::benchmark::truth::{FieldOfView, SiteTruth};\n";
    assert_eq!(back_edges("geometry", geometry).unwrap(), [("geometry".into(), "benchmark".into())]);
    let eval = "pub val: Option<crate::train::RolloutScore>,\n";
    assert_eq!(back_edges("eval", eval).unwrap(), [("eval".into(), "train".into())]);
    let registry = "let m = crate::serve::load_model(base)?;\n";
    assert_eq!(back_edges("registry", registry).unwrap(), [("registry".into(), "serve".into())]);
    let grouped = "use crate::{data::Recording, server::{a, b}, util};\n";
    assert_eq!(back_edges("harmonize", grouped).unwrap(), [("harmonize".into(), "server".into())]);
    // Comments, unit tests and names ending in `crate` are not imports.
    let quiet = "//! see [`crate::server`]\nlet x = 1; // crate::cli\nlet y = my_crate::cli::X;\n#[cfg(test)]\nmod tests {\n    use crate::cli;\n}\n";
    assert_eq!(back_edges("data", quiet).unwrap(), []);
    let shared_tests = "#[cfg(test)]\npub(crate) mod tests {\n    use crate::benchmark::fixture;\n}\n";
    assert_eq!(back_edges("dataset", shared_tests).unwrap(), []);
    assert!(back_edges("data", "use crate::nowhere::X;").is_err());
}
