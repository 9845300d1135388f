//! Every public function writes a decodable PNG, and bad inputs give a plot or an error,
//! never a panic.

use std::fs::File;
use std::path::Path;

use nmpc_core::njoint::MAX_JOINTS;
use nmpc_core::{Row, Vector};
use nmpc_plot::{
    plot_latency, plot_run, plot_run_rows, plot_series, plot_traces, plot_xy, LatencySeries,
    PlotError, PlotRows, RunFigures, TracePanel, Window,
};

/// A damped sine tracking run of `n` rows at 10 kHz, with a start-up torque peak of 2.7e7 N m
/// (at tick 0 here; the real runs peak at tick 1).
fn damped_sine(n: usize) -> Vec<Row<2>> {
    (0..n)
        .map(|k| {
            let t = k as f64 * 1e-4;
            let qr = Vector::<2>::new(t.sin(), 0.8 * t.sin());
            let e = Vector::<2>::new(1.0, 1.5) * (0.02 * (-t / 0.5).exp() * (8.0 * t).sin());
            let q = qr + e;
            let obs = Vector::<2>::repeat(0.1 * (-t / 3e-4).exp());
            let u = if k == 0 {
                Vector::<2>::new(2.7e7, 3.1e7)
            } else {
                Vector::<2>::new(150.0 * t.sin(), 90.0 * t.cos())
            };
            Row {
                t,
                q,
                dq: Vector::<2>::new(t.cos(), 0.8 * t.cos()),
                qhat: q + obs,
                dqhat: Vector::<2>::new(t.cos(), 0.8 * t.cos()) - obs * 1e3,
                qr,
                dqr: Vector::<2>::new(t.cos(), 0.8 * t.cos()),
                u,
                eta: Vector::<2>::repeat(if (0.5..4.0).contains(&t) { 10.0 } else { 0.0 }),
            }
        })
        .collect()
}

/// Checks the PNG signature, decodes the header, and returns (width, height) after checking
/// that the title strip has dark pixels (the embedded font rendered).
fn check_png(path: &Path) -> (u32, u32) {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert!(
        bytes.len() > 1000,
        "{} is only {} bytes",
        path.display(),
        bytes.len()
    );
    assert_eq!(
        &bytes[..8],
        b"\x89PNG\r\n\x1a\n",
        "{} is not a PNG",
        path.display()
    );
    let decoder = png::Decoder::new(File::open(path).unwrap());
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!(info.color_type, png::ColorType::Rgb);
    let (w, h) = (info.width, info.height);
    assert!(w >= 400 && h >= 300, "{}: {w}x{h}", path.display());
    let title_rows = &buf[..(w as usize * 3 * 30)];
    let dark = title_rows
        .chunks(3)
        .filter(|p| p.iter().all(|&c| c < 100))
        .count();
    assert!(dark > 50, "{}: no text in the title strip", path.display());
    (w, h)
}

fn marks() -> Vec<Window> {
    vec![
        Window::new(0.5, 4.0, "disturbance"),
        Window::new(5.0, 5.5, "fault"),
    ]
}

#[test]
fn plot_run_writes_four_pngs_for_60000_rows() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let rows = damped_sine(60_000);
    let files = plot_run(&rows, "damped sine", &out, &marks()).unwrap();
    let names: Vec<_> = files
        .iter()
        .map(|p| p.file_name().unwrap().to_str().unwrap().to_string())
        .collect();
    assert_eq!(
        names,
        [
            "angles.png",
            "torques.png",
            "observer_errors.png",
            "eta.png"
        ]
    );
    for f in &files {
        assert_eq!(f.parent().unwrap(), out);
        let (w, _) = check_png(f);
        assert_eq!(w, 1440, "two joints, two panel columns");
    }
    // The torques have a zoomed row: two rows of panels at least.
    let (_, h) = check_png(&files[1]);
    assert!(h > 600, "torques.png is {h} high");
    // No temporary files left behind.
    let left: Vec<_> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .filter(|n| n.to_string_lossy().ends_with(".tmp"))
        .collect();
    assert!(left.is_empty(), "{left:?}");
}

#[test]
fn plot_run_on_no_rows_is_no_data_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let err = plot_run::<2>(&[], "empty", dir.path(), &[]).unwrap_err();
    assert!(matches!(err, PlotError::NoData { .. }), "{err}");
    assert_eq!(err.path(), dir.path().join("angles.png"));
    assert!(err.to_string().contains("angles.png"), "{err}");
}

