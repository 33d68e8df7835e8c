//! The published MPH-I one switch away (issue 12): `[method] form = "published"` sets every
//! switch by which mphflow's default departs from the published method; an explicit switch
//! overrides the form and `check` names it; a published-form viscous-wall case still gives the
//! numbers stored from that form (so a change meant for the default cannot move it); and a run
//! folder written before the form key existed resumes as the form it ran with.

use mphflow::particles::kernel::ElasticKernel;
use mphflow::scene::{Form, Scene, ViscosityNormalisation, ViscousBoundary};
use std::path::Path;

mod common;
use common::output;

fn bubble() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("cases/bubble_rise.toml")
}

#[test]
fn the_form_sets_the_switches_and_an_explicit_switch_overrides_it() {
    let default = Scene::load(&bubble(), &[]).unwrap();
    assert_eq!(default.method.form, Form::Mphflow);
    assert_eq!(default.walls[0].viscous_boundary(), ViscousBoundary::Mirror);
    assert_eq!(
        default.kernel.viscosity_normalisation(),
        ViscosityNormalisation::Lattice
    );
    assert_eq!(default.kernel.elastic(), ElasticKernel::Pressure);
    assert!(!default.to_toml().contains("[method]"));
    // unset, the divergence measure is the published one and stays out of the resolved scene
    assert_eq!(default.kernel.divergence, None);
    assert!(!default.to_toml().contains("divergence"));
    let iso = Scene::load(
        &bubble(),
        &[
            "method.form=\"published\"".into(),
            "kernel.divergence=\"isotropic\"".into(),
        ],
    )
    .unwrap();
    assert_eq!(
        iso.form_departures(),
        vec!["kernel.divergence = \"isotropic\"".to_string()]
    );
    let built = mphflow::step::scene_kernels(&iso);
    assert_eq!(
        built.divergence,
        mphflow::particles::kernel::BulkDivergence::Isotropic
    );
    let published = Scene::load(&bubble(), &["method.form=\"published\"".into()]).unwrap();
    assert_eq!(
        published.walls[0].viscous_boundary(),
        ViscousBoundary::Plain
    );
    assert_eq!(
        published.kernel.viscosity_normalisation(),
        ViscosityNormalisation::Continuum
    );
    assert_eq!(published.kernel.elastic(), ElasticKernel::Pressure);
    assert_eq!(published.kernel.divergence, None);
    assert!(published.form_departures().is_empty());
    // the resolved scene round-trips, so checkpoints of either form hash the same on resume
    let again = Scene::from_toml_str(&published.to_toml(), "resolved", &[]).unwrap();
    assert_eq!(
        mphflow::output::checkpoint::scene_hash(&again),
        mphflow::output::checkpoint::scene_hash(&published)
    );
    let mixed = Scene::load(
        &bubble(),
        &[
            "method.form=\"published\"".into(),
            "kernel.viscosity_normalisation=\"lattice\"".into(),
        ],
    )
    .unwrap();
    assert_eq!(
        mixed.form_departures(),
        ["kernel.viscosity_normalisation = \"lattice\""]
    );
    let o = output(&[
        "check",
        bubble().to_str().unwrap(),
        "--set",
        "method.form=\"published\"",
        "--set",
        "wall.tank.viscous_boundary=\"mirror\"",
    ]);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        text.contains("method: form published")
            && text.contains("depart from it: wall.tank.viscous_boundary = \"mirror\""),
        "{text}"
    );
    let e = Scene::load(&bubble(), &["method.form=\"paper\"".into()]).unwrap_err();
    assert!(e.to_string().contains("published"), "{e}");
}

/// Quick E1 Poiseuille in the published form (plain walls, the continuum constant) against the
/// numbers stored from that form on commit 'published form' (native CG, deterministic sums):
/// the first fluid rows slip, so every E1 error is far above the default form's.
#[test]
fn the_published_form_of_quick_poiseuille_keeps_its_stored_numbers() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("report");
    let o = output(&[
        "validate",
        "poiseuille",
        "--set",
        "method.form=\"published\"",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(
        out.join("results.csv").exists(),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let mut csv = csv::Reader::from_path(out.join("results.csv")).unwrap();
    let measured: Vec<f64> = csv
        .records()
        .map(|r| r.unwrap()[3].parse().unwrap())
        .collect();
    let stored = [
        5.929484500755968e-2,
        8.742764948638337e-2,
        1.204010177542202e-1,
        2.038721173682588e-1,
    ];
    assert_eq!(measured.len(), stored.len(), "{measured:?}");
    for (m, s) in measured.iter().zip(stored) {
        assert!((m - s).abs() <= 1e-6 * s, "measured {m:e}, stored {s:e}");
    }
}

#[test]
fn a_run_folder_from_before_the_form_key_resumes_as_the_mphflow_form() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("old");
    std::fs::create_dir(&run).unwrap();
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/run_before_form_key");
    for f in [
        "scene.resolved.toml",
        "checkpoint_000000010.mphck",
        "diagnostics.csv",
    ] {
        std::fs::copy(data.join(f), run.join(f)).unwrap();
    }
    let old = mphflow::output::checkpoint::latest(&run).unwrap().0;
    let scene = Scene::from_toml_str(&old.header.scene, "old", &[]).unwrap();
    assert_eq!(scene.method.form, Form::Mphflow);
    // it ran before the elastic kernel was a key, with the pressure kernel, the default
    assert_eq!(scene.kernel.elastic(), ElasticKernel::Pressure);
    assert_eq!(
        mphflow::output::checkpoint::scene_hash(&scene),
        old.header.scene_hash
    );
    let o = output(&[
        "run",
        "--resume",
        run.to_str().unwrap(),
        "-q",
        "--end-time",
        "0.015",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let rows = std::fs::read_to_string(run.join("diagnostics.csv")).unwrap();
    let steps: Vec<usize> = rows
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap().parse().unwrap())
        .collect();
    assert_eq!(steps, (1..=15).collect::<Vec<_>>());
    let resolved = std::fs::read_to_string(run.join("scene.resolved.toml")).unwrap();
    assert!(
        !resolved.contains("[method]") && resolved.contains("viscous_boundary = \"mirror\""),
        "{resolved}"
    );
}
