//! Scene input that could hang or exhaust memory is refused quickly (issue 13): an endless
//! scene file, a particle cap raised past what the fill can do.

use std::io::Read;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Runs `mphflow args`, killing it after `limit`; returns (exit code, stdout, stderr). Fails the
/// test on a timeout or a panic.
fn mphflow_within(limit: Duration, args: &[&str]) -> (Option<i32>, String, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_mphflow"))
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start mphflow");
    let pipe = |mut r: Box<dyn Read + Send>| {
        std::thread::spawn(move || {
            let mut s = String::new();
            let _ = r.read_to_string(&mut s);
            s
        })
    };
    let out = pipe(Box::new(child.stdout.take().unwrap()));
    let err = pipe(Box::new(child.stderr.take().unwrap()));
    let start = Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if start.elapsed() > limit {
            child.kill().unwrap();
            child.wait().unwrap();
            panic!("mphflow {args:?} still ran after {limit:?}; killed");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let (out, err) = (out.join().unwrap(), err.join().unwrap());
    assert_ne!(
        status.code(),
        Some(101),
        "mphflow panicked: {args:?}\n{err}"
    );
    (status.code(), out, err)
}

#[cfg(unix)]
#[test]
fn an_endless_scene_file_is_refused_at_the_cap() {
    let (code, _, err) = mphflow_within(Duration::from_secs(20), &["check", "/dev/zero"]);
    assert!(code.is_some_and(|c| c != 0), "exit {code:?}: {err}");
    assert!(
        err.contains("/dev/zero: the scene file is larger than the cap of 16 MiB"),
        "{err}"
    );
}

/// A cap raised to 1e12 with a 2D spacing of 1e-5 (2e10 particles) or a 3D one of 2e-4 (3e10):
/// `check` answers at once with estimated counts and the memory, instead of counting every site.
#[test]
fn a_huge_raised_cap_gets_an_estimate_not_a_fill() {
    for (scene, spacing, fluid, wall) in [
        (
            "cases/bubble_rise.toml",
            "1e-5",
            "2.196e10 fluid",
            "2.400e6 wall",
        ),
        (
            "cases/bubble_rise_3d.toml",
            "2e-4",
            "3.227e10 fluid",
            "2.506e8 wall",
        ),
    ] {
        let spacing = format!("spacing={spacing}");
        let args = [
            "check",
            scene,
            "--set",
            "max_particles=1e12",
            "--set",
            &spacing,
        ];
        let (code, out, err) = mphflow_within(Duration::from_secs(20), &args);
        assert_eq!(code, Some(0), "{err}");
        assert!(
            out.contains(&format!(
                "({fluid}, {wall}), estimated from the shapes' volumes"
            )) && out.contains("not filled: the bounding boxes allow")
                && out.contains("above the 10000000 that `check` fills"),
            "{out}"
        );
        // tens of TiB: more than any machine this runs on
        let gib = out
            .split("MiB = ")
            .nth(1)
            .and_then(|s| s.split(" GiB").next())
            .and_then(|s| s.parse::<f64>().ok())
            .unwrap_or_else(|| panic!("no memory estimate in GiB:\n{out}"));
        assert!(gib > 1e4, "{out}");
        if cfg!(target_os = "linux") {
            assert!(
                out.contains("warning: the fill would be about")
                    && out.contains(&format!(
                        "needing about {gib:.1} GiB, more than this machine's"
                    )),
                "{out}"
            );
        }
    }
}
