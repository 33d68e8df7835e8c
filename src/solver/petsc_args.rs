//! Splits a process argv into the arguments clap parses and PETSc-style options.
//!
//! A PETSc option is a token with a single `-`, a letter and at least one more character
//! (`-ksp_type`, `-log_view`); `--long` flags and one-letter flags (`-h`) stay with clap, so clap
//! short flags cannot be combined (`-vv`). The token after a PETSc option is its value unless it
//! starts with `-` (numbers such as `-1e-3` are values) or ends in `.toml`. Everything after a
//! literal `--` goes to PETSc. PETSc options placed before a positional argument would swallow it
//! as a value: put them after the subcommand's arguments, or after `--`.

/// `(clap arguments starting with argv[0], PETSc options)`.
pub fn split_petsc_args(args: Vec<String>) -> (Vec<String>, Vec<String>) {
    let mut clap = Vec::new();
    let mut petsc = Vec::new();
    let mut tokens = args.into_iter().enumerate().peekable();
    while let Some((index, token)) = tokens.next() {
        if index > 0 && token == "--" {
            petsc.extend(tokens.map(|(_, t)| t));
            break;
        }
        if index == 0 || !is_petsc_option(&token) {
            clap.push(token);
            continue;
        }
        petsc.push(token);
        if let Some((_, value)) = tokens.next_if(|(_, next)| is_option_value(next)) {
            petsc.push(value);
        }
    }
    (clap, petsc)
}

fn is_petsc_option(token: &str) -> bool {
    let mut chars = token.chars();
    chars.next() == Some('-')
        && chars.next().is_some_and(|c| c.is_ascii_alphabetic())
        && chars.next().is_some()
}

fn is_option_value(token: &str) -> bool {
    (!token.starts_with('-') || token.parse::<f64>().is_ok()) && !token.ends_with(".toml")
}

#[cfg(test)]
mod tests {
    use super::split_petsc_args;

    fn split(line: &str) -> (String, String) {
        let (clap, petsc) = split_petsc_args(line.split_whitespace().map(String::from).collect());
        (clap.join(" "), petsc.join(" "))
    }

    #[test]
    fn petsc_options_and_values_leave_the_clap_arguments() {
        let (clap, petsc) =
            split("mphflow run cases/a.toml --out r -ksp_type cg -pc_type gamg -ksp_monitor -ksp_rtol 1e-10");
        assert_eq!(clap, "mphflow run cases/a.toml --out r");
        assert_eq!(
            petsc,
            "-ksp_type cg -pc_type gamg -ksp_monitor -ksp_rtol 1e-10"
        );
    }

    #[test]
    fn flags_without_values_keep_the_following_option() {
        let (clap, petsc) = split("mphflow run a.toml -ksp_monitor -log_view -options_left");
        assert_eq!(clap, "mphflow run a.toml");
        assert_eq!(petsc, "-ksp_monitor -log_view -options_left");
    }

    #[test]
    fn negative_numbers_are_values_and_short_and_long_flags_stay_with_clap() {
        let (clap, petsc) =
            split("mphflow -h run --steps 3 -ksp_atol -1e-3 -v -mat_shift -2 --out x");
        assert_eq!(clap, "mphflow -h run --steps 3 -v --out x");
        assert_eq!(petsc, "-ksp_atol -1e-3 -mat_shift -2");
    }

    #[test]
    fn a_toml_path_is_never_an_option_value() {
        let (clap, petsc) = split("mphflow -log_view run.toml --out r");
        assert_eq!(clap, "mphflow run.toml --out r");
        assert_eq!(petsc, "-log_view");
    }

    #[test]
    fn everything_after_double_dash_goes_to_petsc() {
        let (clap, petsc) = split("mphflow run a.toml --steps 10 -- -ksp_type cg --weird -x 5");
        assert_eq!(clap, "mphflow run a.toml --steps 10");
        assert_eq!(petsc, "-ksp_type cg --weird -x 5");
    }

    #[test]
    fn program_name_is_kept_even_if_it_looks_like_an_option() {
        let (clap, petsc) = split("-mphflow run");
        assert_eq!(clap, "-mphflow run");
        assert_eq!(petsc, "");
    }
}
