//! What `tap pub` and `tap serve` accept as a message: JSON of the topic's type (missing fields
//! take their defaults), checked against what its consumer can act on. One function, so that a
//! viewer's command is refused exactly when the same command on the command line would be.
//!
//! For the two topics a viewer may publish on, the shapes Foxglove's panels send are accepted too:
//! a `geometry_msgs/Twist` (`linear.x`, `angular.z`) on `cmd/velocity` and a pose
//! (`geometry_msgs/PoseStamped` or `Pose`: `position`, `orientation` quaternion) on `nav/goal`.

use crate::decode::Codec;
use crate::error::{Error, PayloadError};
use serde_json::{Value, json};
use shared_types::messages::velocity_source;

/// Topics a viewer may publish on through `tap serve`.
pub const CLIENT_TOPICS: &[&str] = &["nav/goal", "cmd/velocity"];

fn num(v: &Value, ptr: &str) -> Option<f64> {
    v.pointer(ptr).and_then(Value::as_f64)
}

/// Rewrites a Foxglove panel's message into our type's fields; other JSON is returned unchanged.
pub fn translate(topic: &str, v: &Value) -> Result<Value, PayloadError> {
    match topic {
        "cmd/velocity" if v.get("linear").is_some() || v.get("angular").is_some() => {
            let vx = num(v, "/linear/x").unwrap_or(0.0);
            let wz = num(v, "/angular/z").unwrap_or(0.0);
            // The chair cannot strafe or roll: a Twist asking for it is not this robot's command.
            for p in ["/linear/y", "/linear/z", "/angular/x", "/angular/y"] {
                if let Some(x) = num(v, p)
                    && x != 0.0
                {
                    return Err(PayloadError::Invalid(format!(
                        "Twist {p} = {x}: the chair drives only forward (linear.x) and turns (angular.z)"
                    )));
                }
            }
            Ok(json!({"v_mps": vx, "omega_radps": wz, "source": velocity_source::TAP}))
        }
        "nav/goal"
            if v.get("pose").is_some_and(Value::is_object) || v.get("position").is_some() =>
        {
            let p = v.get("pose").unwrap_or(v);
            let missing = |c: &str| PayloadError::Invalid(format!("pose without position.{c}"));
            let x = num(p, "/position/x").ok_or_else(|| missing("x"))?;
            let y = num(p, "/position/y").ok_or_else(|| missing("y"))?;
            let q = [
                num(p, "/orientation/x").unwrap_or(0.0),
                num(p, "/orientation/y").unwrap_or(0.0),
                num(p, "/orientation/z").unwrap_or(0.0),
                num(p, "/orientation/w").unwrap_or(1.0),
            ];
            let n = q.iter().map(|c| c * c).sum::<f64>().sqrt();
            if n.is_nan() || n <= 1e-9 {
                return Err(PayloadError::invalid(
                    "pose orientation is a zero quaternion",
                ));
            }
            let [qx, qy, qz, qw] = q.map(|c| c / n);
            let heading = (2.0 * (qw * qz + qx * qy)).atan2(1.0 - 2.0 * (qy * qy + qz * qz));
            Ok(json!({"pose": [x, y, heading]}))
        }
        _ => Ok(v.clone()),
    }
}

/// The sample for `topic` from JSON, or why it is refused.
pub fn message(topic: &str, codec: &dyn Codec, v: &Value) -> Result<Vec<u8>, Error> {
    let bytes = translate(topic, v)
        .and_then(|v| codec.parse_json(&v))
        .map_err(Error::decode("bad message for", topic))?;
    let full = codec
        .to_json(&bytes)
        .map_err(Error::decode("decoding the message built for", topic))?;
    check(topic, &full).map_err(Error::decode("refused on", topic))?;
    Ok(bytes)
}

