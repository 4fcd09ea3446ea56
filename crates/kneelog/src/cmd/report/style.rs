//! How the report's plots look: one colour-blind-safe palette with a line style per series,
//! axis limits from the data, tick labels that fit, and the HTML legend.
//!
//! The colours are Okabe & Ito's (2008) palette, chosen so that the series drawn together
//! stay apart for protan, deutan and tritan readers (checked in the tests by simulating each
//! dichromacy); the goniometer and accelerometer series are also dashed and dotted, so that
//! they differ without colour at all.

use std::fmt::Write as _;

use plotters::style::RGBColor;

/// One series' look: colour, dash pattern (SVG `stroke-dasharray`, `None`: solid) and name.
#[derive(Debug, Clone, Copy)]
pub(super) struct SeriesStyle {
    /// Stroke colour.
    pub color: RGBColor,
    /// SVG dash pattern in pixels, `None` for a solid line.
    pub dash: Option<&'static str>,
    /// The CSS border style that looks like it, for the HTML legend's swatch.
    pub css: &'static str,
    /// Legend text.
    pub name: &'static str,
}

/// The four knee angles, indexed like `Trial::series` (HY, R, G, ACC): fused blue, reference
/// black, goniometer vermillion dashed, accelerometers sky blue dotted.
pub(super) const SERIES: [SeriesStyle; 4] = [
    SeriesStyle {
        color: RGBColor(0, 114, 178),
        dash: None,
        css: "solid",
        name: "θhy fused (Kalman)",
    },
    SeriesStyle {
        color: RGBColor(0, 0, 0),
        dash: None,
        css: "solid",
        name: "θr reference (IMUs)",
    },
    SeriesStyle {
        color: RGBColor(213, 94, 0),
        dash: Some("7 4"),
        css: "dashed",
        name: "θg goniometer only",
    },
    SeriesStyle {
        color: RGBColor(86, 180, 233),
        dash: Some("2 3"),
        css: "dotted",
        name: "θacc accelerometers only",
    },
];

/// Fraction of the data's span left above and below it on a y axis.
const Y_MARGIN: f64 = 0.05;
/// Smallest y span drawn, degrees: a flat trace still gets a readable axis.
const MIN_Y_SPAN_DEG: f64 = 20.0;

/// The y axis limits for data from `lo` to `hi`: the data plus a 5 % margin (at least
/// [`MIN_Y_SPAN_DEG`] in all), so the axis ends near the data; plotters puts its 1-2-5 ticks
/// inside.
pub(super) fn y_limits(lo: f64, hi: f64) -> (f64, f64) {
    let (lo, hi) = if lo.is_finite() && hi.is_finite() && hi >= lo {
        (lo, hi)
    } else {
        (0.0, 90.0)
    };
    let extra = (MIN_Y_SPAN_DEG - (hi - lo)).max(0.0) / 2.0;
    let (lo, hi) = (lo - extra, hi + extra);
    let pad = (hi - lo) * Y_MARGIN;
    (lo - pad, hi + pad)
}

/// A tick label: whole numbers without decimals, others with one; never "-0".
pub(super) fn tick(v: f64) -> String {
    let r = (v * 10.0).round() / 10.0;
    let s = if (r - r.round()).abs() < 1e-9 {
        format!("{:.0}", r)
    } else {
        format!("{r:.1}")
    };
    match s.strip_prefix('-') {
        Some(rest) if rest.chars().all(|c| c == '0' || c == '.') => rest.to_string(),
        _ => s,
    }
}

/// Adds each dashed series' `stroke-dasharray` to the SVG lines of its colour. Plotters'
/// own dashed element cuts a path into one element per dash; the attribute keeps one path
/// and lets the browser dash it. Only colours of [`SERIES`] are touched, and each is unique.
pub(super) fn dash_lines(svg: &str) -> String {
    let mut out = svg.to_string();
    for s in SERIES {
        if let Some(dash) = s.dash {
            let RGBColor(r, g, b) = s.color;
            let attr = format!("stroke=\"#{r:02X}{g:02X}{b:02X}\"");
            out = out.replace(&attr, &format!("{attr} stroke-dasharray=\"{dash}\""));
        }
    }
    out
}

/// The legend of the series `which` (indices into [`SERIES`]) as one HTML line, each entry
/// a swatch in the series' colour and line style. Outside the plots, so it covers no data
/// and the y axis needs no head room for it.
pub(super) fn legend_html(which: &[usize]) -> String {
    let mut h = String::from("<div class=\"legend\">");
    for &i in which {
        let s = SERIES[i];
        let RGBColor(r, g, b) = s.color;
        let _ = write!(
            h,
            "<span><i style=\"border-top: 3px {css} #{r:02X}{g:02X}{b:02X}\"></i>{name}</span>",
            css = s.css,
            name = s.name
        );
    }
    h.push_str("</div>");
    h
}

#[cfg(test)]
mod tests {
    use super::*;

    /// sRGB (0-255) to linear light.
    fn linear(c: u8) -> f64 {
        let c = f64::from(c) / 255.0;
        if c <= 0.04045 {
            c / 12.92
        } else {
            ((c + 0.055) / 1.055).powf(2.4)
        }
    }

