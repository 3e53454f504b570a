//! `control-proc` as a process: a configuration it cannot run is refused before any
//! service is opened, naming the key.

use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_control-proc");

fn refused(name: &str, toml: &str, key: &str) {
    let path = std::env::temp_dir().join(format!("control-cli-{name}-{}.toml", std::process::id()));
    std::fs::write(&path, toml).expect("config");
    let out = Command::new(BIN)
        .args(["--instance", &format!("t-ctl-{name}-{}", std::process::id())])
        .arg("--config")
        .arg(&path)
        .output()
        .expect("control-proc");
    let _ = std::fs::remove_file(&path);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains(key), "{err}");
}

#[test]
fn a_bad_controller_or_job_is_refused_naming_the_key() {
    refused("bw", "[control]\nbandwidth_hz = 1000.0\n", "control.bandwidth_hz");
    refused("cols", "[job]\ncols = [0, 40]\n", "job.cols");
    refused("mode", "[job]\nmode = \"sideways\"\n", "job");
    // A job whose turnarounds cannot stay over the substrate.
    refused(
        "fast",
        "[job]\nspeed_mm_s = 200.0\naccel_m_s2 = 1.0\n",
        "leaves the substrate",
    );
}
