//! The 3D leg's names and arrows as logged: the shanks are named down the shank, clear of the
//! knee axis's name, and the accelerometer arrows stay short enough for the close-ups.

#![allow(clippy::unwrap_used)] // tests may unwrap

use std::collections::BTreeMap;

use kneelog_rerun::log::{ARROW_MAX_M, paths};
use kneelog_rerun::synth::{SynthOptions, session};
use kneelog_rerun::{LogOptions, log_session};
use rerun::archetypes::{Arrows3D, Capsules3D, Points3D};
use rerun::components::{Position3D, Vector3D};
use rerun::log::{Chunk, LogMsg};

/// Every chunk the SDK emitted for a 20 s synthetic fused session, by entity path.
fn chunks() -> BTreeMap<String, Vec<Chunk>> {
    let data = session(&SynthOptions {
        duration_s: 20.0,
        ..SynthOptions::default()
    });
    let (rec, storage) = rerun::RecordingStreamBuilder::new("kneelog_test")
        .memory()
        .unwrap();
    log_session(&rec, &data, &LogOptions::default()).unwrap();
    rec.flush_blocking().unwrap();
    let mut out: BTreeMap<String, Vec<Chunk>> = BTreeMap::new();
    for msg in storage.take() {
        if let LogMsg::ArrowMsg(_, arrow) = msg {
            let chunk = Chunk::from_arrow_msg(&arrow).unwrap();
            let path = chunk.entity_path().to_string();
            out.entry(path.trim_start_matches('/').to_owned())
                .or_default()
                .push(chunk);
        }
    }
    out
}

/// The single point logged at `path`, in its entity's frame.
fn point(chunks: &BTreeMap<String, Vec<Chunk>>, path: &str) -> [f32; 3] {
    let c = Points3D::descriptor_positions().component;
    let pts: Vec<Position3D> = chunks[path]
        .iter()
        .flat_map(|ch| ch.iter_component::<Position3D>(c))
        .flat_map(|v| v.iter().cloned().collect::<Vec<_>>())
        .collect();
    assert_eq!(pts.len(), 1, "{path}");
    pts[0].0.0
}

#[test]
fn shank_names_sit_down_the_shank_clear_of_the_knee_axis_name() {
    let chunks = chunks();
    // The capsules carry no name: a capsule's label sits at the knee, under the knee axis's.
    let labels = Capsules3D::descriptor_labels().component;
    for p in [paths::SHANK_BODY, paths::SHANK_REFERENCE_BODY] {
        assert!(
            chunks[p]
                .iter()
                .all(|c| c.iter_component::<rerun::components::Text>(labels).count() == 0),
            "{p} is labelled at the knee"
        );
    }
    // The names, in the shank frames (origin at the knee, x up the shank, z the knee axis).
    let fused = point(&chunks, paths::SHANK_LABEL);
    let reference = point(&chunks, paths::SHANK_REFERENCE_LABEL);
    // The knee axis's name, in the thigh frame: beside the knee, along the axis (z).
    let axis = point(&chunks, paths::KNEE_AXIS_LABEL);
    for (name, p) in [("fused", fused), ("reference", reference)] {
        // Below the knee along the shank, whatever the knee angle: rotations about z keep
        // the distance from the knee and the name stays on the knee axis's plane z = 0.
        assert!(
            p[1] == 0.0 && p[2] == 0.0,
            "{name} off the shank axis: {p:?}"
        );
        let down = -p[0];
        assert!(down > 0.15, "{name} name {down} m from the knee");
        let from_axis_name = (down * down + axis[2] * axis[2]).sqrt();
        assert!(from_axis_name > 0.2, "{name}: {from_axis_name} m");
    }
    assert!(
        (fused[0] - reference[0]).abs() > 0.1,
        "the two names overlap"
    );
}

#[test]
fn accelerometer_arrows_stay_inside_the_close_ups() {
    let chunks = chunks();
    let c = Arrows3D::descriptor_vectors().component;
    for p in [paths::THIGH_ACCEL_VECTOR, paths::SHANK_ACCEL_VECTOR] {
        let lengths: Vec<f32> = chunks[p]
            .iter()
            .flat_map(|ch| ch.iter_component::<Vector3D>(c))
            .flat_map(|v| {
                v.iter()
                    .map(|x| x.0.0.iter().map(|c| c * c).sum::<f32>().sqrt())
                    .collect::<Vec<_>>()
            })
            .collect();
        assert!(lengths.len() > 100, "{p}: {} arrows", lengths.len());
        let longest = lengths.iter().copied().fold(0.0_f32, f32::max);
        assert!(longest <= ARROW_MAX_M as f32 + 1e-6, "{p}: {longest} m");
        // At rest an arrow is about 1 g long: 0.08 m at the default scale.
        let median = {
            let mut l = lengths.clone();
            l.sort_by(f32::total_cmp);
            l[l.len() / 2]
        };
        assert!(median > 0.06 && median < 0.1, "{p}: median {median} m");
    }
}
