//! Fuzzing the scene loader: random scene texts never panic `Scene::from_toml_str` (parse,
//! `--set` overrides, validation) nor, for scenes it accepts, `mphflow check`'s report
//! (`check::check`: the lattice fill, kernels, CFL and stability rules) and the resolved-scene
//! serialisation; they only give `Ok` or an error that names the file.
//!
//! Inputs: mutations of every shipped scene (`cases/`, `cases/validation/`) — keys dropped,
//! renamed, added or duplicated, values replaced by other types or by numbers including 0,
//! negative, tiny, huge, NaN and ±inf, numbers scaled by 0, -1, 1e-6 ... 1e300, lines deleted,
//! duplicated or swapped, the text truncated — random `--set` overrides, and random token soup.
//! `check` runs only on scenes of at most 200,000 estimated particles, to keep cases short; the
//! loader itself refuses more than `max_particles` (default 10 million) before allocating.
//!
//! `scene_loader_never_panics` runs 256 cases in the suite. The long run is
//! `FUZZ_SECONDS=600 cargo test --release --test scene_fuzz -- --ignored --nocapture`
//! (it prints the cases run).
//!
//! Record, 2026-12-14 (commit after b09fe3a): before the fixes, a one-row `velocity_gradient`
//! in 2D panicked in the lattice fill (index out of bounds; found by hand while writing
//! `tests/bad_input.rs`), and a NaN or negative `output.interval` passed validation. With the
//! `velocity_gradient` check switched off again, this fuzz finds that panic in its first 1000
//! cases (under a second). With the fixes, the long run (`FUZZ_SECONDS=660`, release build,
//! 2-core VM shared with other jobs) ran 767,000 cases in 660 s — 64,432 scenes accepted,
//! 64,424 of them also through `check` — and found no panic.

use mphflow::scene::Scene;
use proptest::prelude::*;
use proptest::test_runner::{Config, TestCaseError, TestRunner};
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};

/// Accepted scenes, and those of them that also went through `check`.
static ACCEPTED: AtomicU64 = AtomicU64::new(0);
static CHECKED: AtomicU64 = AtomicU64::new(0);

/// Every shipped scene's text.
fn shipped_scenes() -> Vec<String> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("cases");
    let mut texts = vec![];
    for dir in [root.clone(), root.join("validation")] {
        let mut files: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|x| x == "toml"))
            .collect();
        files.sort();
        texts.extend(files.iter().map(|f| std::fs::read_to_string(f).unwrap()));
    }
    assert!(texts.len() >= 7, "shipped scenes not found");
    texts
}

/// Keys of the schema (and near misses), for added keys, renames, overrides and token soup.
const KEYS: &[&str] = &[
    "dim",
    "spacing",
    "dt",
    "end_time",
    "gravity",
    "kernel",
    "attraction",
    "pressure",
    "viscosity",
    "domain",
    "min",
    "max",
    "periodic",
    "phase",
    "wall",
    "region",
    "name",
    "density",
    "shear_viscosity",
    "bulk_modulus",
    "bulk_viscosity",
    "surface_tension",
    "body_force",
    "geometry",
    "shape",
    "center",
    "radius",
    "axis",
    "start",
    "end",
    "open",
    "layers",
    "velocity",
    "angular_velocity",
    "velocity_gradient",
    "interaction",
    "output",
    "interval",
    "fields",
    "solver",
    "backend",
    "rtol",
    "max_iterations",
    "preconditioner",
    "petsc",
    "options",
    "pc_lag",
    "max_particles",
    "liquid",
    "gas",
    "tank",
    "box",
    "circle",
    "sphere",
    "cylinder",
    "spacin",
    "Dt",
    "",
];

