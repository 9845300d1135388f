//! Bad scenario files are refused with a message naming the file, the key and the value.

use nmpc_core::{Scenario, ScenarioError};

fn base() -> String {
    nmpc_core::scenario::BUILTIN[0].1.to_string()
}

fn load(text: &str) -> Result<Scenario, ScenarioError> {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.toml");
    std::fs::write(&path, text).unwrap();
    Scenario::from_file(&path)
}

fn message(text: &str) -> String {
    load(text)
        .map(|_| ())
        .expect_err("must be refused")
        .to_string()
}

#[test]
fn unknown_key_is_named() {
    let m = message(&base().replace("kb_per_s2 = 1e8", "kb_per_s2 = 1e8\nkc_per_s3 = 5.0"));
    assert!(m.contains("bad.toml"), "{m}");
    assert!(m.contains("kc_per_s3"), "{m}");
    assert!(m.contains("unknown field"), "{m}");
}

#[test]
fn wrong_type_is_named() {
    let m = message(&base().replace("duration_s = 6.0", "duration_s = \"six\""));
    assert!(
        m.contains("bad.toml") && m.contains("duration_s") && m.contains("six"),
        "{m}"
    );
}

#[test]
fn negative_period_is_named() {
    let m = message(&base().replace("period_us = 100.0", "period_us = -100.0"));
    assert!(
        m.contains("bad.toml") && m.contains("`period_us` = -100"),
        "{m}"
    );
    assert!(m.contains("greater than 0"), "{m}");
}

#[test]
fn impossible_values_are_named() {
    let cases = [
        ("ka_per_s = 1e4", "ka_per_s = 0.0", "observer.ka_per_s"),
        (
            "amplitude_rad = [1.0, 0.8]",
            "amplitude_rad = [1.0]",
            "reference.amplitude_rad",
        ),
        (
            "window_start_s = 0.5",
            "window_start_s = 7.0",
            "bounds.window_start_s",
        ),
        (
            "tracking_error_rad = 1e-4",
            "tracking_error_rad = -1e-4",
            "bounds.tracking_error_rad",
        ),
        (
            "horizon_s = 1e-3",
            "horizon_s = 1e-3\ntorque_limit_n_m = [100.0, 0.0]",
            "controller.torque_limit_n_m",
        ),
        (
            "omega_rad_s = 1.0",
            "omega_rad_s = 1.0\nrise_time_s = 1.0",
            "reference.rise_time_s",
        ),
        ("kind = \"none\"", "kind = \"lyapunov\"", "estimator.p_diag"),
        (
            "kind = \"none\"",
            "kind = \"none\"\ngamma_diag = [1.0, 1.0]",
            "estimator.gamma_diag",
        ),
        (
            "kind = \"none\"",
            "kind = \"integral\"\nl_n_m_s_per_rad = [1.0, 1.0]\nq_diag = [1.0, 1.0, 1.0, 1.0]",
            "estimator.q_diag",
        ),
        (
            "kind = \"none\"",
            "kind = \"lyapunov\"\np_diag = [1.0, 1.0, 1.0, 1.0]\nl_n_m_s_per_rad = [1.0, 1.0]",
            "estimator.l_n_m_s_per_rad",
        ),
        ("duration_s = 6.0", "duration_s = nan", "duration_s"),
    ];
    for (from, to, key) in cases {
        let text = base().replace(from, to);
        assert_ne!(text, base(), "case {to} did not apply");
        let m = message(&text);
        assert!(m.contains("bad.toml") && m.contains(key), "{to}: {m}");
    }
}

#[test]
fn unknown_name_lists_the_builtins() {
    let m = Scenario::load("no-such-scenario")
        .map(|_| ())
        .unwrap_err()
        .to_string();
    assert!(
        m.contains("no-such-scenario") && m.contains("paper-nominal"),
        "{m}"
    );
}

#[test]
fn missing_file_is_named() {
    let m = Scenario::from_file(std::path::Path::new("/nonexistent/x.toml"))
        .map(|_| ())
        .unwrap_err()
        .to_string();
    assert!(
        m.contains("/nonexistent/x.toml") && m.contains("cannot read"),
        "{m}"
    );
}

#[test]
fn lyapunov_p_from_q_is_accepted() {
    let text = base().replace(
        "kind = \"none\"",
        "kind = \"lyapunov\"\nq_diag = [1.0, 1.0, 1.0, 1.0]",
    );
    let s = load(&text).unwrap();
    assert!(matches!(
        s.estimator,
        nmpc_core::estimator::EstimatorLaw::Lyapunov { .. }
    ));
}
