//! The row recorded for every tick (docs/design.md section 5) and its CSV form.

use std::io::{self, Write};

use crate::Vector;

/// What is recorded for tick k: t_k, q(t_k), q'(t_k), q^_k, v^_k, qr(t_k), qr'(t_k), u_k, eta^_k.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Row<const N: usize> {
    /// Tick time t_k = k h, in s.
    pub t: f64,
    /// True joint angles q(t_k), rad.
    pub q: Vector<N>,
    /// True joint velocities q'(t_k), rad/s.
    pub dq: Vector<N>,
    /// Observer angle estimate q^_k, rad.
    pub qhat: Vector<N>,
    /// Observer velocity state v^_k, rad/s.
    pub dqhat: Vector<N>,
    /// Reference angle qr(t_k), rad.
    pub qr: Vector<N>,
    /// Reference velocity qr'(t_k), rad/s.
    pub dqr: Vector<N>,
    /// Applied torque u_k, N m.
    pub u: Vector<N>,
    /// Disturbance estimate eta^_k, N m.
    pub eta: Vector<N>,
}

impl<const N: usize> Row<N> {
    /// The row of time `t` with every value zero (a base for tests and fixtures).
    pub fn zeros(t: f64) -> Self {
        let z = Vector::<N>::zeros();
        Self {
            t,
            q: z,
            dq: z,
            qhat: z,
            dqhat: z,
            qr: z,
            dqr: z,
            u: z,
            eta: z,
        }
    }

    /// The row of the first `M <= N` joints (a row of the capacity as the two-link code's).
    pub fn head<const M: usize>(&self) -> Row<M> {
        let h = |v: &Vector<N>| v.fixed_rows::<M>(0).into_owned();
        Row {
            t: self.t,
            q: h(&self.q),
            dq: h(&self.dq),
            qhat: h(&self.qhat),
            dqhat: h(&self.dqhat),
            qr: h(&self.qr),
            dqr: h(&self.dqr),
            u: h(&self.u),
            eta: h(&self.eta),
        }
    }

    /// The row's eight vectors in CSV column order.
    pub fn vectors(&self) -> [&Vector<N>; 8] {
        [
            &self.q,
            &self.dq,
            &self.qhat,
            &self.dqhat,
            &self.qr,
            &self.dqr,
            &self.u,
            &self.eta,
        ]
    }

    /// All values of the row in CSV column order.
    pub fn values(&self) -> impl Iterator<Item = f64> + '_ {
        std::iter::once(self.t).chain(self.vectors().into_iter().flat_map(|v| v.iter().copied()))
    }

    /// True when any value is non-finite or exceeds `limit` in magnitude (docs/design.md
    /// section 5).
    pub fn diverged(&self, limit: f64) -> bool {
        self.values().any(|x| !x.is_finite() || x.abs() > limit)
    }

    /// Tracking error q - qr, rad.
    pub fn tracking_error(&self) -> Vector<N> {
        self.q - self.qr
    }

    /// Observer angle error q - q^, rad.
    pub fn observer_angle_error(&self) -> Vector<N> {
        self.q - self.qhat
    }

    /// Observer velocity error q' - v^, rad/s.
    pub fn observer_velocity_error(&self) -> Vector<N> {
        self.dq - self.dqhat
    }
}

/// The CSV header for an n-joint trajectory:
/// `t,q1,q2,dq1,dq2,qhat1,qhat2,dqhat1,dqhat2,qr1,qr2,dqr1,dqr2,u1,u2,eta1,eta2` for n = 2.
pub fn csv_header(n: usize) -> String {
    let mut s = String::from("t");
    for name in ["q", "dq", "qhat", "dqhat", "qr", "dqr", "u", "eta"] {
        for i in 1..=n {
            s.push(',');
            s.push_str(name);
            s.push_str(&i.to_string());
        }
    }
    s
}

/// Writes trajectory rows as CSV. Every value is the shortest text that reads back to the
/// same bits (Schubfach, by the `zmij` crate: the form of `ryu`, with `e+` before a positive
/// exponent), so a CSV round-trips bit-exactly through [`parse_row`] or any reader of
/// decimal floats: `0.0`, `-0.0`, `24900.0`, `0.0001`, `3.85e-7`, `1e+16`, `NaN`, `inf`.
/// (Rust's `{}` reads back as well but writes no exponent, `0.000000385`, and takes three to
/// four times as long for a row: `csv_row` in `benches/core`. It was a third of `launch
/// simulate`'s instructions.)
pub struct CsvWriter<W: Write> {
    out: W,
    /// The joints written per vector (a row of a larger capacity writes its first n).
    n: usize,
    line: Vec<u8>,
    number: zmij::Buffer,
}

