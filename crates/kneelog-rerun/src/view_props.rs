//! View properties the Rust blueprint API of rerun 0.36.3 cannot set: the plots' time axis
//! and the accelerometer close-ups' camera.
//!
//! `View::add_property` is crate-private in the SDK (and the `rerun` crate does not re-export
//! the blueprint archetypes), so the blueprint is rendered to its messages first, and the
//! properties' components are logged, under the archetypes' own descriptors, into the same
//! blueprint store on each view's path before the blueprint is sent:
//! - every view gets a `TimeAxis` whose range is the whole timeline. Without it a time-series
//!   view shows about a minute around the time cursor: a saved session opened at its end
//!   showed its last ~50 s and an empty stretch after the data. Views that are not time
//!   series do not read the property.
//! - the accelerometer close-ups get an `EyeControls3D` looking at the sensor box from the
//!   front, left and above, at a distance that frames the box, the segment axes and the
//!   (clamped) measured-acceleration arrow. The default camera frames the bounds of
//!   everything the view ever showed, arrows at impacts included, and cut the box off.

use rerun::blueprint::components::{TimeRange, ViewOrigin};
use rerun::blueprint::{Blueprint, BlueprintActivation};
use rerun::components::{Position3D, Vector3D};
use rerun::datatypes::{TimeRangeBoundary, Vec3D};
use rerun::log::{Chunk, LogMsg};
use rerun::{ComponentBatch, ComponentDescriptor, SerializedComponentBatch};

use crate::ViewError;
use crate::log::paths;

/// `TimeAxis:view_range`, the component of a time-series view's x range.
pub const TIME_AXIS_VIEW_RANGE: &str = "TimeAxis:view_range";
/// `EyeControls3D:position`, a 3D view's camera position.
pub const EYE_POSITION: &str = "EyeControls3D:position";
/// `EyeControls3D:look_target`, the point a 3D view's camera looks at.
pub const EYE_LOOK_TARGET: &str = "EyeControls3D:look_target";
/// `EyeControls3D:eye_up`, a 3D view's camera up direction.
pub const EYE_UP: &str = "EyeControls3D:eye_up";
/// `ViewBlueprint:space_origin`, a view's origin entity.
pub const VIEW_ORIGIN: &str = "ViewBlueprint:space_origin";

/// The time range every view opens with: unbounded on both sides, i.e. the whole timeline.
pub fn whole_timeline() -> TimeRange {
    TimeRange(rerun::datatypes::TimeRange {
        start: TimeRangeBoundary::Infinite,
        end: TimeRangeBoundary::Infinite,
    })
}

/// `value` serialized as the component `component` of blueprint archetype `archetype`
/// (full name), of type `component_type`.
fn batch(
    value: &dyn ComponentBatch,
    archetype: &'static str,
    component: &'static str,
    component_type: &'static str,
) -> Result<SerializedComponentBatch, ViewError> {
    value
        .serialized(ComponentDescriptor {
            archetype: Some(archetype.into()),
            component: component.into(),
            component_type: Some(component_type.into()),
        })
        .ok_or_else(|| ViewError::Internal(format!("{component} does not serialize")))
}

/// What an accelerometer close-up looks at, m in the mount frame (x up the segment, y
/// forward, z left): the middle of the box and the segment axes' tips.
pub const CLOSE_UP_TARGET: [f32; 3] = [0.04, 0.03, 0.03];
/// Where its camera sits, m in the mount frame: 0.22 m from the target, in front, to the left
/// and above, so the 0.1 m axes and the arrows (at most [`crate::log::ARROW_MAX_M`]) fit.
pub const CLOSE_UP_EYE: [f32; 3] = [0.11, 0.21, 0.13];

/// The camera of an accelerometer close-up (a view whose origin is a sensor mount), as
/// `EyeControls3D` components.
pub fn close_up_eye() -> Result<Vec<SerializedComponentBatch>, ViewError> {
    const EYE: &str = "rerun.blueprint.archetypes.EyeControls3D";
    const POS: &str = "rerun.components.Position3D";
    Ok(vec![
        batch(&Position3D(Vec3D(CLOSE_UP_EYE)), EYE, EYE_POSITION, POS)?,
        batch(
            &Position3D(Vec3D(CLOSE_UP_TARGET)),
            EYE,
            EYE_LOOK_TARGET,
            POS,
        )?,
        batch(
            &Vector3D(Vec3D([1.0, 0.0, 0.0])),
            EYE,
            EYE_UP,
            "rerun.components.Vector3D",
        )?,
    ])
}

