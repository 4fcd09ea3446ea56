//! Shared helpers of the end-to-end tests in `tests/*.rs`: locating the `kneelog` binary
//! that `cargo test --workspace` built, and running it.

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Output, Stdio};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Path of the `kneelog` binary built by the same `cargo test` invocation.
///
/// Test executables live in `target/<profile>/deps/`; the binary sits one level up. Cargo
/// builds every binary of the workspace before it runs any test, so it is there when the
/// tests run under `cargo test --workspace`; `KNEELOG_BIN` overrides the lookup.
pub fn kneelog_bin() -> PathBuf {
    if let Some(p) = std::env::var_os("KNEELOG_BIN") {
        return PathBuf::from(p);
    }
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("target/<profile> directory");
    let bin = dir.join(format!("kneelog{}", std::env::consts::EXE_SUFFIX));
    assert!(
        bin.exists(),
        "{} not found: run the tests with `cargo test --workspace` (which builds the binary) or set KNEELOG_BIN",
        bin.display()
    );
    bin
}

/// Runs `kneelog` with `args`, returning its output (whatever the exit status).
pub fn kneelog(args: &[&str]) -> Output {
    Command::new(kneelog_bin())
        .args(args)
        .env("NO_COLOR", "1")
        .output()
        .expect("spawn kneelog")
}

/// Runs `kneelog` and panics with its stderr unless it succeeds; returns stdout.
pub fn kneelog_ok(args: &[&str]) -> String {
    let out = kneelog(args);
    assert!(
        out.status.success(),
        "kneelog {:?} failed ({}):\n{}",
        args,
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).expect("utf-8 stdout")
}

/// A path as a command-line argument (the tests' temporary paths are UTF-8).
pub fn arg(path: &Path) -> &str {
    path.to_str().expect("utf-8 path")
}

/// `kneelog record sim ARGS -o RAW`: a simulated session written to `raw`.
pub fn record_sim(raw: &Path, args: &[&str]) {
    let mut a = vec!["record", "sim"];
    a.extend_from_slice(args);
    a.extend(["-o", arg(raw)]);
    kneelog_ok(&a);
}

/// `kneelog eval --json FUSED`, parsed.
pub fn eval_json(fused: &Path) -> serde_json::Value {
    serde_json::from_str(&kneelog_ok(&["eval", "--json", arg(fused)])).expect("eval json")
}

/// Per trial (name, hy, g) against the simulator's truth: after a slip the reference
/// orientations keep the pre-slip mounting, so `theta_r` is no longer the knee angle.
pub fn trials_vs_truth(fused: &Path) -> Vec<(String, f64, f64)> {
    let v: serde_json::Value = eval_json(fused);
    v["trials"]
        .as_array()
        .expect("trials")
        .iter()
        .map(|t| {
            (
                t["name"].as_str().expect("name").to_string(),
                t["rmse_truth"]["hy"].as_f64().expect("hy"),
                t["rmse_truth"]["g"].as_f64().expect("g"),
            )
        })
        .collect()
}

/// `kneelog record sim --duration <seconds>s` into `dir/sim.mcap`: a session to replay.
pub fn sim_session(dir: &Path, seconds: u32) -> PathBuf {
    let p = dir.join("sim.mcap");
    record_sim(&p, &["--duration", &format!("{seconds}s")]);
    p
}

/// Spawns `kneelog record udp --bind 127.0.0.1:0 --quiet ARGS` (standard input piped,
/// standard output to `stdout`) and waits for its `recording on ADDR` line; returns the
/// child, that address and a thread collecting the rest of its stderr (so the child never
/// blocks on a full pipe).
pub fn spawn_recorder(
    args: &[&str],
    stdout: Stdio,
) -> (Child, SocketAddr, JoinHandle<Vec<String>>) {
    let mut child = Command::new(kneelog_bin())
        .args(["record", "udp", "--bind", "127.0.0.1:0", "--quiet"])
        .args(args)
        .stdin(Stdio::piped())
        .stderr(Stdio::piped())
        .stdout(stdout)
        .spawn()
        .expect("spawn kneelog record udp");
    let mut lines = BufReader::new(child.stderr.take().expect("stderr")).lines();
    let addr: SocketAddr = loop {
        let l = lines
            .next()
            .expect("the recorder ended before saying its address")
            .expect("stderr line");
        // "kneelog: recording on 127.0.0.1:PORT (receive buffer ...".
        if let Some(a) = l.split_whitespace().nth(3).and_then(|a| a.parse().ok())
            && l.contains("recording on")
        {
            break a;
        }
    };
    let rest = std::thread::spawn(move || lines.map_while(Result::ok).collect::<Vec<_>>());
    (child, addr, rest)
}

