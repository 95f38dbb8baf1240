//! Tests of the wire schema: the documented examples, and every way a payload can be bad.

use super::*;

/// Decodes `json` as `T`, encodes it again and checks nothing was lost or added.
fn check_golden<T: WireMessage>(json: &str) {
    let decoded: T = decode(json.as_bytes()).unwrap_or_else(|e| panic!("{}: {e}", T::NAME));
    let reencoded: serde_json::Value = serde_json::from_slice(&encode(&decoded)).unwrap();
    let documented: serde_json::Value = serde_json::from_str(json).unwrap();
    assert_eq!(
        reencoded,
        documented,
        "{} example in docs/protocol.md drifted from the code",
        T::NAME
    );
}

#[test]
fn documented_examples_match_the_code() {
    let examples = examples::all();
    let mut names: Vec<&str> = examples.iter().map(|(name, _)| *name).collect();
    for (name, json) in &examples {
        match *name {
            "TrackUpdate" => check_golden::<TrackUpdate>(json),
            "FrameMeta" => check_golden::<FrameMeta>(json),
            "RobotStatus" => check_golden::<RobotStatus>(json),
            name if name.starts_with("Command:") => check_golden::<Command>(json),
            name if name.starts_with("CommandAck:") => check_golden::<CommandAck>(json),
            "JournalPage" => check_golden::<JournalPage>(json),
            "JournalCount" => check_golden::<JournalCount>(json),
            other => panic!("docs/protocol.md has a golden example of unknown type {other}"),
        }
    }
    names.sort();
    for required in [
        "TrackUpdate",
        "FrameMeta",
        "RobotStatus",
        "JournalPage",
        "JournalCount",
    ] {
        assert!(
            names.contains(&required),
            "docs/protocol.md lacks a {required} example"
        );
    }
    // Every command action and both ack outcomes have an example.
    for action in [
        "select_track",
        "select_region",
        "release",
        "stop",
        "resume",
        "set_mode",
        "set_stream",
    ] {
        assert!(
            names.contains(&format!("Command:{action}").as_str()),
            "no Command:{action} example"
        );
    }
    for outcome in ["accepted", "rejected"] {
        assert!(
            names.contains(&format!("CommandAck:{outcome}").as_str()),
            "no CommandAck:{outcome} example"
        );
    }
}

fn example(name: &str) -> &'static str {
    examples::get(name).unwrap_or_else(|| panic!("docs/protocol.md has no {name} example"))
}

#[test]
fn wrong_or_missing_version_is_a_typed_error() {
    let mut status: serde_json::Value = serde_json::from_str(example("RobotStatus")).unwrap();
    status["schema"] = 2.into();
    let bytes = serde_json::to_vec(&status).unwrap();
    assert!(matches!(
        decode::<RobotStatus>(&bytes),
        Err(WireError::UnsupportedVersion {
            message: "RobotStatus",
            found: 2
        })
    ));

    status["schema"] = "1".into();
    let bytes = serde_json::to_vec(&status).unwrap();
    assert!(matches!(
        decode::<RobotStatus>(&bytes),
        Err(WireError::MissingVersion { .. })
    ));

    status.as_object_mut().unwrap().remove("schema");
    let bytes = serde_json::to_vec(&status).unwrap();
    assert!(matches!(
        decode::<RobotStatus>(&bytes),
        Err(WireError::MissingVersion { .. })
    ));
}

#[test]
fn malformed_payloads_are_typed_errors() {
    let cases: &[&[u8]] = &[
        b"",
        b"not json",
        b"[1,2,3]",
        b"{\"schema\":1}",
        b"{\"schema\":1,\"robot_id\":\"r/1\"}",
        &[0xFF, 0xFE, 0x00, 0x01],
        b"{\"schema\":1,\"robot_id\":\"r1\",\"seq\":-4}",
    ];
    for bytes in cases {
        for result in [
            decode::<TrackUpdate>(bytes).err(),
            decode::<RobotStatus>(bytes).err(),
            decode::<Command>(bytes).err(),
            decode::<CommandAck>(bytes).err(),
            decode::<FrameMeta>(bytes).err(),
            decode::<JournalPage>(bytes).err(),
        ] {
            let error = result
                .unwrap_or_else(|| panic!("{:?} was accepted", String::from_utf8_lossy(bytes)));
            assert!(matches!(error, WireError::Malformed { .. }), "{error}");
        }
    }
}

