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
const CSV_ROWS_PER_CHUNK: usize = 2048;

/// The series as CSV, byte for byte what `Series::to_csv` writes, in chunks of a few
/// thousand rows: a large result is sent while it is written, never held twice.
pub fn csv_chunks(
    columns: String,
    len: usize,
    blob: Vec<u8>,
) -> Result<impl Iterator<Item = Vec<u8>> + Send, String> {
    let n = names(&columns).len();
    check(n, len, &blob)?;
    let mut header = columns.into_bytes();
    header.push(b'\n');
    let value = move |row: usize, col: usize| {
        let at = (col * len + row) * 8;
        f64::from_le_bytes(blob[at..at + 8].try_into().expect("8 bytes"))
    };
    let rows = (0..len.div_ceil(CSV_ROWS_PER_CHUNK)).map(move |chunk| {
        let from = chunk * CSV_ROWS_PER_CHUNK;
        let to = (from + CSV_ROWS_PER_CHUNK).min(len);
        let mut out = String::with_capacity((to - from) * n * 12);
        for i in from..to {
            for j in 0..n {
                if j > 0 {
                    out.push(',');
                }
                use std::fmt::Write;
                let _ = write!(out, "{}", value(i, j));
            }
            out.push('\n');
        }
        out.into_bytes()
    });
    Ok(std::iter::once(header).chain(rows))
}

/// The samples a plot of `[t0, t1]` needs, at most about `points` of them: every sample in the
/// window (and one beyond each edge, so lines reach the edges) when there are few enough;
/// else the window cut into buckets, each sending its first and last sample and, for every
/// column, the sample of its minimum and of its maximum: the envelope a plot draws, however
/// narrow a peak. Indices ascending. `t` is sorted ascending.
pub fn window(t: &[f64], columns: &[&[f64]], t0: f64, t1: f64, points: usize) -> Vec<usize> {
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

#[cfg(test)]
mod tests {
    use super::*;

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
        let s = series();
        let (cols, len, blob) = encode(&s);
        let streamed: Vec<u8> = csv_chunks(cols, len, blob).unwrap().flatten().collect();
        assert_eq!(String::from_utf8(streamed).unwrap(), s.to_csv());
        let names: Vec<String> = s.columns().iter().map(|(n, _)| n.to_string()).collect();
        let long = Series::from_columns(
            names
                .into_iter()
                .enumerate()
                .map(|(j, n)| (n, (0..5000).map(|i| (i * (j + 1)) as f64 / 7.0).collect()))
                .collect(),
        )
        .unwrap();
        let (cols, len, blob) = encode(&long);
        let streamed: Vec<u8> = csv_chunks(cols, len, blob).unwrap().flatten().collect();
        assert_eq!(String::from_utf8(streamed).unwrap(), long.to_csv());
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
        assert!(csv_chunks("t".into(), 2, vec![0u8; 8]).is_err());
    }
}
