//! Options precedence through the real start-up path, in a process of its own (`harness = false`):
//! `initialize` with command-line options and `PETSC_OPTIONS` set, a scene options string, then
//! `options_left` and `finalize`, which no test in a shared process may call.

use mphflow::scene::PetscSettings;
use mphflow::solver::petsc::{self, PetscKsp};
use mphflow::solver::SolverSettings;

fn main() {
    // Still single-threaded: nothing else reads the environment.
    std::env::set_var("PETSC_OPTIONS", "-ksp_type bcgs -pc_type sor");
    let command_line: Vec<String> = [
        "-ksp_type",
        "cg",
        "-ksp_tpye",
        "gmres",
        "-no_signal_handler",
    ]
    .into_iter()
    .map(String::from)
    .collect();
    petsc::initialize(&command_line).expect("PETSc initialises");
    petsc::initialize(&["-ksp_type".into(), "preonly".into()]).expect("a second call is a no-op");

    let scene = PetscSettings {
        options: "-ksp_type richardson -pc_type none -ksp_max_it 55".into(),
        pc_lag: None,
    };
    let settings = SolverSettings {
        rtol: 1e-9,
        max_iterations: 500,
    };
    let solver = PetscKsp::new(&settings, &scene).expect("KSP from options");
    // -ksp_type: scene < env < command line; -pc_type: scene < env; -ksp_max_it: scene only.
    assert_eq!(solver.method().unwrap(), "cg", "command line wins");
    assert_eq!(
        solver.preconditioner().unwrap(),
        "sor",
        "environment beats scene"
    );
    assert_eq!(
        solver.tolerances().unwrap(),
        (1e-9, 55),
        "scene beats settings"
    );

    let left = petsc::options_left().unwrap();
    assert_eq!(
        left,
        vec!["-ksp_tpye gmres".to_string()],
        "only the typo is unused"
    );

    petsc::finalize().expect("PETSc finalises");
    drop(solver); // after finalize: leaked, not destroyed
    let after = PetscKsp::new(&settings, &PetscSettings::default());
    assert!(
        matches!(&after, Err(e) if e.to_string().contains("finalised")),
        "objects cannot be created after finalize"
    );
    println!("petsc_options_precedence: 1 passed");
}