/// serde reads a number past `f32::MAX` as infinity and serde_json writes that
/// back as `null`: a message carrying one would be stored and then be unreadable.
#[test]
fn a_number_too_large_for_a_float_is_malformed() {
    let tracks = [
        ("\"confidence\": 0.91", "\"confidence\": 1e39"),
        ("\"x_px_s\": -12.5", "\"x_px_s\": -1e39"),
    ];
    for (from, to) in tracks {
        let json = example("TrackUpdate").replacen(from, to, 1);
        assert_ne!(json, example("TrackUpdate"), "{from}");
        let error = decode::<TrackUpdate>(json.as_bytes()).unwrap_err();
        assert!(
            matches!(error, WireError::Malformed { .. }),
            "{to}: {error}"
        );
        assert!(error.to_string().contains("32-bit float"), "{error}");
    }
    let statuses = [
        ("\"voltage_v\": 11.7", "\"voltage_v\": 1e39"),
        ("\"percent\": 64.0", "\"percent\": 1e40"),
        ("\"yaw_rate\": -0.12", "\"yaw_rate\": 1e39"),
        ("\"max_fps\": 10.0", "\"max_fps\": 1e39"),
    ];
    for (from, to) in statuses {
        let json = example("RobotStatus").replacen(from, to, 1);
        assert_ne!(json, example("RobotStatus"), "{from}");
        let error = decode::<RobotStatus>(json.as_bytes()).unwrap_err();
        assert!(
            matches!(error, WireError::Malformed { .. }),
            "{to}: {error}"
        );
    }
    // The largest finite value still reads, and a battery without a percentage too.
    let json = example("TrackUpdate").replacen("\"confidence\": 0.91", "\"confidence\": 3.4e38", 1);
    assert!(decode::<TrackUpdate>(json.as_bytes()).is_ok());
    let json = example("RobotStatus").replacen(", \"percent\": 64.0", "", 1);
    assert_ne!(json, example("RobotStatus"));
    let status = decode::<RobotStatus>(json.as_bytes()).unwrap();
    assert_eq!(status.battery.map(|b| b.percent), Some(None));
}

#[test]
fn a_mistyped_field_names_itself() {
    let json = example("TrackUpdate").replace("\"frame_seq\": 1207", "\"frame_seq\": \"x\"");
    let error = decode::<TrackUpdate>(json.as_bytes())
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("TrackUpdate payload is malformed"),
        "{error}"
    );
    assert!(error.contains("invalid type"), "{error}");
}

#[test]
fn oversized_payloads_are_refused_before_parsing() {
    let bytes = vec![b' '; MAX_JSON_BYTES + 1];
    assert!(matches!(
        decode::<Command>(&bytes),
        Err(WireError::TooLarge { .. })
    ));
    let jpeg = vec![0u8; MAX_JPEG_BYTES + 1];
    assert!(matches!(check_jpeg(&jpeg), Err(WireError::TooLarge { .. })));
}

#[test]
fn frames_need_metadata_and_a_whole_jpeg() {
    let meta = example("FrameMeta").as_bytes();
    let whole = [0xFF, 0xD8, 0x01, 0x02, 0xFF, 0xD9];
    assert_eq!(decode_frame(&whole, Some(meta)).unwrap().frame_seq, 1207);
    assert!(matches!(
        decode_frame(&whole, None),
        Err(WireError::MissingAttachment)
    ));
    assert!(matches!(
        decode_frame(&whole[..4], Some(meta)),
        Err(WireError::BadJpeg { .. })
    ));
    assert!(matches!(
        decode_frame(b"GIF89a", Some(meta)),
        Err(WireError::BadJpeg { .. })
    ));
    assert!(matches!(
        decode_frame(&whole, Some(b"{}")),
        Err(WireError::MissingVersion { .. })
    ));
}

#[test]
fn a_rejection_shows_its_detail_and_acks_as_reason_and_detail() {
    let rejection = Rejection::new(RejectReason::StaleCommand, "issued 6000 ms ago");
    assert_eq!(rejection.to_string(), "issued 6000 ms ago");
    let outcome = AckOutcome::from(rejection);
    assert_eq!(
        serde_json::to_value(&outcome).unwrap(),
        serde_json::json!({
            "status": "rejected",
            "reason": "stale_command",
            "detail": "issued 6000 ms ago",
        })
    );
}

