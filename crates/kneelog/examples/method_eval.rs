//! Compares `--method tognetti2015` and `--method kneelog` on raw simulated sessions:
//! per-trial RMSE of theta_hy against the reference-IMU angle theta_r.
//!
//! `cargo run --release -p kneelog --example method_eval -- [params.toml] s1.raw.mcap ...`
//! (a `.toml` argument replaces the default parameters of both methods).
//!
//! Diagnostics (environment): `DECOMP`, `ORACLE` (`=truth`), `TRACE`, `STATE` (see
//! docs/fusion.md); robustness of the gyro rate: `GYRO_BIAS_DEG_S=B` (extra shank gyro bias
//! on every axis and a 3 % thigh gyro scale error), `GYRO_LAG_FRAMES=K` (gyro samples K
//! frames late), `LAGEST` (print the estimated gyro lag); `ORACLE_BIAS` removes the
//! simulator's true accelerometer bias and scale (an upper bound for a bias calibration).

use kneelog_pipeline::labels;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use kneelog_fusion::goniometer::TwoPointCalibration;
use kneelog_fusion::method::{Method, MethodFuser};
use kneelog_fusion::params::Params;
use kneelog_fusion::pipeline::{self, FusedFrame, SensorFrame};
use kneelog_mcap::{AlignOptions, Aligner, EventKind, Filter, Frame, SessionReader, meta};
use kneelog_pipeline::fuse::calibration_records;
use kneelog_pipeline::fuse::read::to_sensor_frame;
use kneelog_pipeline::fuse::windows::event_window;
use nalgebra::Matrix3;
use rayon::prelude::*;

fn all_frames(reader: &SessionReader) -> anyhow::Result<(Vec<SensorFrame>, Vec<Option<f64>>)> {
    let mut aligner = Aligner::new(AlignOptions::default());
    let mut out = Vec::new();
    let mut truth = Vec::new();
    for s in reader.samples(&Filter::default())? {
        aligner.push(s?, &mut |f: Frame| {
            out.push(to_sensor_frame(&f));
            truth.push(f.truth_deg);
        });
    }
    aligner.finish(&mut |f: Frame| {
        out.push(to_sensor_frame(&f));
        truth.push(f.truth_deg);
    });
    Ok((out, truth))
}

struct Session {
    trials: Vec<(String, u64, u64)>,
    /// Per trial: (method -> RMSE).
    rmse: Vec<[f64; 3]>,
}

