//! `--dump-system`: the systems of chosen steps in PETSc binary format, with a JSON sidecar.

use anyhow::Result;
/// Writes a step's systems (`--dump-system`): the velocity system, and the mixed one in the
/// mixed formulation.
pub type Dumper = Box<
    dyn FnMut(
        &crate::system::VelocitySystem,
        Option<&crate::system::MixedSystem>,
        usize,
        &std::path::Path,
    ) -> Result<()>,
>;

/// The `--dump-system` writer: PETSc binary files plus a JSON sidecar per step.
#[cfg(feature = "petsc")]
pub fn system_dumper(
    scene: String,
    petsc_initialised: bool,
    petsc_options: &[String],
) -> Result<Dumper> {
    if !petsc_initialised {
        crate::solver::petsc::initialize(petsc_options)?;
    }
    Ok(Box::new(
        move |sys: &crate::system::VelocitySystem,
              mixed: Option<&crate::system::MixedSystem>,
              step: usize,
              dir: &std::path::Path|
              -> Result<()> {
            let stem = format!("system_step_{step:06}");
            // the mixed formulation keeps C Λ Cᵀ implicit; the dump assembles it
            let sys = &sys.explicit();
            let bin = crate::solver::petsc::dump_system(sys, dir, &stem)?;
            let file_name =
                |p: &std::path::Path| p.file_name().map(|f| f.to_string_lossy().into_owned());
            let mut info = serde_json::json!({
                "scene": scene,
                "step": step,
                "dim": sys.dim,
                "block_size": sys.matrix.bs,
                "fluid_particles": sys.n_fluid,
                "unknowns": sys.unknowns(),
                "stored_blocks": sys.matrix.stored_blocks(),
                "nonzeros": sys.matrix.stored_blocks() * sys.matrix.bs * sys.matrix.bs,
                "file": file_name(&bin),
                "contents": "PETSc binary: the matrix A (MatLoad), then the right-hand side b (VecLoad)",
            });
            if let Some(m) = mixed {
                let dump =
                    crate::solver::petsc::dump_mixed_system(m, dir, &format!("{stem}_mixed"))?;
                info["mixed"] = serde_json::json!({
                    "file": file_name(&dump.path),
                    "contents": "PETSc binary: the scaled mixed matrix [[M+K, C], [-C^T, 1/Lambda]] (MatLoad), its right-hand side (VecLoad), the index set of field u (ISLoad), then of field p (ISLoad); where schur_preconditioner is true, then mphflow's scaled S = 1/Lambda + C^T M^-1 C on the p unknowns (MatLoad, the default's user Schur preconditioner) and its near_null_vectors orthonormal lattice modes (VecLoad each); src/system/mixed.rs documents the layout and the scaling",
                    "velocity_unknowns": m.n_u,
                    "pressure_unknowns": m.n_q,
                    "schur_preconditioner": dump.schur,
                    "near_null_vectors": dump.near_null_vectors,
                    "nonzeros": m.matrix.values.len(),
                    "fields": ["u", "p"],
                    "example": "python3 examples/fieldsplit_mixed.py <file>",
                });
            }
            std::fs::write(
                dir.join(format!("{stem}.json")),
                serde_json::to_string_pretty(&info)?,
            )?;
            Ok(())
        },
    ))
}

#[cfg(not(feature = "petsc"))]
pub fn system_dumper(
    _scene: String,
    _petsc_initialised: bool,
    _petsc_options: &[String],
) -> Result<Dumper> {
    anyhow::bail!(
        "--dump-system writes PETSc binary files and needs a build with the `petsc` feature"
    )
}
