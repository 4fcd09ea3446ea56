//! `kneelog report` end to end: simulate, fuse, report; check the page's sections, trials and
//! walking figures against what the simulator recorded, determinism, and (when `chromium` is
//! on PATH) that a real browser renders it to a non-blank screenshot.
//!
//! Set `KNEELOG_REPORT_SCREENSHOT=/path/out.png` to keep the screenshot for a look.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use kneelog_mcap::{EventKind, SessionReader};
use kneelog_tests::{kneelog, kneelog_ok};

fn p(path: &Path) -> &str {
    path.to_str().expect("utf-8 path")
}

/// Value of `attr="..."` in the table row of `trial`.
fn row_attr(html: &str, trial: &str, attr: &str) -> Option<String> {
    let start = html.find(&format!("<tr data-trial=\"{trial}\""))?;
    let row = &html[start..start + html[start..].find('>')?];
    let key = format!("{attr}=\"");
    let i = row.find(&key)? + key.len();
    Some(row[i..i + row[i..].find('"')?].to_string())
}

#[test]
fn report_sections_walking_figures_determinism_and_browser() {
    let dir = tempfile::tempdir().expect("tempdir");
    let raw = dir.path().join("s2.raw.mcap");
    let fused = dir.path().join("s2.fused.mcap");
    let html_a = dir.path().join("a.html");
    let html_b = dir.path().join("b.html");
    kneelog_ok(&["record", "sim", "--subject", "2", "-o", p(&raw)]);
    kneelog_ok(&["fuse", p(&raw), "-o", p(&fused)]);
    kneelog_ok(&["report", p(&fused), "-o", p(&html_a)]);
    kneelog_ok(&["report", p(&fused), "-o", p(&html_b)]);
    let a = std::fs::read(&html_a).expect("html a");
    assert!(
        a == std::fs::read(&html_b).expect("html b"),
        "two reports differ"
    );
    let html = String::from_utf8(a).expect("utf-8 html");

    // Self-contained: no external resources.
    for bad in ["<script", "src=\"http", "href=\"http", "<link", "url("] {
        assert!(!html.contains(bad), "page references {bad}");
    }
    assert!(html.contains("Knee flexion report: subject S2, "));
    for signed_zero in [">-0.0<", ">-0.00<", " -0.0°"] {
        assert!(!html.contains(signed_zero), "page prints {signed_zero}");
    }
    for id in [
        "warnings",
        "summary",
        "alignment",
        "overview",
        "trials",
        "methods",
    ] {
        assert!(
            html.contains(&format!("<section id=\"{id}\">")),
            "section {id}"
        );
    }
    assert!(html.contains("Time from trial start (s)"));
    assert!(html.contains("Knee flexion (deg)"));
    assert!(html.contains("θhy fused (Kalman)") && html.contains("θacc accelerometers only"));

    // Every trial of the file has a row and two plots; walking trials' strides and cadence
    // agree with the cadence the simulator wrote into the trial's begin event.
    let reader = SessionReader::open(&fused).expect("open");
    let mut walking = 0;
    let mut trials = 0;
    for e in kneelog_mcap::events(&reader).expect("events") {
        let Some(name) = e.label.strip_prefix("trial:") else {
            continue;
        };
        if e.kind != EventKind::Begin {
            continue;
        }
        trials += 1;
        assert!(
            html.contains(&format!("id=\"trial-{name}\"")),
            "trial {name} missing"
        );
        let rom: f64 = row_attr(&html, name, "data-rom")
            .expect("rom")
            .parse()
            .expect("rom number");
        assert!(rom > 30.0 && rom < 130.0, "{name}: rom {rom}");
        let Some(sim_cad) = e
            .detail
            .split_whitespace()
            .find_map(|kv| kv.strip_prefix("cadence_steps_per_min="))
        else {
            assert_eq!(row_attr(&html, name, "data-strides").as_deref(), Some(""));
            continue;
        };
        walking += 1;
        let sim_cad: f64 = sim_cad.parse().expect("sim cadence");
        let cad: f64 = row_attr(&html, name, "data-cadence")
            .expect("cadence")
            .parse()
            .expect("cadence number");
        let stride_s: f64 = row_attr(&html, name, "data-stride-s")
            .expect("stride time")
            .parse()
            .expect("stride number");
        let strides: u64 = row_attr(&html, name, "data-strides")
            .expect("strides")
            .parse()
            .expect("strides number");
        // The trial's 2 s of standing ramps lower the duration-based cadence a little.
        assert!(
            cad < sim_cad * 1.02 && cad > sim_cad * 0.88,
            "{name}: cadence {cad} vs simulated {sim_cad}"
        );
        let from_stride = 120.0 / stride_s;
        assert!(
            (from_stride - sim_cad).abs() < 0.03 * sim_cad,
            "{name}: 120/stride time {from_stride} vs simulated {sim_cad}"
        );
        assert!(strides >= 20, "{name}: {strides} strides");
    }
    assert!(
        trials >= 6 && walking >= 4,
        "{trials} trials, {walking} walking"
    );
    // The overview, two plots per trial, one gait-cycle plot per walking trial.
    assert_eq!(html.matches("<svg").count(), 1 + 2 * trials + walking);

    plots_fit_follow_the_data_and_keep_series_apart(&html);

    // An unfused file is refused with the missing-input exit code.
    let out = kneelog(&["report", p(&raw), "-o", p(&dir.path().join("x.html"))]);
    assert_eq!(out.status.code(), Some(4), "{:?}", out);
    assert!(String::from_utf8_lossy(&out.stderr).contains("kneelog fuse"));

    browser_check(&html_a, dir.path());
}

