//! The layering of `src/`: no import cycle between modules, and the lower layers do not reach up
//! (the loop's vocabulary is defined in `control` and imported by `server` and `record`; config
//! sections live with their users and `config` only aggregates them).
//!
//! Reads the sources: every `crate::` and `super::` path and every `pub use` outside
//! `#[cfg(test)] mod tests` and comments, resolved to the file that defines what it names (its
//! longest module prefix, followed through re-exports).

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

type Module = Vec<String>;

fn modules(dir: &Path, prefix: &[String], out: &mut BTreeMap<Module, String>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_stem().unwrap().to_string_lossy().into_owned();
        if path.is_dir() {
            let mut p = prefix.to_vec();
            p.push(name);
            modules(&path, &p, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            // The binary is another crate: it sees the library only through `cannula::`.
            if prefix.is_empty() && name == "main" {
                continue;
            }
            let mut m = prefix.to_vec();
            if !matches!(name.as_str(), "mod" | "lib") {
                m.push(name);
            }
            out.insert(m, std::fs::read_to_string(&path).unwrap());
        }
    }
}

/// The code of a file without its unit tests and comments.
fn code(text: &str) -> String {
    let text = text
        .find("#[cfg(test)]\nmod tests")
        .map_or(text, |i| &text[..i]);
    text.lines()
        .map(|l| l.find("//").map_or(l, |i| &l[..i]))
        .collect::<Vec<_>>()
        .join("\n")
}

/// The module paths a file names: `crate::a::b`, `super::c`, and `crate::a::{b, c::d}`.
fn paths(module: &Module, code: &str) -> Vec<Module> {
    let ident = |c: char| c.is_ascii_alphanumeric() || c == '_';
    let mut out = Vec::new();
    for (start, root) in code
        .match_indices("crate::")
        .chain(code.match_indices("super::"))
    {
        if start > 0 && code[..start].ends_with(ident) {
            continue;
        }
        let mut base: Module = if root == "crate::" {
            Vec::new()
        } else {
            // `super` of `a/b.rs` and of `a/b/mod.rs` (module a::b) is `a`.
            module[..module.len().saturating_sub(1)].to_vec()
        };
        let mut rest = &code[start + root.len()..];
        loop {
            let end = rest.find(|c: char| !ident(c)).unwrap_or(rest.len());
            if end == 0 {
                break;
            }
            base.push(rest[..end].to_owned());
            rest = &rest[end..];
            match rest.strip_prefix("::") {
                Some(r) => rest = r,
                None => break,
            }
        }
        if let Some(group) = rest.strip_prefix('{') {
            let group = &group[..group.find('}').unwrap_or(group.len())];
            for item in group.split(',') {
                let first = item.trim().split("::").next().unwrap_or("");
                if !first.is_empty() && first != "self" && first.chars().all(ident) {
                    let mut p = base.clone();
                    p.push(first.to_owned());
                    out.push(p);
                }
            }
        }
        out.push(base);
    }
    out
}

/// `pub use` re-exports: (module, exported name) -> the path it names, so that an import of
/// `crate::kinematics::Model` depends on `kinematics::tubes`, not on the whole `kinematics`.
fn reexports(module: &Module, code: &str) -> BTreeMap<String, Module> {
    let mut out = BTreeMap::new();
    for (start, _) in code.match_indices("pub use ") {
        let stmt = &code[start + "pub use ".len()..];
        let stmt = &stmt[..stmt.find(';').unwrap_or(stmt.len())];
        let (base, items) = match stmt.find("::{") {
            Some(i) => (&stmt[..i], stmt[i + 3..].trim_end_matches('}')),
            None => match stmt.rfind("::") {
                Some(i) => (&stmt[..i], &stmt[i + 2..]),
                None => continue,
            },
        };
        let mut path: Module = match base.split("::").next() {
            Some("crate") => Vec::new(),
            Some("super") => module[..module.len().saturating_sub(1)].to_vec(),
            _ => module.clone(),
        };
        path.extend(
            base.split("::")
                .filter(|s| !matches!(*s, "crate" | "super" | "self"))
                .map(|s| s.trim().to_owned()),
        );
        for item in items.split(',') {
            let item = item.trim();
            let (target, exported) = match item.split_once(" as ") {
                Some((t, e)) => (t.trim(), e.trim()),
                None => (item, item.rsplit("::").next().unwrap_or(item)),
            };
            if exported.is_empty() || exported == "self" {
                continue;
            }
            let mut p = path.clone();
            p.extend(target.split("::").map(str::to_owned));
            out.insert(exported.to_owned(), p);
        }
    }
    out
}

