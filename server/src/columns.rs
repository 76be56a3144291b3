//! The stored form of a result's series: named columns of little-endian f64, one column
//! after another (8 bytes a value, no per-sample rows). The dashboard plots from it and CSV is
//! written straight from it, without rebuilding a `Series`.

use capsubot_sim::result::Series;

/// A series as (comma-separated column names, samples, column bytes).
pub fn encode(s: &Series) -> (String, usize, Vec<u8>) {
    encode_named(&s.columns())
}

/// Named columns of equal length (the first one's) in the stored form.
pub fn encode_named(cols: &[(&str, &[f64])]) -> (String, usize, Vec<u8>) {
    let len = cols.first().map_or(0, |(_, c)| c.len());
    let mut blob = Vec::with_capacity(cols.len() * len * 8);
    for (_, c) in cols {
        debug_assert_eq!(c.len(), len, "columns of one series have one length");
        for v in c.iter() {
            blob.extend_from_slice(&v.to_le_bytes());
        }
    }
    (
        cols.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(","),
        len,
        blob,
    )
}

fn names(columns: &str) -> Vec<&str> {
    if columns.is_empty() {
        Vec::new()
    } else {
        columns.split(',').collect()
    }
}

fn check(names: usize, len: usize, blob: &[u8]) -> Result<(), String> {
    if blob.len() != names * len * 8 {
        return Err(format!(
            "series blob has {} bytes, expected {}",
            blob.len(),
            names * len * 8
        ));
    }
    Ok(())
}

pub fn decode(columns: &str, len: usize, blob: &[u8]) -> Result<Series, String> {
    let names = names(columns);
    check(names.len(), len, blob)?;
    let mut cols = Vec::with_capacity(names.len());
    for (i, n) in names.iter().enumerate() {
        let chunk = &blob[i * len * 8..(i + 1) * len * 8];
        let col = chunk
            .chunks_exact(8)
            .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")))
            .collect();
        cols.push((n.to_string(), col));
    }
    Series::from_columns(cols)
}

/// Appends the series as a JSON object to `out`, byte for byte what serde_json writes of the
/// `Series` the columns were encoded from: its fields are the columns, in the stored order
/// (the struct's), each an array formatted by serde_json itself.
pub fn write_json(columns: &str, len: usize, blob: &[u8], out: &mut Vec<u8>) -> Result<(), String> {
    let names = names(columns);
    check(names.len(), len, blob)?;
    out.reserve(blob.len() * 3 + columns.len() + 8 * names.len());
    out.push(b'{');
    for (i, name) in names.iter().enumerate() {
        if i > 0 {
            out.push(b',');
        }
        serde_json::to_writer(&mut *out, name).map_err(|e| e.to_string())?;
        out.extend_from_slice(b":[");
        for (j, b) in blob[i * len * 8..(i + 1) * len * 8]
            .chunks_exact(8)
            .enumerate()
        {
            if j > 0 {
                out.push(b',');
            }
            let v = f64::from_le_bytes(b.try_into().expect("8 bytes"));
            serde_json::to_writer(&mut *out, &v).map_err(|e| e.to_string())?;
        }
        out.push(b']');
    }
    out.push(b'}');
    Ok(())
}

/// Rows of CSV per chunk of [`csv_chunks`].
/// Rows of a CSV download read and written at once.
pub const CSV_ROWS_PER_PART: usize = 8192;

/// The CSV header of a series with these (comma-separated) columns: `Series::to_csv`'s.
pub fn csv_header(columns: &str) -> Vec<u8> {
    let mut header = columns.as_bytes().to_vec();
    header.push(b'\n');
    header
}

/// Rows of a series as CSV, byte for byte what `Series::to_csv` writes of them: `part` holds
/// the same samples of every column, in the stored order. A download is written part by
/// part, each read as it is sent: never the whole series at once.
pub fn csv_rows(part: &[Vec<f64>]) -> Vec<u8> {
    let len = part.first().map_or(0, Vec::len);
    let mut out = String::with_capacity(len * part.len() * 12);
    for i in 0..len {
        for (j, c) in part.iter().enumerate() {
            if j > 0 {
                out.push(',');
            }
            use std::fmt::Write;
            let _ = write!(out, "{}", c[i]);
        }
        out.push('\n');
    }
    out.into_bytes()
}

