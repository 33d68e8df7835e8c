//! What a scene decides before the first step: its kernels, its material table, its box and
//! the names of the effects it runs.

use super::ActiveEffects;
use crate::effects::{self, Effect};
use crate::particles::kernel::{cof_k, ElasticKernel, Kernels};
use crate::particles::neighbours::BoxGeometry;
use crate::particles::MaterialTable;
use crate::scene::fill::to_vector;
use crate::scene::Scene;

/// `check`'s active effects of a scene: those of the effect list a [`super::Simulation`] of it runs
/// ([`effects::build`]), then the system terms.
pub fn active_effect_names(scene: &Scene) -> Vec<&'static str> {
    fn of<const D: usize>(scene: &Scene) -> Vec<&'static str> {
        let k = scene_kernels(scene);
        let flags = ActiveEffects::of(scene);
        let pipeline = effects::build::<D>(scene, &k, box_geometry(scene), &flags);
        active_names(&pipeline, &flags)
    }
    match scene.dim {
        2 => of::<2>(scene),
        _ => of::<3>(scene),
    }
}

/// The scene's box as the neighbour search sees it.
pub fn box_geometry<const D: usize>(scene: &Scene) -> BoxGeometry<D> {
    BoxGeometry {
        min: to_vector(&scene.domain.min),
        max: to_vector(&scene.domain.max),
        periodic: std::array::from_fn(|k| scene.periodic(k)),
    }
}

/// Builds the per-type material table (method.md §5 coefficients included).
pub fn material_table(scene: &Scene, k: &Kernels) -> MaterialTable {
    let m = scene.materials();
    let kk = cof_k(scene.dim);
    let cof_a: Vec<f64> = m.iter().map(|m| k.cof_a(m.surface_tension)).collect();
    MaterialTable {
        names: m.iter().map(|m| m.name.clone()).collect(),
        density: m.iter().map(|m| m.density).collect(),
        shear_viscosity: m.iter().map(|m| m.shear_viscosity).collect(),
        bulk_modulus: m.iter().map(|m| m.bulk_modulus).collect(),
        bulk_viscosity: m.iter().map(|m| m.bulk_viscosity).collect(),
        surface_tension: m.iter().map(|m| m.surface_tension).collect(),
        a: cof_a.iter().map(|c| c * kk * kk).collect(),
        cof_a,
        beta: scene.beta_matrix().into_iter().flatten().collect(),
        n_phases: scene.phases.len(),
    }
}

/// Kernels of a scene.
pub fn scene_kernels(scene: &Scene) -> Kernels {
    let k = Kernels::new(
        scene.dim,
        scene.spacing,
        scene.kernel.attraction,
        scene.kernel.pressure,
        scene.kernel.viscosity,
    );
    let k = match scene.kernel.elastic() {
        ElasticKernel::Pressure => k,
        ElasticKernel::Gaussian => k
            .with_gaussian_elastic_kernel(
                scene.kernel.elastic_reach(),
                scene
                    .kernel
                    .elastic_width
                    .unwrap_or(crate::scene::ELASTIC_WIDTH),
            )
            .with_elastic_stabiliser(scene.kernel.elastic_stabiliser.unwrap_or(0.0)),
    };
    let k = k
        .with_bulk_divergence(scene.kernel.divergence.unwrap_or_default())
        .with_repulsive_core(
            scene.kernel.core.unwrap_or(0.0),
            scene
                .kernel
                .core_radius
                .unwrap_or(crate::scene::CORE_RADIUS),
        );
    match scene.kernel.viscosity_normalisation() {
        crate::scene::ViscosityNormalisation::Lattice => k,
        crate::scene::ViscosityNormalisation::Continuum => k.with_continuum_viscosity(),
    }
}

/// `check`'s active effects: the pipeline's active effects, then the system terms.
pub(super) fn active_names<const D: usize>(
    pipeline: &[Box<dyn Effect<D>>],
    flags: &ActiveEffects,
) -> Vec<&'static str> {
    let mut v: Vec<&'static str> = pipeline
        .iter()
        .filter(|e| e.is_active())
        .map(|e| e.name())
        .collect();
    if flags.walls {
        v.push("wall_terms");
    }
    if flags.viscosity {
        v.push("viscosity");
    }
    v
}