/// `kneelog replay SRC --to ADDR --speed SPEED`.
pub fn replay_to(src: &Path, addr: SocketAddr, speed: &str) {
    kneelog_ok(&[
        "replay",
        arg(src),
        "--to",
        &addr.to_string(),
        "--speed",
        speed,
    ]);
}

/// Waits for `child` to exit; past `limit` kills it and panics (a recorder that does not
/// stop).
pub fn wait_bounded(child: &mut Child, limit: Duration) -> ExitStatus {
    let t0 = Instant::now();
    loop {
        if let Some(s) = child.try_wait().expect("try_wait") {
            return s;
        }
        if t0.elapsed() > limit {
            let _ = child.kill();
            panic!("the recorder did not stop within {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Environment variable carrying the arguments (one per line) of the command that
/// [`peak_probe`] runs.
pub const PEAK_ARGS_VAR: &str = "KNEELOG_TEST_PEAK_ARGS";

/// The body of the ignored `damage::peak_probe` test: when run by [`kneelog_peak`] in a
/// process of its own, runs `kneelog` once and prints its exit code and peak resident
/// memory (the process's only child, so `RUSAGE_CHILDREN` is that command's alone).
pub fn peak_probe() {
    let Some(spec) = std::env::var_os(PEAK_ARGS_VAR) else {
        return;
    };
    let spec = spec.into_string().expect("utf-8 arguments");
    let args: Vec<&str> = spec.lines().collect();
    let out = kneelog(&args);
    let peak = nix::sys::resource::getrusage(nix::sys::resource::UsageWho::RUSAGE_CHILDREN)
        .expect("getrusage")
        .max_rss();
    println!(
        "PEAK_KIB={peak} CODE={}",
        out.status
            .code()
            .map_or("signal".to_string(), |c| c.to_string())
    );
    println!("STDERR_BEGIN");
    print!("{}", String::from_utf8_lossy(&out.stderr));
}

/// Runs `kneelog` with `args` in a fresh process (the test binary's ignored
/// `damage::peak_probe`) and returns its exit code (`None`: a signal), its stderr and its
/// peak resident memory, KiB: measured apart from the other tests' children.
pub fn kneelog_peak(args: &[&str]) -> (Option<i32>, String, u64) {
    let exe = std::env::current_exe().expect("test executable");
    let out = Command::new(exe)
        .args([
            "--exact",
            "damage::peak_probe",
            "--ignored",
            "--nocapture",
            "--test-threads=1",
        ])
        .env(PEAK_ARGS_VAR, args.join("\n"))
        .output()
        .expect("spawn the probe");
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    // The harness prints the test's name on the same line first.
    let line = text
        .lines()
        .find_map(|l| l.find("PEAK_KIB=").map(|i| &l[i..]))
        .unwrap_or_else(|| panic!("probe printed no figure: {text}"));
    let mut it = line.split_whitespace();
    let peak: u64 = it.next().and_then(|p| p[9..].parse().ok()).expect("peak");
    let code = it.next().and_then(|c| c[5..].parse().ok());
    let err = text
        .split_once("STDERR_BEGIN\n")
        .map_or(String::new(), |(_, e)| e.to_string());
    (code, err, peak)
}

/// The repository root (where `samples/` and `tests/data/` live).
pub fn repo_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("repo root")
        .to_path_buf()
}

/// The `rerun` CLI of rerun-sdk 0.36.3 (tests/python/requirements-rerun.txt):
/// `KNEELOG_RERUN_CLI`, else the checkout's tests/.venv-rerun, else `rerun` on PATH.
pub fn rerun_cli() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("KNEELOG_RERUN_CLI") {
        return Some(PathBuf::from(p));
    }
    let venv = repo_root().join("tests/.venv-rerun/bin/rerun");
    if venv.is_file() {
        return Some(venv);
    }
    std::env::var_os("PATH").and_then(|paths| {
        std::env::split_paths(&paths)
            .map(|d| d.join("rerun"))
            .find(|p| p.is_file())
    })
}
