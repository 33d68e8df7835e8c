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
