//! Min/max decimation for drawing long series.
//!
//! A line through 600,000 points on a 700-pixel-wide panel is mostly overdraw. Per pixel
//! column we keep the first, the smallest, the largest and the last point (the "M4"
//! reduction): the drawn line covers exactly the pixels the full line would, so a one-sample
//! spike (the start-up torque peak) survives. Non-finite points break the line.

/// One pixel column's extreme points, with their positions in the input for ordering.
struct Bucket {
    col: i64,
    first: (usize, f64, f64),
    last: (usize, f64, f64),
    min: (usize, f64, f64),
    max: (usize, f64, f64),
}

impl Bucket {
    fn new(col: i64, p: (usize, f64, f64)) -> Self {
        Self {
            col,
            first: p,
            last: p,
            min: p,
            max: p,
        }
    }

    fn add(&mut self, p: (usize, f64, f64)) {
        self.last = p;
        if p.2 < self.min.2 {
            self.min = p;
        }
        if p.2 > self.max.2 {
            self.max = p;
        }
    }

    fn flush(&self, out: &mut Vec<(f64, f64)>) {
        let mut pts = [self.first, self.min, self.max, self.last];
        pts.sort_by_key(|p| p.0);
        let mut prev = usize::MAX;
        for p in pts {
            if p.0 != prev {
                out.push((p.1, p.2));
                prev = p.0;
            }
        }
    }
}

/// Reduces `points` (in x order) to at most four points per pixel column of `columns`
/// columns over `x_lo..x_hi`, split into polylines at non-finite points.
///
/// Points outside `x_lo..x_hi` are dropped, except the nearest one on each side, so the
/// line still runs to the edge of the plot.
pub(crate) fn decimate(
    points: impl IntoIterator<Item = (f64, f64)>,
    x_lo: f64,
    x_hi: f64,
    columns: usize,
) -> Vec<Vec<(f64, f64)>> {
    let span = x_hi - x_lo;
    let scale = if span > 0.0 {
        columns.max(1) as f64 / span
    } else {
        0.0
    };
    let mut segments = Vec::new();
    let mut current: Vec<(f64, f64)> = Vec::new();
    let mut bucket: Option<Bucket> = None;
    let mut before: Option<(f64, f64)> = None;
    let mut after_taken = false;

    let end_segment =
        |current: &mut Vec<(f64, f64)>, bucket: &mut Option<Bucket>, segs: &mut Vec<_>| {
            if let Some(b) = bucket.take() {
                b.flush(current);
            }
            if !current.is_empty() {
                segs.push(std::mem::take(current));
            }
        };

    for (i, (x, y)) in points.into_iter().enumerate() {
        if !x.is_finite() || !y.is_finite() {
            end_segment(&mut current, &mut bucket, &mut segments);
            before = None;
            continue;
        }
        if x < x_lo {
            before = Some((x, y));
            continue;
        }
        if x > x_hi {
            if !after_taken {
                if let Some(b) = bucket.take() {
                    b.flush(&mut current);
                }
                current.push((x, y));
                after_taken = true;
            }
            continue;
        }
        if let Some(p) = before.take() {
            if current.is_empty() && bucket.is_none() {
                current.push(p);
            }
        }
        // Saturating float-to-int cast: any x maps to some column.
        let col = ((x - x_lo) * scale).floor() as i64;
        match &mut bucket {
            Some(b) if b.col == col => b.add((i, x, y)),
            _ => {
                if let Some(b) = bucket.take() {
                    b.flush(&mut current);
                }
                bucket = Some(Bucket::new(col, (i, x, y)));
            }
        }
    }
    end_segment(&mut current, &mut bucket, &mut segments);
    segments
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_a_single_sample_spike() {
        let pts = (0..600_000).map(|k| {
            let x = k as f64 * 1e-4;
            (x, if k == 12_345 { 2.7e7 } else { x.sin() })
        });
        let segs = decimate(pts, 0.0, 60.0, 700);
        assert_eq!(segs.len(), 1);
        assert!(segs[0].len() <= 4 * 701);
        assert!(segs[0].iter().any(|p| p.1 == 2.7e7));
        let min = segs[0].iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
        assert!((min + 1.0).abs() < 1e-6);
    }

    #[test]
    fn non_finite_points_split_the_line() {
        let pts = vec![
            (0.0, 1.0),
            (1.0, 2.0),
            (2.0, f64::NAN),
            (3.0, 1.0),
            (4.0, 1.0),
            (f64::INFINITY, 0.0),
        ];
        let segs = decimate(pts, 0.0, 4.0, 100);
        assert_eq!(
            segs,
            vec![vec![(0.0, 1.0), (1.0, 2.0)], vec![(3.0, 1.0), (4.0, 1.0)]]
        );
    }

    #[test]
    fn keeps_one_point_beyond_each_edge() {
        let pts = (0..10).map(|k| (k as f64, k as f64));
        let segs = decimate(pts, 2.5, 6.5, 100);
        assert_eq!(segs.len(), 1);
        let xs: Vec<f64> = segs[0].iter().map(|p| p.0).collect();
        assert_eq!(xs, vec![2.0, 3.0, 4.0, 5.0, 6.0, 7.0]);
    }

    #[test]
    fn empty_in_empty_out() {
        assert!(decimate(Vec::new(), 0.0, 1.0, 10).is_empty());
        assert!(decimate(vec![(0.0, 0.0)], 0.0, 0.0, 10).len() == 1);
    }
}