    /// CIELAB (D65) of linear RGB.
    fn lab(rgb: [f64; 3]) -> [f64; 3] {
        let [r, g, b] = rgb.map(|v| v.clamp(0.0, 1.0));
        let x = (0.4124 * r + 0.3576 * g + 0.1805 * b) / 0.95047;
        let y = 0.2126 * r + 0.7152 * g + 0.0722 * b;
        let z = (0.0193 * r + 0.1192 * g + 0.9505 * b) / 1.08883;
        let f = |t: f64| {
            if t > 0.008856 {
                t.cbrt()
            } else {
                7.787 * t + 16.0 / 116.0
            }
        };
        [
            116.0 * f(y) - 16.0,
            500.0 * (f(x) - f(y)),
            200.0 * (f(y) - f(z)),
        ]
    }

    /// Machado, Oliveira & Fernandes (2009) full-severity dichromacy matrices (linear RGB).
    const DICHROMACY: [(&str, [[f64; 3]; 3]); 4] = [
        (
            "normal",
            [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        ),
        (
            "protan",
            [
                [0.152286, 1.052583, -0.204868],
                [0.114503, 0.786281, 0.099216],
                [-0.003882, -0.048116, 1.051998],
            ],
        ),
        (
            "deutan",
            [
                [0.367322, 0.860646, -0.227968],
                [0.280085, 0.672501, 0.047413],
                [-0.011820, 0.042940, 0.968881],
            ],
        ),
        (
            "tritan",
            [
                [1.255528, -0.076749, -0.178779],
                [-0.078411, 0.930809, 0.147602],
                [0.004733, 0.691367, 0.303900],
            ],
        ),
    ];

    /// CIELAB distance of two colours as a reader with dichromacy `m` sees them.
    fn seen_apart(a: RGBColor, b: RGBColor, m: &[[f64; 3]; 3]) -> f64 {
        let seen = |c: RGBColor| {
            let l = [linear(c.0), linear(c.1), linear(c.2)];
            lab([0, 1, 2].map(|i| (0..3).map(|j| m[i][j] * l[j]).sum()))
        };
        let (p, q) = (seen(a), seen(b));
        (0..3).map(|i| (p[i] - q[i]).powi(2)).sum::<f64>().sqrt()
    }

    #[test]
    fn series_drawn_together_stay_apart_for_colour_blind_readers() {
        use kneelog_pipeline::report::{ACC, G, HY, R};
        // The pairs that share a plot: the fused-vs-reference plot, the single-source plot
        // and the gait-cycle plot (fused, goniometer, reference).
        for (a, b) in [(HY, R), (R, G), (R, ACC), (G, ACC), (HY, G)] {
            for (who, m) in &DICHROMACY {
                let d = seen_apart(SERIES[a].color, SERIES[b].color, m);
                assert!(
                    d > 30.0,
                    "{} vs {}: ΔE {d:.1} for {who}",
                    SERIES[a].name,
                    SERIES[b].name
                );
            }
        }
        // The single sources also differ in line style, for readers who see no colour.
        assert!(SERIES[G].dash.is_some() && SERIES[ACC].dash.is_some());
        assert_ne!(SERIES[G].dash, SERIES[ACC].dash);
        // The old orange and green were 4 ΔE apart for a protan reader.
        let old = seen_apart(
            RGBColor(230, 120, 20),
            RGBColor(44, 160, 44),
            &DICHROMACY[1].1,
        );
        assert!(old < 10.0, "{old}");
    }

    #[test]
    fn y_limits_follow_the_data() {
        // A flexion trial peaking at 96 deg: the axis ends near 100, not at 160.
        let (lo, hi) = y_limits(-0.3, 96.2);
        assert!(hi > 96.2 && hi < 102.0, "{hi}");
        assert!(lo < -0.3 && lo > -6.0, "{lo}");
        // A flat trace still gets a readable span.
        let (lo, hi) = y_limits(10.0, 10.5);
        assert!((hi - lo - MIN_Y_SPAN_DEG * (1.0 + 2.0 * Y_MARGIN)).abs() < 1e-9);
        assert_eq!(
            y_limits(f64::INFINITY, f64::NEG_INFINITY),
            y_limits(0.0, 90.0)
        );
    }

    #[test]
    fn tick_labels_are_short() {
        assert_eq!(tick(40.0), "40");
        assert_eq!(tick(2.5), "2.5");
        assert_eq!(tick(-0.0), "0");
        assert_eq!(tick(-0.04), "0");
        assert_eq!(tick(-20.0), "-20");
    }

    #[test]
    fn dashes_go_on_the_single_source_lines_only() {
        let svg = "<polyline stroke=\"#D55E00\"/><polyline stroke=\"#56B4E9\"/><polyline stroke=\"#0072B2\"/>";
        let out = dash_lines(svg);
        assert!(out.contains("stroke=\"#D55E00\" stroke-dasharray=\"7 4\""));
        assert!(out.contains("stroke=\"#56B4E9\" stroke-dasharray=\"2 3\""));
        assert!(out.contains("stroke=\"#0072B2\"/>"));
    }
}
