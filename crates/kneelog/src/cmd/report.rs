//! `kneelog report FILE -o report.html`: one self-contained HTML page per fused session for
//! clinicians (docs/report.md).
//!
//! The figures come from [`kneelog_pipeline::report::analyse`]; this module only renders
//! them. Plots are inline SVG drawn with `plotters`; the page loads nothing else. Same file
//! in, same bytes out: nothing depends on the clock or on map order.

mod day;
mod gait;
mod style;

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use kneelog_mcap::meta;
use kneelog_pipeline::report::{
    ACC, G, GAP_PERIODS, HY, MinMaxSeries, R, ReportData, ReportOptions, STRIDE_MIN_SEPARATION_NS,
    STRIDE_PEAK_DEG, Trial, Warning, analyse, mis_deg,
};
use kneelog_pipeline::utc::utc_string;
use kneelog_schema::Alignment;
use plotters::prelude::*;

pub use kneelog_pipeline::report::{
    DEFAULT_MAX_GATED_PERCENT, DEFAULT_MAX_RMSE_DEG, DEFAULT_MAX_TILT_DEG,
};

/// Arguments of `kneelog report`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Fused session (output of `kneelog fuse`).
    pub file: PathBuf,
    /// HTML file to write (`-`: standard output).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Print what was written as one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
    /// Health-monitor tilt above which a window is flagged, degrees.
    #[arg(long, default_value_t = DEFAULT_MAX_TILT_DEG)]
    pub max_tilt_deg: f64,
    /// Share of gated measurement updates in a trial above which it is flagged, percent.
    #[arg(long, default_value_t = DEFAULT_MAX_GATED_PERCENT)]
    pub max_gated_percent: f64,
    /// RMSE of theta_hy against the reference above which a trial is flagged, degrees.
    #[arg(long, default_value_t = DEFAULT_MAX_RMSE_DEG)]
    pub max_rmse_deg: f64,
}

impl Args {
    /// The arguments `kneelog report FILE -o OUTPUT` gets with every threshold at its default.
    pub fn with_defaults(file: PathBuf, output: PathBuf) -> Self {
        Self {
            file,
            output,
            max_tilt_deg: DEFAULT_MAX_TILT_DEG,
            max_gated_percent: DEFAULT_MAX_GATED_PERCENT,
            max_rmse_deg: DEFAULT_MAX_RMSE_DEG,
            json: false,
        }
    }

    /// The thresholds, for the pipeline.
    fn options(&self) -> ReportOptions {
        ReportOptions {
            max_tilt_deg: self.max_tilt_deg,
            max_gated_percent: self.max_gated_percent,
            max_rmse_deg: self.max_rmse_deg,
        }
    }
}

fn esc(s: &str) -> String {
    let mut o = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => o.push_str("&amp;"),
            '<' => o.push_str("&lt;"),
            '>' => o.push_str("&gt;"),
            '"' => o.push_str("&quot;"),
            '\'' => o.push_str("&#39;"),
            c => o.push(c),
        }
    }
    o
}

/// `x` with `digits` decimals; a value that rounds to zero prints without a sign ("-0.0"
/// reads as a negative angle).
fn fixed(x: f64, digits: usize) -> String {
    let s = format!("{x:.digits$}");
    if s.starts_with('-') && s[1..].chars().all(|c| c == '0' || c == '.') {
        s[1..].to_owned()
    } else {
        s
    }
}

fn f1(v: Option<f64>) -> String {
    v.map_or_else(|| "&ndash;".to_string(), |x| fixed(x, 1))
}

fn f2(v: Option<f64>) -> String {
    v.map_or_else(|| "&ndash;".to_string(), |x| fixed(x, 2))
}

/// Room right of the plot area, px: the last x tick label is centred on the axis end.
const RIGHT_MARGIN_PX: u32 = 24;

/// What one plot shows.
struct Plot<'a> {
    title: &'a str,
    size: (u32, u32),
    x_max: f64,
    y: (f64, f64),
    /// Series, which of [`style::SERIES`] it is, and whether it is drawn thin.
    series: &'a [(&'a MinMaxSeries, usize, bool)],
    x_desc: &'a str,
    /// Shaded time spans with a label (the trials on the overview).
    bands: &'a [(f64, f64, String)],
}

