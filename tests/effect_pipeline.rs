//! Only the effects a scene calls for run (the step pipeline is composed from the scene).

mod common;
use common::*;
use mphflow::step::SimulationOptions;

fn stage_names(r: &mphflow::diagnostics::StepRecord) -> Vec<&'static str> {
    r.stage_seconds.iter().map(|s| s.0).collect()
}

const NO_SIGMA: &str = r#"
dim = 2
spacing = 0.05
dt = 1e-3
end_time = 1.0
gravity = [0.0, -9.8]
[domain]
min = [-0.25, -0.25]
max = [1.25, 1.25]
[[phase]]
name = "water"
density = 1000.0
shear_viscosity = 0.1
bulk_modulus = 1.0e5
bulk_viscosity = 1.0e3
[[phase]]
name = "oil"
density = 800.0
shear_viscosity = 0.2
bulk_modulus = 1.0e5
bulk_viscosity = 1.0e3
[[wall]]
name = "tank"
density = 1000.0
shear_viscosity = 0.1
bulk_modulus = 1.0e5
bulk_viscosity = 1.0e3
geometry = { shape = "tank", min = [0.0, 0.0], max = [1.0, 1.0], open = ["+y"] }
[[region]]
phase = "water"
geometry = { shape = "box", min = [0.0, 0.0], max = [0.6, 0.6] }
[[region]]
phase = "oil"
geometry = { shape = "circle", center = [0.3, 0.3], radius = 0.15 }
velocity = [0.2, 0.1]
"#;

/// σ = 0 everywhere: the surface-tension stage never runs, and forcing it on changes nothing.
#[test]
fn zero_surface_tension_skips_the_stage_without_changing_the_result() {
    let mut off = sim::<2>(scene(NO_SIGMA), 1e-10, SimulationOptions::default());
    let mut on = sim::<2>(
        scene(NO_SIGMA),
        1e-10,
        SimulationOptions {
            force_surface_tension: true,
            ..SimulationOptions::default()
        },
    );
    assert!(!off.effects.surface_tension && on.effects.surface_tension);
    for _ in 0..20 {
        let a = off.step().unwrap();
        let b = on.step().unwrap();
        assert!(
            !stage_names(&a).contains(&"surface_tension"),
            "stages: {:?}",
            stage_names(&a)
        );
        assert!(stage_names(&b).contains(&"surface_tension"));
        assert_eq!(b.surface, 0.0);
    }
    let scale = off.max_speed().max(1e-3);
    assert!(scale > 1e-3, "the scene must move");
    for i in 0..off.particles.len() {
        assert!(
            (off.particles.x[i] - on.particles.x[i]).norm() <= 1e-12,
            "position {i} differs"
        );
        assert!(
            (off.particles.u[i] - on.particles.u[i]).norm() <= 1e-12 * scale,
            "velocity {i} differs"
        );
    }
}

/// Stages per scene: gravity, walls, wall motion, periodic wrap and viscosity appear only when
/// the scene has them.
#[test]
fn stages_follow_the_scene() {
    let mut s = sim::<2>(scene(NO_SIGMA), 1e-8, SimulationOptions::default());
    let names = stage_names(&s.step().unwrap());
    assert!(names.contains(&"gravity") && names.contains(&"assembly/viscosity"));
    assert!(!names.contains(&"wall_motion") && !names.contains(&"periodic_wrap"));
    assert_eq!(
        s.effect_names(),
        vec!["gravity", "elasticity", "wall_terms", "viscosity"]
    );

    // no gravity, no viscosity, periodic in x, a moving wall below
    let text = NO_SIGMA
        .replace("gravity = [0.0, -9.8]\n", "")
        .replace("shear_viscosity = 0.1\n", "")
        .replace("shear_viscosity = 0.2\n", "")
        .replace("min = [-0.25, -0.25]\nmax = [1.25, 1.25]", "min = [0.0, -0.25]\nmax = [1.0, 1.25]\nperiodic = [true, false]")
        .replace(
            r#"geometry = { shape = "tank", min = [0.0, 0.0], max = [1.0, 1.0], open = ["+y"] }"#,
            "geometry = { shape = \"box\", min = [0.0, -0.2], max = [1.0, 0.0] }\nvelocity = [0.1, 0.0]",
        );
    let mut s = sim::<2>(scene(&text), 1e-8, SimulationOptions::default());
    let names = stage_names(&s.step().unwrap());
    assert!(
        !names.contains(&"gravity") && !names.contains(&"assembly/viscosity"),
        "{names:?}"
    );
    assert!(
        names.contains(&"wall_motion") && names.contains(&"periodic_wrap"),
        "{names:?}"
    );
    assert_eq!(
        s.effect_names(),
        vec!["wall_motion", "periodic_wrap", "elasticity", "wall_terms"]
    );
}
