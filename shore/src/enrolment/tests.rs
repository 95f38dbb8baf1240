//! Unit tests of the fleet's keys and enrolment lists.

use super::*;

#[test]
fn init_then_enroll_writes_identities_and_the_enrolled_list() {
    let dir = tempfile::tempdir().unwrap();
    let fleet = dir.path().join("fleet");
    init(&fleet, &["shore.example".into()]).unwrap();
    let robot = RobotId::new("sphere-01").unwrap();
    let identity = enroll(&fleet, &robot, &[]).unwrap();
    for file in [
        IDENTITY_CA_FILE,
        IDENTITY_CERTIFICATE_FILE,
        IDENTITY_KEY_FILE,
    ] {
        assert!(identity.join(file).is_file(), "{file}");
        assert!(fleet.join(SHORE_DIR).join(file).is_file(), "{file}");
    }
    let mode = std::fs::metadata(identity.join(IDENTITY_KEY_FILE))
        .unwrap()
        .permissions();
    assert_eq!(
        std::os::unix::fs::PermissionsExt::mode(&mode) & 0o777,
        0o600
    );
    assert_eq!(
        enrolled(&fleet.join(SHORE_DIR)).unwrap(),
        std::slice::from_ref(&robot)
    );

    // Refusals: a second init, a second enrolment, the shore's name, no CA.
    assert!(matches!(
        init(&fleet, &[]),
        Err(FleetError::AlreadyInitialised(_))
    ));
    assert!(matches!(
        enroll(&fleet, &robot, &[]),
        Err(FleetError::AlreadyEnrolled(..))
    ));
    assert!(matches!(
        enroll(&fleet, &RobotId::new("shore").unwrap(), &[]),
        Err(FleetError::ReservedName)
    ));
    assert!(matches!(
        enroll(&dir.path().join("none"), &robot, &[]),
        Err(FleetError::NotInitialised(_))
    ));
    let bad = enroll(
        &fleet,
        &RobotId::new("sphere-02").unwrap(),
        &["bäd.example".into()],
    );
    assert!(
        bad.unwrap_err()
            .to_string()
            .starts_with("invalid certificate name")
    );
}

#[test]
fn a_router_is_enrolled_apart_from_robots_and_carries_the_lists() {
    use seatrack_common::session::AccessControl;
    let dir = tempfile::tempdir().unwrap();
    let fleet = dir.path().join("fleet");
    init(&fleet, &[]).unwrap();
    let early = RobotId::new("sphere-01").unwrap();
    enroll(&fleet, &early, &[]).unwrap();
    let boat = RobotId::new("router-boat").unwrap();
    let identity = enroll_router(&fleet, &boat, &["boat.example".into()]).unwrap();
    assert_eq!(identity, fleet.join(ROUTERS_DIR).join("router-boat"));
    for file in [
        IDENTITY_CA_FILE,
        IDENTITY_CERTIFICATE_FILE,
        IDENTITY_KEY_FILE,
        ENROLLED_ROBOTS_FILE,
        ENROLLED_ROUTERS_FILE,
    ] {
        assert!(identity.join(file).is_file(), "{file}");
    }
    // A robot enrolled later reaches the router's list too; a second router
    // reaches the first one's.
    let late = RobotId::new("sphere-02").unwrap();
    enroll(&fleet, &late, &[]).unwrap();
    let shore_router = RobotId::new("router-shore").unwrap();
    enroll_router(&fleet, &shore_router, &[]).unwrap();
    let expected = AccessControl {
        robots: vec![early.clone(), late.clone()],
        routers: vec![boat.clone(), shore_router.clone()],
    };
    for node in [fleet.join(SHORE_DIR), identity.clone()] {
        assert_eq!(AccessControl::load(&node).unwrap(), expected, "{node:?}");
    }
    // A router is not a robot.
    assert_eq!(
        enrolled(&fleet.join(SHORE_DIR)).unwrap(),
        [early.clone(), late]
    );

    // One name space: no robot under a router's name, no router under a robot's.
    assert!(matches!(
        enroll(&fleet, &boat, &[]),
        Err(FleetError::NameTaken {
            kind: NodeKind::Router,
            ..
        })
    ));
    assert!(matches!(
        enroll_router(&fleet, &early, &[]),
        Err(FleetError::NameTaken {
            kind: NodeKind::Robot,
            ..
        })
    ));
    assert!(matches!(
        enroll_router(&fleet, &boat, &[]),
        Err(FleetError::AlreadyEnrolled(NodeKind::Router, ..))
    ));
    assert!(matches!(
        enroll_router(&fleet, &RobotId::new("shore").unwrap(), &[]),
        Err(FleetError::ReservedName)
    ));
    // A robot's identity is no router's: it holds no lists.
    let robot_identity = fleet.join(ROBOTS_DIR).join("sphere-01");
    assert!(
        AccessControl::load(&robot_identity)
            .unwrap_err()
            .to_string()
            .contains("enroll-router")
    );
}

