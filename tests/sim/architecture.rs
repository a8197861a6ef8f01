//! The crate's module graph, read from the source's paths (`use crate::..`, `super::..`,
//! `crate::x::y` in code): no two modules import each other, directly or around a loop. A
//! child using its parent (`use super::App`) is not counted: the parent owns the child.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// Every `.rs` file under `src/` as its module path (`""` for lib.rs and main.rs).
fn modules(src: &Path) -> BTreeMap<String, PathBuf> {
    fn walk(dir: &Path, src: &Path, out: &mut BTreeMap<String, PathBuf>) {
        for entry in std::fs::read_dir(dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                walk(&path, src, out);
            } else if path.extension().is_some_and(|e| e == "rs") {
                let rel = path.strip_prefix(src).unwrap().with_extension("");
                let mut parts: Vec<String> = rel
                    .components()
                    .map(|c| c.as_os_str().to_string_lossy().into_owned())
                    .collect();
                if parts.last().is_some_and(|p| p == "mod") {
                    parts.pop();
                }
                if parts == ["lib"] || parts == ["main"] {
                    parts.clear();
                }
                out.insert(parts.join("::"), path);
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(src, src, &mut out);
    out
}

/// The code of a file without comments, string literals and its `#[cfg(test)] mod tests`.
fn code(text: &str) -> String {
    let text = match text.find("#[cfg(test)]\nmod tests") {
        Some(i) => &text[..i],
        None => text,
    };
    let mut out = String::with_capacity(text.len());
    let b = text.as_bytes();
    let mut i = 0;
    while i < b.len() {
        if b[i..].starts_with(b"//") {
            while i < b.len() && b[i] != b'\n' {
                i += 1;
            }
        } else if b[i] == b'"' && (i == 0 || b[i - 1] != b'\'') {
            i += 1;
            while i < b.len() && b[i] != b'"' {
                i += if b[i] == b'\\' { 2 } else { 1 };
            }
            i += 1;
        } else {
            out.push(b[i] as char);
            i += 1;
        }
    }
    out
}

/// The paths a file's code names: `crate::a::b`, `super::c`, with `use x::{a, b::c}` groups
/// expanded (one path per leaf).
fn paths(code: &str) -> Vec<Vec<String>> {
    fn ident(c: char) -> bool {
        c.is_alphanumeric() || c == '_'
    }
    // Expands `prefix::{a, b::{c, d}}` starting at `s` (just after the `{`); returns the
    // leaves and the index after the matching `}`.
    fn group(s: &[char], mut i: usize, prefix: &[String], out: &mut Vec<Vec<String>>) -> usize {
        let mut cur: Vec<String> = prefix.to_vec();
        let mut word = String::new();
        while i < s.len() {
            let c = s[i];
            if ident(c) {
                word.push(c);
            } else if c == ':' {
                if !word.is_empty() {
                    cur.push(std::mem::take(&mut word));
                }
            } else if c == '{' {
                i = group(s, i + 1, &cur, out);
                cur = prefix.to_vec();
                continue;
            } else if c == ',' || c == '}' || c.is_whitespace() {
                if !word.is_empty() {
                    if word == "as" {
                        // `a as b`: the name after `as` is local.
                        word.clear();
                        while i + 1 < s.len() && (s[i + 1].is_whitespace() || ident(s[i + 1])) {
                            i += 1;
                        }
                    } else {
                        cur.push(std::mem::take(&mut word));
                    }
                }
                if c == ',' || c == '}' {
                    if cur.len() > prefix.len() {
                        out.push(std::mem::replace(&mut cur, prefix.to_vec()));
                    }
                    if c == '}' {
                        return i + 1;
                    }
                }
            }
            i += 1;
        }
        i
    }
    let s: Vec<char> = code.chars().collect();
    let mut out = Vec::new();
    let mut i = 0;
    while i < s.len() {
        let starts = ["crate::", "super::", "self::"]
            .iter()
            .find(|p| s[i..].starts_with(&p.chars().collect::<Vec<_>>()[..]));
        let boundary = i == 0 || !(ident(s[i - 1]) || s[i - 1] == ':');
        let (Some(_), true) = (starts, boundary) else {
            i += 1;
            continue;
        };
        let mut segs = Vec::new();
        let mut word = String::new();
        while i < s.len() {
            let c = s[i];
            if ident(c) {
                word.push(c);
                i += 1;
            } else if s[i..].starts_with(&[':', ':']) {
                segs.push(std::mem::take(&mut word));
                i += 2;
                if i < s.len() && s[i] == '{' {
                    i = group(&s, i + 1, &segs, &mut out);
                    segs.clear();
                    break;
                }
            } else {
                break;
            }
        }
        if !word.is_empty() {
            segs.push(word);
        }
        if !segs.is_empty() {
            out.push(segs);
        }
    }
    out
}

/// The module a path in module `from` lands in: the longest prefix that is a module.
fn target(from: &str, path: &[String], mods: &BTreeMap<String, PathBuf>) -> Option<String> {
    let mut base: Vec<&str> = if from.is_empty() {
        Vec::new()
    } else {
        from.split("::").collect()
    };
    let mut rest = path;
    match rest.first().map(String::as_str) {
        Some("crate") => {
            base.clear();
            rest = &rest[1..];
        }
        Some("self") => rest = &rest[1..],
        Some("super") => {
            while rest.first().is_some_and(|s| s == "super") {
                base.pop();
                rest = &rest[1..];
            }
        }
        _ => return None,
    }
    let full: Vec<&str> = base
        .into_iter()
        .chain(rest.iter().map(String::as_str))
        .collect();
    (1..=full.len())
        .rev()
        .map(|k| full[..k].join("::"))
        .find(|m| mods.contains_key(m))
}

/// Module -> the modules it imports (not itself, not its ancestors).
fn graph() -> BTreeMap<String, BTreeSet<String>> {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mods = modules(&src);
    mods.iter()
        .map(|(m, file)| {
            let code = code(&std::fs::read_to_string(file).unwrap());
            let deps = paths(&code)
                .iter()
                .filter_map(|p| target(m, p, &mods))
                .filter(|t| !t.is_empty() && t != m && !m.starts_with(&format!("{t}::")))
                .collect();
            (m.clone(), deps)
        })
        .collect()
}

/// The strongly connected components with more than one module (Tarjan).
fn loops(g: &BTreeMap<String, BTreeSet<String>>) -> Vec<Vec<String>> {
    struct Tarjan<'a> {
        g: &'a BTreeMap<String, BTreeSet<String>>,
        index: BTreeMap<&'a str, usize>,
        low: BTreeMap<&'a str, usize>,
        stack: Vec<&'a str>,
        on: BTreeSet<&'a str>,
        out: Vec<Vec<String>>,
    }
    impl<'a> Tarjan<'a> {
        fn visit(&mut self, v: &'a str) {
            let n = self.index.len();
            self.index.insert(v, n);
            self.low.insert(v, n);
            self.stack.push(v);
            self.on.insert(v);
            for w in self.g.get(v).into_iter().flatten() {
                let w = w.as_str();
                if !self.index.contains_key(w) {
                    self.visit(w);
                    let lw = self.low[w];
                    let lv = self.low.get_mut(v).unwrap();
                    *lv = (*lv).min(lw);
                } else if self.on.contains(w) {
                    let iw = self.index[w];
                    let lv = self.low.get_mut(v).unwrap();
                    *lv = (*lv).min(iw);
                }
            }
            if self.low[v] == self.index[v] {
                let mut comp = Vec::new();
                while let Some(w) = self.stack.pop() {
                    self.on.remove(w);
                    comp.push(w.to_string());
                    if w == v {
                        break;
                    }
                }
                if comp.len() > 1 {
                    comp.sort();
                    self.out.push(comp);
                }
            }
        }
    }
    let mut t = Tarjan {
        g,
        index: BTreeMap::new(),
        low: BTreeMap::new(),
        stack: Vec::new(),
        on: BTreeSet::new(),
        out: Vec::new(),
    };
    for v in g.keys() {
        if !t.index.contains_key(v.as_str()) {
            t.visit(v);
        }
    }
    t.out
}

#[test]
fn the_reader_finds_imports_through_groups_and_relative_paths() {
    let code = code(
        "use super::{App, state::{self, Advice}};\nuse crate::rng::SimRng as R; // crate::x\n\
         fn f() { crate::eval::run(\"crate::nope\"); }",
    );
    let p: BTreeSet<String> = paths(&code).iter().map(|p| p.join("::")).collect();
    let want: BTreeSet<String> = [
        "super::App",
        "super::state::self",
        "super::state::Advice",
        "crate::rng::SimRng",
        "crate::eval::run",
    ]
    .into_iter()
    .map(String::from)
    .collect();
    assert_eq!(p, want);
    // The graph sees real edges: the simulator imports the rebalancer trait and the RNG.
    let g = graph();
    assert!(
        g["sim"].contains("rebalance") && g["sim"].contains("rng"),
        "{:?}",
        g["sim"]
    );
    assert!(g["service::api"].contains("service::state"));
    // A loop is found when there is one.
    let mut looped = g.clone();
    looped.get_mut("rng").unwrap().insert("sim".into());
    assert!(
        loops(&looped)
            .iter()
            .any(|c| c.contains(&"rng".to_string()))
    );
}

#[test]
fn no_two_modules_import_each_other_directly_or_around_a_loop() {
    let g = graph();
    let found = loops(&g);
    let shown: Vec<String> = found
        .iter()
        .map(|comp| {
            let edges: Vec<String> = comp
                .iter()
                .flat_map(|a| {
                    g[a].iter()
                        .filter(|b| comp.contains(b))
                        .map(move |b| format!("{a} -> {b}"))
                })
                .collect();
            edges.join(", ")
        })
        .collect();
    assert!(found.is_empty(), "import loops: {}", shown.join("; "));
}

#[test]
fn the_top_level_modules_form_no_loop_either() {
    let mut top: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for (a, deps) in graph() {
        let ta = a.split("::").next().unwrap().to_string();
        for b in deps {
            let tb = b.split("::").next().unwrap().to_string();
            if ta != tb {
                top.entry(ta.clone()).or_default().insert(tb);
            }
        }
    }
    assert!(loops(&top).is_empty(), "top-level loops: {:?}", loops(&top));
}

#[test]
fn no_source_file_is_over_1200_lines() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let long: Vec<String> = modules(&src)
        .values()
        .filter_map(|f| {
            let n = std::fs::read_to_string(f).unwrap().lines().count();
            (n > 1200).then(|| format!("{} ({n} lines)", f.display()))
        })
        .collect();
    assert!(long.is_empty(), "split these into rooms: {long:?}");
}
