//! End to end: a sensor that turns about its segment's long axis mid-session leaves gravity
//! where it was while standing, so only the out-of-plane step watch of `--method kneelog`
//! sees it; the fused angle must then keep the pre-slip calibration instead of following
//! the slipped accelerometer below the goniometer.

use kneelog_tests::{arg as p, kneelog_ok, trials_vs_truth};

#[test]
fn a_slip_about_the_long_axis_of_the_shank_latches_and_the_angle_keeps_the_pre_slip_calibration() {
    let dir = tempfile::tempdir().expect("tempdir");
    let raw = dir.path().join("slip.raw.mcap");
    // The paper's protocol; the shank sensor turns 40 deg about the shank's long axis at
    // 136 s, between the second and the third walk.
    kneelog_ok(&["record", "sim", "--slip", "shank:40,0,0@136", "-o", p(&raw)]);
    let fused = dir.path().join("fused.mcap");
    kneelog_ok(&["fuse", p(&raw), "-o", p(&fused)]);
    let t = trials_vs_truth(&fused);
    assert_eq!(t.len(), 6);
    // Measured: walking 2-4 3.18, 3.09, 2.96 against the goniometer's 4.39, 4.82, 5.32.
    for (name, hy, g) in &t {
        assert!(*hy <= g + 0.1, "{name}: hy {hy:.2} vs g {g:.2}");
    }
    // Without the watch the step goes into the calibration: walking 2-4 5.38, 6.55, 7.28,
    // up to 2 deg worse than the goniometer.
    let params = dir.path().join("nostep.toml");
    std::fs::write(&params, "[kneelog.slip_step]\nenabled = false\n").expect("params");
    let off = dir.path().join("off.mcap");
    kneelog_ok(&["fuse", p(&raw), "-o", p(&off), "--params", p(&params)]);
    let worst = trials_vs_truth(&off)
        .iter()
        .map(|(_, hy, g)| hy - g)
        .fold(f64::MIN, f64::max);
    println!("without the step watch worst hy - g {worst:.2}");
    assert!(
        worst > 1.0,
        "without the step watch worst hy - g {worst:.2}"
    );
}
