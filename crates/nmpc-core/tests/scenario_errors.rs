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
        ("kind = \"none\"", "kind = \"lyapunov\"", "estimator.p_source"),
        (
            "kind = \"none\"",
            "kind = \"none\"\ngamma_diag = [1.0, 1.0]",
            "estimator.gamma_diag",
        ),
        (
            "kind = \"none\"",
            "kind = \"integral\"\nl_n_m_s_per_rad = [1.0, 1.0]\nq_position_diag = [1.0, 1.0]",
            "estimator.q_position_diag",
        ),
        (
            "kind = \"none\"",
            "kind = \"lyapunov\"\np_source = \"literal\"\np_diag = [1.0, 1.0, 1.0, 1.0]\nl_n_m_s_per_rad = [1.0, 1.0]",
            "estimator.l_n_m_s_per_rad",
        ),
        ("duration_s = 6.0", "duration_s = nan", "duration_s"),
        (
            "eta_at_s = 3.0",
            "eta_at_s = 6.5",
            "`steady.eta_at_s` = 6.5: must be in [0, 6] s",
        ),
        (
            "mean_error_to_s = 4.0",
            "mean_error_to_s = 2.0",
            "`steady.mean_error_to_s` = 2: must be after mean_error_from_s",
        ),
        (
            "mean_error_from_s = 2.0",
            "mean_error_from_s = -1.0",
            "`steady.mean_error_from_s` = -1",
        ),
        ("eta_at_s = 3.0", "eta_at_s = 3.0\neta_at_ms = 3.0", "eta_at_ms"),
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

fn lyapunov(keys: &str) -> String {
    base().replace("kind = \"none\"", &format!("kind = \"lyapunov\"\n{keys}"))
}

/// Every reading of P in (35) that `p_source` names is accepted with its own keys, and the
/// law gets the blocks it says: P21 and P22 of B^T P e^ = P21 e_q + P22 e_v.
#[test]
fn each_p_source_gives_its_blocks() {
    use nmpc_core::estimator::EstimatorLaw;
    use nmpc_core::Matrix;
    let blocks = |keys: &str| match load(&lyapunov(keys)).unwrap().estimator {
        EstimatorLaw::Lyapunov { p21, p22, .. } => (p21, p22),
        other => panic!("{keys}: {other:?}"),
    };
    let eye = Matrix::<2>::identity();
    let (p21, p22) = blocks("p_source = \"literal\"\np_diag = [1e6, 1e6, 1e6, 1e6]");
    assert_eq!((p21, p22), (Matrix::<2>::zeros(), eye * 1e6));
    let (p21, p22) = blocks("p_source = \"position-error\"\np_position_diag = [1e6, 2e6]");
    assert_eq!(
        p21,
        Matrix::<2>::from_diagonal(&nmpc_core::Vector::<2>::new(1e6, 2e6))
    );
    assert_eq!(p22, Matrix::<2>::zeros());
    // (18) for A1 = [0 I; -k1 I -k2 I] and Q = diag(qq I, qv I) has the closed form
    // P21 = qq / (2 k1), P22 = (qq / k1 + qv) / (2 k2): for qq = 1e12, qv = 1 and the paper's
    // k1 = 10 / (3 T^2), k2 = 5 / (2 T), T = 1e-3 s, P21 = 1.5e5 and P22 = 60.0002.
    let (p21, p22) = blocks(
        "p_source = \"lyapunov-18\"\nq_position_diag = [1e12, 1e12]\nq_velocity_diag = [1.0, 1.0]",
    );
    let (k1, k2) = (10.0 / 3.0 * 1e6, 2500.0);
    for (got, want) in [
        (p21, 1e12 / (2.0 * k1)),
        (p22, (1e12 / k1 + 1.0) / (2.0 * k2)),
    ] {
        assert!(
            (got - eye * want).abs().max() < 1e-9 * want,
            "{got} vs {want}"
        );
    }
    assert!((p21[(0, 0)] - 1.5e5).abs() < 1e-6 && (p22[(0, 0)] - 60.0002).abs() < 1e-9);
}