#[test]
fn plot_run_survives_a_diverged_run() {
    let dir = tempfile::tempdir().unwrap();
    let mut rows = damped_sine(20_000);
    for (k, r) in rows.iter_mut().enumerate().skip(15_000) {
        let g = 10f64.powf((k - 15_000) as f64 * 0.01);
        r.q *= g;
        r.u *= g;
        r.eta *= g;
        if k > 17_000 {
            r.q[0] = 1e30;
            r.u[1] = -1e300;
            r.dq[0] = f64::NAN;
            r.eta[1] = f64::INFINITY;
        }
        if k > 19_000 {
            r.t = f64::NAN;
        }
    }
    let files = plot_run(&rows, "diverged", dir.path(), &marks()).unwrap();
    for f in &files {
        check_png(f);
    }
}

#[test]
fn plot_run_survives_degenerate_rows() {
    let dir = tempfile::tempdir().unwrap();
    let nan = Vector::<2>::repeat(f64::NAN);
    let all_nan = Row {
        t: 0.0,
        q: nan,
        dq: nan,
        qhat: nan,
        dqhat: nan,
        qr: nan,
        dqr: nan,
        u: nan,
        eta: nan,
    };
    // One row, all values NaN: drawn, with empty panels.
    for f in plot_run(&[all_nan], "", &dir.path().join("nan"), &[]).unwrap() {
        check_png(&f);
    }
    // One good row.
    let one = damped_sine(1);
    for f in plot_run(&one, "one row", &dir.path().join("one"), &[]).unwrap() {
        check_png(&f);
    }
    // Constant values, odd windows (reversed, non-finite, outside the run).
    let mut flat = damped_sine(500);
    for r in &mut flat {
        r.q = Vector::<2>::zeros();
        r.u = Vector::<2>::repeat(1.0);
    }
    let odd = [
        Window::new(0.04, 0.01, "reversed"),
        Window::new(f64::NAN, 1.0, "nan"),
        Window::new(10.0, 20.0, "after"),
        Window::new(-1.0, 1.0, "covers all"),
    ];
    for f in plot_run(&flat, "flat", &dir.path().join("flat"), &odd).unwrap() {
        check_png(&f);
    }
    // No finite time at all: no data.
    let mut no_t = damped_sine(10);
    for r in &mut no_t {
        r.t = f64::NAN;
    }
    let err = plot_run(&no_t, "no t", &dir.path().join("no_t"), &[]).unwrap_err();
    assert!(matches!(err, PlotError::NoData { .. }), "{err}");
}

#[test]
fn plot_run_reports_an_unusable_directory() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("not_a_dir");
    std::fs::write(&file, b"x").unwrap();
    let err = plot_run(&damped_sine(100), "x", &file.join("sub"), &[]).unwrap_err();
    assert!(matches!(err, PlotError::CreateDir { .. }), "{err}");
    assert!(err.to_string().contains("not_a_dir"), "{err}");
}

/// A 2 s run at 10 kHz of an arm of `n` joints, as the loop hands it over (rows of the
/// capacity), kept by [`PlotRows`]: each joint swings, its tracking error is a slow 1 mrad
/// wave (no zoomed twin), its observer starts 0.05 rad and 50 rad/s off and converges in a
/// millisecond (zoomed twins), its torque stays within 80 % of `limit` (20 N m without
/// one), and eta steps at 0.5 s.
fn arm_run(n: usize, limit: &[f64]) -> PlotRows {
    let ticks = 20_000u64;
    let mut kept = PlotRows::for_joints(ticks, n, true);
    for k in 0..ticks {
        let t = k as f64 * 1e-4;
        let mut r = Row::<MAX_JOINTS>::zeros(t);
        for (i, limit) in limit.iter().enumerate().take(n) {
            let w = 1.0 + 0.1 * i as f64;
            let qr = 0.3 * (w * t).sin();
            let obs = (-t / 1e-3).exp();
            r.qr[i] = qr;
            r.q[i] = qr + 1e-3 * (3.0 * t).sin();
            r.qhat[i] = r.q[i] - 0.05 * obs;
            r.dq[i] = 0.3 * w * (w * t).cos();
            r.dqhat[i] = r.dq[i] + 50.0 * obs;
            let amplitude = if limit.is_finite() { 0.8 * limit } else { 20.0 };
            r.u[i] = amplitude * (2.0 * t + i as f64).sin();
            r.eta[i] = if t >= 0.5 { 2.0 } else { 0.0 };
        }
        kept.push(k, &r);
    }
    kept
}

