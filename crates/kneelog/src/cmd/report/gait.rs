//! The report's gait pages: per walking trial the mean normalised knee curves (fused,
//! goniometer only, reference) over the normative corridor, and the characteristic values.

use std::fmt::Write as _;

use kneelog_fusion::gait::{BOVI2011_SOURCE, Characteristics, Corridor, characteristics};
use kneelog_pipeline::gait::{Curve, GaitTrial};
use kneelog_pipeline::report::{G, HY, R};
use plotters::prelude::*;

use super::style::{self, SERIES};

const FUSED: RGBColor = SERIES[HY].color;
const REFERENCE: RGBColor = SERIES[R].color;
const GONIOMETER: RGBColor = SERIES[G].color;
const BAND: RGBColor = RGBColor(215, 215, 215);
const NORM: RGBColor = RGBColor(120, 120, 120);

/// The gait section: one page per walking trial with strides, or nothing.
pub fn gait_section(h: &mut String, gait: &[GaitTrial]) -> anyhow::Result<()> {
    if gait.is_empty() {
        return Ok(());
    }
    let corridor = Corridor::bovi2011().map_err(anyhow::Error::msg)?;
    h.push_str("<section id=\"gait\"><h2>Gait cycles</h2>\n");
    for g in gait {
        gait_page(h, g, &corridor)?;
    }
    let _ = writeln!(
        h,
        "<div class=\"note\">Strides run from one initial contact to the next of the same leg, found on θhy (swing peaks, the extension before each contact) and moved to the shank accelerometer's heel strike where one is seen; every curve is resampled to 0-100 % of each stride and averaged over the same strides. Toe-off is placed at the fastest knee flexion before the swing peak. Grey band: normative knee flexion, mean ± 1 SD, {}.</div></section>",
        super::esc(BOVI2011_SOURCE)
    );
    Ok(())
}

fn f1(v: f64) -> String {
    if v.is_finite() {
        format!("{v:.1}")
    } else {
        "–".into()
    }
}

fn gait_page(h: &mut String, g: &GaitTrial, corridor: &Corridor) -> anyhow::Result<()> {
    let v = &g.variability;
    let _ = writeln!(
        h,
        "<div class=\"trial gait\" id=\"gait-{id}\" data-strides=\"{n}\"><h3>{id}: gait cycle</h3><div class=\"stats\">{n} strides &middot; stride time {st:.2} s (CV {cv:.1} %) &middot; cadence {cad:.1} steps/min &middot; stance {stance:.1} % &middot; contacts from the heel strike {acc:.0} % &middot; stride-to-stride SD: peak swing {psd:.1}°, ROM {rsd:.1}°, curve {csd:.1}°{vs}</div>",
        id = super::esc(&g.name),
        n = g.strides,
        st = g.stride_s,
        cv = v.stride_time_cv_pct,
        cad = 120.0 / g.stride_s,
        stance = g.stance_percent,
        acc = g.contacts_from_accelerometer_percent,
        psd = v.peak_swing_sd_deg,
        rsd = v.rom_sd_deg,
        csd = v.mean_curve_sd_deg,
        vs = g
            .fused_vs_reference_rms_deg
            .map_or(String::new(), |r| format!(
                " &middot; fused vs reference mean curve {r:.2}° RMS"
            )),
    );
    h.push_str("<div class=\"plots\">");
    h.push_str(&cycle_svg(g, corridor)?);
    h.push_str(&table(g, corridor));
    h.push_str("</div></div>\n");
    Ok(())
}

/// Reads one characteristic value.
type Getter = fn(&Characteristics) -> f64;

/// Rows of the characteristic-value table: label, value of a [`Characteristics`].
const ROWS: [(&str, Getter); 5] = [
    ("Loading-response flexion (°)", |c| c.loading_flexion_deg),
    ("Stance extension (°)", |c| c.stance_extension_deg),
    ("Peak swing flexion (°)", |c| c.peak_swing_deg),
    ("Peak swing timing (% cycle)", |c| c.peak_swing_pct),
    ("Range of motion (°)", |c| c.rom_deg),
];