/// A random TOML value: numbers of every kind (0, negative, tiny, huge, NaN, ±inf), integers,
/// strings, booleans, arrays and tables.
fn value() -> impl Strategy<Value = toml::Value> {
    let number = prop_oneof![
        Just(0.0),
        Just(-0.0),
        Just(-1.0),
        Just(1.0),
        Just(0.5),
        Just(1e-300),
        Just(1e300),
        Just(-1e300),
        Just(f64::NAN),
        Just(f64::INFINITY),
        Just(f64::NEG_INFINITY),
        Just(f64::MAX),
        Just(f64::MIN_POSITIVE),
        -10.0..10.0f64,
        any::<f64>(),
    ];
    let leaf = prop_oneof![
        4 => number.prop_map(toml::Value::Float),
        2 => prop_oneof![
            Just(0i64),
            Just(-1),
            Just(1),
            Just(2),
            Just(3),
            Just(4),
            Just(i64::MAX),
            Just(i64::MIN),
            any::<i64>()
        ]
        .prop_map(toml::Value::Integer),
        1 => any::<bool>().prop_map(toml::Value::Boolean),
        2 => prop_oneof![
            Just("".to_string()),
            Just("liquid".to_string()),
            Just("gas".to_string()),
            Just("box".to_string()),
            Just("tank".to_string()),
            Just("petsc".to_string()),
            Just("native".to_string()),
            Just("+y".to_string()),
            "[a-z_+-]{0,8}",
        ]
        .prop_map(toml::Value::String),
    ];
    leaf.prop_recursive(2, 12, 4, |inner| {
        prop_oneof![
            prop::collection::vec(inner.clone(), 0..4).prop_map(toml::Value::Array),
            prop::collection::btree_map(prop::sample::select(KEYS), inner, 0..3).prop_map(|m| {
                toml::Value::Table(m.into_iter().map(|(k, v)| (k.to_string(), v)).collect())
            }),
        ]
    })
}

/// A step from a value to a child: a table key or an array index.
#[derive(Clone, Debug)]
enum Seg {
    Key(String),
    Index(usize),
}

/// Every path in `v` (to tables, arrays and leaves alike).
fn paths(v: &toml::Value, prefix: &mut Vec<Seg>, out: &mut Vec<Vec<Seg>>) {
    match v {
        toml::Value::Table(t) => {
            for (k, c) in t {
                prefix.push(Seg::Key(k.clone()));
                out.push(prefix.clone());
                paths(c, prefix, out);
                prefix.pop();
            }
        }
        toml::Value::Array(a) => {
            for (i, c) in a.iter().enumerate() {
                prefix.push(Seg::Index(i));
                out.push(prefix.clone());
                paths(c, prefix, out);
                prefix.pop();
            }
        }
        _ => {}
    }
}

/// The parent container of `path` and the last step.
fn parent<'a>(root: &'a mut toml::Value, path: &[Seg]) -> Option<(&'a mut toml::Value, Seg)> {
    let (last, init) = path.split_last()?;
    let mut cur = root;
    for s in init {
        cur = match (s, cur) {
            (Seg::Key(k), toml::Value::Table(t)) => t.get_mut(k)?,
            (Seg::Index(i), toml::Value::Array(a)) => a.get_mut(*i)?,
            _ => return None,
        };
    }
    Some((cur, last.clone()))
}

/// One structural mutation: `(kind, which path, which key, a value, a factor)`.
type Mutation = (u8, usize, usize, toml::Value, f64);

fn mutation() -> impl Strategy<Value = Mutation> {
    (
        0u8..7,
        any::<usize>(),
        any::<usize>(),
        value(),
        prop::sample::select(vec![0.0, -1.0, 1e-6, 1e-3, 0.5, 2.0, 1e3, 1e6, 1e300]),
    )
}

