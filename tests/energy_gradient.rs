//! Forces equal minus the gradient of the potential energy (method.md §7, test 1): surface
//! tension (`F^a + F^G`, with `a_j` from the type of `j`), the elastic force `-V C (κ ε⁺)` and
//! gravity, on a jittered two-type cluster with different σ and an asymmetric β; with the
//! published elastic kernel and with the Gaussian one (`kernel.elastic = "gaussian"`).

#![allow(clippy::needless_range_loop)] // particle and axis indices address several arrays at once

mod common;
use common::*;
use mphflow::step::{Simulation, SimulationOptions};

fn cluster_scene(dim: usize) -> String {
    let (g, min, max, a_box, b_box) = if dim == 2 {
        (
            "[0.3, -9.8]",
            "[-1.0, -1.0]",
            "[2.0, 2.0]",
            "min = [0.0, 0.0], max = [0.6, 0.6]",
            "min = [0.3, 0.0], max = [0.6, 0.6]",
        )
    } else {
        (
            "[0.3, 0.2, -9.8]",
            "[-1.0, -1.0, -1.0]",
            "[2.0, 2.0, 2.0]",
            "min = [0.0, 0.0, 0.0], max = [0.4, 0.4, 0.4]",
            "min = [0.2, 0.0, 0.0], max = [0.4, 0.4, 0.4]",
        )
    };
    format!(
        r#"dim = {dim}
spacing = 0.1
dt = 1e-3
end_time = 1.0
gravity = {g}
[domain]
min = {min}
max = {max}
[[phase]]
name = "a"
density = 1000.0
bulk_modulus = 2.0e3
bulk_viscosity = 10.0
surface_tension = 1.0
[[phase]]
name = "b"
density = 500.0
bulk_modulus = 1.0e3
bulk_viscosity = 10.0
surface_tension = 0.3
[[region]]
phase = "a"
geometry = {{ shape = "box", {a_box} }}
[[region]]
phase = "b"
geometry = {{ shape = "box", {b_box} }}
[interaction.a]
b = 0.3
[interaction.b]
a = 0.7
"#
    )
}

fn potential<const D: usize>(sim: &mut Simulation<D>) -> f64 {
    sim.refresh_neighbors_and_densities();
    sim.potential_energy()
}

/// `squeeze` < 1 packs the cluster closer about its centre, so that a wide elastic kernel,
/// which sees the cluster's free surface from deeper inside, still finds compressed particles.
fn gradient_check<const D: usize>(kernel: &str, squeeze: f64) {
    gradient_check_with::<D>(kernel, squeeze, "");
}

/// [`gradient_check`] with `extra` scene text (a wall); with a wall the cluster is squeezed
/// towards the middle of its bottom row, so that it presses on the wall.
fn gradient_check_with<const D: usize>(kernel: &str, squeeze: f64, extra: &str) {
    gradient_check_of::<D>(&cluster_scene(D), kernel, squeeze, extra);
}

/// [`gradient_check_with`] on the given cluster scene text.
fn gradient_check_of<const D: usize>(cluster: &str, kernel: &str, squeeze: f64, extra: &str) {
    let text = format!("{cluster}{extra}\n[kernel]\n{kernel}\n");
    let mut sim = sim::<D>(scene(&text), 1e-8, SimulationOptions::default());
    let n = sim.particles.n_fluid;
    assert!(n >= 36 && (sim.particles.n_wall() == 0) == extra.is_empty());
    let l = sim.scene.spacing;
    let jitter = pseudo_random(n * D, 11);
    let mut centre = sim.particles.x[..n].iter().sum::<mphflow::Vector<D>>() / n as f64;
    if !extra.is_empty() {
        centre[D - 1] = sim.particles.x[..n]
            .iter()
            .map(|x| x[D - 1])
            .fold(f64::INFINITY, f64::min);
    }
    for i in 0..n {
        sim.particles.x[i] = centre + squeeze * (sim.particles.x[i] - centre);
        for k in 0..D {
            sim.particles.x[i][k] += 0.25 * squeeze * l * (2.0 * jitter[i * D + k] - 1.0);
        }
    }
    sim.particles
        .x_unwrapped
        .copy_from_slice(&sim.particles.x[..n]);
    sim.refresh_neighbors_and_densities();
    assert!(
        sim.surface_energy() > 0.0 && sim.elastic_energy() > 0.0,
        "both potentials must take part"
    );
    if kernel.contains("core") {
        // the repulsive core must take part: some pair sits inside its radius
        assert!(sim.effects.repulsive_core);
        let close = (0..n).filter(|&i| sim.neighbors.of(i)[0].r < sim.kernels.r_core);
        assert!(close.count() >= 4, "too few pairs inside the core");
    }
    if !extra.is_empty() && !sim.strain_p.is_empty() {
        assert!(
            sim.strain_p[n..].iter().any(|e| *e > 0.0),
            "the wall's stabiliser must take part"
        );
    }
    let forces = sim.conservative_forces();
    let h = 1e-6 * l;
    let mut max_err: f64 = 0.0;
    let mut max_f: f64 = 0.0;
    for i in 0..n {
        for k in 0..D {
            let x0 = sim.particles.x[i][k];
            sim.particles.x[i][k] = x0 + h;
            sim.particles.x_unwrapped[i][k] = x0 + h;
            let up = potential(&mut sim);
            sim.particles.x[i][k] = x0 - h;
            sim.particles.x_unwrapped[i][k] = x0 - h;
            let um = potential(&mut sim);
            sim.particles.x[i][k] = x0;
            sim.particles.x_unwrapped[i][k] = x0;
            let grad = (up - um) / (2.0 * h);
            max_err = max_err.max((forces[i][k] + grad).abs());
            max_f = max_f.max(forces[i][k].abs());
        }
    }
    assert!(max_f > 1.0, "forces too small to test: {max_f}");
    assert!(
        max_err <= 1e-6 * max_f,
        "{D}D: max |F + dU/dx| = {max_err:e} against max |F| = {max_f:e}"
    );
}

