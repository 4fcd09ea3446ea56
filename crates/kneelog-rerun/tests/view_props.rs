//! The blueprint a saved session is sent with: every view's time axis spans the whole
//! timeline, so the plots open on the whole session and not on a minute around the cursor;
//! the accelerometer close-ups have their own camera.

#![allow(clippy::unwrap_used)] // tests may unwrap

use std::collections::BTreeMap;

use kneelog_rerun::blueprint::{Layout, blueprint_with_gait};
use kneelog_rerun::log::paths;
use kneelog_rerun::view_props::{
    CLOSE_UP_EYE, CLOSE_UP_TARGET, EYE_LOOK_TARGET, EYE_POSITION, TIME_AXIS_VIEW_RANGE,
    blueprint_messages, views,
};
use rerun::blueprint::components::TimeRange;
use rerun::components::Position3D;
use rerun::datatypes::TimeRangeBoundary;
use rerun::log::{Chunk, LogMsg};

/// The values of component `C` logged per entity path of the blueprint store.
fn logged<C: rerun::Component + Clone>(
    msgs: &[LogMsg],
    component: &'static str,
) -> BTreeMap<String, Vec<C>> {
    let mut out: BTreeMap<String, Vec<C>> = BTreeMap::new();
    for msg in msgs {
        let LogMsg::ArrowMsg(store, arrow) = msg else {
            continue;
        };
        assert!(store.is_blueprint(), "a recording message in the blueprint");
        let chunk = Chunk::from_arrow_msg(arrow).unwrap();
        for values in chunk.iter_component::<C>(component.into()) {
            out.entry(chunk.entity_path().to_string())
                .or_default()
                .extend(values.iter().cloned());
        }
    }
    out
}

#[test]
fn every_view_opens_on_the_whole_timeline() {
    for layout in [Layout::Clinician, Layout::Alignment] {
        for gait in [false, true] {
            let bp = blueprint_with_gait(layout, Some((1_000_000_000, 5_000_000_000)), gait);
            let msgs = blueprint_messages("kneelog", &bp).unwrap();
            assert!(
                matches!(msgs.last(), Some(LogMsg::BlueprintActivationCommand(c)) if c.make_active),
                "the blueprint must end with its activation"
            );
            let id = msgs[0].store_id().clone();
            assert!(id.is_blueprint());
            assert!(
                msgs.iter().all(|m| m.store_id() == &id),
                "one blueprint store"
            );
            let views = views(&msgs).unwrap();
            assert!(views.len() >= 6, "{layout:?}: {} views", views.len());
            let ranges: BTreeMap<String, Vec<TimeRange>> = logged(&msgs, TIME_AXIS_VIEW_RANGE);
            let eyes: BTreeMap<String, Vec<Position3D>> = logged(&msgs, EYE_POSITION);
            let targets: BTreeMap<String, Vec<Position3D>> = logged(&msgs, EYE_LOOK_TARGET);
            let mut close_ups = 0;
            for (v, origin) in &views {
                let close_up = origin == paths::THIGH_ACCEL || origin == paths::SHANK_ACCEL;
                let eye = eyes.get(&format!("/{v}/EyeControls3D"));
                if close_up {
                    close_ups += 1;
                    assert_eq!(eye.map(|e| e[0].0.0), Some(CLOSE_UP_EYE), "{origin}");
                    let t = targets.get(&format!("/{v}/EyeControls3D")).unwrap();
                    assert_eq!(t[0].0.0, CLOSE_UP_TARGET);
                } else {
                    assert!(eye.is_none(), "{origin}: a camera outside the close-ups");
                }
                let r = ranges
                    .get(&format!("/{v}/TimeAxis"))
                    .unwrap_or_else(|| panic!("{layout:?}: no TimeAxis for {v}"));
                assert_eq!(r.len(), 1);
                assert_eq!(r[0].0.start, TimeRangeBoundary::Infinite);
                assert_eq!(r[0].0.end, TimeRangeBoundary::Infinite);
            }
            assert_eq!(ranges.len(), views.len(), "a TimeAxis outside the views");
            let expected = if layout == Layout::Alignment { 2 } else { 0 };
            assert_eq!(close_ups, expected, "{layout:?}: close-ups");
        }
    }
}
