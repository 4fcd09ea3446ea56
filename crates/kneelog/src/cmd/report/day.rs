//! The report's day page: the daily-life summary of a long session as hourly bars (steps,
//! time in the knee-flexion bands), the walking bouts and sit-stand transitions on the
//! session's timeline, and the hourly table.

use std::fmt::Write as _;

use kneelog_fusion::day::{HourSummary, TransitionKind};
use kneelog_pipeline::day::Day;
use plotters::coord::cartesian::Cartesian2d;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;

use kneelog_fusion::day::DAY_OVERVIEW_MIN_S;

const STEPS: RGBColor = RGBColor(31, 119, 180);
const BANDS: [RGBColor; 4] = [
    RGBColor(199, 233, 192),
    RGBColor(116, 196, 118),
    RGBColor(35, 139, 69),
    RGBColor(0, 68, 27),
];
const BAND_NAMES: [&str; 4] = ["0-30°", "30-60°", "60-90°", "> 90°"];

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or("–".into(), |v| format!("{v:.digits$}"))
}

/// The day section, or nothing for a session shorter than [`DAY_OVERVIEW_MIN_S`].
pub fn day_section(h: &mut String, day: Option<&Day>) -> anyhow::Result<()> {
    let Some(day) = day.filter(|d| d.summary.totals.recorded_s >= DAY_OVERVIEW_MIN_S) else {
        return Ok(());
    };
    let s = &day.summary;
    let t = &s.totals;
    let _ = writeln!(
        h,
        "<section id=\"day\" data-hours=\"{nh}\" data-bouts=\"{nb}\" data-steps=\"{st}\"><h2>Day</h2><div class=\"stats\">recorded {rec:.1} h &middot; worn {worn:.1} h &middot; walking {walk:.1} min in {nb} bouts &middot; {st} steps (cadence {cad} steps/min) &middot; {s2s} sit-to-stand, {st2s} stand-to-sit &middot; peak flexion {pk}° &middot; cycles above 30/60/90°: {c0}/{c1}/{c2}</div>",
        nh = s.hours.len(),
        nb = t.bouts,
        st = t.steps,
        rec = t.recorded_s / 3600.0,
        worn = t.worn_s / 3600.0,
        walk = t.walking_s / 60.0,
        cad = opt(t.cadence_steps_per_min, 1),
        s2s = t.sit_to_stand,
        st2s = t.stand_to_sit,
        pk = opt(t.peak_flexion_deg, 1),
        c0 = t.cycles_above[0],
        c1 = t.cycles_above[1],
        c2 = t.cycles_above[2],
    );
    h.push_str("<div class=\"plots\">");
    h.push_str(&steps_svg(&s.hours)?);
    h.push_str(&bands_svg(&s.hours)?);
    h.push_str(&timeline_svg(day)?);
    h.push_str("</div>\n");
    hour_table(h, &s.hours);
    bout_table(h, day);
    h.push_str("<div class=\"note\">Hours count from the session's first sample. Steps are two per swing peak of θhy (one stride of the instrumented leg) inside walking bouts (at least 3 strides, no pause above 3 s); cadence is steps per minute of walking. Wear time is the recorded time outside 60-minute windows where both accelerometers are still (van Hees et al. 2011: SD below 13 mg or range below 50 mg on two axes) and the knee does not move. Sitting is a one-second mean knee flexion above 60° held for 3 s, standing one below 30°; a transition is the change between them. A flexion cycle above a threshold counts each rise above it after the knee fell 5° below it.</div></section>\n");
    Ok(())
}

/// Axis labels at whole hours only (plotters also puts ticks between them).
fn hour_label(x: &f64) -> String {
    if (x - x.round()).abs() < 1e-6 {
        format!("{x:.0}")
    } else {
        String::new()
    }
}

fn svg_of(svg: String) -> String {
    match svg.find("<svg") {
        Some(i) => svg[i..].to_string(),
        None => svg,
    }
}

/// The drawing of an hourly bar chart (one lifetime: the chart and the SVG it writes to).
type HourChart<'a> = ChartContext<'a, SVGBackend<'a>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// One hourly bar chart (576 x 260 px, the session's hours on x, `0..top` on y): the frame,
/// captions and mesh both charts share; `bars` draws into it.
fn hour_bars_svg(
    caption: &str,
    y_desc: Option<&str>,
    hours: &[HourSummary],
    top: f64,
    bars: impl for<'a> FnOnce(&mut HourChart<'a>) -> anyhow::Result<()>,
) -> anyhow::Result<String> {
    let n = hours.len().max(1) as f64;
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (576, 260)).into_drawing_area();
        root.fill(&WHITE)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(caption, ("sans-serif", 16))
            .margin(8)
            .x_label_area_size(36)
            .y_label_area_size(56)
            .build_cartesian_2d(0.0..n, 0.0..top)?;
        let mut mesh = chart.configure_mesh();
        mesh.x_desc("Hour of the session");
        if let Some(d) = y_desc {
            mesh.y_desc(d);
        }
        mesh.x_label_formatter(&hour_label)
            .y_label_formatter(&|y| format!("{y:.0}"))
            .label_style(("sans-serif", 13))
            .axis_desc_style(("sans-serif", 14))
            .light_line_style(RGBColor(238, 238, 238))
            .draw()?;
        bars(&mut chart)?;
        root.present()?;
    }
    Ok(svg_of(svg))
}

