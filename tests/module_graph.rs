//! No import cycles between modules (issue 16). For every module, its child modules form a
//! graph: an edge `a → b` when code in `a` (or below it) names `b` (or something below it),
//! through `crate::`, `super::` or a sibling path. Every such graph must be acyclic, so each
//! folder of `src/` can be read bottom-up.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// Module path of a source file: `src/a/b.rs` and `src/a/b/mod.rs` are `["a", "b"]`.
fn module_of(src: &Path, file: &Path) -> Vec<String> {
    let rel = file.strip_prefix(src).unwrap();
    let mut parts: Vec<String> = rel
        .iter()
        .map(|p| p.to_string_lossy().into_owned())
        .collect();
    let last = parts.pop().unwrap();
    let stem = last.trim_end_matches(".rs");
    if stem != "mod" && stem != "lib" && stem != "main" {
        parts.push(stem.to_string());
    }
    parts
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// The code of a file without comments, string and char literals, and `#[cfg(test)]` modules
/// are kept (tests may not close a cycle either).
fn code_only(text: &str) -> String {
    let b: Vec<char> = text.chars().collect();
    let mut out = String::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        let c = b[i];
        let next = b.get(i + 1).copied();
        if c == '/' && next == Some('/') {
            while i < b.len() && b[i] != '\n' {
                i += 1;
            }
        } else if c == '/' && next == Some('*') {
            let mut depth = 0;
            while i < b.len() {
                if b[i] == '/' && b.get(i + 1) == Some(&'*') {
                    depth += 1;
                    i += 2;
                } else if b[i] == '*' && b.get(i + 1) == Some(&'/') {
                    depth -= 1;
                    i += 2;
                    if depth == 0 {
                        break;
                    }
                } else {
                    i += 1;
                }
            }
        } else if c == 'r'
            && (next == Some('#') || next == Some('"'))
            && !ident_char(b.get(i.wrapping_sub(1)))
        {
            // raw string r#"..."#
            let mut j = i + 1;
            let mut hashes = 0;
            while b.get(j) == Some(&'#') {
                hashes += 1;
                j += 1;
            }
            if b.get(j) != Some(&'"') {
                out.push(c);
                i += 1;
                continue;
            }
            j += 1;
            loop {
                if j >= b.len() {
                    break;
                }
                if b[j] == '"' && (0..hashes).all(|k| b.get(j + 1 + k) == Some(&'#')) {
                    j += 1 + hashes;
                    break;
                }
                j += 1;
            }
            out.push_str("\"\"");
            i = j;
        } else if c == '"' {
            i += 1;
            while i < b.len() && b[i] != '"' {
                if b[i] == '\\' {
                    i += 1;
                }
                i += 1;
            }
            i += 1;
            out.push_str("\"\"");
        } else if c == '\'' && b.get(i + 2) == Some(&'\'') {
            out.push_str("' '");
            i += 3;
        } else if c == '\'' && next == Some('\\') {
            i += 2;
            while i < b.len() && b[i] != '\'' {
                i += 1;
            }
            i += 1;
            out.push_str("' '");
        } else {
            out.push(c);
            i += 1;
        }
    }
    out
}

fn ident_char(c: Option<&char>) -> bool {
    c.is_some_and(|c| c.is_alphanumeric() || *c == '_')
}

/// Every path a file's code names, resolved to an absolute module path (the segments after
/// `crate`), for paths starting with `crate`, `super` or `self`. Grouped imports
/// (`crate::{a, b::c}`) yield one path per member.
fn named_paths(code: &str, here: &[String]) -> Vec<Vec<String>> {
    let tokens = tokenize(code);
    let mut out = Vec::new();
    let mut i = 0;
    while i < tokens.len() {
        let t = tokens[i].as_str();
        let preceded_by_colons = i > 0 && tokens[i - 1] == "::";
        if (t == "crate" || t == "super" || t == "self") && !preceded_by_colons {
            let mut base: Vec<String> = match t {
                "crate" => vec![],
                "self" => here.to_vec(),
                _ => here[..here.len().saturating_sub(1)].to_vec(),
            };
            let mut j = i + 1;
            while j + 1 < tokens.len() && tokens[j] == "::" && tokens[j + 1] == "super" {
                base.pop();
                j += 2;
            }
            collect_tree(&tokens, j, base, &mut out);
            i = j.max(i + 1);
        } else {
            i += 1;
        }
    }
    out
}

/// From `tokens[j]` (expected `::`), the path (or the brace group) that follows, appended to
/// `base`.
fn collect_tree(
    tokens: &[String],
    mut j: usize,
    mut base: Vec<String>,
    out: &mut Vec<Vec<String>>,
) {
    while j + 1 < tokens.len() && tokens[j] == "::" {
        let next = &tokens[j + 1];
        if next == "{" {
            // a group: split its top-level members at commas
            let mut k = j + 2;
            let mut depth = 0;
            let mut member: Vec<String> = Vec::new();
            while k < tokens.len() {
                let t = &tokens[k];
                if t == "{" {
                    depth += 1;
                } else if t == "}" {
                    if depth == 0 {
                        break;
                    }
                    depth -= 1;
                }
                if depth == 0 && t == "," {
                    push_member(&member, &base, out);
                    member.clear();
                } else {
                    member.push(t.clone());
                }
                k += 1;
            }
            push_member(&member, &base, out);
            return;
        }
        if !next.chars().all(|c| c.is_alphanumeric() || c == '_') {
            break;
        }
        base.push(next.clone());
        j += 2;
    }
    out.push(base);
}

