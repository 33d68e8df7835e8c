//! Process-wide PETSc state: initialisation, finalisation, error capture and the options database.
//!
//! PETSc is not thread-safe. Objects are `!Send` (they hold raw pointers); callers that use PETSc
//! from several threads (test harnesses) must serialise every call themselves.

use super::ffi;
use crate::solver::SolverError;
use std::cell::RefCell;
use std::ffi::{c_char, c_int, c_void, CStr, CString};
use std::ptr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::OnceLock;

/// A failed PETSc (or MPI) call: the error code and PETSc's specific message.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{message}")]
pub struct PetscError {
    /// The `PetscErrorCode` (or MPI error code); 0 for errors raised by this wrapper.
    pub code: i32,
    /// PETSc's message, e.g. `KSPSetType() line 767: Unable to find requested KSP type nonsense`.
    pub message: String,
}

impl PetscError {
    pub(crate) fn wrapper(message: impl Into<String>) -> Self {
        PetscError {
            code: 0,
            message: message.into(),
        }
    }
}

impl From<PetscError> for SolverError {
    fn from(e: PetscError) -> Self {
        SolverError::Backend(e.message)
    }
}

thread_local! {
    /// Message of the last error PETSc raised on this thread, captured by [`capture_error`].
    static CAPTURED: RefCell<Option<String>> = const { RefCell::new(None) };
}

/// PETSc error handler that records the first (innermost) message instead of printing a traceback.
unsafe extern "C" fn capture_error(
    _comm: ffi::MPI_Comm,
    line: c_int,
    func: *const c_char,
    _file: *const c_char,
    code: ffi::PetscErrorCode,
    kind: ffi::PetscErrorType,
    message: *const c_char,
    _ctx: *mut c_void,
) -> ffi::PetscErrorCode {
    if kind == ffi::PetscErrorType::PETSC_ERROR_INITIAL {
        let text = |p: *const c_char| if p.is_null() { String::new() } else { c_str(p) };
        let (func, message) = (text(func), text(message));
        let what = if message.trim().is_empty() {
            generic_message(code)
        } else {
            message.trim().to_string()
        };
        let _ =
            CAPTURED.try_with(|c| *c.borrow_mut() = Some(format!("{func}() line {line}: {what}")));
    }
    code
}

fn c_str(p: *const c_char) -> String {
    // SAFETY: callers pass non-null NUL-terminated strings owned by PETSc.
    unsafe { CStr::from_ptr(p) }.to_string_lossy().into_owned()
}

/// PETSc's generic text for an error code (e.g. "Unknown type. Check for miss-spelling ...").
fn generic_message(code: ffi::PetscErrorCode) -> String {
    let mut text: *const c_char = ptr::null();
    // SAFETY: PetscErrorMessage only writes a pointer to a static string.
    let rc = unsafe { ffi::PetscErrorMessage(code, &mut text, ptr::null_mut()) };
    if rc != 0 || text.is_null() {
        format!("PETSc error code {code}")
    } else {
        c_str(text)
    }
}

/// Turns a `PetscErrorCode` into a `Result`, with the message the capturing handler recorded.
pub(crate) fn check(code: ffi::PetscErrorCode) -> Result<(), PetscError> {
    let captured = CAPTURED.with(|c| c.borrow_mut().take());
    if code == 0 {
        return Ok(());
    }
    let message = match captured {
        Some(m) => format!("{m} (PETSc error {code})"),
        None => format!("{} (PETSc error {code})", generic_message(code)),
    };
    Err(PetscError { code, message })
}

/// Turns an MPI return code into a `Result` naming the call.
pub(crate) fn check_mpi(code: c_int, call: &str) -> Result<(), PetscError> {
    if code == 0 {
        Ok(())
    } else {
        Err(PetscError {
            code,
            message: format!("{call} failed with MPI error code {code}"),
        })
    }
}

pub(crate) fn c_string(s: &str) -> Result<CString, PetscError> {
    CString::new(s)
        .map_err(|_| PetscError::wrapper(format!("string for PETSc contains a NUL byte: {s:?}")))
}

static INITIALIZED: OnceLock<Result<usize, PetscError>> = OnceLock::new();
static FINALIZED: AtomicBool = AtomicBool::new(false);
static MPI_STARTED_HERE: AtomicBool = AtomicBool::new(false);

/// Initialises MPI (thread level `MPI_THREAD_SERIALIZED`) and PETSc once per process.
///
/// `command_line` holds the PETSc options from the process argv (see
/// [`crate::solver::petsc_args::split_petsc_args`]); PETSc sees `["mphflow", command_line...]`,
/// reads `PETSC_OPTIONS` itself and lets the command line win over it. Only the first call has an
/// effect; later calls return its result. Fails with "multi-rank runs are not supported yet; run
/// with one process" under `mpirun -n N`, N > 1: the solvers assemble the whole system on one
/// rank. The distributed layer starts PETSc with [`initialize_ranks`] instead.
pub fn initialize(command_line: &[String]) -> Result<(), SolverError> {
    let ranks = initialize_ranks(command_line)?;
    if ranks > 1 {
        return Err(SolverError::Backend(format!(
            "multi-rank runs are not supported yet; run with one process (this run has {ranks} MPI ranks)"
        )));
    }
    Ok(())
}