/// Draws one plot, series clipped to its y range; returns inline SVG.
fn plot_svg(p: &Plot<'_>) -> anyhow::Result<String> {
    let Plot {
        title,
        size,
        x_max,
        y,
        series,
        x_desc,
        bands,
    } = *p;
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, size).into_drawing_area();
        root.fill(&WHITE)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 16))
            .margin(8)
            .margin_right(RIGHT_MARGIN_PX)
            .x_label_area_size(40)
            .y_label_area_size(52)
            .build_cartesian_2d(0.0..x_max.max(1e-3), y.0..y.1)?;
        chart
            .configure_mesh()
            .x_desc(x_desc)
            .x_label_formatter(&|x| style::tick(*x))
            .y_label_formatter(&|y| style::tick(*y))
            .y_desc("Knee flexion (deg)")
            .label_style(("sans-serif", 13))
            .axis_desc_style(("sans-serif", 14))
            .light_line_style(RGBColor(238, 238, 238))
            .bold_line_style(RGBColor(210, 210, 210))
            .draw()?;
        for (i, (a, b, label)) in bands.iter().enumerate() {
            let shade = if i % 2 == 0 {
                RGBColor(255, 236, 200)
            } else {
                RGBColor(220, 235, 250)
            };
            chart.draw_series(std::iter::once(Rectangle::new(
                [(*a, y.0), (*b, y.1)],
                shade.filled(),
            )))?;
            chart.draw_series(std::iter::once(Text::new(
                label.clone(),
                (*a, y.1 - (y.1 - y.0) * 0.04),
                ("sans-serif", 11),
            )))?;
        }
        for &(s, which, thin) in series {
            let style = ShapeStyle {
                color: style::SERIES[which].color.to_rgba(),
                filled: false,
                stroke_width: if thin { 1 } else { 2 },
            };
            let lines: Vec<Vec<(f64, f64)>> = s
                .polylines()
                .into_iter()
                .map(|l| l.into_iter().map(|(x, v)| (x, v.clamp(y.0, y.1))).collect())
                .collect();
            chart.draw_series(lines.into_iter().map(|l| PathElement::new(l, style)))?;
        }
        root.present()?;
    }
    // Drop the XML prolog so the SVG can sit inside the HTML.
    let svg = match svg.find("<svg") {
        Some(i) => &svg[i..],
        None => &svg,
    };
    Ok(style::dash_lines(svg))
}

/// Runs `kneelog report`.
pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let staged = kneelog_pipeline::output::Staged::new_text(&args.output, &[&args.file])?;
    super::shared::refuse_json_on_stdout(&staged, args.json)?;
    let html = render(&args.file, &args)?;
    std::fs::write(staged.path(), html.as_bytes())
        .with_context(|| format!("writing {}", args.output.display()))?;
    staged.commit()?;
    crate::ui::say!("wrote {} ({} bytes)", args.output.display(), html.len());
    if args.json {
        println!(
            "{}",
            serde_json::json!({"output": args.output.display().to_string(), "bytes": html.len()})
        );
    }
    Ok(ExitCode::SUCCESS)
}

/// Builds the whole HTML page for one fused session.
pub fn render(path: &Path, args: &Args) -> anyhow::Result<String> {
    let data = analyse(path, &args.options())?;
    let file_name = path.file_name().map_or_else(
        || path.display().to_string(),
        |f| f.to_string_lossy().to_string(),
    );
    let mut h = head(&data, &file_name);
    warnings_section(&mut h, &data);
    summary_section(&mut h, &data);
    alignment_section(&mut h, &data);
    overview_section(&mut h, &data)?;
    h.push_str("<section id=\"trials\"><h2>Trials</h2>\n");
    for tr in &data.trials {
        trial_section(&mut h, &data, tr)?;
    }
    h.push_str("</section>\n");
    if let Some(e) = &data.eval {
        gait::gait_section(&mut h, &e.gait)?;
        day::day_section(&mut h, e.day.as_ref())?;
    }
    let _ = writeln!(
        h,
        "<section id=\"methods\"><h2>About the angles</h2><div class=\"note\">θhy: goniometer across the knee corrected on line by the two accelerometers (Kalman filter of Tognetti et al., Sensors 2015). θg: goniometer with its bench calibration only. θacc: accelerometers only (sensitive to walking accelerations). θr: reference angle from the reference IMUs. All angles in degrees, 0° = knee straight, positive in flexion. Plots show the minimum and maximum per pixel, so no peak is lost on long recordings. Generated by kneelog {}.</div></section>\n</body>\n</html>",
        env!("CARGO_PKG_VERSION")
    );
    Ok(h)
}