impl<W: Write> CsvWriter<W> {
    /// Writes the header for `n` joints and returns the writer.
    pub fn new(mut out: W, n: usize) -> io::Result<Self> {
        writeln!(out, "{}", csv_header(n))?;
        Ok(Self {
            out,
            n,
            line: Vec::with_capacity(512),
            number: zmij::Buffer::new(),
        })
    }

    /// Appends one row: t and the first n entries of each vector.
    pub fn write_row<const N: usize>(&mut self, row: &Row<N>) -> io::Result<()> {
        self.line.clear();
        let n = self.n.min(N);
        self.line
            .extend_from_slice(self.number.format(row.t).as_bytes());
        for v in row.vectors() {
            for &x in &v.as_slice()[..n] {
                self.line.push(b',');
                self.line
                    .extend_from_slice(self.number.format(x).as_bytes());
            }
        }
        self.line.push(b'\n');
        self.out.write_all(&self.line)
    }

    /// Flushes and returns the inner writer.
    pub fn finish(mut self) -> io::Result<W> {
        self.out.flush()?;
        Ok(self.out)
    }
}

/// Parses one CSV data line back into a row (the inverse of [`CsvWriter::write_row`]).
pub fn parse_row<const N: usize>(line: &str) -> Option<Row<N>> {
    parse_row_of(line, N)
}