fn eval(path: &Path, params: &Params) -> anyhow::Result<Session> {
    let reader =
        SessionReader::open(path).with_context(|| format!("opening {}", path.display()))?;
    let (calib, reference_s) = calibration_records(&reader)?;
    let calib = calib.context("no goniometer calibration")?;
    let events = kneelog_mcap::events(&reader)?;
    let window_of = |label: &str| event_window(&events, label);
    let mut trials: Vec<(String, u64, u64)> = events
        .iter()
        .filter(|e| e.kind == EventKind::Begin && e.label.starts_with("trial:"))
        .filter_map(|e| window_of(&e.label).map(|w| (e.label.clone(), w.0, w.1)))
        .collect();
    trials.sort_by_key(|t| t.1);
    let (mut frames, truth) = all_frames(&reader)?;
    if let Some(b) = std::env::var("GYRO_BIAS_DEG_S")
        .ok()
        .and_then(|v| v.parse::<f64>().ok())
    {
        // Robustness check: a worse pocket gyro (extra bias on every shank axis, plus a 3 %
        // scale error on the thigh).
        for f in &mut frames {
            if let Some(g) = &mut f.gyro_shank {
                for v in g.iter_mut() {
                    *v += b.to_radians();
                }
            }
            if let Some(g) = &mut f.gyro_thigh {
                for v in g.iter_mut() {
                    *v *= 1.03;
                }
            }
        }
    }
    if let Some(k) = std::env::var("GYRO_LAG_FRAMES")
        .ok()
        .and_then(|v| v.parse::<usize>().ok())
    {
        // Robustness check: gyros k frames late against the goniometer (a clock offset).
        let g: Vec<_> = frames
            .iter()
            .map(|f| (f.gyro_thigh, f.gyro_shank))
            .collect();
        for (i, f) in frames.iter_mut().enumerate() {
            (f.gyro_thigh, f.gyro_shank) = g[i.saturating_sub(k)];
        }
    }
    if std::env::var("ORACLE_BIAS").is_ok() {
        // Diagnostic upper bound: remove the simulator's true accelerometer bias and scale.
        let tm = reader
            .metadata_record(meta::TRUTH)?
            .context("no truth metadata")?;
        let vec3 = |k: &str| -> anyhow::Result<[f64; 3]> {
            let v: Vec<f64> = tm
                .get(k)
                .context("truth key")?
                .split(',')
                .map(|x| x.trim().parse::<f64>())
                .collect::<Result<_, _>>()?;
            Ok([v[0], v[1], v[2]])
        };
        let (bt, st) = (vec3("thigh_accel_bias_m_s2")?, vec3("thigh_accel_scale")?);
        let (bs, ss) = (vec3("shank_accel_bias_m_s2")?, vec3("shank_accel_scale")?);
        let fix = |a: &mut Option<[f64; 3]>, b: [f64; 3], s: [f64; 3]| {
            if let Some(a) = a {
                for i in 0..3 {
                    a[i] = (a[i] - b[i]) / s[i];
                }
            }
        };
        for f in &mut frames {
            fix(&mut f.acc_thigh, bt, st);
            fix(&mut f.acc_shank, bs, ss);
        }
    }
    let sw = window_of(labels::STATIC_STAND).context("static window")?;
    let fw = window_of(labels::CALIBRATION_FLEXIONS).context("flexion window")?;
    let in_w = |w: (u64, u64)| -> Vec<SensorFrame> {
        frames
            .iter()
            .filter(|f| f.t_ns >= w.0 && f.t_ns < w.1)
            .copied()
            .collect()
    };
    let alignment = pipeline::align(&in_w(sw), &in_w(fw), &calib, params)?;
    if std::env::var("ORACLE").is_ok() {
        oracle(
            &frames,
            &truth,
            &calib,
            &alignment,
            reference_s,
            params,
            &trials,
        )?;
    }
    let mut rmse = vec![[0.0; 3]; trials.len()];
    for (mi, method) in [Method::Tognetti2015, Method::Kneelog]
        .into_iter()
        .enumerate()
    {
        let mut fuser = MethodFuser::new(method, &alignment, &calib, params, reference_s)?;
        let mut out: Vec<FusedFrame> = Vec::with_capacity(frames.len());
        let mut ti_next = 0;
        let trace = std::env::var("TRACE").is_ok();
        for f in &frames {
            fuser.push(f, &mut out);
            if let (MethodFuser::Kneelog(k), true) = (&fuser, trace)
                && ti_next < trials.len()
                && f.t_ns >= trials[ti_next].2
            {
                let x = k.forward_state();
                eprintln!(
                    "TRACE {} {:>14} x = {:.3?}",
                    path.display(),
                    trials[ti_next].0,
                    x.as_slice()
                );
                ti_next += 1;
            }
        }
        fuser.finish(&mut out);
        if let (MethodFuser::Kneelog(k), true) = (&fuser, std::env::var("LAGEST").is_ok()) {
            eprintln!(
                "{}: gyro lag {:.1} ms",
                path.display(),
                k.gyro_lag_s().unwrap_or(f64::NAN) * 1e3
            );
        }
        if let (MethodFuser::Kneelog(k), true) = (&fuser, std::env::var("STATE").is_ok()) {
            let x = k.forward_state();
            let truth = reader
                .metadata()?
                .into_iter()
                .flat_map(|(_, m)| m.into_iter())
                .filter(|(k, _)| k.starts_with("gonio_"))
                .map(|(k, v)| format!("{k}={v}"))
                .collect::<Vec<_>>()
                .join(" ");
            eprintln!(
                "{}: final x = {:.4?}  truth: {truth}",
                path.display(),
                x.as_slice()
            );
        }
        anyhow::ensure!(
            out.len() == frames.len(),
            "{method}: {} frames out of {}",
            out.len(),
            frames.len()
        );
        for (a, b) in out.iter().zip(&frames) {
            anyhow::ensure!(a.t_ns == b.t_ns, "{method}: frame order changed");
        }
        if std::env::var("DECOMP").is_ok() {
            decompose(&path.display().to_string(), method, &out, &truth, &trials);
        }
        let mut acc = vec![(0.0f64, 0usize, 0.0f64); trials.len()];
        for o in &out {
            if let Some(ti) = trials.iter().position(|t| o.t_ns >= t.1 && o.t_ns < t.2) {
                if let (Some(h), Some(r)) = (o.theta_hy_deg, o.theta_r_deg) {
                    acc[ti].0 += (h - r).powi(2);
                    acc[ti].1 += 1;
                }
                if let (0, Some(g), Some(r)) = (mi, o.theta_g_deg, o.theta_r_deg) {
                    acc[ti].2 += (g - r).powi(2);
                }
            }
        }
        for (ti, a) in acc.iter().enumerate() {
            rmse[ti][mi] = (a.0 / a.1.max(1) as f64).sqrt();
            if mi == 0 {
                rmse[ti][2] = (a.2 / a.1.max(1) as f64).sqrt();
            }
        }
    }
    Ok(Session { trials, rmse })
}