/// The RGB pixels of a PNG.
fn pixels(path: &Path) -> Vec<u8> {
    let mut reader = png::Decoder::new(File::open(path).unwrap())
        .read_info()
        .unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    buf.truncate(info.buffer_size());
    buf
}

/// The pixels of the dashed torque limits' colour (the only thing drawn in it on
/// `torques.png`).
fn limit_pixels(path: &Path) -> usize {
    pixels(path)
        .chunks(3)
        .filter(|p| p == &[214, 39, 40])
        .count()
}

#[test]
fn a_7_joint_run_draws_one_row_of_panels_per_joint_with_its_torque_limits() {
    let dir = tempfile::tempdir().unwrap();
    let limit = [87.0, 87.0, 87.0, 87.0, 12.0, 12.0, f64::INFINITY];
    let rows = arm_run(7, &limit);
    assert_eq!((rows.rows().len(), rows.rows().joints()), (20_000, 7));
    let names: Vec<String> = (1..=7).map(|i| format!("panda_joint{i}")).collect();
    let figures = RunFigures {
        title: "panda (synthetic)",
        marks: &marks(),
        torque_limit: &limit,
        joint_names: &names,
    };
    let out = dir.path().join("arm");
    let files = plot_run_rows(rows.rows(), &out, &figures).unwrap();
    let sizes: Vec<(String, (u32, u32))> = files
        .iter()
        .map(|f| {
            (
                f.file_name().unwrap().to_string_lossy().into(),
                check_png(f),
            )
        })
        .collect();
    // 7 rows of 300 px under a 50 px title; 720 px a panel across: the angles and their
    // errors; the torques over the run and after 10 ms; the observer's angle and velocity
    // errors, each with its twin after its first millisecond; eta.
    let h = 50 + 7 * 300;
    assert_eq!(
        sizes,
        [
            ("angles.png".to_string(), (1440, h)),
            ("torques.png".to_string(), (1440, h)),
            ("observer_errors.png".to_string(), (2880, h)),
            ("eta.png".to_string(), (720, h)),
        ]
    );
    assert!(
        limit_pixels(&files[1]) > 7 * 2 * 300,
        "the limits are drawn"
    );
    // Without limits (the paper's unlimited actuators): no dashed lines.
    let unlimited = RunFigures {
        torque_limit: &[],
        ..figures
    };
    let files = plot_run_rows(rows.rows(), &dir.path().join("unlimited"), &unlimited).unwrap();
    assert_eq!(limit_pixels(&files[1]), 0);
}

#[test]
fn a_12_joint_run_fits_in_4000_px() {
    let dir = tempfile::tempdir().unwrap();
    let limit = [50.0; MAX_JOINTS];
    let rows = arm_run(MAX_JOINTS, &limit);
    let figures = RunFigures {
        title: "12 joints",
        torque_limit: &limit,
        ..RunFigures::default()
    };
    for f in plot_run_rows(rows.rows(), dir.path(), &figures).unwrap() {
        let (w, h) = check_png(&f);
        assert_eq!(h, 50 + 12 * 300, "{}", f.display());
        assert!(w <= 4000, "{}: {w}", f.display());
    }
}

#[test]
fn the_paper_s_two_joints_keep_their_columns_as_flat_rows() {
    // The same rows through PlotRows (flat, as the binaries keep them) and as a slice give
    // the same bytes.
    let dir = tempfile::tempdir().unwrap();
    let rows = damped_sine(5_000);
    let mut kept = PlotRows::new(rows.len() as u64, true);
    for (k, r) in rows.iter().enumerate() {
        kept.push(k as u64, &r.head::<2>());
    }
    let a = plot_run(&rows, "t", &dir.path().join("a"), &marks()).unwrap();
    let figures = RunFigures {
        title: "t",
        marks: &marks(),
        ..RunFigures::default()
    };
    let b = plot_run_rows(kept.rows(), &dir.path().join("b"), &figures).unwrap();
    for (a, b) in a.iter().zip(&b) {
        assert_eq!(check_png(a).0, 1440, "a column per joint");
        assert!(
            std::fs::read(a).unwrap() == std::fs::read(b).unwrap(),
            "{}",
            b.display()
        );
    }
}

