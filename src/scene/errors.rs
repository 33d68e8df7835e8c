//! [`SceneError`], and the fixes added to serde's and toml's messages ("did you mean", what a
//! value of the wrong type should look like).

use super::MAX_SCENE_BYTES;

/// Errors in a scene file or in the values it sets.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    /// The file could not be read.
    #[error("{file}: cannot read the scene file: {error}")]
    Io {
        file: String,
        /// Printed in the message, so not a `source` (an error chain would print it twice).
        error: std::io::Error,
    },
    /// TOML syntax, an unknown key or a wrong type (toml's message names line, column and key).
    #[error("{file}: {message}")]
    Parse { file: String, message: String },
    /// A value that parses but makes no physical or geometric sense.
    #[error("{file}: `{key}`: {message}")]
    Invalid {
        file: String,
        key: String,
        message: String,
    },
    /// A `--set key=value` override that cannot be applied.
    #[error("--set {0}")]
    Override(String),
    /// A file above [`MAX_SCENE_BYTES`] (reading stops there: `/dev/zero` never ends).
    #[error("{file}: the scene file is larger than the cap of {} MiB; scene files are TOML text of a few KiB: pass the scene file, not a data file or device", MAX_SCENE_BYTES >> 20)]
    TooLarge { file: String },
    /// Bytes that are not UTF-8 (TOML is UTF-8 text).
    #[error("{file}: not UTF-8 text: invalid byte 0x{byte:02x} at line {line}, column {column}; TOML scene files must be UTF-8: re-save the file as UTF-8 (or pass the scene file, not a binary)")]
    NotUtf8 {
        file: String,
        byte: u8,
        line: usize,
        column: usize,
    },
}

/// Appends "did you mean `k`?" to serde's "unknown field `x`, expected one of `a`, `b`, ..."
/// when one expected key is within edit distance 2 of `x` (or a case-insensitive match).
fn with_suggestion(message: String) -> String {
    let Some(rest) = message.split("unknown field `").nth(1) else {
        return message;
    };
    let Some((unknown, rest)) = rest.split_once('`') else {
        return message;
    };
    let Some(list) = rest
        .split("expected one of ")
        .nth(1)
        .or_else(|| rest.split("expected ").nth(1))
    else {
        return message;
    };
    let candidates = list.split('`').skip(1).step_by(2);
    let best = candidates
        .map(|c| {
            (
                strsim::levenshtein(&unknown.to_lowercase(), &c.to_lowercase()),
                c,
            )
        })
        .min_by_key(|(d, _)| *d);
    match best {
        Some((d, c)) if d <= 2 && d < unknown.len() => {
            format!("{}; did you mean `{c}`?", message.trim_end())
        }
        _ => message,
    }
}

/// Adds the fix to serde/toml messages that state only the problem: a missing key, a value of
/// the wrong type, a duplicate key, and an unknown key without a near match.
pub(super) fn with_hint(message: String) -> String {
    let message = with_suggestion(message);
    let m = message.trim_end();
    let hint = if let Some(rest) = m.split("missing field `").nth(1) {
        let key = rest.split('`').next().unwrap_or("");
        format!("add `{key} = ...` to the table the caret points at (the scene schema and its defaults are documented in src/scene/mod.rs)")
    } else if m.contains("invalid type") {
        let want = m.rsplit("expected ").next().unwrap_or("");
        let want = match want.trim() {
            "f64" | "f32" => "a number, e.g. `1.0`",
            "usize" | "u64" | "u32" | "u16" | "i64" => "a whole number, e.g. `4`",
            "a boolean" => "`true` or `false`",
            "a string" => "a quoted string",
            "a sequence" => "an array, e.g. `[0.0, 1.0]`",
            _ => "",
        };
        if want.is_empty() {
            return message;
        }
        format!("the key on the marked line needs {want}")
    } else if m.contains("duplicate key") {
        "each key may appear once per table; delete one of them".to_string()
    } else if m.contains("unknown field `") && !m.ends_with('?') {
        "delete it or use one of the expected keys".to_string()
    } else {
        return message;
    };
    format!("{m}\nfix: {hint}")
}