/// The samples a plot needs of the samples `lo..hi` of a series, at most about `points` of
/// them, computed from the series read part by part: every sample when there are few enough;
/// else `lo..hi` cut into buckets, each sending its first and last sample and, for every
/// column, the sample of its minimum and of its maximum: the envelope a plot draws, however
/// narrow a peak. Never holds more of the series than the part it is fed, so a window over a
/// long series costs the answer's memory, not the series'.
#[derive(Debug)]
pub struct Envelope {
    lo: usize,
    hi: usize,
    /// Buckets, or None when every sample is kept.
    buckets: Option<usize>,
    /// The bucket being filled and its samples `a..z`.
    bucket: usize,
    a: usize,
    z: usize,
    /// Per column: the samples (index and row) of the bucket's minimum and maximum so far.
    min: Vec<(usize, Vec<f64>)>,
    max: Vec<(usize, Vec<f64>)>,
    /// Kept samples: index and row (`t` first, then the columns).
    kept: Vec<(usize, Vec<f64>)>,
    next: usize,
}

impl Envelope {
    /// An envelope of the samples `lo..hi` of `columns` columns besides `t`.
    pub fn new(lo: usize, hi: usize, columns: usize, points: usize) -> Envelope {
        let hi = hi.max(lo);
        let per_bucket = 2 + 2 * columns;
        let buckets = (hi - lo > points).then(|| (points / per_bucket).max(1));
        let mut e = Envelope {
            lo,
            hi,
            buckets,
            bucket: 0,
            a: lo,
            z: lo,
            min: vec![(0, Vec::new()); columns],
            max: vec![(0, Vec::new()); columns],
            kept: Vec::new(),
            next: lo,
        };
        e.z = e.bucket_end(0);
        e
    }

    fn bucket_end(&self, b: usize) -> usize {
        match self.buckets {
            Some(n) => self.lo + (self.hi - self.lo) * (b + 1) / n,
            None => self.hi,
        }
    }

    /// Feeds the samples `from..from + part[0].len()`, `part[0]` being `t` and the rest the
    /// columns; parts come in order, each starting where the last ended.
    pub fn feed(&mut self, from: usize, part: &[Vec<f64>]) {
        debug_assert_eq!(from, self.next, "parts in order");
        let len = part.first().map_or(0, Vec::len);
        let row = |i: usize| -> Vec<f64> { part.iter().map(|c| c[i - from]).collect() };
        let end = (from + len).min(self.hi);
        let mut i = from.max(self.lo);
        while i < end {
            let Some(buckets) = self.buckets else {
                self.kept.extend((i..end).map(|j| (j, row(j))));
                break;
            };
            if i == self.a {
                let r = row(i);
                for c in 0..self.min.len() {
                    self.min[c] = (i, r.clone());
                    self.max[c] = (i, r.clone());
                }
                self.kept.push((i, r));
            }
            // The bucket's samples in this part, scanned as the whole-column window scans
            // them (strict comparisons against the extreme so far); a row is copied only
            // when this part holds a new extreme.
            let stop = self.z.min(end);
            for c in 0..self.min.len() {
                let col = &part[c + 1][i - from..stop - from];
                let (mut lo_v, mut lo_i) = (self.min[c].1[c + 1], None);
                let (mut hi_v, mut hi_i) = (self.max[c].1[c + 1], None);
                for (k, &v) in col.iter().enumerate() {
                    if v < lo_v {
                        (lo_v, lo_i) = (v, Some(i + k));
                    }
                    if v > hi_v {
                        (hi_v, hi_i) = (v, Some(i + k));
                    }
                }
                if let Some(j) = lo_i {
                    self.min[c] = (j, row(j));
                }
                if let Some(j) = hi_i {
                    self.max[c] = (j, row(j));
                }
            }
            i = stop;
            if i == self.z {
                for c in 0..self.min.len() {
                    self.kept.push(std::mem::take(&mut self.min[c]));
                    self.kept.push(std::mem::take(&mut self.max[c]));
                }
                self.kept.push((i - 1, row(i - 1)));
                // The next bucket with samples (every bucket has some: buckets < hi - lo).
                while self.bucket + 1 < buckets && self.bucket_end(self.bucket + 1) <= self.z {
                    self.bucket += 1;
                }
                self.bucket += 1;
                self.a = self.z;
                self.z = self.bucket_end(self.bucket);
            }
        }
        self.next = from + len;
    }

