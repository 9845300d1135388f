//! `launch model FILE`: an arm's kinematic tree from its URDF, as a table or JSON, and its
//! dynamics at given states (`--eval STATES.csv --json`): how a user checks a model before
//! trusting it, and how the Pinocchio test checks ours.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use nmpc_core::rbd::{self, Data, JointInfo, Model};
use nmpc_node::{outln, EXIT_OK, EXIT_USAGE};
use serde_json::{json, Value};

/// The largest states file read, bytes (a row of 36 numbers is about 1 KB).
const MAX_STATES_BYTES: u64 = 64 << 20;

#[derive(clap::Args, Debug)]
pub struct ModelArgs {
    /// The URDF file.
    pub file: PathBuf,
    /// JSON instead of a table: `{"name", "base_link", "gravity_m_s2", "joints": [...],
    /// "locked": [...], "mass_kg"}`, joints in the tree's order (every command's).
    #[arg(long)]
    pub json: bool,
    /// Evaluate the dynamics at each row of this CSV file: 3n numbers, q then qd then qdd
    /// (joints in the tree's order; lines starting with `#` are comments). Writes one JSON
    /// object per row: M, tau = RNEA(q, qd, qdd), gravity, coriolis = C(q, qd) qd and
    /// qdd = forward dynamics of that tau. Needs --json.
    #[arg(long, value_name = "STATES.csv", requires = "json")]
    pub eval: Option<PathBuf>,
    /// Lock a joint at a value (rad, or m for a prismatic joint), making it fixed before the
    /// tree is built; repeatable (e.g. the Panda's fingers).
    #[arg(long = "lock", value_name = "NAME=VALUE", value_parser = parse_lock)]
    pub lock: Vec<(String, f64)>,
}

fn parse_lock(s: &str) -> Result<(String, f64), String> {
    let (name, value) = s
        .split_once('=')
        .ok_or_else(|| format!("`{s}`: expected NAME=VALUE"))?;
    let v: f64 = value
        .trim()
        .parse()
        .map_err(|e| format!("`{s}`: the value `{value}` is not a number ({e})"))?;
    Ok((name.trim().to_string(), v))
}

pub fn run(args: &ModelArgs) -> ExitCode {
    let model = match nmpc_urdf::load(&args.file, &args.lock) {
        Ok(m) => m,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(EXIT_USAGE);
        }
    };
    match &args.eval {
        Some(states) => eval(&model, states),
        None if args.json => {
            outln!("{}", describe(&model, &args.file));
            ExitCode::from(EXIT_OK)
        }
        None => {
            print_table(&model, &args.file);
            ExitCode::from(EXIT_OK)
        }
    }
}

fn limits_json(j: &JointInfo) -> Value {
    let l = &j.limits;
    json!({
        "lower": l.position.map(|p| p[0]),
        "upper": l.position.map(|p| p[1]),
        "velocity": l.velocity,
        "effort": l.effort,
    })
}

/// The tree as JSON.
fn describe(model: &Model, file: &Path) -> Value {
    let joints: Vec<Value> = model
        .joints()
        .iter()
        .enumerate()
        .map(|(i, j)| {
            json!({
                "index": i,
                "name": j.name,
                "type": j.kind.name(),
                "parent": j.parent.map(|p| model.joints()[p].name.clone()),
                "parent_link": j.parent_link,
                "child_link": j.child_link,
                "axis": j.axis,
                "limits": limits_json(j),
                "damping": j.damping,
                "friction": j.friction,
                "mass_kg": j.mass_kg,
                "com_m": j.com_m,
                "links": j.links,
            })
        })
        .collect();
    let locked: Vec<Value> = model
        .locked
        .iter()
        .map(|(n, v)| json!({"name": n, "value": v}))
        .collect();
    json!({
        "name": model.name,
        "file": file.display().to_string(),
        "base_link": model.base_link,
        "gravity_m_s2": [model.gravity.x, model.gravity.y, model.gravity.z],
        "joints": joints,
        "locked": locked,
        "mass_kg": model.mass_kg(),
    })
}

fn opt(v: Option<f64>) -> String {
    v.map_or("-".into(), |v| format!("{v}"))
}