/// A Lyapunov estimator whose keys do not fit its `p_source` is refused naming the file,
/// the key and the value.
#[test]
fn inconsistent_lyapunov_keys_are_named_with_their_value() {
    let cases = [
        // p_source missing.
        ("p_diag = [1.0, 1.0, 1.0, 1.0]", "`estimator.p_source` = (missing)"),
        // A value that names no reading (serde names the key and the variants).
        ("p_source = \"both\"", "p_source"),
        // A key of another reading.
        (
            "p_source = \"literal\"\np_diag = [1.0, 1.0, 1.0, 1.0]\nq_position_diag = [1e12, 1e12]",
            "`estimator.q_position_diag` = [1000000000000.0, 1000000000000.0]",
        ),
        (
            "p_source = \"lyapunov-18\"\nq_position_diag = [1e12, 1e12]\nq_velocity_diag = [1.0, 1.0]\np_position_diag = [1e6, 1e6]",
            "`estimator.p_position_diag` = [1000000.0, 1000000.0]: applies only with p_source = \"position-error\", not \"lyapunov-18\"",
        ),
        (
            "p_source = \"position-error\"\np_diag = [1.0, 1.0, 1.0, 1.0]",
            "`estimator.p_diag` = [1.0, 1.0, 1.0, 1.0]: applies only with p_source = \"literal\"",
        ),
        // A required key missing.
        (
            "p_source = \"lyapunov-18\"\nq_position_diag = [1e12, 1e12]",
            "`estimator.q_velocity_diag` = (missing): required with p_source = \"lyapunov-18\"",
        ),
        ("p_source = \"position-error\"", "`estimator.p_position_diag` = (missing)"),
        // Wrong sizes and signs.
        (
            "p_source = \"position-error\"\np_position_diag = [1e6, 1e6, 1e6, 1e6]",
            "`estimator.p_position_diag` = [1000000.0, 1000000.0, 1000000.0, 1000000.0]: needs 2 values",
        ),
        (
            "p_source = \"literal\"\np_diag = [1e6, 1e6]",
            "`estimator.p_diag` = [1000000.0, 1000000.0]: needs 4 values",
        ),
        (
            "p_source = \"lyapunov-18\"\nq_position_diag = [1e12, -1.0]\nq_velocity_diag = [1.0, 1.0]",
            "`estimator.q_position_diag` = [1000000000000.0, -1.0]: every value must be greater than 0",
        ),
        // The old single key is gone: refused as unknown.
        ("p_source = \"lyapunov-18\"\nq_diag = [1.0, 1.0, 1.0, 1.0]", "unknown field `q_diag`"),
    ];
    for (keys, want) in cases {
        let m = message(&lyapunov(keys));
        assert!(
            m.contains("bad.toml") && m.contains(want),
            "{keys}:\n{m}\nwanted {want}"
        );
    }
    // p_source belongs to the Lyapunov estimator only.
    let m = message(&base().replace("kind = \"none\"", "kind = \"none\"\np_source = \"literal\""));
    assert!(
        m.contains("bad.toml")
            && m.contains(
                "`estimator.p_source` = \"literal\": applies only with kind = \"lyapunov\""
            ),
        "{m}"
    );
}

#[test]
fn a_brake_time_constant_below_the_period_is_named() {
    for (value, reason) in [
        ("5e-5", "at least the period"),
        ("0.0", "greater than 0"),
        ("-1e-3", "greater than 0"),
    ] {
        let m = message(&format!(
            "{}\n[safety]\nbrake_time_constant_s = {value}\n",
            base()
        ));
        assert!(
            m.contains("bad.toml") && m.contains("safety.brake_time_constant_s"),
            "{m}"
        );
        assert!(m.contains(reason), "{value}: {m}");
    }
    // One period is the shortest allowed; the default is the brake.
    let s = load(&format!(
        "{}\n[safety]\nbrake_time_constant_s = 1e-4\n",
        base()
    ))
    .unwrap();
    assert_eq!(s.safety.brake_time_constant_s, 1e-4);
    assert_eq!(
        load(&base()).unwrap().safety.safe_mode,
        nmpc_core::safety::SafeMode::Brake
    );
}
