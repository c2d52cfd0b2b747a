//! The crate's layering (ARCHITECTURE.md): every `use crate::...`, inline
//! `crate::`/`super::` path and re-export in src/ is resolved to the file
//! that defines the name, and the test fails listing
//! - imports of `cli` from outside src/cli (and `dtp::cli` in tests/, benches/),
//! - imports upward in the order of `LAYERS`,
//! - import cycles between files (a file's edges into its own submodules are
//!   containment, not dependency, so they are left out).
//!
//! A hand-written tokenizer keeps this free of dependencies: it drops
//! comments and literals, which is all the parsing needs.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

/// Top-level modules by layer: a module may use those of lower layers only.
/// Below the engine sit the plain CPU types and file formats any layer reads.
const LAYERS: &[(&str, u32)] = &[
    ("error", 0),
    ("tensor", 1),
    ("trajectory", 1),
    ("data", 2),
    ("engine", 3),
    ("ops", 4),
    ("models", 5),
    ("flow", 6),
    ("detect", 6),
    ("annotate", 7),
    ("pipeline", 7),
    ("train", 7),
    ("online", 8),
    ("cli", 9),
];

/// Imports between different modules of one layer that the order allows:
/// training decodes videos with the pipeline's decoder.
const SIDEWAYS: &[(&str, &str)] = &[("train", "pipeline")];

struct Tok {
    text: String,
    line: usize,
}

/// For r"..", r#".."#, b"..", br"..": the offset of the opening quote, the
/// number of `#`s and whether the string is raw.
fn literal_prefix(c: &[char]) -> Option<(usize, usize, bool)> {
    let prefix = match c {
        ['b', 'r', ..] => 2,
        ['r' | 'b', ..] => 1,
        _ => return None,
    };
    let raw = prefix == 2 || c[0] == 'r';
    let hashes = if raw {
        c[prefix..].iter().take_while(|&&h| h == '#').count()
    } else {
        0
    };
    (c.get(prefix + hashes) == Some(&'"')).then_some((prefix + hashes, hashes, raw))
}

fn tokenize(src: &str) -> Vec<Tok> {
    let c: Vec<char> = src.chars().collect();
    let (mut i, mut line, mut out) = (0, 1, Vec::new());
    // Advances over a quoted literal starting at `i` (the opening quote),
    // counting newlines; `hashes` closes a raw string.
    let skip_quoted = |i: &mut usize, line: &mut usize, raw: bool, hashes: usize| {
        *i += 1;
        while *i < c.len() {
            match c[*i] {
                '\\' if !raw => *i += 1,
                '\n' => *line += 1,
                '"' if c[*i + 1..].iter().take(hashes).all(|&h| h == '#') => {
                    *i += 1 + hashes;
                    return;
                }
                _ => {}
            }
            *i += 1;
        }
    };
    while i < c.len() {
        let ch = c[i];
        let next = c.get(i + 1).copied().unwrap_or('\0');
        if ch == '\n' {
            line += 1;
            i += 1;
        } else if ch.is_whitespace() {
            i += 1;
        } else if ch == '/' && next == '/' {
            while i < c.len() && c[i] != '\n' {
                i += 1;
            }
        } else if ch == '/' && next == '*' {
            let mut depth = 0;
            while i < c.len() {
                if c[i] == '/' && c.get(i + 1) == Some(&'*') {
                    depth += 1;
                    i += 2;
                } else if c[i] == '*' && c.get(i + 1) == Some(&'/') {
                    depth -= 1;
                    i += 2;
                    if depth == 0 {
                        break;
                    }
                } else {
                    line += (c[i] == '\n') as usize;
                    i += 1;
                }
            }
        } else if ch == '"' {
            skip_quoted(&mut i, &mut line, false, 0);
        } else if let Some((quote, hashes, raw)) = literal_prefix(&c[i..]) {
            i += quote;
            skip_quoted(&mut i, &mut line, raw, hashes);
        } else if ch == '\'' {
            // A char literal ('a', '\n', '\u{..}') or a lifetime ('a).
            if next == '\\' {
                i += 2;
                while i < c.len() && c[i] != '\'' {
                    i += 1;
                }
                i += 1;
            } else if c.get(i + 2) == Some(&'\'') {
                i += 3;
            } else {
                i += 1;
            }
        } else if ch.is_alphanumeric() || ch == '_' {
            let start = i;
            while i < c.len() && (c[i].is_alphanumeric() || c[i] == '_') {
                i += 1;
            }
            out.push(Tok {
                text: c[start..i].iter().collect(),
                line,
            });
        } else if ch == ':' && next == ':' {
            out.push(Tok {
                text: "::".into(),
                line,
            });
            i += 2;
        } else {
            out.push(Tok {
                text: ch.to_string(),
                line,
            });
            i += 1;
        }
    }
    out
}

