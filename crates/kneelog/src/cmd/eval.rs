//! `kneelog eval`: per-trial RMSE of the fused, goniometer-only and accelerometer-only angles
//! against the reference (and the truth, for simulated sessions), laid out like the paper's
//! Table 1.

use std::path::PathBuf;
use std::process::ExitCode;

use kneelog_pipeline::eval::{Against, Report, Rmse, evaluate_session, summarise};

/// Arguments of `kneelog eval`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Fused sessions (outputs of `kneelog fuse`), one per subject.
    #[arg(required = true)]
    pub files: Vec<PathBuf>,
    /// Print one JSON object instead of the table (documented in docs/cli.md).
    #[arg(long)]
    pub json: bool,
    /// What the primary table compares against.
    #[arg(long, value_enum, default_value_t = AgainstArg::Reference)]
    pub against: AgainstArg,
}

/// `--against`: the angle the estimates are compared with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum AgainstArg {
    /// theta_r: the reference IMUs (or the external reference channel), as in the paper.
    Reference,
    /// The simulator's true angle (simulated sessions only).
    Truth,
}

impl From<AgainstArg> for Against {
    fn from(a: AgainstArg) -> Self {
        match a {
            AgainstArg::Reference => Against::Reference,
            AgainstArg::Truth => Against::Truth,
        }
    }
}

fn cell(v: Option<f64>) -> String {
    v.map_or_else(|| "     -".to_string(), |x| format!("{x:6.2}"))
}

/// Renders the report as a Table 1 look-alike, ours beside the paper's.
pub fn render_table(r: &Report) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let target = match r.against {
        Against::Reference => "reference theta_r",
        Against::Truth => "simulator truth",
    };
    let mut methods: Vec<&str> = r
        .sessions
        .iter()
        .filter_map(|x| x.method.as_deref())
        .collect();
    methods.sort_unstable();
    methods.dedup();
    let _ = writeln!(
        s,
        "RMSE (deg) against the {target}, mean over {} session(s) (paper Eq. 29); fusion method: {}",
        r.sessions.len(),
        if methods.is_empty() {
            "unknown".to_string()
        } else {
            methods.join(", ")
        }
    );
    let _ = write!(s, "{:<18}", "");
    for t in &r.trials {
        let _ = write!(s, " {:>12}", t.name);
    }
    let _ = writeln!(s, " {:>8} {:>8}", "mean", "sd");
    type Pick = fn(&Rmse) -> Option<f64>;
    let rows: [(&str, Pick); 3] = [
        ("hy  (fused)", |x| x.hy),
        ("g   (goniometer)", |x| x.g),
        ("acc (accel.)", |x| x.acc),
    ];
    let has_gyro = r.trials.iter().any(|t| t.rmse.gyro.is_some());
    for (label, f) in rows {
        let _ = write!(s, "{label:<18}");
        for t in &r.trials {
            let _ = write!(s, " {:>12}", cell(f(&t.rmse)));
        }
        let _ = writeln!(s, " {:>8} {:>8}", cell(f(&r.mean)), cell(f(&r.sd)));
        let _ = write!(s, "{:<18}", "    paper");
        for t in &r.trials {
            let _ = write!(s, " {:>12}", cell(t.paper.as_ref().and_then(f)));
        }
        let _ = writeln!(
            s,
            " {:>8} {:>8}",
            cell(f(&r.paper_mean)),
            cell(f(&r.paper_sd))
        );
    }
    if has_gyro {
        // The IMU-only peer (no paper figures: the paper has no gyroscopes).
        let _ = write!(s, "{:<18}", "gyro (Seel 2014)");
        for t in &r.trials {
            let _ = write!(s, " {:>12}", cell(t.rmse.gyro));
        }
        let _ = writeln!(s, " {:>8} {:>8}", cell(r.mean.gyro), cell(r.sd.gyro));
    }
    let _ = write!(s, "{:<18}", "floor (const c)");
    for t in &r.trials {
        let _ = write!(s, " {:>12}", cell(t.constant_calibration_floor));
    }
    let _ = writeln!(
        s,
        "\n  (floor: best constant c1, c2 per trial against the reference, the limit of Eq. 3)"
    );
    if r.trials.iter().any(|t| t.acc_weight_mean.is_some()) {
        let _ = write!(s, "{:<18}", "acc weight (mean)");
        for t in &r.trials {
            let _ = write!(s, " {:>12}", cell(t.acc_weight_mean));
        }
        let _ = write!(s, "\n{:<18}", "  weight < 0.5 (%)");
        for t in &r.trials {
            let _ = write!(
                s,
                " {:>12}",
                cell(t.acc_weight_low_fraction.map(|f| 100.0 * f))
            );
        }
        let _ = writeln!(
            s,
            "\n  (acc weight: the consistency guard's trust in the accelerometer correction, 0..1)"
        );
    }
    // What fuse flagged comes first: the figures above rest on it.
    for sess in r.sessions.iter().filter(|x| x.quality.is_some()) {
        let _ = writeln!(
            s,
            "\nWarning: {} was fused with quality {}:",
            sess.subject,
            sess.quality.as_deref().unwrap_or_default()
        );
        for w in &sess.warnings {
            let _ = writeln!(s, "  - {w}");
        }
    }
    let _ = writeln!(
        s,
        "\nAlignment per session (deg; mis_S before -> after, Eq. 10-11):"
    );
    for sess in &r.sessions {
        let _ = write!(s, "  {:<6}", sess.subject);
        for a in &sess.alignment {
            let mis = match (a.mis_s_before, a.mis_s_after) {
                (Some(b), Some(af)) => format!("mis_S {b:.3} -> {af:.3}"),
                _ => "mis_S n/a".to_string(),
            };
            let _ = write!(
                s,
                "  {}: a {:7.2} b {:7.2} g {:7.2} {mis}",
                a.segment, a.alpha_deg, a.beta_deg, a.gamma_deg
            );
            if let (Some(t), Some(e)) = (a.truth_deg, a.truth_error_deg) {
                let _ = write!(
                    s,
                    " (truth a {:.2} b {:.2} g {:.2}; off by {e:.2})",
                    t[0], t[1], t[2]
                );
            }
        }
        if let Some(res) = sess.alignment_residual_rms {
            let _ = write!(s, "  residual {res:.3} m/s^2");
        }
        let _ = writeln!(s);
    }
    s
}

/// Runs `kneelog eval`.
pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let sessions = args
        .files
        .iter()
        .map(|f| evaluate_session(f))
        .collect::<Result<Vec<_>, _>>()?;
    for s in &sessions {
        for n in &s.reader_notes {
            crate::ui::warning!("{}: {n}", s.file);
        }
    }
    if args.against == AgainstArg::Truth
        && sessions
            .iter()
            .any(|s| s.trials.iter().any(|t| t.truth.is_none()))
    {
        return Err(crate::exit::coded(
            crate::exit::MISSING_INPUT,
            "--against truth: a session has no /truth/knee_angle channel (only simulated sessions do)",
        ));
    }
    let report = summarise(sessions, args.against.into());
    if args.json {
        crate::ui::out_line(&serde_json::to_string_pretty(&report)?)?;
    } else {
        crate::ui::out_line(render_table(&report).trim_end_matches('\n'))?;
    }
    Ok(ExitCode::SUCCESS)
}