/// Value of attribute `name` in the tag `tag` (its text up to `>`).
fn attr<'a>(tag: &'a str, name: &str) -> Option<&'a str> {
    let key = format!(" {name}=\"");
    let i = tag.find(&key)? + key.len();
    Some(&tag[i..i + tag[i..].find('"')?])
}

/// Each `<svg ...>...</svg>` of `html` with its width.
fn svgs(html: &str) -> Vec<(f64, &str)> {
    html.match_indices("<svg")
        .filter_map(|(i, _)| {
            let body = &html[i..i + html[i..].find("</svg>")?];
            Some((attr(body, "width")?.parse().ok()?, body))
        })
        .collect()
}

/// The `(tag, text)` of each `<text>` element of an SVG.
fn texts(svg: &str) -> Vec<(&str, &str)> {
    svg.split("<text")
        .skip(1)
        .filter_map(|t| {
            let end = t.find('>')?;
            Some((&t[..end], t[end + 1..t.find("</text>")?].trim()))
        })
        .collect()
}

/// Points of each polyline of an SVG, with its opening tag.
fn polylines(svg: &str) -> Vec<(&str, Vec<(i64, i64)>)> {
    svg.split("<polyline")
        .skip(1)
        .filter_map(|t| {
            let tag = &t[..t.find('>')?];
            let pts = attr(tag, "points")?
                .split_whitespace()
                .filter_map(|xy| {
                    let (x, y) = xy.split_once(',')?;
                    Some((x.parse().ok()?, y.parse().ok()?))
                })
                .collect();
            Some((tag, pts))
        })
        .collect()
}

/// The report's plots as drawn: tick labels inside the figure, trial axes that end near the
/// data, lines at the data's resolution (no stair steps), and the colour-blind-safe palette
/// with dashed and dotted single-source lines.
fn plots_fit_follow_the_data_and_keep_series_apart(html: &str) {
    const PALETTE: [&str; 4] = ["#0072B2", "#000000", "#D55E00", "#56B4E9"];
    for (width, svg) in svgs(html) {
        for (tag, text) in texts(svg) {
            if attr(tag, "text-anchor") != Some("middle") || tag.contains("transform=") {
                continue;
            }
            let x: f64 = attr(tag, "x").and_then(|v| v.parse().ok()).expect("text x");
            let size: f64 = attr(tag, "font-size")
                .and_then(|v| v.parse().ok())
                .expect("size");
            // DejaVu Sans digits are 0.64 em wide; a label centred on x needs half its width.
            let half = 0.64 * size * text.chars().count() as f64 / 2.0;
            assert!(
                x - half >= 0.0 && x + half <= width,
                "label {text:?} at x {x} cut by the {width} px figure"
            );
        }
    }
    let mut trial_plots = 0;
    for part in html.split("<div class=\"trial\"").skip(1) {
        let stats = &part[part.find("peak flexion ").expect("peak") + 13..];
        let peak: f64 = stats[..stats.find('°').expect("deg")]
            .parse()
            .expect("peak number");
        for (_, svg) in svgs(part).into_iter().take(2) {
            trial_plots += 1;
            let top = texts(svg)
                .into_iter()
                .filter(|(tag, _)| attr(tag, "text-anchor") == Some("end"))
                .filter_map(|(_, t)| t.parse::<f64>().ok())
                .fold(f64::NEG_INFINITY, f64::max);
            assert!(
                top >= peak - 20.0 && top <= peak + 20.0,
                "top y tick {top} for a {peak} deg peak"
            );
            // Stair steps put a series' rise on vertical segments (both extremes of a bin at
            // one x); drawn at the data's times, only rises within one pixel column are.
            let mut travel = 0i64;
            let mut vertical = 0i64;
            for (tag, pts) in polylines(svg) {
                if pts.len() < 100 {
                    continue;
                }
                let stroke = attr(tag, "stroke").expect("stroke");
                assert!(PALETTE.contains(&stroke), "series colour {stroke}");
                let dashed = attr(tag, "stroke-dasharray").is_some();
                assert_eq!(
                    dashed,
                    stroke == PALETTE[2] || stroke == PALETTE[3],
                    "{stroke}: dashed {dashed}"
                );
                for w in pts.windows(2) {
                    let dy = (w[1].1 - w[0].1).abs();
                    travel += dy;
                    if w[0].0 == w[1].0 {
                        vertical += dy;
                    }
                }
            }
            let share = vertical as f64 / travel.max(1) as f64;
            assert!(
                travel > 0 && share < 0.4,
                "{vertical} of {travel} px of rise on vertical segments"
            );
        }
    }
    assert!(trial_plots >= 12, "{trial_plots} trial plots");
    for style in ["solid", "dashed", "dotted"] {
        assert!(
            html.contains(&format!("border-top: 3px {style} ")),
            "legend {style}"
        );
    }
}

