//! Pure math of the robust NMPC loop of Merabet & Gu (2009), "Robust nonlinear predictive
//! control based on state estimation for robot manipulator", as restated and fixed by
//! `docs/design.md`. Nothing here does I/O beyond reading a scenario
//! file and writing to a caller's `Write`, and nothing here imports the IPC layer.

pub mod assess;
pub mod controller;
pub mod disturbance;
pub mod estimator;
pub mod exit;
pub mod faults;
pub mod gate;
pub mod input;
pub mod lyapunov;
pub mod model;
pub mod njoint;
pub mod observer;
pub mod plant;
pub mod rbd;
pub mod reference;
pub mod report;
pub mod role;
pub mod row;
pub mod safe;
pub mod safety;
pub mod scenario;
pub mod seqs;
pub mod sim;
pub mod stages;
pub mod status;
pub mod topology;

/// A joint-space vector of `N` joints.
pub type Vector<const N: usize> = nalgebra::SVector<f64, N>;
/// An `N x N` joint-space matrix.
pub type Matrix<const N: usize> = nalgebra::SMatrix<f64, N, N>;
/// Joints of the arm the scenarios describe (the paper's two-link arm).
pub const JOINTS: usize = 2;

pub use assess::{Assessment, Assessor, Status};
pub use input::ScenarioError;
pub use role::Role;
pub use row::{csv_header, parse_row, parse_row_of, CsvWriter, Row};
pub use scenario::{Scenario, DEFAULT_SCENARIO};
pub use sim::{simulate, SimOutcome};