/// The page up to the title and the recording's line.
fn head(data: &ReportData, file_name: &str) -> String {
    let get = |k: &str| data.session_value(k);
    let subject = get(meta::session::SUBJECT).unwrap_or("unknown");
    let side = get(meta::session::SIDE).unwrap_or("unknown");
    let (t0, span_s) = (data.t0_ns, data.span_s);
    let mut h = String::new();
    let _ = write!(
        h,
        r#"<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>Knee flexion report: subject {subj}, {side} knee</title>
<style>
body {{ font-family: "DejaVu Sans", Arial, sans-serif; margin: 24px 40px; color: #222; max-width: 1200px; }}
h1 {{ font-size: 26px; margin: 0 0 4px 0; }}
h2 {{ font-size: 19px; margin: 26px 0 8px 0; border-bottom: 2px solid #1f77b4; padding-bottom: 3px; }}
h3 {{ font-size: 16px; margin: 18px 0 4px 0; }}
.meta {{ color: #555; font-size: 14px; margin-bottom: 14px; }}
table {{ border-collapse: collapse; font-size: 14px; }}
th, td {{ border: 1px solid #ccc; padding: 4px 9px; text-align: right; }}
th {{ background: #eef3f8; }}
td.name, th.name {{ text-align: left; }}
.box {{ border-radius: 6px; padding: 10px 16px; margin: 10px 0; font-size: 14px; }}
.warn {{ background: #fff4d6; border: 2px solid #e0a800; }}
.ok {{ background: #e6f5e6; border: 2px solid #3c9a3c; }}
.box ul {{ margin: 4px 0; padding-left: 22px; }}
.note {{ color: #555; font-size: 13px; margin-top: 6px; }}
.plots {{ display: flex; gap: 8px; flex-wrap: wrap; }}
.legend {{ font-size: 13px; margin: 6px 0 2px 0; }}
.legend span {{ margin-right: 18px; white-space: nowrap; }}
.legend i {{ display: inline-block; width: 30px; vertical-align: middle; margin-right: 6px; }}
.stats {{ font-size: 14px; color: #333; }}
</style>
</head>
<body>
<h1>Knee flexion report: subject {subj}, {side} knee</h1>
<div class="meta">Recorded {when} &middot; {span:.1} s &middot; protocol {proto} &middot; source {source} &middot; file {file}</div>
"#,
        subj = esc(subject),
        side = esc(side),
        when = esc(&utc_string(t0)),
        span = span_s,
        proto = esc(get(meta::session::PROTOCOL).unwrap_or("unknown")),
        source = esc(get(meta::session::SOURCE).unwrap_or("unknown")),
        file = esc(file_name),
    );

    h
}

/// `, …` when a list shows fewer items than there are.
fn more(count: u64, listed: usize) -> &'static str {
    if count as usize > listed {
        ", &hellip;"
    } else {
        ""
    }
}

/// One warning as HTML (a list item's content).
fn warning_html(w: &Warning) -> String {
    match w {
        Warning::EvalUnavailable(e) => format!("RMSE figures unavailable: {}", esc(e)),
        Warning::FileCheck {
            failed,
            code,
            message,
        } => {
            let sev = if *failed {
                "File check failed"
            } else {
                "File check"
            };
            format!("{sev} ({}): {}", esc(code), esc(message))
        }
        Warning::FindingsNotListed(n) => {
            format!("{n} more file findings not listed (run <code>kneelog doctor</code>).")
        }
        Warning::DoctorFailed(e) => format!("File check could not run: {}", esc(e)),
        Warning::Truncated(off) => {
            format!("The file is truncated at byte {off}; the report covers what precedes it.")
        }
        Warning::UnendedTrial { name, start_s } => format!(
            "Trial <b>{}</b> begins at {start_s:.1} s but never ends; it is not analysed.",
            esc(name)
        ),
        Warning::NoTrials => "No trials are marked in /events (begin/end <code>trial:&lt;name&gt;</code>); only the session overview is shown.".to_string(),
        Warning::NoAlignment => "No accelerometer alignment recorded (/fusion/alignment): θhy is not corrected by the accelerometers.".to_string(),
        Warning::AlignmentOff { segment, mis_s } => format!(
            "Alignment of the {} sensor is off the reference by mis<sub>S</sub> = {mis_s:.3} ({:.1}°).",
            esc(segment),
            mis_deg(*mis_s)
        ),
        Warning::FusionQuality { quality, warnings } => fusion_quality_html(quality, warnings),
        Warning::Forced => "The alignment checks failed and <code>kneelog fuse --force</code> was used: the fused angle may be wrong.".to_string(),
        Warning::Gaps {
            count,
            longest_s,
            listed,
        } => {
            let list: Vec<String> = listed
                .iter()
                .map(|(a, b)| format!("{a:.2}&ndash;{b:.2} s"))
                .collect();
            format!(
                "{count} gap(s) in the fused angle longer than {GAP_PERIODS:.0} sample periods (longest {longest_s:.2} s): {}{}.",
                list.join(", "),
                more(*count, list.len())
            )
        }
        Warning::OutOfOrder(n) => format!("{n} fused angle sample(s) out of time order."),
        Warning::InvalidFrames(n) => format!(
            "{n} frame(s) without a valid fused angle (goniometer missing or not finite)."
        ),
        Warning::Tilt {
            count,
            threshold_deg,
            listed,
        } => {
            let list: Vec<String> = listed
                .iter()
                .map(|(t, v)| format!("{t:.0} s ({v:.1}°)"))
                .collect();
            format!(
                "Sensor band may have slipped: health tilt above {threshold_deg:.1}° in {count} window(s), ending at {}{}.",
                list.join(", "),
                more(*count, list.len())
            )
        }
        Warning::Gated { trial, percent } => format!(
            "Trial <b>{}</b>: {percent:.0}% of accelerometer updates were gated (impacts or sensor disagreement); θhy there relies on the goniometer calibration.",
            esc(trial)
        ),
        Warning::Untrusted { trial, percent } => format!(
            "Trial <b>{}</b>: in {percent:.0}% of its frames the fusion gave the accelerometer correction a weight below 0.5 (the accelerometers disagreed with the knee's hinge model: impacts, a wrong alignment or a moved sensor); θhy there is mostly the goniometer's.",
            esc(trial)
        ),
        Warning::EmptyTrial(trial) => {
            format!("Trial <b>{}</b> holds no fused frames.", esc(trial))
        }
        Warning::AccMissing { trial, percent } => format!(
            "Trial <b>{}</b>: θacc missing in {percent:.0}% of frames (accelerometer data absent or invalid).",
            esc(trial)
        ),
        Warning::Rmse {
            trial,
            rmse_deg,
            threshold_deg,
        } => format!(
            "Trial <b>{}</b>: θhy differs from the reference by {rmse_deg:.1}° RMSE (above {threshold_deg:.1}°).",
            esc(trial)
        ),
    }
}

/// The fusion-quality warning, with fuse's own warnings as a nested list.
fn fusion_quality_html(quality: &str, warnings: &[String]) -> String {
    let what = if quality == "goniometer_only" {
        "the accelerometers were left out: the fused angle is the goniometer's alone"
    } else if quality == "imu_only" {
        "the session has no goniometer: the angle is the IMUs' alone, and there is no goniometer error to report"
    } else {
        "the fused angle rests on a weaker calibration than the protocol's"
    };
    format!(
        "kneelog fuse flagged this fusion <b>{}</b> ({what}):<ul>{}</ul>",
        esc(quality),
        warnings
            .iter()
            .map(|l| format!("<li>{}</li>", esc(l)))
            .collect::<String>()
    )
}

/// The warnings box (green when there is nothing to say).
fn warnings_section(h: &mut String, data: &ReportData) {
    if data.warnings.is_empty() {
        h.push_str("<section id=\"warnings\"><div class=\"box ok\"><b>No warnings.</b> No gaps, no failed checks, accelerometer corrections active, sensor band stable.</div></section>\n");
        return;
    }
    let _ = writeln!(
        h,
        "<section id=\"warnings\"><div class=\"box warn\"><b>Warnings ({})</b><ul>",
        data.warnings.len()
    );
    for w in &data.warnings {
        let _ = writeln!(h, "<li>{}</li>", warning_html(w));
    }
    h.push_str("</ul></div></section>\n");
}

/// The summary table, one row per trial.
fn summary_section(h: &mut String, data: &ReportData) {
    let has_truth = data.has_truth();
    h.push_str("<section id=\"summary\"><h2>Summary per trial</h2>\n<table>\n<tr><th class=\"name\" rowspan=\"2\">Trial</th><th rowspan=\"2\">Duration<br>(s)</th><th rowspan=\"2\">Peak flexion<br>(deg)</th><th rowspan=\"2\">Minimum<br>(deg)</th><th rowspan=\"2\">Range of motion<br>(deg)</th><th rowspan=\"2\">Strides</th><th rowspan=\"2\">Cadence<br>(steps/min)</th><th rowspan=\"2\">Stride<br>time (s)</th><th colspan=\"3\">RMSE vs reference (deg)</th>");
    if has_truth {
        h.push_str("<th rowspan=\"2\">θhy RMSE vs<br>truth (deg)</th>");
    }
    h.push_str("<th rowspan=\"2\">Gated<br>updates (%)</th><th rowspan=\"2\">Accel.<br>weight</th><th rowspan=\"2\">Weight<br>&lt; 0.5 (%)</th><th rowspan=\"2\">Max health<br>tilt (deg)</th></tr>\n<tr><th>θhy</th><th>θg</th><th>θacc</th></tr>\n");
    for f in data.trials.iter().map(|t| &t.figures) {
        let e = data.eval_of(&f.name);
        let _ = write!(
            h,
            "<tr data-trial=\"{n}\" data-strides=\"{st}\" data-cadence=\"{cad}\" data-stride-s=\"{sts}\" data-rom=\"{rom}\"><td class=\"name\">{n}</td><td>{dur:.1}</td><td>{pk}</td><td>{mn}</td><td>{romc}</td><td>{st_c}</td><td>{cad_c}</td><td>{sts_c}</td><td>{rh}</td><td>{rg}</td><td>{ra}</td>",
            n = esc(&f.name),
            st = f.strides.map_or(String::new(), |s| s.to_string()),
            cad = f.cadence.map_or(String::new(), |c| format!("{c:.1}")),
            rom = f.rom_deg.map_or(String::new(), |c| format!("{c:.1}")),
            dur = f.duration_s,
            pk = f1(f.peak_deg),
            mn = f1(f.min_deg),
            romc = f1(f.rom_deg),
            st_c = f
                .strides
                .map_or_else(|| "&ndash;".to_string(), |s| s.to_string()),
            cad_c = f1(f.cadence),
            sts = f.stride_s.map_or(String::new(), |c| format!("{c:.3}")),
            sts_c = f2(f.stride_s),
            rh = f2(e.and_then(|e| e.reference.hy)),
            rg = f2(e.and_then(|e| e.reference.g)),
            ra = f2(e.and_then(|e| e.reference.acc)),
        );
        if has_truth {
            let _ = write!(
                h,
                "<td>{}</td>",
                f2(e.and_then(|e| e.truth.and_then(|t| t.hy)))
            );
        }
        let _ = writeln!(
            h,
            "<td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            f1(f.gated_percent),
            f2(f.acc_weight_mean),
            f1(f.untrusted_percent),
            f2(f.max_tilt_deg)
        );
    }
    let _ = writeln!(
        h,
        "</table>\n<div class=\"note\">Range of motion = peak &minus; minimum of the fused angle θhy. Strides = swing peaks of θhy above {STRIDE_PEAK_DEG:.0}° separated by more than {:.1} s (walking trials only); cadence = 2 &times; strides / trial duration &times; 60 steps/min (it includes the standing start and end of the trial, so it reads a few percent below the walking cadence 120 / stride time); stride time = mean interval between consecutive swing peaks. RMSE = root mean square difference from the reference angle θr of the reference IMUs (paper Eq. 28, corrected). Gated updates: accelerometer corrections skipped because the two accelerometers disagreed (impacts). Accel. weight: the mean trust (0..1) the fusion gave the accelerometer correction, from the consistency of the accelerometers with the knee's hinge model; weight &lt; 0.5: the share of frames where θhy rests mostly on the goniometer.</div></section>",
        STRIDE_MIN_SEPARATION_NS as f64 * 1e-9
    );
}

/// The alignment table and its note.
fn alignment_section(h: &mut String, data: &ReportData) {
    h.push_str("<section id=\"alignment\"><h2>Sensor alignment quality</h2>\n");
    match &data.alignment {
        None => h.push_str("<p>No alignment recorded.</p>\n"),
        Some(a) => alignment_table(h, data, a),
    }
    h.push_str("</section>\n");
}

/// One row per segment, and the note on the residual, windows and health tilt.
fn alignment_table(h: &mut String, data: &ReportData, a: &Alignment) {
    let rel = |t: u64| data.rel_s(t);
    h.push_str("<table><tr><th class=\"name\">Segment</th><th>α (deg)</th><th>β (deg)</th><th>γ (deg)</th><th>Misalignment before<br>mis<sub>S</sub>(I)</th><th>Misalignment after<br>mis<sub>S</sub>(R)</th></tr>\n");
    for s in &a.segments {
        let mis = |v: f64| {
            if v.is_finite() {
                format!("{v:.3} ({:.1}°)", mis_deg(v))
            } else {
                "&ndash;".to_string()
            }
        };
        let _ = writeln!(
            h,
            "<tr><td class=\"name\">{}</td><td>{:.1}</td><td>{:.1}</td><td>{:.1}</td><td>{}</td><td>{}</td></tr>",
            esc(&s.segment),
            s.alpha_deg,
            s.beta_deg,
            s.gamma_deg,
            mis(s.mis_s_identity),
            mis(s.mis_s)
        );
    }
    let _ = writeln!(
        h,
        "</table>\n<div class=\"note\">Hinge-model residual {:.2} m/s² RMS; uncertainty of α: thigh {:.2}°, shank {:.2}°. Static window {:.1}&ndash;{:.1} s, flexion window {:.1}&ndash;{:.1} s. mis<sub>S</sub> compares the estimated sensor-to-segment rotation with the reference IMUs' (paper Eq. 7; 0 = identical, in brackets the rotation angle). Largest health tilt over the session: {} (threshold {:.1}°; it rises when the band slips).</div>",
        a.residual_rms,
        a.alpha1_sd_deg,
        a.alpha2_sd_deg,
        rel(a.static_start_ns),
        rel(a.static_end_ns),
        rel(a.flexion_start_ns),
        rel(a.flexion_end_ns),
        data.max_tilt_deg
            .map_or("&ndash;".to_string(), |t| format!("{t:.2}°")),
        data.options.max_tilt_deg
    );
}

/// theta_hy over the whole session, trials shaded.
fn overview_section(h: &mut String, data: &ReportData) -> anyhow::Result<()> {
    h.push_str("<section id=\"overview\"><h2>Whole session</h2>\n");
    if let Some(o) = &data.overview {
        let x_max = data
            .span_s
            .max(o.bin_ns() as f64 * 1e-9 * o.bins().len() as f64);
        let (lo, hi) = o.range().unwrap_or((0.0, 90.0));
        let bands: Vec<(f64, f64, String)> = data
            .trials
            .iter()
            .map(|t| {
                (
                    data.rel_s(t.start_ns),
                    data.rel_s(t.end_ns),
                    t.figures.name.clone(),
                )
            })
            .collect();
        let svg = plot_svg(&Plot {
            title: "Fused knee angle θhy over the session (shaded: trials)",
            size: (1160, 260),
            x_max,
            y: style::y_limits(lo, hi),
            series: &[(o, HY, true)],
            x_desc: "Time from session start (s)",
            bands: &bands,
        })?;
        h.push_str(&svg);
    } else {
        h.push_str("<p>No valid fused angle in the file.</p>");
    }
    h.push_str("</section>\n");
    Ok(())
}

/// The y range of a trial's two plots: theta_hy, theta_r and theta_g (theta_acc is
/// clipped to it); the legend sits above the plots, so it needs no head room.
fn trial_y_range(tr: &Trial) -> (f64, f64) {
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    for s in [&tr.series[HY], &tr.series[R], &tr.series[G]] {
        if let Some((a, b)) = s.range() {
            lo = lo.min(a);
            hi = hi.max(b);
        }
    }
    style::y_limits(lo, hi)
}

/// One trial: its line of figures and its two plots.
fn trial_section(h: &mut String, data: &ReportData, tr: &Trial) -> anyhow::Result<()> {
    let f = &tr.figures;
    let dur = f.duration_s;
    let y = trial_y_range(tr);
    let present = |i: usize| !tr.series[i].bins().is_empty();
    let mut first: Vec<(&MinMaxSeries, usize, bool)> = Vec::new();
    if present(R) {
        first.push((&tr.series[R], R, false));
    }
    if present(HY) {
        first.push((&tr.series[HY], HY, false));
    }
    let mut second: Vec<(&MinMaxSeries, usize, bool)> = Vec::new();
    if present(R) {
        second.push((&tr.series[R], R, true));
    }
    for i in [G, ACC] {
        if present(i) {
            second.push((&tr.series[i], i, false));
        }
    }
    let e = data.eval_of(&f.name);
    let _ = writeln!(
        h,
        "<div class=\"trial\" id=\"trial-{id}\"><h3>{n}</h3><div class=\"stats\">{dur:.1} s &middot; peak flexion {pk}° &middot; range of motion {rom}° (reference {romr}°){walk} &middot; RMSE vs reference: θhy {rh}°, θg {rg}°, θacc {ra}°</div>",
        id = esc(&f.name),
        n = esc(&f.name),
        pk = f1(f.peak_deg),
        rom = f1(f.rom_deg),
        romr = f1(f.rom_ref_deg),
        walk = match (f.strides, f.cadence) {
            (Some(s), Some(c)) => format!(
                " &middot; {s} strides, cadence {c:.1} steps/min, stride time {} s",
                f2(f.stride_s)
            ),
            _ => String::new(),
        },
        rh = f2(e.and_then(|e| e.reference.hy)),
        rg = f2(e.and_then(|e| e.reference.g)),
        ra = f2(e.and_then(|e| e.reference.acc)),
    );
    let shown: Vec<usize> = [R, HY, G, ACC]
        .into_iter()
        .filter(|&i| present(i))
        .collect();
    h.push_str(&style::legend_html(&shown));
    h.push_str("<div class=\"plots\">");
    h.push_str(&plot_svg(&Plot {
        title: &format!("{}: fused angle and reference", f.name),
        size: (576, 300),
        x_max: dur,
        y,
        series: &first,
        x_desc: "Time from trial start (s)",
        bands: &[],
    })?);
    h.push_str(&plot_svg(&Plot {
        title: &format!("{}: goniometer only and accelerometers only", f.name),
        size: (576, 300),
        x_max: dur,
        y,
        series: &second,
        x_desc: "Time from trial start (s)",
        bands: &[],
    })?);
    h.push_str("</div></div>\n");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_that_round_to_zero_print_unsigned() {
        assert_eq!(f1(Some(-0.04)), "0.0");
        assert_eq!(f1(Some(-0.0)), "0.0");
        assert_eq!(f2(Some(-0.004)), "0.00");
        assert_eq!(f1(Some(-0.06)), "-0.1");
        assert_eq!(f1(Some(12.34)), "12.3");
        assert_eq!(f1(None), "&ndash;");
    }

    #[test]
    fn escaping() {
        assert_eq!(esc("<a&\"b'>"), "&lt;a&amp;&quot;b&#39;&gt;");
        assert_eq!(esc("θhy ok"), "θhy ok");
    }

    #[test]
    fn lists_say_when_they_are_cut() {
        let w = Warning::Gaps {
            count: 12,
            longest_s: 0.5,
            listed: vec![(1.0, 1.25), (2.0, 2.5)],
        };
        assert_eq!(
            warning_html(&w),
            "12 gap(s) in the fused angle longer than 3 sample periods (longest 0.50 s): 1.00&ndash;1.25 s, 2.00&ndash;2.50 s, &hellip;."
        );
        let w = Warning::Tilt {
            count: 1,
            threshold_deg: 2.0,
            listed: vec![(30.0, 2.44)],
        };
        assert_eq!(
            warning_html(&w),
            "Sensor band may have slipped: health tilt above 2.0° in 1 window(s), ending at 30 s (2.4°)."
        );
        assert!(
            warning_html(&Warning::UnendedTrial {
                name: "a<b".into(),
                start_s: 1.0
            })
            .contains("<b>a&lt;b</b>")
        );
    }
}