#[test]
fn command_validation() {
    let mut command: Command = decode(example("Command:select_region").as_bytes()).unwrap();
    assert_eq!(command.validate(), Ok(()));
    let bad_regions = [
        BoxNorm {
            x: 0.9,
            y: 0.1,
            width: 0.2,
            height: 0.1,
        },
        BoxNorm {
            x: -0.1,
            y: 0.1,
            width: 0.2,
            height: 0.1,
        },
        BoxNorm {
            x: 0.1,
            y: 0.1,
            width: 0.0,
            height: 0.1,
        },
        BoxNorm {
            x: f32::NAN,
            y: 0.1,
            width: 0.1,
            height: 0.1,
        },
    ];
    for bbox_norm in bad_regions {
        command.action = CommandAction::SelectRegion { bbox_norm };
        assert_eq!(
            command.validate().unwrap_err().reason,
            RejectReason::RegionOutOfBounds,
            "{bbox_norm:?}"
        );
    }
    let bad_streams = [
        StreamChange {
            max_fps: Some(-1.0),
            jpeg_quality: None,
            scale: None,
            max_kbps: None,
        },
        StreamChange {
            max_fps: None,
            jpeg_quality: Some(0),
            scale: None,
            max_kbps: None,
        },
        StreamChange {
            max_fps: None,
            jpeg_quality: Some(101),
            scale: None,
            max_kbps: None,
        },
        StreamChange {
            max_fps: None,
            jpeg_quality: None,
            scale: Some(1.5),
            max_kbps: None,
        },
        StreamChange {
            max_fps: None,
            jpeg_quality: None,
            scale: Some(0.0),
            max_kbps: None,
        },
        StreamChange {
            max_fps: None,
            jpeg_quality: None,
            scale: None,
            max_kbps: Some(MAX_STREAM_KBPS + 1),
        },
    ];
    for change in bad_streams {
        command.action = CommandAction::SetStream { change };
        assert_eq!(
            command.validate().unwrap_err().reason,
            RejectReason::InvalidArgument,
            "{change:?}"
        );
    }
    command.action = CommandAction::Stop;
    command.command_id = String::new();
    assert_eq!(
        command.validate().unwrap_err().reason,
        RejectReason::InvalidArgument
    );
}

#[test]
fn journal_query_parameters() {
    assert_eq!(
        JournalQuery::parse("").unwrap(),
        JournalQuery {
            since: 0,
            limit: 1000
        }
    );
    assert_eq!(
        JournalQuery::parse("since=42;limit=5").unwrap(),
        JournalQuery {
            since: 42,
            limit: 5
        }
    );
    assert_eq!(
        JournalQuery::parse("limit=7&since=3").unwrap(),
        JournalQuery { since: 3, limit: 7 }
    );
    let query = JournalQuery {
        since: 9,
        limit: 20,
    };
    assert_eq!(JournalQuery::parse(&query.to_parameters()).unwrap(), query);
    for bad in [
        "since=-1",
        "since=x",
        "limit=0",
        "limit=10001",
        "until=3",
        "since",
        "since=1;until=5;count=1",
    ] {
        assert!(JournalQuery::parse(bad).is_err(), "{bad:?} was accepted");
    }
}

#[test]
fn journal_count_parameters() {
    let count = |since, until| JournalRequest::Count(JournalCountQuery { since, until });
    let cases: &[(&str, Result<JournalRequest, &str>)] = &[
        ("since=5;until=9;count=1", Ok(count(5, Some(9)))),
        ("count=1&until=9&since=5", Ok(count(5, Some(9)))),
        ("since=5;count=1", Ok(count(5, None))),
        ("count=1", Ok(count(0, None))),
        (
            "since=5;limit=7",
            Ok(JournalRequest::Page(JournalQuery { since: 5, limit: 7 })),
        ),
        (
            "since=5;until=5;count=1",
            Err("until=5 must be greater than since=5"),
        ),
        (
            "since=9;until=5;count=1",
            Err("until=5 must be greater than since=9"),
        ),
        (
            "until=x;count=1",
            Err("until=\"x\" is not a sequence number"),
        ),
        (
            "until=-1;count=1",
            Err("until=\"-1\" is not a sequence number"),
        ),
        ("limit=many", Err("limit=\"many\" is not a count")),
        (
            "since=1;until=5",
            Err("until is only accepted with count=1"),
        ),
        (
            "count=0",
            Err("count=\"0\": the only count mode is count=1"),
        ),
        (
            "count=yes",
            Err("count=\"yes\": the only count mode is count=1"),
        ),
        ("count", Err("count=\"\": the only count mode is count=1")),
        (
            "count=1;limit=10",
            Err("limit does not apply to a count query (count=1)"),
        ),
        (
            "count=1;tracks=1",
            Err("unknown journal query parameter \"tracks\""),
        ),
    ];
    for (parameters, expected) in cases {
        let parsed = JournalRequest::parse(parameters);
        assert_eq!(
            parsed.map_err(|e| e.to_string()),
            expected.map_err(str::to_owned),
            "{parameters}"
        );
    }
    for query in [
        JournalCountQuery {
            since: 3,
            until: Some(40),
        },
        JournalCountQuery {
            since: 0,
            until: None,
        },
    ] {
        assert_eq!(
            JournalRequest::parse(&query.to_parameters()).unwrap(),
            JournalRequest::Count(query)
        );
    }
}