#[test]
fn forces_are_minus_energy_gradient_2d() {
    gradient_check::<2>("", 1.0);
}

#[test]
fn forces_are_minus_energy_gradient_3d() {
    gradient_check::<3>("", 1.0);
}

#[test]
fn gaussian_elastic_forces_are_minus_energy_gradient_2d() {
    gradient_check::<2>("elastic = \"gaussian\"", 0.6);
}

#[test]
fn gaussian_elastic_forces_are_minus_energy_gradient_3d() {
    // a narrower Gaussian keeps the 3D cluster's neighbour lists small
    gradient_check::<3>(
        "elastic = \"gaussian\"\nelastic_width = 1.2\nelastic_radius = 3.5",
        0.6,
    );
}

/// The Gaussian kernel with its particle-scale stabiliser `U_s` (issue 14): its force through
/// `w_p` and its correction through `w_e` are the exact gradient of `U_s` too.
#[test]
fn stabilised_gaussian_elastic_forces_are_minus_energy_gradient_2d() {
    gradient_check::<2>("elastic = \"gaussian\"\nelastic_stabiliser = 1.0", 0.6);
}

#[test]
fn stabilised_gaussian_elastic_forces_are_minus_energy_gradient_3d() {
    gradient_check::<3>(
        "elastic = \"gaussian\"\nelastic_width = 1.2\nelastic_radius = 3.5\nelastic_stabiliser = 1.0",
        0.6,
    );
}

/// With a wall under the cluster, whose particles carry the Gaussian potential and the
/// stabiliser too: the gradient of the sum is still the force on the fluid.
#[test]
fn stabilised_gaussian_elastic_forces_with_a_wall_are_minus_energy_gradient_2d() {
    let floor = "[[wall]]\nname = \"floor\"\ndensity = 1000.0\nbulk_modulus = 3.0e3\nbulk_viscosity = 10.0\ngeometry = { shape = \"box\", min = [-0.2, -0.3], max = [0.8, 0.0] }\n";
    gradient_check_with::<2>(
        "elastic = \"gaussian\"\nelastic_stabiliser = 1.0",
        0.8,
        floor,
    );
    // and the same with the published kernel
    gradient_check_with::<2>("", 0.8, floor);
}

/// The repulsive core (issue 14): `U_c` joins the elastic energy, and its pair force is its
/// exact negative gradient, with the published and the Gaussian elastic kernel, in 2D and 3D.
#[test]
fn repulsive_core_forces_are_minus_energy_gradient() {
    gradient_check::<2>("core = 0.5", 0.6);
    gradient_check::<2>("elastic = \"gaussian\"\ncore = 0.5\ncore_radius = 0.8", 0.6);
    gradient_check::<3>("core = 0.5", 0.6);
}

/// A body force on phase `b` (and gravity on both): its potential `-Σ V f·x` joins the energy
/// whose gradient the forces are, in 2D and 3D.
#[test]
fn body_forces_are_minus_energy_gradient() {
    for d in [2usize, 3] {
        let f = if d == 2 {
            "[40.0, 3000.0]"
        } else {
            "[40.0, -25.0, 3000.0]"
        };
        let cluster = cluster_scene(d).replace(
            "density = 500.0\n",
            &format!("density = 500.0\nbody_force = {f}\n"),
        );
        assert!(cluster.contains("body_force"));
        let s = scene(&cluster);
        assert!(mphflow::step::ActiveEffects::of(&s).body_force);
        if d == 2 {
            gradient_check_of::<2>(&cluster, "", 1.0, "");
        } else {
            gradient_check_of::<3>(&cluster, "", 1.0, "");
        }
    }
}
