//! The simulator's truth initial contacts: one per stride of each walk, at the stride time
//! the walk's begin event states, each starting a heel-strike transient at the shank.

use kneelog_sim::{EventKind, Sample, Segment, SimConfig, Simulator};

#[test]
fn initial_contacts_follow_the_cadence_and_start_the_heel_strikes() {
    let sim = Simulator::new(SimConfig {
        subject: 3,
        ..SimConfig::default()
    })
    .expect("sim");
    let contacts = sim.initial_contacts_ns();
    let mut walks: Vec<(u64, u64, f64)> = Vec::new();
    let mut shank: Vec<(u64, f64)> = Vec::new();
    for r in sim {
        match r {
            Sample::Event {
                t_ns,
                kind,
                label,
                detail,
            } if label.starts_with("trial:walking") => {
                if kind == EventKind::Begin {
                    let cad = detail
                        .split_whitespace()
                        .find_map(|kv| kv.strip_prefix("cadence_steps_per_min="))
                        .and_then(|x| x.parse::<f64>().ok())
                        .expect("cadence");
                    walks.push((t_ns, u64::MAX, cad));
                } else if let Some(w) = walks.last_mut() {
                    w.1 = t_ns;
                }
            }
            Sample::Accel {
                segment: Segment::Shank,
                t_ns,
                v,
                ..
            } => {
                shank.push((t_ns, v.iter().map(|x| x * x).sum::<f64>().sqrt()));
            }
            _ => {}
        }
    }
    assert_eq!(walks.len(), 4);
    let mut inside = 0;
    for (a, b, cad) in &walks {
        let c: Vec<u64> = contacts
            .iter()
            .copied()
            .filter(|t| t > a && t < b)
            .collect();
        let stride = 120.0 / cad;
        let dur = (b - a) as f64 * 1e-9;
        // The 2 s ramps at each end keep the envelope under 0.5 for about 1 s each.
        let expect = (dur - 2.0) / stride;
        assert!(
            (c.len() as f64 - expect).abs() <= 2.0,
            "{} contacts, {expect:.1} expected",
            c.len()
        );
        let mut d: Vec<f64> = c.windows(2).map(|w| (w[1] - w[0]) as f64 * 1e-9).collect();
        d.sort_by(f64::total_cmp);
        let med = d[d.len() / 2];
        assert!(
            (med / stride - 1.0).abs() < 0.03,
            "stride {med:.3} vs {stride:.3}"
        );
        inside += c.len();
    }
    // Outside the walks (flexions, standing) there are none.
    assert_eq!(inside, contacts.len());
    // Each contact starts a shock: |a| rises by more than 0.5 g within 30 ms.
    for c in &contacts {
        let k = shank.partition_point(|s| s.0 <= *c);
        let before = shank[k - 1].1;
        let peak = shank[k..k + 3].iter().map(|s| s.1).fold(0.0, f64::max);
        assert!(
            peak - before > 0.5 * 9.81,
            "no shock at {c}: {before:.1} -> {peak:.1}"
        );
    }
}