fn apply(root: &mut toml::Value, (kind, which, key, new, factor): Mutation) {
    let mut all = vec![];
    paths(root, &mut vec![], &mut all);
    if all.is_empty() {
        return;
    }
    let path = &all[which % all.len()];
    let Some((container, last)) = parent(root, path) else {
        return;
    };
    let new_key = KEYS[key % KEYS.len()].to_string();
    match (kind, container, last) {
        // drop the key or element
        (0, toml::Value::Table(t), Seg::Key(k)) => {
            t.remove(&k);
        }
        (0, toml::Value::Array(a), Seg::Index(i)) => {
            a.remove(i);
        }
        // replace the value (often by another type)
        (1, toml::Value::Table(t), Seg::Key(k)) => {
            t.insert(k, new);
        }
        (1, toml::Value::Array(a), Seg::Index(i)) => a[i] = new,
        // rename the key to a schema key or a near miss
        (2, toml::Value::Table(t), Seg::Key(k)) => {
            if let Some(v) = t.remove(&k) {
                let renamed = if key % 3 == 0 {
                    format!("{k}{}", &new_key[..new_key.len().min(1)])
                } else {
                    new_key
                };
                t.insert(renamed, v);
            }
        }
        // duplicate an element (two phases of the same name, an extra region, ...)
        (3, toml::Value::Array(a), Seg::Index(i)) => {
            let copy = a[i].clone();
            a.push(copy);
        }
        // add a key next to this one
        (3 | 4, toml::Value::Table(t), _) => {
            t.insert(new_key, new);
        }
        // scale a number
        (5, toml::Value::Table(t), Seg::Key(k)) => scale(t.get_mut(&k), factor),
        (5, toml::Value::Array(a), Seg::Index(i)) => scale(a.get_mut(i), factor),
        // swap in a copy of another value of the scene
        (6, toml::Value::Table(t), Seg::Key(k)) => {
            let donor = t.values().nth(key % t.len().max(1)).cloned();
            if let Some(d) = donor {
                t.insert(k, d);
            }
        }
        _ => {}
    }
}

fn scale(v: Option<&mut toml::Value>, factor: f64) {
    match v {
        Some(toml::Value::Float(x)) => *x *= factor,
        Some(toml::Value::Integer(n)) => *n = (*n as f64 * factor) as i64,
        Some(toml::Value::Array(a)) => a.iter_mut().for_each(|x| scale(Some(x), factor)),
        _ => {}
    }
}

/// A line-level mutation of the text: `(kind, which line, other line)`.
fn mutate_lines(text: &str, (kind, a, b): (u8, usize, usize)) -> String {
    let mut lines: Vec<&str> = text.lines().collect();
    if lines.is_empty() {
        return text.to_string();
    }
    let (i, j) = (a % lines.len(), b % lines.len());
    match kind {
        0 => {
            lines.remove(i);
        }
        1 => lines.insert(j, lines[i]),
        2 => lines.swap(i, j),
        3 => return text.chars().take(a % (text.len() + 1)).collect(),
        _ => {}
    }
    lines.join("\n")
}

/// Random `--set` overrides: a key path of schema keys, names or indices, and a value.
fn override_spec() -> impl Strategy<Value = String> {
    let part = prop_oneof![
        4 => prop::sample::select(KEYS).prop_map(str::to_string),
        1 => (0usize..3).prop_map(|i| i.to_string()),
    ];
    let raw = prop_oneof![
        Just("nan".to_string()),
        Just("-inf".to_string()),
        Just("0".to_string()),
        Just("-1".to_string()),
        Just("1e-9".to_string()),
        Just("1e300".to_string()),
        Just("\"gas\"".to_string()),
        Just("[0.0, 1.0]".to_string()),
        Just("{}".to_string()),
        Just("".to_string()),
        "[ -~]{0,12}",
    ];
    (prop::collection::vec(part, 1..4), raw, any::<bool>())
        .prop_map(|(p, r, eq)| format!("{}{}{r}", p.join("."), if eq { "=" } else { "" }))
}

/// Random token soup over the schema's words and TOML punctuation.
fn soup() -> impl Strategy<Value = String> {
    let token = prop_oneof![
        3 => prop::sample::select(KEYS).prop_map(str::to_string),
        3 => prop::sample::select(vec![
            "=", "=", "[", "]", "[[", "]]", "{", "}", ",", ".", "\n", "\n", "\"", "#",
            "[domain]", "[[phase]]", "[[wall]]", "[[region]]", "[kernel]", "[output]",
            "[solver]", "[solver.petsc]", "[interaction.liquid]", "nan", "inf", "-inf",
            "true", "false", "0", "-1", "2", "3", "1e-9", "1e300", "0.1", "\"liquid\"",
            "\"box\"", "\"tank\"", "[0.0, 0.0]", "[1.0, 1.0]", "[0.0, 0.0, 0.0]",
            "{ shape = \"box\", min = [0.0, 0.0], max = [1.0, 1.0] }",
        ])
        .prop_map(str::to_string),
        1 => "[ -~]{1,4}",
    ];
    prop::collection::vec(token, 0..80).prop_map(|t| t.join(" "))
}