fn push_member(member: &[String], base: &[String], out: &mut Vec<Vec<String>>) {
    let Some(first) = member.first() else { return };
    if first == "self" {
        out.push(base.to_vec());
        return;
    }
    let mut toks = vec!["::".to_string()];
    toks.extend(member.iter().cloned());
    collect_tree(&toks, 0, base.to_vec(), out);
}

fn tokenize(code: &str) -> Vec<String> {
    let c: Vec<char> = code.chars().collect();
    let mut t = Vec::new();
    let mut i = 0;
    while i < c.len() {
        if c[i].is_alphanumeric() || c[i] == '_' {
            let s = i;
            while i < c.len() && (c[i].is_alphanumeric() || c[i] == '_') {
                i += 1;
            }
            t.push(c[s..i].iter().collect());
        } else if c[i] == ':' && c.get(i + 1) == Some(&':') {
            t.push("::".into());
            i += 2;
        } else if !c[i].is_whitespace() {
            t.push(c[i].to_string());
            i += 1;
        } else {
            i += 1;
        }
    }
    t
}

/// The module graph: an edge `a → b` when the code of module `a` names module `b` (or an item
/// of it), neither being the other's ancestor (a parent declaring and re-exporting its children
/// and a child using its parent's items is the module tree itself, not an import between peers).
/// Paths into a module's items resolve to the longest module prefix.
fn module_graph(src: &Path) -> BTreeMap<String, BTreeSet<String>> {
    let mut files = Vec::new();
    rust_files(src, &mut files);
    let modules: BTreeSet<Vec<String>> = files.iter().map(|f| module_of(src, f)).collect();
    let name = |m: &[String]| {
        if m.is_empty() {
            "crate".to_string()
        } else {
            m.join("::")
        }
    };
    let mut graph: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for f in files.iter().filter(|f| !f.ends_with("main.rs")) {
        let here = module_of(src, f);
        graph.entry(name(&here)).or_default();
        let code = code_only(&std::fs::read_to_string(f).unwrap());
        for target in named_paths(&code, &here) {
            let target: Vec<String> = (0..=target.len())
                .rev()
                .map(|n| target[..n].to_vec())
                .find(|p| modules.contains(p))
                .unwrap_or_default();
            if target.starts_with(&here) || here.starts_with(&target) {
                continue;
            }
            graph.entry(name(&here)).or_default().insert(name(&target));
        }
    }
    graph
}

/// A cycle in a graph, if any (depth-first search).
fn find_cycle(g: &BTreeMap<String, BTreeSet<String>>) -> Option<Vec<String>> {
    fn visit(
        n: &str,
        g: &BTreeMap<String, BTreeSet<String>>,
        state: &mut BTreeMap<String, u8>,
        stack: &mut Vec<String>,
    ) -> Option<Vec<String>> {
        state.insert(n.to_string(), 1);
        stack.push(n.to_string());
        for m in g.get(n).into_iter().flatten() {
            match state.get(m.as_str()).copied().unwrap_or(0) {
                1 => {
                    let at = stack.iter().position(|s| s == m).unwrap();
                    let mut cycle = stack[at..].to_vec();
                    cycle.push(m.clone());
                    return Some(cycle);
                }
                0 => {
                    if let Some(c) = visit(m, g, state, stack) {
                        return Some(c);
                    }
                }
                _ => {}
            }
        }
        stack.pop();
        state.insert(n.to_string(), 2);
        None
    }
    let mut state = BTreeMap::new();
    for n in g.keys() {
        if state.get(n.as_str()).copied().unwrap_or(0) == 0 {
            let mut stack = Vec::new();
            if let Some(c) = visit(n, g, &mut state, &mut stack) {
                return Some(c);
            }
        }
    }
    None
}

#[test]
fn no_module_imports_its_way_back_into_itself() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let graph = module_graph(&src);
    // the parser sees the edges it should: the step uses the solver, the CG its configuration
    assert!(graph["step"].contains("solver"), "{graph:?}");
    assert!(
        graph["solver::native_cg"].contains("solver::config"),
        "{graph:?}"
    );
    // the pressure-Schur preconditioner gets its inner solve from the factory: it names the
    // shared vector operations, never a backend
    let schur = &graph["solver::schur"];
    assert!(schur.contains("solver::linalg"), "{schur:?}");
    assert!(!schur.contains("solver::petsc"), "{schur:?}");
    // the configuration is plain data: it imports no module of the crate
    assert!(
        graph["solver::config"].is_empty(),
        "{:?}",
        graph["solver::config"]
    );
    let mut g = graph.clone();
    let mut cycles = Vec::new();
    // report every cycle: drop an edge of each one found and search again
    while let Some(c) = find_cycle(&g) {
        cycles.push(c.join(" → "));
        g.get_mut(&c[0]).unwrap().remove(&c[1]);
    }
    assert!(
        cycles.is_empty(),
        "import cycles:\n  {}",
        cycles.join("\n  ")
    );
}

#[test]
fn the_cycle_finder_finds_a_cycle_and_the_path_parser_reads_groups() {
    let mut g: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    g.entry("a".into()).or_default().insert("b".into());
    g.entry("b".into()).or_default().insert("c".into());
    assert_eq!(find_cycle(&g), None);
    g.entry("c".into()).or_default().insert("a".into());
    assert_eq!(find_cycle(&g).unwrap(), ["a", "b", "c", "a"]);
    let here = vec!["x".to_string(), "y".to_string()];
    let code = code_only(
        "use crate::{p::q, r}; use super::z::w; // crate::comment\nlet s = \"crate::string\";",
    );
    let paths = named_paths(&code, &here);
    let want: Vec<Vec<String>> = [vec!["p", "q"], vec!["r"], vec!["x", "z", "w"]]
        .iter()
        .map(|v| v.iter().map(|s| s.to_string()).collect())
        .collect();
    assert_eq!(paths, want);
}