    /// The kept samples' indices (ascending), and per column (`t` first) their values.
    pub fn finish(mut self) -> (Vec<usize>, Vec<Vec<f64>>) {
        self.kept.sort_unstable_by_key(|k| k.0);
        self.kept.dedup_by_key(|k| k.0);
        let width = self.min.len() + 1;
        let mut values = vec![Vec::with_capacity(self.kept.len()); width];
        for (_, row) in &self.kept {
            for (c, v) in row.iter().enumerate() {
                values[c].push(*v);
            }
        }
        (self.kept.into_iter().map(|k| k.0).collect(), values)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The window over whole columns in memory, as the server computed it before it read
    /// series part by part: the reference the envelope must reproduce.
    /// (The samples a plot of `[t0, t1]` needs, at most about `points` of them: every sample in the
    /// window (and one beyond each edge, so lines reach the edges) when there are few enough;
    /// else the window cut into buckets, each sending its first and last sample and, for every
    /// column, the sample of its minimum and of its maximum: the envelope a plot draws, however
    /// narrow a peak. Indices ascending. `t` is sorted ascending.)
    fn reference(t: &[f64], columns: &[&[f64]], t0: f64, t1: f64, points: usize) -> Vec<usize> {
        let lo = t.partition_point(|&x| x < t0).saturating_sub(1);
        let hi = (t.partition_point(|&x| x <= t1) + 1).min(t.len());
        if hi <= lo {
            return Vec::new();
        }
        if hi - lo <= points {
            return (lo..hi).collect();
        }
        let per_bucket = 2 + 2 * columns.len();
        let buckets = (points / per_bucket).max(1);
        let mut out = Vec::with_capacity(buckets * per_bucket);
        for b in 0..buckets {
            let a = lo + (hi - lo) * b / buckets;
            let z = lo + (hi - lo) * (b + 1) / buckets;
            if z <= a {
                continue;
            }
            out.push(a);
            for c in columns {
                let (mut min, mut max) = (a, a);
                for i in a..z {
                    if c[i] < c[min] {
                        min = i;
                    }
                    if c[i] > c[max] {
                        max = i;
                    }
                }
                out.push(min);
                out.push(max);
            }
            out.push(z - 1);
        }
        out.sort_unstable();
        out.dedup();
        out
    }

    /// [`Envelope`] over whole columns, fed in parts of `part` samples, with the window's
    /// edges found as the server finds them.
    fn window_in_parts(
        t: &[f64],
        columns: &[&[f64]],
        t0: f64,
        t1: f64,
        points: usize,
        part: usize,
    ) -> (Vec<usize>, Vec<Vec<f64>>) {
        let lo = t.partition_point(|&x| x < t0).saturating_sub(1);
        let hi = (t.partition_point(|&x| x <= t1) + 1).min(t.len());
        let mut e = Envelope::new(lo, hi, columns.len(), points);
        let mut from = lo;
        while from < hi {
            let to = (from + part).min(hi);
            let mut p = vec![t[from..to].to_vec()];
            p.extend(columns.iter().map(|c| c[from..to].to_vec()));
            e.feed(from, &p);
            from = to;
        }
        e.finish()
    }

    fn window(t: &[f64], columns: &[&[f64]], t0: f64, t1: f64, points: usize) -> Vec<usize> {
        window_in_parts(t, columns, t0, t1, points, 4096).0
    }

    /// Fed in parts of any size, the envelope keeps the samples (and values) that the window
    /// over whole columns keeps: narrow and wide windows, ties, constant and spiky columns.
    #[test]
    fn the_envelope_read_in_parts_is_the_window_over_whole_columns() {
        let n = 30_011;
        let t: Vec<f64> = (0..n).map(|i| i as f64 * 1e-3).collect();
        let mut state = 0x9e37_79b9_7f4a_7c15_u64;
        let mut noise = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let a: Vec<f64> = (0..n).map(|_| noise()).collect();
        let b: Vec<f64> = (0..n).map(|i| ((i / 700) % 3) as f64).collect();
        let c: Vec<f64> = (0..n)
            .map(|i| if i == 12_345 { 9.0 } else { 0.5 })
            .collect();
        let cols = [a.as_slice(), b.as_slice(), c.as_slice()];
        for (t0, t1) in [
            (0.0, 30.0),
            (1.0, 2.0),
            (5.0, 25.5),
            (29.9, 40.0),
            (-1.0, 0.1),
        ] {
            for points in [64, 1000, 4000, 20_000] {
                let expected = reference(&t, &cols, t0, t1, points);
                for part in [1, 7, 1000, 16_384, n] {
                    let (kept, values) = window_in_parts(&t, &cols, t0, t1, points, part);
                    assert_eq!(
                        kept, expected,
                        "{t0}..{t1}, {points} points, parts of {part}"
                    );
                    assert_eq!(values[0], kept.iter().map(|&i| t[i]).collect::<Vec<_>>());
                    for (k, col) in cols.iter().enumerate() {
                        let want: Vec<f64> = kept.iter().map(|&i| col[i]).collect();
                        assert_eq!(values[k + 1], want, "column {k}");
                    }
                }
            }
        }
    }

    /// A narrow window is sent whole (with one sample beyond each edge); a wide one is cut to
    /// the asked size yet keeps every column's extremes, here a one-sample spike.
    #[test]
    fn a_window_keeps_every_sample_or_the_envelope() {
        let t: Vec<f64> = (0..100_000).map(|i| i as f64 * 1e-3).collect();
        let mut x: Vec<f64> = t.iter().map(|t| (t * 7.0).sin()).collect();
        x[54_321] = 5.0;
        let y: Vec<f64> = t.iter().map(|t| -t).collect();
        let cols = [x.as_slice(), y.as_slice()];
        let narrow = window(&t, &cols, 10.0, 10.5, 2000);
        assert_eq!(narrow, (9_999..=10_501).collect::<Vec<_>>());
        let wide = window(&t, &cols, 0.0, 100.0, 2000);
        // 333 buckets of 6 samples at most (first, last, two extremes of each column), at
        // least the first and last of each.
        assert!(
            wide.len() <= 2000 && wide.len() >= 2 * 333,
            "{}",
            wide.len()
        );
        assert!(wide.windows(2).all(|w| w[0] < w[1]));
        assert!(wide.contains(&54_321), "the spike is kept");
        assert_eq!((wide[0], *wide.last().unwrap()), (0, 99_999));
        let (xmin, xmax) = x
            .iter()
            .fold((f64::MAX, f64::MIN), |(a, b), &v| (a.min(v), b.max(v)));
        let kept: Vec<f64> = wide.iter().map(|&i| x[i]).collect();
        assert_eq!(kept.iter().cloned().fold(f64::MAX, f64::min), xmin);
        assert_eq!(kept.iter().cloned().fold(f64::MIN, f64::max), xmax);
        assert!(window(&t, &cols, 200.0, 300.0, 2000).len() <= 1);
    }

    fn series() -> Series {
        let spec = capsubot_sim::JobSpec::from_json(include_str!(
            "../../examples/utorque_forward_cycle.json"
        ))
        .unwrap();
        capsubot_sim::simulate(&spec).unwrap().series
    }

    /// The columns round-trip bit for bit.
    #[test]
    fn decode_inverts_encode() {
        let s = series();
        let (cols, len, blob) = encode(&s);
        let back = decode(&cols, len, &blob).unwrap();
        assert_eq!(back.to_csv(), s.to_csv());
        assert_eq!(
            back.capsule_position
                .iter()
                .map(|v| v.to_bits())
                .collect::<Vec<_>>(),
            s.capsule_position
                .iter()
                .map(|v| v.to_bits())
                .collect::<Vec<_>>()
        );
    }

    /// Streamed CSV equals the series' own CSV: a real result's (one chunk) and a long
    /// series' (several chunks, the last one partial).
    #[test]
    fn streamed_csv_is_the_series_csv() {
        let in_parts = |s: &Series, rows: usize| -> String {
            let (cols, len, blob) = encode(s);
            let decoded = decode(&cols, len, &blob).unwrap();
            let columns = decoded.columns();
            let mut out = csv_header(&cols);
            for from in (0..len).step_by(rows) {
                let to = (from + rows).min(len);
                let part: Vec<Vec<f64>> =
                    columns.iter().map(|(_, c)| c[from..to].to_vec()).collect();
                out.extend(csv_rows(&part));
            }
            String::from_utf8(out).unwrap()
        };
        let s = series();
        assert_eq!(in_parts(&s, CSV_ROWS_PER_PART), s.to_csv());
        let names: Vec<String> = s.columns().iter().map(|(n, _)| n.to_string()).collect();
        let long = Series::from_columns(
            names
                .into_iter()
                .enumerate()
                .map(|(j, n)| (n, (0..5000).map(|i| (i * (j + 1)) as f64 / 7.0).collect()))
                .collect(),
        )
        .unwrap();
        for rows in [1, 999, CSV_ROWS_PER_PART] {
            assert_eq!(in_parts(&long, rows), long.to_csv(), "parts of {rows} rows");
        }
    }

    /// The columns written as JSON are serde_json's own bytes for the series, with every
    /// optional column present and with values serde_json writes specially (non-finite ones
    /// as null, -0.0, subnormals, exponents), and with no samples at all.
    #[test]
    fn json_from_the_columns_is_serde_json_of_the_series() {
        let s = series();
        let (cols, len, blob) = encode(&s);
        let mut out = Vec::new();
        write_json(&cols, len, &blob, &mut out).unwrap();
        assert_eq!(out, serde_json::to_vec(&s).unwrap());
        let odd = [
            f64::NAN,
            -0.0,
            5e-324,
            1e300,
            -1.5e-7,
            f64::INFINITY,
            0.1 + 0.2,
        ];
        let names: Vec<String> = s.columns().iter().map(|(n, _)| n.to_string()).collect();
        let mut all: Vec<(String, Vec<f64>)> =
            names.into_iter().map(|n| (n, odd.to_vec())).collect();
        for n in [
            "ground_bristle",
            "inner_bristle",
            "inner_position_measured",
            "capsule_position_linear",
            "capsule_velocity_linear",
            "inner_position_linear",
            "inner_velocity_linear",
        ] {
            if !all.iter().any(|(m, _)| m == n) {
                all.push((n.to_string(), odd.iter().map(|v| v * 3.0).collect()));
            }
        }
        let full = Series::from_columns(all).unwrap();
        assert!(full.capsule_velocity_linear.is_some());
        let (cols, len, blob) = encode(&full);
        let mut out = b"x".to_vec();
        write_json(&cols, len, &blob, &mut out).unwrap();
        assert_eq!(out[1..], serde_json::to_vec(&full).unwrap()[..]);
        assert!(write_json("t", 2, &[0u8; 8], &mut out).is_err());
        let empty = Series::default();
        let (cols, len, blob) = encode(&empty);
        let mut out = Vec::new();
        write_json(&cols, len, &blob, &mut out).unwrap();
        assert_eq!(out, serde_json::to_vec(&empty).unwrap(), "no samples");
    }

    #[test]
    fn a_blob_of_the_wrong_size_is_refused() {
        assert!(decode("t,capsule_position", 3, &[0u8; 40]).is_err());
    }
}
