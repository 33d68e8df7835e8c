//! `--set KEY=VALUE` overrides: the dotted key into the scene's TOML table (array elements by
//! name or index), the value parsed as TOML, and which command-line option set a key.

use super::SceneError;

/// Options of `mphflow run` that set a scene key through an override.
const KEY_OPTIONS: [(&str, &str); 5] = [
    ("end_time", "--end-time"),
    ("output.checkpoint_every", "--checkpoint-every"),
    ("solver.backend", "--solver"),
    ("solver.formulation", "--formulation"),
    ("solver.petsc.pc_lag", "--pc-lag"),
];

/// The last override that sets `key`, as `` `--set key=value` `` (and the option that sets the
/// key, if one does), for messages.
pub(super) fn override_origin(overrides: &[String], key: &str) -> Option<String> {
    let spec = overrides
        .iter()
        .rev()
        .find(|o| o.split_once('=').is_some_and(|(k, _)| k.trim() == key))?;
    Some(match KEY_OPTIONS.iter().find(|(k, _)| *k == key) {
        Some((_, option)) => format!("`--set {spec}` (or {option})"),
        None => format!("`--set {spec}`"),
    })
}

/// The TOML value of an override's `raw` text. A bare word that is not TOML is a string
/// (`solver.backend=petsc`), a float Rust reads is a float (`NaN`, as `--end-time nan` writes
/// it); text that starts like an array, table or string must parse, and the error points into it.
fn override_value(spec: &str, raw: &str) -> Result<toml::Value, SceneError> {
    const PREFIX: &str = "v = ";
    let e = match toml::from_str::<toml::Table>(&format!("{PREFIX}{raw}")) {
        Ok(mut t) if t.len() == 1 => {
            if let Some(v) = t.remove("v") {
                return Ok(v);
            }
            return Ok(toml::Value::String(raw.to_string()));
        }
        Ok(_) => return Ok(toml::Value::String(raw.to_string())),
        Err(e) => e,
    };
    if let Ok(x) = raw.parse::<f64>() {
        return Ok(toml::Value::Float(x));
    }
    if !raw.starts_with(['[', '{', '"', '\'']) {
        return Ok(toml::Value::String(raw.to_string()));
    }
    let at = e
        .span()
        .map_or(0, |s| s.start.saturating_sub(PREFIX.len()))
        .min(raw.len());
    let column = raw.get(..at).map_or(at, |s| s.chars().count()) + 1;
    Err(SceneError::Override(format!(
        "`{spec}`: the value is not valid TOML at column {column}: {}\n  {raw}\n  {}^\nfix: write one complete TOML value, e.g. `gravity=[0.0, -9.8]` or `phase.0.name=\"oil\"`",
        e.message().replace('\n', ", "),
        " ".repeat(column - 1)
    )))
}

/// `0, 1 and 2 ("liquid", "gas", "oil")`: the indices of an array of tables and its names.
fn element_list(items: &[toml::Value]) -> String {
    let mut indices: Vec<String> = (0..items.len()).map(|i| i.to_string()).collect();
    let last = indices.pop().unwrap_or_default();
    let indices = match indices.len() {
        0 => last,
        _ => format!("{} and {last}", indices.join(", ")),
    };
    let names: Vec<String> = items
        .iter()
        .filter_map(|v| v.get("name").and_then(toml::Value::as_str))
        .map(|n| format!("{n:?}"))
        .collect();
    if names.is_empty() {
        indices
    } else {
        format!("{indices} ({})", names.join(", "))
    }
}

/// Applies `a.b.c=value` to a TOML table; `value` is parsed by [`override_value`].
///
/// A key part after an array of tables (`[[phase]]`, `[[wall]]`, `[[region]]`) picks one
/// element, by its `name` or by its 0-based index: `phase.gas.density=1.0`, `region.1.phase=gas`.
pub(super) fn apply_override(table: &mut toml::Table, spec: &str) -> Result<(), SceneError> {
    let (key, raw) = spec.split_once('=').ok_or_else(|| {
        SceneError::Override(format!("`{spec}`: write key=value, e.g. --set dt=5e-5"))
    })?;
    let key = key.trim();
    let raw = raw.trim();
    let value = override_value(spec, raw)?;
    let parts: Vec<&str> = key.split('.').collect();
    let mut cur = table;
    let mut n = 0;
    while n < parts.len() {
        let part = parts[n];
        if n + 1 == parts.len() {
            cur.insert(part.to_string(), value);
            return Ok(());
        }
        let entry = cur
            .entry(part.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        cur = match entry {
            toml::Value::Table(t) => t,
            toml::Value::Array(items) if n + 2 < parts.len() => {
                n += 1;
                let listed = match items.len() {
                    0 => format!("`{part}` has no elements"),
                    1 => format!("`{part}` has element {}", element_list(items)),
                    _ => format!("`{part}` has elements {}", element_list(items)),
                };
                let selector = parts[n];
                array_element(items, selector).ok_or_else(|| {
                    SceneError::Override(format!(
                        "`{spec}`: `{part}` has no element named `{selector}`; {listed}: give one of those names or a 0-based index"
                    ))
                })?
            }
            _ => {
                return Err(SceneError::Override(format!(
                    "`{spec}`: `{part}` is not a table"
                )))
            }
        };
        n += 1;
    }
    Err(SceneError::Override(format!("`{spec}`: empty key")))
}

/// The table in an array of tables whose `name` is `selector`, else the one at index `selector`.
fn array_element<'a>(items: &'a mut [toml::Value], selector: &str) -> Option<&'a mut toml::Table> {
    let by_name = items.iter().position(|v| {
        v.get("name")
            .and_then(toml::Value::as_str)
            .is_some_and(|name| name == selector)
    });
    let index = by_name.or_else(|| selector.parse::<usize>().ok())?;
    items.get_mut(index)?.as_table_mut()
}