fn is_ident(t: &str) -> bool {
    t.chars()
        .next()
        .is_some_and(|c| c.is_alphabetic() || c == '_')
}

/// One path a file names: its segments as written, the module it is written
/// in (inline modules included), the line, and for a `use` at file scope the
/// name it binds there.
struct Ref {
    segs: Vec<String>,
    module: Vec<String>,
    line: usize,
    binds: Option<String>,
}

/// Parses one use tree at `toks[*i]` under `prefix`, pushing (path, bound name).
fn use_tree(
    toks: &[Tok],
    i: &mut usize,
    prefix: Vec<String>,
    out: &mut Vec<(Vec<String>, String)>,
) {
    let mut path = prefix;
    while *i < toks.len() {
        let t = toks[*i].text.as_str();
        if t == "{" {
            *i += 1;
            while *i < toks.len() && toks[*i].text != "}" {
                use_tree(toks, i, path.clone(), out);
                if toks[*i].text == "," {
                    *i += 1;
                }
            }
            *i += 1;
            return;
        } else if t == "*" {
            *i += 1;
            out.push((path, "*".into()));
            return;
        } else if is_ident(t) {
            path.push(t.to_string());
            *i += 1;
            if toks.get(*i).is_some_and(|t| t.text == "::") {
                *i += 1;
                continue;
            }
            if path.last().is_some_and(|s| s == "self") {
                path.pop();
            }
            let mut name = path.last().cloned().unwrap_or_default();
            if toks.get(*i).is_some_and(|t| t.text == "as") {
                name = toks[*i + 1].text.clone();
                *i += 2;
            }
            out.push((path, name));
            return;
        } else {
            // `::std::..` or something unexpected: skip it.
            *i += 1;
        }
    }
}