fn table(g: &GaitTrial, corridor: &Corridor) -> String {
    let norm = characteristics(&corridor.mean);
    let col = |c: &Option<Curve>| c.as_ref().map(|c| c.characteristics);
    let (fu, go, re) = (
        Some(g.fused.characteristics),
        col(&g.goniometer),
        col(&g.reference),
    );
    let mut t = String::from(
        "<table class=\"gait-values\"><tr><th class=\"name\">Characteristic value</th><th>θhy fused</th><th>θg goniometer</th><th>θr reference</th><th>fused − reference</th><th>Bovi 2011</th></tr>",
    );
    for (label, get) in ROWS {
        let cell = |c: Option<Characteristics>| c.map_or("–".into(), |c| f1(get(&c)));
        let diff = fu
            .zip(re)
            .map_or("–".into(), |(a, b)| format!("{:+.1}", get(&a) - get(&b)));
        let _ = write!(
            t,
            "<tr><td class=\"name\">{label}</td><td>{}</td><td>{}</td><td>{}</td><td>{diff}</td><td>{}</td></tr>",
            cell(fu),
            cell(go),
            cell(re),
            f1(get(&norm)),
        );
    }
    t.push_str("</table>");
    t
}

fn cycle_svg(g: &GaitTrial, corridor: &Corridor) -> anyhow::Result<String> {
    let curves: Vec<(&Curve, RGBColor, &str)> = [
        (g.reference.as_ref(), REFERENCE, "θr reference (IMUs)"),
        (g.goniometer.as_ref(), GONIOMETER, "θg goniometer only"),
        (Some(&g.fused), FUSED, "θhy fused (Kalman)"),
    ]
    .into_iter()
    .filter_map(|(c, col, n)| c.map(|c| (c, col, n)))
    .collect();
    let values: Vec<f64> = curves
        .iter()
        .flat_map(|c| c.0.mean.iter().copied())
        .chain(
            corridor
                .mean
                .iter()
                .zip(&corridor.sd)
                .flat_map(|(m, s)| [m - s, m + s]),
        )
        .filter(|v| v.is_finite())
        .collect();
    let lo = values.iter().copied().fold(0.0f64, f64::min);
    let hi = values.iter().copied().fold(0.0f64, f64::max);
    let y = ((lo / 10.0).floor() * 10.0, (hi / 10.0).ceil() * 10.0 + 10.0);
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (576, 320)).into_drawing_area();
        root.fill(&WHITE)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(
                format!("{}: mean knee flexion over the gait cycle", g.name),
                ("sans-serif", 16),
            )
            .margin(8)
            .x_label_area_size(40)
            .y_label_area_size(52)
            .build_cartesian_2d(-1.0..101.0, y.0..y.1)?;
        chart
            .configure_mesh()
            .x_desc("Gait cycle (% from initial contact)")
            .x_label_formatter(&|x| format!("{x:.0}"))
            .y_label_formatter(&|y| format!("{y:.0}"))
            .y_desc("Knee flexion (deg)")
            .label_style(("sans-serif", 13))
            .axis_desc_style(("sans-serif", 14))
            .light_line_style(RGBColor(238, 238, 238))
            .bold_line_style(RGBColor(210, 210, 210))
            .draw()?;
        let pct = |j: usize| j as f64;
        let band: Vec<(f64, f64)> = (0..corridor.mean.len())
            .map(|j| (pct(j), corridor.mean[j] + corridor.sd[j]))
            .chain(
                (0..corridor.mean.len())
                    .rev()
                    .map(|j| (pct(j), corridor.mean[j] - corridor.sd[j])),
            )
            .collect();
        chart
            .draw_series(std::iter::once(Polygon::new(band, BAND.mix(0.7).filled())))?
            .label("Bovi 2011 adults, mean ± 1 SD")
            .legend(|(x, y)| Rectangle::new([(x, y - 5), (x + 22, y + 5)], BAND.filled()));
        let norm: Vec<(f64, f64)> = corridor
            .mean
            .iter()
            .enumerate()
            .map(|(j, v)| (pct(j), *v))
            .collect();
        chart.draw_series(std::iter::once(PathElement::new(
            norm,
            NORM.stroke_width(1),
        )))?;
        for (c, color, name) in curves {
            let style = color.stroke_width(2);
            let line: Vec<(f64, f64)> = c
                .mean
                .iter()
                .enumerate()
                .map(|(j, v)| (pct(j), *v))
                .collect();
            chart
                .draw_series(std::iter::once(PathElement::new(line, style)))?
                .label(name)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 22, y)], style.stroke_width(3))
                });
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .label_font(("sans-serif", 13))
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(160, 160, 160))
            .draw()?;
        root.present()?;
    }
    let svg = match svg.find("<svg") {
        Some(i) => &svg[i..],
        None => &svg,
    };
    Ok(style::dash_lines(svg))
}
