//! The sweep grid: axes from `--vary` and grid files, strategies as an axis.

use crate::commands::bench::Strategy;
use anyhow::{Context, Result};
use std::path::Path;

/// The special axis that selects a solver strategy.
pub const STRATEGY_KEY: &str = "strategy";

/// One varied key and its values, as `--set` value text (strategy values are names).
#[derive(Debug, Clone, PartialEq)]
pub struct Axis {
    pub key: String,
    pub values: Vec<String>,
}

/// The axes of a sweep and an optional end time.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Grid {
    pub axes: Vec<Axis>,
    /// `end_time` for every run (a `--set end_time=...` overrides it).
    pub end_time: Option<f64>,
}

impl Grid {
    /// Number of runs (the product of the axes' lengths).
    pub fn len(&self) -> usize {
        self.axes.iter().map(|a| a.values.len()).product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Adds an axis; a key given twice is an error.
    pub fn push(&mut self, axis: Axis) -> Result<()> {
        anyhow::ensure!(
            !self.axes.iter().any(|a| a.key == axis.key),
            "`{}` is varied twice; give all its values in one --vary {}=v1,v2,...",
            axis.key,
            axis.key
        );
        anyhow::ensure!(
            !axis.values.is_empty(),
            "`{}` is varied over no value",
            axis.key
        );
        self.axes.push(axis);
        Ok(())
    }

    /// Every combination, the last axis varying fastest: `(key, value)` per axis.
    pub fn points(&self) -> Vec<Vec<(String, String)>> {
        let mut out: Vec<Vec<(String, String)>> = vec![vec![]];
        for a in &self.axes {
            out = out
                .into_iter()
                .flat_map(|p| {
                    a.values.iter().map(move |v| {
                        let mut q = p.clone();
                        q.push((a.key.clone(), v.clone()));
                        q
                    })
                })
                .collect();
        }
        out
    }
}

/// Parses `--vary KEY=v1,v2,...` (commas inside `[...]`, `{...}` or quotes do not split).
pub fn parse_vary(spec: &str) -> Result<Axis> {
    let (key, values) = spec.split_once('=').with_context(|| {
        format!("--vary `{spec}`: write KEY=v1,v2,..., e.g. --vary dt=2e-4,1e-4")
    })?;
    let key = key.trim();
    anyhow::ensure!(!key.is_empty(), "--vary `{spec}`: empty key");
    let values: Vec<String> = split_top_level(values)
        .into_iter()
        .map(|v| v.trim().to_string())
        .collect();
    anyhow::ensure!(
        values.iter().all(|v| !v.is_empty()),
        "--vary `{spec}`: an empty value"
    );
    Ok(Axis {
        key: key.into(),
        values,
    })
}

fn split_top_level(s: &str) -> Vec<String> {
    let (mut out, mut cur, mut depth, mut quote) = (vec![], String::new(), 0i32, None);
    for c in s.chars() {
        match (quote, c) {
            (Some(q), c) if c == q => quote = None,
            (Some(_), _) => {}
            (None, '"' | '\'') => quote = Some(c),
            (None, '[' | '{') => depth += 1,
            (None, ']' | '}') => depth -= 1,
            (None, ',') if depth == 0 => {
                out.push(std::mem::take(&mut cur));
                continue;
            }
            _ => {}
        }
        cur.push(c);
    }
    out.push(cur);
    out
}

/// `sweep.toml`: `[vary]` with one array per key (dotted keys address nested scene keys, e.g.
/// `solver.rtol = [1e-6, 1e-8]` or `"phase.gas.density" = [1.0, 10.0]`) and an optional
/// `end_time`.
#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct GridFile {
    vary: toml::Table,
    end_time: Option<f64>,
}

/// Reads a grid file.
pub fn load_grid(path: &Path) -> Result<Grid> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    parse_grid(&text).with_context(|| format!("in the sweep grid {}", path.display()))
}

/// Parses grid text (see [`load_grid`]).
pub fn parse_grid(text: &str) -> Result<Grid> {
    let file: GridFile = toml::from_str(text)?;
    let mut grid = Grid {
        axes: vec![],
        end_time: file.end_time,
    };
    flatten(&file.vary, "", &mut grid)?;
    anyhow::ensure!(!grid.axes.is_empty(), "[vary] holds no key");
    Ok(grid)
}

fn flatten(table: &toml::Table, prefix: &str, grid: &mut Grid) -> Result<()> {
    for (k, v) in table {
        let key = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        match v {
            toml::Value::Table(t) => flatten(t, &key, grid)?,
            toml::Value::Array(items) => {
                let values = items
                    .iter()
                    .map(|item| match item {
                        toml::Value::String(s) if key == STRATEGY_KEY => s.clone(),
                        other => other.to_string(),
                    })
                    .collect();
                grid.push(Axis { key, values })?;
            }
            other => anyhow::bail!(
                "[vary] {key} = {other}: give a list of values, e.g. {key} = [{other}]"
            ),
        }
    }
    Ok(())
}

/// A `strategy` value: a name of [`Strategy::defaults`] or `NAME=PETSC OPTIONS`.
pub fn strategy(value: &str) -> Result<Strategy> {
    if let Some(s) = Strategy::defaults().into_iter().find(|s| s.name == value) {
        return Ok(s);
    }
    anyhow::ensure!(
        value.contains('='),
        "unknown strategy `{value}`: use one of {} or NAME=PETSC OPTIONS",
        Strategy::defaults()
            .iter()
            .map(|s| s.name.as_str())
            .collect::<Vec<_>>()
            .join(", ")
    );
    Strategy::parse(value)
}