fn graph() -> BTreeMap<Module, BTreeSet<Module>> {
    let mut files = BTreeMap::new();
    modules(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("src"),
        &[],
        &mut files,
    );
    let codes: BTreeMap<Module, String> = files.iter().map(|(m, t)| (m.clone(), code(t))).collect();
    let exports: BTreeMap<Module, BTreeMap<String, Module>> = codes
        .iter()
        .map(|(m, c)| (m.clone(), reexports(m, c)))
        .collect();
    // The file that defines what `p` names: its longest module prefix, through re-exports.
    let resolve = |p: &Module| {
        let mut p = p.clone();
        for _ in 0..8 {
            let m = (1..=p.len())
                .rev()
                .map(|k| p[..k].to_vec())
                .find(|m| files.contains_key(m))?;
            match p.get(m.len()).and_then(|name| exports[&m].get(name)) {
                Some(target) if *target != p => p = target.clone(),
                _ => return Some(m),
            }
        }
        None
    };
    let mut edges = BTreeMap::new();
    for (module, code) in &codes {
        // A re-export is no dependency of its own: importers are resolved through it.
        let deps: BTreeSet<Module> = paths(module, code)
            .iter()
            .filter_map(&resolve)
            .filter(|d| d != module)
            .collect();
        edges.insert(module.clone(), deps);
    }
    edges
}

fn name(m: &Module) -> String {
    if m.is_empty() {
        "crate".into()
    } else {
        m.join("::")
    }
}

/// A path of imports from `from` to `to`, if there is one.
fn path_between(
    from: &Module,
    to: &Module,
    edges: &BTreeMap<Module, BTreeSet<Module>>,
) -> Option<Vec<Module>> {
    let mut came_from: BTreeMap<Module, Module> = BTreeMap::new();
    let mut queue = std::collections::VecDeque::from([from.clone()]);
    while let Some(m) = queue.pop_front() {
        if m == *to {
            let mut path = vec![m.clone()];
            while let Some(prev) = came_from.get(path.last().unwrap()) {
                path.push(prev.clone());
            }
            path.reverse();
            return Some(path);
        }
        for d in edges.get(&m).into_iter().flatten() {
            if d != from && !came_from.contains_key(d) {
                came_from.insert(d.clone(), m.clone());
                queue.push_back(d.clone());
            }
        }
    }
    None
}

/// No import cycle runs through two top-level modules (files of one module may use each other:
/// `kinematics::tubes` and `kinematics::safety` do). The loop's vocabulary is its own file, so
/// `record` and `server` importing it while `control::cycle` pushes records is no cycle.
#[test]
fn no_import_cycle_between_modules() {
    let edges = graph();
    assert!(edges.len() > 50, "found {} files", edges.len());
    let top = |m: &Module| m.first().cloned().unwrap_or_default();
    for (from, deps) in &edges {
        for to in deps.iter().filter(|to| top(to) != top(from)) {
            if let Some(back) = path_between(to, from, &edges) {
                let names: Vec<_> = std::iter::once(from).chain(&back).map(name).collect();
                panic!("import cycle: {}", names.join(" -> "));
            }
        }
    }
}

#[test]
fn lower_layers_do_not_reach_up() {
    let edges = graph();
    let top = |m: &Module| m.first().cloned().unwrap_or_default();
    let mut wrong = Vec::new();
    for (from, deps) in &edges {
        for to in deps {
            let (f, t) = (top(from), top(to));
            let bad = match (f.as_str(), t.as_str()) {
                // Each section lives with its user; only the aggregate reads the whole file.
                ("kinematics" | "drives" | "server" | "record" | "sim" | "cia402", "config") => {
                    true
                }
                // The operator interface and the recording know the loop by its vocabulary only.
                ("server" | "record" | "review", "control") => {
                    to.as_slice() != ["control".to_owned(), "vocabulary".to_owned()]
                }
                ("kinematics", "control" | "server" | "record" | "drives") => true,
                // The loop itself stands below the operator interface and the whole file; only
                // the daemon's assembly and the operator-side controller (which implements the
                // server's `Controller`) sit above them.
                ("control", "server" | "config") => {
                    !matches!(from.get(1).map(String::as_str), Some("daemon" | "handle"))
                }
                _ => false,
            };
            if bad {
                wrong.push(format!("{} -> {}", name(from), name(to)));
            }
        }
    }
    assert!(wrong.is_empty(), "{wrong:#?}");
    // The vocabulary itself stands on nothing of the crate.
    let vocabulary = &edges[&vec!["control".to_owned(), "vocabulary".to_owned()]];
    assert!(vocabulary.is_empty(), "{vocabulary:?}");
}
