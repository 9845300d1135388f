//! The continuous Lyapunov equation A^T P + P A = -Q of (18).

use nalgebra::DMatrix;
use thiserror::Error;

/// Why a Lyapunov equation has no usable solution.
#[derive(Debug, Error, PartialEq)]
pub enum LyapunovError {
    /// A and Q must be square and of one size.
    #[error(
        "A is {a_rows}x{a_cols} and Q is {q_rows}x{q_cols}: both must be square and of one size"
    )]
    Shape {
        /// Rows of A.
        a_rows: usize,
        /// Columns of A.
        a_cols: usize,
        /// Rows of Q.
        q_rows: usize,
        /// Columns of Q.
        q_cols: usize,
    },
    /// The Kronecker system is singular: A has eigenvalues with lambda_i + lambda_j = 0.
    #[error("the Lyapunov equation is singular (A has eigenvalues summing to zero)")]
    Singular,
}

/// Solves A^T P + P A = -Q for P by the Kronecker form
/// (I (x) A^T + A^T (x) I) vec(P) = -vec(Q). Meant for the small systems of this project
/// (2n <= 12), at start-up only. For a Hurwitz A and Q > 0, P is symmetric positive definite.
pub fn solve_lyapunov(a: &DMatrix<f64>, q: &DMatrix<f64>) -> Result<DMatrix<f64>, LyapunovError> {
    let n = a.nrows();
    if a.ncols() != n || q.nrows() != n || q.ncols() != n {
        return Err(LyapunovError::Shape {
            a_rows: a.nrows(),
            a_cols: a.ncols(),
            q_rows: q.nrows(),
            q_cols: q.ncols(),
        });
    }
    let eye = DMatrix::<f64>::identity(n, n);
    let at = a.transpose();
    let k = eye.kronecker(&at) + at.kronecker(&eye);
    let rhs = -DMatrix::from_column_slice(n * n, 1, q.as_slice());
    let x = k.lu().solve(&rhs).ok_or(LyapunovError::Singular)?;
    let p = DMatrix::from_column_slice(n, n, x.as_slice());
    // Symmetrise away rounding.
    Ok((&p + p.transpose()) * 0.5)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::controller::NmpcGains;

    #[test]
    fn solves_the_tracking_error_equation_of_the_paper_gains() {
        let a1 = NmpcGains::from_horizon(1e-3).a1(2);
        let q = DMatrix::<f64>::identity(4, 4);
        let p = solve_lyapunov(&a1, &q).unwrap();
        let resid = a1.transpose() * &p + &p * &a1 + &q;
        assert!(resid.abs().max() < 1e-9, "residual {resid}");
        assert!(p.clone().symmetric_eigen().eigenvalues.min() > 0.0, "P > 0");
    }

    #[test]
    fn literal_paper_p_does_not_satisfy_18() {
        // docs/design.md: P = 1e6 I is not a solution for any Q > 0 with A1 from the paper gains.
        let a1 = NmpcGains::from_horizon(1e-3).a1(2);
        let p = DMatrix::<f64>::identity(4, 4) * 1e6;
        let minus_q = a1.transpose() * &p + &p * &a1;
        let eig = minus_q.symmetric_eigen().eigenvalues;
        assert!(eig.max() > 0.0, "-Q would be negative definite: {eig}");
    }

    #[test]
    fn scalar_case() {
        // a = -2: -4 p = -q -> p = q / 4.
        let p = solve_lyapunov(
            &DMatrix::from_element(1, 1, -2.0),
            &DMatrix::from_element(1, 1, 3.0),
        );
        assert!((p.unwrap()[(0, 0)] - 0.75).abs() < 1e-15);
    }

    #[test]
    fn rejects_bad_shapes_and_singular_systems() {
        let a = DMatrix::<f64>::zeros(2, 3);
        assert!(matches!(
            solve_lyapunov(&a, &DMatrix::identity(2, 2)),
            Err(LyapunovError::Shape { .. })
        ));
        let a = DMatrix::<f64>::zeros(2, 2);
        assert_eq!(
            solve_lyapunov(&a, &DMatrix::identity(2, 2)),
            Err(LyapunovError::Singular)
        );
    }
}