fn print_table(model: &Model, file: &Path) {
    let locked: Vec<String> = model
        .locked
        .iter()
        .map(|(n, v)| format!("{n} = {v}"))
        .collect();
    outln!(
        "{} ({}): {} moving joints on `{}`, moving mass {:.4} kg, gravity ({}, {}, {}) m/s^2",
        model.name,
        file.display(),
        model.nv(),
        model.base_link,
        model.mass_kg(),
        model.gravity.x,
        model.gravity.y,
        model.gravity.z
    );
    if !locked.is_empty() {
        outln!("locked: {}", locked.join(", "));
    }
    let w = model
        .joints()
        .iter()
        .map(|j| j.name.len())
        .chain([5, model.base_link.len() + 2])
        .max()
        .unwrap_or(5);
    let position = |j: &JointInfo| {
        j.limits
            .position
            .map_or("-".into(), |p| format!("[{}, {}]", p[0], p[1]))
    };
    let pw = model
        .joints()
        .iter()
        .map(|j| position(j).len())
        .chain([15])
        .max()
        .unwrap_or(15);
    outln!(
        "{:>2}  {:<w$}  {:<10}  {:<w$}  {:<24}  {:<pw$}  {:>8}  {:>8}  {:>8}  links",
        "#",
        "joint",
        "type",
        "parent",
        "axis",
        "position limits",
        "velocity",
        "effort",
        "mass kg"
    );
    for (i, j) in model.joints().iter().enumerate() {
        let parent = j.parent.map_or(format!("({})", model.base_link), |p| {
            model.joints()[p].name.clone()
        });
        let axis = format!("({}, {}, {})", j.axis[0], j.axis[1], j.axis[2]);
        let pos = position(j);
        outln!(
            "{:>2}  {:<w$}  {:<10}  {:<w$}  {:<24}  {:<pw$}  {:>8}  {:>8}  {:>8.4}  {}",
            i + 1,
            j.name,
            j.kind.name(),
            parent,
            axis,
            pos,
            opt(j.limits.velocity),
            opt(j.limits.effort),
            j.mass_kg,
            j.links.join(" + ")
        );
    }
    outln!("units: rad, rad/s, N m (m, m/s, N for a prismatic joint); `-`: none given");
}

/// The rows of a states file: 3n finite numbers each; a bad row is named by its line.
fn read_states(path: &Path, n: usize) -> Result<Vec<Vec<f64>>, String> {
    let text = nmpc_urdf::read_regular_file(path, MAX_STATES_BYTES).map_err(|e| e.to_string())?;
    let name = path.display();
    let mut rows = Vec::new();
    for (k, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let mut row = Vec::with_capacity(3 * n);
        for (c, field) in line.split(',').enumerate() {
            let field = field.trim();
            match field.parse::<f64>() {
                Ok(v) if v.is_finite() => row.push(v),
                _ => {
                    return Err(format!(
                        "{name}:{}: value {} `{field}` is not a finite number",
                        k + 1,
                        c + 1
                    ))
                }
            }
        }
        if row.len() != 3 * n {
            return Err(format!(
                "{name}:{}: {} values, expected {} (q, qd, qdd of {n} joints)",
                k + 1,
                row.len(),
                3 * n
            ));
        }
        rows.push(row);
    }
    Ok(rows)
}

/// Every row read and checked before the first is printed: a bad file prints nothing.
fn eval(model: &Model, states: &Path) -> ExitCode {
    let n = model.nv();
    let rows = match read_states(states, n) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(EXIT_USAGE);
        }
    };
    let mut data = Data::new(model);
    for row in &rows {
        let (q, rest) = row.split_at(n);
        let (qd, qdd) = rest.split_at(n);
        rbd::crba(model, &mut data, q);
        let m: Vec<Vec<f64>> = (0..n)
            .map(|i| (0..n).map(|j| data.m[(i, j)]).collect())
            .collect();
        let tau = rbd::rnea(model, &mut data, q, qd, qdd).to_vec();
        let gravity = rbd::gravity(model, &mut data, q).to_vec();
        let coriolis = rbd::coriolis(model, &mut data, q, qd).to_vec();
        let acc = rbd::forward_dynamics(model, &mut data, q, qd, &tau).map(<[f64]>::to_vec);
        outln!(
            "{}",
            json!({"M": m, "tau": tau, "gravity": gravity, "coriolis": coriolis, "qdd": acc})
        );
    }
    ExitCode::from(EXIT_OK)
}