/// The paths a file names: every `use` tree, and each inline path that
/// starts at `crate`, `super` or (outside the crate) `dtp`.
fn refs(toks: &[Tok], file_module: &[String]) -> Vec<Ref> {
    let (mut out, mut depth, mut inline) = (Vec::new(), 0usize, Vec::<(String, usize)>::new());
    let mut pending_mod = None;
    let module_here = |inline: &[(String, usize)]| {
        let mut m = file_module.to_vec();
        m.extend(inline.iter().map(|(n, _)| n.clone()));
        m
    };
    let mut i = 0;
    while i < toks.len() {
        let t = toks[i].text.as_str();
        let prev = if i > 0 { toks[i - 1].text.as_str() } else { "" };
        match t {
            "mod" if toks.get(i + 2).is_some_and(|t| t.text == "{") => {
                pending_mod = Some(toks[i + 1].text.clone());
            }
            "{" => {
                depth += 1;
                if let Some(name) = pending_mod.take() {
                    inline.push((name, depth));
                }
            }
            "}" => {
                if inline.last().is_some_and(|&(_, d)| d == depth) {
                    inline.pop();
                }
                depth = depth.saturating_sub(1);
            }
            "use" => {
                let (line, mut trees) = (toks[i].line, Vec::new());
                i += 1;
                use_tree(toks, &mut i, Vec::new(), &mut trees);
                for (segs, name) in trees {
                    if !segs.is_empty() {
                        let binds = (depth == 0).then_some(name);
                        out.push(Ref {
                            segs,
                            module: module_here(&inline),
                            line,
                            binds,
                        });
                    }
                }
                continue;
            }
            _ if matches!(t, "crate" | "super" | "dtp")
                && prev != "::"
                && toks.get(i + 1).is_some_and(|t| t.text == "::") =>
            {
                let (line, mut segs) = (toks[i].line, vec![t.to_string()]);
                i += 1;
                while toks.get(i).is_some_and(|t| t.text == "::")
                    && toks.get(i + 1).is_some_and(|t| is_ident(&t.text))
                {
                    segs.push(toks[i + 1].text.clone());
                    i += 2;
                }
                out.push(Ref {
                    segs,
                    module: module_here(&inline),
                    line,
                    binds: None,
                });
                continue;
            }
            _ => {}
        }
        i += 1;
    }
    out
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(entries) = fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let p = e.path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// The module path of a file under src/: src/a/mod.rs and src/a.rs are [a].
fn module_of(rel: &Path) -> Vec<String> {
    let mut m: Vec<String> = rel
        .iter()
        .map(|s| s.to_string_lossy().into_owned())
        .collect();
    let last = m.pop().unwrap();
    let stem = last.trim_end_matches(".rs");
    if stem != "mod" && stem != "lib" {
        m.push(stem.to_string());
    }
    m
}

struct Crate {
    files: Vec<String>,
    modules: BTreeMap<Vec<String>, usize>,
    /// Per file, the names its file-scope `use`s bind, as absolute paths.
    bindings: Vec<BTreeMap<String, Vec<String>>>,
}

impl Crate {
    /// An absolute path for `segs` written in `module`, or None outside the crate.
    fn absolute(&self, module: &[String], segs: &[String]) -> Option<Vec<String>> {
        let mut base = module.to_vec();
        let mut rest = segs;
        match segs[0].as_str() {
            "crate" => {
                base.clear();
                rest = &segs[1..];
            }
            "self" => rest = &segs[1..],
            "super" => {
                while rest.first().is_some_and(|s| s == "super") {
                    base.pop();
                    rest = &rest[1..];
                }
            }
            first => {
                let mut child = module.to_vec();
                child.push(first.to_string());
                if !self.modules.contains_key(&child) {
                    return None;
                }
            }
        }
        base.extend(rest.iter().cloned());
        Some(base)
    }

    /// The file that defines what `abs` names, following re-exports.
    fn resolve(&self, abs: &[String], hops: usize) -> usize {
        let mut n = 0;
        while n < abs.len() && self.modules.contains_key(&abs[..=n]) {
            n += 1;
        }
        let file = self.modules[&abs[..n]];
        match abs.get(n).and_then(|name| self.bindings[file].get(name)) {
            Some(target) if hops < 8 => {
                let mut next = target.clone();
                next.extend(abs[n + 1..].iter().cloned());
                self.resolve(&next, hops + 1)
            }
            _ => file,
        }
    }
}

fn layer(module: &str) -> Option<u32> {
    LAYERS.iter().find(|(m, _)| *m == module).map(|&(_, l)| l)
}

/// Strongly connected components with more than one file (Tarjan).
fn cycles(n: usize, edges: &BTreeMap<(usize, usize), usize>) -> Vec<Vec<usize>> {
    struct State<'a> {
        adj: Vec<Vec<usize>>,
        index: Vec<Option<usize>>,
        low: Vec<usize>,
        on_stack: Vec<bool>,
        stack: Vec<usize>,
        next: usize,
        out: &'a mut Vec<Vec<usize>>,
    }
    fn visit(s: &mut State, v: usize) {
        s.index[v] = Some(s.next);
        s.low[v] = s.next;
        s.next += 1;
        s.stack.push(v);
        s.on_stack[v] = true;
        for w in s.adj[v].clone() {
            match s.index[w] {
                None => {
                    visit(s, w);
                    s.low[v] = s.low[v].min(s.low[w]);
                }
                Some(iw) if s.on_stack[w] => s.low[v] = s.low[v].min(iw),
                _ => {}
            }
        }
        if Some(s.low[v]) == s.index[v] {
            let mut scc = Vec::new();
            while let Some(w) = s.stack.pop() {
                s.on_stack[w] = false;
                scc.push(w);
                if w == v {
                    break;
                }
            }
            if scc.len() > 1 {
                scc.sort();
                s.out.push(scc);
            }
        }
    }
    let mut adj = vec![Vec::new(); n];
    for &(a, b) in edges.keys() {
        adj[a].push(b);
    }
    let mut out = Vec::new();
    let mut s = State {
        adj,
        index: vec![None; n],
        low: vec![0; n],
        on_stack: vec![false; n],
        stack: Vec::new(),
        next: 0,
        out: &mut out,
    };
    for v in 0..n {
        if s.index[v].is_none() {
            visit(&mut s, v);
        }
    }
    out
}

