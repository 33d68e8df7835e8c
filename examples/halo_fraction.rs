//! The ghost share a multi-rank run will carry (issue 17, `docs/scaling.md`): for each scene
//! and rank count, the shipped scene's particles are split by `parallel::partition`'s cell
//! bisection (cell = R_max), and each rank's ghosts within R_max and within 2 R_max are counted.
//! The two halos are the two choices: exchange the derived quantities (ε, nᵃ, G) after
//! the density stage and keep an R_max halo, or carry 2 R_max and compute them locally.
//! Prints a Markdown table.
//!
//! `cargo run --release --example halo_fraction -- SCENE.toml [--set KEY=VALUE].. RANKS..`

use mphflow::parallel::partition::{CellBisection, Partitioner};
use mphflow::scene::fill::fill;
use mphflow::scene::Scene;
use mphflow::step::box_geometry;
use std::path::Path;

fn table<const D: usize>(scene: &Scene, ranks: &[usize]) {
    let p = fill::<D>(scene);
    let g = box_geometry::<D>(scene);
    let r_max = scene.r_max();
    let part = CellBisection { cell: r_max };
    println!(
        "{}D, {} particles ({} fluid), R_max = {:.2} l",
        D,
        p.len(),
        p.n_fluid,
        r_max / scene.spacing
    );
    println!();
    println!("| ranks | particles per rank (min–max) | ghosts per rank, R_max | share | ghosts per rank, 2 R_max | share |");
    println!("|---|---|---|---|---|---|");
    for &n in ranks {
        let d = part.partition(&g, &p.x, n);
        let counts = d.counts(&p.x);
        let (lo, hi) = (counts.iter().min().unwrap(), counts.iter().max().unwrap());
        let mean = p.len() as f64 / n as f64;
        let ghosts = |reach: f64| {
            (0..n)
                .map(|r| d.ghosts(r, &p.x, reach).len())
                .sum::<usize>() as f64
                / n as f64
        };
        let (g1, g2) = (ghosts(r_max), ghosts(2.0 * r_max));
        println!(
            "| {n} | {mean:.0} ({lo}–{hi}) | {g1:.0} | {:.1} % | {g2:.0} | {:.1} % |",
            100.0 * g1 / mean,
            100.0 * g2 / mean
        );
    }
    println!();
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    anyhow::ensure!(
        !args.is_empty(),
        "usage: halo_fraction SCENE.toml [--set KEY=VALUE].. RANKS.."
    );
    let (mut sets, mut ranks) = (vec![], vec![]);
    let mut rest = args[1..].iter();
    while let Some(a) = rest.next() {
        if a == "--set" {
            sets.push(rest.next().cloned().unwrap_or_default());
        } else {
            ranks.push(a.parse::<usize>()?);
        }
    }
    if ranks.is_empty() {
        ranks = vec![2, 4, 8];
    }
    let scene = Scene::load(Path::new(&args[0]), &sets)?;
    match scene.dim {
        2 => table::<2>(&scene, &ranks),
        _ => table::<3>(&scene, &ranks),
    }
    Ok(())
}
