//! The Stretch message layer and the kinematic robot simulator.

use std::time::{Duration, Instant};

use drivers::sim::stretch::SimStretch;
use drivers::stretch::*;

#[test]
fn python_json_tokens_outside_strings_only() {
    let t = r#"{"a": NaN, "b": -Infinity, "c": Infinity, "s": "NaN and Infinity stay", "e": "quote \" NaN", "n": 1.5}"#;
    let v = parse_python_json(t).unwrap();
    assert!(v["a"].is_null() && v["b"].is_null() && v["c"].is_null());
    assert_eq!(v["s"], "NaN and Infinity stay");
    assert_eq!(v["e"], "quote \" NaN");
    assert_eq!(v["n"], 1.5);
    assert!(matches!(
        parse_python_json("{oops"),
        Err(StretchError::Json(_))
    ));
}

#[test]
fn commands_round_trip_and_refuse_nan() {
    let c = Command {
        x: Some(0.1),
        z: Some(0.9),
        gripper: Some(25.0),
        ..Command::default()
    };
    let j = c.to_json(7).unwrap();
    let v: serde_json::Value = serde_json::from_str(&j).unwrap();
    assert_eq!(v["message_id"], 7);
    assert!(v.get("y").is_none(), "unset fields are not sent");
    assert_eq!(Command::from_json(&j).unwrap(), c);
    let bad = Command {
        y: Some(f64::NAN),
        ..Command::default()
    };
    assert!(matches!(
        bad.to_json(0),
        Err(StretchError::NonFinite { key: "y", .. })
    ));
    // unknown keys are ignored, as the ViPER robot does
    assert_eq!(
        Command::from_json(r#"{"z": 0.5, "dance": 1}"#).unwrap().z,
        Some(0.5)
    );
}

#[test]
fn simulated_robot_follows_vipers_semantics() {
    let mut r = SimStretch::default();
    r.apply(&Command {
        x: Some(0.1),
        z: Some(0.9),
        y: Some(2.0),
        ..Command::default()
    });
    r.apply(&Command {
        x: Some(0.1),
        ..Command::default()
    });
    for _ in 0..200 {
        r.step(0.02);
    }
    let p = PosDict::from_status(&r.status()).unwrap();
    assert!((p.x - 0.2).abs() < 1e-9, "x is relative: two +0.1 moves");
    assert!((p.z - 0.9).abs() < 1e-9, "z is absolute");
    assert!((p.y - 0.52).abs() < 1e-9, "arm clamped to its 0.52 m limit");
    // speeds: the lift needs time to travel
    let mut r = SimStretch::default();
    r.apply(&Command {
        z: Some(0.2),
        ..Command::default()
    });
    r.step(1.0);
    assert!(
        (PosDict::from_status(&r.status()).unwrap().z - 0.6).abs() < 1e-9,
        "0.15 m/s for 1 s from 0.75"
    );
    let e = r.status();
    assert_eq!(PosDict::from_status(&e).unwrap().entries()[13].0, "gripper");
}

#[test]
fn status_without_dex_wrist_and_missing_fields() {
    let mut v = SimStretch::default().status();
    v["end_of_arm"]
        .as_object_mut()
        .unwrap()
        .remove("wrist_roll");
    v["end_of_arm"]
        .as_object_mut()
        .unwrap()
        .remove("wrist_pitch");
    let p = PosDict::from_status(&v).unwrap();
    assert_eq!((p.roll, p.pitch), (None, None));
    assert_eq!(p.entries()[10], ("roll", 0.0));
    v.as_object_mut().unwrap().remove("lift");
    assert!(
        PosDict::from_status(&v)
            .unwrap_err()
            .to_string()
            .contains("lift.force")
    );
}

#[test]
fn stale_status_blocks_motion() {
    let mut c = StatusCache::new(Duration::from_millis(200));
    let t0 = Instant::now();
    assert!(matches!(c.fresh(t0), Err(StretchError::NoStatus)));
    c.update(
        PosDict::from_status(&SimStretch::default().status()).unwrap(),
        t0,
    );
    assert!(c.fresh(t0 + Duration::from_millis(150)).is_ok());
    assert!(matches!(
        c.fresh(t0 + Duration::from_millis(250)),
        Err(StretchError::Stale { .. })
    ));
}