/// [`initialize`] for any number of ranks; returns the size of `PETSC_COMM_WORLD`. For
/// [`crate::parallel`], whose collectives work on every rank count.
pub fn initialize_ranks(command_line: &[String]) -> Result<usize, SolverError> {
    INITIALIZED
        .get_or_init(|| start(command_line))
        .clone()
        .map_err(SolverError::from)
}

/// [`initialize`] for test harnesses: no command-line options except `-no_signal_handler`
/// (PETSc's handler hides Rust panics and stack overflows); `PETSC_OPTIONS` is still read.
/// Never call [`finalize`] in tests: MPI cannot be restarted in the same process.
pub fn initialize_for_tests() -> Result<(), SolverError> {
    initialize(&["-no_signal_handler".to_string()])
}

fn start(command_line: &[String]) -> Result<usize, PetscError> {
    // PETSc and MPI keep pointers into argv, so it is leaked on purpose.
    let mut args = vec![c_string("mphflow")?];
    for a in command_line {
        args.push(c_string(a)?);
    }
    let argv: &'static mut [*mut c_char] = Box::leak(
        args.into_iter()
            .map(CString::into_raw)
            .chain([ptr::null_mut()])
            .collect(),
    );
    let argc: &'static mut c_int = Box::leak(Box::new((argv.len() - 1) as c_int));
    let argv_ptr: &'static mut *mut *mut c_char = Box::leak(Box::new(argv.as_mut_ptr()));
    // SAFETY: plain MPI/PETSc start-up calls with valid out-pointers and a NUL-terminated argv.
    unsafe {
        let mut running: c_int = 0;
        check_mpi(ffi::MPI_Initialized(&mut running), "MPI_Initialized")?;
        if running == 0 {
            let mut provided: c_int = 0;
            let level = ffi::MPI_THREAD_SERIALIZED.0 as c_int;
            check_mpi(
                ffi::MPI_Init_thread(ptr::null_mut(), ptr::null_mut(), level, &mut provided),
                "MPI_Init_thread",
            )?;
            MPI_STARTED_HERE.store(true, Ordering::SeqCst);
        }
        check(ffi::PetscInitialize(
            argc,
            argv_ptr,
            ptr::null(),
            ptr::null(),
        ))?;
        check(ffi::PetscPushErrorHandler(
            Some(capture_error),
            ptr::null_mut(),
        ))?;
        let mut ranks: c_int = 0;
        check_mpi(
            ffi::MPI_Comm_size(ffi::PETSC_COMM_WORLD, &mut ranks),
            "MPI_Comm_size",
        )?;
        Ok(ranks as usize)
    }
}

/// Errors unless PETSc is initialised and not yet finalised.
pub(crate) fn ensure_running() -> Result<(), PetscError> {
    match INITIALIZED.get() {
        Some(Ok(_)) if !FINALIZED.load(Ordering::SeqCst) => Ok(()),
        Some(Ok(_)) => Err(PetscError::wrapper("PETSc has already been finalised")),
        Some(Err(e)) => Err(e.clone()),
        None => Err(PetscError::wrapper(
            "PETSc is not initialised; call solver::petsc::initialize first",
        )),
    }
}

/// Whether PETSc objects can still be destroyed (false after [`finalize`]).
pub(crate) fn running() -> bool {
    matches!(INITIALIZED.get(), Some(Ok(_))) && !FINALIZED.load(Ordering::SeqCst)
}

/// Finalises PETSc (printing `-log_view`, `-options_left` reports) and MPI, once, at the end of
/// the CLI. Drop every PETSc object first; objects dropped later are leaked. Not for tests.
pub fn finalize() -> Result<(), SolverError> {
    ensure_running()?;
    FINALIZED.store(true, Ordering::SeqCst);
    // SAFETY: PETSc is initialised and this runs once (FINALIZED guards it).
    unsafe {
        check(ffi::PetscPopErrorHandler())?;
        check(ffi::PetscFinalize())?;
        if MPI_STARTED_HERE.load(Ordering::SeqCst) {
            check_mpi(ffi::MPI_Finalize(), "MPI_Finalize")?;
        }
    }
    Ok(())
}

/// Sets `name` (with its leading `-`) in the global options database, e.g. `("-ksp_type", Some("cg"))`.
pub fn set_option(name: &str, value: Option<&str>) -> Result<(), SolverError> {
    ensure_running()?;
    let name = c_string(name)?;
    let value = value.map(c_string).transpose()?;
    // SAFETY: valid C strings; NULL options means the global database.
    check(unsafe {
        ffi::PetscOptionsSetValue(
            ptr::null_mut(),
            name.as_ptr(),
            value.as_ref().map_or(ptr::null(), |v| v.as_ptr()),
        )
    })?;
    Ok(())
}