/// Mutated shipped scenes, token soup, and either with random overrides.
fn scene_input(scenes: Vec<String>) -> impl Strategy<Value = (String, Vec<String>)> {
    let n = scenes.len();
    let mutated = (
        0..n,
        prop::collection::vec(mutation(), 0..6),
        prop::collection::vec((0u8..5, any::<usize>(), any::<usize>()), 0..3),
    )
        .prop_map(move |(i, muts, lines)| {
            let text = &scenes[i];
            let mut v = toml::Value::Table(toml::from_str(text).expect("shipped scene parses"));
            for m in muts {
                apply(&mut v, m);
            }
            let mut out = toml::to_string(&v).unwrap_or_else(|_| text.clone());
            for l in lines {
                out = mutate_lines(&out, l);
            }
            out
        });
    let text = prop_oneof![8 => mutated, 2 => soup()];
    let overrides = prop_oneof![
        4 => Just(vec![]),
        1 => prop::collection::vec(override_spec(), 1..3),
    ];
    (text, overrides)
}

/// The `mphflow check` path, without running: load + validate, then the report and the
/// resolved scene for accepted scenes of modest size.
fn load_and_check(text: &str, overrides: &[String]) -> Result<(), TestCaseError> {
    match Scene::from_toml_str(text, "fuzz.toml", overrides) {
        Ok(scene) => {
            ACCEPTED.fetch_add(1, Ordering::Relaxed);
            if scene.estimated_particles() <= 200_000.0 {
                CHECKED.fetch_add(1, Ordering::Relaxed);
                let report = mphflow::commands::check::check(&scene);
                prop_assert!(!report.text.is_empty());
            }
            let resolved = scene.to_toml();
            prop_assert!(
                Scene::from_toml_str(&resolved, "resolved.toml", &[]).is_ok(),
                "the resolved scene does not load again:\n{resolved}"
            );
        }
        Err(e) => {
            let m = e.to_string();
            prop_assert!(
                m.contains("fuzz.toml") || m.starts_with("--set"),
                "the error names neither the file nor the override: {m}"
            );
        }
    }
    Ok(())
}

proptest! {
    #![proptest_config(Config { cases: 256, failure_persistence: None, ..Config::default() })]

    #[test]
    fn scene_loader_never_panics((text, overrides) in scene_input(shipped_scenes())) {
        load_and_check(&text, &overrides)?;
    }
}

/// The long run: as many cases as fit in `FUZZ_SECONDS` (default 600) seconds.
#[test]
#[ignore = "long fuzz run: FUZZ_SECONDS=600 cargo test --release --test scene_fuzz -- --ignored --nocapture"]
fn scene_loader_never_panics_long() {
    let seconds: u64 = std::env::var("FUZZ_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(600);
    let strategy = scene_input(shipped_scenes());
    let start = std::time::Instant::now();
    let mut cases = 0u64;
    let mut batch = 0u32;
    while start.elapsed().as_secs() < seconds {
        let mut runner = TestRunner::new(Config {
            cases: 1000,
            failure_persistence: None,
            rng_seed: proptest::test_runner::RngSeed::Fixed(u64::from(batch) + 1),
            ..Config::default()
        });
        batch += 1;
        let result = runner.run(&strategy, |(text, overrides)| {
            load_and_check(&text, &overrides)
        });
        if let Err(e) = result {
            panic!("after {cases} cases: {e}");
        }
        cases += 1000;
        eprintln!(
            "scene fuzz: {cases} cases ({} accepted, {} checked), {:.0} s, no panic",
            ACCEPTED.load(Ordering::Relaxed),
            CHECKED.load(Ordering::Relaxed),
            start.elapsed().as_secs_f64()
        );
    }
    eprintln!(
        "scene fuzz: done, {cases} cases ({} accepted, {} checked) in {:.0} s, no panic",
        ACCEPTED.load(Ordering::Relaxed),
        CHECKED.load(Ordering::Relaxed),
        start.elapsed().as_secs_f64()
    );
}