/// Each view of `msgs` as (blueprint path `view/<id>`, space origin), in the order seen.
pub fn views(msgs: &[LogMsg]) -> Result<Vec<(String, String)>, ViewError> {
    let origin: rerun::ComponentIdentifier = VIEW_ORIGIN.into();
    let mut out: Vec<(String, String)> = Vec::new();
    for msg in msgs {
        let LogMsg::ArrowMsg(store, arrow) = msg else {
            continue;
        };
        if !store.is_blueprint() {
            continue;
        }
        let chunk = Chunk::from_arrow_msg(arrow).map_err(|e| ViewError::Rerun(e.to_string()))?;
        let path = chunk.entity_path().to_string();
        let parts: Vec<&str> = path.trim_start_matches('/').split('/').collect();
        let ["view", id] = parts.as_slice() else {
            continue;
        };
        for values in chunk.iter_component::<ViewOrigin>(origin) {
            if let Some(o) = values.first() {
                let p = format!("view/{id}");
                if !out.iter().any(|(q, _)| q == &p) {
                    out.push((p, o.0.to_string().trim_start_matches('/').to_owned()));
                }
            }
        }
    }
    Ok(out)
}

/// Whether a view with this origin is an accelerometer close-up.
fn is_close_up(origin: &str) -> bool {
    origin == paths::THIGH_ACCEL || origin == paths::SHANK_ACCEL
}

/// The messages of `bp` (made active at once) with the properties above added; the last
/// message is the blueprint's activation command.
pub fn blueprint_messages(
    application: &'static str,
    bp: &Blueprint,
) -> Result<Vec<LogMsg>, ViewError> {
    let (capture, storage) = rerun::RecordingStreamBuilder::new(application).memory()?;
    bp.send(
        &capture,
        BlueprintActivation {
            make_active: true,
            make_default: true,
        },
    )?;
    capture
        .flush_blocking()
        .map_err(|e| ViewError::Rerun(e.to_string()))?;
    let mut msgs: Vec<LogMsg> = storage.take();
    let Some(pos) = msgs
        .iter()
        .position(|m| matches!(m, LogMsg::BlueprintActivationCommand(_)))
    else {
        return Err(ViewError::Internal(
            "the blueprint produced no activation command".into(),
        ));
    };
    let activation = msgs.remove(pos);
    let blueprint_id = activation.store_id().clone();
    // Only the blueprint store's messages: the capture recording has its own store info.
    msgs.retain(|m| m.store_id() == &blueprint_id);

    let (props, props_storage) = rerun::RecordingStreamBuilder::new(application)
        .recording_id(blueprint_id.recording_id().clone())
        .blueprint()
        .memory()?;
    // The viewer reads blueprint data on this timeline, as the SDK's own blueprint does.
    props.set_time_sequence("blueprint", 0);
    let axis = batch(
        &whole_timeline(),
        "rerun.blueprint.archetypes.TimeAxis",
        TIME_AXIS_VIEW_RANGE,
        "rerun.blueprint.components.TimeRange",
    )?;
    for (path, origin) in views(&msgs)? {
        props.log_serialized_batches(format!("{path}/TimeAxis"), false, [axis.clone()])?;
        if is_close_up(&origin) {
            props.log_serialized_batches(
                format!("{path}/EyeControls3D"),
                false,
                close_up_eye()?,
            )?;
        }
    }
    props
        .flush_blocking()
        .map_err(|e| ViewError::Rerun(e.to_string()))?;
    msgs.extend(
        props_storage
            .take()
            .into_iter()
            .filter(|m| matches!(m, LogMsg::ArrowMsg(..)) && m.store_id() == &blueprint_id),
    );
    msgs.push(activation);
    Ok(msgs)
}

/// Sends `bp` to `rec` as [`blueprint_messages`] builds it.
pub fn send_blueprint(
    rec: &rerun::RecordingStream,
    application: &'static str,
    bp: &Blueprint,
) -> Result<(), ViewError> {
    let mut msgs = blueprint_messages(application, bp)?;
    match msgs.pop() {
        Some(LogMsg::BlueprintActivationCommand(cmd)) => {
            rec.send_blueprint(msgs, cmd);
            Ok(())
        }
        _ => Err(ViewError::Internal(
            "blueprint messages end without their activation command".into(),
        )),
    }
}