fn steps_svg(hours: &[HourSummary]) -> anyhow::Result<String> {
    let top = hours.iter().map(|h| h.steps).max().unwrap_or(0).max(10) as f64 * 1.1;
    hour_bars_svg("Steps per hour", None, hours, top, |chart| {
        chart.draw_series(hours.iter().map(|h| {
            let x = h.hour as f64;
            Rectangle::new([(x + 0.1, 0.0), (x + 0.9, h.steps as f64)], STEPS.filled())
        }))?;
        Ok(())
    })
}

fn bands_svg(hours: &[HourSummary]) -> anyhow::Result<String> {
    let caption = "Time in knee-flexion bands per hour";
    hour_bars_svg(caption, Some("Minutes"), hours, 66.0, |chart| {
        for (k, color) in BANDS.iter().enumerate() {
            chart
                .draw_series(hours.iter().map(|h| {
                    let below: f64 = h.band_s[..k].iter().sum::<f64>() / 60.0;
                    let x = h.hour as f64;
                    Rectangle::new(
                        [(x + 0.1, below), (x + 0.9, below + h.band_s[k] / 60.0)],
                        color.filled(),
                    )
                }))?
                .label(BAND_NAMES[k])
                .legend(move |(x, y)| {
                    Rectangle::new([(x, y - 5), (x + 14, y + 5)], color.filled())
                });
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .label_font(("sans-serif", 12))
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(160, 160, 160))
            .draw()?;
        Ok(())
    })
}

fn timeline_svg(day: &Day) -> anyhow::Result<String> {
    let s = &day.summary;
    let n = s.hours.len().max(1) as f64;
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (1168, 150)).into_drawing_area();
        root.fill(&WHITE)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(
                "Walking bouts (blue) and sit-stand transitions (up: standing up)",
                ("sans-serif", 16),
            )
            .margin(8)
            .x_label_area_size(36)
            .y_label_area_size(20)
            .build_cartesian_2d(0.0..n, 0.0..3.0)?;
        chart
            .configure_mesh()
            .disable_y_mesh()
            .disable_y_axis()
            .x_desc("Hour of the session")
            .x_label_formatter(&hour_label)
            .label_style(("sans-serif", 13))
            .axis_desc_style(("sans-serif", 14))
            .light_line_style(RGBColor(238, 238, 238))
            .draw()?;
        chart.draw_series(s.bouts.iter().map(|b| {
            let (a, e) = (b.start_s / 3600.0, b.end_s / 3600.0);
            // At least about a pixel wide, so a short bout is still seen on a day.
            let e = e.max(a + n / 1100.0);
            Rectangle::new([(a, 1.8), (e, 2.8)], STEPS.filled())
        }))?;
        chart.draw_series(s.transitions.iter().map(|t| {
            let x = t.t_s / 3600.0;
            let (y0, y1) = match t.kind {
                TransitionKind::SitToStand => (0.9, 1.6),
                TransitionKind::StandToSit => (0.2, 0.9),
            };
            PathElement::new(
                vec![(x, y0), (x, y1)],
                RGBColor(200, 80, 20).stroke_width(1),
            )
        }))?;
        root.present()?;
    }
    Ok(svg_of(svg))
}

fn hour_table(h: &mut String, hours: &[HourSummary]) {
    h.push_str("<table class=\"day-hours\"><tr><th>hour</th><th>worn min</th><th>walking min</th><th>steps</th><th>cadence</th>");
    for b in BAND_NAMES {
        let _ = write!(h, "<th>{b} min</th>");
    }
    h.push_str("<th>cycles &gt;30/60/90°</th><th>peak flexion °</th><th>sit→stand</th><th>stand→sit</th></tr>");
    for r in hours {
        let _ = write!(
            h,
            "<tr><td>{}</td><td>{:.1}</td><td>{:.1}</td><td>{}</td><td>{}</td>",
            r.hour,
            r.worn_s / 60.0,
            r.walking_s / 60.0,
            r.steps,
            opt(r.cadence_steps_per_min, 1)
        );
        for b in r.band_s {
            let _ = write!(h, "<td>{:.1}</td>", b / 60.0);
        }
        let _ = writeln!(
            h,
            "<td>{}/{}/{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            r.cycles_above[0],
            r.cycles_above[1],
            r.cycles_above[2],
            opt(r.peak_flexion_deg, 1),
            r.sit_to_stand,
            r.stand_to_sit
        );
    }
    h.push_str("</table>\n");
}

fn bout_table(h: &mut String, day: &Day) {
    let bouts = &day.summary.bouts;
    let _ = write!(
        h,
        "<details class=\"day-bouts\"><summary>{} walking bouts</summary><table><tr><th>start (h:mm:ss)</th><th>duration s</th><th>steps</th><th>cadence</th></tr>",
        bouts.len()
    );
    for b in bouts {
        let s = b.start_s.max(0.0).round() as u64;
        let _ = write!(
            h,
            "<tr><td>{}:{:02}:{:02}</td><td>{:.0}</td><td>{}</td><td>{:.1}</td></tr>",
            s / 3600,
            s / 60 % 60,
            s % 60,
            b.end_s - b.start_s,
            b.steps,
            b.cadence_steps_per_min
        );
    }
    h.push_str("</table></details>\n");
}
