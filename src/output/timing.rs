//! A hierarchical timing tree: durations added under `/`-separated paths such as
//! `"step/assembly/viscosity"`, reported as an indented tree.
//!
//! ```
//! use mphflow::output::{Stopwatch, Timings};
//! let mut t = Timings::new();
//! let sw = Stopwatch::start();
//! // ... work ...
//! t.add("step/solve", sw.elapsed());
//! assert_eq!(t.calls("step/solve"), 1);
//! ```

use std::collections::HashMap;
use std::fmt::Write as _;
use std::io;
use std::path::Path;
use std::time::{Duration, Instant};

/// Measures one interval; pass [`Stopwatch::elapsed`] to [`Timings::add`].
#[derive(Clone, Copy, Debug)]
pub struct Stopwatch(Instant);

impl Stopwatch {
    /// Starts now.
    pub fn start() -> Self {
        Stopwatch(Instant::now())
    }

    /// Time since start.
    pub fn elapsed(&self) -> Duration {
        self.0.elapsed()
    }

    /// Time since start (or the last lap), restarting the stopwatch.
    pub fn lap(&mut self) -> Duration {
        let now = Instant::now();
        let d = now - self.0;
        self.0 = now;
        d
    }
}

#[derive(Clone, Debug)]
struct Node {
    name: String,
    total: Duration,
    calls: u64,
    children: Vec<usize>,
}

/// Total time and call count per path, kept in first-insertion order.
#[derive(Clone, Debug, Default)]
pub struct Timings {
    nodes: Vec<Node>,
    roots: Vec<usize>,
    /// Path as given (and its normalised form) to node index.
    index: HashMap<String, usize>,
}

impl Timings {
    /// An empty tree.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds one call of `dur` to `path`. Parents missing so far are created with no time of
    /// their own. Empty segments are ignored (`"a//b"` is `"a/b"`); an empty path is ignored.
    pub fn add(&mut self, path: &str, dur: Duration) {
        let i = match self.index.get(path) {
            Some(&i) => i,
            None => match self.insert(path) {
                Some(i) => i,
                None => return,
            },
        };
        let node = &mut self.nodes[i];
        node.total += dur;
        node.calls += 1;
    }

    /// Runs `f`, adds its duration to `path` and returns its result.
    pub fn time<R>(&mut self, path: &str, f: impl FnOnce() -> R) -> R {
        let sw = Stopwatch::start();
        let r = f();
        self.add(path, sw.elapsed());
        r
    }

    /// Total time added to `path` (zero if unknown).
    pub fn total(&self, path: &str) -> Duration {
        self.find(path)
            .map_or(Duration::ZERO, |i| self.nodes[i].total)
    }

    /// Number of calls added to `path` (zero if unknown).
    pub fn calls(&self, path: &str) -> u64 {
        self.find(path).map_or(0, |i| self.nodes[i].calls)
    }

    /// True when nothing has been added.
    pub fn is_empty(&self) -> bool {
        self.nodes.is_empty()
    }

    fn find(&self, path: &str) -> Option<usize> {
        self.index
            .get(path)
            .or_else(|| self.index.get(&normalise(path)))
            .copied()
    }

    /// Creates the node for `path` and any missing parents; `None` for an empty path.
    fn insert(&mut self, path: &str) -> Option<usize> {
        let mut key = String::with_capacity(path.len());
        let mut parent: Option<usize> = None;
        for seg in path.split('/').filter(|s| !s.is_empty()) {
            if !key.is_empty() {
                key.push('/');
            }
            key.push_str(seg);
            let i = match self.index.get(&key) {
                Some(&i) => i,
                None => {
                    let i = self.nodes.len();
                    self.nodes.push(Node {
                        name: seg.to_string(),
                        total: Duration::ZERO,
                        calls: 0,
                        children: Vec::new(),
                    });
                    match parent {
                        Some(p) => self.nodes[p].children.push(i),
                        None => self.roots.push(i),
                    }
                    self.index.insert(key.clone(), i);
                    i
                }
            };
            parent = Some(i);
        }
        let i = parent?;
        if key != path {
            self.index.insert(path.to_string(), i);
        }
        Some(i)
    }

    /// The tree, one line per path: total seconds, share of the parent's total, and calls.
    /// Top-level shares are of the sum of all top-level totals; `-` marks a share of zero time.
    pub fn report(&self) -> String {
        let mut rows = Vec::with_capacity(self.nodes.len());
        let root_sum: Duration = self.roots.iter().map(|&i| self.nodes[i].total).sum();
        let mut stack: Vec<(usize, usize, Duration)> =
            self.roots.iter().rev().map(|&i| (i, 0, root_sum)).collect();
        while let Some((i, depth, parent_total)) = stack.pop() {
            rows.push((i, depth, parent_total));
            let node = &self.nodes[i];
            stack.extend(
                node.children
                    .iter()
                    .rev()
                    .map(|&c| (c, depth + 1, node.total)),
            );
        }
        let width = rows
            .iter()
            .map(|&(i, d, _)| 2 * d + self.nodes[i].name.chars().count())
            .max()
            .unwrap_or(0)
            + 2;
        let mut out = String::new();
        for (i, depth, parent_total) in rows {
            let node = &self.nodes[i];
            let label = format!("{:indent$}{}", "", node.name, indent = 2 * depth);
            let share = if parent_total.is_zero() {
                "    -".to_string()
            } else {
                format!(
                    "{:5.1}",
                    100.0 * node.total.as_secs_f64() / parent_total.as_secs_f64()
                )
            };
            let unit = if node.calls == 1 { "call" } else { "calls" };
            let _ = writeln!(
                out,
                "{label:<width$}{:>10.3} s  {share} %  {:>7} {unit}",
                node.total.as_secs_f64(),
                node.calls,
            );
        }
        out
    }

    /// Writes [`Timings::report`] to `path` (atomically).
    pub fn write(&self, path: &Path) -> io::Result<()> {
        let text = self.report();
        super::write_atomic(path, |w| io::Write::write_all(w, text.as_bytes()))
    }
}

fn normalise(path: &str) -> String {
    path.split('/')
        .filter(|s| !s.is_empty())
        .collect::<Vec<_>>()
        .join("/")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalises_paths() {
        let mut t = Timings::new();
        t.add("/a//b/", Duration::from_millis(2));
        t.add("a/b", Duration::from_millis(3));
        t.add("", Duration::from_millis(3));
        assert_eq!(t.total("a/b"), Duration::from_millis(5));
        assert_eq!(t.calls("/a//b/"), 2);
        assert_eq!(t.calls("a"), 0);
        assert_eq!(t.nodes.len(), 2);
    }

    #[test]
    fn lap_restarts() {
        let mut sw = Stopwatch::start();
        std::thread::sleep(Duration::from_millis(5));
        let first = sw.lap();
        assert!(first >= Duration::from_millis(5));
        assert!(sw.elapsed() < first + Duration::from_secs(1));
    }
}