/// Removes `name` (with its leading `-`) from the global options database.
pub fn clear_option(name: &str) -> Result<(), SolverError> {
    ensure_running()?;
    let name = c_string(name)?;
    // SAFETY: valid C string; NULL options means the global database.
    check(unsafe { ffi::PetscOptionsClearValue(ptr::null_mut(), name.as_ptr()) })?;
    Ok(())
}

/// Options in the database that nothing has read so far, as `-name value` (typos like
/// `-ksp_tpye cg` show up here). Call at the end of a run.
pub fn options_left() -> Result<Vec<String>, SolverError> {
    ensure_running()?;
    Ok(unused_options(ptr::null_mut())?
        .into_iter()
        .map(|(n, v)| v.map_or(n.clone(), |v| format!("{n} {v}")))
        .collect())
}

/// `(name with leading '-', value)` of every unused option of `options` (NULL: the global one).
fn unused_options(options: ffi::PetscOptions) -> Result<Vec<(String, Option<String>)>, PetscError> {
    let mut count: ffi::PetscInt = 0;
    let mut names: *mut *mut c_char = ptr::null_mut();
    let mut values: *mut *mut c_char = ptr::null_mut();
    // SAFETY: PetscOptionsLeftGet allocates `count` names and values, released by LeftRestore.
    unsafe {
        check(ffi::PetscOptionsLeftGet(
            options,
            &mut count,
            &mut names,
            &mut values,
        ))?;
        let mut out = Vec::with_capacity(count.max(0) as usize);
        for i in 0..count.max(0) as usize {
            let name = c_str(*names.add(i));
            let value = *values.add(i);
            let name = if name.starts_with('-') {
                name
            } else {
                format!("-{name}")
            };
            out.push((name, (!value.is_null()).then(|| c_str(value))));
        }
        check(ffi::PetscOptionsLeftRestore(
            options,
            &mut count,
            &mut names,
            &mut values,
        ))?;
        Ok(out)
    }
}

/// A private options database, destroyed on drop.
struct OptionsDb(ffi::PetscOptions);

impl Drop for OptionsDb {
    fn drop(&mut self) {
        // SAFETY: created by PetscOptionsCreate and destroyed once.
        unsafe { ffi::PetscOptionsDestroy(&mut self.0) };
    }
}

/// Adds the options of `text` (command-line syntax, parsed by PETSc) to the global database
/// *below* everything already there: an option already set (from `PETSC_OPTIONS` or the command
/// line) keeps its value. This gives the precedence scene < environment < command line.
/// Returns the names it set.
pub(crate) fn insert_with_lowest_precedence(text: &str) -> Result<Vec<String>, PetscError> {
    let mut inserted = vec![];
    if text.trim().is_empty() {
        return Ok(inserted);
    }
    let text = c_string(text)?;
    let mut db = OptionsDb(ptr::null_mut());
    // SAFETY: a fresh private database, filled from a valid C string.
    unsafe {
        check(ffi::PetscOptionsCreate(&mut db.0))?;
        check(ffi::PetscOptionsInsertString(db.0, text.as_ptr()))?;
    }
    for (name, value) in unused_options(db.0)? {
        let c_name = c_string(&name)?;
        let mut present = ffi::PetscBool::PETSC_FALSE;
        // SAFETY: valid C string; NULL means the global database.
        check(unsafe {
            ffi::PetscOptionsHasName(ptr::null_mut(), ptr::null(), c_name.as_ptr(), &mut present)
        })?;
        if present == ffi::PetscBool::PETSC_FALSE {
            let value = value.as_deref().map(c_string).transpose()?;
            // SAFETY: valid C strings; NULL means the global database.
            check(unsafe {
                ffi::PetscOptionsSetValue(
                    ptr::null_mut(),
                    c_name.as_ptr(),
                    value.as_ref().map_or(ptr::null(), |v| v.as_ptr()),
                )
            })?;
            inserted.push(name);
        }
    }
    Ok(inserted)
}

/// Is `name` (with its leading `-`) set in the global options database?
pub(crate) fn option_is_set(name: &str) -> Result<bool, SolverError> {
    let c_name = c_string(name)?;
    let mut present = ffi::PetscBool::PETSC_FALSE;
    // SAFETY: valid C string; NULL means the global database.
    check(unsafe {
        ffi::PetscOptionsHasName(ptr::null_mut(), ptr::null(), c_name.as_ptr(), &mut present)
    })?;
    Ok(present == ffi::PetscBool::PETSC_TRUE)
}

/// The value of `name` (with its leading `-`) in the global options database, if it is set
/// with one.
pub(crate) fn option_value(name: &str) -> Result<Option<String>, PetscError> {
    let c_name = c_string(name)?;
    let mut buf = vec![0 as c_char; 256];
    let mut set = ffi::PetscBool::PETSC_FALSE;
    // SAFETY: valid C string and a buffer of the length passed; NULL means the global database.
    check(unsafe {
        ffi::PetscOptionsGetString(
            ptr::null_mut(),
            ptr::null(),
            c_name.as_ptr(),
            buf.as_mut_ptr(),
            buf.len(),
            &mut set,
        )
    })?;
    if set == ffi::PetscBool::PETSC_FALSE {
        return Ok(None);
    }
    Ok(Some(c_str(buf.as_ptr())))
}