fn latency_series(name: &str, base: f64) -> LatencySeries {
    let mut percentiles: Vec<(f64, f64)> = (0..=100)
        .map(|k| 100.0 * (1.0 - 0.5f64.powf(f64::from(k) / 5.0)))
        .take_while(|p| *p < 99.9999)
        .map(|p| (p, base + 3.0 * (1.0 / (1.0 - p / 100.0)).ln()))
        .collect();
    percentiles.push((100.0, base * 4.0));
    LatencySeries {
        name: name.to_string(),
        percentiles,
    }
}

#[test]
fn plot_latency_writes_a_png() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("lat").join("latency.png");
    let series = [latency_series("loop", 20.0), latency_series("compute", 5.0)];
    plot_latency(&series, "latency", Some(100.0), &path).unwrap();
    check_png(&path);
    plot_latency(&series[..1], "", None, &path).unwrap();
    check_png(&path);
}

#[test]
fn plot_latency_on_empty_input_is_no_data() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("latency.png");
    let err = plot_latency(&[], "t", Some(100.0), &path).unwrap_err();
    assert!(matches!(err, PlotError::NoData { .. }), "{err}");
    assert_eq!(err.path(), path);
    let empty = LatencySeries {
        name: "none".to_string(),
        percentiles: vec![(f64::NAN, 1.0), (50.0, f64::INFINITY), (150.0, 3.0)],
    };
    let err = plot_latency(&[empty], "t", None, &path).unwrap_err();
    assert!(matches!(err, PlotError::NoData { .. }), "{err}");
    assert!(!path.exists());
}

#[test]
fn plot_latency_survives_bad_values() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("latency.png");
    let bad = LatencySeries {
        name: "bad".to_string(),
        percentiles: vec![
            (0.0, 0.0),
            (50.0, -3.0),
            (90.0, 1e30),
            (99.0, f64::NAN),
            (99.99999999999, 5.0),
            (-5.0, 1.0),
            (100.0, f64::MAX),
            (100.0, 7.0),
        ],
    };
    let single = LatencySeries {
        name: "single".to_string(),
        percentiles: vec![(50.0, 42.0)],
    };
    let nothing = LatencySeries {
        name: "nothing".to_string(),
        percentiles: vec![],
    };
    plot_latency(&[bad, single, nothing], "bad", Some(f64::NAN), &path).unwrap();
    check_png(&path);
    plot_latency(&[latency_series("l", 20.0)], "budget", Some(-1.0), &path).unwrap();
    check_png(&path);
}

#[test]
fn plot_series_writes_a_png() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("rss.png");
    let rss: Vec<(f64, f64)> = (0..3600)
        .map(|s| (f64::from(s), 12.0 + f64::from(s) * 1e-4))
        .collect();
    plot_series(
        &path,
        "RSS",
        "RSS [MiB]",
        &[("monitor".to_string(), rss.clone())],
        false,
    )
    .unwrap();
    check_png(&path);
    plot_series(
        &path,
        "RSS",
        "RSS [MiB]",
        &[("monitor".to_string(), rss)],
        true,
    )
    .unwrap();
    check_png(&path);
    let long: Vec<(f64, f64)> = (0..600_000)
        .map(|k| (f64::from(k) * 1e-4, f64::from(k).sin()))
        .collect();
    plot_xy(&path, "long", "x", "y", &[("sin".to_string(), long)], false).unwrap();
    check_png(&path);
}

#[test]
fn plot_series_on_empty_input_is_no_data() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("s.png");
    let err = plot_series(&path, "t", "y", &[], false).unwrap_err();
    assert!(matches!(err, PlotError::NoData { .. }), "{err}");
    let err = plot_series(&path, "t", "y", &[("a".to_string(), vec![])], true).unwrap_err();
    assert!(matches!(err, PlotError::NoData { .. }), "{err}");
    let nonpositive = vec![(0.0, 0.0), (1.0, -1.0)];
    let err = plot_series(&path, "t", "y", &[("a".to_string(), nonpositive)], true).unwrap_err();
    assert!(matches!(err, PlotError::NoData { .. }), "{err}");
}

