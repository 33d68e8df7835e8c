//! Build script. With cargo feature `petsc` (default) it finds PETSc and MPI, links them and
//! generates the FFI bindings for `src/solver/petsc/ffi.rs`; without the feature it does nothing.

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    // bindgen and pkg-config are optional build-dependencies that only the feature enables.
    #[cfg(feature = "petsc")]
    if std::env::var_os("CARGO_FEATURE_PETSC").is_some() {
        petsc::configure();
    }
}

#[cfg(feature = "petsc")]
mod petsc {
    use std::env;
    use std::path::{Path, PathBuf};
    use std::process::Command;

    const NOT_FOUND: &str =
        "mphflow: PETSc not found; install Debian packages petsc-dev libclang-dev clang \
        pkg-config (apt-get install petsc-dev libclang-dev clang pkg-config), set PETSC_DIR \
        (and PETSC_ARCH), or build with --no-default-features";

    /// Stops the build with one line of explanation.
    fn fail(message: &str) -> ! {
        println!("cargo::error={message}");
        std::process::exit(1);
    }

    pub fn configure() {
        for var in [
            "PETSC_DIR",
            "PETSC_ARCH",
            "PKG_CONFIG_PATH",
            "PKG_CONFIG_LIBDIR",
            "MPICC",
        ] {
            println!("cargo:rerun-if-env-changed={var}");
        }
        let mut include_dirs =
            find_petsc().unwrap_or_else(|why| fail(&format!("{NOT_FOUND} ({why})")));
        include_dirs.extend(find_mpi());
        generate_bindings(&include_dirs);
    }

    /// Links PETSc and returns its include directories: `PETSC_DIR[/PETSC_ARCH]` first, else
    /// pkg-config `PETSc` >= 3.18.
    fn find_petsc() -> Result<Vec<PathBuf>, String> {
        if let Some(dir) = env::var_os("PETSC_DIR").filter(|d| !d.is_empty()) {
            let dir = PathBuf::from(dir);
            let prefix = match env::var_os("PETSC_ARCH").filter(|a| !a.is_empty()) {
                Some(arch) => dir.join(arch),
                None => dir.clone(),
            };
            let includes: Vec<PathBuf> = [prefix.join("include"), dir.join("include")]
                .into_iter()
                .filter(|d| d.is_dir())
                .fold(Vec::new(), |mut v, d| {
                    if !v.contains(&d) {
                        v.push(d);
                    }
                    v
                });
            if !includes.iter().any(|d| d.join("petscsys.h").is_file()) {
                return Err(format!("no petscsys.h under PETSC_DIR={}", dir.display()));
            }
            let lib = prefix.join("lib");
            let name = if lib.join("libpetsc_real.so").exists() {
                "petsc_real"
            } else {
                "petsc"
            };
            println!("cargo:rustc-link-search=native={}", lib.display());
            println!("cargo:rustc-link-lib={name}");
            add_rpath(&lib);
            return Ok(includes);
        }
        let petsc = pkg_config::Config::new()
            .atleast_version("3.18")
            .probe("PETSc")
            .map_err(|_| pkg_config_diagnosis())?;
        petsc.link_paths.iter().for_each(|lib| add_rpath(lib));
        Ok(petsc.include_paths)
    }

    /// Why pkg-config gave no usable PETSc, in a few words.
    fn pkg_config_diagnosis() -> String {
        match Command::new("pkg-config")
            .args(["--modversion", "PETSc"])
            .output()
        {
            Err(_) => "pkg-config is not installed".into(),
            Ok(o) if !o.status.success() => "pkg-config finds no PETSc.pc".into(),
            Ok(o) => format!(
                "pkg-config finds PETSc {}, need >= 3.18",
                String::from_utf8_lossy(&o.stdout).trim()
            ),
        }
    }

