//! A peer built with another schema: its services are refused by this build, and the error
//! names the peer's schema.

use iceoryx2::prelude::*;
use servo_runtime::ipc::{self, Inlet, Outlet};
use shm_schema::{service, StageTruth, SCHEMA_VERSION};

/// `StageTruth` as a build of schema v1 would publish it (the layout is beside the point:
/// the type's name carries its schema).
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[type_name("servo.StageTruth.v1")]
#[repr(C)]
struct OldStageTruth {
    seq: u64,
    t_ns: u64,
    pos_um: [f64; 2],
}

#[test]
fn a_service_made_by_a_peer_of_another_schema_is_refused_naming_both_schemas() {
    let instance = format!("schema-{}", std::process::id());
    let node = ipc::node(&instance, "old-peer").expect("node");
    let old = Outlet::<OldStageTruth>::new(&node, &instance, service::SIM_TRUTH).expect("the old peer's service");
    assert_eq!(
        ipc::service_types(&instance, service::SIM_TRUTH),
        Some(vec!["servo.StageTruth.v1".to_string()])
    );
    let ours = ipc::node(&instance, "new-peer").expect("node");
    let err = Inlet::<StageTruth>::new(&ours, &instance, service::SIM_TRUTH)
        .map(|_| ())
        .expect_err("another schema must be refused");
    let text = format!("{err:#}");
    assert!(text.contains("sim/truth"), "{text}");
    assert!(text.contains("servo.StageTruth.v1"), "{text}");
    assert!(text.contains(&format!("schema v{SCHEMA_VERSION}")), "{text}");
    drop(old);
    drop((node, ours));
    assert!(
        ipc::services_of(&instance).is_empty(),
        "{:?}",
        ipc::services_of(&instance)
    );
}