fn main() -> anyhow::Result<()> {
    let mut params = Params::default();
    let mut files: Vec<PathBuf> = Vec::new();
    for a in std::env::args().skip(1) {
        if a.ends_with(".toml") {
            params = Params::from_toml_str(&std::fs::read_to_string(&a)?)?;
        } else {
            files.push(a.into());
        }
    }
    anyhow::ensure!(
        !files.is_empty(),
        "usage: method_eval [params.toml] SESSION.raw.mcap..."
    );
    let results: Vec<anyhow::Result<Session>> =
        files.par_iter().map(|f| eval(f, &params)).collect();
    // trial -> per method list of RMSEs over subjects
    let mut table: BTreeMap<(u64, String), Vec<[f64; 3]>> = BTreeMap::new();
    let mut order: Vec<String> = Vec::new();
    for (f, r) in files.iter().zip(results) {
        let s = r.with_context(|| format!("{}", f.display()))?;
        print!(
            "{:>24}",
            f.file_name()
                .map_or(String::new(), |n| n.to_string_lossy().into())
        );
        for (t, v) in s.trials.iter().zip(&s.rmse) {
            print!(
                "  {}: {:.2}/{:.2}",
                t.0.trim_start_matches("trial:"),
                v[0],
                v[1]
            );
            if !order.contains(&t.0) {
                order.push(t.0.clone());
            }
            let i = order.iter().position(|o| o == &t.0).unwrap_or(0) as u64;
            table.entry((i, t.0.clone())).or_default().push(*v);
        }
        println!();
    }
    println!(
        "\n| method | {} | mean |",
        order
            .iter()
            .map(|o| o.trim_start_matches("trial:"))
            .collect::<Vec<_>>()
            .join(" | ")
    );
    for (mi, name) in ["tognetti2015 (hy)", "kneelog (hy)", "goniometer g"]
        .iter()
        .enumerate()
    {
        let means: Vec<f64> = table
            .values()
            .map(|v| v.iter().map(|x| x[mi]).sum::<f64>() / v.len() as f64)
            .collect();
        let mean = means.iter().sum::<f64>() / means.len().max(1) as f64;
        println!(
            "| {name} | {} | {mean:.2} |",
            means
                .iter()
                .map(|m| format!("{m:.2}"))
                .collect::<Vec<_>>()
                .join(" | ")
        );
    }
    let worst = table
        .values()
        .flat_map(|v| v.iter().map(|x| x[1] - x[0]))
        .fold(f64::NEG_INFINITY, f64::max);
    println!("worst per-subject-trial (kneelog - paper): {worst:+.2} deg");
    Ok(())
}