#[test]
fn plot_series_survives_bad_values() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("s.png");
    let pts = vec![
        (0.0, 1.0),
        (1.0, f64::NAN),
        (2.0, 1e30),
        (f64::INFINITY, 2.0),
        (3.0, -1.0),
        (0.5, 3.0),
        (4.0, 0.0),
        (5.0, 2.0),
    ];
    for log_y in [false, true] {
        plot_series(
            &path,
            "bad",
            "y",
            &[("bad".to_string(), pts.clone())],
            log_y,
        )
        .unwrap();
        check_png(&path);
    }
    let one = vec![(1.0, 1.0)];
    plot_series(&path, "one", "y", &[("one".to_string(), one)], false).unwrap();
    check_png(&path);
}

/// Pixels of the first window's shade (the first band colour at 28 % on white).
fn shaded_pixels(path: &Path) -> usize {
    let decoder = png::Decoder::new(File::open(path).unwrap());
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    reader.next_frame(&mut buf).unwrap();
    buf.chunks(3)
        .filter(|p| p[0] >= 250 && (226..=236).contains(&p[1]) && (210..=224).contains(&p[2]))
        .count()
}

#[test]
fn plot_traces_stacks_its_panels_and_shades_the_windows() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("faults.png");
    let latency: Vec<(f64, f64)> = (0..60_000)
        .map(|k| {
            let t = f64::from(k) * 1e-4;
            (
                t,
                if (15_000..15_020).contains(&k) {
                    100.0
                } else {
                    20.0
                },
            )
        })
        .collect();
    let errors: Vec<(f64, f64)> = (0..60_000)
        .map(|k| {
            let t = f64::from(k) * 1e-4;
            let e = match k {
                15_000..=15_019 => f64::NAN,
                15_020..=15_500 => 1e-3 * (-(f64::from(k) - 15_020.0) / 100.0).exp(),
                30_000 => f64::INFINITY,
                _ => 1e-7,
            };
            (t, e)
        })
        .collect();
    let panels = [
        TracePanel {
            caption: "loop latency per tick".into(),
            y_label: "latency [us]".into(),
            series: vec![("loop".into(), latency)],
            log_y: false,
            levels: vec![("budget".into(), 100.0)],
        },
        TracePanel {
            caption: "errors per tick".into(),
            y_label: "error".into(),
            series: vec![
                ("tracking".into(), errors.clone()),
                ("observer".into(), errors),
            ],
            log_y: true,
            // A bound far below the data is still in the range; a bad one is left out.
            levels: vec![("bound".into(), 1e-9), ("bad".into(), -1.0)],
        },
    ];
    let marks = [Window::new(1.5, 1.56, "drop observer")];
    plot_traces(&path, "faults", &panels, &marks).unwrap();
    let (w, h) = check_png(&path);
    assert_eq!(w, 1200);
    assert!(h > 2 * 380, "{h}");
    assert!(shaded_pixels(&path) > 500, "no shaded window");
    plot_traces(&path, "faults", &panels, &[]).unwrap();
    assert!(shaded_pixels(&path) < 50, "a shade without a window");
    // A window of one tick in 6 s is still drawn (a few pixels wide).
    plot_traces(&path, "faults", &panels, &[Window::new(1.5, 1.5001, "")]).unwrap();
    let n = shaded_pixels(&path);
    assert!(n > 300, "a narrow window is not seen: {n}");

    // A panel without data is drawn empty; no data anywhere is an error naming the file.
    let empty = TracePanel {
        caption: "nothing".into(),
        y_label: "y".into(),
        series: vec![("none".into(), vec![(0.0, f64::NAN), (1.0, -1.0)])],
        log_y: true,
        levels: Vec::new(),
    };
    plot_traces(&path, "half", &[panels[0].clone(), empty.clone()], &marks).unwrap();
    check_png(&path);
    let err = plot_traces(&path, "none", &[empty], &marks).unwrap_err();
    assert!(matches!(err, PlotError::NoData { .. }), "{err}");
    assert_eq!(err.path(), path.as_path());
    let err = plot_traces(&path, "none", &[], &marks).unwrap_err();
    assert!(matches!(err, PlotError::NoData { .. }), "{err}");
}