fn on_path(cmd: &str) -> bool {
    std::env::var_os("PATH")
        .is_some_and(|paths| std::env::split_paths(&paths).any(|d| d.join(cmd).is_file()))
}

fn browser_check(html: &Path, dir: &Path) {
    if !on_path("chromium") {
        println!("skipped: chromium not on PATH, the browser check of the report did not run");
        return;
    }
    let shot = dir.join("report.png");
    let profile = dir.join("chromium-profile");
    let mut child = Command::new("chromium")
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--hide-scrollbars",
        ])
        .arg(format!("--user-data-dir={}", p(&profile)))
        .arg("--window-size=1280,2400")
        .arg(format!("--screenshot={}", p(&shot)))
        .arg(format!("file://{}", p(html)))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn chromium");
    // A guard against a hung browser, not a timing assertion.
    let deadline = Instant::now() + Duration::from_secs(300);
    let status = loop {
        if let Some(s) = child.try_wait().expect("wait chromium") {
            break s;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("chromium did not finish within 300 s");
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    assert!(status.success(), "chromium failed: {status}");
    let bytes = std::fs::read(&shot).expect("screenshot written");
    assert!(
        bytes.len() > 50_000,
        "screenshot only {} bytes",
        bytes.len()
    );
    if let Some(keep) = std::env::var_os("KNEELOG_REPORT_SCREENSHOT") {
        std::fs::copy(&shot, keep).expect("copy screenshot");
    }

    let decoder = png::Decoder::new(std::io::Cursor::new(&bytes));
    let mut reader = decoder.read_info().expect("png header");
    let mut buf = vec![0; reader.output_buffer_size().expect("buffer size")];
    let info = reader.next_frame(&mut buf).expect("png frame");
    assert_eq!((info.width, info.height), (1280, 2400));
    let channels = info.color_type.samples();
    assert!(channels >= 3, "colour type {:?}", info.color_type);
    let px = &buf[..info.buffer_size()];
    let mut non_white = 0usize;
    let mut blue = 0usize;
    let mut amber = 0usize;
    let mut colours = std::collections::BTreeSet::new();
    for c in px.chunks_exact(channels) {
        let (r, g, b) = (c[0], c[1], c[2]);
        if r < 240 || g < 240 || b < 240 {
            non_white += 1;
        }
        // theta_hy's line colour and the warning box's fill.
        if r < 80 && (100..150).contains(&g) && b > 150 {
            blue += 1;
        }
        if r > 250 && (235..250).contains(&g) && (200..225).contains(&b) {
            amber += 1;
        }
        colours.insert((r >> 3, g >> 3, b >> 3));
    }
    let total = px.len() / channels;
    let frac = non_white as f64 / total as f64;
    assert!(frac > 0.04 && frac < 0.9, "non-white fraction {frac}");
    assert!(colours.len() > 50, "only {} colours", colours.len());
    assert!(blue > 2_000, "theta_hy lines: {blue} px");
    let warned = html_has_warnings(html);
    assert!(!warned || amber > 1_000, "warning box: {amber} px");
}

fn html_has_warnings(html: &Path) -> bool {
    std::fs::read_to_string(html)
        .expect("html")
        .contains("class=\"box warn\"")
}