/// Least-squares floor of regressor sets per trial (diagnostic).
fn oracle(
    frames: &[SensorFrame],
    truth: &[Option<f64>],
    calib: &TwoPointCalibration,
    alignment: &pipeline::AlignmentResult,
    reference_s: Option<(Matrix3<f64>, Matrix3<f64>)>,
    params: &Params,
    trials: &[(String, u64, u64)],
) -> anyhow::Result<()> {
    let mut p = params.clone();
    p.kneelog.smoother = false;
    let mut fuser = kneelog_fusion::KneelogFuser::new(alignment, calib, &p, reference_s)?;
    let mut rows: Vec<(u64, [f64; kneelog_fusion::method::N_STATES], f64)> = Vec::new();
    let mut out = Vec::new();
    let by_t: std::collections::HashMap<u64, f64> = frames
        .iter()
        .zip(truth)
        .filter_map(|(f, t)| t.map(|t| (f.t_ns, t)))
        .collect();
    let vs_truth = std::env::var("ORACLE").is_ok_and(|v| v == "truth");
    for f in frames {
        fuser.push(f, &mut out);
        for o in out.drain(..) {
            let target = if vs_truth {
                by_t.get(&o.t_ns).copied()
            } else {
                o.theta_r_deg
            };
            if let (Some(phi), Some(r)) = (fuser.last_regressor(o.t_ns), target) {
                rows.push((o.t_ns, phi, r));
            }
        }
    }
    let sets: [(&str, &[usize]); 5] = [
        ("c1c2", &[0, 1]),
        ("+h", &[0, 1, 2]),
        ("+h+k", &[0, 1, 2, 3]),
        ("+h+k+a", &[0, 1, 2, 3, 4]),
        ("+k+a", &[0, 1, 3, 4]),
    ];
    for t in trials {
        let sel: Vec<_> = rows.iter().filter(|r| r.0 >= t.1 && r.0 < t.2).collect();
        print!("  oracle {:>16}", t.0);
        for (name, idx) in sets {
            let n = idx.len();
            let mut a = nalgebra::DMatrix::<f64>::zeros(sel.len(), n);
            let mut b = nalgebra::DVector::<f64>::zeros(sel.len());
            for (i, r) in sel.iter().enumerate() {
                for (j, &k) in idx.iter().enumerate() {
                    a[(i, j)] = r.1[k];
                }
                b[i] = r.2;
            }
            let x = a
                .clone()
                .svd(true, true)
                .solve(&b, 1e-12)
                .map_err(anyhow::Error::msg)?;
            let res = (&a * &x - &b).norm() / (sel.len().max(1) as f64).sqrt();
            print!("  {name}: {res:.2}");
        }
        println!();
    }
    Ok(())
}

/// Least-squares fit of `y` on the columns of `a`; returns (coefficients, fitted values).
fn lsq(a: &nalgebra::DMatrix<f64>, y: &nalgebra::DVector<f64>) -> nalgebra::DVector<f64> {
    let x = a
        .clone()
        .svd(true, true)
        .solve(y, 1e-12)
        .unwrap_or_else(|_| nalgebra::DVector::zeros(a.ncols()));
    a * x
}

fn rms(v: &[f64]) -> f64 {
    (v.iter().map(|x| x * x).sum::<f64>() / v.len().max(1) as f64).sqrt()
}

