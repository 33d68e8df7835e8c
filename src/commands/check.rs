//! `mphflow check`: what a scene will do, before running it.

use crate::particles::kernel::Kernels;
use crate::scene::fill::volume_sites;
use crate::scene::{Scene, Shape};
use crate::step::scene_kernels;
use anyhow::Result;
use std::fmt::Write;
use std::path::PathBuf;

/// Arguments of `mphflow check`.
#[derive(clap::Args, Debug)]
pub struct CheckArgs {
    /// Scene file (TOML).
    scene: PathBuf,
    /// Override a scene key, e.g. `--set dt=5e-5` or `--set solver.rtol=1e-8`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Treat every warning (thin walls, CFL, kappa*dt > 2*lambda, ...) as an error.
    #[arg(long)]
    strict: bool,
}

/// Prints the report; with `--strict`, its warnings are an error.
pub fn execute(a: CheckArgs, petsc_options: &[String]) -> Result<()> {
    super::no_petsc_options("check", petsc_options)?;
    let s = super::load(&a.scene, &a.set)?;
    let report = check(&s);
    print!("{}", report.text);
    if a.strict {
        super::refuse_warnings(&a.scene, &report.warnings)?;
    }
    Ok(())
}

/// Result of checking a scene: a printable report and the warnings in it.
#[derive(Debug, Clone)]
pub struct CheckReport {
    /// Human-readable report.
    pub text: String,
    /// Warnings (also in `text`).
    pub warnings: Vec<String>,
}

/// `check` fills scenes whose bounding-box bound ([`Scene::estimated_particles`]) is at most
/// this (the fill takes about 1 s per million particles); larger ones get estimated counts.
pub const FILL_LIMIT: f64 = crate::scene::DEFAULT_MAX_PARTICLES as f64;

fn count_types<const D: usize>(scene: &Scene) -> (Vec<f64>, f64) {
    let p = crate::scene::fill::fill::<D>(scene);
    let mut c = vec![0.0; scene.phases.len() + scene.walls.len()];
    for t in &p.type_id {
        c[*t as usize] += 1.0;
    }
    (c, p.n_fluid as f64)
}

/// Particles per type from the shapes' volumes, overlaps counted twice (no fill).
fn estimate_types(scene: &Scene) -> (Vec<f64>, f64) {
    let mut c = vec![0.0; scene.phases.len() + scene.walls.len()];
    for r in &scene.regions {
        if let Some(i) = scene.phases.iter().position(|p| p.name == r.phase) {
            c[i] += volume_sites(scene, &r.geometry, 0.0);
        }
    }
    for (i, w) in scene.walls.iter().enumerate() {
        c[scene.phases.len() + i] +=
            volume_sites(scene, &w.geometry, w.layers as f64 * scene.spacing);
    }
    let n_fluid = c[..scene.phases.len()].iter().sum();
    (c, n_fluid)
}

/// Bytes of particle arrays, neighbour entries, matrix blocks and solver vectors for `n_all`
/// particles (`n_fluid` fluid) with `nb` lattice neighbours each.
pub fn memory_bytes(d: usize, n_all: f64, n_fluid: f64, nb: f64) -> f64 {
    let entry = 16.0 + 8.0 * d as f64;
    n_all * (12.0 * 8.0 * d as f64 + nb * entry)
        + n_fluid * (nb + 1.0) * (4.0 + 8.0 * (d * d) as f64)
        + 8.0 * n_fluid * d as f64 * 8.0
}

/// This machine's memory in bytes (`MemTotal` of /proc/meminfo; `None` elsewhere).
fn machine_memory() -> Option<f64> {
    let info = std::fs::read_to_string("/proc/meminfo").ok()?;
    let kib: f64 = info
        .lines()
        .find_map(|l| l.strip_prefix("MemTotal:"))?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()?;
    Some(kib * 1024.0)
}