#[test]
fn a_revoked_robot_leaves_every_list_loses_its_key_and_is_never_enrolled_again() {
    use seatrack_common::session::AccessControl;
    let dir = tempfile::tempdir().unwrap();
    let fleet = dir.path().join("fleet");
    init(&fleet, &[]).unwrap();
    let stolen = RobotId::new("sphere-01").unwrap();
    let kept = RobotId::new("sphere-02").unwrap();
    enroll(&fleet, &stolen, &[]).unwrap();
    enroll(&fleet, &kept, &[]).unwrap();
    let boat = RobotId::new("router-boat").unwrap();
    let router_identity = enroll_router(&fleet, &boat, &[]).unwrap();

    let revoked_robot = revoke(&fleet, &stolen).unwrap();
    assert_eq!(revoked_robot.kind, NodeKind::Robot);
    let key = fleet
        .join(ROBOTS_DIR)
        .join("sphere-01")
        .join(IDENTITY_KEY_FILE);
    assert_eq!(revoked_robot.deleted_key.as_deref(), Some(key.as_path()));
    assert!(!key.exists());
    assert_eq!(
        revoked_robot.updated,
        [fleet.join(SHORE_DIR), router_identity.clone()]
    );
    for node in [fleet.join(SHORE_DIR), router_identity.clone()] {
        assert_eq!(
            AccessControl::load(&node).unwrap().robots,
            std::slice::from_ref(&kept),
            "{node:?}"
        );
    }
    assert_eq!(revoked(&fleet).unwrap(), std::slice::from_ref(&stolen));

    // Enrolling the name again would re-admit the stolen certificate.
    let again = enroll(&fleet, &stolen, &[]).unwrap_err();
    assert!(matches!(again, FleetError::Revoked(_)));
    let message = again.to_string();
    assert!(message.contains("new name"), "{message}");
    assert!(message.contains("re-create the fleet's CA"), "{message}");
    assert!(matches!(
        enroll_router(&fleet, &stolen, &[]),
        Err(FleetError::Revoked(_))
    ));
    assert!(matches!(
        revoke(&fleet, &stolen),
        Err(FleetError::Revoked(_))
    ));
    assert!(matches!(
        revoke(&fleet, &RobotId::new("never-01").unwrap()),
        Err(FleetError::NotEnrolled(_))
    ));

    // A router is revoked the same way, out of the shore's routers.
    let revoked_router = revoke(&fleet, &boat).unwrap();
    assert_eq!(revoked_router.kind, NodeKind::Router);
    assert!(!router_identity.join(IDENTITY_KEY_FILE).exists());
    assert!(enrolled_routers(&fleet.join(SHORE_DIR)).unwrap().is_empty());
    assert_eq!(revoked(&fleet).unwrap(), [stolen, boat]);
    // The kept robot is untouched.
    assert_eq!(enrolled(&fleet.join(SHORE_DIR)).unwrap(), [kept]);
}