/// Centred moving average over +-`h` samples.
fn moving_average(v: &[f64], h: usize) -> Vec<f64> {
    (0..v.len())
        .map(|i| {
            let lo = i.saturating_sub(h);
            let hi = (i + h).min(v.len() - 1);
            v[lo..=hi].iter().sum::<f64>() / (hi - lo + 1) as f64
        })
        .collect()
}

/// Error decomposition per trial (diagnostic): sequential least-squares parts of
/// e = theta_hy - theta_r (offset, scale, direction-dependent, slow, fast) and theta_r vs truth.
fn decompose(
    name: &str,
    method: Method,
    out: &[FusedFrame],
    truth: &[Option<f64>],
    trials: &[(String, u64, u64)],
) {
    // The band's own zero: accelerometer angle minus truth over the static stand (1-9 s).
    let t0 = out.first().map_or(0, |o| o.t_ns);
    let (mut zsum, mut zn) = (0.0, 0usize);
    for (o, tt) in out.iter().zip(truth) {
        let ts = (o.t_ns - t0) as f64 * 1e-9;
        if let (Some(a), Some(x), true) = (o.theta_acc_deg, *tt, (1.0..9.0).contains(&ts)) {
            zsum += a - x;
            zn += 1;
        }
    }
    let zero = zsum / zn.max(1) as f64;
    for t in trials {
        let mut hy = Vec::new();
        let mut r = Vec::new();
        let mut tr = Vec::new();
        let mut acc_r = (0.0f64, 0usize);
        for (o, tt) in out.iter().zip(truth) {
            if let (Some(a), Some(rr), true) = (
                o.theta_acc_deg,
                o.theta_r_deg,
                o.t_ns >= t.1 && o.t_ns < t.2,
            ) {
                acc_r.0 += a - rr;
                acc_r.1 += 1;
            }
            if o.t_ns < t.1 || o.t_ns >= t.2 {
                continue;
            }
            if let (Some(h), Some(rr), Some(x)) = (o.theta_hy_deg, o.theta_r_deg, *tt) {
                hy.push(h);
                r.push(rr);
                tr.push(x);
            }
        }
        let n = hy.len();
        if n < 200 {
            continue;
        }
        // Direction of motion from the truth (hysteresis shape), with a 1 deg reversal.
        let mut dir = vec![0.0; n];
        let (mut d, mut ext) = (1.0f64, tr[0]);
        for i in 0..n {
            let y = tr[i];
            if d > 0.0 && y > ext || d < 0.0 && y < ext {
                ext = y;
            }
            if d > 0.0 && y < ext - 1.0 {
                d = -1.0;
                ext = y;
            } else if d < 0.0 && y > ext + 1.0 {
                d = 1.0;
                ext = y;
            }
            dir[i] = d;
        }
        // Error vs truth (offset removed) binned by the truth's speed.
        let et0: Vec<f64> = hy.iter().zip(&tr).map(|(a, b)| a - b).collect();
        let m0 = et0.iter().sum::<f64>() / n as f64;
        let mut bins = [(0.0f64, 0usize); 4];
        for i in 1..n - 1 {
            let v = (tr[i + 1] - tr[i - 1]).abs() / 0.02;
            let b = if v < 20.0 {
                0
            } else if v < 100.0 {
                1
            } else if v < 200.0 {
                2
            } else {
                3
            };
            bins[b].0 += (et0[i] - m0).powi(2);
            bins[b].1 += 1;
        }
        let bin_txt: Vec<String> = bins
            .iter()
            .map(|b| {
                format!(
                    "{:.2}@{:.0}%",
                    (b.0 / b.1.max(1) as f64).sqrt(),
                    100.0 * b.1 as f64 / n as f64
                )
            })
            .collect();
        let e: Vec<f64> = hy.iter().zip(&r).map(|(a, b)| a - b).collect();
        let total = rms(&e);
        // Coefficients of e on [dir, truth rate, 1]: effective missing half width and lag.
        let vel: Vec<f64> = (0..n)
            .map(|i| (tr[(i + 1).min(n - 1)] - tr[i.saturating_sub(1)]) / 0.02)
            .collect();
        let a3 = nalgebra::DMatrix::from_fn(n, 3, |i, j| match j {
            0 => dir[i],
            1 => vel[i],
            _ => 1.0,
        });
        let coef = a3
            .clone()
            .svd(true, true)
            .solve(&nalgebra::DVector::from_vec(e.clone()), 1e-12)
            .unwrap_or_else(|_| nalgebra::DVector::zeros(3));
        let fit3 = rms((&a3 * &coef - nalgebra::DVector::from_element(n, coef[2])).as_slice());
        let mean = e.iter().sum::<f64>() / n as f64;
        let y = nalgebra::DVector::from_vec(e.iter().map(|x| x - mean).collect());
        let rbar = r.iter().sum::<f64>() / n as f64;
        let a = nalgebra::DMatrix::from_fn(n, 1, |i, _| r[i] - rbar);
        let f_scale = lsq(&a, &y);
        let y1 = &y - &f_scale;
        let a = nalgebra::DMatrix::from_fn(n, 2, |i, j| if j == 0 { dir[i] } else { 1.0 });
        let f_h = lsq(&a, &y1);
        let y2: Vec<f64> = (&y1 - &f_h).iter().copied().collect();
        let slow = moving_average(&y2, 100);
        let fast: Vec<f64> = y2.iter().zip(&slow).map(|(a, b)| a - b).collect();
        let er: Vec<f64> = r.iter().zip(&tr).map(|(a, b)| a - b).collect();
        let er_mean = er.iter().sum::<f64>() / n as f64;
        let er_sd = rms(&er.iter().map(|x| x - er_mean).collect::<Vec<_>>());
        // Best affine map of the truth onto theta_r: the error any truth-perfect method keeps.
        let a = nalgebra::DMatrix::from_fn(n, 2, |i, j| if j == 0 { tr[i] } else { 1.0 });
        let rv = nalgebra::DVector::from_vec(r.clone());
        let aff = (&rv - lsq(&a, &rv)).norm() / (n as f64).sqrt();
        let floor_zero = rms(&tr
            .iter()
            .zip(&r)
            .map(|(x, rr)| x + zero - rr)
            .collect::<Vec<_>>());
        let own = rms(&hy
            .iter()
            .zip(&tr)
            .map(|(h, x)| h - x - zero)
            .collect::<Vec<_>>());
        println!(
            "FLOOR {name} {method} {:>14} band zero {zero:+.2} truth+zero vs r {floor_zero:.2} hy vs truth+zero {own:.2}",
            t.0.trim_start_matches("trial:")
        );
        let et: Vec<f64> = hy.iter().zip(&tr).map(|(a, b)| a - b).collect();
        let et_mean = et.iter().sum::<f64>() / n as f64;
        let et_sd = rms(&et.iter().map(|x| x - et_mean).collect::<Vec<_>>());
        println!(
            "DECOMP {name} {method} {:>14} rmse {total:.2} | offset {:.2} scale {:.2} hyst {:.2} slow {:.2} fast {:.2} | r-truth mean {er_mean:+.2} sd {er_sd:.2} affine {aff:.2} | hy-truth mean {et_mean:+.2} sd {et_sd:.2} | by speed <20,<100,<200,>200: {} | acc-r mean {:+.2} | e~dir {:+.2} deg + rate {:+.1} ms (rms {:.2})",
            t.0.trim_start_matches("trial:"),
            mean.abs(),
            rms(f_scale.as_slice()),
            rms(f_h.as_slice()),
            rms(&slow),
            rms(&fast),
            bin_txt.join(" "),
            acc_r.0 / acc_r.1.max(1) as f64,
            coef[0],
            coef[1] * 1e3,
            fit3,
        );
    }
}
