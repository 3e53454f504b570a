//! `print-proc` as a process: bad settings and an unusable journal are refused before any
//! service is opened, with what is wrong.

use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_print-proc");

fn run(name: &str, toml: &str, journal: &std::path::Path) -> (Option<i32>, String) {
    let path = std::env::temp_dir().join(format!("print-cli-{name}-{}.toml", std::process::id()));
    std::fs::write(&path, toml).expect("config");
    let out = Command::new(BIN)
        .args(["--instance", &format!("t-prt-{name}-{}", std::process::id())])
        .arg("--config")
        .arg(&path)
        .arg("--journal")
        .arg(journal)
        .output()
        .expect("print-proc");
    let _ = std::fs::remove_file(&path);
    (out.status.code(), String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn bad_settings_and_an_unwritable_journal_are_refused() {
    let tmp = std::env::temp_dir().join(format!("print-cli-{}.jsonl", std::process::id()));
    let (code, err) = run("horizon", "[print]\nhorizon_ms = 0.5\n", &tmp);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("print.horizon_ms"), "{err}");
    let (code, err) = run("key", "[print]\nflight = 3\n", &tmp);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("flight"), "{err}");
    let nowhere = std::path::Path::new("/nonexistent-dir/journal.jsonl");
    let (code, err) = run("journal", "", nowhere);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("journal") && err.contains("nonexistent-dir"), "{err}");
    let _ = std::fs::remove_file(&tmp);
}