    /// Adds a run-time search path for libraries outside the loader's default directories.
    fn add_rpath(lib: &Path) {
        let default_dirs = ["/lib", "/lib64", "/usr/lib", "/usr/lib64", "/usr/local/lib"];
        let multiarch = lib
            .parent()
            .is_some_and(|p| p == Path::new("/usr/lib") || p == Path::new("/lib"))
            && lib
                .file_name()
                .is_some_and(|n| n.to_string_lossy().contains("-linux-"));
        if !default_dirs.iter().any(|d| lib == Path::new(d)) && !multiarch {
            println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib.display());
        }
    }

    /// Links MPI (Rust calls `MPI_*` itself) and returns its include directories: PETSc's .pc file
    /// has none because PETSc was built with mpicc.
    fn find_mpi() -> Vec<PathBuf> {
        if let Ok(mpi) = pkg_config::Config::new().probe("mpi") {
            return mpi.include_paths;
        }
        let mpicc = env::var("MPICC").unwrap_or_else(|_| "mpicc".into());
        let showme = |what: &str| -> Vec<String> {
            Command::new(&mpicc)
                .arg(format!("-showme:{what}"))
                .output()
                .ok()
                .filter(|o| o.status.success())
                .map(|o| {
                    String::from_utf8_lossy(&o.stdout)
                        .split_whitespace()
                        .map(String::from)
                        .collect()
                })
                .unwrap_or_default()
        };
        showme("libdirs")
            .iter()
            .for_each(|d| println!("cargo:rustc-link-search=native={d}"));
        println!("cargo:rustc-link-lib=mpi");
        showme("incdirs").into_iter().map(PathBuf::from).collect()
    }

    fn generate_bindings(include_dirs: &[PathBuf]) {
        let functions = [
            // sys, errors, MPI
            "PetscInitialize",
            "PetscFinalize",
            "PetscPushErrorHandler",
            "PetscPopErrorHandler",
            "PetscErrorMessage",
            "MPI_Initialized",
            "MPI_Finalized",
            "MPI_Init_thread",
            "MPI_Finalize",
            "MPI_Comm_size",
            "MPI_Comm_rank",
            "MPI_Allgather",
            "MPI_Allgatherv",
            "MPI_Alltoall",
            "MPI_Alltoallv",
            "PetscDataTypeToMPIDataType",
            // options database
            "PetscOptionsCreate",
            "PetscOptionsDestroy",
            "PetscOptionsInsertString",
            "PetscOptionsSetValue",
            "PetscOptionsClearValue",
            "PetscOptionsHasName",
            "PetscOptionsGetString",
            "PetscOptionsLeftGet",
            "PetscOptionsLeftRestore",
            // Vec
            "VecCreate",
            "VecCreateMPI",
            "VecDestroy",
            "VecGetSize",
            "VecGetLocalSize",
            "VecNorm",
            "VecAYPX",
            "VecDot",
            "VecAXPY",
            "VecScale",
            "VecGetArray",
            "VecRestoreArray",
            "VecGetArrayRead",
            "VecRestoreArrayRead",
            "VecView",
            "VecLoad",
            // Mat
            "MatCreate",
            "MatDestroy",
            "MatSetSizes",
            "MatSetBlockSize",
            "MatGetBlockSize",
            "MatGetSize",
            "MatSetType",
            "MatGetType",
            "MatSetFromOptions",
            "MatXAIJSetPreallocation",
            "MatCreateSeqAIJWithArrays",
            "MatCreateMPIAIJWithSplitArrays",
            "MatCreateNest",
            "MatNullSpaceCreate",
            "MatNullSpaceDestroy",
            "MatSetNearNullSpace",
            "MatCreateShell",
            "MatShellSetOperation",
            "MatShellGetContext",
            "MatMult",
            "MatMultTranspose",
            "MatSetOption",
            "MatSetValuesBlocked",
            "MatAssemblyBegin",
            "MatAssemblyEnd",
            "MatCreateVecs",
            "MatGetRow",
            "MatRestoreRow",
            "MatView",
            "MatLoad",
            // KSP, PC
            "KSPCreate",
            "KSPDestroy",
            "KSPReset",
            "KSPSetType",
            "KSPGetType",
            "KSPGetPC",
            "KSPSetTolerances",
            "KSPGetTolerances",
            "KSPSetInitialGuessNonzero",
            "KSPSetFromOptions",
            "KSPSetOptionsPrefix",
            "KSPSetPCSide",
            "KSPSetDiagonalScale",
            "KSPSetDiagonalScaleFix",
            "KSPSetOperators",
            "KSPSetReusePreconditioner",
            "KSPSolve",
            "KSPGetIterationNumber",
            "KSPGetConvergedReason",
            "KSPGetConvergedReasonString",
            "PCSetType",
            "PCGetType",
            "PCHYPRESetType",
            "PCFieldSplitSetIS",
            "PCFieldSplitSetSchurPre",
            "PCFieldSplitGetSubKSP",
            "KSPGetTotalIterations",
            "PCKSPGetKSP",
            "ISCreateStride",
            "ISDestroy",
            "ISView",
            // viewers
            "PetscViewerBinaryOpen",
            "PetscViewerDestroy",
        ];
        let vars = [
            "PETSC_COMM_WORLD",
            "PETSC_DEFAULT",
            "MPI_THREAD_SERIALIZED",
            "MATAIJ",
            "KSPGMRES",
            "KSPPREONLY",
            "KSPCG",
            "PCGAMG",
            "PCHYPRE",
            "KSPFGMRES",
            "PCFIELDSPLIT",
            "PetscTrFree",
            "PETSC_ERR_LIB",
        ];
        let mut builder = bindgen::Builder::default()
            .header_contents("mphflow_petsc.h", "#include <petscksp.h>\n")
            .clang_args(include_dirs.iter().map(|d| format!("-I{}", d.display())))
            .default_enum_style(bindgen::EnumVariation::NewType {
                is_bitfield: false,
                is_global: false,
            })
            .allowlist_recursively(true)
            .layout_tests(false)
            .generate_comments(false)
            .parse_callbacks(Box::new(bindgen::CargoCallbacks::new()));
        for f in functions {
            builder = builder.allowlist_function(f);
        }
        for v in vars {
            builder = builder.allowlist_var(v);
        }
        let bindings = builder.generate().unwrap_or_else(|e| {
            fail(&format!(
                "mphflow: bindgen could not parse the PETSc headers ({}); check that libclang-dev and \
                 the MPI headers (pkg-config mpi or mpicc) are installed",
                e.to_string().lines().next().unwrap_or("")
            ))
        });
        let out = PathBuf::from(env::var_os("OUT_DIR").expect("cargo sets OUT_DIR"))
            .join("petsc_bindings.rs");
        bindings
            .write_to_file(&out)
            .unwrap_or_else(|e| fail(&format!("mphflow: writing {}: {e}", out.display())));
    }
}
