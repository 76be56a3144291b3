//! Batch experiments: a base spec, parameters varied by JSON path, combined as a Cartesian
//! product or zipped; every job submitted with an idempotency key derived from the sweep and
//! the job's spec, so running the same command again resumes instead of re-running.

use std::collections::BTreeMap;
use std::path::Path;

use serde::Deserialize;
use serde_json::Value;
use sha2::{Digest, Sha256};

use crate::error::bad;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepFile {
    /// Names the sweep; part of every job's idempotency key.
    pub name: String,
    /// The base job spec: inline, or a path relative to the sweep file.
    pub base: Value,
    /// `product` (default; the first parameter varies slowest) or `zip`.
    #[serde(default)]
    pub combine: Combine,
    pub parameters: Vec<Parameter>,
    /// Seed of the `random` parameters. Default 0.
    #[serde(default)]
    pub seed: u64,
}

#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Combine {
    #[default]
    Product,
    Zip,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Parameter {
    /// Dotted JSON path into the spec; numbers index arrays (`motion.0.cycles`).
    pub path: String,
    /// Explicit values (any JSON).
    #[serde(default)]
    pub values: Option<Vec<Value>>,
    /// from, from + step, ... up to `to` (inclusive, with a rounding tolerance).
    #[serde(default)]
    pub range: Option<Range>,
    /// `count` uniform draws in [from, to) from the sweep's seed.
    #[serde(default)]
    pub random: Option<Random>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Range {
    pub from: f64,
    pub to: f64,
    pub step: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Random {
    pub from: f64,
    pub to: f64,
    pub count: usize,
}

/// One job of a sweep: the values of the varied parameters, and its spec.
#[derive(Debug, Clone)]
pub struct Point {
    pub values: Vec<Value>,
    pub spec: Value,
    pub key: String,
}

/// splitmix64: a tiny, well-known generator; the same seed gives the same draws everywhere.
fn splitmix(state: &mut u64) -> f64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    (z >> 11) as f64 / (1u64 << 53) as f64
}

impl Parameter {
    fn expand(&self, i: usize, rng: &mut u64) -> anyhow::Result<Vec<Value>> {
        let p = format!("parameters[{i}]");
        match (&self.values, &self.range, &self.random) {
            (Some(v), None, None) if !v.is_empty() => Ok(v.clone()),
            (Some(_), None, None) => Err(bad(format!("{p}.values: must not be empty"))),
            (None, Some(r), None) => {
                if !(r.step.is_finite()
                    && r.step > 0.0
                    && r.from.is_finite()
                    && r.to.is_finite()
                    && r.to >= r.from)
                {
                    return Err(bad(format!("{p}.range: needs from <= to and step > 0")));
                }
                let n = capsubot_sim::spec::grid_count([r.from, r.to, r.step]);
                if n > 100_000 {
                    return Err(bad(format!("{p}.range: {n} values, more than 100000")));
                }
                Ok((0..n)
                    .map(|k| Value::from(capsubot_sim::spec::grid_value([r.from, r.to, r.step], k)))
                    .collect())
            }
            (None, None, Some(r)) => {
                if r.count == 0 || r.to.partial_cmp(&r.from) != Some(std::cmp::Ordering::Greater) {
                    return Err(bad(format!("{p}.random: needs from < to and count >= 1")));
                }
                Ok((0..r.count)
                    .map(|_| Value::from(r.from + (r.to - r.from) * splitmix(rng)))
                    .collect())
            }
            _ => Err(bad(format!(
                "{p}: give exactly one of values, range, random"
            ))),
        }
    }
}

/// Sets `value` at a dotted path, creating objects on the way.
fn set_path(doc: &mut Value, path: &str, value: Value) -> Result<(), String> {
    let mut cur = doc;
    let parts: Vec<&str> = path.split('.').collect();
    for (i, part) in parts.iter().enumerate() {
        let last = i + 1 == parts.len();
        cur = match cur {
            Value::Array(a) => {
                let k: usize = part.parse().map_err(|_| {
                    format!("{path}: {part:?} indexes an array and must be a number")
                })?;
                let len = a.len();
                a.get_mut(k)
                    .ok_or_else(|| format!("{path}: index {k} is past the end (length {len})"))?
            }
            Value::Object(m) => {
                if last {
                    m.insert(part.to_string(), Value::Null);
                }
                m.entry(part.to_string())
                    .or_insert_with(|| Value::Object(Default::default()))
            }
            _ => {
                return Err(format!(
                    "{path}: {part:?} is inside a value that is not an object or array"
                ));
            }
        };
    }
    *cur = value;
    Ok(())
}

/// Reads and expands a sweep file into its jobs.
pub fn load(path: &Path) -> anyhow::Result<(SweepFile, Vec<Point>)> {
    let text =
        std::fs::read_to_string(path).map_err(|e| bad(format!("{}: {e}", path.display())))?;
    let sweep: SweepFile = capsubot_sim::spec::parse_json(&text)
        .map_err(|e| bad(format!("{}: {e}", path.display())))?;
    let base = match &sweep.base {
        Value::String(rel) => {
            let p = path.parent().unwrap_or(Path::new(".")).join(rel);
            let t = std::fs::read_to_string(&p)
                .map_err(|e| bad(format!("{}: base {}: {e}", path.display(), p.display())))?;
            serde_json::from_str(&t).map_err(|e| bad(format!("{}: {e}", p.display())))?
        }
        v @ Value::Object(_) => v.clone(),
        _ => {
            return Err(bad(format!(
                "{}: base: must be a spec object or a path",
                path.display()
            )));
        }
    };
    if sweep.parameters.is_empty() {
        return Err(bad(format!(
            "{}: parameters: must not be empty",
            path.display()
        )));
    }
    let mut rng = sweep.seed;
    let lists: Vec<Vec<Value>> = sweep
        .parameters
        .iter()
        .enumerate()
        .map(|(i, p)| p.expand(i, &mut rng))
        .collect::<anyhow::Result<_>>()?;
    let combos: Vec<Vec<Value>> = match sweep.combine {
        Combine::Zip => {
            let n = lists[0].len();
            if let Some((i, l)) = lists.iter().enumerate().find(|(_, l)| l.len() != n) {
                return Err(bad(format!(
                    "{}: parameters[{i}]: zip needs equal lengths ({} vs {n})",
                    path.display(),
                    l.len()
                )));
            }
            (0..n)
                .map(|k| lists.iter().map(|l| l[k].clone()).collect())
                .collect()
        }
        Combine::Product => {
            let total: usize = lists.iter().map(Vec::len).product();
            if total > 100_000 {
                return Err(bad(format!(
                    "{}: {total} jobs, more than 100000",
                    path.display()
                )));
            }
            let mut out = vec![Vec::new()];
            for l in &lists {
                out = out
                    .into_iter()
                    .flat_map(|prefix| {
                        l.iter()
                            .map(move |v| [prefix.clone(), vec![v.clone()]].concat())
                    })
                    .collect();
            }
            out
        }
    };
    let base_name = base
        .get("name")
        .and_then(Value::as_str)
        .unwrap_or("")
        .to_string();
    let mut points = Vec::with_capacity(combos.len());
    for values in combos {
        let mut spec = base.clone();
        let mut label = Vec::new();
        for (p, v) in sweep.parameters.iter().zip(&values) {
            set_path(&mut spec, &p.path, v.clone())
                .map_err(|e| bad(format!("{}: {e}", path.display())))?;
            label.push(format!("{}={}", p.path, v));
        }
        spec["name"] = Value::from(
            format!("{base_name} [{}]", label.join(", "))
                .trim()
                .to_string(),
        );
        let canonical = serde_json::to_string(&spec)?;
        let digest = Sha256::digest(format!("{}\n{canonical}", sweep.name).as_bytes());
        let key = format!(
            "sweep-{}",
            digest
                .iter()
                .take(16)
                .map(|b| format!("{b:02x}"))
                .collect::<String>()
        );
        points.push(Point { values, spec, key });
    }
    Ok((sweep, points))
}

/// The CSV of a finished (or interrupted) sweep: one row per job (RFC 4180 by the `csv`
/// crate: a field with a comma, a quote, CR or LF is quoted, quotes doubled). A parameter's
/// value is written as itself: a string without JSON's quotes, a number as JSON writes it.
pub fn csv(
    sweep: &SweepFile,
    points: &[Point],
    jobs: &BTreeMap<usize, capsubot_proto::v1::Job>,
) -> String {
    let mut header: Vec<String> = sweep.parameters.iter().map(|p| p.path.clone()).collect();
    header.extend(
        [
            "job_id",
            "state",
            "rms_error",
            "max_abs_error",
            "final_error",
            "final_capsule_position",
            "energy",
            "peak_force",
            "steps",
            "wall_time",
            "error",
            "engine_revision",
            "engine_version",
        ]
        .map(String::from),
    );
    let mut out = csv::Writer::from_writer(Vec::new());
    let mut rows = vec![header];
    for (i, p) in points.iter().enumerate() {
        let mut row: Vec<String> = p
            .values
            .iter()
            .map(|v| match v {
                Value::String(s) => s.clone(),
                other => other.to_string(),
            })
            .collect();
        match jobs.get(&i) {
            Some(j) => {
                let s = crate::summary_json(j);
                let num = |v: &Value| v.as_f64().map(|x| x.to_string()).unwrap_or_default();
                row.push(j.id.clone());
                row.push(j.state().name().to_string());
                row.push(num(&s["tracking"]["rms_error"]));
                row.push(num(&s["tracking"]["max_abs_error"]));
                row.push(num(&s["tracking"]["final_error"]));
                row.push(num(&s["final"]["capsule_position"]));
                row.push(num(&s["energy"]));
                row.push(num(&s["peak_force"]));
                row.push(
                    s["steps"]
                        .as_u64()
                        .map(|x| x.to_string())
                        .unwrap_or_default(),
                );
                row.push(wall_time(j));
                row.push(j.error.clone().unwrap_or_default());
                let (revision, version) = j
                    .engine
                    .as_ref()
                    .map(|e| (e.revision.to_string(), e.version.clone()))
                    .unwrap_or_default();
                row.extend([revision, version]);
            }
            None => {
                row.extend(["".into(), "not submitted".into()]);
                row.extend(std::iter::repeat_n(String::new(), 11));
            }
        }
        rows.push(row);
    }
    for row in rows {
        out.write_record(&row).expect("writing to memory");
    }
    String::from_utf8(out.into_inner().expect("writing to memory")).expect("fields are UTF-8")
}

fn wall_time(j: &capsubot_proto::v1::Job) -> String {
    j.wall_time()
        .map(|d| d.as_secs_f64().to_string())
        .unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    /// Parameter values as a spreadsheet must read them back: a string as itself (not with
    /// JSON's quotes, quoted once more by CSV), commas, quotes, CR and LF quoted, non-ASCII
    /// as it is; a number as JSON writes it. Read back by the `csv` crate, every field is the
    /// value written.
    #[test]
    fn awkward_parameter_values_survive_a_round_trip_through_the_csv() {
        let values = [
            json!("none"),
            json!("a, b"),
            json!("say \"hi\""),
            json!("line\r\nbreak"),
            json!("µ = 0.1 — Reibung"),
            json!(0.25),
        ];
        let sweep = SweepFile {
            name: "awkward".into(),
            base: json!({}),
            combine: Combine::Zip,
            parameters: vec![Parameter {
                path: "friction.ground.model".into(),
                values: Some(values.to_vec()),
                range: None,
                random: None,
            }],
            seed: 0,
        };
        let points: Vec<Point> = values
            .iter()
            .map(|v| Point {
                values: vec![v.clone()],
                spec: json!({}),
                key: String::new(),
            })
            .collect();
        let text = csv(&sweep, &points, &BTreeMap::new());
        assert!(!text.contains("\"\"\"none\"\"\""), "{text}");
        let mut reader = ::csv::Reader::from_reader(text.as_bytes());
        assert_eq!(&reader.headers().unwrap()[0], "friction.ground.model");
        let read: Vec<String> = reader
            .records()
            .map(|r| r.unwrap()[0].to_string())
            .collect();
        let want: Vec<String> = values
            .iter()
            .map(|v| v.as_str().map_or_else(|| v.to_string(), String::from))
            .collect();
        assert_eq!(read, want);
    }
}