/// Checks a validated scene: particle counts, active effects, memory, CFL and stability rules.
pub fn check(scene: &Scene) -> CheckReport {
    let k: Kernels = scene_kernels(scene);
    let bound = scene.estimated_particles();
    let filled = bound <= FILL_LIMIT;
    let (counts, n_fluid) = match (filled, scene.dim) {
        (false, _) => estimate_types(scene),
        (true, 2) => count_types::<2>(scene),
        (true, _) => count_types::<3>(scene),
    };
    let n_all: f64 = counts.iter().sum();
    let mut t = String::new();
    let mut warnings = vec![];
    let d = scene.dim;
    let _ = writeln!(
        t,
        "scene: {}D, spacing {} m, dt {} s, end_time {} s ({} steps)",
        d,
        scene.spacing,
        scene.dt,
        scene.end_time,
        scene.step_count()
    );
    if filled {
        let _ = writeln!(
            t,
            "particles: {n_all} ({n_fluid} fluid, {} wall)",
            n_all - n_fluid
        );
    } else {
        let _ = writeln!(
            t,
            "particles: about {n_all:.3e} ({n_fluid:.3e} fluid, {:.3e} wall), estimated from the shapes' volumes (overlaps counted twice); not filled: the bounding boxes allow {bound:.3e}, above the {FILL_LIMIT:.0} that `check` fills",
            n_all - n_fluid
        );
    }
    for (i, m) in scene.materials().iter().enumerate() {
        let kind = if i < scene.phases.len() {
            "phase"
        } else {
            "wall "
        };
        if filled {
            let _ = writeln!(t, "  {kind} {:<12} {:>9} particles", m.name, counts[i]);
        } else {
            let _ = writeln!(
                t,
                "  {kind} {:<12} about {:.3e} particles",
                m.name, counts[i]
            );
        }
        if filled && counts[i] == 0.0 {
            warnings.push(format!(
                "{kind} `{}` has no particles (a later region or a wall covers it?)",
                m.name
            ));
        }
    }
    for n in &scene.notes {
        let _ = writeln!(t, "note: {n}");
    }
    let form = scene.method.form;
    let departures = scene.form_departures();
    let other = match form {
        crate::scene::Form::Mphflow => crate::scene::Form::Published,
        crate::scene::Form::Published => crate::scene::Form::Mphflow,
    };
    let _ = writeln!(
        t,
        "method: form {} ([method] form; the {} form sets {}); switches that depart from it: {}",
        form.name(),
        other.name(),
        other
            .switches()
            .iter()
            .map(|(k, v)| format!("{k} = {v}"))
            .collect::<Vec<_>>()
            .join(", "),
        if departures.is_empty() {
            "none".to_string()
        } else {
            departures.join(", ")
        }
    );
    let names = crate::step::active_effect_names(scene);
    let _ = writeln!(t, "active effects: {}", names.join(", "));
    let _ = writeln!(
        t,
        "radii: R_A = {:.4} m, R_P = {:.4} m, R_V = {:.4} m, neighbour radius {:.4} m; N0a = {:.6}, N0p = {:.6}",
        k.r_a, k.r_p, k.r_v, k.r_max, k.n0a, k.n0p
    );
    let _ = match k.elastic {
        crate::particles::kernel::ElasticKernel::Pressure => writeln!(
            t,
            "elastic kernel: pressure (ε from w_p, R_P; kernel.elastic)"
        ),
        crate::particles::kernel::ElasticKernel::Gaussian => writeln!(
            t,
            "elastic kernel: gaussian, h_e = {:.4} m, cut off at R_E = {:.4} m, N0e = {:.6} (kernel.elastic); stabiliser {} (kernel.elastic_stabiliser = {}, c = {:.6})",
            k.h_e,
            k.r_e,
            k.n0e,
            if k.stabiliser > 0.0 { "on" } else { "off" },
            k.stabiliser,
            k.stabiliser_c
        ),
    };
    let _ = writeln!(
        t,
        "bulk-term divergence: {} (kernel.divergence)",
        match k.divergence {
            crate::particles::kernel::BulkDivergence::Plain => "plain, D_k = Σ g e·(u_k − u_j) (method.md §3.1)",
            crate::particles::kernel::BulkDivergence::Isotropic =>
                "isotropic, D_k with each neighbourhood's second moment made isotropic (L_k = (tr B_k/d) B_k⁻¹)",
        }
    );
    let _ = if k.core > 0.0 {
        writeln!(
            t,
            "repulsive core: on, r_c = {:.4} m, κ_c = {} × the smaller κ of a pair, damped to {:.4} m (kernel.core, kernel.core_radius); its energy bound holds while pairs close at under {:.3} m/s",
            k.r_core,
            k.core,
            crate::effects::repulsive_core::DAMPING_REACH * k.r_core,
            (crate::effects::repulsive_core::DAMPING_REACH - 1.0) * k.r_core / scene.dt
        )
    } else {
        writeln!(t, "repulsive core: off (kernel.core)")
    };
    let _ = writeln!(
        t,
        "linear system: {}{} ([solver] formulation, --formulation), backend {}",
        match scene.solver.formulation() {
            crate::scene::Formulation::Velocity => "velocity, A = M + K + C Λ Cᵀ",
            crate::scene::Formulation::Mixed =>
                "mixed, the u–p saddle point under PCFIELDSPLIT (fields u and p)",
        },
        if scene.solver.formulation.is_none()
            && scene.solver.backend == crate::solver::Backend::Petsc
        {
            "; velocity instead if a -pc_type other than fieldsplit is given"
        } else {
            ""
        },
        scene.solver.backend
    );
    let nb = k.lattice_neighbours(k.r_max) as f64;
    let bytes = memory_bytes(d, n_all, n_fluid, nb);
    let gib = bytes / 1073741824.0;
    let _ = writeln!(
        t,
        "memory estimate: {:.1} MiB{} (about {nb:.0} neighbours per particle)",
        bytes / 1048576.0,
        if gib >= 1.0 {
            format!(" = {gib:.1} GiB")
        } else {
            String::new()
        }
    );
    if let Some(have) = machine_memory().filter(|&m| bytes > m) {
        warnings.push(format!(
            "the fill would be {}{n_all:.3e} particles, needing about {gib:.1} GiB, more than this machine's {:.1} GiB: increase `spacing` (memory scales as 1/spacing^{d}) or shrink the shapes",
            if filled { "" } else { "about " },
            have / 1073741824.0
        ));
    }
    // CFL: initial speeds, and the free-fall speed over the domain's extent
    let u0 = scene
        .regions
        .iter()
        .map(|r| {
            r.velocity
                .as_ref()
                .map_or(0.0, |v| v.iter().map(|c| c * c).sum::<f64>().sqrt())
        })
        .chain(scene.walls.iter().map(|w| {
            w.velocity
                .as_ref()
                .map_or(0.0, |v| v.iter().map(|c| c * c).sum::<f64>().sqrt())
        }))
        .fold(0.0, f64::max);
    // the largest acceleration of a uniform force: gravity, or a phase's body force f / ρ on top
    let norm = |v: &[f64]| v.iter().map(|c| c * c).sum::<f64>().sqrt();
    let g = scene.active_gravity().map_or(0.0, norm)
        + scene
            .phases
            .iter()
            .map(|p| p.body_force.as_deref().map_or(0.0, norm) / p.density)
            .fold(0.0, f64::max);
    let height: f64 = (0..d)
        .map(|a| scene.domain.max[a] - scene.domain.min[a])
        .fold(0.0, f64::max);
    let u_ff = (2.0 * g * height).sqrt();
    let u_c = u0.max(u_ff);
    let cfl = u_c * scene.dt / scene.spacing;
    let _ = writeln!(
        t,
        "CFL: u dt / l = {cfl:.3} with u = {u_c:.3} m/s (max of initial speed {u0:.3} and free-fall speed sqrt(2 g H) = {u_ff:.3})"
    );
    if cfl > 0.5 {
        warnings.push(format!(
            "CFL number u dt / l = {cfl:.2} > 0.5 (dt = {} s, u = {u_c:.3} m/s, l = {} m): reduce dt below {:.3e} s",
            scene.dt,
            scene.spacing,
            0.5 * scene.spacing / u_c
        ));
    }
    let _ = writeln!(t, "stability kappa*dt <= 2*lambda (method.md §7):");
    for m in scene.materials() {
        let (a, b) = (m.bulk_modulus * scene.dt, 2.0 * m.bulk_viscosity);
        let ok = a <= b;
        let _ = writeln!(
            t,
            "  {:<12} kappa*dt = {a:.3e}  2*lambda = {b:.3e}  {}",
            m.name,
            if ok { "ok" } else { "VIOLATED" }
        );
        if !ok {
            warnings.push(format!(
                "`{}`: kappa*dt = {a:.3e} > 2*lambda = {b:.3e} (bulk_modulus {} Pa, dt {} s, bulk_viscosity {} Pa s); raise bulk_viscosity to {:.3e} or reduce dt to {:.3e}",
                m.name,
                m.bulk_modulus,
                scene.dt,
                m.bulk_viscosity,
                a / 2.0,
                b / m.bulk_modulus.max(f64::MIN_POSITIVE)
            ));
        }
    }
    let sigma_max = scene
        .materials()
        .iter()
        .map(|m| m.surface_tension)
        .fold(0.0, f64::max);
    if sigma_max > 0.0 {
        let rho_min = scene
            .phases
            .iter()
            .map(|p| p.density)
            .fold(f64::INFINITY, f64::min);
        let rho_max = scene.phases.iter().map(|p| p.density).fold(0.0, f64::max);
        let dt_cap = ((rho_min + rho_max) * scene.spacing.powi(3)
            / (4.0 * std::f64::consts::PI * sigma_max))
            .sqrt();
        let _ = writeln!(
            t,
            "capillary time-step limit sqrt((rho1+rho2) l^3 / (4 pi sigma)) = {dt_cap:.3e} s"
        );
        if scene.dt > dt_cap {
            warnings.push(format!(
                "dt = {} exceeds the capillary limit {dt_cap:.3e} s",
                scene.dt
            ));
        }
    }
    // R_E = R_P with the published elastic kernel; the Gaussian's reaches further (issue 14)
    let need = k.r_a.max(k.r_p).max(k.r_e);
    for w in &scene.walls {
        let thick = match &w.geometry {
            Shape::Tank { .. } => w.layers as f64 * scene.spacing,
            Shape::Box { min, max } => (0..d)
                .map(|a| max[a] - min[a])
                .fold(f64::INFINITY, f64::min),
            Shape::Circle { radius, .. } | Shape::Cylinder { radius, .. } => 2.0 * radius,
        };
        let _ = writeln!(
            t,
            "wall `{}`: thickness {thick:.4} m ({:.1} spacings), kernel support needs {need:.4} m",
            w.name,
            thick / scene.spacing
        );
        if thick + 1e-12 < need {
            warnings.push(format!(
                "wall `{}` is {:.1} spacings thick, less than max(R_A, R_P, R_E) = {:.2} spacings: fluid next to it sees a truncated kernel; use at least {} layers",
                w.name,
                thick / scene.spacing,
                need / scene.spacing,
                (need / scene.spacing - 1e-9).ceil()
            ));
        }
    }
    for w in &warnings {
        let _ = writeln!(t, "warning: {w}");
    }
    if warnings.is_empty() {
        let _ = writeln!(t, "no warnings");
    }
    CheckReport { text: t, warnings }
}