/// [`parse_row`] of a line of `n <= N` joints (a trajectory of an arm of n joints, into a
/// row of the capacity `N`, its other entries 0): the inverse of [`CsvWriter::write_row`]
/// for a writer of `n` joints. `None` when the line is not `1 + 8 n` numbers.
pub fn parse_row_of<const N: usize>(line: &str, n: usize) -> Option<Row<N>> {
    if n > N {
        return None;
    }
    let vals: Vec<f64> = line
        .trim_end()
        .split(',')
        .map(|s| s.parse::<f64>().ok())
        .collect::<Option<Vec<_>>>()?;
    if vals.len() != 1 + 8 * n {
        return None;
    }
    let v = |block: usize| {
        Vector::<N>::from_fn(|i, _| if i < n { vals[1 + block * n + i] } else { 0.0 })
    };
    Some(Row {
        t: vals[0],
        q: v(0),
        dq: v(1),
        qhat: v(2),
        dqhat: v(3),
        qr: v(4),
        dqr: v(5),
        u: v(6),
        eta: v(7),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_matches_the_contract_for_two_joints() {
        assert_eq!(
            csv_header(2),
            "t,q1,q2,dq1,dq2,qhat1,qhat2,dqhat1,dqhat2,qr1,qr2,dqr1,dqr2,u1,u2,eta1,eta2"
        );
    }

    #[test]
    fn rows_round_trip_bit_exact() {
        let row = Row::<2> {
            t: 0.1 + 0.2,
            q: Vector::<2>::new(1.0 / 3.0, -2.7e7),
            dq: Vector::<2>::new(1e-300, f64::MIN_POSITIVE),
            qhat: Vector::<2>::new(0.1, 0.1),
            dqhat: Vector::<2>::new(-0.0, 5e-324),
            qr: Vector::<2>::new(std::f64::consts::PI, 0.8),
            dqr: Vector::<2>::new(1.0, 123456789.12345679),
            u: Vector::<2>::new(2.7e7, -1.0),
            eta: Vector::<2>::new(0.0, 3.85e-7),
        };
        let mut w = CsvWriter::new(Vec::new(), 2).unwrap();
        w.write_row(&row).unwrap();
        let text = String::from_utf8(w.finish().unwrap()).unwrap();
        let line = text.lines().nth(1).unwrap();
        let back: Row<2> = parse_row(line).unwrap();
        for (a, b) in row.values().zip(back.values()) {
            assert_eq!(a.to_bits(), b.to_bits(), "{a} read back as {b}");
        }
    }

    #[test]
    fn a_row_of_n_joints_reads_back_into_a_row_of_the_capacity() {
        let mut row = Row::<4>::zeros(0.25);
        for (i, v) in [&mut row.q, &mut row.u, &mut row.eta]
            .into_iter()
            .enumerate()
        {
            v[0] = 1.0 / (i + 3) as f64;
            v[2] = -7.5e-9 * i as f64;
        }
        let mut w = CsvWriter::new(Vec::new(), 3).unwrap();
        w.write_row(&row).unwrap();
        let text = String::from_utf8(w.finish().unwrap()).unwrap();
        let line = text.lines().nth(1).unwrap();
        let back: Row<4> = parse_row_of(line, 3).unwrap();
        for (a, b) in row.values().zip(back.values()) {
            assert_eq!(a.to_bits(), b.to_bits(), "{a} read back as {b}");
        }
        assert_eq!(
            parse_row_of::<4>(line, 2),
            None,
            "a line of 3 joints read as 2"
        );
        assert_eq!(parse_row_of::<2>(line, 3), None, "3 joints into a row of 2");
        let two = "0.0,1,2,3,4,5,6,7,8,9,10,11,12,13,14,15,16";
        assert_eq!(parse_row_of::<2>(two, 2), parse_row::<2>(two));
    }

    #[test]
    fn values_are_written_in_the_shortest_form() {
        let mut row = Row::<2> {
            t: 0.0,
            q: Vector::<2>::new(-0.0, 24900.0),
            dq: Vector::<2>::new(1e-4, 3.85e-7),
            qhat: Vector::<2>::new(1e16, -6355431.749816819),
            dqhat: Vector::<2>::new(f64::NAN, f64::NEG_INFINITY),
            qr: Vector::<2>::new(0.1, 1.0),
            dqr: Vector::<2>::zeros(),
            u: Vector::<2>::zeros(),
            eta: Vector::<2>::zeros(),
        };
        row.eta[1] = f64::INFINITY;
        let mut w = CsvWriter::new(Vec::new(), 2).unwrap();
        w.write_row(&row).unwrap();
        let text = String::from_utf8(w.finish().unwrap()).unwrap();
        assert_eq!(
            text.lines().nth(1).unwrap(),
            "0.0,-0.0,24900.0,0.0001,3.85e-7,1e+16,-6355431.749816819,NaN,-inf,0.1,1.0,\
             0.0,0.0,0.0,0.0,0.0,inf"
        );
    }

    proptest::proptest! {
        /// Any bit pattern reads back to the same bits (NaN as a NaN).
        #[test]
        fn any_value_round_trips(bits in proptest::collection::vec(proptest::num::u64::ANY, 17)) {
            let v = |i: usize| f64::from_bits(bits[i]);
            let row = Row::<2> {
                t: v(0),
                q: Vector::<2>::new(v(1), v(2)),
                dq: Vector::<2>::new(v(3), v(4)),
                qhat: Vector::<2>::new(v(5), v(6)),
                dqhat: Vector::<2>::new(v(7), v(8)),
                qr: Vector::<2>::new(v(9), v(10)),
                dqr: Vector::<2>::new(v(11), v(12)),
                u: Vector::<2>::new(v(13), v(14)),
                eta: Vector::<2>::new(v(15), v(16)),
            };
            let mut w = CsvWriter::new(Vec::new(), 2).unwrap();
            w.write_row(&row).unwrap();
            let text = String::from_utf8(w.finish().unwrap()).unwrap();
            let back: Row<2> = parse_row(text.lines().nth(1).unwrap()).unwrap();
            for (a, b) in row.values().zip(back.values()) {
                proptest::prop_assert!(
                    a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan()),
                    "{a:e} read back as {b:e}"
                );
            }
        }
    }

    #[test]
    fn divergence_is_non_finite_or_beyond_the_limit() {
        let mut row = Row::<2> {
            t: 0.0,
            q: Vector::<2>::zeros(),
            dq: Vector::<2>::zeros(),
            qhat: Vector::<2>::zeros(),
            dqhat: Vector::<2>::zeros(),
            qr: Vector::<2>::zeros(),
            dqr: Vector::<2>::zeros(),
            u: Vector::<2>::new(2.7e7, 0.0),
            eta: Vector::<2>::zeros(),
        };
        assert!(!row.diverged(1e8));
        row.u[1] = -1.5e8;
        assert!(row.diverged(1e8));
        row.u[1] = f64::NAN;
        assert!(row.diverged(1e8));
    }
}