/// Range checks of the commands a consumer acts on.
fn check(topic: &str, m: &Value) -> Result<(), PayloadError> {
    match topic {
        "cmd/velocity" => {
            let (v, w) = (
                num(m, "/v_mps").unwrap_or(f64::NAN),
                num(m, "/omega_radps").unwrap_or(f64::NAN),
            );
            let limits = teleop::Limits::default();
            let c = teleop::clamp_command(v, w, &limits).map_err(|e| PayloadError::Refused {
                what: "by the teleop check".into(),
                source: e.into(),
            })?;
            if c.was_clamped() {
                return Err(PayloadError::Invalid(format!(
                    "v {v} m/s, omega {w} rad/s is outside the teleop limits (v {} .. {} m/s, |omega| <= {} rad/s)",
                    limits.v_min_mps, limits.v_max_mps, limits.omega_max_radps
                )));
            }
            Ok(())
        }
        "nav/goal" => {
            let t = num(m, "/tolerance_m").unwrap_or(0.0);
            if t < 0.0 {
                return Err(PayloadError::Invalid(format!(
                    "tolerance_m = {t} must be >= 0"
                )));
            }
            Ok(())
        }
        _ => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::decode::registered;
    use shared_types::{Message, NavGoal, VelocityCommand};

    #[test]
    fn our_json_and_foxglove_shapes_are_accepted() {
        let c = registered(VelocityCommand::TYPE_NAME).unwrap();
        let b = message("cmd/velocity", &*c, &json!({"v_mps": 0.3})).unwrap();
        assert_eq!(c.to_json(&b).unwrap()["v_mps"], 0.3);
        let b = message(
            "cmd/velocity",
            &*c,
            &json!({"linear": {"x": 0.2, "y": 0.0, "z": 0.0}, "angular": {"x": 0.0, "y": 0.0, "z": -0.1}}),
        )
        .unwrap();
        let v = c.to_json(&b).unwrap();
        assert_eq!(
            (v["v_mps"].as_f64(), v["omega_radps"].as_f64()),
            (Some(0.2), Some(-0.1))
        );
        assert_eq!(v["source"], velocity_source::TAP);

        let g = registered(NavGoal::TYPE_NAME).unwrap();
        let yaw = 1.2f64;
        let pose = json!({"header": {"frame_id": "map"}, "pose": {"position": {"x": 8.6, "y": 2.0, "z": 0.0},
            "orientation": {"x": 0.0, "y": 0.0, "z": (yaw / 2.0).sin(), "w": (yaw / 2.0).cos()}}});
        let v = g
            .to_json(&message("nav/goal", &*g, &pose).unwrap())
            .unwrap();
        assert_eq!(v["pose"][0], 8.6);
        assert!((v["pose"][2].as_f64().unwrap() - yaw).abs() < 1e-12);
        let v = g
            .to_json(&message("nav/goal", &*g, &json!({"pose": [1.0, 2.0, 0.5]})).unwrap())
            .unwrap();
        assert_eq!(v["pose"], json!([1.0, 2.0, 0.5]));
    }

    #[test]
    fn bad_commands_are_refused_naming_the_problem() {
        let c = registered(VelocityCommand::TYPE_NAME).unwrap();
        let e = message("cmd/velocity", &*c, &json!({"v_mps": 2.0}))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("outside the teleop limits") && e.contains("0.45"),
            "{e}"
        );
        let e = message("cmd/velocity", &*c, &json!({"speed": 1.0}))
            .unwrap_err()
            .to_string();
        assert!(e.contains("unknown field 'speed'"), "{e}");
        let e = message(
            "cmd/velocity",
            &*c,
            &json!({"linear": {"x": 0.1, "y": 0.3}}),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("linear/y"), "{e}");
        let g = registered(NavGoal::TYPE_NAME).unwrap();
        let e = message("nav/goal", &*g, &json!({"pose": [1.0, 2.0]}))
            .unwrap_err()
            .to_string();
        assert!(e.contains("bad message for 'nav/goal'"), "{e}");
        let e = message("nav/goal", &*g, &json!({"pose": {"position": {"y": 1.0}}}))
            .unwrap_err()
            .to_string();
        assert!(e.contains("position.x"), "{e}");
        let e = message(
            "nav/goal",
            &*g,
            &json!({"pose": [1.0, 2.0, 0.0], "tolerance_m": -1.0}),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("tolerance_m"), "{e}");
    }
}