#[test]
fn box_spaces_convert_both_ways() {
    let image = ImageSize {
        width_px: 640,
        height_px: 480,
    };
    let bbox_in_image = BoxPx {
        x: 320.0,
        y: 120.0,
        width: 64.0,
        height: 48.0,
    };
    let bbox_norm = bbox_in_image.to_norm(image);
    assert_eq!(
        bbox_norm,
        BoxNorm {
            x: 0.5,
            y: 0.25,
            width: 0.1,
            height: 0.1
        }
    );
    assert_eq!(bbox_norm.to_px(image), bbox_in_image);
    assert_eq!(bbox_in_image.center(), (352.0, 144.0));
}

#[test]
fn encoded_messages_take_the_fast_path_prefix() {
    let update: TrackUpdate = decode(example("TrackUpdate").as_bytes()).unwrap();
    let bytes = encode(&update);
    assert!(
        bytes.starts_with(ENCODED_PREFIX),
        "{}",
        String::from_utf8_lossy(&bytes[..20])
    );
    assert_eq!(
        ENCODED_PREFIX,
        format!("{{\"schema\":{SCHEMA_VERSION},").as_bytes(),
        "prefix follows the version"
    );
    // A payload in another field order still decodes through the probe.
    let mut reordered: serde_json::Value = serde_json::from_slice(&bytes).unwrap();
    let schema = reordered.as_object_mut().unwrap().remove("schema").unwrap();
    reordered
        .as_object_mut()
        .unwrap()
        .insert("schema".into(), schema);
    let text = serde_json::to_string(&reordered).unwrap();
    assert!(!text.starts_with("{\"schema\""));
    assert_eq!(decode::<TrackUpdate>(text.as_bytes()).unwrap(), update);
}

#[test]
fn the_frame_budget_is_optional_on_the_wire() {
    // A status and a set_stream from before `max_kbps`: no budget, nothing changed.
    let old_status = example("RobotStatus")
        .replace(", \"max_kbps\": 800", "")
        .replace(",\n  \"frames_over_budget\": 12", "");
    assert!(!old_status.contains("max_kbps") && !old_status.contains("frames_over_budget"));
    let status = decode::<RobotStatus>(old_status.as_bytes()).unwrap();
    assert_eq!((status.stream.max_kbps, status.frames_over_budget), (0, 0));
    let old_command = r#"{"schema":1,"robot_id":"sphere-01","command_id":"c1","issued_by":"ana","issued_at_us":1,
        "action":{"type":"set_stream","change":{"max_fps":5.0}}}"#;
    let command = decode::<Command>(old_command.as_bytes()).unwrap();
    let CommandAction::SetStream { change } = command.action else {
        panic!("{command:?}")
    };
    assert_eq!(change.max_kbps, None);
    for max_kbps in [0, 700, MAX_STREAM_KBPS] {
        let change = StreamChange {
            max_fps: None,
            jpeg_quality: None,
            scale: None,
            max_kbps: Some(max_kbps),
        };
        assert_eq!(change.validate(), Ok(()), "{max_kbps}");
    }
}

#[test]
fn the_mcu_health_fields_are_optional_on_the_wire() {
    // A status from before the MCU link supervision: health unknown, no counts.
    let mut status: serde_json::Value = serde_json::from_str(example("RobotStatus")).unwrap();
    let mcu = status["mcu"].as_object_mut().unwrap();
    mcu.retain(|key, _| ["link", "mode_in_force", "in_water", "faults"].contains(&key.as_str()));
    let old = decode::<RobotStatus>(&serde_json::to_vec(&status).unwrap()).unwrap();
    assert_eq!(old.mcu.health, None);
    assert_eq!(old.mcu.reconciled, None);
    assert_eq!((old.mcu.mode_failures, old.mcu.reboots), (0, 0));
    // Every health state has its documented name, and a new one is refused clearly.
    for (health, name) in [
        (McuHealth::Connected, "connected"),
        (McuHealth::Connecting, "connecting"),
        (McuHealth::Unresponsive, "unresponsive"),
        (McuHealth::Rebooted, "rebooted"),
        (McuHealth::Disconnected, "disconnected"),
    ] {
        assert_eq!(serde_json::to_value(health).unwrap(), name);
        assert_eq!(
            health.name(),
            name,
            "events and metrics spell it as the wire"
        );
        assert!(
            example("RobotStatus").contains("\"health\": \"connected\"")
                && crate::wire::examples::PROTOCOL_MD.contains(&format!("`{name}`")),
            "{name} is documented"
        );
    }
    let mut status: serde_json::Value = serde_json::from_str(example("RobotStatus")).unwrap();
    status["mcu"]["health"] = "asleep".into();
    assert!(decode::<RobotStatus>(&serde_json::to_vec(&status).unwrap()).is_err());
}
