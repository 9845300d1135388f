//! Input files are read with a cap; what a run would do other than asked is refused or noted
//! (issue 10, items 3 and 5); a run that checks no tick is not ok (item 4).

use nmpc_core::faults::FaultPlan;
use nmpc_core::input::MAX_INPUT_FILE_BYTES;
use nmpc_core::{simulate, Assessor, Scenario, Status, JOINTS};

fn disturbance_none() -> String {
    nmpc_core::scenario::BUILTIN
        .iter()
        .find(|(n, _)| *n == "paper-disturbance-none")
        .unwrap()
        .1
        .to_string()
}

#[test]
fn an_endless_or_huge_scenario_file_is_refused_after_the_cap() {
    // An endless file is no regular file: refused before a byte is read.
    let e = Scenario::load("/dev/zero").unwrap_err();
    let m = e.to_string();
    assert!(
        m.contains("/dev/zero") && m.contains("not a regular file (a character device)"),
        "{m}"
    );
    let e = FaultPlan::from_file(std::path::Path::new("/dev/zero"), 1e-4, 6.0).unwrap_err();
    assert!(
        e.to_string().contains("/dev/zero: not a regular file"),
        "{e}"
    );
    let dir = tempfile::tempdir().unwrap();
    let big = dir.path().join("big.toml");
    let mut text = disturbance_none();
    text.push_str(&"# padding\n".repeat((MAX_INPUT_FILE_BYTES / 10 + 1) as usize));
    std::fs::write(&big, &text).unwrap();
    let m = Scenario::from_file(&big).unwrap_err().to_string();
    assert!(
        m.contains("big.toml") && m.contains("larger than 1048576"),
        "{m}"
    );
    // At the cap exactly it is read.
    let ok = dir.path().join("ok.toml");
    let base = disturbance_none();
    let pad = MAX_INPUT_FILE_BYTES as usize - base.len();
    std::fs::write(&ok, format!("{base}{}", "#".repeat(pad))).unwrap();
    Scenario::from_file(&ok).unwrap();
}

#[test]
fn a_disturbance_after_the_scenarios_end_is_refused_and_one_cut_off_by_duration_is_noted() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("late.toml");
    let text = disturbance_none().replace(
        "start_s = 0.5\nend_s = 4.0",
        "start_s = 100.0\nend_s = 101.0",
    );
    std::fs::write(&path, text).unwrap();
    let m = Scenario::from_file(&path).unwrap_err().to_string();
    assert!(
        m.contains("late.toml") && m.contains("disturbance[0].start_s") && m.contains("100"),
        "{m}"
    );
    let s = Scenario::load("paper-disturbance-none")
        .unwrap()
        .with_duration(0.4)
        .unwrap();
    assert!(
        s.notes
            .iter()
            .any(|n| n.contains("disturbance[0] starts at 0.5 s")),
        "{:?}",
        s.notes
    );
    assert!(
        s.notes.iter().any(|n| n.contains("no tick is checked")),
        "{:?}",
        s.notes
    );
    assert!(Scenario::load("paper-disturbance-none")
        .unwrap()
        .notes
        .is_empty());
}

#[test]
fn a_duration_that_is_not_a_whole_number_of_periods_is_noted() {
    let s = Scenario::load("paper-nominal")
        .unwrap()
        .with_duration(0.00017)
        .unwrap();
    assert_eq!(s.ticks, 2);
    assert!(
        s.notes
            .iter()
            .any(|n| n.contains("not a whole number of 100 us periods") && n.contains("2 ticks")),
        "{:?}",
        s.notes
    );
    let s = Scenario::load("paper-nominal")
        .unwrap()
        .with_duration(0.7)
        .unwrap();
    assert!(s.notes.is_empty(), "{:?}", s.notes);
}

#[test]
fn a_fault_that_runs_past_the_end_is_refused() {
    let h = 1e-4;
    let plan = |text: &str| FaultPlan::from_toml(text, "p.toml", "p", h, 1.0);
    let m = plan("[[fault]]\nkind = \"delay\"\ntarget = \"controller\"\nstart_s = 0.9\nticks = 2000\nextra_us = 10\n")
        .unwrap_err()
        .to_string();
    assert!(
        m.contains("p.toml") && m.contains("fault[0].ticks") && m.contains("past the run's end"),
        "{m}"
    );
    let m = plan(
        "[[fault]]\nkind = \"stop\"\ntarget = \"observer\"\nstart_s = 0.9\nduration_s = 0.5\n",
    )
    .unwrap_err()
    .to_string();
    assert!(m.contains("fault[0].duration_s"), "{m}");
    // Ending on the last tick is inside.
    plan("[[fault]]\nkind = \"drop\"\ntarget = \"controller\"\nstart_s = 0.9\nticks = 1000\n")
        .unwrap();
}

#[test]
fn a_run_that_checks_no_tick_is_unchecked_not_ok() {
    for duration in [0.4, 1e-4] {
        let s = Scenario::load("paper-nominal")
            .unwrap()
            .with_duration(duration)
            .unwrap();
        let mut a = Assessor::<JOINTS>::new(s.bounds);
        simulate(&s, |row| a.push(row));
        let a = a.finish();
        assert_eq!(a.window_ticks, 0);
        assert_eq!(a.status, Status::Unchecked, "--duration {duration}");
        assert_eq!(a.status.exit_code(), 4);
    }
    assert_eq!(Status::Ok.with_unchecked_ticks(3), Status::Incomplete);
    assert_eq!(Status::Ok.with_unchecked_ticks(0), Status::Ok);
    assert_eq!(
        Status::BoundsViolated.with_unchecked_ticks(3),
        Status::BoundsViolated
    );
    assert_eq!(
        serde_json::to_value(Status::Incomplete).unwrap(),
        serde_json::json!("incomplete")
    );
}