fn violations(root: &Path) -> Vec<String> {
    let src = root.join("src");
    let mut paths = Vec::new();
    rust_files(&src, &mut paths);
    // main.rs is the binary, a crate of its own above cli.
    paths.retain(|p| !p.ends_with("main.rs"));
    paths.sort();
    let mut krate = Crate {
        files: Vec::new(),
        modules: BTreeMap::new(),
        bindings: Vec::new(),
    };
    for (f, p) in paths.iter().enumerate() {
        krate
            .files
            .push(p.strip_prefix(root).unwrap().display().to_string());
        krate
            .modules
            .insert(module_of(p.strip_prefix(&src).unwrap()), f);
    }
    let module_of_file: Vec<Vec<String>> = paths
        .iter()
        .map(|p| module_of(p.strip_prefix(&src).unwrap()))
        .collect();
    let file_refs: Vec<Vec<Ref>> = paths
        .iter()
        .zip(&module_of_file)
        .map(|(p, m)| refs(&tokenize(&fs::read_to_string(p).unwrap()), m))
        .collect();
    for (f, rs) in file_refs.iter().enumerate() {
        let mut b = BTreeMap::new();
        for r in rs {
            if let (Some(name), Some(abs)) = (&r.binds, krate.absolute(&r.module, &r.segs)) {
                if name != "*" && r.module == module_of_file[f] {
                    b.insert(name.clone(), abs);
                }
            }
        }
        krate.bindings.push(b);
    }

    // (source file, target file) -> (first line, path as written)
    let mut edges = BTreeMap::new();
    let mut edge_at = BTreeMap::new();
    for (f, rs) in file_refs.iter().enumerate() {
        let from = &module_of_file[f];
        if from.is_empty() {
            continue; // lib.rs only declares and re-exports
        }
        for r in rs {
            let Some(abs) = krate.absolute(&r.module, &r.segs) else {
                continue;
            };
            let to = krate.resolve(&abs, 0);
            if module_of_file[to].starts_with(from) {
                continue; // itself or its own submodules
            }
            *edges.entry((f, to)).or_insert(0) += 1;
            edge_at
                .entry((f, to))
                .or_insert((r.line, r.segs.join("::")));
        }
    }

    let mut out = Vec::new();
    for (&(a, b), (line, path)) in &edge_at {
        let (ma, mb) = (&module_of_file[a][0], &module_of_file[b][0]);
        let site = format!("{}:{line} -> {} (`{path}`)", krate.files[a], krate.files[b]);
        match (layer(ma), layer(mb)) {
            _ if mb == "cli" && ma != "cli" => out.push(format!("cli import: {site}")),
            (Some(la), Some(lb)) => {
                let sideways =
                    la == lb && ma != mb && !SIDEWAYS.contains(&(ma.as_str(), mb.as_str()));
                if lb > la || sideways {
                    out.push(format!("upward import ({ma} -> {mb}): {site}"));
                }
            }
            _ => out.push(format!("module not in LAYERS: {site}")),
        }
    }
    for scc in cycles(krate.files.len(), &edges) {
        let names: Vec<&str> = scc.iter().map(|&f| krate.files[f].as_str()).collect();
        let inner: Vec<String> = edge_at
            .iter()
            .filter(|((a, b), _)| scc.contains(a) && scc.contains(b))
            .map(|(&(a, b), (line, path))| {
                format!("{}:{line} -> {} (`{path}`)", krate.files[a], krate.files[b])
            })
            .collect();
        out.push(format!(
            "cycle {{{}}}: {}",
            names.join(", "),
            inner.join("; ")
        ));
    }

    // Tests and benchmarks use the library's API, not the command line's.
    let mut outside = Vec::new();
    rust_files(&root.join("tests"), &mut outside);
    rust_files(&root.join("benches"), &mut outside);
    outside.sort();
    for p in outside {
        let toks = tokenize(&fs::read_to_string(&p).unwrap());
        for r in refs(&toks, &[]) {
            if r.segs[0] == "dtp" && r.segs.get(1).is_some_and(|s| s == "cli") {
                let file = p.strip_prefix(root).unwrap().display();
                out.push(format!(
                    "cli import: {file}:{} (`{}`)",
                    r.line,
                    r.segs.join("::")
                ));
            }
        }
    }
    out
}

#[test]
fn layers_hold_and_files_have_no_cycles() {
    let v = violations(Path::new(env!("CARGO_MANIFEST_DIR")));
    assert!(
        v.is_empty(),
        "{} layering violations:\n{}",
        v.len(),
        v.join("\n")
    );
}
